"""The gripper's opening motor: the SpoolMotor port over a Pololu Jrk G2 (compact serial protocol).

Facts are condensed in reference/pololu-gripper-motor.md (§5 protocol, §7 configuration) and
come from Pololu's jrk_protocol.h and JrkG2.h/.cpp [SRC]; every number below is tagged.

Wire format [SRC]: a command byte has its top bit set, data bytes do not (7 bits each).
* Force duty cycle target ``F2 d&7F (d>>7)&7F`` (d = −600…600, 14-bit two's complement) —
  the command used here: it respects the Jrk's errors and motor limits (soft current limit, max
  duty), unlike Force duty cycle ``F4``, which ignores all limits but the max duty.
* Set target ``C0+(t&1F) (t>>5)&7F`` and low resolution ``E0 m`` (reverse) / ``E1 m`` (forward);
  Stop motor ``FF`` (sets AwaitingCommand).
* Get variable ``80+(o+1)`` (8 bit) / ``A0+(o+1)`` (16 bit, little-endian reply); reading Error
  flags halting this way (``B3``) clears the latched errors. Get variables ``E5 o n`` (n ≤ 15)
  does not clear anything. Get EEPROM / RAM settings ``E3`` / ``EA o n``; Set RAM settings
  ``E6 o n d1…dn msbs`` (n ≤ 7; bit i of msbs is bit 7 of dᵢ).
* With "Enable CRC" every command is followed by its CRC-7 (poly 0x91, LSB first); a wrong CRC
  is a Serial CRC error and the command is ignored. Replies carry no CRC, so a corrupt reply can
  only be caught by its length (a timeout) and by plausibility.

The driver, in its own thread at ``POLL_HZ``: re-sends the present command (duty or stop) each
cycle, which also keeps the Jrk's serial timeout from expiring while the companion is alive, and
reads the 15-byte variable block 0x0C–0x1A (duty cycle, error flags halting and occurred, VIN,
current) in one ``E5`` command. The Jrk must have its serial timeout set (a non-zero EEPROM
setting up to ``hardware.jrk_serial_timeout_max_s``): it is what stops the motor when the
companion dies or the link breaks. At start it writes to RAM the soft current limit (both
directions; on a Jrk G2 21v3 that is the only current limit there is) and a max duty cycle of
``600 · jrk_max_motor_v / VIN`` so that the 6 V motor never averages more than 6 V. The first
non-zero duty after a stop (or a zero duty) clears latched errors (``B3``) — the application
has decided to drive again — and the cleared flags are reported.

A lost port (an OSError or SerialException on a read or a write: the adapter unplugged, its
descriptor gone) or any other exception out of a cycle does not end the thread
(``bus_thread.BusThread``). It logs an event, sets ``fault`` (a :class:`DeviceFault`, which the
application turns into a failsafe reason; ``latest()`` meanwhile ages), closes the port and
reopens it with a backoff from ``reconnect.RECONNECT_FIRST_S`` doubling to ``RECONNECT_MAX_S``,
checks and writes the settings again (a power-cycled Jrk has lost its RAM limits) and resumes,
counting ``faults``, ``reconnect_attempts`` and ``reconnects`` in ``stats.extra``. Meanwhile the
Jrk's serial timeout has stopped the motor, and it stays stopped until the application commands
a duty again.

The encoder and band switch are Linux input devices (``drivers/encoder.py``); without an encoder
``spool_angle_rad`` is NaN. ``current_a`` is the Jrk's measured current (a magnitude) with the
sign of the applied duty. ``close()`` always stops the motor, also when the thread has died.
"""

from __future__ import annotations

import collections
import logging
import math
import threading
import time
from dataclasses import dataclass
from typing import Callable

import serial

from companion.config import HardwareConfig
from companion.errors import DeviceError, InputRejected
from companion.ports import LinkStats
from companion.types import DeviceFault, SpoolState

from .bus_thread import BusThread
from .encoder import REL_X, EvdevReader

log = logging.getLogger(__name__)

# --- protocol [SRC: jrk_protocol.h, JrkG2.h] ---------------------------------------------------

CMD_SET_TARGET = 0xC0
CMD_SET_TARGET_LOW_RES_REV = 0xE0
CMD_SET_TARGET_LOW_RES_FWD = 0xE1
CMD_FORCE_DUTY_CYCLE_TARGET = 0xF2
CMD_FORCE_DUTY_CYCLE = 0xF4
CMD_MOTOR_OFF = 0xFF
CMD_GET_VARIABLE_8 = 0x80
CMD_GET_VARIABLE_16 = 0xA0
CMD_GET_EEPROM_SETTINGS = 0xE3
CMD_GET_VARIABLES = 0xE5
CMD_SET_RAM_SETTINGS = 0xE6
CMD_GET_RAM_SETTINGS = 0xEA
CMD_GET_CURRENT_CHOPPING_COUNT = 0xEC
POLOLU_PROTOCOL_START = 0xAA

VAR_DUTY_CYCLE = 0x0C
VAR_ERROR_FLAGS_HALTING, VAR_ERROR_FLAGS_OCCURRED = 0x12, 0x14
VAR_FLAG_BYTE1, VAR_VIN_MV, VAR_CURRENT_MA = 0x16, 0x17, 0x19
STATUS_BLOCK_OFFSET, STATUS_BLOCK_LENGTH = VAR_DUTY_CYCLE, 15  # 0x0C…0x1A

SETTING_OPTIONS_BYTE1, SETTING_INPUT_MODE, SETTING_FEEDBACK_MODE = 0x01, 0x03, 0x18
SETTING_SERIAL_TIMEOUT = 0x26  # u16 in units of 10 ms
SETTING_MAX_DUTY_CYCLE_FORWARD = 0x68  # then reverse at 0x6A
SETTING_SOFT_CURRENT_LIMIT_FORWARD = 0x72  # mA, then reverse at 0x74
OPTIONS_BYTE1_CRC = 1 << 1
INPUT_MODE_SERIAL, FEEDBACK_MODE_NONE = 0, 0
SERIAL_TIMEOUT_UNIT_S = 0.010

MAX_DUTY = 600
MAX_BLOCK = 15
MAX_RAM_WRITE = 7

ERROR_NAMES = ("awaiting command", "no power", "motor driver", "input invalid", "input disconnect",
               "feedback disconnect", "soft overcurrent", "serial signal", "serial overrun",
               "serial buffer full", "serial CRC", "serial protocol", "serial timeout", "hard overcurrent")
ERR_AWAITING_COMMAND, ERR_SOFT_OVERCURRENT = 1 << 0, 1 << 6
ERR_SERIAL_CRC, ERR_SERIAL_PROTOCOL, ERR_SERIAL_TIMEOUT = 1 << 10, 1 << 11, 1 << 12
ERROR_MASK = (1 << len(ERROR_NAMES)) - 1

MAX_PLAUSIBLE_VIN_MV = 40_000  # ASM: above every Jrk G2's supply range
MAX_PLAUSIBLE_CURRENT_MA = 40_000  # ASM

# --- driver tuning [ASM] -----------------------------------------------------------------------

POLL_HZ = 250.0  # reference §8: the opening routine polls at ≈ 250 Hz
REPLY_TIMEOUT_S = 0.05  # a 15-byte reply takes 1.3 ms at 115200 baud; the rest is scheduling slack
START_ATTEMPTS = 3  # start-up reads are retried; a reply lost in the loop is a dropped sample


def crc7(data: bytes) -> int:
    """Pololu's CRC-7: polynomial 0x91 applied LSB first [SRC: Jrk user's guide]."""
    crc = 0
    for byte in data:
        crc ^= byte
        for _ in range(8):
            crc = (crc ^ 0x91) >> 1 if crc & 1 else crc >> 1
    return crc


def error_text(flags: int) -> str:
    names = [name for bit, name in enumerate(ERROR_NAMES) if flags >> bit & 1]
    return ", ".join(names) if names else "none"


# --- command encoders (pure) --------------------------------------------------------------------

def _data7(value: int) -> int:
    return value & 0x7F


def set_target(target: int) -> bytes:
    if not 0 <= target <= 4095:
        raise InputRejected(f"jrk target = {target}: must be within [0, 4095]")
    return bytes([CMD_SET_TARGET | (target & 0x1F), _data7(target >> 5)])


def set_target_low_res(magnitude: int, forward: bool) -> bytes:
    if not 0 <= magnitude <= 127:
        raise InputRejected(f"jrk low-resolution target = {magnitude}: must be within [0, 127]")
    return bytes([CMD_SET_TARGET_LOW_RES_FWD if forward else CMD_SET_TARGET_LOW_RES_REV, magnitude])


def _duty_command(command: int, duty_counts: int) -> bytes:
    if not -MAX_DUTY <= duty_counts <= MAX_DUTY:
        raise InputRejected(f"jrk duty cycle = {duty_counts}: must be within [-600, 600]")
    return bytes([command, _data7(duty_counts), _data7(duty_counts >> 7)])


def force_duty_cycle_target(duty_counts: int) -> bytes:
    return _duty_command(CMD_FORCE_DUTY_CYCLE_TARGET, duty_counts)


def force_duty_cycle(duty_counts: int) -> bytes:
    return _duty_command(CMD_FORCE_DUTY_CYCLE, duty_counts)


def stop_motor() -> bytes:
    return bytes([CMD_MOTOR_OFF])


def get_variable(offset: int, size: int) -> bytes:
    """The one-byte read of a variable at ``offset`` (8 or 16 bit), offsets below 0x1F only."""
    if not 0 <= offset < 0x1F or size not in (1, 2):
        raise InputRejected(f"jrk variable offset = {offset:#x}, size {size}: one-byte reads reach offsets 0–0x1E, 1 or 2 bytes")
    return bytes([(CMD_GET_VARIABLE_8 if size == 1 else CMD_GET_VARIABLE_16) | (offset + 1)])


def segment_read(command: int, offset: int, length: int) -> bytes:
    if not 1 <= length <= MAX_BLOCK or not 0 <= offset <= 0x7F:
        raise InputRejected(f"jrk segment read offset {offset:#x} length {length}: length 1–15, offset 0–0x7F")
    return bytes([command, offset, length])


def set_ram_settings(offset: int, data: bytes) -> bytes:
    if not 1 <= len(data) <= MAX_RAM_WRITE:
        raise InputRejected(f"jrk RAM write of {len(data)} bytes: 1–7 per command")
    msbs = sum(((b >> 7) & 1) << i for i, b in enumerate(data))
    return bytes([CMD_SET_RAM_SETTINGS, _data7(offset), len(data)] + [_data7(b) for b in data] + [msbs])


def framed(packet: bytes, crc: bool) -> bytes:
    return packet + bytes([crc7(packet)]) if crc else packet


def pololu_protocol(packet: bytes, device_number: int) -> bytes:
    """The same command addressed to one device on a shared line [SRC]."""
    return bytes([POLOLU_PROTOCOL_START, _data7(device_number), packet[0] & 0x7F]) + packet[1:]


# --- reply decoders (pure) --------------------------------------------------------------------

@dataclass(frozen=True)
class JrkStatus:
    duty_cycle: int
    error_flags_halting: int
    error_flags_occurred: int
    force_mode: int
    vin_mv: int
    current_ma: int


def decode_status_block(data: bytes) -> JrkStatus:
    """The 15 bytes of variables 0x0C–0x1A, rejected when implausible."""
    if len(data) != STATUS_BLOCK_LENGTH:
        raise InputRejected(f"jrk variable block = {len(data)} bytes: must be {STATUS_BLOCK_LENGTH}")

    def u16(offset: int) -> int:
        k = offset - STATUS_BLOCK_OFFSET
        return data[k] | (data[k + 1] << 8)

    duty = u16(VAR_DUTY_CYCLE)
    duty = duty - 0x10000 if duty & 0x8000 else duty
    status = JrkStatus(duty, u16(VAR_ERROR_FLAGS_HALTING), u16(VAR_ERROR_FLAGS_OCCURRED),
                       data[VAR_FLAG_BYTE1 - STATUS_BLOCK_OFFSET] & 0x03, u16(VAR_VIN_MV), u16(VAR_CURRENT_MA))
    if not -MAX_DUTY <= status.duty_cycle <= MAX_DUTY:
        raise InputRejected(f"jrk duty cycle = {status.duty_cycle}: must be within [-600, 600]")
    for name in ("error_flags_halting", "error_flags_occurred"):
        if getattr(status, name) & ~ERROR_MASK:
            raise InputRejected(f"jrk {name} = {getattr(status, name):#06x}: undefined bits set")
    if status.vin_mv > MAX_PLAUSIBLE_VIN_MV:
        raise InputRejected(f"jrk VIN = {status.vin_mv} mV: above {MAX_PLAUSIBLE_VIN_MV} mV")
    if status.current_ma > MAX_PLAUSIBLE_CURRENT_MA:
        raise InputRejected(f"jrk current = {status.current_ma} mA: above {MAX_PLAUSIBLE_CURRENT_MA} mA")
    return status


# --- blocking transactions --------------------------------------------------------------------

class PortLost(DeviceError):
    """The serial port itself failed (OSError, SerialException): only closing and reopening helps."""


class JrkLink:
    """Commands and replies on the serial port, one transaction at a time (thread-safe)."""

    def __init__(self, port_name: str, baud: int, crc: bool):
        self.port_name = port_name
        self.baud = baud
        self.crc = crc
        self._serial: serial.Serial | None = None
        self._lock = threading.Lock()

    def open(self) -> None:
        try:
            self._serial = serial.Serial(self.port_name, self.baud, timeout=REPLY_TIMEOUT_S, write_timeout=REPLY_TIMEOUT_S)
        except (serial.SerialException, OSError) as exc:
            raise DeviceError(f"jrk = {self.port_name!r}: cannot open ({exc})") from None
        self._serial.reset_input_buffer()

    def close(self) -> None:
        with self._lock:
            if self._serial is not None:
                try:
                    self._serial.close()
                except OSError:  # a port that vanished cannot be closed cleanly; the next open makes a new one
                    pass
                self._serial = None

    @property
    def is_open(self) -> bool:
        return self._serial is not None

    def send(self, packet: bytes) -> None:
        with self._lock:
            self._write(packet)

    def query(self, packet: bytes, reply_length: int) -> bytes:
        with self._lock:
            self._write(packet)
            try:
                reply = self._serial.read(reply_length)
            except OSError as exc:  # SerialException too
                raise PortLost(f"jrk on {self.port_name}: read failed ({exc})") from None
        if len(reply) != reply_length:
            raise DeviceError(f"jrk on {self.port_name}: {len(reply)} of {reply_length} reply bytes to {packet.hex(' ')} "
                              f"(check power, hardware.jrk_baud and hardware.jrk_crc = {self.crc} against 'Enable CRC')")
        return reply

    def _write(self, packet: bytes) -> None:
        if self._serial is None:
            raise PortLost(f"jrk on {self.port_name}: port closed")
        try:
            self._serial.reset_input_buffer()
            self._serial.write(framed(packet, self.crc))
        except OSError as exc:  # SerialException too
            raise PortLost(f"jrk on {self.port_name}: write failed ({exc})") from None

    def read_u16_variable(self, offset: int) -> int:
        reply = self.query(get_variable(offset, 2), 2)
        return reply[0] | (reply[1] << 8)

    def read_segment(self, command: int, offset: int, length: int) -> bytes:
        return self.query(segment_read(command, offset, length), length)

    def retried(self, read: Callable[[], bytes | int], attempts: int = START_ATTEMPTS):
        for attempt in range(attempts):
            try:
                return read()
            except DeviceError:
                if attempt == attempts - 1:
                    raise


# --- the port ---------------------------------------------------------------------------------

class JrkSpool:
    """SpoolMotor over a Jrk G2 on the serial ``port``, with the encoder and band switch input
    devices (empty: not fitted)."""

    def __init__(self, hw: HardwareConfig, port: str, *, encoder: str = "", band_switch: str = "",
                 clock: Callable[[], float] = time.monotonic, link: JrkLink | None = None):
        self.hw = hw
        self._clock = clock
        self.link = link if link is not None else JrkLink(port, hw.jrk_baud, hw.jrk_crc)
        self.encoder = EvdevReader(encoder) if encoder else None
        self.band_switch = EvdevReader(band_switch) if band_switch else None
        self._stats = LinkStats(extra={"cleared_errors": 0, "events": collections.deque(maxlen=20), "encoder": "absent",
                                       "faults": 0, "reconnect_attempts": 0, "reconnects": 0})
        self._latest: SpoolState | None = None
        self._duty_counts: int | None = None  # None: stopped
        self._clear_before_drive = True
        self._count0 = 0
        self._lock = threading.Lock()
        self._bus_thread = BusThread(
            "jrk-spool", device="spool", where=f"port {self.link.port_name}", port_errors=(PortLost, OSError),
            open_and_configure=self._open_and_configure, release=self._release, serve=self._serve,
            reopen=self._reopen, reconfigured="Jrk re-configured", stats=self._stats, event=self._event,
            clock=clock, on_exit=self._send_stop)

    # --- lifecycle ---

    async def start(self) -> None:
        await self._bus_thread.start()

    async def close(self) -> None:
        """Stop the motor (always), end the thread, close the port and the input devices."""
        if self._bus_thread.closed:
            return
        with self._lock:
            self._duty_counts = None  # before the thread is stopped: a cycle under way sends a stop, not the last duty
        try:
            await self._bus_thread.close()
        finally:
            self._send_stop()
            self._release()

    async def __aenter__(self) -> "JrkSpool":
        await self.start()
        return self

    async def __aexit__(self, *exc) -> None:
        await self.close()

    # --- the port API ---

    def set_duty(self, duty: float) -> None:
        if isinstance(duty, bool) or not isinstance(duty, (int, float)) or not math.isfinite(duty) or not -1.0 <= duty <= 1.0:
            self._stats.rejected += 1
            raise InputRejected(f"spool duty = {duty!r}: must be a finite number within [-1, 1]")
        if not self._bus_thread.running:
            self._stats.rejected += 1
            return
        with self._lock:
            self._duty_counts = int(round(duty * MAX_DUTY))
        self._stats.received += 1
        self._bus_thread.wake.set()

    def stop_motor(self) -> None:
        with self._lock:
            self._duty_counts = None
        self._bus_thread.wake.set()

    def latest(self) -> SpoolState | None:
        return self._latest

    @property
    def fault(self) -> DeviceFault | None:
        return self._bus_thread.fault

    @property
    def stats(self) -> LinkStats:
        return self._stats

    # --- start ---

    def _event(self, text: str) -> None:
        log.warning("spool: %s", text)
        self._stats.extra["events"].append(text)

    def _open_and_configure(self) -> None:
        self._configure_jrk()
        for name, device in (("encoder", self.encoder), ("band switch", self.band_switch)):
            if device is None:
                continue
            try:
                device.open()
            except DeviceError as exc:
                self._event(f"{name}: {exc}; running without it")
        if self.encoder is not None and self.encoder.is_open:
            self.encoder.poll()
            self._count0 = self.encoder.rel_total(REL_X)
            self._stats.extra["encoder"] = "present"
        self._poll()

    def _configure_jrk(self) -> None:
        """Open the port, check the Jrk's settings and write its RAM limits (at start and on a reconnect)."""
        link, hw = self.link, self.hw
        link.open()
        link.send(stop_motor())
        options = link.retried(lambda: link.read_segment(CMD_GET_EEPROM_SETTINGS, SETTING_OPTIONS_BYTE1, 3))
        if bool(options[0] & OPTIONS_BYTE1_CRC) != hw.jrk_crc:
            raise DeviceError(f"hardware.jrk_crc = {hw.jrk_crc}: the Jrk's 'Enable CRC' is {bool(options[0] & OPTIONS_BYTE1_CRC)}")
        if options[2] != INPUT_MODE_SERIAL:
            raise DeviceError(f"jrk input mode = {options[2]}: must be serial (0); set it in the Jrk G2 Configuration Utility")
        feedback = link.retried(lambda: link.read_segment(CMD_GET_EEPROM_SETTINGS, SETTING_FEEDBACK_MODE, 1))[0]
        if feedback != FEEDBACK_MODE_NONE:
            raise DeviceError(f"jrk feedback mode = {feedback}: must be none (0), open-loop duty control")
        raw = link.retried(lambda: link.read_segment(CMD_GET_EEPROM_SETTINGS, SETTING_SERIAL_TIMEOUT, 2))
        timeout_s = (raw[0] | raw[1] << 8) * SERIAL_TIMEOUT_UNIT_S
        if not 0.0 < timeout_s <= hw.jrk_serial_timeout_max_s + 1e-9:
            raise DeviceError(f"jrk serial timeout = {timeout_s * 1000:.0f} ms: must be set, within (0, "
                              f"{hw.jrk_serial_timeout_max_s * 1000:.0f}] ms (hardware.jrk_serial_timeout_max_s), so "
                              "that the motor stops when the companion falls silent")
        self._stats.extra["serial_timeout_s"] = timeout_s
        vin_v = link.retried(lambda: link.read_u16_variable(VAR_VIN_MV)) / 1000.0
        max_duty = MAX_DUTY if vin_v <= hw.jrk_max_motor_v else int(MAX_DUTY * hw.jrk_max_motor_v / vin_v)
        limit_ma = int(round(hw.jrk_soft_current_limit_a * 1000.0))
        for offset, value in ((SETTING_MAX_DUTY_CYCLE_FORWARD, max_duty), (SETTING_SOFT_CURRENT_LIMIT_FORWARD, limit_ma)):
            data = value.to_bytes(2, "little") * 2  # forward, reverse
            link.send(set_ram_settings(offset, data))
            if link.retried(lambda: link.read_segment(CMD_GET_RAM_SETTINGS, offset, 4)) != data:
                raise DeviceError(f"jrk RAM setting at {offset:#x} did not read back {value} (forward and reverse)")
        self._stats.extra.update(max_duty=max_duty, soft_current_limit_ma=limit_ma, vin_at_start_v=vin_v)
        self._clear_errors()

    def _clear_errors(self) -> None:
        flags = self.link.read_u16_variable(VAR_ERROR_FLAGS_HALTING)
        if flags & ~ERR_AWAITING_COMMAND:
            self._stats.extra["cleared_errors"] += 1
            self._event(f"cleared latched errors: {error_text(flags)}")

    # --- the thread ---

    def _serve(self) -> None:
        period_s = 1.0 / POLL_HZ
        stop, wake = self._bus_thread.stop, self._bus_thread.wake
        while not stop.is_set():
            wake.wait(timeout=period_s)
            wake.clear()
            if stop.is_set():
                break
            try:
                self._command()
                self._poll()
            except PortLost:  # the port is gone: the bus thread reconnects
                raise
            except DeviceError as exc:  # a reply lost or garbled: a dropped sample
                self._stats.dropped += 1
                self._event(str(exc))

    def _reopen(self) -> None:
        """One reconnect attempt after the port was lost: close it, reopen and re-configure the Jrk."""
        self.link.close()
        with self._lock:
            self._duty_counts = None  # no motion after a reconnect until the application commands it
        self._clear_before_drive = True
        self._configure_jrk()
        self._poll()

    def _command(self) -> None:
        with self._lock:
            duty = self._duty_counts
        if duty is None:
            self.link.send(stop_motor())
            self._clear_before_drive = True
            return
        if duty == 0:
            self._clear_before_drive = True
        elif self._clear_before_drive:
            self._clear_errors()
            self._clear_before_drive = False
        self.link.send(force_duty_cycle_target(duty))

    def _poll(self) -> None:
        raw = self.link.read_segment(CMD_GET_VARIABLES, STATUS_BLOCK_OFFSET, STATUS_BLOCK_LENGTH)
        try:
            status = decode_status_block(raw)
        except InputRejected as exc:
            self._stats.rejected += 1
            self._event(str(exc))
            return
        angle = math.nan
        if self.encoder is not None and self.encoder.is_open:
            self.encoder.poll()
            if self.encoder.is_open:
                steps = self.encoder.rel_total(REL_X) - self._count0
                angle = steps * 2.0 * math.pi / self.hw.spool_encoder_counts_per_rev
            self._stats.extra["encoder_dropped_reports"] = self.encoder.dropped_reports
        band_closed = None
        if self.band_switch is not None and self.band_switch.is_open:
            self.band_switch.poll()
            band_closed = self.band_switch.key(self.hw.band_switch_code)
        duty = status.duty_cycle / MAX_DUTY
        self._latest = SpoolState(
            t_s=self._clock(), spool_angle_rad=angle, current_a=math.copysign(status.current_ma / 1000.0, duty or 1.0),
            supply_v=status.vin_mv / 1000.0, duty=duty, error_flags=status.error_flags_halting, band_closed=band_closed)

    # --- shutdown ---

    def _send_stop(self) -> None:
        if not self.link.is_open:
            return
        try:
            self.link.send(stop_motor())
        except DeviceError as exc:
            self._event(f"stop on close: {exc}")

    def _release(self) -> None:
        self.link.close()
        for device in (self.encoder, self.band_switch):
            if device is not None:
                device.close()
