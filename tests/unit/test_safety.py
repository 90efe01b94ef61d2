"""The failsafe state machine and the predicates it is fed."""

import math

import numpy as np

from companion.config import SafetyConfig
from companion.core.safety import (Failsafe, FailsafeMachine, Fault, FaultKind, Severity, abort, geofence, pose_check,
                                   rates, stale, tilt)

CFG = SafetyConfig()


TICK_S = 0.005


def test_brief_pose_staleness_holds_then_recovers():
    fs = FailsafeMachine(CFG)
    stale = pose_check(0.2, CFG)
    assert fs.update(0.0, []) is Failsafe.NOMINAL
    assert fs.update(1.0, [stale]) is Failsafe.NOMINAL  # seen once: not yet confirmed
    assert fs.update(1.0 + TICK_S, [stale]) is Failsafe.HOLD
    assert fs.update(1.5, []) is Failsafe.NOMINAL


def test_one_late_sample_is_not_a_failsafe():
    """A 137 s hover through the real drivers on a loaded host held 11 times for samples a few
    milliseconds past the limit, each late at one tick only."""
    fs = FailsafeMachine(CFG)
    late = stale("joints", CFG.joints_stale_s + 0.008, CFG.joints_stale_s)
    for k in range(1000):
        assert fs.update(k * TICK_S, [late] if k % 50 == 7 else []) is Failsafe.NOMINAL
    assert not fs.history


def test_the_staleness_limits_fit_the_device_rates_and_the_failsafe_budget():
    mocap_period_s, imu_period_s, slowest_arm_read_s = 1 / 120, 1 / 200, 1 / 50  # SRC Motive; PX4 HIGHRES_IMU; driver
    assert CFG.pose_stale_s >= 10 * mocap_period_s and CFG.pose_stale_s < 0.4  # before EKF2 stops fusing vision
    assert 0.5 < CFG.pose_lost_s < 1.0  # a 0.5 s gap is flown through, a 1 s gap lands
    assert CFG.imu_stale_s >= 10 * imu_period_s and CFG.joints_stale_s >= 5 * slowest_arm_read_s


def test_persistent_fault_lands_after_hold_time():
    fs = FailsafeMachine(CFG)
    stale = pose_check(0.2, CFG)
    fs.update(1.0 - TICK_S, [stale])
    fs.update(1.0, [stale])
    assert fs.update(1.0 + CFG.hold_s - 0.01, [stale]) is Failsafe.HOLD
    assert fs.update(1.0 + CFG.hold_s, [stale]) is Failsafe.LAND
    # landing is never undone, even if the fault clears
    assert fs.update(10.0, []) is Failsafe.LAND


def test_severe_faults_skip_hold():
    for reason in (pose_check(CFG.pose_lost_s + 0.1, CFG), geofence(np.array([0.0, 0.0, 3.5]), CFG),
                   tilt(0.9, 0.0, CFG), rates(np.array([0.0, 7.0, 0.0]), CFG)):
        assert reason is not None
        fs = FailsafeMachine(CFG)
        assert fs.update(0.0, [reason]) is Failsafe.LAND, reason


def test_pose_age_thresholds_come_from_config():
    assert pose_check(CFG.pose_stale_s * 0.99, CFG) is None
    assert pose_check(CFG.pose_stale_s * 1.01, CFG).kind is FaultKind.STALE
    assert pose_check(CFG.pose_lost_s * 1.01, CFG).kind is FaultKind.POSE_LOST
    assert pose_check(math.nan, CFG).kind is FaultKind.POSE_LOST


def test_geofence_names_the_axis_and_limit():
    fault = geofence(np.array([0.0, -3.2, 1.0]), CFG)
    assert (fault.kind, fault.subject, fault.value, fault.limit) == (FaultKind.GEOFENCE, "y", -3.2, -3.0)
    assert str(fault) == "geofence: y = -3.20 m outside [-3, 3]"
    assert geofence(np.zeros(3) + [0, 0, 1.0], CFG) is None


def test_tilt_combines_roll_and_pitch():
    # 0.6 rad in each gives a thrust-axis tilt of ≈ 0.83 rad > 0.8
    assert tilt(0.6, 0.0, CFG) is None
    assert tilt(0.6, 0.6, CFG) is not None


def test_land_then_disarm_is_final():
    fs = FailsafeMachine(CFG)
    fs.land_now(2.0, abort("operator"))
    assert fs.state is Failsafe.LAND and fs.cause.kind is FaultKind.ABORT and fs.reason == "abort: operator"
    fs.landed(5.0)
    assert fs.update(6.0, [pose_check(1.0, CFG)]) is Failsafe.DISARMED
    assert [s for _, s, _ in fs.history] == [Failsafe.LAND, Failsafe.DISARMED]


def test_the_reaction_follows_the_kind_never_the_text():
    """A hold-class fault whose text reads like a severe one still holds first, and the other way round."""
    looks_severe = Fault(FaultKind.STALE, "geofence", 0.5, 0.25)
    assert str(looks_severe).startswith("geofence") and looks_severe.severity is Severity.HOLD
    fs = FailsafeMachine(CFG)
    assert fs.update(0.0, [looks_severe]) is Failsafe.NOMINAL
    assert fs.update(TICK_S, [looks_severe]) is Failsafe.HOLD
    plain = Fault(FaultKind.POSITION_ERROR, "position", 2.0, 1.0)
    assert FailsafeMachine(CFG).update(0.0, [plain]) is Failsafe.LAND
    assert {kind.severity for kind in FaultKind} == {Severity.HOLD, Severity.LAND}
