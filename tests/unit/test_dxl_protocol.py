"""Protocol 2.0 at the byte level: the e-Manual's vectors, stuffing, the driver's exact packets and
parsing, the emulator's control-table rules, and corrupt input fuzzed against both sides."""

from __future__ import annotations

import math

import pytest
from dynamixel_sdk import GroupBulkRead, PacketHandler
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from companion.config import load_vehicle, with_changes
from companion.errors import DeviceError, InputRejected
from drivers.dynamixel_arm import (
    JointCalibration,
    MonotonicPortHandler,
    Xm430Bus,
    decode_present_block,
    limited_current_a,
)
from sim.emulators import dynamixel as emu
from sim.emulators.dynamixel import (
    DynamixelEmulator,
    PacketReader,
    Packet,
    Rejected,
    Xm430ArmModel,
    Xm430Servo,
    crc16,
    fast_sync_read_reply,
    instruction_packet,
    status_packet,
)

pytestmark = pytest.mark.timeout(10)
FUZZ = settings(derandomize=True, max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])

# e-Manual Protocol 2.0 examples [SRC: reference/dynamixel-xm430.md §5.6]
VECTORS = {
    "ping": ("FF FF FD 00 01 03 00 01 19 4E", instruction_packet(1, emu.PING)),
    "ping status": ("FF FF FD 00 01 07 00 55 00 06 04 26 65 5D", status_packet(1, 0, bytes([0x06, 0x04, 0x26]))),
    "read": ("FF FF FD 00 01 07 00 02 84 00 04 00 1D 15", instruction_packet(1, emu.READ, bytes([132, 0, 4, 0]))),
    "write": ("FF FF FD 00 01 09 00 03 74 00 00 02 00 00 CA 89",
              instruction_packet(1, emu.WRITE, bytes([116, 0]) + (512).to_bytes(4, "little"))),
    "empty status": ("FF FF FD 00 01 04 00 55 00 A1 0C", status_packet(1, 0)),
    "sync read": ("FF FF FD 00 FE 09 00 82 84 00 04 00 01 02 CE FA",
                  instruction_packet(0xFE, emu.SYNC_READ, bytes([132, 0, 4, 0, 1, 2]))),
    "sync write": ("FF FF FD 00 FE 11 00 83 74 00 04 00 01 96 00 00 00 02 AA 00 00 00 82 87",
                   instruction_packet(0xFE, emu.SYNC_WRITE, bytes([116, 0, 4, 0, 1, 150, 0, 0, 0, 2, 170, 0, 0, 0]))),
    "reboot": ("FF FF FD 00 01 03 00 08 2F 4E", instruction_packet(1, emu.REBOOT)),
    "bulk read": ("FF FF FD 00 FE 0D 00 92 01 90 00 02 00 02 92 00 01 00 1A 05",
                  instruction_packet(0xFE, emu.BULK_READ, bytes([1, 144, 0, 2, 0, 2, 146, 0, 1, 0]))),
}
STUFFED_WRITE = "FF FF FD 00 01 0A 00 03 74 00 FF FF FD FD 00 21 E7"  # 0x00FDFFFF to address 116 [SRC §5.4]


def hexbytes(text: str) -> bytes:
    return bytes.fromhex(text)


# --- a fake serial line under dynamixel_sdk ------------------------------------------------------

class FakeSerial:
    """Records what the SDK writes and answers through ``responder(bytes) -> bytes``."""

    def __init__(self, responder):
        self.responder = responder
        self.written: list[bytes] = []
        self.rx = bytearray()
        self.timeout = 0.0
        self.is_open = True

    def write(self, data) -> int:
        data = bytes(data)
        self.written.append(data)
        self.rx += self.responder(data)
        return len(data)

    def read(self, n: int) -> bytes:
        out = bytes(self.rx[:n])
        del self.rx[:n]
        return out

    @property
    def in_waiting(self) -> int:
        return len(self.rx)

    def reset_input_buffer(self) -> None:
        self.rx.clear()

    def close(self) -> None:
        self.is_open = False


class FakePort(MonotonicPortHandler):
    def __init__(self, responder):
        super().__init__("fake-port", latency_ms=0.2)
        self.fake = FakeSerial(responder)

    def setupPort(self, cflag_baud):  # noqa: N802 (SDK name)
        self.ser = self.fake
        self.is_open = True
        self.tx_time_per_byte = (1000.0 / self.baudrate) * 10.0
        return True


def fake_bus(responder, fast: bool = False) -> tuple[Xm430Bus, FakeSerial]:
    port = FakePort(responder)
    bus = Xm430Bus("fake-port", 1_000_000, (1, 2), fast_sync_read=fast, port=port)
    bus.open()
    return bus, port.fake


def present_block(pwm: int, current: int, velocity: int, position: int) -> bytes:
    return (pwm.to_bytes(2, "little", signed=True) + current.to_bytes(2, "little", signed=True)
            + velocity.to_bytes(4, "little", signed=True) + position.to_bytes(4, "little", signed=True))


# --- CRC and stuffing ---------------------------------------------------------------------------

def test_crc16_check_value_is_buypass():
    assert crc16(b"123456789") == 0xFEE8  # CRC-16/BUYPASS check value [VM, reference §5.5]


@pytest.mark.parametrize("name", sorted(VECTORS))
def test_emulator_codec_reproduces_emanual_vectors(name):
    expected, built = VECTORS[name]
    assert built == hexbytes(expected)
    assert PacketHandler(2.0).updateCRC(0, list(built), len(built) - 2) == int.from_bytes(built[-2:], "little")


def test_stuffing_inserts_fd_and_counts_it_in_length():
    packet = instruction_packet(1, emu.WRITE, bytes([116, 0]) + (0x00FDFFFF).to_bytes(4, "little"))
    assert packet == hexbytes(STUFFED_WRITE)
    (parsed,) = PacketReader(1.0).feed(packet)
    assert parsed == Packet(1, emu.WRITE, bytes([116, 0, 0xFF, 0xFF, 0xFD, 0x00]))


def test_sdk_4_1_0_sends_packets_that_need_stuffing_unstuffed():
    """A pitfall of dynamixel_sdk 4.1.0 (Python): txPacket drops the stuffed copy that
    addStuffing returns, so FF FF FD in the parameters goes out unstuffed, LEN and CRC matching
    the unstuffed bytes. The emulator refuses such a packet; the next test shows the driver
    never sends one."""
    bus, line = fake_bus(lambda data: b"")
    bus.ph.write4ByteTxOnly(bus.port, 1, 116, 0x00FDFFFF)
    assert line.written[-1] == hexbytes("FF FF FD 00 01 09 00 03 74 00 FF FF FD 00 C9 07")
    assert bytes(bus.ph.addStuffing(list(line.written[-1][:-2]) + [0, 0]))[:14] == hexbytes(STUFFED_WRITE)[:14]
    assert PacketReader(1.0).feed(line.written[-1]) == [Rejected("stuffing", 1)]


@settings(derandomize=True, max_examples=300, deadline=None)
@given(st.integers(-1193, 1193), st.integers(-1193, 1193), st.integers(0, 4095), st.integers(0, 4095))
def test_the_driver_goal_packets_never_need_stuffing(current_1, current_2, position_1, position_2):
    bus, line = fake_bus(lambda data: b"")
    bus.sync_write(102, 2, {1: current_1, 2: current_2})
    bus.sync_write(116, 4, {1: position_1, 2: position_2})
    for packet in line.written:
        assert b"\xff\xff\xfd" not in packet[7:-2]


def test_sdk_instruction_packets_match_the_vectors():
    bus, line = fake_bus(lambda data: b"")
    ph, port = bus.ph, bus.port
    group = GroupBulkRead(port, ph)
    group.addParam(1, 144, 2)
    group.addParam(2, 146, 1)
    for send in (lambda: ph.readTx(port, 1, 132, 4), lambda: ph.syncReadTx(port, 132, 4, [1, 2], 2, False),
                 group.txPacket, lambda: ph.writeTxOnly(port, 1, 116, 4, list((512).to_bytes(4, "little")))):
        send()
        port.is_using = False  # a transmit that expects a reply leaves the port marked busy
    assert line.written == [hexbytes(VECTORS[k][0]) for k in ("read", "sync read", "bulk read", "write")]


# --- the driver's packets and parsing -----------------------------------------------------------

def test_sync_write_of_goal_current_for_ids_1_and_2_byte_for_byte():
    """+0.5 A on both joints, joint 2 mounted mirrored: 186 and −186 units of 2.69 mA."""
    bus, line = fake_bus(lambda data: b"")
    cal = (JointCalibration(2048.0, 1.0), JointCalibration(2048.0, -1.0))
    bus.sync_write(102, 2, {1: cal[0].current_units(0.5), 2: cal[1].current_units(0.5)})
    assert line.written[-1] == hexbytes("FF FF FD 00 FE 0D 00 83 66 00 02 00 01 BA 00 02 46 FF BD 20")


def test_sync_read_reply_is_parsed_signed_with_the_alert_bit():
    reply_1 = status_packet(1, 0x00, present_block(100, -50, -100, 2148))
    assert reply_1 == hexbytes("FF FF FD 00 01 10 00 55 00 64 00 CE FF 9C FF FF FF 64 08 00 00 0B 78")
    reply_2 = status_packet(2, 0x80, present_block(-885, 743, 1023, -70000))
    bus, line = fake_bus(lambda data: reply_1 + reply_2 if data[7] == emu.SYNC_READ else b"")
    readings = bus.read_present()
    assert line.written[-1] == instruction_packet(0xFE, emu.SYNC_READ, bytes([124, 0, 12, 0, 1, 2]))
    r1, r2 = readings[1], readings[2]
    assert (r1.pwm_units, r1.current_units, r1.velocity_units, r1.position_counts, r1.alert) == (100, -50, -100, 2148, False)
    assert (r2.pwm_units, r2.current_units, r2.velocity_units, r2.position_counts, r2.alert) == (-885, 743, 1023, -70000, True)


def test_fast_sync_read_reply_parsed_and_every_block_crc_checked():
    blocks = [(0, 1, present_block(1, 2, 3, 4)), (0, 2, present_block(-1, -2, -3, -4))]
    good = fast_sync_read_reply(blocks)
    bus, _ = fake_bus(lambda data: good if data[7] == emu.FAST_SYNC_READ else b"", fast=True)
    readings = bus.read_present()
    assert readings[2].velocity_units == -3 and readings[1].position_counts == 4
    # corrupt block 1's data but give the packet a valid final CRC: the SDK accepts it, the driver does not
    forged = bytearray(good)
    forged[10] ^= 0x01
    forged[-2:] = crc16(bytes(forged[:-2])).to_bytes(2, "little")
    assert PacketHandler(2.0).updateCRC(0, list(forged), len(forged) - 2) == int.from_bytes(forged[-2:], "little")
    bus, _ = fake_bus(lambda data: bytes(forged) if data[7] == emu.FAST_SYNC_READ else b"", fast=True)
    assert bus.read_present() is None and bus.failures == 1


def test_present_values_are_sign_converted_not_unsigned():
    r = decode_present_block(1, present_block(0, 0, -100, 0), 0)
    assert r.velocity_units == -100  # the SDK's getData would give 4294967196 [VM]
    with pytest.raises(InputRejected):
        decode_present_block(1, b"\x00" * 11, 0)


def test_calibration_offset_and_direction():
    cal = JointCalibration(3072.0, -1.0)
    assert cal.counts(0.0) == 3072
    assert cal.counts(math.pi / 2) == 3072 - 1024
    assert cal.alpha_rad(2048) == pytest.approx(math.pi / 2)
    assert cal.current_units(1.0) == -372  # 1 A ≈ 372 units [DER]
    assert cal.dalpha_rad_s(-10) == pytest.approx(10 * 0.229 * 2 * math.pi / 60)


def test_software_joint_limit_wall_in_current_mode():
    limits = (-0.2, 2.3)
    assert limited_current_a(1.0, 0.0, 0.7, limits, 2.0) == 0.7  # inside: untouched
    assert limited_current_a(1.0, 0.0, 9.0, limits, 2.0) == 2.0  # clamped to the limit current
    beyond = limited_current_a(2.4, 0.0, 1.5, limits, 2.0)  # pushing further out past the upper limit
    assert beyond == pytest.approx(-1.0)  # replaced by the restoring wall, 10 A/rad × 0.1 rad
    assert limited_current_a(2.4, 0.0, -2.0, limits, 2.0) == -2.0  # pulling back harder is allowed
    assert limited_current_a(-0.3, -1.0, -1.0, limits, 2.0) == pytest.approx(1.0 + 0.5)


def test_rx_timeout_is_a_failed_cycle_not_an_exception():
    bus, _ = fake_bus(lambda data: b"")
    assert bus.read_present() is None and bus.failures == 1
    with pytest.raises(DeviceError, match="no status packet"):
        bus.ping(1)


# --- the emulated servo's control table ------------------------------------------------------------

def test_eeprom_locked_while_torque_on_and_read_only_registers():
    s = Xm430Servo(1)
    assert s.write(11, bytes([0])) == 0 and s.peek("operating_mode") == 0
    assert s.write(64, bytes([1])) == 0
    assert s.write(11, bytes([3])) == emu.ERR_ACCESS and s.peek("operating_mode") == 0
    assert s.write(132, bytes(4)) == emu.ERR_ACCESS  # Present Position is read-only
    assert s.write(102, (800).to_bytes(2, "little")) == 0
    assert s.write(102, (1300).to_bytes(2, "little", signed=True)) == emu.ERR_DATA_RANGE
    assert s.write(103, b"\x00") == emu.ERR_ACCESS  # not the start of a register


def test_goal_beyond_limit_registers_is_refused():
    s = Xm430Servo(1)
    s.write(38, (500).to_bytes(2, "little"))
    assert s.write(102, (501).to_bytes(2, "little")) == emu.ERR_DATA_LIMIT
    s.write(52, (1000).to_bytes(4, "little"))
    assert s.write(116, (999).to_bytes(4, "little")) == emu.ERR_DATA_LIMIT  # position mode (default 3)
    assert s.write(116, (1000).to_bytes(4, "little")) == 0


def test_watchdog_trip_locks_goals_until_cleared():
    s = Xm430Servo(1)
    s.write(98, bytes([5]))
    s.trip_watchdog()
    assert s.read(98, 1) == (0, bytes([0xFF]))
    assert s.write(116, (2048).to_bytes(4, "little")) == emu.ERR_DATA_RANGE
    assert s.write(98, bytes([5])) == emu.ERR_DATA_RANGE  # must be cleared with 0 first
    assert s.write(98, bytes([0])) == 0 and s.write(116, (2048).to_bytes(4, "little")) == 0


def test_shutdown_fault_turns_torque_off_until_reboot():
    s = Xm430Servo(1)
    s.write(64, bytes([1]))
    s.inject_hardware_error(emu.HW_OVERLOAD)
    assert not s.torque_on and s.error_byte(0) == 0x80
    s.write(64, bytes([1]))
    assert not s.torque_on  # only a reboot re-enables torque
    s.reboot(0.0)
    assert s.peek("hardware_error_status") == 0 and s.error_byte(0) == 0
    s.inject_hardware_error(emu.HW_MOTOR_ENCODER)  # not in the default shutdown mask 0x34
    assert s.error_byte(0) == 0x80


def test_reader_rejects_bad_crc_and_resynchronises_on_the_next_packet():
    good = instruction_packet(1, emu.PING)
    bad = bytearray(instruction_packet(2, emu.READ, bytes([132, 0, 4, 0])))
    bad[-1] ^= 0xFF
    items = PacketReader(1.0).feed(bytes(bad) + good)
    assert items == [Rejected("crc", 2), Packet(1, emu.PING, b"")]


def test_reader_rejects_a_payload_that_was_not_stuffed():
    region = bytes([emu.WRITE, 116, 0, 0xFF, 0xFF, 0xFD, 0x00])  # FF FF FD left unstuffed
    head = emu.HEADER + bytes([1]) + (len(region) + 2).to_bytes(2, "little")
    packet = head + region
    packet += crc16(packet).to_bytes(2, "little")
    assert PacketReader(1.0).feed(packet) == [Rejected("stuffing", 1)]


def test_reader_drops_a_stale_partial_packet():
    now = [0.0]
    reader = PacketReader(0.05, clock=lambda: now[0])
    assert reader.feed(instruction_packet(1, emu.READ, bytes([132, 0, 4, 0]))[:9]) == []
    now[0] = 0.2
    assert reader.feed(instruction_packet(1, emu.PING)) == [Packet(1, emu.PING, b"")]


# --- fuzzing both sides ----------------------------------------------------------------------------

CFG = load_vehicle()


def _emulator() -> DynamixelEmulator:
    return DynamixelEmulator(Xm430ArmModel(CFG), with_changes(CFG.joints))


GOAL_WRITE = instruction_packet(1, emu.WRITE, bytes([102, 0]) + (300).to_bytes(2, "little"))


@FUZZ
@given(st.binary(max_size=200))
def test_emulator_survives_any_byte_stream_and_recovers(data):
    e = _emulator()
    try:
        e.receive(data)  # whatever it makes of it, it must not fail
    finally:
        e.close()
    now = [0.0]
    reader = PacketReader(0.05, clock=lambda: now[0])
    reader.feed(data)
    now[0] = 1.0  # past the partial-packet timeout
    assert reader.feed(instruction_packet(1, emu.PING))[-1] == Packet(1, emu.PING, b"")


@FUZZ
@given(st.integers(min_value=0, max_value=len(GOAL_WRITE) - 1), st.integers(min_value=1, max_value=255),
       st.integers(min_value=0, max_value=len(GOAL_WRITE)))
def test_emulator_never_executes_a_corrupted_goal_write(index, flip, keep):
    e = _emulator()
    try:
        e.servo(1).write(11, bytes([0]))  # current mode, so that 300 would be a valid goal
        corrupt = bytearray(GOAL_WRITE)
        corrupt[index] ^= flip
        e.receive(bytes(corrupt[:keep]) if keep < len(corrupt) else bytes(corrupt))
        assert e.servo(1).peek("goal_current") == 0
        # the intact packet is executed once the leftover of a cut packet has been flushed out
        # (zeros complete any LEN ≤ 1024, fail the CRC and resynchronise)
        e.receive(b"\x00" * 1040 + GOAL_WRITE)
        assert e.servo(1).peek("goal_current") == 300
    finally:
        e.close()


def _valid_reply() -> bytes:
    return status_packet(1, 0, present_block(1, 2, 3, 4)) + status_packet(2, 0, present_block(5, 6, 7, 8))


@FUZZ
@given(st.integers(min_value=0, max_value=45), st.integers(min_value=1, max_value=255), st.booleans())
def test_driver_rejects_a_corrupted_sync_read_reply(index, flip, truncate):
    reply = bytearray(_valid_reply())
    reply[index] ^= flip
    payload = bytes(reply[:index]) if truncate else bytes(reply)
    bus, _ = fake_bus(lambda data: payload if data[7] == emu.SYNC_READ else b"")
    assert bus.read_present() is None


@FUZZ
@given(st.binary(max_size=120))
def test_driver_survives_garbage_replies(garbage):
    bus, _ = fake_bus(lambda data: garbage)
    readings = bus.read_present()
    assert readings is None or set(readings) == {1, 2}
    bus_fast, _ = fake_bus(lambda data: garbage, fast=True)
    readings = bus_fast.read_present()
    assert readings is None or set(readings) == {1, 2}


def test_closing_a_bus_whose_adapter_vanished_does_not_raise():
    """tcdrain on a pulled adapter raises termios.error (EIO), which is no OSError: closing must
    still end cleanly, so a flight that lost its arm exits with the mission's outcome."""
    import termios
    from types import SimpleNamespace

    from drivers.dynamixel_arm import Xm430Bus

    def vanished():
        raise termios.error(5, "Input/output error")

    bus = Xm430Bus.__new__(Xm430Bus)
    closed = []
    bus.port = SimpleNamespace(is_open=True, ser=SimpleNamespace(flush=vanished), closePort=lambda: closed.append(True))
    bus.close()
    assert closed == [True]
