"""What a device driver does when its thread loses the port: a typed fault, an event, and a
reopen with backoff until it works or the device is closed. Used by ``bus_thread.BusThread``, the
device thread the arm and spool drivers share."""

from __future__ import annotations

import threading
from dataclasses import replace
from typing import Callable

from companion.ports import LinkStats
from companion.types import DeviceFault, DeviceFaultKind

RECONNECT_FIRST_S = 0.05  # a port error that clears at once (a glitch) costs little more than this
RECONNECT_MAX_S = 1.0  # a re-enumerating USB adapter is back after about a second


def lost_port_fault(device: str, exc: Exception, since_s: float, port_errors: tuple[type, ...]) -> DeviceFault:
    """The fault of a thread that met ``exc``: a port error for ``port_errors``, else a thread error."""
    kind = DeviceFaultKind.PORT_ERROR if isinstance(exc, port_errors) else DeviceFaultKind.THREAD_ERROR
    return DeviceFault(device=device, kind=kind, since_s=since_s, detail=f"{type(exc).__name__}: {exc}")


def reconnect(fault: DeviceFault, reopen: Callable[[], None], *, stop: threading.Event, stats: LinkStats,
              event: Callable[[str], None], on_attempt: Callable[[DeviceFault], None]) -> bool:
    """Call ``reopen`` with a backoff from RECONNECT_FIRST_S doubling to RECONNECT_MAX_S until it
    returns; each attempt is counted and reported through ``on_attempt``. False when ``stop`` is
    set first."""
    delay_s = RECONNECT_FIRST_S
    while not stop.wait(delay_s):
        delay_s = min(2.0 * delay_s, RECONNECT_MAX_S)
        stats.extra["reconnect_attempts"] += 1
        fault = replace(fault, reconnect_attempts=fault.reconnect_attempts + 1)
        on_attempt(fault)
        try:
            reopen()
        except Exception as exc:  # the port is still gone or the device does not answer yet
            event(f"reconnect attempt {fault.reconnect_attempts}: {type(exc).__name__}: {exc}")
            continue
        stats.extra["reconnects"] += 1
        return True
    return False
