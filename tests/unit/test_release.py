"""The opening routine stepped against the spool and band models (sim/gripper.py), deterministic:
the nominal opening and each fault end in their own outcome, and the last command is a stop."""

from __future__ import annotations

import dataclasses
import math

import pytest

from companion.config import load_vehicle, with_changes
from companion.core.release import JRK_NO_POWER, OpeningOutcome, OpeningRoutine
from companion.types import SpoolState
from sim.emulators.jrk import SpoolBench

pytestmark = pytest.mark.timeout(10)
CFG = load_vehicle().gripper
STEP_S = 0.004  # the routine at 250 Hz
JRK_SERIAL_TIMEOUT = 1 << 12


@dataclasses.dataclass
class Run:
    outcome: OpeningOutcome
    routine: OpeningRoutine
    bench: SpoolBench
    peak_tension_n: float
    duties: list[float]


def run(bench: SpoolBench | None = None, cfg=CFG, sense=lambda t, s: s, duration_s: float = 6.0) -> Run:
    """Step routine and bench in lockstep; ``sense`` alters what the routine sees."""
    bench = bench or SpoolBench(cfg)
    routine = OpeningRoutine(cfg)
    t, peak, duties = 0.0, 0.0, []
    while not routine.done and t < duration_s:
        duty = routine.step(t, sense(t, bench.spool_state()))
        duties.append(duty)
        bench.set_spool_duty(duty)
        t += STEP_S
        bench.step_to(t)
        peak = max(peak, float(bench.spool.line_tension_n))
    for _ in range(10):
        duties.append(routine.step(t, bench.spool_state()))
        t += STEP_S
    return Run(routine.outcome, routine, bench, peak, duties)


def assert_ends_with_stop(r: Run) -> None:
    assert r.routine.done
    assert r.duties[-11:] == [0.0] * 11  # the step that ended it and every one after


def test_nominal_opening_snaps_then_pays_the_line_back_out():
    r = run()
    assert r.outcome is OpeningOutcome.OPENED
    assert_ends_with_stop(r)
    assert r.routine.report.snap_travel_m == pytest.approx(CFG.cable_slack_m + CFG.flatten_travel_m, abs=0.0005)
    assert r.peak_tension_n == pytest.approx(CFG.opening_force_n, rel=0.05)  # the band's snap force
    assert r.bench.ready_to_trigger  # flat and the line back at its slack: the next touch can curl it
    assert float(r.bench.spool.line_in_m) <= -CFG.opening.unwind_m + 0.0002
    assert float(r.bench.spool.line_tension_n) == 0.0
    assert r.routine.report.baseline_a == pytest.approx(0.1, abs=0.005)  # the no-load current (RECALL figure)


def test_duty_follows_the_supply_to_keep_the_motor_voltage():
    r = run(SpoolBench(CFG, supply_v=11.1))
    assert r.outcome is OpeningOutcome.OPENED
    assert max(r.duties) == pytest.approx(CFG.opening.wind_motor_v / 11.1)


def test_snap_found_from_current_alone_without_a_band_switch():
    r = run(sense=lambda t, s: dataclasses.replace(s, band_closed=None))
    assert r.outcome is OpeningOutcome.OPENED and r.bench.ready_to_trigger


def test_locked_spool_is_a_jam_after_a_retry():
    bench = SpoolBench(CFG)
    bench.spool.jam = True
    r = run(bench)
    assert r.outcome is OpeningOutcome.JAMMED and r.routine.report.attempts == CFG.opening.max_attempts
    assert_ends_with_stop(r)
    assert r.routine.report.elapsed_s < 1.0


def test_band_that_does_not_snap_is_a_jam_and_the_line_is_backed_off():
    stuck = with_changes(CFG, opening_force_n=200.0)  # far beyond what the stall threshold allows
    r = run(SpoolBench(stuck), cfg=stuck)
    assert r.outcome is OpeningOutcome.JAMMED and r.routine.report.attempts == 2
    stall_torque_nm = (CFG.opening.stall_current_a - 0.1) * r.bench.spool.motor.torque_constant_nm_per_a
    assert r.peak_tension_n < 1.5 * stall_torque_nm / CFG.spool_radius_m  # stopped near the stall threshold
    assert float(r.bench.spool.line_tension_n) == 0.0  # backed off: the non-back-drivable gearbox holds no load
    assert_ends_with_stop(r)


def test_broken_cable_after_travel_without_load():
    bench = SpoolBench(CFG)
    bench.spool.broken_cable = True
    r = run(bench)
    assert r.outcome is OpeningOutcome.BROKEN_CABLE
    assert r.routine.report.wound_m == pytest.approx(CFG.opening.max_no_load_travel_m, abs=0.0005)
    assert_ends_with_stop(r)


def test_encoder_counts_stopping_degrades_and_still_opens():
    bench = SpoolBench(CFG)
    bench.spool.encoder_missing = True
    r = run(bench)
    assert r.outcome is OpeningOutcome.OPENED_DEGRADED
    assert "no encoder counts" in r.routine.report.degraded
    assert r.bench.ready_to_trigger  # the timed unwind paid the line out far enough


def test_no_encoder_at_all_opens_in_degraded_mode():
    r = run(sense=lambda t, s: dataclasses.replace(s, spool_angle_rad=math.nan))
    assert r.outcome is OpeningOutcome.OPENED_DEGRADED and r.routine.report.degraded == "no encoder"
    assert r.bench.ready_to_trigger
    assert_ends_with_stop(r)


def test_disconnected_motor():
    bench = SpoolBench(CFG)
    bench.spool.motor_disconnected = True
    r = run(bench)
    assert r.outcome is OpeningOutcome.MOTOR_DISCONNECTED
    assert r.routine.report.elapsed_s < CFG.opening.spin_up_s + CFG.opening.open_circuit_hold_s + 0.02
    assert_ends_with_stop(r)


def test_low_supply_refused_before_driving():
    bench = SpoolBench(CFG)
    bench.spool.low_supply = True  # 4.2 V
    r = run(bench)
    assert r.outcome is OpeningOutcome.LOW_SUPPLY and set(r.duties) == {0.0}
    r = run(sense=lambda t, s: dataclasses.replace(s, error_flags=JRK_NO_POWER))
    assert r.outcome is OpeningOutcome.LOW_SUPPLY and set(r.duties) == {0.0}


def test_band_already_flat_needs_no_opening():
    r = run(SpoolBench(CFG, band_closed=False))
    assert r.outcome is OpeningOutcome.ALREADY_OPEN and set(r.duties) == {0.0}


def test_controller_error_while_winding():
    r = run(sense=lambda t, s: dataclasses.replace(s, error_flags=JRK_SERIAL_TIMEOUT if t > 0.5 else 0))
    assert r.outcome is OpeningOutcome.CONTROLLER_ERROR
    assert_ends_with_stop(r)


def test_lost_samples_stop_the_motor():
    frozen: list[SpoolState] = []

    def sense(t, s):
        if t < 0.4:
            return s
        if not frozen:
            frozen.append(s)
        return frozen[0]  # the driver keeps returning the same, ever older sample

    r = run(sense=sense)
    assert r.outcome is OpeningOutcome.COMM_LOST
    assert r.routine.report.elapsed_s == pytest.approx(0.4 + CFG.opening.comm_timeout_s, abs=2 * STEP_S)
    assert_ends_with_stop(r)
    r = run(sense=lambda t, s: None if t > 0.3 else s)
    assert r.outcome is OpeningOutcome.COMM_LOST


def test_non_finite_samples_are_not_used():
    r = run(sense=lambda t, s: dataclasses.replace(s, current_a=math.nan) if 0.3 < t < 0.33 else s)
    assert r.outcome is OpeningOutcome.OPENED


def test_overall_timeout():
    slow = with_changes(CFG, opening=with_changes(CFG.opening, timeout_s=0.5))
    r = run(cfg=slow)
    assert r.outcome is OpeningOutcome.TIMEOUT
    assert_ends_with_stop(r)
