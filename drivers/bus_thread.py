"""The dedicated thread of a driver whose device calls block (the arm's Dynamixel bus, the spool's
Jrk port), and its lifecycle. Shared by the arm and spool drivers.

``start`` opens and configures the device off the event loop, then starts the thread, which runs
the driver's ``serve`` until ``close``. An exception out of ``serve`` does not end the thread: it
becomes a typed ``fault``, counted in ``stats.extra["faults"]`` and logged as an event, the
driver's ``reopen`` is retried with a backoff (drivers/reconnect.py) and ``serve`` resumes once it
works. ``close`` stops the thread and waits for it; shutting the device down stays the driver's
(holding the servos, stopping the motor), because each device is left safe in its own way.
"""

from __future__ import annotations

import asyncio
import threading
from typing import Callable

from companion.ports import LinkStats
from companion.types import DeviceFault

from .reconnect import lost_port_fault, reconnect

JOIN_TIMEOUT_S = 2.0  # a cycle is a few transactions: a thread not done by then is stuck in a call, and is left behind


class BusThread:
    """One driver's device thread.

    ``device`` names the faulted device (``DeviceFault.device``); ``where`` names the port in
    events ("bus on" and the port's name); ``port_errors`` are the exception types that mean the
    port was lost (any other is a thread error); ``reconfigured`` ends the event of a successful
    reconnect. ``release`` undoes a failed start. ``on_exit`` runs in the thread as it ends,
    however it ends.
    """

    def __init__(self, thread_name: str, *, device: str, where: str, port_errors: tuple[type[BaseException], ...],
                 open_and_configure: Callable[[], None], release: Callable[[], None], serve: Callable[[], None],
                 reopen: Callable[[], None], reconfigured: str, stats: LinkStats, event: Callable[[str], None],
                 clock: Callable[[], float], on_exit: Callable[[], None] | None = None):
        self._thread_name = thread_name
        self._device = device
        self._where = where
        self._port_errors = port_errors
        self._open_and_configure = open_and_configure
        self._release = release
        self._serve = serve
        self._reopen = reopen
        self._reconfigured = reconfigured
        self._stats = stats
        self._event = event
        self._clock = clock
        self._on_exit = on_exit
        self.stop = threading.Event()  # set once closing: serve returns when it sees it
        self.wake = threading.Event()  # set by the driver when there is something to send
        self._thread: threading.Thread | None = None
        self._fault: DeviceFault | None = None
        self._running = False
        self._closed = False

    @property
    def running(self) -> bool:
        """Started and not yet closing: commands are taken."""
        return self._running

    @property
    def closed(self) -> bool:
        return self._closed

    @property
    def fault(self) -> DeviceFault | None:
        """Set while the port is lost and being reopened; None while healthy."""
        return self._fault

    async def start(self) -> None:
        if self._running:
            return
        try:
            await asyncio.to_thread(self._open_and_configure)
        except BaseException:
            await asyncio.to_thread(self._release)
            raise
        self._running = True
        self._thread = threading.Thread(target=self._run, name=self._thread_name, daemon=True)
        self._thread.start()

    async def close(self) -> bool:
        """Stop the thread and wait for it (at most JOIN_TIMEOUT_S); whether it had been running.
        Call it once (``closed`` tells), then shut the device down."""
        self._closed = True
        was_running = self._running
        self._running = False
        self.stop.set()
        self.wake.set()
        if self._thread is not None:
            await asyncio.to_thread(self._thread.join, JOIN_TIMEOUT_S)
        return was_running

    def _run(self) -> None:
        try:
            while not self.stop.is_set():
                try:
                    self._serve()
                except Exception as exc:  # the driver's only link to its device: the thread must not end silently
                    self._lose_port(exc)
                    self._reconnect()
        finally:
            if self._on_exit is not None:
                self._on_exit()

    def _lose_port(self, exc: Exception) -> None:
        self._fault = lost_port_fault(self._device, exc, self._clock(), self._port_errors)
        self._stats.extra["faults"] += 1
        self._event(f"{self._where} lost ({self._fault.kind.value}: {self._fault.detail}); reconnecting")

    def _reconnect(self) -> None:
        def note(fault: DeviceFault) -> None:
            self._fault = fault

        if reconnect(self._fault, self._reopen, stop=self.stop, stats=self._stats, event=self._event, on_attempt=note):
            self._event(f"{self._where} back after {self._fault.reconnect_attempts} attempt(s); {self._reconfigured}")
            self._fault = None
