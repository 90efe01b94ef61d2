"""The estimator's mocap gate: what a glitch, a burst, a re-calibration jump and fast flight do to
the estimate. Frames are made as the simulator's mocap makes them (120 Hz, 10 ms latency, the
configured noise), the IMU reads the true specific force, the estimator runs at the loop's 200 Hz."""

import math

import numpy as np
import pytest

from companion import frames
from companion.config import EstimatorConfig, MocapSensorConfig, SafetyConfig
from companion.core.estimation import PoseVerdict, StateEstimator, gate_distance_sq, is_pose, reachable
from companion.frames import rotation_vector
from companion.types import Chi, ImuSample, PoseSample

SAFETY = SafetyConfig()
MOCAP = MocapSensorConfig()
FRAME_S = 1.0 / MOCAP.rate_hz
TICK_S = 1.0 / 200.0
HOVER_ENU_M = np.array([0.2, -0.1, 1.0])
N_REACQUIRE = EstimatorConfig().reacquire_frames


def hover(t_s):
    """(position, acceleration) of the truth at ``t_s``."""
    return HOVER_ENU_M, np.zeros(3)


def untouched(k, pos_enu_m):
    return pos_enu_m


def flown(trajectory, t_end_s, corrupt=untouched, dropped=lambda k: False, stalled=lambda t_s: False, seed=0):
    """Run an estimator over ``trajectory``; frame k's measured position is ``corrupt(k, noisy truth)``,
    a frame with ``dropped(k)`` never arrives, and no tick runs while ``stalled(t)`` (a loaded host).
    Returns (estimator, t, estimated and true positions, pose ages, {frame number: verdict})."""
    rng = np.random.default_rng(seed)
    estimator = StateEstimator(safety=SAFETY)
    made: dict[int, PoseSample] = {}
    verdicts: dict[int, PoseVerdict] = {}
    rows = []
    newest = None
    for i in range(round(t_end_s / TICK_S) + 1):
        t = i * TICK_S
        k = math.floor((t - MOCAP.latency_s) / FRAME_S + 1e-9)
        if k >= 0 and k not in made:
            true_pos = trajectory(k * FRAME_S)[0]
            noisy = true_pos + rng.normal(0.0, MOCAP.pos_noise_m, 3)
            q = frames.quat_normalize(np.concatenate([[1.0], rng.normal(0.0, 0.5 * MOCAP.att_noise_rad, 3)]))
            made[k] = PoseSample(t_s=k * FRAME_S, pos_enu_m=corrupt(k, noisy), q_wxyz=q, latency_s=MOCAP.latency_s,
                                 frame_number=k)
            if not dropped(k):
                newest = made[k]
        if stalled(t):
            continue
        pos, acc = trajectory(t)
        imu = ImuSample(t_s=t, gyro_flu_rad_s=rng.normal(0.0, 0.003, 3),
                        accel_flu_m_s2=acc + np.array([0.0, 0.0, frames.GRAVITY_M_S2]) + rng.normal(0.0, 0.05, 3))
        judged = sum(estimator.stats.verdicts.values())
        est = estimator.update(t, newest, imu, None)
        if sum(estimator.stats.verdicts.values()) > judged:
            verdicts[newest.frame_number] = estimator.stats.last_verdict
        if est is not None:
            rows.append((t, *est.chi[Chi.POS], *pos, est.pose_age_s))
    rows = np.array(rows)
    return estimator, rows[:, 0], rows[:, 1:4], rows[:, 4:7], rows[:, 7], verdicts


def away_from(estimated, reference):
    return np.linalg.norm(estimated - reference, axis=-1)


def test_one_2_m_glitch_frame_in_hover_moves_the_estimate_under_1_cm_and_is_counted():
    glitch_k, glitch_m = 120, 2.0 * np.array([0.6, -0.64, 0.48])
    estimator, t, est, true, _, verdicts = flown(hover, 2.0, corrupt=lambda k, pos: pos + glitch_m * (k == glitch_k))
    settled = t > 0.5
    assert away_from(est[settled], true[settled]).max() < 0.01
    assert estimator.stats.rejected == 1 and verdicts[glitch_k] is not PoseVerdict.ACCEPTED
    assert estimator.accepted_pose.frame_number != glitch_k and estimator.stats.tracks_lost == 0


def test_a_burst_of_20_glitches_of_half_a_metre_to_5_m_moves_the_estimate_under_2_cm():
    rng = np.random.default_rng(11)
    burst = range(120, 140)
    directions = rng.normal(size=(len(burst), 3))
    offsets = dict(zip(burst, rng.uniform(0.5, 5.0, (len(burst), 1)) * directions
                       / np.linalg.norm(directions, axis=1, keepdims=True)))
    estimator, t, est, true, ages, verdicts = flown(hover, 2.5, corrupt=lambda k, pos: pos + offsets.get(k, 0.0))
    settled = t > 0.5
    assert away_from(est[settled], true[settled]).max() < 0.02
    assert estimator.stats.rejected == len(burst) and all(verdicts[k] is not PoseVerdict.ACCEPTED for k in burst)
    assert estimator.stats.tracks_lost == 0 and ages.max() < SAFETY.pose_lost_s  # a held pose, never a lost one


def test_a_sustained_0_3_m_jump_ends_as_pose_lost_then_is_reacquired_at_the_new_position_without_snapping():
    jump_s, offset = 1.0, np.array([0.3, 0.0, 0.0])
    jump_k = math.ceil(jump_s / FRAME_S)
    estimator, t, est, true, ages, verdicts = flown(hover, jump_s + 1.2,
                                                    corrupt=lambda k, pos: pos + offset * (k >= jump_k))
    lost = ages > SAFETY.pose_lost_s
    assert lost.any() and estimator.stats.tracks_lost == 1  # the safety layer's pose lost: the autopilot lands
    t_lost = t[lost][0]
    assert t_lost == pytest.approx(jump_k * FRAME_S + SAFETY.pose_lost_s, abs=2 * FRAME_S)
    before_loss = (t > 0.5) & (t < t_lost)
    assert away_from(est[before_loss], true[before_loss]).max() < 0.01  # the gate never opened to the jump
    reacquired = [k for k, v in verdicts.items() if v is PoseVerdict.REACQUIRED]
    assert len(reacquired) == 1 and estimator.stats.verdicts[PoseVerdict.REACQUIRED] == 1
    # counted from the loss on: N − 1 consistent frames held back, the N-th restarts the track
    assert estimator.stats.verdicts[PoseVerdict.REACQUIRING] == N_REACQUIRE - 1
    assert reacquired[0] * FRAME_S + MOCAP.latency_s - t_lost < N_REACQUIRE * FRAME_S
    after = t > reacquired[0] * FRAME_S + MOCAP.latency_s + TICK_S
    assert away_from(est[after], true[after] + offset).max() < 0.01
    # every estimate is on the old track or the new one: one clean re-initialisation, no blend between
    settled = t > 0.5
    nearest = np.minimum(away_from(est[settled], true[settled]), away_from(est[settled], true[settled] + offset))
    assert nearest.max() < 0.01


def test_reacquisition_waits_for_n_consecutive_consistent_frames():
    """After a loss the frames come back, every N-th a glitch: no run is long enough until they stop."""
    gap = range(120, 120 + round((SAFETY.pose_lost_s + 0.1) / FRAME_S))
    glitchy_until = gap[-1] + 5 * N_REACQUIRE

    def corrupt(k, pos):
        return pos + np.array([0.0, 0.0, 1.5]) if gap[-1] < k <= glitchy_until and k % N_REACQUIRE == 0 else pos

    estimator, t, est, true, ages, verdicts = flown(hover, 2.5, corrupt=corrupt, dropped=lambda k: k in gap)
    reacquired = [k for k, v in verdicts.items() if v is PoseVerdict.REACQUIRED]
    assert estimator.stats.tracks_lost == 1 and len(reacquired) == 1
    assert glitchy_until < reacquired[0] <= glitchy_until + N_REACQUIRE
    assert away_from(est, true)[t > 0.5].max() < 0.01


def test_a_stalled_estimator_that_wakes_to_a_track_it_mispredicted_follows_it_without_a_rejection():
    """The host stalls 150 ms just as the vehicle starts a 6 m/s² manoeuvre: the prediction wakes
    7 cm off an unbroken mocap track, which is the vehicle, so it is fused, not locked out."""
    start_s, accel, stall_s = 1.0, np.array([6.0, 0.0, 0.0]), 0.15

    def trajectory(t_s):
        moving = max(t_s - start_s, 0.0)
        return HOVER_ENU_M + 0.5 * accel * moving ** 2, accel * (t_s >= start_s)

    estimator, t, est, true, ages, _ = flown(trajectory, 1.6, stalled=lambda t_s: start_s <= t_s < start_s + stall_s)
    assert estimator.stats.rejected == 0 and estimator.stats.tracks_lost == 0
    woke = t >= start_s + stall_s
    assert away_from(est[woke], true[woke]).max() < 0.02
    assert away_from(est[t > start_s + stall_s + 0.2], true[t > start_s + stall_s + 0.2]).max() < 0.01
    assert ages.max() < SAFETY.pose_stale_s + 0.02


def test_flight_at_the_speed_and_acceleration_limits_is_never_rejected():
    """From hover to the configured speed limit at the acceleration limit, cruise, and stop."""
    v_max, a_max = SAFETY.max_speed_m_s, SAFETY.max_accel_m_s2
    direction = np.array([0.6, -0.64, 0.48])
    t0, ramp_s, cruise_s = 0.5, v_max / a_max, 1.0

    def trajectory(t_s):
        tau = t_s - t0
        speeding_up, cruising = np.clip(tau, 0.0, ramp_s), np.clip(tau - ramp_s, 0.0, cruise_s)
        slowing = np.clip(tau - ramp_s - cruise_s, 0.0, ramp_s)
        along = 0.5 * a_max * speeding_up ** 2 + v_max * (cruising + slowing) - 0.5 * a_max * slowing ** 2
        accel = a_max if 0.0 <= tau < ramp_s else -a_max if ramp_s + cruise_s <= tau < 2 * ramp_s + cruise_s else 0.0
        return HOVER_ENU_M + along * direction, accel * direction

    estimator, t, est, true, _, _ = flown(trajectory, t0 + 2 * ramp_s + cruise_s + 0.5)
    assert np.linalg.norm(trajectory(t0 + ramp_s + 0.5)[0] - trajectory(t0 + ramp_s)[0]) == pytest.approx(0.5 * v_max)
    assert estimator.stats.rejected == 0
    assert away_from(est[t > 0.5], true[t > 0.5]).max() < 0.01


def test_what_can_never_be_a_pose_is_rejected_and_never_becomes_the_accepted_pose():
    estimator = StateEstimator(safety=SAFETY)
    good = PoseSample(t_s=0.0, pos_enu_m=HOVER_ENU_M.copy(), q_wxyz=np.array([1.0, 0.0, 0.0, 0.0]), frame_number=0)
    estimator.update(0.01, good, None, None)
    bad = [dict(pos_enu_m=np.array([np.nan, 0.0, 1.0])), dict(pos_enu_m=np.array([0.0, np.inf, 1.0])),
           dict(q_wxyz=np.array([1.0, 0.0, 0.0, 0.2])), dict(q_wxyz=np.zeros(4))]
    for n, change in enumerate(bad, start=1):
        pose = PoseSample(**{"t_s": n * FRAME_S, "pos_enu_m": HOVER_ENU_M.copy(),
                             "q_wxyz": np.array([1.0, 0.0, 0.0, 0.0]), "frame_number": n, **change})
        est = estimator.update(n * FRAME_S + 0.01, pose, None, None)
        assert np.all(np.isfinite(est.chi))
    assert estimator.stats.verdicts[PoseVerdict.NOT_A_POSE] == len(bad) and estimator.accepted_pose is good


def test_the_gate_tests_work_on_a_leading_batch_dimension():
    rng = np.random.default_rng(3)
    p0, v0 = rng.normal(size=(5, 3)), rng.normal(size=(5, 3))
    cov0 = np.broadcast_to(np.diag([1e-4, 1e-2]), (5, 2, 2))
    dt = rng.uniform(0.01, 0.5, 5)
    pos = p0 + v0 * dt[:, None] + np.array([0.0, 0.001, 10.0, 0.0, 10.0])[:, None]
    q = frames.quat_normalize(rng.normal(size=(5, 4)))
    batch = reachable(pos, p0, v0, cov0, dt, 1e-6, 5.5, 5.0, 20.0)
    assert batch.tolist() == [True, True, False, True, False]
    poses = np.where(np.arange(5)[:, None] == 2, np.nan, pos)
    assert is_pose(poses, q).tolist() == [True, True, False, True, True]
    for i in range(5):  # one sample takes the scalar path: the same answers
        assert batch[i] == reachable(pos[i], p0[i], v0[i], cov0[i], dt[i], 1e-6, 5.5, 5.0, 20.0)
        np.testing.assert_allclose(rotation_vector(q)[i], rotation_vector(q[i]))
        assert gate_distance_sq(pos, dt)[i] == pytest.approx(gate_distance_sq(pos[i], dt[i]))
        assert is_pose(poses[i], q[i]) == is_pose(poses, q)[i]
    np.testing.assert_allclose(gate_distance_sq(pos, dt), [pos[i] @ pos[i] / dt[i] for i in range(5)])
    np.testing.assert_allclose(rotation_vector(-q), rotation_vector(q))  # q and −q are one rotation
