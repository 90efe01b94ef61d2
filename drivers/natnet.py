"""OptiTrack Motive over NatNet 3.0–4.2: the hardware :class:`~companion.ports.PoseSource`.

An asyncio client written from the packet layout (reference/natnet-optitrack.md), stdlib only:

* **Session.** NAT_CONNECT to the server's command port (1510), the NAT_SERVERINFO reply (app
  name and version, NatNet version, HighResClockFrequency, data port, multicast flag and group),
  optionally ``Bitstream,M.m`` to pick the stream version (unicast, server ≥ 4.0), then the model
  definitions, from which a rigid body named in the config is mapped to its streaming id.
* **Transport.** As the server announces it (or as configured). Unicast: frames come back to the
  command socket, which sends NAT_KEEPALIVE on a timer (not per packet). Multicast: a second
  socket bound to the data port joins the group on the configured interface.
* **Frames.** Every read is bounds-checked first; counts that overrun the datagram, bad section
  sizes, a suffix of the wrong length, non-finite or out-of-range values, a frame that names the
  vehicle's body twice, and datagrams from anyone but the server are counted in ``stats.rejected``
  and dropped. Nothing raises out of the
  datagram handler and nothing from a rejected datagram reaches :meth:`NatNetClient.latest`.
  From 4.1 the sections carry byte sizes and are skipped by them; before 4.1 they are walked.
  The 4.1+ precision timestamps are recognised from the suffix length (14 or 10 bytes left after
  TransmitTimestamp: present, with or without the end tag; 6 or 2: absent).
* **Time.** latency = (TransmitTimestamp − CameraMidExposure) / HighResClockFrequency + an
  allowance for the network (Motive's clock is not the companion's); ``t_s`` = receive time on the
  injected clock − latency. Frame-number gaps are counted in ``stats.dropped`` (a rejected frame
  leaves a gap too); latest frame wins, nothing is queued.

Motive's Y-up (or Z-up) frame exists only here and in ``sim/emulators/natnet.py``; poses leave
through :func:`companion.frames.motive_to_enu`.
"""

from __future__ import annotations

import asyncio
import ipaddress
import logging
import math
import socket
import struct
import time
from dataclasses import dataclass
from typing import Callable

import numpy as np

from companion import frames
from companion.config import HardwareConfig, SiteConfig
from companion.errors import DeviceError, InputRejected, field_error
from companion.ports import LinkStats
from companion.types import PoseSample
from companion.validation import finite_float, one_of

log = logging.getLogger(__name__)

# --- protocol constants [SRC: NatNet SDK samples, reference/natnet-optitrack.md §1] -------------

COMMAND_PORT = 1510
DATA_PORT = 1511
DEFAULT_MULTICAST_GROUP = "239.255.42.99"

NAT_CONNECT = 0
NAT_SERVERINFO = 1
NAT_REQUEST = 2
NAT_RESPONSE = 3
NAT_REQUEST_MODELDEF = 4
NAT_MODELDEF = 5
NAT_FRAMEOFDATA = 7
NAT_DISCONNECT = 9
NAT_KEEPALIVE = 10

SUPPORTED_MAJOR_VERSIONS = (3, 4)
TESTED_VERSIONS = ((3, 0), (3, 1), (4, 0), (4, 1), (4, 2))

_HEADER = struct.Struct("<HH")
_I32 = struct.Struct("<i")
_U8X4 = struct.Struct("<4B")
_VEC3 = struct.Struct("<3f")
_QUAT = struct.Struct("<4f")
_RIGID_BODY = struct.Struct("<i3f4ffH")  # id, x y z, qx qy qz qw, mean error, params: 38 bytes (3.0+)
_SUFFIX = struct.Struct("<IIdQQQ")  # timecode, sub-frame, timestamp, mid-exposure, data received, transmit
_PRECISION = struct.Struct("<II")
_PARAMS = struct.Struct("<H")
_SERVER_INFO_TAIL = struct.Struct("<QHB4s")  # HighResClockFrequency, DataPort, IsMulticast, group: 279 in all
_SERVER_INFO_LEGACY_BYTES = 264  # name and the two versions: all a NatNet 2 server sends [SRC]
_APP_NAME_BYTES = 256
_CONNECT_PAYLOAD_BYTES = 270  # "Ping", zeros, the wanted version in bytes 265..268 [SRC: SDK 4.x sample]
_CONNECT_VERSION_OFFSET = 265

_LEGACY_MARKER_BYTES = 12
_LABELED_MARKER_BYTES = 26  # id, x y z, size, params (int16), residual (3.0+)
_NAME_MAX_BYTES = 256  # NatNet's longest name [SRC: MAX_NAMELENGTH]

TRACKING_VALID_BIT = 0x01  # rigid-body params [SRC]
MODELS_CHANGED_BIT = 0x02  # frame params [SRC]
RECORDING_BIT = 0x01  # frame params [SRC]

# Gates on what a frame may claim. Each is far outside what a working rig produces.
MAX_ABS_POSITION_M = 1000.0  # ASM: any capture volume is a few tens of metres
QUATERNION_NORM_TOLERANCE = 0.01  # ASM: Motive sends unit float32 quaternions (|q| − 1 ≈ 1e-7)
MAX_LATENCY_S = 1.0  # ASM: a frame older than this is no measurement of the present
SEQUENCE_RESTART_FRAMES = 1000  # ASM: a frame-number jump this large is Motive restarting, not loss
# ASM: consecutive frames far from the last before they count as a Motive restart; one old packet
# replayed (or a stray sender) never gets there while the live stream keeps arriving
RESTART_CONFIRM_FRAMES = 3


# --- errors ---------------------------------------------------------------------------------------

class PacketRejected(InputRejected):
    """A datagram that breaks the layout or the gates; ``reason`` is the counter it goes to."""

    def __init__(self, reason: str, detail: str):
        super().__init__(f"NatNet {reason}: {detail}")
        self.reason = reason


# --- decoded messages -----------------------------------------------------------------------------

@dataclass(frozen=True, slots=True)
class ServerInfo:
    app_name: str
    app_version: tuple[int, int, int, int]
    natnet_version: tuple[int, int, int, int]
    clock_frequency_hz: int  # Motive's HighResClockFrequency (ticks per second)
    data_port: int
    is_multicast: bool
    multicast_group: str


@dataclass(frozen=True, slots=True)
class RigidBodyDescription:
    name: str
    id: int
    parent_id: int
    offset_motive_m: tuple[float, float, float]
    marker_offsets_motive_m: tuple[tuple[float, float, float], ...]
    q_motive_xyzw: tuple[float, float, float, float] | None = None  # NatNet 4.2+


@dataclass(frozen=True, slots=True)
class ModelDefinitions:
    rigid_bodies: tuple[RigidBodyDescription, ...]
    marker_set_names: tuple[str, ...]
    complete: bool  # False when a pre-4.1 list held a type this decoder cannot walk past

    def rigid_body_ids(self) -> dict[str, int]:
        return {body.name: body.id for body in self.rigid_bodies}


@dataclass(frozen=True, slots=True)
class RigidBodyRecord:
    id: int
    pos_motive_m: tuple[float, float, float]
    q_motive_xyzw: tuple[float, float, float, float]
    mean_error_m: float
    params: int

    @property
    def tracking_valid(self) -> bool:
        return bool(self.params & TRACKING_VALID_BIT)


@dataclass(frozen=True, slots=True)
class MocapFrame:
    frame_number: int
    rigid_bodies: tuple[RigidBodyRecord, ...]
    timecode: int
    timecode_subframe: int
    timestamp_s: float  # seconds since Motive started
    camera_mid_exposure_ticks: int
    camera_data_received_ticks: int
    transmit_ticks: int
    precision_timestamp: tuple[int, int] | None  # (seconds, fractional) on 4.1+ when sent
    params: int

    @property
    def recording(self) -> bool:
        return bool(self.params & RECORDING_BIT)

    @property
    def models_changed(self) -> bool:
        return bool(self.params & MODELS_CHANGED_BIT)

    def rigid_body(self, body_id: int) -> RigidBodyRecord | None:
        for body in self.rigid_bodies:
            if body.id == body_id:
                return body
        return None


# --- bounds-checked reading -----------------------------------------------------------------------

class _Reader:
    """A cursor over ``buf[pos:end]`` that checks every length before it reads."""

    __slots__ = ("buf", "pos", "end", "message")

    def __init__(self, buf: bytes, pos: int, end: int, message: str):
        self.buf, self.pos, self.end, self.message = buf, pos, end, message

    @property
    def remaining(self) -> int:
        return self.end - self.pos

    def need(self, n_bytes: int, what: str) -> None:
        if n_bytes > self.end - self.pos:
            raise PacketRejected("truncated", f"{self.message} {what} needs {n_bytes} bytes at offset "
                                              f"{self.pos}, only {self.end - self.pos} left")

    def unpack(self, fmt: struct.Struct, what: str) -> tuple:
        self.need(fmt.size, what)
        values = fmt.unpack_from(self.buf, self.pos)
        self.pos += fmt.size
        return values

    def i32(self, what: str) -> int:
        return self.unpack(_I32, what)[0]

    def count(self, what: str, min_item_bytes: int) -> int:
        """An item count that is non-negative and whose smallest encoding fits what is left."""
        n = self.i32(f"{what} count")
        if n < 0 or n * min_item_bytes > self.end - self.pos:
            raise PacketRejected("bad_count", f"{self.message} {what} count = {n}: must be within "
                                              f"[0, {(self.end - self.pos) // min_item_bytes}] for "
                                              f"the {self.end - self.pos} bytes left")
        return n

    def skip(self, n_bytes: int, what: str) -> None:
        self.need(n_bytes, what)
        self.pos += n_bytes

    def cstring(self, what: str) -> bytes:
        stop = self.buf.find(b"\0", self.pos, min(self.end, self.pos + _NAME_MAX_BYTES))
        if stop < 0:
            raise PacketRejected("bad_string", f"{self.message} {what} at offset {self.pos}: no NUL "
                                               f"within {_NAME_MAX_BYTES} bytes or before the end")
        text = self.buf[self.pos:stop]
        self.pos = stop + 1
        return text

    def name(self, what: str) -> str:
        return self.cstring(what).decode("utf-8", errors="replace")

    def sized_section(self, what: str, min_item_bytes: int) -> tuple[int, int]:
        """NatNet 4.1+: ``int32 count, int32 byte size``; returns (count, size) after checking both."""
        n = self.count(what, min_item_bytes)
        size = self.i32(f"{what} byte size")
        if not n * min_item_bytes <= size <= self.end - self.pos:
            raise PacketRejected("bad_size", f"{self.message} {what} byte size = {size}: must be within "
                                             f"[{n * min_item_bytes}, {self.end - self.pos}] for {n} items")
        return n, size


def decode_header(datagram: bytes) -> tuple[int, int, int]:
    """(message id, payload start, payload end); trailing bytes past the declared size are ignored."""
    if len(datagram) < _HEADER.size:
        raise PacketRejected("truncated", f"datagram length = {len(datagram)}: a NatNet header needs 4 bytes")
    message_id, n_bytes = _HEADER.unpack_from(datagram, 0)
    if n_bytes > len(datagram) - _HEADER.size:
        raise PacketRejected("length_mismatch", f"declared payload = {n_bytes} bytes: the datagram "
                                                f"carries only {len(datagram) - _HEADER.size}")
    return message_id, _HEADER.size, _HEADER.size + n_bytes


def _version_at_least(version: tuple[int, int], major: int, minor: int) -> bool:
    return tuple(version[:2]) >= (major, minor)


# --- NAT_FRAMEOFDATA ------------------------------------------------------------------------------

def _walk_marker_sets(r: _Reader, n: int) -> None:
    for _ in range(n):
        r.cstring("marker set name")
        markers = r.count("marker set marker", 12)
        r.skip(12 * markers, "marker positions")


def _walk_skeletons(r: _Reader, n: int) -> None:
    for _ in range(n):
        r.i32("skeleton id")
        bones = r.count("skeleton rigid body", _RIGID_BODY.size)
        r.skip(_RIGID_BODY.size * bones, "skeleton rigid bodies")


def _walk_channel_devices(r: _Reader, n: int, what: str) -> None:
    """Force plates and devices share a layout: id, channels, per channel frames × f32."""
    for _ in range(n):
        r.i32(f"{what} id")
        for _channel in range(r.count(f"{what} channel", 4)):
            r.skip(4 * r.count(f"{what} channel frame", 4), f"{what} channel values")


def _walk_force_plates(r: _Reader, n: int) -> None:
    _walk_channel_devices(r, n, "force plate")


def _walk_devices(r: _Reader, n: int) -> None:
    _walk_channel_devices(r, n, "device")


def _section(r: _Reader, sized: bool, what: str, min_item_bytes: int,
             walk: Callable[[_Reader, int], None] | None, item_bytes: int = 0) -> None:
    """Pass over one section: by its byte size on 4.1+, otherwise by walking (or fixed-size items)."""
    if sized:
        _, size = r.sized_section(what, min_item_bytes)
        r.skip(size, what)
        return
    n = r.count(what, min_item_bytes)
    if walk is None:
        r.skip(n * item_bytes, what)
    else:
        walk(r, n)


def decode_frame(buf: bytes, start: int, end: int, version: tuple[int, int]) -> MocapFrame:
    """Decode the payload ``buf[start:end]`` of a NAT_FRAMEOFDATA (NatNet 3.0+); PacketRejected if bad."""
    r = _Reader(buf, start, end, "NAT_FRAMEOFDATA")
    sized = _version_at_least(version, 4, 1)
    frame_number = r.i32("frame number")
    _section(r, sized, "marker set", 5, _walk_marker_sets)
    _section(r, sized, "legacy marker", _LEGACY_MARKER_BYTES, None, _LEGACY_MARKER_BYTES)

    if sized:
        n_bodies, size = r.sized_section("rigid body", _RIGID_BODY.size)
        if size != n_bodies * _RIGID_BODY.size:
            raise PacketRejected("bad_size", f"NAT_FRAMEOFDATA rigid body byte size = {size}: must be "
                                             f"{n_bodies} × {_RIGID_BODY.size}")
    else:
        n_bodies = r.count("rigid body", _RIGID_BODY.size)
    bodies = []
    for _ in range(n_bodies):
        body_id, x, y, z, qx, qy, qz, qw, error, params = r.unpack(_RIGID_BODY, "rigid body")
        bodies.append(RigidBodyRecord(body_id, (x, y, z), (qx, qy, qz, qw), error, params))

    _section(r, sized, "skeleton", 8, _walk_skeletons)
    if sized:  # assets exist from 4.1 only
        _section(r, sized, "asset", 12, None)
    _section(r, sized, "labeled marker", _LABELED_MARKER_BYTES, None, _LABELED_MARKER_BYTES)
    _section(r, sized, "force plate", 8, _walk_force_plates)
    _section(r, sized, "device", 8, _walk_devices)

    timecode, subframe, timestamp_s, mid_ticks, received_ticks, transmit_ticks = r.unpack(_SUFFIX, "suffix")
    tail = r.remaining
    if sized and tail in (14, 10):
        precision = r.unpack(_PRECISION, "precision timestamp")
    elif tail in (6, 2):
        precision = None
    else:
        allowed = "14, 10, 6 or 2" if sized else "6 or 2"
        raise PacketRejected("bad_suffix", f"NAT_FRAMEOFDATA bytes after TransmitTimestamp = {tail}: must be "
                                           f"{allowed} for NatNet {version[0]}.{version[1]} (version mismatch?)")
    (params,) = r.unpack(_PARAMS, "frame params")
    if not math.isfinite(timestamp_s):
        raise PacketRejected("non_finite", f"NAT_FRAMEOFDATA timestamp = {timestamp_s}: must be finite")
    return MocapFrame(frame_number, tuple(bodies), timecode, subframe, timestamp_s, mid_ticks,
                      received_ticks, transmit_ticks, precision, params)


# --- NAT_MODELDEF ---------------------------------------------------------------------------------

def _read_rigid_body_description(r: _Reader, version: tuple[int, int]) -> RigidBodyDescription:
    name = r.name("rigid body name")
    body_id, parent_id = r.i32("rigid body id"), r.i32("rigid body parent id")
    offset = r.unpack(_VEC3, "rigid body offset")
    q_xyzw = r.unpack(_QUAT, "rigid body orientation") if _version_at_least(version, 4, 2) else None
    n_markers = r.count("rigid body marker", 16)
    offsets = tuple(r.unpack(_VEC3, "marker offset") for _ in range(n_markers))
    r.skip(4 * n_markers, "marker active labels")
    if _version_at_least(version, 4, 0):
        for _ in range(n_markers):
            r.cstring("marker name")
    return RigidBodyDescription(name, body_id, parent_id, offset, offsets, q_xyzw)


_FORCE_PLATE_GEOMETRY_BYTES = 4 * (2 + 3 + 144 + 12)  # width, length, origin, 12×12 calibration, 4 corners


def _skip_marker_set_description(r: _Reader) -> str:
    name = r.name("marker set name")
    for _ in range(r.count("marker set marker name", 1)):
        r.cstring("marker name")
    return name


def _skip_channel_names(r: _Reader, what: str) -> None:
    for _ in range(r.count(f"{what} channel name", 1)):
        r.cstring(f"{what} channel name")


def decode_model_definitions(buf: bytes, start: int, end: int, version: tuple[int, int]) -> ModelDefinitions:
    """Decode a NAT_MODELDEF payload: rigid bodies and marker-set names; other types are passed over."""
    r = _Reader(buf, start, end, "NAT_MODELDEF")
    sized = _version_at_least(version, 4, 1)
    bodies: list[RigidBodyDescription] = []
    marker_sets: list[str] = []
    for _ in range(r.count("data description", 8 if sized else 4)):
        kind = r.i32("description type")
        if sized:
            size = r.i32("description byte size")
            if not 0 <= size <= r.remaining:
                raise PacketRejected("bad_size", f"NAT_MODELDEF description byte size = {size}: must be "
                                                 f"within [0, {r.remaining}]")
            item = _Reader(buf, r.pos, r.pos + size, "NAT_MODELDEF")
            r.skip(size, "description")
        else:
            item = r
        if kind == 0:
            marker_sets.append(_skip_marker_set_description(item))
        elif kind == 1:
            bodies.append(_read_rigid_body_description(item, version))
        elif sized:
            continue  # skeletons, force plates, devices, cameras, assets: skipped by their size
        elif kind == 2:
            item.name("skeleton name")
            item.i32("skeleton id")
            for _bone in range(item.count("skeleton rigid body", 25)):
                _read_rigid_body_description(item, version)
        elif kind == 3:
            item.i32("force plate id")
            item.cstring("force plate serial")
            item.skip(_FORCE_PLATE_GEOMETRY_BYTES + 8, "force plate geometry")
            _skip_channel_names(item, "force plate")
        elif kind == 4:
            item.i32("device id")
            item.cstring("device name")
            item.cstring("device serial")
            item.skip(8, "device type")
            _skip_channel_names(item, "device")
        elif kind == 5:
            item.cstring("camera name")
            item.skip(28, "camera pose")
        else:  # an unknown type has no size before 4.1: nothing after it can be found
            return ModelDefinitions(tuple(bodies), tuple(marker_sets), complete=False)
    return ModelDefinitions(tuple(bodies), tuple(marker_sets), complete=True)


# --- NAT_SERVERINFO, NAT_RESPONSE, requests ------------------------------------------------------

def decode_server_info(buf: bytes, start: int, end: int) -> ServerInfo:
    """NAT_SERVERINFO; a pre-3.0 server's shorter reply decodes too, so that it is refused by version."""
    r = _Reader(buf, start, end, "NAT_SERVERINFO")
    r.need(_SERVER_INFO_LEGACY_BYTES, "server info")
    app_name = buf[start:start + _APP_NAME_BYTES].split(b"\0", 1)[0].decode("utf-8", errors="replace")
    r.skip(_APP_NAME_BYTES, "app name")
    app_version = r.unpack(_U8X4, "app version")
    natnet_version = r.unpack(_U8X4, "NatNet version")
    if natnet_version[0] < 3:
        return ServerInfo(app_name, app_version, natnet_version, 0, DATA_PORT, False, DEFAULT_MULTICAST_GROUP)
    frequency_hz, data_port, is_multicast, group = r.unpack(_SERVER_INFO_TAIL, "clock and transport")
    return ServerInfo(app_name, app_version, natnet_version, frequency_hz, data_port, bool(is_multicast),
                      socket.inet_ntoa(group))


def decode_response(buf: bytes, start: int, end: int) -> int | str:
    """A NAT_RESPONSE: a 4-byte result code, or a text (NUL-terminated or not)."""
    if end - start == 4:
        return _I32.unpack_from(buf, start)[0]
    return buf[start:end].split(b"\0", 1)[0].decode("utf-8", errors="replace")


def encode_message(message_id: int, payload: bytes = b"") -> bytes:
    return _HEADER.pack(message_id, len(payload)) + payload


def encode_connect(version: tuple[int, int] | None) -> bytes:
    """NAT_CONNECT as the SDK 4.x sample sends it: "Ping", zeros, the wanted version, a NUL."""
    payload = bytearray(_CONNECT_PAYLOAD_BYTES)
    payload[0:4] = b"Ping"
    if version is not None:
        payload[_CONNECT_VERSION_OFFSET:_CONNECT_VERSION_OFFSET + 2] = bytes(version[:2])
    return encode_message(NAT_CONNECT, bytes(payload) + b"\0")


def encode_request(command: str) -> bytes:
    return encode_message(NAT_REQUEST, command.encode("ascii") + b"\0")


# --- sockets --------------------------------------------------------------------------------------

def open_multicast_socket(group: str, port: int, interface_ip: str) -> socket.socket:
    """A non-blocking UDP socket on ``port`` that has joined ``group`` on the interface ``interface_ip``."""
    try:
        is_multicast = ipaddress.IPv4Address(group).is_multicast
    except ValueError:
        is_multicast = False
    if not is_multicast:
        raise field_error("natnet_multicast", group, "must be an IPv4 multicast group (224.0.0.0/4)")
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM, socket.IPPROTO_UDP)
    try:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # several clients on one host share the port
        sock.bind(("", port))
        membership = socket.inet_aton(group) + socket.inet_aton(interface_ip)
        sock.setsockopt(socket.IPPROTO_IP, socket.IP_ADD_MEMBERSHIP, membership)
        sock.setblocking(False)
    except OSError as exc:
        sock.close()
        raise DeviceError(f"NatNet multicast {group}:{port} on interface {interface_ip}: {exc} "
                          "(is there a route to the group? check `ip maddr`)") from exc
    return sock


class _DatagramSink(asyncio.DatagramProtocol):
    def __init__(self, handler: Callable[[bytes, tuple], None]):
        self._handler = handler

    def datagram_received(self, data: bytes, addr: tuple) -> None:
        self._handler(data, addr)

    def error_received(self, exc: Exception) -> None:  # ICMP unreachable while Motive is down
        log.debug("NatNet socket error: %s", exc)


def parse_rigid_body_selector(text: str) -> str | int:
    """The config's ``natnet_rigid_body``: all digits is a streaming id, anything else a name."""
    return int(text) if text.strip().isdigit() else text


# --- the client -----------------------------------------------------------------------------------

class NatNetClient:
    """PoseSource over NatNet. :meth:`handle_datagram` is the one entry for everything received."""

    def __init__(self, server_host: str, rigid_body: str | int, *, up_axis: str = "y",
                 local_host: str = "0.0.0.0", command_port: int = COMMAND_PORT,
                 multicast: bool | None = None, multicast_group: str | None = None,
                 data_port: int | None = None, requested_version: tuple[int, int] | None = None,
                 clock: Callable[[], float] = time.monotonic, keepalive_period_s: float = 1.0,
                 connect_timeout_s: float = 3.0, network_latency_s: float = 0.0,
                 latency_without_stamps_s: float = 0.007, max_mean_error_m: float = 0.01):
        """``multicast``, ``multicast_group`` and ``data_port`` default to what the server announces.

        ``rigid_body`` is a name (mapped to its id through the model definitions, again whenever
        Motive flags a model change) or a streaming id. ``clock`` stamps every datagram on arrival.
        ``network_latency_s`` [ASM, measure it]: Motive host → companion, added to the latency the
        frame's stamps give (those are in Motive's clock, so this part cannot be measured here).
        ``latency_without_stamps_s`` [ASM: ≈ 6–7 ms to transmit] stands in when a frame carries no
        stamps. ``keepalive_period_s`` [ASM: 1 s worked against a loopback server].
        ``max_mean_error_m`` [ASM]: frames whose mean marker error exceeds it are not published.
        """
        self._server_host = server_host
        self._server_ip = server_host if _is_ipv4(server_host) else None
        self._command_port = command_port
        self._local_host = local_host
        self._up_axis = one_of("hardware.natnet_up_axis", up_axis, ("y", "z"))
        self._rigid_body_name = rigid_body if isinstance(rigid_body, str) else None
        self._rigid_body_id = rigid_body if isinstance(rigid_body, int) else None
        self._multicast = multicast
        self._multicast_group = multicast_group
        self._data_port = data_port
        if requested_version is not None and requested_version[0] not in SUPPORTED_MAJOR_VERSIONS:
            raise field_error("natnet requested_version", requested_version, "must be NatNet 3.x or 4.x")
        self._requested_version = requested_version
        self._clock = clock
        self._keepalive_period_s = finite_float("natnet keepalive_period_s", keepalive_period_s, 0.01, 60.0)
        self._connect_timeout_s = finite_float("natnet connect_timeout_s", connect_timeout_s, 0.01, 60.0)
        self._network_latency_s = finite_float("natnet network_latency_s", network_latency_s, 0.0, 0.5)
        self._latency_without_stamps_s = finite_float("natnet latency_without_stamps_s",
                                                      latency_without_stamps_s, 0.0, 0.5)
        self._max_mean_error_m = finite_float("natnet max_mean_error_m", max_mean_error_m, 0.0, 1.0)

        # received: frames accepted; rejected: datagrams refused (reasons below); every datagram
        # is exactly one of received, rejected or other_messages.
        self._stats = LinkStats(extra={
            "datagrams": 0, "other_messages": 0, "rejected_reasons": {},
            "samples": 0,  # poses published
            "untracked": 0, "body_missing": 0, "poor_quality": 0, "time_not_increasing": 0,
            "sequence_restarts": 0, "keepalives_sent": 0,
            "natnet_version": None, "last_latency_s": None, "last_software_latency_s": None,
        })
        self._server_info: ServerInfo | None = None
        self._model_definitions: ModelDefinitions | None = None
        self._version: tuple[int, int] | None = None
        self._latest: PoseSample | None = None
        self._last_frame_number: int | None = None
        self._restart_candidate: tuple[int, int] | None = None  # (last frame number, frames so far)
        self._command_transport: asyncio.DatagramTransport | None = None
        self._data_transport: asyncio.DatagramTransport | None = None
        self._keepalive_task: asyncio.Task | None = None
        self._waiting: dict[int, asyncio.Future] = {}
        self._modeldef_requested_at = -math.inf
        self._closed = False

    @classmethod
    def from_site(cls, site: SiteConfig, hw: HardwareConfig, *, clock: Callable[[], float] = time.monotonic,
                  **options) -> NatNetClient:
        """The client of the site's Motive server (``site.natnet``, which must be configured)."""
        host, command_port, data_port = site.natnet_server()
        return cls(host, parse_rigid_body_selector(hw.natnet_rigid_body), up_axis=hw.natnet_up_axis,
                   local_host=site.natnet_local, command_port=command_port, data_port=data_port,
                   multicast_group=site.natnet_multicast, clock=clock, **options)

    # --- PoseSource ---------------------------------------------------------------------------

    def latest(self) -> PoseSample | None:
        """The newest tracked pose; an untracked or rejected frame leaves it as it was."""
        return self._latest

    @property
    def stats(self) -> LinkStats:
        return self._stats

    @property
    def server_info(self) -> ServerInfo | None:
        return self._server_info

    @property
    def model_definitions(self) -> ModelDefinitions | None:
        return self._model_definitions

    @property
    def rigid_body_id(self) -> int | None:
        return self._rigid_body_id

    @property
    def natnet_version(self) -> tuple[int, int] | None:
        return self._version

    @property
    def multicast_active(self) -> bool:
        return self._data_transport is not None

    async def start(self) -> None:
        """Connect, settle the stream version, map the rigid body; DeviceError naming what failed."""
        loop = asyncio.get_running_loop()
        self._closed = False
        try:
            if self._server_ip is None:
                infos = await loop.getaddrinfo(self._server_host, self._command_port, family=socket.AF_INET,
                                               type=socket.SOCK_DGRAM)
                self._server_ip = infos[0][4][0]
            self._command_transport, _ = await loop.create_datagram_endpoint(
                lambda: _DatagramSink(self.handle_datagram), local_addr=(self._local_host, 0))
            info = await self._exchange(NAT_SERVERINFO, encode_connect(self._requested_version), "NAT_CONNECT")
            multicast = info.is_multicast if self._multicast is None else self._multicast
            await self._settle_version(info, multicast)
            if multicast:
                group = self._multicast_group or info.multicast_group
                port = self._data_port if self._data_port is not None else info.data_port
                sock = open_multicast_socket(group, port, self._local_host)
                self._data_transport, _ = await loop.create_datagram_endpoint(
                    lambda: _DatagramSink(self.handle_datagram), sock=sock)
            definitions = await self._exchange(NAT_MODELDEF, encode_message(NAT_REQUEST_MODELDEF),
                                               "NAT_REQUEST_MODELDEF")
            self._check_rigid_body(definitions)
            if not multicast:
                self._keepalive_task = loop.create_task(self._keep_alive())
        except BaseException:
            await self.close()
            raise

    async def close(self) -> None:
        """Say goodbye (unicast), stop the keep-alive, close the sockets; idempotent."""
        if self._closed:
            return
        self._closed = True
        if self._keepalive_task is not None:
            self._keepalive_task.cancel()
            try:
                await self._keepalive_task
            except asyncio.CancelledError:
                pass
        for waiter in self._waiting.values():
            waiter.cancel()
        if self._command_transport is not None:
            if self._server_info is not None and self._data_transport is None:
                self._send(encode_message(NAT_DISCONNECT))
            self._command_transport.close()
        if self._data_transport is not None:
            self._data_transport.close()

    # --- session ------------------------------------------------------------------------------

    async def _exchange(self, reply_id: int, request: bytes, what: str):
        """Send ``request`` until the reply arrives (UDP may lose either), within the connect timeout."""
        loop = asyncio.get_running_loop()
        waiter = loop.create_future()
        self._waiting[reply_id] = waiter
        deadline = loop.time() + self._connect_timeout_s
        try:
            while (remaining := deadline - loop.time()) > 0:
                self._send(request)
                done, _ = await asyncio.wait({waiter}, timeout=min(0.25, remaining))
                if done:
                    return waiter.result()
        finally:
            self._waiting.pop(reply_id, None)
        raise DeviceError(f"NatNet server {self._server_host}:{self._command_port} did not answer {what} within "
                          f"{self._connect_timeout_s:g} s (is Motive running with streaming enabled, and "
                          f"the site's natnet right?)")

    async def _settle_version(self, info: ServerInfo, multicast: bool) -> None:
        server_version = tuple(info.natnet_version[:2])
        if server_version[0] not in SUPPORTED_MAJOR_VERSIONS:
            raise DeviceError(f"NatNet server version = {server_version[0]}.{server_version[1]}: this client "
                              f"decodes NatNet 3.x and 4.x (Motive 2.x and later)")
        wanted = self._requested_version
        if wanted is None or tuple(wanted) == server_version:
            return
        if multicast or server_version < (4, 0):
            log.warning("NatNet: cannot switch the stream to %d.%d (needs unicast and a 4.0+ server); "
                        "decoding the server's %d.%d", *wanted, *server_version)
            return
        result = await self._exchange(NAT_RESPONSE, encode_request(f"Bitstream,{wanted[0]}.{wanted[1]}"),
                                      "the Bitstream request")
        if result == 0:
            self._set_version(tuple(wanted))
        else:
            log.warning("NatNet: the server answered %r to Bitstream,%d.%d; decoding %d.%d",
                        result, *wanted, *server_version)

    def _set_version(self, version: tuple[int, int]) -> None:
        self._version = version
        self._stats.extra["natnet_version"] = f"{version[0]}.{version[1]}"
        if version not in TESTED_VERSIONS:
            log.warning("NatNet %d.%d has not been tested with this client (tested: %s)", *version,
                        ", ".join(f"{a}.{b}" for a, b in TESTED_VERSIONS))

    def _check_rigid_body(self, definitions: ModelDefinitions) -> None:
        known = definitions.rigid_body_ids()
        listing = ", ".join(f"{name!r} (id {body_id})" for name, body_id in known.items()) or "none"
        if self._rigid_body_id is None:
            raise DeviceError(f"hardware.natnet_rigid_body = {self._rigid_body_name!r}: Motive streams no rigid "
                              f"body of that name (it streams: {listing})")
        if self._rigid_body_id not in known.values():
            raise DeviceError(f"hardware.natnet_rigid_body = {self._rigid_body_id}: Motive streams no rigid "
                              f"body with that id (it streams: {listing})")

    async def _keep_alive(self) -> None:
        keepalive = encode_message(NAT_KEEPALIVE)
        while True:
            await asyncio.sleep(self._keepalive_period_s)
            self._send(keepalive)
            self._stats.extra["keepalives_sent"] += 1

    def _send(self, datagram: bytes) -> None:
        if self._command_transport is not None and not self._command_transport.is_closing():
            self._command_transport.sendto(datagram, (self._server_ip, self._command_port))

    def _request_model_definitions(self) -> None:
        """Ask again after Motive flags a model change; at most twice a second."""
        now = time.monotonic()
        if now - self._modeldef_requested_at >= 0.5:
            self._modeldef_requested_at = now
            self._send(encode_message(NAT_REQUEST_MODELDEF))

    # --- receiving ----------------------------------------------------------------------------

    def handle_datagram(self, data: bytes, addr: tuple) -> None:
        """Everything the sockets receive comes here. It never raises; bad input is counted."""
        receive_s = self._clock()
        self._stats.extra["datagrams"] += 1
        try:
            if self._server_ip is not None and addr[0] != self._server_ip:
                raise PacketRejected("foreign_source", f"datagram from {addr[0]}: only the server "
                                                       f"{self._server_ip} is listened to")
            message_id, start, end = decode_header(data)
            if message_id == NAT_FRAMEOFDATA:
                self._on_frame(data, start, end, receive_s)
            elif message_id == NAT_SERVERINFO and (self._server_info is None or NAT_SERVERINFO in self._waiting):
                self._on_server_info(decode_server_info(data, start, end))
            elif message_id == NAT_MODELDEF and self._version is not None:
                self._on_model_definitions(decode_model_definitions(data, start, end, self._version))
            elif message_id == NAT_RESPONSE and NAT_RESPONSE in self._waiting:
                self._stats.extra["other_messages"] += 1
                self._resolve(NAT_RESPONSE, decode_response(data, start, end))
            else:
                self._stats.extra["other_messages"] += 1
        except PacketRejected as exc:
            self._reject(exc)
        except Exception as exc:  # the last line of defence: a receiver that dies stops the mocap stream
            log.exception("NatNet decoder fault on a %d-byte datagram", len(data))
            self._reject(PacketRejected("decoder_fault", repr(exc)))

    def _resolve(self, message_id: int, value: object) -> None:
        waiter = self._waiting.get(message_id)
        if waiter is not None and not waiter.done():
            waiter.set_result(value)

    def _reject(self, exc: PacketRejected) -> None:
        self._stats.rejected += 1
        reasons = self._stats.extra["rejected_reasons"]
        if exc.reason not in reasons:
            log.warning("%s (further ones are only counted)", exc)
        reasons[exc.reason] = reasons.get(exc.reason, 0) + 1

    def _on_server_info(self, info: ServerInfo) -> None:
        self._stats.extra["other_messages"] += 1
        self._server_info = info
        if info.natnet_version[0] in SUPPORTED_MAJOR_VERSIONS:
            self._set_version(tuple(info.natnet_version[:2]))
        self._resolve(NAT_SERVERINFO, info)

    def _on_model_definitions(self, definitions: ModelDefinitions) -> None:
        self._stats.extra["other_messages"] += 1
        self._model_definitions = definitions
        if self._rigid_body_name is not None:
            resolved = definitions.rigid_body_ids().get(self._rigid_body_name)
            if resolved != self._rigid_body_id:
                log.info("NatNet: rigid body %r is id %s", self._rigid_body_name, resolved)
            self._rigid_body_id = resolved
        self._resolve(NAT_MODELDEF, definitions)

    def _on_frame(self, data: bytes, start: int, end: int, receive_s: float) -> None:
        if self._version is None:
            raise PacketRejected("no_session", "NAT_FRAMEOFDATA before the server info")
        frame = decode_frame(data, start, end, self._version)
        body = frame.rigid_body(self._rigid_body_id) if self._rigid_body_id is not None else None
        if body is not None:
            self._check_unique(frame, body.id)
        tracked = body is not None and body.tracking_valid
        if tracked:
            self._check_body(body)
            latency_s, software_s = self._latency(frame)
        gap = self._sequence_gap(frame.frame_number)

        # The frame is accepted: counters and the published sample change only from here on.
        extra = self._stats.extra
        self._stats.received += 1
        if gap is None:
            extra["sequence_restarts"] += 1
        else:
            self._stats.dropped += gap
        self._last_frame_number = frame.frame_number
        if frame.models_changed:
            self._request_model_definitions()
        if body is None:
            extra["body_missing"] += 1
        elif not tracked:
            extra["untracked"] += 1
        elif body.mean_error_m > self._max_mean_error_m:
            extra["poor_quality"] += 1
        elif self._latest is not None and not receive_s - latency_s > self._latest.t_s:
            extra["time_not_increasing"] += 1
        else:
            extra["last_latency_s"], extra["last_software_latency_s"] = latency_s, software_s
            pos_enu_m, q_wxyz = frames.motive_to_enu(np.array(body.pos_motive_m), np.array(body.q_motive_xyzw),
                                                     self._up_axis)
            self._latest = PoseSample(t_s=receive_s - latency_s, pos_enu_m=pos_enu_m, q_wxyz=q_wxyz,
                                      tracking_valid=True, latency_s=latency_s, frame_number=frame.frame_number)
            extra["samples"] += 1

    @staticmethod
    def _check_unique(frame: MocapFrame, body_id: int) -> None:
        copies = sum(1 for body in frame.rigid_bodies if body.id == body_id)
        if copies > 1:
            raise PacketRejected("ambiguous_body", f"frame {frame.frame_number} holds rigid body {body_id} "
                                                   f"{copies} times: which one is the vehicle is unknown")

    @staticmethod
    def _check_body(body: RigidBodyRecord) -> None:
        values = body.pos_motive_m + body.q_motive_xyzw + (body.mean_error_m,)
        if not all(math.isfinite(v) for v in values):
            raise PacketRejected("non_finite", f"rigid body {body.id} pose = {values}: must be finite")
        if any(abs(v) > MAX_ABS_POSITION_M for v in body.pos_motive_m):
            raise PacketRejected("out_of_range", f"rigid body {body.id} position = {body.pos_motive_m} m: "
                                                 f"each coordinate must be within ±{MAX_ABS_POSITION_M:g} m")
        norm = math.sqrt(sum(v * v for v in body.q_motive_xyzw))
        if abs(norm - 1.0) > QUATERNION_NORM_TOLERANCE:
            raise PacketRejected("bad_quaternion", f"rigid body {body.id} |q| = {norm:.6g}: must be within "
                                                   f"1 ± {QUATERNION_NORM_TOLERANCE}")
        if body.mean_error_m < 0:
            raise PacketRejected("out_of_range", f"rigid body {body.id} mean error = {body.mean_error_m} m: "
                                                 "must be ≥ 0")

    def _latency(self, frame: MocapFrame) -> tuple[float, float | None]:
        """(latency to publish, Motive's software part) from the stamps; the fixed allowance without them."""
        frequency_hz = self._server_info.clock_frequency_hz if self._server_info is not None else 0
        mid, received, transmit = (frame.camera_mid_exposure_ticks, frame.camera_data_received_ticks,
                                   frame.transmit_ticks)
        if frequency_hz <= 0 or mid == 0 or transmit == 0:
            return self._latency_without_stamps_s + self._network_latency_s, None
        if transmit < mid or (received != 0 and not mid <= received <= transmit):
            raise PacketRejected("bad_timestamps", f"frame {frame.frame_number} stamps mid-exposure = {mid}, "
                                                   f"data received = {received}, transmit = {transmit}: must "
                                                   "come in that order")
        to_transmit_s = (transmit - mid) / frequency_hz
        if to_transmit_s > MAX_LATENCY_S:
            raise PacketRejected("bad_timestamps", f"frame {frame.frame_number} camera-to-transmit latency = "
                                                   f"{to_transmit_s:.6g} s: must be ≤ {MAX_LATENCY_S:g} s")
        software_s = (transmit - received) / frequency_hz if received != 0 else None
        return to_transmit_s + self._network_latency_s, software_s

    def _sequence_gap(self, frame_number: int) -> int | None:
        """Frames missed before this one, or None for a restart; PacketRejected if repeated, late or
        an unconfirmed restart."""
        last = self._last_frame_number
        if last is None:
            return 0
        step = frame_number - last
        if 0 < step <= SEQUENCE_RESTART_FRAMES:
            self._restart_candidate = None
            return step - 1
        if -SEQUENCE_RESTART_FRAMES <= step <= 0:
            raise PacketRejected("out_of_order", f"frame number = {frame_number}: must exceed the last "
                                                 f"accepted {last}")
        # far from the last, either way: Motive restarted or resumed, or a stray packet
        candidate = self._restart_candidate
        follows = candidate is not None and 0 < frame_number - candidate[0] <= SEQUENCE_RESTART_FRAMES
        seen = candidate[1] + 1 if follows else 1
        if seen < RESTART_CONFIRM_FRAMES:
            self._restart_candidate = (frame_number, seen)
            raise PacketRejected("restart_unconfirmed", f"frame number = {frame_number}: {abs(step)} from the last "
                                                        f"accepted {last}; a restart needs {RESTART_CONFIRM_FRAMES} "
                                                        f"consecutive such frames, this is {seen}")
        self._restart_candidate = None
        return None


def _is_ipv4(text: str) -> bool:
    try:
        ipaddress.IPv4Address(text)
    except ValueError:
        return False
    return True

