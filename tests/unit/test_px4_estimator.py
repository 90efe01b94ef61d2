"""The PX4 stand-in's estimator (sim/px4_estimator.py), fed as PX4 is fed: IMU samples at 250 Hz
with noise and a turn-on bias, vision poses at 50 Hz with mocap noise arriving late. The truth is a
known motion integrated here at 1 kHz; the estimator never sees it."""

from __future__ import annotations

import math
from collections import deque

import numpy as np
import pytest

from companion import frames
from companion.config import load_vehicle
from companion.types import ImuSample, PoseSample
from sim.px4_estimator import IMU_GYRO_CUTOFF_HZ, AngularVelocityFilter, Px4Estimator

CFG = load_vehicle()
G = frames.GRAVITY_M_S2
EV_DELAY_S = 0.010  # the configured EKF2_EV_DELAY (sim/world.py CONFIGURED_PARAMS)


def wobble(t):
    """Body rates (FLU) and world acceleration (ENU) of a vehicle rocking and sliding about."""
    omega = np.array([0.5 * math.sin(2.0 * t), 0.4 * math.cos(1.5 * t), 0.3 * math.sin(1.0 * t)])
    accel = np.array([0.8 * math.sin(1.3 * t), 0.6 * math.cos(0.9 * t), 0.3 * math.sin(2.0 * t)])
    return omega, accel


def at_rest(t):
    return np.zeros(3), np.zeros(3)


class Feed:
    """Integrates the motion at 1 kHz and feeds the estimator its IMU samples and delayed poses."""

    def __init__(self, motion, pos=(0.0, 0.0, 1.0), rpy=(0.0, 0.0, 0.0), seed=0, gyro_bias=None, pose_delay_s=EV_DELAY_S,
                 ev_delay_s=EV_DELAY_S, poses=True):
        self.motion, self.rng = motion, np.random.default_rng(seed)
        self.pos, self.vel = np.array(pos, float), np.zeros(3)
        self.q = frames.euler_zyx_to_quat(np.array(rpy, float))
        imu = CFG.sim.imu
        self.gyro_bias = self.rng.normal(0.0, imu.gyro_bias_rad_s, 3) if gyro_bias is None else np.asarray(gyro_bias)
        self.accel_bias = self.rng.normal(0.0, imu.accel_bias_m_s2, 3)
        self.pose_delay_s, self.ev_delay_s, self.poses = pose_delay_s, ev_delay_s, poses
        self.est = Px4Estimator(250.0)
        self.inbox: deque = deque()
        self.k = 0

    @property
    def t_s(self):
        return self.k * 0.001

    def run(self, seconds):
        """Returns per IMU sample: (t, position error m, attitude error rad) of the estimate."""
        rows = []
        for _ in range(int(round(seconds / 0.001))):
            omega, accel = self.motion(self.t_s)
            self.q = frames.quat_normalize(frames.quat_multiply(self.q, frames.quat_from_small_rotation(omega * 0.001)))
            self.pos = self.pos + self.vel * 0.001 + 0.5 * accel * 1e-6
            self.vel = self.vel + accel * 0.001
            self.k += 1
            if self.k % 4 == 0:
                self._imu(omega, accel)
                rows.append((self.t_s, np.linalg.norm(self.est.pos_enu_m - self.pos), self.attitude_error_rad()))
            if self.poses and self.k % 20 == 0:
                self._capture()
            while self.inbox and self.inbox[0][0] <= self.t_s + 1e-9:
                arrival, pose = self.inbox.popleft()
                self.est.vision(pose, arrival, self.ev_delay_s)
        return np.array(rows)

    def attitude_error_rad(self):
        return float(np.linalg.norm(frames.rotation_vector(frames.quat_multiply(frames.quat_conjugate(self.q),
                                                                                self.est.q_wxyz))))

    def _imu(self, omega, accel):
        imu = CFG.sim.imu
        specific_force = frames.quat_to_rotmat(self.q).T @ (accel + [0.0, 0.0, G])
        self.est.imu(ImuSample(self.t_s, omega + self.gyro_bias + self.rng.normal(0.0, imu.gyro_noise_rad_s, 3),
                               specific_force + self.accel_bias + self.rng.normal(0.0, imu.accel_noise_m_s2, 3)))

    def _capture(self):
        m = CFG.sim.mocap
        noise = frames.quat_from_small_rotation(self.rng.normal(0.0, m.att_noise_rad, 3))
        pos = self.pos + self.rng.normal(0.0, m.pos_noise_m, 3)
        pose = PoseSample(self.t_s, pos, frames.quat_multiply(self.q, noise))
        self.inbox.append((self.t_s + self.pose_delay_s, pose))


def test_converges_to_the_truth_with_poses_as_late_as_ekf2_ev_delay():
    feed = Feed(wobble)
    rows = feed.run(12.0)
    late = rows[:, 0] > 4.0
    assert rows[late, 1].max() < 0.003  # m (measured 0.7 mm)
    assert np.degrees(rows[late, 2].max()) < 0.2  # (measured 0.09°)
    speed = np.linalg.norm(feed.est.vel_enu_m_s - feed.vel)
    assert speed < 0.02  # m/s


def test_the_buffered_past_absorbs_a_long_delay():
    """Poses 80 ms late (longer than their 20 ms interval): compared with the state of 80 ms ago
    they correct nothing twice and the estimate stays within millimetres; treated as current
    (EKF2_EV_DELAY = 0) the same poses drag it centimetres behind the motion."""
    right = Feed(wobble, pose_delay_s=0.08, ev_delay_s=0.08).run(12.0)
    wrong = Feed(wobble, pose_delay_s=0.08, ev_delay_s=0.0).run(12.0)
    late = right[:, 0] > 4.0
    assert right[late, 1].max() < 0.004  # (measured 0.9 mm)
    assert wrong[late, 1].max() > 0.02  # (measured 11 cm, and 3.5° against 0.09°)
    assert np.degrees(right[late, 2].max()) < 0.2 < np.degrees(wrong[late, 2].max())


def test_a_gyro_bias_is_learnt():
    bias = np.array([0.02, -0.03, 0.015])
    feed = Feed(wobble, gyro_bias=bias)
    biases = []
    for _ in range(20):
        feed.run(0.5)
        biases.append(feed.est.gyro_bias_flu_rad_s)
    learnt = np.mean(biases[-8:], axis=0)  # the last 4 s
    np.testing.assert_allclose(learnt, bias, atol=0.002)  # rad/s (measured within 0.14 mrad/s)
    assert np.degrees(feed.attitude_error_rad()) < 0.2


def test_levels_on_the_accelerometer_before_the_first_pose():
    """At rest, tilted, with a gyro bias that alone would tip the estimate 4° in 10 s: the
    accelerometer keeps roll and pitch to within tenths of a degree (and learns the bias about
    x and y), as EKF2 does before vision; position and velocity stay at the origin, at rest."""
    bias = np.array([0.007, -0.005, 0.0])
    feed = Feed(at_rest, rpy=(0.1, -0.05, 0.0), gyro_bias=bias, poses=False)
    feed.run(10.0)
    est = feed.est
    assert not est.vision_aligned
    true_rp = frames.quat_to_euler_zyx(feed.q)[:2]
    est_rp = frames.quat_to_euler_zyx(est.q_wxyz)[:2]
    assert np.degrees(np.abs(est_rp - true_rp)).max() < 0.3  # (measured 0.02°)
    np.testing.assert_allclose(est.gyro_bias_flu_rad_s[:2], bias[:2], atol=0.001)
    assert np.all(est.pos_enu_m == 0.0) and np.all(est.vel_enu_m_s == 0.0)


def test_the_first_pose_resets_position_and_yaw_and_says_by_how_much():
    feed = Feed(at_rest, pos=(1.0, 2.0, 0.3), rpy=(0.0, 0.0, 0.8), poses=False)
    feed.run(0.5)
    est = feed.est
    assert est.reset_count == 0 and abs(est.yaw_rad) < 0.01  # no magnetometer: heading unknown, 0
    feed.poses = True
    feed.run(0.05)
    assert est.vision_aligned and est.reset_count == 1
    np.testing.assert_allclose(est.last_reset_pos_enu_m, [1.0, 2.0, 0.3], atol=0.002)
    assert est.last_reset_yaw_rad == pytest.approx(0.8, abs=0.01)
    np.testing.assert_allclose(est.pos_enu_m, [1.0, 2.0, 0.3], atol=0.002)
    assert est.yaw_rad == pytest.approx(0.8, abs=0.005)


def test_the_gyro_reaches_the_rate_loop_through_px4s_filters():
    rate_hz = 250.0
    filt = AngularVelocityFilter(rate_hz)
    dt = 1.0 / rate_hz
    # a steady rate passes unchanged, with no start-up transient
    for _ in range(50):
        filt.update(dt, [0.1, -0.2, 0.3])
    np.testing.assert_allclose(filt.rates, [0.1, -0.2, 0.3], atol=1e-12)
    np.testing.assert_allclose(filt.angular_accel, 0.0, atol=1e-9)
    # rotor vibration at 74 Hz (hover, sim/sensors.py) is cut to a fraction by the 30 Hz Butterworth
    out = []
    for k in range(500):
        filt.update(dt, [0.1 * math.sin(2 * math.pi * 74.0 * k * dt), 0.0, 0.0])
        out.append(filt.rates[0])
    gain = np.abs(out[250:]).max() / 0.1
    assert gain < (IMU_GYRO_CUTOFF_HZ / 74.0) ** 2  # second order (measured 0.09)
    # a steady angular acceleration comes out of the D-term path
    filt.reset()
    for k in range(100):
        filt.update(dt, [2.0 * k * dt, 0.0, 0.0])
    assert filt.angular_accel[0] == pytest.approx(2.0, rel=1e-6)


class Recorder:
    """Stands in for a feed's estimator: forwards every call to it and notes each call, with the
    estimate after every IMU sample."""

    def __init__(self, est: Px4Estimator):
        self.est, self.calls, self.after_imu = est, [], []

    def imu(self, sample):
        self.est.imu(sample)
        self.calls.append(("imu", sample))
        self.after_imu.append(state_of(self.est))

    def vision(self, pose, arrival, delay):
        self.est.vision(pose, arrival, delay)
        self.calls.append(("vision", pose, arrival, delay))

    def __getattr__(self, name):
        return getattr(self.est, name)


def state_of(est: Px4Estimator) -> np.ndarray:
    return np.concatenate([est.pos_enu_m, est.vel_enu_m_s, est.q_wxyz, est.gyro_bias_flu_rad_s, est.accel_bias_flu_m_s2,
                           est.rates_flu_rad_s, est.last_reset_pos_enu_m, np.stack([est.reset_count, est.last_reset_yaw_rad], -1)],
                          axis=-1)


def test_a_batch_estimates_each_trial_as_its_own_estimator_does():
    """Three trials fed differently: one throughout, one whose first pose comes late and turned,
    one whose poses stop for longer than EKF2_NOAID_TOUT and come back. The batch, given each
    trial's IMU samples and each pose as it reaches its trial, follows every trial's own estimator."""
    feeds = [Feed(wobble, seed=1), Feed(wobble, pos=(1.0, -2.0, 0.5), rpy=(0.1, -0.05, 2.0), seed=2),
             Feed(at_rest, rpy=(0.0, 0.0, -1.0), seed=3)]
    for feed in feeds:
        feed.est = Recorder(feed.est)
    feeds[0].run(6.0)
    feeds[1].poses = False
    feeds[1].run(1.0)
    feeds[1].poses = True
    feeds[1].run(5.0)
    feeds[2].run(0.5)
    feeds[2].poses = False
    feeds[2].run(5.2)
    feeds[2].poses = True
    feeds[2].run(0.3)
    assert feeds[2].est.reset_count == 2 and feeds[1].est.reset_count == 1

    batch = Px4Estimator(250.0, batch_shape=(3,))
    calls = [deque(feed.est.calls) for feed in feeds]
    after_imu = []
    while any(calls):
        # every trial's IMU sample of the instant, then the poses that reach trials then
        samples = [queue.popleft()[1] for queue in calls]
        batch.imu(ImuSample(samples[0].t_s, np.stack([s.gyro_flu_rad_s for s in samples]),
                            np.stack([s.accel_flu_m_s2 for s in samples])))
        after_imu.append(state_of(batch))
        while any(queue and queue[0][0] == "vision" for queue in calls):
            reached = np.array([bool(queue) and queue[0][0] == "vision" for queue in calls])
            arrivals = {queue[0][2] for queue, hit in zip(calls, reached) if hit}
            assert len(arrivals) == 1  # poses reach a batch's trials at one instant
            poses = [queue.popleft()[1] if hit else PoseSample(0.0, np.zeros(3), np.array([1.0, 0.0, 0.0, 0.0]))
                     for queue, hit in zip(calls, reached)]
            batch.vision(PoseSample(0.0, np.stack([p.pos_enu_m for p in poses]), np.stack([p.q_wxyz for p in poses])),
                         arrivals.pop(), EV_DELAY_S, trials=reached)
    batch_states = np.array(after_imu)
    for k, feed in enumerate(feeds):
        np.testing.assert_allclose(batch_states[:, k], np.array(feed.est.after_imu), rtol=0.0, atol=1e-12)
