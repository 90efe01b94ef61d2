"""The arm's two Dynamixel XM430-W210-T servos: the ArmActuator port over dynamixel_sdk.

Facts used here are condensed in reference/dynamixel-xm430.md; numbers are tagged SRC (e-Manual,
SDK source), DER or ASM.

Bus thread. Every SDK call blocks, so all of them run in one dedicated thread that owns the port.
``submit()`` stores the newest goal and wakes the thread; each cycle is one GroupSyncWrite of the
goals plus one sync read (or Fast Sync Read) of addresses 124–135 — Present PWM, Current,
Velocity, Position — and ``latest()`` returns the newest :class:`JointState`. A cycle runs only
for a fresh goal: when the application stops submitting, the bus falls silent and the servos'
Bus Watchdog stops them (reads would otherwise keep it petted: any instruction resets it). Before
the first goal the thread polls the state at ``IDLE_POLL_HZ``. After a silence longer than the
watchdog period the next cycle re-arms a tripped watchdog (98 := 0, then the setting).

A lost port (an OSError or SerialException: the adapter unplugged, its descriptor gone) or any
other exception out of a cycle does not end the thread (``bus_thread.BusThread``). It logs an
event, sets ``fault`` (a :class:`DeviceFault`, which the application turns into a failsafe
reason; ``latest()`` meanwhile ages), closes the port and reopens it with a backoff from
``reconnect.RECONNECT_FIRST_S`` doubling to ``RECONNECT_MAX_S``, pings and re-configures both
servos (a brown-out resets their RAM: torque, watchdog, goals) and resumes, counting ``faults``,
``reconnect_attempts`` and ``reconnects`` in ``stats.extra``. Goals from before the loss are
dropped: the servos come back holding zero current (current mode) or their present angle
(position mode) until the next ``submit()``.

SDK pitfalls handled [SRC: reference §6]: the port's read timeout is set to 2 ms after opening
(the SDK polls a non-blocking port in a tight loop, 100 % of a core); timeouts run on the
monotonic clock (the SDK uses wall time); the latency allowance of the packet timeout follows the
adapter's measured USB latency timer (sysfs) instead of a fixed 16 ms; ``getData`` is unsigned,
so values are sign-converted here; one silent servo fails the whole group read, and the cycle
after a failure is discarded because a late reply can be taken for a fresh one.

Conversions: α = direction · (counts − zero_offset) · 2π/4096 per joint (``JointsConfig``);
velocity 0.229 rpm and current 2.69 mA per unit [SRC]. Goals are clamped in software as well:
current to ``current_limit_a`` and, in current mode where the servo's position limits do not
apply, a restoring wall beyond each joint limit; goal angles to the joint limits.

Hardware errors. A status with the Alert bit (0x80) makes the driver read Hardware Error Status
(70) and report it in ``JointState.hardware_error``. A Shutdown fault has already switched that
servo's torque off. In position mode the driver then holds every joint at its present angle; in
current mode it keeps passing the controller's currents (the control law is what holds the
healthy link; zero current would drop it) and the application's safety layer lands. A reboot is
never automatic: :meth:`DynamixelArm.reboot_faulted`, for an arm resting on its support, reboots
only faulted servos and only for input voltage (back within the limits), electrical shock and
overload, and for overheating once the servo has cooled ``COOL_MARGIN_C`` below its limit; a motor
encoder fault is a hardware defect and is refused.
"""

from __future__ import annotations

import asyncio
import collections
import logging
import math
import os
import termios
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from dynamixel_sdk import COMM_SUCCESS, GroupSyncRead, GroupSyncWrite, PacketHandler, PortHandler

from companion.config import HardwareConfig, JointsConfig
from companion.errors import DeviceError, InputRejected, field_error
from companion.ports import LinkStats
from companion.types import DeviceFault, JointCommand, JointMode, JointState
from companion.validation import submitted_joint_goal

from .bus_thread import BusThread

log = logging.getLogger(__name__)

# --- the XM430-W210-T [SRC: e-Manual control table, reference §1 and §3] --------------------------

MODEL_XM430_W210 = 1030
MIN_WATCHDOG_FIRMWARE = 38
ADDR_MODEL_NUMBER, ADDR_FIRMWARE = 0, 6
ADDR_RETURN_DELAY, ADDR_DRIVE_MODE, ADDR_OPERATING_MODE = 9, 10, 11
ADDR_TEMPERATURE_LIMIT, ADDR_MAX_VOLTAGE, ADDR_MIN_VOLTAGE = 31, 32, 34
ADDR_CURRENT_LIMIT, ADDR_MAX_POSITION, ADDR_MIN_POSITION = 38, 48, 52
ADDR_TORQUE_ENABLE, ADDR_STATUS_RETURN_LEVEL, ADDR_HARDWARE_ERROR = 64, 68, 70
ADDR_BUS_WATCHDOG, ADDR_GOAL_CURRENT, ADDR_GOAL_POSITION = 98, 102, 116
ADDR_PRESENT_BLOCK, LEN_PRESENT_BLOCK = 124, 12  # PWM (2), current (2), velocity (4), position (4)
ADDR_INPUT_VOLTAGE, ADDR_TEMPERATURE = 144, 146
MODE_CURRENT, MODE_POSITION = 0, 3
WATCHDOG_TRIPPED = 0xFF
POSITION_RANGE_COUNTS = (0, 4095)  # position mode is single-turn
MAX_CURRENT_LIMIT_UNITS = 1193

CURRENT_UNIT_A = 0.00269  # SRC
VELOCITY_UNIT_RAD_S = 0.229 * 2.0 * math.pi / 60.0  # SRC
POSITION_UNIT_RAD = 2.0 * math.pi / 4096.0  # SRC
WATCHDOG_UNIT_S = 0.020  # SRC

HW_INPUT_VOLTAGE, HW_OVERHEATING, HW_MOTOR_ENCODER, HW_ELECTRICAL_SHOCK, HW_OVERLOAD = 0x01, 0x04, 0x08, 0x10, 0x20
HW_ERROR_NAMES = {HW_INPUT_VOLTAGE: "input voltage", HW_OVERHEATING: "overheating", HW_MOTOR_ENCODER: "motor encoder",
                  HW_ELECTRICAL_SHOCK: "electrical shock", HW_OVERLOAD: "overload"}
REBOOTABLE = HW_INPUT_VOLTAGE | HW_ELECTRICAL_SHOCK | HW_OVERLOAD | HW_OVERHEATING
ALERT_BIT = 0x80
COOL_MARGIN_C = 10  # ASM: an overheated servo is rebooted only this far below its limit

# --- driver tuning [ASM] -----------------------------------------------------------------------

SERIAL_READ_TIMEOUT_S = 0.002  # reference §6.5: 2–5 ms tames the SDK's busy wait
MIN_SDK_LATENCY_MS = 2.0  # reference §8: 1–2 with the latency timer at 1 ms
IDLE_POLL_HZ = 50.0
LIMIT_WALL_A_PER_RAD = 10.0  # restoring current per rad beyond a joint limit (≈ 13 N·m/rad)
LIMIT_WALL_A_S_PER_RAD = 0.5
REBOOT_ANSWER_TIMEOUT_S = 1.0
MAX_PLAUSIBLE_SPEED_UNITS = 2048  # twice the Velocity Limit range: beyond is a corrupt reply
MAX_PWM_UNITS = 885  # SRC: PWM Limit range
MAX_MULTI_TURN_COUNTS = 256 * 4096  # SRC: ±256 turns in extended position mode


def _signed(value: int, bits: int) -> int:
    return value - (1 << bits) if value & (1 << (bits - 1)) else value


def hardware_error_text(bits: int) -> str:
    names = [name for bit, name in HW_ERROR_NAMES.items() if bits & bit]
    return ", ".join(names) if names else "none"


# --- conversions (pure) ------------------------------------------------------------------------

@dataclass(frozen=True)
class ServoReading:
    """One servo's present block, sign-converted, and the error byte of its status."""

    dxl_id: int
    pwm_units: int
    current_units: int
    velocity_units: int
    position_counts: int
    error: int

    @property
    def alert(self) -> bool:
        return bool(self.error & ALERT_BIT)


def decode_present_block(dxl_id: int, data: bytes, error: int) -> ServoReading:
    """Addresses 124–135 as received (little-endian, signed) [SRC: control table]."""
    if len(data) != LEN_PRESENT_BLOCK:
        raise InputRejected(f"servo {dxl_id} present block = {len(data)} bytes: must be {LEN_PRESENT_BLOCK}")
    return ServoReading(dxl_id,
                        _signed(int.from_bytes(data[0:2], "little"), 16),
                        _signed(int.from_bytes(data[2:4], "little"), 16),
                        _signed(int.from_bytes(data[4:8], "little"), 32),
                        _signed(int.from_bytes(data[8:12], "little"), 32),
                        error)


@dataclass(frozen=True)
class JointCalibration:
    zero_offset_counts: float
    direction: float

    def alpha_rad(self, counts: float) -> float:
        return self.direction * (counts - self.zero_offset_counts) * POSITION_UNIT_RAD

    def counts(self, alpha_rad: float) -> int:
        return int(round(self.zero_offset_counts + self.direction * alpha_rad / POSITION_UNIT_RAD))

    def dalpha_rad_s(self, velocity_units: float) -> float:
        return self.direction * velocity_units * VELOCITY_UNIT_RAD_S

    def current_a(self, current_units: float) -> float:
        return self.direction * current_units * CURRENT_UNIT_A

    def current_units(self, current_a: float) -> int:
        return int(round(self.direction * current_a / CURRENT_UNIT_A))


def joint_calibrations(joints: JointsConfig) -> tuple[JointCalibration, ...]:
    return tuple(JointCalibration(o, d) for o, d in zip(joints.zero_offset_counts, joints.direction))


def limited_current_a(alpha_rad: float, dalpha_rad_s: float, goal_a: float, limits_rad: tuple[float, float],
                      current_limit_a: float) -> float:
    """The goal current with the joint limits enforced: beyond a limit, nothing pushes further
    out than a restoring wall (spring + damper) would."""
    lo, hi = limits_rad
    if alpha_rad > hi:
        goal_a = min(goal_a, -LIMIT_WALL_A_PER_RAD * (alpha_rad - hi) - LIMIT_WALL_A_S_PER_RAD * dalpha_rad_s)
    elif alpha_rad < lo:
        goal_a = max(goal_a, -LIMIT_WALL_A_PER_RAD * (alpha_rad - lo) - LIMIT_WALL_A_S_PER_RAD * dalpha_rad_s)
    return max(-current_limit_a, min(current_limit_a, goal_a))


def parse_ids(hw: HardwareConfig) -> tuple[int, int]:
    ids = []
    for i, text in enumerate(hw.dynamixel_ids):
        try:
            value = int(text)
        except ValueError:
            raise field_error(f"hardware.dynamixel_ids[{i}]", text, "must be a servo id 0–252") from None
        if not 0 <= value <= 252:
            raise field_error(f"hardware.dynamixel_ids[{i}]", text, "must be a servo id 0–252")
        ids.append(value)
    if len(ids) != 2 or ids[0] == ids[1]:
        raise field_error("hardware.dynamixel_ids", hw.dynamixel_ids, "must be two different ids (joint 1, joint 2)")
    return ids[0], ids[1]


def usb_latency_timer_ms(port_name: str) -> int | None:
    """The FTDI latency timer of a USB serial port (sysfs), None for anything else (a pty, a UART)."""
    device = os.path.basename(os.path.realpath(port_name))
    for candidate in (Path("/sys/bus/usb-serial/devices") / device / "latency_timer",
                      Path("/sys/class/tty") / device / "device" / "latency_timer"):
        try:
            return int(candidate.read_text().strip())
        except (OSError, ValueError):
            continue
    return None


# --- the blocking bus ------------------------------------------------------------------------

class MonotonicPortHandler(PortHandler):
    """dynamixel_sdk's port with monotonic timeouts and a per-port latency allowance."""

    def __init__(self, port_name: str, latency_ms: float):
        super().__init__(port_name)
        self.latency_ms = latency_ms

    def getCurrentTime(self) -> float:  # noqa: N802 (SDK name)
        return time.monotonic() * 1000.0

    def setPacketTimeout(self, packet_length: int) -> None:  # noqa: N802
        self.packet_start_time = self.getCurrentTime()
        self.packet_timeout = self.tx_time_per_byte * packet_length + 2.0 * self.latency_ms + 2.0


class Xm430Bus:
    """Blocking Protocol 2.0 access to the arm's servos; use it from one thread only."""

    def __init__(self, port_name: str, baud: int, ids: tuple[int, ...], *, fast_sync_read: bool = False,
                 port: PortHandler | None = None):
        self.port_name = port_name
        self.baud = baud
        self.ids = tuple(ids)
        self.fast_sync_read = fast_sync_read
        self.usb_latency_ms = usb_latency_timer_ms(port_name)
        sdk_latency = 16.0 if self.usb_latency_ms is None else max(MIN_SDK_LATENCY_MS, float(self.usb_latency_ms))
        self.port = port if port is not None else MonotonicPortHandler(port_name, sdk_latency)
        self.ph = PacketHandler(2.0)
        self.failures = 0
        self._present = GroupSyncRead(self.port, self.ph, ADDR_PRESENT_BLOCK, LEN_PRESENT_BLOCK)
        for i in self.ids:
            self._present.addParam(i)

    @property
    def sdk_latency_ms(self) -> float | None:
        return getattr(self.port, "latency_ms", None)

    def open(self) -> None:
        try:
            ok = self.port.setBaudRate(self.baud)
        except Exception as exc:  # pyserial raises SerialException / OSError
            raise DeviceError(f"dynamixel = {self.port_name!r}: cannot open ({exc})") from None
        if not ok:
            raise DeviceError(f"hardware.dynamixel_baud = {self.baud}: not a rate dynamixel_sdk can set "
                              "(its whitelist stops at 4 Mbps)")
        self.port.ser.timeout = SERIAL_READ_TIMEOUT_S
        self.port.is_using = False  # left set by a transaction an exception cut short: every packet would be "busy"

    def close(self) -> None:
        if self.port.is_open:
            try:
                self.port.ser.flush()  # the last sync write has no reply: let it leave first
            except (OSError, termios.error):  # SerialException too, and tcdrain's EIO: a port that vanished cannot be flushed
                pass
            try:
                self.port.closePort()
            except OSError:  # ... nor closed cleanly; the next open makes a new one
                self.port.is_open = False

    def _check(self, what: str, dxl_id: int, result: int, error: int) -> None:
        if result != COMM_SUCCESS:
            raise DeviceError(f"servo {dxl_id} on {self.port_name}: {what}: {self.ph.getTxRxResult(result)} "
                              "(check power, wiring, hardware.dynamixel_baud and the id)")
        if error & ~ALERT_BIT:
            raise DeviceError(f"servo {dxl_id}: {what}: {self.ph.getRxPacketError(error)} (error {error & 0x7F})")

    def ping(self, dxl_id: int) -> int:
        model, result, error = self.ph.ping(self.port, dxl_id)
        self._check("ping", dxl_id, result, error)
        return model

    def read(self, dxl_id: int, addr: int, size: int) -> int:
        reader = {1: self.ph.read1ByteTxRx, 2: self.ph.read2ByteTxRx, 4: self.ph.read4ByteTxRx}[size]
        value, result, error = reader(self.port, dxl_id, addr)
        self._check(f"read address {addr}", dxl_id, result, error)
        return value

    def write(self, dxl_id: int, addr: int, size: int, value: int) -> None:
        writer = {1: self.ph.write1ByteTxRx, 2: self.ph.write2ByteTxRx, 4: self.ph.write4ByteTxRx}[size]
        result, error = writer(self.port, dxl_id, addr, int(value) & ((1 << (8 * size)) - 1))
        self._check(f"write address {addr} = {value}", dxl_id, result, error)

    def reboot(self, dxl_id: int) -> None:
        result, error = self.ph.reboot(self.port, dxl_id)
        self._check("reboot", dxl_id, result, error)

    def sync_write(self, addr: int, size: int, values: dict[int, int]) -> None:
        group = GroupSyncWrite(self.port, self.ph, addr, size)
        for dxl_id, value in values.items():
            group.addParam(dxl_id, list((int(value) & ((1 << (8 * size)) - 1)).to_bytes(size, "little")))
        result = group.txPacket()
        if result != COMM_SUCCESS:
            raise DeviceError(f"sync write to address {addr} on {self.port_name}: {self.ph.getTxRxResult(result)}")

    def read_present(self) -> dict[int, ServoReading] | None:
        """One sync read of the present block of every servo; None when any reply failed."""
        try:
            readings = self._fast_read() if self.fast_sync_read else self._sync_read()
        except InputRejected:
            readings = None
        if readings is None:
            self.failures += 1
        return readings

    def _sync_read(self) -> dict[int, ServoReading] | None:
        if self._present.txPacket() != COMM_SUCCESS:
            return None
        out = {}
        for dxl_id in self.ids:  # readRx keeps each status's error byte, which the group read drops
            data, result, error = self.ph.readRx(self.port, dxl_id, LEN_PRESENT_BLOCK)
            if result != COMM_SUCCESS or error & ~ALERT_BIT:  # an instruction error: no valid data
                return None
            out[dxl_id] = decode_present_block(dxl_id, bytes(data), error)
        return out

    def _fast_read(self) -> dict[int, ServoReading] | None:
        """Fast Sync Read: one packet of blocks ERR ID DATA CRC. The SDK checks only the final
        CRC; every block's running CRC is checked here as well."""
        if self._present.fastSyncReadTxPacket() != COMM_SUCCESS:
            return None
        block = LEN_PRESENT_BLOCK + 4
        data, result, _ = self.ph.fastSyncReadRx(self.port, 0xFE, block * len(self.ids))
        if result != COMM_SUCCESS or len(data) != block * len(self.ids):
            return None
        length = 1 + block * len(self.ids)
        packet = [0xFF, 0xFF, 0xFD, 0x00, 0xFE, length & 0xFF, length >> 8, 0x55] + list(data)
        out = {}
        for k, dxl_id in enumerate(self.ids):
            start = 8 + k * block
            end = start + block
            crc = packet[end - 2] | (packet[end - 1] << 8)
            if self.ph.updateCRC(0, packet, end - 2) != crc or packet[start + 1] != dxl_id or packet[start] & ~ALERT_BIT:
                return None
            out[dxl_id] = decode_present_block(dxl_id, bytes(packet[start + 2:end - 2]), packet[start])
        return out


# --- the port --------------------------------------------------------------------------------

class DynamixelArm:
    """ArmActuator over two XM430-W210-T on Protocol 2.0 (ids ``hardware.dynamixel_ids``)."""

    def __init__(self, joints: JointsConfig, hw: HardwareConfig, port: str, *,
                 clock: Callable[[], float] = time.monotonic, bus: Xm430Bus | None = None):
        self.joints = joints
        self.hw = hw
        self.ids = parse_ids(hw)
        self.mode = JointMode.CURRENT if joints.mode == "current" else JointMode.POSITION
        self.calibration = joint_calibrations(joints)
        self.limits_rad = (tuple(joints.alpha1_limits_rad), tuple(joints.alpha2_limits_rad))
        self._clock = clock
        self.bus = bus if bus is not None else Xm430Bus(port, hw.dynamixel_baud, self.ids,
                                                          fast_sync_read=hw.dynamixel_fast_sync_read)
        self._watchdog_units = max(1, min(127, round(hw.dynamixel_watchdog_s / WATCHDOG_UNIT_S)))
        self._stats = LinkStats(extra={"cycles": 0, "watchdog_rearms": 0, "discarded_after_failure": 0,
                                       "hardware_error": {i: 0 for i in self.ids}, "events": collections.deque(maxlen=20),
                                       "faults": 0, "reconnect_attempts": 0, "reconnects": 0})
        self._latest: JointState | None = None
        self._pending: np.ndarray | None = None
        self._commanded = False
        self._hold_rad: np.ndarray | None = None
        self._lock = threading.Lock()
        self._bus_lock = threading.Lock()
        self._discard_next = False
        self._last_traffic_s = 0.0
        self._bus_thread = BusThread(
            "dynamixel-bus", device="arm", where=f"bus on {self.bus.port_name}", port_errors=(OSError,),
            open_and_configure=self._open_and_configure, release=self.bus.close, serve=self._serve,
            reopen=self._reopen, reconfigured="servos re-configured", stats=self._stats, event=self._event,
            clock=clock)

    # --- lifecycle ---

    async def start(self) -> None:
        await self._bus_thread.start()

    async def close(self) -> None:
        """Stop the bus thread, leave both servos holding their present angle, close the port."""
        if self._bus_thread.closed:
            return
        was_running = await self._bus_thread.close()
        if was_running:
            await asyncio.to_thread(self._hold_and_release)
        else:
            await asyncio.to_thread(self.bus.close)

    async def __aenter__(self) -> "DynamixelArm":
        await self.start()
        return self

    async def __aexit__(self, *exc) -> None:
        await self.close()

    # --- the port API ---

    def submit(self, command: JointCommand) -> None:
        goal = submitted_joint_goal(command, self.mode, running=self._bus_thread.running, stats=self._stats)
        if goal is None:
            return
        with self._lock:
            self._pending = goal
        self._stats.received += 1
        self._bus_thread.wake.set()

    def latest(self) -> JointState | None:
        return self._latest

    @property
    def fault(self) -> DeviceFault | None:
        return self._bus_thread.fault

    @property
    def stats(self) -> LinkStats:
        return self._stats

    async def reboot_faulted(self) -> dict[int, str]:
        """Reboot the faulted servos whose error allows it (see the module docstring) and bring
        them back into service. Call it only with the arm resting on its support."""
        return await asyncio.to_thread(self._reboot_faulted)

    # --- configuration (bus thread or start) ---

    def _event(self, text: str) -> None:
        log.warning("arm: %s", text)
        self._stats.extra["events"].append(text)

    def _open_and_configure(self) -> None:
        bus = self.bus
        bus.open()
        self._stats.extra["usb_latency_timer_ms"] = bus.usb_latency_ms
        self._stats.extra["sdk_latency_ms"] = bus.sdk_latency_ms
        if bus.usb_latency_ms is not None and bus.usb_latency_ms > 2:
            self._event(f"USB latency timer of {bus.port_name} is {bus.usb_latency_ms} ms: install "
                        "systemd/99-aerograsp.rules to set it to 1 ms (each read waits that long)")
        for dxl_id in self.ids:
            model = bus.ping(dxl_id)
            if model != MODEL_XM430_W210:
                raise DeviceError(f"servo {dxl_id}: model number {model}, expected {MODEL_XM430_W210} (XM430-W210-T)")
            firmware = bus.read(dxl_id, ADDR_FIRMWARE, 1)
            if firmware < MIN_WATCHDOG_FIRMWARE:
                raise DeviceError(f"servo {dxl_id}: firmware {firmware} has no Bus Watchdog (needs ≥ {MIN_WATCHDOG_FIRMWARE})")
        for k, dxl_id in enumerate(self.ids):
            self._configure(k, dxl_id)
        readings = bus.read_present()
        if readings is None:
            raise DeviceError(f"arm on {bus.port_name}: the first sync read of both servos failed")
        self._publish(readings)
        self._last_traffic_s = time.monotonic()

    def _position_limit_counts(self, k: int) -> tuple[int, int]:
        cal = self.calibration[k]
        a, b = sorted((cal.counts(self.limits_rad[k][0]), cal.counts(self.limits_rad[k][1])))
        lo, hi = POSITION_RANGE_COUNTS
        if a < lo or b > hi:
            raise field_error(f"joints.alpha{k + 1}_limits_rad", self.limits_rad[k],
                              f"map to servo counts {a}..{b}, outside {lo}..{hi} of position mode (check joints.zero_offset_counts)")
        return a, b

    def _configure(self, k: int, dxl_id: int) -> None:
        bus = self.bus
        error = bus.read(dxl_id, ADDR_HARDWARE_ERROR, 1)
        self._stats.extra["hardware_error"][dxl_id] = error
        if error:
            self._event(f"servo {dxl_id} reports hardware error {error:#04x} ({hardware_error_text(error)}); torque stays off")
        bus.write(dxl_id, ADDR_TORQUE_ENABLE, 1, 0)
        bus.write(dxl_id, ADDR_RETURN_DELAY, 1, 0)
        bus.write(dxl_id, ADDR_DRIVE_MODE, 1, 0)
        bus.write(dxl_id, ADDR_OPERATING_MODE, 1, MODE_CURRENT if self.mode is JointMode.CURRENT else MODE_POSITION)
        bus.write(dxl_id, ADDR_CURRENT_LIMIT, 2,
                  min(MAX_CURRENT_LIMIT_UNITS, round(self.joints.current_limit_a / CURRENT_UNIT_A)))
        if self.mode is JointMode.POSITION:
            lo, hi = self._position_limit_counts(k)
            bus.write(dxl_id, ADDR_MIN_POSITION, 4, lo)
            bus.write(dxl_id, ADDR_MAX_POSITION, 4, hi)
        bus.write(dxl_id, ADDR_STATUS_RETURN_LEVEL, 1, 2)
        bus.write(dxl_id, ADDR_BUS_WATCHDOG, 1, 0)
        bus.write(dxl_id, ADDR_BUS_WATCHDOG, 1, self._watchdog_units)
        if self.mode is JointMode.CURRENT:
            bus.write(dxl_id, ADDR_GOAL_CURRENT, 2, 0)
        else:
            bus.write(dxl_id, ADDR_GOAL_POSITION, 4, _signed(bus.read(dxl_id, ADDR_PRESENT_BLOCK + 8, 4), 32))
        bus.write(dxl_id, ADDR_TORQUE_ENABLE, 1, 1)
        expected_mode = MODE_CURRENT if self.mode is JointMode.CURRENT else MODE_POSITION
        if bus.read(dxl_id, ADDR_OPERATING_MODE, 1) != expected_mode or bus.read(dxl_id, ADDR_RETURN_DELAY, 1) != 0:
            raise DeviceError(f"servo {dxl_id}: configuration did not read back (operating mode, return delay)")

    # --- the bus thread ---

    def _serve(self) -> None:
        idle_s = 1.0 / IDLE_POLL_HZ
        stop, wake = self._bus_thread.stop, self._bus_thread.wake
        while not stop.is_set():
            wake.wait(timeout=idle_s)
            wake.clear()
            if stop.is_set():
                break
            with self._lock:
                goal, self._pending = self._pending, None
            if goal is None and self._commanded:
                continue  # no fresh goal: silence, so that the watchdog can act
            with self._bus_lock:
                try:
                    self._cycle(goal)
                except DeviceError as exc:
                    self._stats.dropped += 1
                    self._discard_next = True
                    self._event(str(exc))

    def _reopen(self) -> None:
        """One reconnect attempt after the bus was lost: close the port, reopen and re-configure."""
        with self._bus_lock:
            self.bus.close()
            with self._lock:
                self._pending = None  # a goal from before the loss is not what the servos should do now
            self._commanded = False
            self._discard_next = False
            self._open_and_configure()

    def _cycle(self, goal: np.ndarray | None) -> None:
        bus = self.bus
        now = time.monotonic()
        if goal is not None:
            if self._commanded and now - self._last_traffic_s > self.hw.dynamixel_watchdog_s:
                self._rearm_watchdogs()
            self._commanded = True
            self._write_goals(goal)
        readings = bus.read_present()
        self._last_traffic_s = time.monotonic()
        self._stats.extra["cycles"] += 1
        if readings is None:
            self._stats.dropped += 1
            self._discard_next = True
            return
        if self._discard_next:
            self._discard_next = False
            self._stats.extra["discarded_after_failure"] += 1
            return
        self._publish(readings)

    def _rearm_watchdogs(self) -> None:
        for dxl_id in self.ids:
            if self.bus.read(dxl_id, ADDR_BUS_WATCHDOG, 1) == WATCHDOG_TRIPPED:
                self.bus.write(dxl_id, ADDR_BUS_WATCHDOG, 1, 0)
                self.bus.write(dxl_id, ADDR_BUS_WATCHDOG, 1, self._watchdog_units)
                self._stats.extra["watchdog_rearms"] += 1
                self._event(f"servo {dxl_id}: bus watchdog had tripped (commands stopped > {self.hw.dynamixel_watchdog_s} s); re-armed")

    def _write_goals(self, goal: np.ndarray) -> None:
        state = self._latest
        if self.mode is JointMode.CURRENT:
            values = {}
            for k, dxl_id in enumerate(self.ids):
                current = float(goal[k])
                if state is not None:
                    current = limited_current_a(float(state.alpha_rad[k]), float(state.dalpha_rad_s[k]), current,
                                                self.limits_rad[k], self.joints.current_limit_a)
                else:
                    current = max(-self.joints.current_limit_a, min(self.joints.current_limit_a, current))
                values[dxl_id] = self.calibration[k].current_units(current)
            self.bus.sync_write(ADDR_GOAL_CURRENT, 2, values)
            return
        target = self._hold_rad if self._hold_rad is not None else goal
        values = {dxl_id: self.calibration[k].counts(min(max(float(target[k]), self.limits_rad[k][0]), self.limits_rad[k][1]))
                  for k, dxl_id in enumerate(self.ids)}
        self.bus.sync_write(ADDR_GOAL_POSITION, 4, values)

    @staticmethod
    def _plausible(r: ServoReading) -> bool:
        return (abs(r.velocity_units) <= MAX_PLAUSIBLE_SPEED_UNITS and abs(r.current_units) <= 2 * MAX_CURRENT_LIMIT_UNITS
                and abs(r.pwm_units) <= MAX_PWM_UNITS and abs(r.position_counts) <= MAX_MULTI_TURN_COUNTS)

    def _publish(self, readings: dict[int, ServoReading]) -> None:
        if not all(self._plausible(r) for r in readings.values()):
            self._stats.rejected += 1
            return
        errors = self._stats.extra["hardware_error"]
        for dxl_id, r in readings.items():
            if r.alert and not errors[dxl_id]:
                bits = self.bus.read(dxl_id, ADDR_HARDWARE_ERROR, 1)
                errors[dxl_id] = bits
                self._event(f"servo {dxl_id}: hardware error {bits:#04x} ({hardware_error_text(bits)}); "
                            + ("holding every joint at its present angle" if self.mode is JointMode.POSITION
                               else "torque off on that servo; land"))
            elif not r.alert:
                errors[dxl_id] = 0
        alpha = np.array([self.calibration[k].alpha_rad(readings[i].position_counts) for k, i in enumerate(self.ids)])
        if self.mode is JointMode.POSITION and any(errors.values()) and self._hold_rad is None:
            self._hold_rad = alpha.copy()
        self._latest = JointState(
            t_s=self._clock(),
            alpha_rad=alpha,
            dalpha_rad_s=np.array([self.calibration[k].dalpha_rad_s(readings[i].velocity_units) for k, i in enumerate(self.ids)]),
            current_a=np.array([self.calibration[k].current_a(readings[i].current_units) for k, i in enumerate(self.ids)]),
            hardware_error=(errors[self.ids[0]], errors[self.ids[1]]))

    # --- reboot and shutdown ---

    def _reboot_faulted(self) -> dict[int, str]:
        outcome: dict[int, str] = {}
        with self._bus_lock:
            bus = self.bus
            for k, dxl_id in enumerate(self.ids):
                bits = bus.read(dxl_id, ADDR_HARDWARE_ERROR, 1)
                if not bits:
                    continue
                refusal = self._reboot_refusal(dxl_id, bits)
                if refusal:
                    outcome[dxl_id] = "refused: " + refusal
                    self._event(f"servo {dxl_id}: reboot refused: {refusal}")
                    continue
                bus.reboot(dxl_id)
                deadline = time.monotonic() + REBOOT_ANSWER_TIMEOUT_S
                while True:
                    try:
                        bus.ping(dxl_id)
                        break
                    except DeviceError:
                        if time.monotonic() > deadline:
                            raise
                        time.sleep(0.01)
                self._configure(k, dxl_id)
                self._stats.extra["hardware_error"][dxl_id] = 0
                outcome[dxl_id] = f"rebooted after {hardware_error_text(bits)}"
                self._event(f"servo {dxl_id}: {outcome[dxl_id]}")
            if not any(self._stats.extra["hardware_error"].values()):
                self._hold_rad = None
            self._discard_next = True
        return outcome

    def _reboot_refusal(self, dxl_id: int, bits: int) -> str:
        bus = self.bus
        if bits & ~REBOOTABLE:
            return f"{hardware_error_text(bits)}: a motor encoder fault is a hardware defect"
        if bits & HW_OVERHEATING:
            temperature = bus.read(dxl_id, ADDR_TEMPERATURE, 1)
            limit = bus.read(dxl_id, ADDR_TEMPERATURE_LIMIT, 1)
            if temperature > limit - COOL_MARGIN_C:
                return f"overheated: {temperature} °C, reboot below {limit - COOL_MARGIN_C} °C"
        if bits & HW_INPUT_VOLTAGE:
            volts = bus.read(dxl_id, ADDR_INPUT_VOLTAGE, 2)
            lo, hi = bus.read(dxl_id, ADDR_MIN_VOLTAGE, 2), bus.read(dxl_id, ADDR_MAX_VOLTAGE, 2)
            if not lo <= volts <= hi:
                return f"input voltage {volts / 10:.1f} V outside {lo / 10:.1f}–{hi / 10:.1f} V"
        return ""

    def _hold_and_release(self) -> None:
        """Leave the servos in position mode at their present angle (a limp arm would drop),
        then close the port. In current mode the switch costs a few packets of torque off."""
        bus = self.bus
        try:
            with self._bus_lock:
                if self.mode is JointMode.CURRENT:
                    bus.sync_write(ADDR_GOAL_CURRENT, 2, {i: 0 for i in self.ids})
                    bus.sync_write(ADDR_TORQUE_ENABLE, 1, {i: 0 for i in self.ids})
                    bus.sync_write(ADDR_OPERATING_MODE, 1, {i: MODE_POSITION for i in self.ids})
                readings = bus.read_present()
                if readings is not None:
                    bus.sync_write(ADDR_GOAL_POSITION, 4, {i: r.position_counts for i, r in readings.items()})
                if self.mode is JointMode.CURRENT:
                    bus.sync_write(ADDR_TORQUE_ENABLE, 1, {i: 1 for i in self.ids})
        except (DeviceError, OSError, termios.error) as exc:
            self._event(f"closing: {exc}")
        finally:
            bus.close()
