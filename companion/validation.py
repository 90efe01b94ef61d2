"""Checks applied wherever a value enters: config, missions, devices, sockets.

NaN and ±inf are rejected everywhere; each failure names the field, the value and the limit.
"""

from __future__ import annotations

import ipaddress
import math
import os
import re
import stat
from pathlib import Path
from typing import TYPE_CHECKING, Iterable

import numpy as np

from companion.errors import ConfigError, InputRejected, field_error

if TYPE_CHECKING:
    from companion.ports import LinkStats


def finite_float(name: str, value: object, lo: float = -math.inf, hi: float = math.inf) -> float:
    """A finite float within [lo, hi], or a ConfigError naming ``name``."""
    if isinstance(value, bool) or not isinstance(value, (int, float, np.floating, np.integer)):
        raise field_error(name, value, "must be a number")
    v = float(value)
    if not math.isfinite(v):
        raise field_error(name, value, "must be finite (NaN and inf are rejected)")
    if not lo <= v <= hi:
        raise field_error(name, value, f"must be within [{lo:g}, {hi:g}]")
    return v


def finite_vector(name: str, value: object, length: int, lo: float = -math.inf, hi: float = math.inf) -> tuple[float, ...]:
    if not isinstance(value, (list, tuple, np.ndarray)):
        raise field_error(name, value, f"must be a list of {length} numbers")
    if len(value) != length:
        raise field_error(name, value, f"must have exactly {length} elements")
    return tuple(finite_float(f"{name}[{i}]", v, lo, hi) for i, v in enumerate(value))


def require_finite_array(name: str, value: np.ndarray) -> np.ndarray:
    """For device input in the hot path: raise InputRejected on any NaN/inf element."""
    arr = np.asarray(value, dtype=float)
    if not np.isfinite(arr).all():
        raise InputRejected(f"{name} = {arr.tolist()!r}: must be finite (NaN and inf are rejected)")
    return arr


MAX_INPUT_FILE_BYTES = 4 * 1024 * 1024  # no config or mission file comes near this


def read_text_file(what: str, path: str | Path, error: type[ConfigError] = ConfigError) -> str:
    """The UTF-8 text of a regular file, or one ``error`` naming ``what``, the path and the fault.

    Directories, FIFOs and devices are refused before they are opened, so a careless path can
    neither block the caller nor read a device."""
    p = Path(path)
    try:
        info = os.stat(p)
    except FileNotFoundError:
        raise error(f"{what} {p}: no such file") from None
    except OSError as exc:
        raise error(f"{what} {p}: cannot read ({exc.strerror})") from None
    if stat.S_ISDIR(info.st_mode):
        raise error(f"{what} {p}: is a directory, not a file")
    if not stat.S_ISREG(info.st_mode):
        raise error(f"{what} {p}: not a regular file")
    if info.st_size > MAX_INPUT_FILE_BYTES:
        raise error(f"{what} {p}: {info.st_size} bytes, larger than the {MAX_INPUT_FILE_BYTES} allowed")
    try:
        data = p.read_bytes()
    except OSError as exc:
        raise error(f"{what} {p}: cannot read ({exc.strerror})") from None
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise error(f"{what} {p}: not UTF-8 text (byte {exc.start} is 0x{data[exc.start]:02x})") from None


MAVLINK_URL_SCHEMES = ("udpin://", "udpout://", "tcpin://", "tcpout://", "serial://")
NATNET_COMMAND_PORT = 1510  # SRC: Motive's default command port


def mavlink_url(name: str, url: object) -> str:
    """A MAVSDK connection URL, or a ConfigError saying how to write one."""
    if not isinstance(url, str) or not url.startswith(MAVLINK_URL_SCHEMES):
        raise field_error(name, url, "must start with " + ", ".join(MAVLINK_URL_SCHEMES)
                          + " (bare udp:// is deprecated: use udpin:// to listen, udpout:// to send)")
    scheme, _, rest = url.partition("://")
    if scheme == "serial":
        device, _, baud = rest.rpartition(":")
        if not device or not baud.isdigit() or int(baud) <= 0:
            raise field_error(name, url, "a serial URL needs its device and baud rate, e.g. serial:///dev/ttyAMA0:921600")
    else:
        host, _, port = rest.rpartition(":")
        if not port.isdigit() or not 0 < int(port) < 65536:
            raise field_error(name, url, f"needs a port within 1…65535, e.g. {scheme}://127.0.0.1:14540")
    return url


def natnet_endpoint(name: str, text: object) -> tuple[str, int, int | None]:
    """``HOST[:COMMAND_PORT[:DATA_PORT]]`` → (host, command port, data port or None: as the server announces)."""
    if not isinstance(text, str):
        raise field_error(name, text, "must be a string HOST[:COMMAND_PORT[:DATA_PORT]]")
    parts = text.strip().split(":")
    if not parts[0] or len(parts) > 3 or any(c.isspace() for c in parts[0]):
        raise field_error(name, text, "must be HOST[:COMMAND_PORT[:DATA_PORT]]")
    ports = []
    for part in parts[1:]:
        if not part.isdigit() or not 0 < int(part) < 65536:
            raise field_error(name, text, "ports must be integers within 1…65535")
        ports.append(int(part))
    ports += [None] * (2 - len(ports))
    return parts[0], ports[0] or NATNET_COMMAND_PORT, ports[1]


LIVE_VIEW_PORT = 8765  # SRC: the Foxglove WebSocket's customary port
LIVE_VIEW_LOOPBACK = "127.0.0.1"


def live_view_endpoint(name: str, text: object) -> tuple[str, int]:
    """``[HOST][:PORT]`` of the live view's WebSocket → (host, port); an empty host is loopback
    (``127.0.0.1``), an empty port 8765, port 0 any free one (the URL printed says which); an
    IPv6 host goes in brackets (``[::1]:8765``)."""
    if not isinstance(text, str):
        raise field_error(name, text, "must be a string [HOST][:PORT]")
    value = text.strip()
    if "://" in value:
        raise field_error(name, text, "must be [HOST][:PORT], without a scheme (the live view is always ws://)")
    if value.startswith("["):
        host, bracket, rest = value[1:].partition("]")
        if not bracket or not host or (rest and not rest.startswith(":")):
            raise field_error(name, text, "an IPv6 host goes in brackets: [ADDRESS]:PORT")
        port_text = rest[1:]
    else:
        host, _, port_text = value.rpartition(":") if ":" in value else (value, "", "")
        if ":" in host:
            raise field_error(name, text, "an IPv6 host goes in brackets: [ADDRESS]:PORT")
    if any(c.isspace() for c in host):
        raise field_error(name, text, "must be [HOST][:PORT]")
    if port_text and (not re.fullmatch(r"[0-9]{1,5}", port_text) or int(port_text) > 65535):
        raise field_error(name, text, "the port must be an integer within 0…65535 (0: any free one)")
    return host or LIVE_VIEW_LOOPBACK, int(port_text) if port_text else LIVE_VIEW_PORT


def is_loopback_host(host: str) -> bool:
    """Whether a host name or address is this computer's loopback."""
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return host == "localhost"


def one_of(name: str, value: object, allowed: Iterable[str]) -> str:
    allowed = tuple(allowed)
    if value not in allowed:
        raise field_error(name, value, "must be one of " + ", ".join(repr(a) for a in allowed))
    return str(value)


def joint_goal(command, mode) -> np.ndarray:
    """The (2,) goal of a JointCommand for an arm configured in ``mode``, or InputRejected naming
    the field: a command in the other mode, a missing or wrongly shaped goal, NaN or ±inf."""
    from companion.types import JointMode  # types imports nothing from here; keep validation importable first

    if command.mode is not mode:
        raise InputRejected(f"command.mode = {command.mode.value!r}: the arm is configured for {mode.value!r} (joints.mode)")
    name = "goal_current_a" if mode is JointMode.CURRENT else "goal_alpha_rad"
    value = getattr(command, name)
    if value is None or np.shape(value) != (2,):
        raise InputRejected(f"command.{name} = {value!r}: must be two numbers")
    return require_finite_array(f"command.{name}", value).copy()


def submitted_joint_goal(command, mode, *, running: bool, stats: LinkStats) -> np.ndarray | None:
    """What an arm's ``submit(command)`` passes on to its servos: the checked goal of
    :func:`joint_goal`, or None while the arm is not running (before ``start()`` or after
    ``close()`` a goal is dropped without raising: the loop's last goals may race its shutdown).
    Both refusals count in ``stats.rejected``; a bad command raises InputRejected."""
    if not running:
        stats.rejected += 1
        return None
    try:
        return joint_goal(command, mode)
    except InputRejected:
        stats.rejected += 1
        raise
