"""The PX4 stand-in's own state estimate: EKF2's role, from the IMU and the forwarded vision poses.

Nothing here reads the plant. What comes in is what a PX4 gets: every IMU sample (gyro and
accelerometer specific force, body FLU, at ``cfg.sim.imu.rate_hz``, with the simulated sensor's
noise, bias, misalignment and rotor vibration) and the external-vision poses the companion forwards
(``Commander.external_pose``), each on arrival. What goes out is what PX4's controllers read:

* ``pos_enu_m``, ``vel_enu_m_s`` — EKF2's local position and velocity (``vehicle_local_position``);
* ``q_wxyz`` — attitude of the FLU body in ENU, w first (``vehicle_attitude``);
* ``rates_flu_rad_s``, ``angular_accel_flu_rad_s2`` — the bias-corrected gyro through PX4's
  control-path filters (``vehicle_angular_velocity``, :class:`AngularVelocityFilter`).

**The filter** is a fixed-gain complementary filter, not a Kalman filter [ASM]: the IMU
propagates attitude (gyro − bias), velocity and position (accelerometer − bias, rotated to ENU,
gravity removed) at every sample; each vision pose corrects them through fixed loops — a
third-order one per world axis on position (position, velocity, accelerometer bias) and a
second-order one on attitude (attitude, gyro bias) — whose gains place all poles at one bandwidth
(``EV_POS_BANDWIDTH_RAD_S``, ``EV_ATT_BANDWIDTH_RAD_S``) per second of fusion. EKF2's own gains
come from its covariances; these are chosen for the simulated sensors [ASM].

**Delayed measurements**, as EKF2 treats them [SRC: EKF2 EV fusion, ``EKF2_EV_DELAY``]: a pose is
taken as measured ``EKF2_EV_DELAY`` before its arrival, compared with the estimator's own state of
that instant (a buffer of the propagated states, interpolated), and the correction goes to the
present state — an output predictor's way. Corrections made since that instant are taken out of
the comparison (each buffered state carries the correction total of its time), so a delay longer
than the pose interval does not correct one error twice. The pose's own ``t_s`` (the companion's
capture instant) is not used: PX4 knows only when the message arrived and the configured delay.

**Alignment and resets**, as EKF2 behaves without GNSS or magnetometer [SRC: EKF2 start-up and
EV control, as condensed in reference/mavlink-px4.md; details ASM]: the first IMU sample sets the
tilt from the accelerometer; until the first vision pose the accelerometer keeps levelling the
attitude (gravity direction, ``LEVEL_BANDWIDTH_RAD_S``) and the gyro carries it, while position and
velocity are held at the origin, at rest (EKF2's constant-position mode). The first pose resets
position to the measurement and yaw to its yaw; a pose after more than ``EKF2_NOAID_TOUT`` without
one resets position again. Each reset is counted with its jump (``reset_count``,
``last_reset_pos_enu_m``, ``last_reset_yaw_rad``), as EKF2 publishes its reset deltas, so that the
position controller can move its setpoint with the estimate rather than fly the jump.

A batch (``batch_shape``) estimates that many vehicles at once from IMU samples of arrays over
the batch (all trials sample at the same instants) and from vision poses that reach some of its
trials at a time (:meth:`Px4Estimator.vision`'s ``trials``); each trial's decisions (its first
pose, a reset after a gap) are its own, as masks.
"""

from __future__ import annotations

import math
from collections import deque

import numpy as np

from companion import frames
from companion.frames import GRAVITY_M_S2
from companion.types import ImuSample, PoseSample

IMU_GYRO_CUTOFF_HZ = 30.0  # SRC: IMU_GYRO_CUTOFF (imu_gyro_parameters.c of the 1.13-era tree; 40 Hz in later ones)
IMU_DGYRO_CUTOFF_HZ = 20.0  # SRC: IMU_DGYRO_CUTOFF, the D-term filter on the gyro's time derivative (same file)
EKF2_GYR_B_LIM_RAD_S = 0.15  # SRC: EKF2_GYR_B_LIM, gyro bias learning limit
EKF2_ABL_LIM_M_S2 = 0.4  # SRC: EKF2_ABL_LIM, accelerometer bias learning limit
EKF2_NOAID_TOUT_S = 5.0  # SRC: EKF2_NOAID_TOUT default (reference/mavlink-px4.md §5.3)
EV_POS_BANDWIDTH_RAD_S = 4.0  # ASM: position loop, triple pole (0.3 mm mocap noise, 0.05 m/s² accelerometer noise)
EV_ATT_BANDWIDTH_RAD_S = 2.0  # ASM: attitude loop, double pole (0.1° mocap noise, 2 mrad/s gyro bias)
LEVEL_BANDWIDTH_RAD_S = 1.0  # ASM: accelerometer levelling before the first pose, double pole
FUSION_DT_MAX_S = 1.0 / 30.0  # ASM: a fusion weighs at most one 30 Hz interval (PX4 asks for ≥ 30 Hz EV)
HISTORY_S = 0.35  # the buffered past: EKF2_EV_DELAY's range is 0–300 ms (SRC) plus the MAVLink delay
_E3 = np.array([0.0, 0.0, 1.0])


class _Butterworth2:
    """A second-order Butterworth low-pass by the bilinear transform, as PX4's LowPassFilter2p:
    a cut-off at or above half the sample rate passes the signal unchanged (PX4 disables the filter
    there). Works per component on floats or arrays; starts at its first sample (no transient)."""

    def __init__(self, sample_rate_hz: float, cutoff_hz: float):
        self.enabled = 0.0 < cutoff_hz < 0.5 * sample_rate_hz
        if self.enabled:
            ohm = math.tan(math.pi * cutoff_hz / sample_rate_hz)
            c = 1.0 + 2.0 * math.cos(math.pi / 4.0) * ohm + ohm * ohm
            self._b0 = ohm * ohm / c
            self._a1 = 2.0 * (ohm * ohm - 1.0) / c
            self._a2 = (1.0 - 2.0 * math.cos(math.pi / 4.0) * ohm + ohm * ohm) / c
        self._delay: list | None = None

    def reset(self) -> None:
        self._delay = None

    def apply(self, samples: list) -> list:
        if not self.enabled:
            return samples
        b0, a1, a2 = self._b0, self._a1, self._a2
        if self._delay is None:  # the delay elements of a filter that has always seen this sample
            self._delay = [[s / (4.0 * b0), s / (4.0 * b0)] for s in samples]
        out = []
        for k, s in enumerate(samples):
            d = self._delay[k]
            d0 = s - a1 * d[0] - a2 * d[1]
            out.append(b0 * (d0 + 2.0 * d[0] + d[1]))
            d[1], d[0] = d[0], d0
        return out


class AngularVelocityFilter:
    """PX4's ``vehicle_angular_velocity`` on the control path: body rates through the
    ``IMU_GYRO_CUTOFF`` low-pass, and the angular acceleration the rate controller's D term uses —
    the gyro's backward difference through the ``IMU_DGYRO_CUTOFF`` low-pass (both second-order
    Butterworth, SRC). Components are floats or arrays of one batch shape."""

    def __init__(self, sample_rate_hz: float):
        self._rate_filter = _Butterworth2(sample_rate_hz, IMU_GYRO_CUTOFF_HZ)
        self._accel_filter = _Butterworth2(sample_rate_hz, IMU_DGYRO_CUTOFF_HZ)
        self.reset()

    def reset(self) -> None:
        self._rate_filter.reset()
        self._accel_filter.reset()
        self._previous: list | None = None
        self.rates = [0.0, 0.0, 0.0]
        self.angular_accel = [0.0, 0.0, 0.0]

    def update(self, dt_s: float, gyro: list) -> None:
        """One gyro sample (three components, rad/s), ``dt_s`` after the previous one."""
        previous = self._previous if self._previous is not None else gyro
        raw_accel = [(g - p) / dt_s for g, p in zip(gyro, previous)]
        self._previous = gyro
        self.rates = self._rate_filter.apply(gyro)
        self.angular_accel = self._accel_filter.apply(raw_accel)


class Px4Estimator:
    """EKF2's outputs from IMU samples and vision poses (see the module docstring)."""

    def __init__(self, imu_rate_hz: float, batch_shape: tuple[int, ...] = ()):
        self.batch_shape = tuple(int(n) for n in batch_shape)
        self._imu_period_s = 1.0 / imu_rate_hz
        self._gyro = AngularVelocityFilter(imu_rate_hz)
        w = EV_POS_BANDWIDTH_RAD_S
        self._k_pos, self._k_vel, self._k_accel_bias = 3.0 * w, 3.0 * w * w, w ** 3
        w = EV_ATT_BANDWIDTH_RAD_S
        self._k_att, self._k_gyro_bias = 2.0 * w, w * w
        w = LEVEL_BANDWIDTH_RAD_S
        self._k_level, self._k_level_bias = 2.0 * w, w * w
        self.reset()

    def reset(self) -> None:
        shape = self.batch_shape
        self._gyro.reset()
        self.t_s = math.nan  # time of the newest IMU sample
        self.initialised = False  # tilt aligned from a first IMU sample
        self.vision_aligned = np.zeros(shape, dtype=bool) if shape else False  # a vision pose has set position and yaw
        self._pos = np.zeros(shape + (3,))
        self._vel = np.zeros(shape + (3,))
        self._q = np.broadcast_to(np.array([1.0, 0.0, 0.0, 0.0]), shape + (4,)).copy()
        self._gyro_bias = np.zeros(shape + (3,))
        self._accel_bias = np.zeros(shape + (3,))
        # corrections made so far (position, body rotation vector): the buffer's entries carry theirs
        self._corrected_pos = np.zeros(shape + (3,))
        self._corrected_rot = np.zeros(shape + (3,))
        self._history: deque[tuple] = deque()
        self._last_fusion_s = np.full(shape, -math.inf) if shape else -math.inf
        self.reset_count = np.zeros(shape, dtype=int) if shape else 0
        self.last_reset_pos_enu_m = np.zeros(shape + (3,))
        self.last_reset_yaw_rad = np.zeros(shape) if shape else 0.0

    # --- outputs -----------------------------------------------------------------------------

    @property
    def pos_enu_m(self) -> np.ndarray:
        return self._pos.copy()

    @property
    def vel_enu_m_s(self) -> np.ndarray:
        return self._vel.copy()

    @property
    def q_wxyz(self) -> np.ndarray:
        return self._q.copy()

    @property
    def yaw_rad(self):
        yaw = frames.quat_to_euler_zyx(self._q)[..., 2]
        return float(yaw) if not self.batch_shape else yaw

    @property
    def rates_flu_rad_s(self) -> np.ndarray:
        return self._components(self._gyro.rates)

    @property
    def angular_accel_flu_rad_s2(self) -> np.ndarray:
        return self._components(self._gyro.angular_accel)

    @property
    def gyro_bias_flu_rad_s(self) -> np.ndarray:
        return self._gyro_bias.copy()

    @property
    def accel_bias_flu_m_s2(self) -> np.ndarray:
        return self._accel_bias.copy()

    # --- inputs ------------------------------------------------------------------------------

    def imu(self, sample: ImuSample) -> None:
        """Propagate to ``sample.t_s`` with one IMU sample (arrays over the batch)."""
        accel = np.asarray(sample.accel_flu_m_s2, dtype=float)
        gyro = np.asarray(sample.gyro_flu_rad_s, dtype=float)
        if not self.initialised:
            self._align_tilt(accel)
            dt = self._imu_period_s
        else:
            dt = sample.t_s - self.t_s
            if dt <= 0.0:
                return  # the same sample again (the sensor holds its last one between grid instants)
        self.t_s = sample.t_s
        aligned = self.vision_aligned
        omega = gyro - self._gyro_bias
        if not np.all(aligned):
            omega = self._put(~np.asarray(aligned) if self.batch_shape else True, omega + self._level(accel, dt), omega)
        q = frames.quat_normalize(frames.quat_multiply(self._q, frames.quat_from_small_rotation(omega * dt)))
        self._q = q
        if np.any(aligned):  # before it, EKF2 holds a constant position, at rest
            accel_enu = self._rotate_to_world(q, accel - self._accel_bias) - GRAVITY_M_S2 * _E3
            vel = self._vel + accel_enu * dt
            self._pos = self._put(aligned, self._pos + 0.5 * (self._vel + vel) * dt, self._pos)
            self._vel = self._put(aligned, vel, self._vel)
        self._gyro.update(dt, omega.tolist() if not self.batch_shape else [omega[..., k] for k in range(3)])
        history = self._history
        history.append((sample.t_s, self._pos, self._vel, q, self._corrected_pos, self._corrected_rot))
        while history[0][0] < sample.t_s - HISTORY_S:
            history.popleft()

    def vision(self, pose: PoseSample, arrival_t_s: float, delay_s: float, trials=None) -> None:
        """Fuse a vision pose that arrived at ``arrival_t_s``, taken as measured ``delay_s``
        (``EKF2_EV_DELAY``) before that. A batch's pose is arrays over the batch and ``trials``
        the mask of the trials it reached (all when None)."""
        if not self.initialised:
            return  # EKF2 fuses nothing before its IMU alignment
        shape = self.batch_shape
        reached = (np.ones(shape, dtype=bool) if trials is None else np.asarray(trials, dtype=bool)) if shape else True
        pos_meas = np.asarray(pose.pos_enu_m, dtype=float)
        q_meas = frames.quat_normalize(np.asarray(pose.q_wxyz, dtype=float))
        aligned = self.vision_aligned
        first = reached & ~np.asarray(aligned) if shape else not aligned
        if np.any(first):
            self._reset_position(pos_meas, first)
            self._reset_yaw(q_meas, first)
            self.vision_aligned = aligned | first if shape else True
            self._last_fusion_s = self._put(first, arrival_t_s, self._last_fusion_s)
        since = arrival_t_s - self._last_fusion_s
        later = reached & np.asarray(aligned) if shape else (aligned and not first)
        restart = later & (since > EKF2_NOAID_TOUT_S)  # EV fusion restarts: position reset to the measurement
        if np.any(restart):
            self._reset_position(pos_meas, restart)
        fuse = later & ~restart if shape else (later and not restart)
        self._last_fusion_s = self._put(later, arrival_t_s, self._last_fusion_s)
        if not np.any(fuse):
            return
        pos_then, q_then = self._state_at(arrival_t_s - delay_s)
        dt = np.minimum(since, FUSION_DT_MAX_S) if shape else min(since, FUSION_DT_MAX_S)
        dt_v = dt[..., None] if shape else dt

        innovation = pos_meas - pos_then
        rot = frames.quat_to_rotmat(self._q)
        self._correct_position(self._put(fuse, self._k_pos * dt_v * innovation, 0.0))
        self._vel = self._put(fuse, self._vel + self._k_vel * dt_v * innovation, self._vel)
        body_innovation = rot.T @ innovation if not shape else np.einsum("...ji,...j->...i", rot, innovation)
        self._accel_bias = self._put(fuse, np.clip(self._accel_bias - self._k_accel_bias * dt_v * body_innovation,
                                                   -EKF2_ABL_LIM_M_S2, EKF2_ABL_LIM_M_S2), self._accel_bias)

        turn = frames.rotation_vector(frames.quat_multiply(frames.quat_conjugate(q_then), q_meas))
        self._rotate(self._put(fuse, self._k_att * dt_v * turn, 0.0))
        self._gyro_bias = self._put(fuse, np.clip(self._gyro_bias - self._k_gyro_bias * dt_v * turn,
                                                  -EKF2_GYR_B_LIM_RAD_S, EKF2_GYR_B_LIM_RAD_S), self._gyro_bias)

    # --- internals ---------------------------------------------------------------------------

    def _put(self, mask, new, old):
        """``new`` where ``mask`` (a trial's flag, or per trial of a batch), else ``old``."""
        if not self.batch_shape:
            return new if mask else old
        mask = np.asarray(mask)
        return np.where(mask.reshape(mask.shape + (1,) * (np.ndim(new) - mask.ndim)), new, old)

    def _components(self, values: list) -> np.ndarray:
        return np.array(values) if not self.batch_shape else frames.stack_components(self.batch_shape, *values)

    def _rotate_to_world(self, q: np.ndarray, body: np.ndarray) -> np.ndarray:
        rot = frames.quat_to_rotmat(q)
        return rot @ body if not self.batch_shape else np.einsum("...ij,...j->...i", rot, body)

    def _align_tilt(self, accel: np.ndarray) -> None:
        """Roll and pitch of a body at rest whose accelerometer reads ``accel`` (yaw 0, unknown)."""
        if not self.batch_shape:
            fx, fy, fz = accel.tolist()
            roll, pitch = math.atan2(fy, fz), math.atan2(-fx, math.hypot(fy, fz))
            self._q = frames.euler_zyx_to_quat(np.array([roll, pitch, 0.0]))
        else:
            fx, fy, fz = accel[..., 0], accel[..., 1], accel[..., 2]
            roll, pitch = np.arctan2(fy, fz), np.arctan2(-fx, np.hypot(fy, fz))
            self._q = frames.euler_zyx_to_quat(np.stack([roll, pitch, np.zeros_like(roll)], axis=-1))
        self.initialised = True

    def _level(self, accel: np.ndarray, dt: float) -> np.ndarray:
        """The accelerometer's pull on the attitude before vision: the body rate that turns the
        estimated gravity direction toward the measured one (and its integral into the gyro bias;
        a batch's, in the trials not yet aligned by vision)."""
        shape = self.batch_shape
        norm = float(np.linalg.norm(accel)) if not shape else np.linalg.norm(accel, axis=-1, keepdims=True)
        if not shape and norm < 1e-6:
            return np.zeros(3)
        up_body = frames.quat_to_rotmat(self._q)[..., 2, :]  # world up seen in the body: Rᵀ e3
        error = np.cross(accel / np.maximum(norm, 1e-6) if shape else accel / norm, up_body)
        if shape:
            error = np.where(norm >= 1e-6, error, 0.0)
        levelling = ~np.asarray(self.vision_aligned) if shape else True
        self._gyro_bias = self._put(levelling, np.clip(self._gyro_bias - self._k_level_bias * dt * error,
                                                       -EKF2_GYR_B_LIM_RAD_S, EKF2_GYR_B_LIM_RAD_S), self._gyro_bias)
        return self._k_level * error

    def _state_at(self, t_s: float) -> tuple[np.ndarray, np.ndarray]:
        """Position and attitude of the buffered past at ``t_s`` (interpolated between samples,
        held at the buffer's ends), less the corrections made since."""
        history = self._history
        newer = None
        for entry in reversed(history):
            if entry[0] <= t_s:
                break
            newer = entry
        else:
            entry = newer  # older than the whole buffer: its oldest state
        if newer is not None and newer is not entry:
            w = (t_s - entry[0]) / (newer[0] - entry[0])
            pos = entry[1] + w * (newer[1] - entry[1])
            q0, q1 = entry[3], newer[3]
            q = frames.quat_normalize(q0 + w * (q1 - q0))
        else:
            pos, q = entry[1], entry[3]
        pos = pos + (self._corrected_pos - entry[4])
        q = frames.quat_multiply(q, frames.quat_from_small_rotation(self._corrected_rot - entry[5]))
        return pos, q

    def _correct_position(self, delta: np.ndarray) -> None:
        self._pos = self._pos + delta
        self._corrected_pos = self._corrected_pos + delta

    def _rotate(self, body_rotvec: np.ndarray) -> None:
        self._q = frames.quat_normalize(frames.quat_multiply(self._q, frames.quat_from_small_rotation(body_rotvec)))
        self._corrected_rot = self._corrected_rot + body_rotvec

    def _reset_position(self, pos_enu_m: np.ndarray, trials) -> None:
        delta = self._put(trials, pos_enu_m - self._pos, 0.0)
        self._correct_position(delta)
        self.reset_count = self.reset_count + trials
        self.last_reset_pos_enu_m = self._put(trials, delta, self.last_reset_pos_enu_m)
        self.last_reset_yaw_rad = self._put(trials, 0.0, self.last_reset_yaw_rad)

    def _reset_yaw(self, q_meas: np.ndarray, trials) -> None:
        """Turn the estimate about world up so that its yaw is the measurement's (tilt kept)."""
        shape = self.batch_shape
        d_yaw = frames.wrap_angle(frames.quat_to_euler_zyx(q_meas)[..., 2] - frames.quat_to_euler_zyx(self._q)[..., 2])
        if not shape:
            d_yaw = float(d_yaw)
            about_up = np.array([math.cos(0.5 * d_yaw), 0.0, 0.0, math.sin(0.5 * d_yaw)])
            turn_body = frames.quat_to_rotmat(frames.quat_normalize(frames.quat_multiply(about_up, self._q))).T @ (_E3 * d_yaw)
        else:
            d_yaw = np.where(trials, d_yaw, 0.0)
            zero = np.zeros_like(d_yaw)
            about_up = np.stack([np.cos(0.5 * d_yaw), zero, zero, np.sin(0.5 * d_yaw)], axis=-1)
            turned = frames.quat_normalize(frames.quat_multiply(about_up, self._q))
            turn_body = np.einsum("...ji,...j->...i", frames.quat_to_rotmat(turned), _E3 * d_yaw[..., None])
        self._q = self._put(trials, frames.quat_normalize(frames.quat_multiply(about_up, self._q)), self._q)
        self._corrected_rot = self._corrected_rot + self._put(trials, turn_body, 0.0)
        self.last_reset_yaw_rad = self._put(trials, d_yaw, self.last_reset_yaw_rad)
