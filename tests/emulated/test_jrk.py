"""The real spool driver (pyserial + input-event files) against an emulated Jrk G2 on a pty,
driving the spool and band models, wall clock."""

from __future__ import annotations

import asyncio
import math
import time
from contextlib import asynccontextmanager

import pytest
import serial

from companion.config import load_vehicle, with_changes
from companion.errors import DeviceError
from companion.core.release import OpeningOutcome, OpeningRoutine
from companion.types import DeviceFaultKind
from drivers import jrk_spool as jrk
from drivers.jrk_spool import JrkSpool
from sim.emulators.jrk import JrkG2Emulator, SpoolBench
from tests.contract.runner import run_check
from tests.contract.spool_contract import SPOOL_CHECKS, SpoolRig

pytestmark = pytest.mark.timeout(10)

CFG = load_vehicle()
# Where the serial timeout itself is not under test it is 300 ms, not the 100 ms of §7: three
# threads of this process share two cores with other work, and gaps of 10–60 ms occur [VM].
RIG_SERIAL_TIMEOUT_S = 0.3


@asynccontextmanager
async def emulated_spool(supply_v: float = 7.4, encoder: bool = True, band_switch: bool = True, crc: bool = False,
                         driver_crc: bool | None = None, serial_timeout_s: float = RIG_SERIAL_TIMEOUT_S,
                         serial_timeout_max_s: float = RIG_SERIAL_TIMEOUT_S, gripper=CFG.gripper, **emulator_kwargs):
    bench = SpoolBench(gripper, supply_v)
    emulator = JrkG2Emulator(bench, advance=bench.step_to, crc=crc, serial_timeout_s=serial_timeout_s,
                             encoder_counts_per_rev=CFG.hardware.spool_encoder_counts_per_rev if encoder else None,
                             **emulator_kwargs).start()
    hw = with_changes(CFG.hardware, jrk_crc=crc if driver_crc is None else driver_crc,
                      jrk_serial_timeout_max_s=serial_timeout_max_s)
    spool = JrkSpool(hw, emulator.port_path, encoder=emulator.encoder_path,
                     band_switch=emulator.band_switch_path if band_switch else "")
    try:
        await spool.start()
        yield spool, emulator, bench
    finally:
        await spool.close()
        emulator.close()


async def drive(spool: JrkSpool, duty: float, duration_s: float, period_s: float = 0.005) -> None:
    for _ in range(int(duration_s / period_s)):
        spool.set_duty(duty)
        await asyncio.sleep(period_s)


async def drive_until(spool: JrkSpool, duty: float | None, condition, limit_s: float = 0.5) -> None:
    """Keep commanding (``None``: stop) until ``condition()`` holds; fail after ``limit_s``."""
    deadline = time.monotonic() + limit_s
    while not condition():
        assert time.monotonic() < deadline, f"not within {limit_s} s"
        spool.stop_motor() if duty is None else spool.set_duty(duty)
        await asyncio.sleep(0.005)


# --- start ------------------------------------------------------------------------------------

@pytest.mark.parametrize("timeout_s", [0.0, 0.5])
def test_start_requires_the_serial_timeout(timeout_s):
    async def main():
        with pytest.raises(DeviceError, match="serial timeout"):
            async with emulated_spool(serial_timeout_s=timeout_s):
                pass
    asyncio.run(main())


def test_start_requires_serial_input_and_no_feedback():
    async def main():
        with pytest.raises(DeviceError, match="input mode"):
            async with emulated_spool(input_mode=1):
                pass
        with pytest.raises(DeviceError, match="feedback mode"):
            async with emulated_spool(feedback_mode=1):
                pass
    asyncio.run(main())


def test_start_writes_the_current_limit_and_a_6_volt_duty_limit():
    async def main():
        async with emulated_spool(supply_v=7.4) as (spool, e, _):
            assert e.ram_u16(0x72) == e.ram_u16(0x74) == 350  # hardware.jrk_soft_current_limit_a
            assert e.ram_u16(0x68) == e.ram_u16(0x6A) == int(600 * 6.0 / 7.4)  # 486
            # the Jrk caps the duty for the 6 V motor
            await drive_until(spool, 1.0, lambda: spool.latest().duty == pytest.approx(486 / 600))
    asyncio.run(main())


def test_crc_setting_must_match():
    async def main():
        with pytest.raises(DeviceError, match="jrk_crc"):
            async with emulated_spool(crc=True, driver_crc=False):
                pass
        async with emulated_spool(crc=True) as (spool, e, bench):
            await drive_until(spool, 0.5, lambda: bench.duty == pytest.approx(0.5))
            assert not e.rejected
    asyncio.run(main())


def clear_errors(line: serial.Serial) -> None:
    """Read (and so clear) the latched errors, as the driver does at start: a serial timeout may
    have latched between the emulator's start and the port's opening."""
    line.write(jrk.get_variable(jrk.VAR_ERROR_FLAGS_HALTING, 2))
    assert len(line.read(2)) == 2


# --- protection -------------------------------------------------------------------------------

def test_serial_timeout_stops_the_motor_when_the_companion_goes_silent():
    bench = SpoolBench(CFG.gripper)
    with JrkG2Emulator(bench, advance=bench.step_to) as e, serial.Serial(e.port_path, 115200, timeout=0.05) as line:
        clear_errors(line)
        line.write(jrk.force_duty_cycle_target(300))
        time.sleep(0.05)
        assert bench.duty == pytest.approx(0.5)
        time.sleep(0.15)  # nothing more from the companion: past the 100 ms serial timeout
        assert bench.duty == 0.0 and e.error_flags_halting & jrk.ERR_SERIAL_TIMEOUT
        line.write(jrk.force_duty_cycle_target(300))
        time.sleep(0.02)
        assert bench.duty == 0.0  # latched: a command alone does not restart it
        line.write(jrk.get_variable(jrk.VAR_ERROR_FLAGS_HALTING, 2))
        assert int.from_bytes(line.read(2), "little") & jrk.ERR_SERIAL_TIMEOUT  # ... and this read cleared it
        line.write(jrk.force_duty_cycle_target(300))
        time.sleep(0.02)
        assert bench.duty == pytest.approx(0.5)


def test_a_stalled_driver_trips_the_timeout_and_a_new_drive_clears_it():
    async def main():
        async with emulated_spool(serial_timeout_s=0.1) as (spool, e, bench):
            await drive(spool, 0.5, 0.05)
            with spool.link._lock:  # the driver's thread cannot reach the Jrk
                time.sleep(0.2)
            assert bench.duty == 0.0
            await drive_until(spool, 0.5, lambda: spool.latest().error_flags & jrk.ERR_SERIAL_TIMEOUT)
            assert bench.duty == 0.0  # latched: still stopped while the duty is re-sent
            await drive_until(spool, None, lambda: spool.latest().error_flags & jrk.ERR_AWAITING_COMMAND)
            await drive_until(spool, 0.5, lambda: bench.duty == pytest.approx(0.5))
            assert spool.stats.extra["cleared_errors"] >= 1
    asyncio.run(main())


def test_soft_current_limit_stops_a_jammed_spool():
    async def main():
        async with emulated_spool() as (spool, e, bench):
            bench.spool.jam = True
            await drive_until(spool, 0.8, lambda: spool.latest().error_flags & jrk.ERR_SOFT_OVERCURRENT)
            assert bench.duty == 0.0
    asyncio.run(main())


@pytest.mark.parametrize("model", ["21v3", "18v19"])
def test_only_the_larger_models_have_a_hardware_current_limit(model):
    bench = SpoolBench(CFG.gripper)
    bench.spool.jam = True
    with JrkG2Emulator(bench, advance=bench.step_to, model=model, hard_current_limit_a=0.35) as e, \
            serial.Serial(e.port_path, 115200, timeout=0.05) as line:
        clear_errors(line)
        held = []
        for _ in range(20):  # soft limit left at 0 (off): only the hardware can limit
            line.write(jrk.force_duty_cycle_target(480))
            time.sleep(0.01)
            held.append(abs(float(bench.spool.current_a)))
        line.write(bytes([jrk.CMD_GET_CURRENT_CHOPPING_COUNT]))
        chopping = line.read(1)[0]
        line.write(jrk.stop_motor())
        stalled_a = sum(held[-10:]) / 10
        if model == "21v3":
            assert stalled_a > 1.0 and chopping == 0  # the stall current at 5.9 V: nothing limits it
        else:
            assert stalled_a == pytest.approx(0.35, abs=0.03) and chopping > 0


# --- sensors ----------------------------------------------------------------------------------

def test_encoder_and_band_switch_follow_the_spool_and_band():
    async def main():
        async with emulated_spool() as (spool, e, bench):
            await asyncio.sleep(0.03)
            assert spool.latest().band_closed is True
            await drive(spool, 0.6, 0.3)
            truth = float(bench.spool.encoder_angle_rad)
            assert spool.latest().spool_angle_rad == pytest.approx(truth, abs=0.02 + 0.02 * truth)
            assert spool.latest().current_a > 0.05
    asyncio.run(main())


def test_without_an_encoder_the_angle_is_nan():
    async def main():
        async with emulated_spool(encoder=False) as (spool, e, bench):
            await drive(spool, 0.5, 0.05)
            assert math.isnan(spool.latest().spool_angle_rad) and spool.stats.extra["encoder"] == "absent"
    asyncio.run(main())


# --- the opening routine end to end -----------------------------------------------------------

async def open_gripper(spool: JrkSpool, gripper) -> OpeningRoutine:
    routine = OpeningRoutine(with_changes(gripper, opening=with_changes(gripper.opening, comm_timeout_s=0.3)))
    while not routine.done:  # as the application drives it
        duty = routine.step(time.monotonic(), spool.latest())
        spool.stop_motor() if routine.done else spool.set_duty(duty)
        await asyncio.sleep(0.004)
    return routine


def test_opening_routine_over_the_driver_and_emulator():
    async def main():
        async with emulated_spool() as (spool, e, bench):
            routine = await open_gripper(spool, CFG.gripper)
            assert routine.outcome is OpeningOutcome.OPENED, routine.report
            await drive_until(spool, None, lambda: bench.duty == 0.0)
            assert bench.ready_to_trigger
            assert e.error_flags_halting & jrk.ERR_AWAITING_COMMAND  # the last command was a stop
            assert spool.latest().band_closed is False
    asyncio.run(main())


def test_a_band_that_does_not_snap_is_backed_off_over_the_wire():
    stuck = with_changes(CFG.gripper, opening_force_n=200.0)
    async def main():
        async with emulated_spool(gripper=stuck) as (spool, e, bench):
            routine = await open_gripper(spool, stuck)
            assert routine.outcome is OpeningOutcome.JAMMED and routine.report.attempts == 2, routine.report
            assert float(bench.spool.line_tension_n) < 1.0  # unloaded, though the gearbox holds whatever is left
            await drive_until(spool, None, lambda: bench.duty == 0.0)
    asyncio.run(main())


# --- a lost port -----------------------------------------------------------------------------

# what pyserial raises when the USB adapter is pulled out in the middle of a read
UNPLUGGED = "device reports readiness to read but returned no data (device disconnected or multiple access on port?)"


def test_a_lost_port_is_an_event_a_fault_and_a_reconnect_that_rewrites_the_settings():
    """The adapter is pulled mid-read while the spool winds and stays gone for one reopening
    attempt; meanwhile the Jrk power-cycles (its RAM limits back to the EEPROM's)."""
    async def main():
        async with emulated_spool() as (spool, e, bench):
            await drive_until(spool, 0.5, lambda: bench.duty == pytest.approx(0.5))
            assert spool.fault is None
            link = spool.link
            reopen, refused = link.open, []

            def unplugged_read(length):
                raise serial.SerialException(UNPLUGGED)

            def still_unplugged():
                if not refused:
                    refused.append(link.port_name)
                    raise DeviceError(f"jrk = {link.port_name!r}: cannot open ([Errno 2] No such file or directory)")
                reopen()

            link._serial.read, link.open = unplugged_read, still_unplugged
            await drive_until(spool, 0.5, lambda: spool.fault is not None)
            fault = spool.fault
            assert (fault.device, fault.kind) == ("spool", DeviceFaultKind.PORT_ERROR) and UNPLUGGED in fault.detail
            stamp = spool.latest().t_s
            e.ram[:] = e.settings
            deadline = time.monotonic() + 5.0
            while spool.fault is not None:  # nothing commanded meanwhile
                assert time.monotonic() < deadline, "no reconnect within 5 s"
                await asyncio.sleep(0.01)
            assert e.ram_u16(0x72) == e.ram_u16(0x74) == 350 and e.ram_u16(0x68) == int(600 * 6.0 / 7.4)
            extra = spool.stats.extra
            assert len(refused) == 1 and extra["reconnect_attempts"] >= 2
            assert (extra["faults"], extra["reconnects"]) == (1, 1)
            assert any("lost" in text and UNPLUGGED in text for text in extra["events"])
            await asyncio.sleep(0.1)
            assert bench.duty == 0.0  # the duty from before the loss is not resumed on its own
            assert spool.latest().t_s > stamp  # readings resumed
            await drive_until(spool, 0.5, lambda: bench.duty == pytest.approx(0.5))
    asyncio.run(main())


# --- the contract -----------------------------------------------------------------------------

@asynccontextmanager
async def rig():
    async with emulated_spool() as (spool, e, bench):
        yield SpoolRig(spool=spool, truth=bench.spool_state, applied_duty=lambda: bench.duty, has_encoder=True,
                       advance=asyncio.sleep)


@pytest.mark.parametrize("check", SPOOL_CHECKS, ids=lambda c: c.__name__)
def test_spool_contract(check):
    run_check(check, rig)
