"""Mocap, IMU and joint-encoder models: rates, latency, noise statistics, dropouts, truth when off."""

from __future__ import annotations

import math

import numpy as np
import pytest

from companion import frames
from companion.config import EncoderConfig, ImuSensorConfig, MocapSensorConfig, with_changes
from companion.errors import InputRejected
from sim.sensors import ImuSensor, JointEncoder, MocapSensor

MOCAP = MocapSensorConfig()
QUIET_MOCAP = with_changes(MOCAP, pos_noise_m=0.0, att_noise_rad=0.0, dropout_prob=0.0)
IDENTITY = np.array([1.0, 0.0, 0.0, 0.0])
PHYSICS_DT_S = 1e-3


def rng(seed: int = 1) -> np.random.Generator:
    return np.random.default_rng(seed)


def visible_frames(sensor: MocapSensor, duration_s: float, pos_of_t=lambda t: np.zeros(3), t0_s: float = 0.0):
    """Record at the physics rate and collect each newly visible frame."""
    seen = []
    for k in range(int(round(duration_s / PHYSICS_DT_S)) + 1):
        t = t0_s + k * PHYSICS_DT_S
        sensor.record(t, pos_of_t(t), IDENTITY)
        frame = sensor.latest(t)
        if frame is not None and (not seen or frame.frame_number != seen[-1][1].frame_number):
            seen.append((t, frame))
    return seen


# --- mocap ------------------------------------------------------------------------------------

def test_mocap_frames_are_at_exactly_120_hz_and_appear_exactly_latency_later():
    seen = visible_frames(MocapSensor(QUIET_MOCAP, rng()), 1.0)
    capture = np.array([f.t_s for _, f in seen])
    numbers = np.array([f.frame_number for _, f in seen])
    np.testing.assert_array_equal(numbers, np.arange(len(seen)))
    np.testing.assert_allclose(capture, numbers / 120.0, atol=1e-12)
    # 10 ms latency: a frame becomes visible on the first physics step at or after capture + 10 ms
    first_seen = np.array([t for t, _ in seen])
    expected = np.ceil((capture + MOCAP.latency_s) / PHYSICS_DT_S - 1e-6) * PHYSICS_DT_S
    np.testing.assert_allclose(first_seen, expected, atol=1e-12)
    assert all(f.latency_s == MOCAP.latency_s and f.tracking_valid for _, f in seen)


def test_mocap_latency_boundary_is_exact():
    sensor = MocapSensor(QUIET_MOCAP, rng())
    sensor.record(0.0, np.zeros(3), IDENTITY)
    sensor.record(1.0 / 120.0, np.ones(3), IDENTITY)
    assert sensor.latest(MOCAP.latency_s - 1e-6) is None
    assert sensor.latest(MOCAP.latency_s).frame_number == 0
    assert sensor.latest(1.0 / 120.0 + MOCAP.latency_s - 1e-6).frame_number == 0
    assert sensor.latest(1.0 / 120.0 + MOCAP.latency_s).frame_number == 1


def test_mocap_pose_is_taken_at_the_capture_instant_between_physics_steps():
    velocity = np.array([1.0, -2.0, 0.5])
    # physics steps offset from the frame grid by half a step
    seen = visible_frames(MocapSensor(QUIET_MOCAP, rng()), 0.5, lambda t: velocity * t, t0_s=0.0005)
    for _, frame in seen:
        np.testing.assert_allclose(frame.pos_enu_m, velocity * frame.t_s, atol=1e-12)
    assert seen[0][1].frame_number == 1  # the first frame after the first record


def test_mocap_noise_statistics_match_the_config():
    cfg = with_changes(MOCAP, dropout_prob=0.0)
    sensor = MocapSensor(cfg, rng(7))
    q_true = frames.euler_zyx_to_quat(np.array([0.1, -0.2, 0.7]))
    pos_err, att_err = [], []
    for k in range(6000):
        t = k / cfg.rate_hz
        sensor.record(t, np.array([1.0, 2.0, 3.0]), q_true)
        frame = sensor.latest(t + cfg.latency_s)
        pos_err.append(frame.pos_enu_m - [1.0, 2.0, 3.0])
        delta = frames.quat_multiply(frames.quat_conjugate(q_true), frame.q_wxyz)
        att_err.append(2.0 * delta[1:] * np.sign(delta[0]))
    pos_err, att_err = np.array(pos_err), np.array(att_err)
    np.testing.assert_allclose(pos_err.std(axis=0), cfg.pos_noise_m, rtol=0.05)
    np.testing.assert_allclose(att_err.std(axis=0), cfg.att_noise_rad, rtol=0.05)
    assert np.all(np.abs(pos_err.mean(axis=0)) < 4 * cfg.pos_noise_m / math.sqrt(6000))
    assert np.all(np.abs(np.linalg.norm(frame.q_wxyz) - 1.0) < 1e-12)


def test_mocap_random_dropout_fraction_matches_the_probability():
    cfg = with_changes(QUIET_MOCAP, dropout_prob=0.1)
    sensor = MocapSensor(cfg, rng(3))
    numbers = []
    for k in range(6000):
        t = k / cfg.rate_hz
        sensor.record(t, np.zeros(3), IDENTITY)
        frame = sensor.latest(t + cfg.latency_s)
        if frame is not None and (not numbers or frame.frame_number != numbers[-1]):
            numbers.append(frame.frame_number)
    lost_fraction = 1.0 - len(numbers) / 6000
    assert lost_fraction == pytest.approx(0.1, abs=3 * math.sqrt(0.09 / 6000))
    assert sensor.frames_lost == 6000 - len(numbers)
    assert np.all(np.diff(numbers) >= 1)  # gaps in the frame numbers mark the lost frames


def test_forced_dropout_produces_no_new_frames_and_leaves_the_others_unchanged():
    cfg = with_changes(MOCAP, dropout_prob=0.0)
    plain = visible_frames(MocapSensor(cfg, rng(5)), 2.0)
    forced_sensor = MocapSensor(cfg, rng(5))
    forced_sensor.force_dropout(1.0, 1.5)
    forced = visible_frames(forced_sensor, 2.0)
    captured = np.array([f.t_s for _, f in forced])
    assert not np.any((captured >= 1.0 - 1e-9) & (captured < 1.5 - 1e-9))
    assert captured[captured < 1.0].max() == pytest.approx(119 / 120)
    assert captured[captured >= 1.5].min() == pytest.approx(1.5)
    # across the window the newest visible frame just ages
    last_before = forced_sensor_latest_at(cfg, 1.4)
    assert last_before.t_s == pytest.approx(119 / 120)
    # the frames outside the window carry the very same noise as without the forced dropout
    plain_by_number = {f.frame_number: f for _, f in plain}
    for _, f in forced:
        np.testing.assert_array_equal(f.pos_enu_m, plain_by_number[f.frame_number].pos_enu_m)


def forced_sensor_latest_at(cfg: MocapSensorConfig, t_end_s: float):
    sensor = MocapSensor(cfg, rng(5))
    sensor.force_dropout(1.0, 1.5)
    for k in range(int(round(t_end_s / PHYSICS_DT_S)) + 1):
        sensor.record(k * PHYSICS_DT_S, np.zeros(3), IDENTITY)
    return sensor.latest(t_end_s)


def test_mocap_disabled_gives_exact_truth_at_once():
    sensor = MocapSensor(MOCAP, rng(), enabled=False)
    q = frames.euler_zyx_to_quat(np.array([0.3, 0.1, -1.0]))
    sensor.record(0.0123, np.array([1.0, 2.0, 3.0]), q)
    frame = sensor.latest(0.0123)
    assert frame.t_s == 0.0123 and frame.latency_s == 0.0
    np.testing.assert_array_equal(frame.pos_enu_m, [1.0, 2.0, 3.0])
    np.testing.assert_allclose(frame.q_wxyz, q, atol=1e-15)


def test_mocap_rejects_non_finite_input_and_bad_windows():
    sensor = MocapSensor(MOCAP, rng())
    with pytest.raises(InputRejected, match="pos_enu_m"):
        sensor.record(0.0, np.array([0.0, np.nan, 0.0]), IDENTITY)
    with pytest.raises(InputRejected, match="t1_s"):
        sensor.force_dropout(2.0, 1.0)


def test_mocap_is_deterministic_for_a_seed():
    a = visible_frames(MocapSensor(MOCAP, rng(11)), 0.3)
    b = visible_frames(MocapSensor(MOCAP, rng(11)), 0.3)
    assert [f.frame_number for _, f in a] == [f.frame_number for _, f in b]
    np.testing.assert_array_equal(np.array([f.q_wxyz for _, f in a]), np.array([f.q_wxyz for _, f in b]))


def test_a_batch_of_trackers_sees_each_trial_as_its_own_tracker_would():
    """Per trial its own stream, latency, noise, loss rate and dropout windows: the batch's
    newest frame of each trial is the one that trial's own tracker shows, at every step."""
    cfgs = [with_changes(MOCAP, latency_s=0.005, dropout_prob=0.2), with_changes(MOCAP, latency_s=0.02),
            with_changes(MOCAP, latency_s=0.012, pos_noise_m=0.002, att_noise_rad=0.0)]
    windows = [((0.10, 0.20), (np.nan, np.nan)), ((0.05, 0.15), (0.30, 0.33)), ((np.nan, np.nan), (np.nan, np.nan))]
    batch = MocapSensor(cfgs, [rng(10 + k) for k in range(3)], batch_shape=(3,))
    singles = [MocapSensor(c, rng(10 + k)) for k, c in enumerate(cfgs)]
    for j in range(2):
        batch.force_dropout(np.array([w[j][0] for w in windows]), np.array([w[j][1] for w in windows]))
    for single, trial_windows in zip(singles, windows):
        for t0, t1 in trial_windows:
            if not math.isnan(t0):
                single.force_dropout(t0, t1)
    later = [with_changes(c, latency_s=0.03 - 0.01 * k) for k, c in enumerate(cfgs)]
    for k in range(400):
        t = k * PHYSICS_DT_S
        if k == 250:  # new settings mid-run: the frames captured from now on carry them
            batch.configure(later)
            for single, cfg in zip(singles, later):
                single.configure(cfg)
        pos = np.array([[t, 0.0, 1.0], [0.0, -t, 1.0], [0.5 * t, t, 2.0]])
        q = frames.euler_zyx_to_quat(np.array([[0.1 * t, 0.0, 0.0], [0.0, 0.2, -t], [0.0, 0.0, 3.0]]))
        batch.record(t, pos, q)
        frames_now = batch.latest(t)
        for i, single in enumerate(singles):
            single.record(t, pos[i], q[i])
            mine = single.latest(t)
            if mine is None:
                assert not frames_now.tracking_valid[i] and frames_now.frame_number[i] == -1
                continue
            assert frames_now.tracking_valid[i] and frames_now.frame_number[i] == mine.frame_number
            assert frames_now.t_s[i] == mine.t_s and frames_now.latency_s[i] == mine.latency_s
            np.testing.assert_array_equal(frames_now.pos_enu_m[i], mine.pos_enu_m)
            np.testing.assert_allclose(frames_now.q_wxyz[i], mine.q_wxyz, rtol=0.0, atol=1e-15)
    assert list(batch.frames_lost) == [s.frames_lost for s in singles]
    assert singles[0].frames_lost > 12 > singles[2].frames_lost  # its window and its 20 % loss rate


# --- IMU --------------------------------------------------------------------------------------

IMU = ImuSensorConfig()


def test_imu_samples_at_the_configured_rate_when_called_every_physics_step():
    imu = ImuSensor(IMU, rng())
    stamps = []
    for k in range(1001):
        sample = imu.sample(k * PHYSICS_DT_S, np.zeros(3), np.zeros(3))
        if not stamps or sample.t_s != stamps[-1]:
            stamps.append(sample.t_s)
    assert len(stamps) == 251  # 250 Hz over 1 s, both ends included
    np.testing.assert_allclose(np.diff(stamps), 1.0 / IMU.rate_hz, atol=1e-12)


def test_imu_bias_is_constant_and_noise_is_white_with_the_configured_std():
    imu = ImuSensor(IMU, rng(21))
    gyro_true = np.array([0.1, -0.2, 0.3])
    accel_true = np.array([0.0, 0.0, 9.81])
    n = 20000
    gyro = np.empty((n, 3))
    accel = np.empty((n, 3))
    for k in range(n):
        s = imu.sample(k / IMU.rate_hz, gyro_true, accel_true)
        gyro[k], accel[k] = s.gyro_flu_rad_s, s.accel_flu_m_s2
    np.testing.assert_allclose(gyro.mean(axis=0) - gyro_true, imu.gyro_bias_flu_rad_s,
                               atol=4 * IMU.gyro_noise_rad_s / math.sqrt(n))
    np.testing.assert_allclose(accel.mean(axis=0) - accel_true, imu.accel_bias_flu_m_s2,
                               atol=4 * IMU.accel_noise_m_s2 / math.sqrt(n))
    np.testing.assert_allclose(gyro.std(axis=0), IMU.gyro_noise_rad_s, rtol=0.03)
    np.testing.assert_allclose(accel.std(axis=0), IMU.accel_noise_m_s2, rtol=0.03)
    lag1 = np.corrcoef(gyro[:-1, 0], gyro[1:, 0])[0, 1]
    assert abs(lag1) < 4 / math.sqrt(n)


def test_imu_turn_on_bias_spread_over_seeds_matches_the_config():
    biases = np.array([ImuSensor(IMU, rng(seed)).gyro_bias_flu_rad_s for seed in range(500)])
    assert biases.std() == pytest.approx(IMU.gyro_bias_rad_s, rel=0.1)
    assert abs(biases.mean()) < 4 * IMU.gyro_bias_rad_s / math.sqrt(biases.size)


def test_imu_disabled_gives_exact_truth_every_call():
    imu = ImuSensor(IMU, rng(), enabled=False)
    for t in (0.0, 0.0005, 0.0011):
        s = imu.sample(t, np.array([1.0, 2.0, 3.0]), np.array([0.0, 0.0, 9.8]))
        assert s.t_s == t
        np.testing.assert_array_equal(s.gyro_flu_rad_s, [1.0, 2.0, 3.0])
        np.testing.assert_array_equal(s.accel_flu_m_s2, [0.0, 0.0, 9.8])


QUIET_IMU = with_changes(IMU, gyro_noise_rad_s=0.0, gyro_bias_rad_s=0.0, accel_noise_m_s2=0.0, accel_bias_m_s2=0.0)


def test_a_misaligned_imu_reads_the_body_rates_in_its_own_axes():
    """A sensor mounted rolled by +θ about body x sees a level vehicle's gravity lean toward its
    own +y: (0, g sin θ, g cos θ); a yaw rate about body z appears partly about its −y."""
    theta = 0.02
    imu = ImuSensor(with_changes(QUIET_IMU, vibration_accel_m_s2_per_n=0.0, vibration_gyro_rad_s_per_n=0.0), rng(),
                    misalignment_rad=(theta, 0.0, 0.0))
    s = imu.sample(0.0, np.array([0.0, 0.0, 1.0]), np.array([0.0, 0.0, 9.81]), rotor_thrust_n=np.full(4, 7.0))
    np.testing.assert_allclose(s.accel_flu_m_s2, [0.0, 9.81 * math.sin(theta), 9.81 * math.cos(theta)], atol=1e-12)
    np.testing.assert_allclose(s.gyro_flu_rad_s, [0.0, math.sin(theta), math.cos(theta)], atol=1e-12)


def test_rotor_vibration_grows_with_thrust_and_is_averaged_over_each_sample():
    thrust = np.array([6.5, 7.0, 7.5, 8.0])  # distinct rates: the rotors' shaking adds in power
    imu = ImuSensor(QUIET_IMU, rng(3))
    n = 20000
    accel = np.array([imu.sample(k / IMU.rate_hz, np.zeros(3), np.zeros(3), thrust).accel_flu_m_s2 for k in range(n)])
    span = IMU.rotor_hz_per_sqrt_n * np.sqrt(thrust) / IMU.rate_hz
    power = (IMU.vibration_accel_m_s2_per_n * thrust) ** 2 * (np.sinc(span) ** 2
                                                             + IMU.blade_pass_ratio ** 2 * np.sinc(2 * span) ** 2) / 2
    assert np.mean(np.sum(accel ** 2, axis=1)) == pytest.approx(power.sum(), rel=0.05)
    still = ImuSensor(QUIET_IMU, rng(3))
    np.testing.assert_array_equal(still.sample(0.0, np.zeros(3), np.zeros(3), np.zeros(4)).accel_flu_m_s2, 0.0)


def test_a_batch_of_imus_reads_as_each_trial_alone():
    """Per trial its own stream (biases, vibration axes and phases, noise) and misalignment."""
    tilts = [(0.0, 0.0, 0.0), (0.01, -0.02, 0.0), (0.0, 0.0, 0.03)]
    batch = ImuSensor(IMU, [rng(30 + k) for k in range(3)], misalignment_rad=np.array(tilts), batch_shape=(3,))
    singles = [ImuSensor(IMU, rng(30 + k), misalignment_rad=tilt) for k, tilt in enumerate(tilts)]
    for k in range(60):
        t = k * PHYSICS_DT_S
        gyro = np.array([[0.1, 0.0, t], [0.0, -t, 0.2], [t, t, 0.0]])
        accel = np.array([[0.0, 0.0, 9.8], [0.3, 0.0, 9.7], [0.0, -0.2, 9.9]])
        thrust = np.array([[6.0, 6.5, 7.0, 7.5], [0.0, 0.0, 0.0, 0.0], [8.0, 8.0, 8.0, 8.0]])
        sample = batch.sample(t, gyro, accel, thrust)
        for i, single in enumerate(singles):
            mine = single.sample(t, gyro[i], accel[i], thrust[i])
            assert sample.t_s == mine.t_s
            np.testing.assert_allclose(sample.gyro_flu_rad_s[i], mine.gyro_flu_rad_s, rtol=0.0, atol=1e-15)
            np.testing.assert_allclose(sample.accel_flu_m_s2[i], mine.accel_flu_m_s2, rtol=0.0, atol=1e-14)


# --- joint encoder ----------------------------------------------------------------------------

def test_encoder_quantises_to_4096_counts_per_turn():
    enc = JointEncoder(EncoderConfig())
    step = 2.0 * math.pi / 4096
    assert enc.step_rad == pytest.approx(step)
    angles = np.linspace(-1.5, 2.5, 20001)
    measured = enc.measure(angles)
    counts = measured / step
    np.testing.assert_allclose(counts, np.round(counts), atol=1e-9)
    assert np.max(np.abs(measured - angles)) <= step / 2 + 1e-12
    levels = np.unique(np.round(counts))
    np.testing.assert_array_equal(np.diff(levels), 1.0)  # every count appears: one step = 2π/4096
    assert enc.measure(np.array([0.4 * step, 0.6 * step, -0.6 * step])).tolist() == pytest.approx([0.0, step, -step])


def test_encoder_disabled_is_exact():
    enc = JointEncoder(EncoderConfig(), enabled=False)
    np.testing.assert_array_equal(enc.measure(np.array([0.1234567, -1.0])), [0.1234567, -1.0])
