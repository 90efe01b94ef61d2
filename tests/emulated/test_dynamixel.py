"""The real arm driver (dynamixel_sdk) against two emulated XM430s on a pty, wall clock."""

from __future__ import annotations

import asyncio
import math
import time
from contextlib import asynccontextmanager

import numpy as np
import pytest
import serial
from dynamixel_sdk import GroupBulkRead

from companion.config import load_vehicle, with_changes
from companion.errors import DeviceError
from companion.types import DeviceFaultKind, JointCommand, JointMode
from drivers.dynamixel_arm import DynamixelArm, Xm430Bus
from sim.emulators import dynamixel as emu
from sim.emulators.dynamixel import DynamixelEmulator, Xm430ArmModel, instruction_packet
from tests.contract.arm_contract import ARM_CHECKS, ArmRig
from tests.contract.runner import run_check

pytestmark = pytest.mark.timeout(10)

CFG = load_vehicle()
# joint 2 mounted mirrored, both zeros off the centre mark: the conversions must use them
JOINTS = with_changes(CFG.joints, zero_offset_counts=(1024.0, 3072.0), direction=(1.0, -1.0))


@asynccontextmanager
async def emulated_arm(mode: str = "current", alpha0=(0.2, 1.0), fast: bool = False, **emulator_kwargs):
    joints = with_changes(JOINTS, mode=mode)
    model = Xm430ArmModel(with_changes(CFG, joints=joints), alpha0_rad=alpha0)
    emulator = DynamixelEmulator(model, joints, advance=model.step_to, **emulator_kwargs).start()
    hw = with_changes(CFG.hardware, dynamixel_fast_sync_read=fast)
    arm = DynamixelArm(joints, hw, emulator.port_path)
    try:
        await arm.start()
        yield arm, emulator, model
    finally:
        await arm.close()
        emulator.close()


async def hold(arm: DynamixelArm, command: JointCommand, duration_s: float, period_s: float = 0.005) -> None:
    for _ in range(int(duration_s / period_s)):
        arm.submit(command)
        await asyncio.sleep(period_s)


async def hold_until(arm: DynamixelArm, command: JointCommand, condition, limit_s: float = 1.0) -> None:
    """Keep submitting ``command`` (the application's loop) until ``condition()``; fail after ``limit_s``."""
    deadline = time.monotonic() + limit_s
    while not condition():
        assert time.monotonic() < deadline, f"not within {limit_s} s"
        await hold(arm, command, 0.01)


def current(a1: float, a2: float) -> JointCommand:
    return JointCommand(JointMode.CURRENT, goal_current_a=np.array([a1, a2]))


# --- configuration ------------------------------------------------------------------------------

def test_start_configures_both_servos():
    async def main():
        async with emulated_arm() as (arm, e, _):
            for dxl_id in (1, 2):
                s = e.servo(dxl_id)
                assert s.peek("return_delay_time") == 0
                assert s.peek("operating_mode") == 0  # current mode
                assert s.peek("current_limit") == round(2.0 / 0.00269)  # joints.current_limit_a
                assert s.peek("bus_watchdog") == 5  # 100 ms in 20 ms units
                assert s.peek("status_return_level") == 2 and s.torque_on
            assert arm.stats.extra["usb_latency_timer_ms"] is None  # a pty has no FTDI latency timer
            assert arm.stats.extra["sdk_latency_ms"] == 16.0
    asyncio.run(main())


def test_position_mode_writes_the_joint_limits_as_servo_limits():
    async def main():
        async with emulated_arm(mode="position", alpha0=(0.0, 0.0)) as (arm, e, model):  # hanging: at rest while limp
            s1, s2 = e.servo(1), e.servo(2)
            assert s1.peek("operating_mode") == 3
            assert (s1.peek("min_position_limit"), s1.peek("max_position_limit")) == (
                round(1024 - 0.35 * 4096 / (2 * math.pi)), round(1024 + 2.0 * 4096 / (2 * math.pi)))
            # mirrored joint: the upper α limit is the lower count limit
            assert (s2.peek("min_position_limit"), s2.peek("max_position_limit")) == (
                round(3072 - 2.3 * 4096 / (2 * math.pi)), round(3072 + 0.2 * 4096 / (2 * math.pi)))
            # no jump at torque on: the goal is where the joint was, not the register's default
            assert abs(s2.peek("goal_position") - 3072) <= 2 and abs(s1.peek("goal_position") - 1024) <= 2
    asyncio.run(main())


def test_wrong_model_number_is_refused():
    async def main():
        with pytest.raises(DeviceError, match="model number 1020, expected 1030"):
            async with emulated_arm(model_number=1020):
                pass
    asyncio.run(main())


def test_firmware_without_bus_watchdog_is_refused():
    async def main():
        with pytest.raises(DeviceError, match="firmware 37 has no Bus Watchdog"):
            async with emulated_arm(firmware_version=37):
                pass
    asyncio.run(main())


# --- conversions --------------------------------------------------------------------------------

def test_state_and_goals_convert_with_offset_and_direction():
    async def main():
        async with emulated_arm() as (arm, e, model):
            await hold_until(arm, current(0.5, 0.5), lambda: e.servo(1).peek("goal_current") == 186)  # 0.5 A / 2.69 mA
            assert e.servo(2).peek("goal_current") == -186  # mirrored
            # the mirrored servo reports −186 units; the driver gives the model's +0.5 A back
            await hold_until(arm, current(0.5, 0.5), lambda: arm.latest().current_a[1] == pytest.approx(0.5, abs=0.01))
        async with emulated_arm(mode="position", alpha0=(0.4, 0.9)) as (arm, e, model):
            goal = JointCommand(JointMode.POSITION, goal_alpha_rad=np.array([0.4, 0.9]))
            await hold_until(arm, goal, lambda: np.all(np.abs(model.joint_state().dalpha_rad_s) < 0.005), limit_s=3.0)
            await hold(arm, goal, 0.05)
            truth = model.joint_state().alpha_rad
            unit = 2 * math.pi / 4096
            assert abs(e.servo(1).peek("present_position") - (1024 + truth[0] / unit)) <= 1
            assert abs(e.servo(2).peek("present_position") - (3072 - truth[1] / unit)) <= 1
            assert np.all(np.abs(arm.latest().alpha_rad - truth) <= 2 * unit)
    asyncio.run(main())


# --- protection ---------------------------------------------------------------------------------

def test_watchdog_stops_the_servos_when_goals_stop_and_is_rearmed():
    async def main():
        async with emulated_arm() as (arm, e, model):
            await hold(arm, current(0.8, 0.0), 0.1)
            assert model.goal[0] == pytest.approx(0.8, abs=0.003)
            stamp = arm.latest().t_s
            await asyncio.sleep(0.25)  # the application stops submitting: the bus falls silent
            assert e.servo(1).watchdog_tripped and e.servo(1).peek("bus_watchdog") == 0xFF
            assert e.servo(1).torque_on  # the watchdog stops the motion; only a fault clears torque
            assert model.goal[0] == 0.0
            assert arm.latest().t_s == stamp  # no traffic at all while no goal comes
            await hold_until(arm, current(0.4, 0.0), lambda: arm.stats.extra["watchdog_rearms"] >= 1)
            await hold(arm, current(0.4, 0.0), 0.02)
            assert not e.servo(1).watchdog_tripped and e.servo(1).peek("bus_watchdog") == 5
            assert model.goal[0] == pytest.approx(0.4, abs=0.003)
    asyncio.run(main())


def test_hardware_errors_reported_and_reboot_only_where_safe():
    async def main():
        async with emulated_arm() as (arm, e, model):
            await hold(arm, current(0.2, 0.2), 0.05)
            e.inject_hardware_error(1, emu.HW_OVERLOAD)
            e.inject_hardware_error(2, emu.HW_MOTOR_ENCODER)
            await hold_until(arm, current(0.2, 0.2), lambda: arm.latest().hardware_error == (0x20, 0x08))
            assert not e.servo(1).torque_on  # overload is in the shutdown mask: torque off
            assert e.servo(2).torque_on  # an encoder error is not
            outcome = await arm.reboot_faulted()
            assert outcome[1].startswith("rebooted") and outcome[2].startswith("refused")
            assert e.servo(1).torque_on and e.servo(1).peek("hardware_error_status") == 0
            assert e.servo(1).peek("return_delay_time") == 0  # reconfigured after the reboot
            await hold_until(arm, current(0.2, 0.2), lambda: arm.latest().hardware_error == (0, 0x08))
            await hold(arm, current(0.2, 0.2), 0.02)
            assert model.goal[0] >= 0.19  # joint 1 driven again (0.2 A, or more from the limit wall)
    asyncio.run(main())


def test_overheated_servo_is_not_rebooted_until_cool():
    async def main():
        async with emulated_arm() as (arm, e, _):
            e.servo(1).poke("present_temperature", 75)
            e.inject_hardware_error(1, emu.HW_OVERHEATING)
            await hold_until(arm, current(0.0, 0.0), lambda: arm.latest().hardware_error[0] == 0x04)
            assert (await arm.reboot_faulted())[1].startswith("refused: overheated: 75")
            e.servo(1).poke("present_temperature", 60)
            assert (await arm.reboot_faulted())[1].startswith("rebooted")
    asyncio.run(main())


def test_position_mode_holds_every_joint_after_a_fault():
    async def main():
        async with emulated_arm(mode="position", alpha0=(0.3, 0.8)) as (arm, e, model):
            goal = JointCommand(JointMode.POSITION, goal_alpha_rad=np.array([0.3, 0.8]))
            await hold(arm, goal, 0.1)
            e.inject_hardware_error(1, emu.HW_ELECTRICAL_SHOCK)
            await hold_until(arm, goal, lambda: arm.latest().hardware_error[0] != 0)  # the driver has seen it
            await hold(arm, goal, 0.02)
            held = e.servo(2).peek("goal_position")
            await hold(arm, JointCommand(JointMode.POSITION, goal_alpha_rad=np.array([1.0, 1.5])), 0.1)
            assert e.servo(2).peek("goal_position") == held  # new goals ignored while faulted
    asyncio.run(main())


def test_close_leaves_the_arm_holding_in_position_mode():
    async def main():
        async with emulated_arm() as (arm, e, model):
            await hold(arm, current(0.3, 0.0), 0.1)
            await arm.close()
            await asyncio.sleep(0.3)  # the last sync write has no reply to wait for; let the arm settle
            for dxl_id in (1, 2):
                s = e.servo(dxl_id)
                assert s.peek("operating_mode") == 3 and s.torque_on
                assert abs(s.peek("goal_position") - s.peek("present_position")) < 40  # held there
            assert model.mode is JointMode.POSITION
    asyncio.run(main())


# --- the bus ------------------------------------------------------------------------------------

def test_fast_sync_read_and_a_silent_servo_fails_the_group():
    async def main():
        async with emulated_arm(fast=True) as (arm, e, _):
            await hold(arm, current(0.1, 0.1), 0.05)
            assert arm.latest() is not None and arm.stats.dropped == 0
            e.servo(2).silent_until_s = math.inf  # a servo that stopped answering
            stamp = arm.latest().t_s
            await hold(arm, current(0.1, 0.1), 0.2)
            assert arm.stats.dropped >= 1 and arm.latest().t_s == stamp
    asyncio.run(main())


def test_sdk_errors_from_the_emulated_servo():
    """EEPROM locked with torque on, Status Return Level 0, and bulk read, through the SDK."""
    model = Xm430ArmModel(CFG)  # hanging at rest: it does not move while limp
    with DynamixelEmulator(model, JOINTS, advance=model.step_to) as e:
        bus = Xm430Bus(e.port_path, 1_000_000, (1, 2))
        bus.open()
        try:
            group = GroupBulkRead(bus.port, bus.ph)
            group.addParam(1, 132, 4)
            group.addParam(2, 144, 2)
            assert group.txRxPacket() == 0
            assert group.getData(2, 144, 2) == 120  # 12.0 V
            assert group.getData(1, 132, 4) == 1024  # α1 = 0 at joints.zero_offset_counts[0]
            bus.write(1, 64, 1, 1)
            with pytest.raises(DeviceError, match="error 7"):
                bus.write(1, 11, 1, 0)
            assert bus.ping(2) == 1030
            bus.ph.write1ByteTxOnly(bus.port, 2, 68, 0)  # Status Return Level 0: only pings are answered
            time.sleep(0.01)
            with pytest.raises(DeviceError, match="no status packet"):
                bus.read(2, 132, 4)
            assert bus.ping(2) == 1030
        finally:
            bus.close()


def test_corrupt_packets_on_the_wire_are_rejected():
    model = Xm430ArmModel(CFG)
    with DynamixelEmulator(model, JOINTS, advance=model.step_to) as e, \
            serial.Serial(e.port_path, 1_000_000, timeout=0.1) as line:
        write = instruction_packet(1, emu.WRITE, bytes([65, 0, 1]))  # LED on
        bad = bytearray(write)
        bad[-1] ^= 0x5A
        line.write(bytes(bad))
        reply = line.read(11)
        assert reply == emu.status_packet(1, emu.ERR_CRC)  # error 3: CRC
        assert e.servo(1).peek("led") == 0
        line.write(write[:-3])  # truncated, then nothing: dropped after the partial-packet timeout
        time.sleep(0.1)
        line.write(instruction_packet(1, emu.PING))
        assert line.read(14) == emu.status_packet(1, 0, bytes([0x06, 0x04, 46]))
        assert e.servo(1).peek("led") == 0
        assert e.rejected.get("crc") == 1


# --- a lost port --------------------------------------------------------------------------------

# what pyserial raises when the USB adapter is pulled out in the middle of a read
UNPLUGGED = "device reports readiness to read but returned no data (device disconnected or multiple access on port?)"


def test_a_lost_port_is_an_event_a_fault_and_a_reconnect_that_reconfigures_the_servos():
    """The adapter is pulled mid-read and stays gone for two reopening attempts; meanwhile both
    servos brown out (their RAM back to defaults: torque and watchdog off)."""
    async def main():
        async with emulated_arm() as (arm, e, model):
            await hold(arm, current(0.3, 0.0), 0.05)
            assert arm.fault is None
            port = arm.bus.port
            reopen, refused = port.setupPort, []

            def unplugged_read(length):
                raise serial.SerialException(UNPLUGGED)

            def still_unplugged(cflag_baud):
                if len(refused) < 2:
                    refused.append(cflag_baud)
                    raise serial.SerialException(f"[Errno 2] could not open port {e.port_path}: No such file or directory")
                return reopen(cflag_baud)

            port.ser.read, port.setupPort = unplugged_read, still_unplugged
            await hold_until(arm, current(0.3, 0.0), lambda: arm.fault is not None)
            fault = arm.fault
            assert (fault.device, fault.kind) == ("arm", DeviceFaultKind.PORT_ERROR) and UNPLUGGED in fault.detail
            stamp = arm.latest().t_s
            for dxl_id in (1, 2):
                e.servo(dxl_id).reset_ram()
            await hold_until(arm, current(0.3, 0.0), lambda: arm.fault is None, limit_s=5.0)
            extra = arm.stats.extra
            assert len(refused) == 2 and extra["reconnect_attempts"] >= 3
            assert (extra["faults"], extra["reconnects"]) == (1, 1)
            assert any("lost" in text and UNPLUGGED in text for text in extra["events"])
            for dxl_id in (1, 2):  # configured again, as at start
                s = e.servo(dxl_id)
                assert s.torque_on and s.peek("bus_watchdog") == 5 and s.peek("operating_mode") == 0
            await hold_until(arm, current(0.3, 0.0), lambda: model.goal[0] == pytest.approx(0.3, abs=0.003))
            assert arm.latest().t_s > stamp  # readings resumed
    asyncio.run(main())


# --- the contract -------------------------------------------------------------------------------

def rig_factory(mode: str):
    @asynccontextmanager
    async def factory():
        async with emulated_arm(mode=mode) as (arm, e, model):
            yield ArmRig(arm=arm, joints=arm.joints, truth=model.joint_state,
                         applied_goal=lambda: (model.mode, model.goal.copy()),
                         advance=asyncio.sleep)
    return factory


@pytest.mark.parametrize("mode", ["current", "position"])
@pytest.mark.parametrize("check", ARM_CHECKS, ids=lambda c: c.__name__)
def test_arm_contract(check, mode):
    run_check(check, rig_factory(mode))
