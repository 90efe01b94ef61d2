"""The systemd notify protocol (sd_notify), without a dependency.

systemd passes ``NOTIFY_SOCKET`` (a path, or ``@name`` for the abstract namespace) to a
``Type=notify`` service; the service sends newline-separated ``KEY=VALUE`` datagrams to it:
``READY=1`` once it is up, ``STATUS=…`` for ``systemctl status``, ``WATCHDOG=1`` at least every
half ``WatchdogSec`` (systemd passes the period as ``WATCHDOG_USEC``, and ``WATCHDOG_PID`` names
the process it expects the kicks from) and ``STOPPING=1`` when shutting down. Without
``NOTIFY_SOCKET`` every call does nothing, so the same daemon runs from a terminal.
"""

from __future__ import annotations

import os
import socket
from typing import Mapping


class Notifier:
    def __init__(self, environ: Mapping[str, str] | None = None):
        env = os.environ if environ is None else environ
        self.address = _address(env.get("NOTIFY_SOCKET", ""))
        self.watchdog_period_s = _watchdog_period_s(env)
        self._sock: socket.socket | None = None

    @property
    def enabled(self) -> bool:
        return self.address is not None

    def send(self, *fields: str) -> bool:
        """Send one datagram of ``KEY=VALUE`` fields; False when there is nobody to tell."""
        if self.address is None:
            return False
        if any("\n" in f or "=" not in f for f in fields):
            raise ValueError(f"sd_notify fields = {fields!r}: each must be KEY=VALUE on one line")
        if self._sock is None:
            self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
        try:
            self._sock.sendto("\n".join(fields).encode("utf-8"), self.address)
        except OSError:
            return False  # systemd gone (or a test's socket closed): the service keeps flying
        return True

    def ready(self, status: str = "") -> bool:
        return self.send("READY=1", *((f"STATUS={_one_line(status)}",) if status else ()))

    def status(self, text: str) -> bool:
        return self.send(f"STATUS={_one_line(text)}")

    def watchdog(self) -> bool:
        return self.send("WATCHDOG=1") if self.watchdog_period_s is not None else False

    def stopping(self, status: str = "") -> bool:
        return self.send("STOPPING=1", *((f"STATUS={_one_line(status)}",) if status else ()))

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None


def _address(value: str) -> str | bytes | None:
    if not value:
        return None
    if value.startswith("@"):
        return b"\0" + value[1:].encode("utf-8")  # Linux abstract namespace
    if value.startswith("/"):
        return value
    return None  # vsock addresses (vsock:CID:PORT) are for VMs, not a flight computer


def _watchdog_period_s(env: Mapping[str, str]) -> float | None:
    """The WatchdogSec period, when this process is the one systemd watches."""
    try:
        usec = int(env.get("WATCHDOG_USEC", ""))
    except ValueError:
        return None
    if usec <= 0:
        return None
    pid = env.get("WATCHDOG_PID")
    if pid and pid != str(os.getpid()):
        return None
    return usec / 1e6


def _one_line(text: str) -> str:
    return " ".join(str(text).split())
