"""State estimation: motion capture + IMU (+ joint encoders) → χ and χ̇.

The paper fuses the 120 Hz OptiTrack pose with IMU data to get the state derivatives; it gives no
filter details, so this is the design [ASM]:

* **Translation** — a Kalman filter per world axis with state (p, v), driven by the IMU's specific
  force rotated into ENU plus gravity, corrected by mocap positions. Mocap frames arrive
  ``latency_s`` after capture; the filter keeps a short history and applies each frame at its
  capture time, then replays the inputs since (so latency does not become a phase lag).
* **Attitude** — the gyro integrates the quaternion; each mocap frame pulls it toward the
  measured attitude with a complementary gain. Euler rates come from the (bias-corrected) gyro
  through W⁻¹; the gyro bias is estimated from the same correction.
* **Joints** — the encoders' angles and the servos' own velocity readings.

Without an IMU sample the translation filter runs a constant-velocity model. Pure and stepped:
``update(t_s, pose, imu, joints)`` returns a :class:`~companion.types.StateEstimate`; nothing here
reads a clock or a device. The noise figures and the gate's thresholds are the vehicle file's
``[estimator]`` (:class:`~companion.config.EstimatorConfig`).

**The mocap gate.** A frame is fused only if it could be the vehicle (each test's verdict is a
:class:`PoseVerdict`, counted in :attr:`StateEstimator.stats`):

* it is a pose at all: finite, a unit quaternion;
* it continues the mocap stream: the vehicle could have got there from the previous frame at the
  estimated velocity, accelerating no harder and moving and turning no faster than the vehicle's
  limits (``SafetyConfig``), to within the noise or ``smallest_jump_m``. A glitch or a jump breaks
  the stream;
* after a break, until a frame is accepted again, each frame must also be physically reachable
  from the last accepted estimate and pass a χ² gate (3 DOF each) on its position and attitude
  innovations against the estimator's prediction at the capture instant, with the innovation
  covariance: the filter's position covariance, which grows with the time since the last accepted
  pose, plus the measurement's (its noise, the filter's own model error, the velocity error of a
  prediction over that time, and the capture instant's uncertainty times the speed); for the
  attitude, the measurement noise, the gyro's drift over that time and the capture instant's
  uncertainty times the rotation rate.

An unbroken stream is the vehicle even where the prediction disagrees (a stalled host wakes to a
prediction that ran on without the IMU), so it is fused, never locked out; what was rejected is
what jumped and did not come back. Only accepted frames reach the filter and
:attr:`StateEstimator.accepted_pose` (what the app forwards to the autopilot), so the pose age
grows through a run of rejections and a sustained one becomes the safety layer's pose loss. Once
the pose is older than ``pose_lost_s`` the track is lost: the prediction is no longer trusted,
and a track is taken up again only from ``reacquire_frames`` consecutive frames that are mutually
consistent (each reachable from the one before, the run straight to within the acceleration
limit); position and velocity are then re-initialised from a line fit through them and the
attitude from the newest, never blended.
"""

from __future__ import annotations

import enum
import math
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from companion import frames
from companion.config import EstimatorConfig, SafetyConfig
from companion.types import ImuSample, JointState, PoseSample, StateEstimate

_HISTORY_S = 0.25  # longest mocap latency that is replayed; older frames are applied as of now
QUATERNION_NORM_TOLERANCE = 0.01  # as the NatNet driver's: float32 unit quaternions are within 1e-7


class PoseVerdict(enum.Enum):
    """What the estimator made of one new mocap frame."""

    ACCEPTED = "accepted"  # through the gate and fused
    REACQUIRED = "reacquired"  # completed a consistent run after a loss: the track restarts from it
    NOT_A_POSE = "not_a_pose"  # non-finite, or the quaternion is not a unit one
    BREAK = "break"  # jumped off the stream (no way from the previous frame at the limits) and the prediction
    UNREACHABLE = "unreachable"  # after a break: beyond the limits since the last accepted pose
    POSITION_INNOVATION = "position_innovation"
    ATTITUDE_INNOVATION = "attitude_innovation"
    REACQUIRING = "reacquiring"  # held back while a lost track is re-acquired


_FUSED = (PoseVerdict.ACCEPTED, PoseVerdict.REACQUIRED)


@dataclass
class EstimatorStats:
    """Counters of the mocap gate: a verdict per new frame, and the tracks lost."""

    verdicts: dict[PoseVerdict, int] = field(default_factory=lambda: dict.fromkeys(PoseVerdict, 0))
    tracks_lost: int = 0
    last_verdict: PoseVerdict | None = None

    @property
    def rejected(self) -> int:
        return sum(n for verdict, n in self.verdicts.items() if verdict not in _FUSED)

    def as_dict(self) -> dict[str, int]:
        return {**{verdict.value: n for verdict, n in self.verdicts.items()},
                "rejected": self.rejected, "tracks_lost": self.tracks_lost}


@dataclass
class _Snapshot:
    t_s: float
    p: np.ndarray  # (3,)
    v: np.ndarray  # (3,)
    cov: np.ndarray  # (2, 2) shared by the three axes
    accel_enu: np.ndarray  # input applied from t_s onward


class StateEstimator:
    def __init__(self, tuning: EstimatorConfig | None = None, safety: SafetyConfig | None = None):
        self.tuning = tuning or EstimatorConfig()
        self.safety = safety or SafetyConfig()
        self.stats = EstimatorStats()
        self.accepted_pose: PoseSample | None = None  # the newest frame the gate let through
        self._history: deque[_Snapshot] = deque()
        self._anchor: _Snapshot | None = None  # the estimate at the last accepted pose
        self._track_lost = False
        self._candidates: deque[PoseSample] = deque(maxlen=self.tuning.reacquire_frames)  # after a loss
        self._previous_frame: PoseSample | None = None  # the stream's last frame, accepted or not
        self._broken = False  # the stream jumped since the last accepted frame
        self._q_wxyz: np.ndarray | None = None
        self._gyro_bias = np.zeros(3)
        self._omega_flu = np.zeros(3)
        self._last_pose_t = -np.inf
        self._last_frame = -1
        self._alpha = np.zeros(2)
        self._dalpha = np.zeros(2)
        self._accel_enu = np.zeros(3)

    @property
    def initialised(self) -> bool:
        return bool(self._history) and self._q_wxyz is not None

    def update(self, t_s: float, pose: PoseSample | None, imu: ImuSample | None,
               joints: JointState | None) -> StateEstimate | None:
        """Fold in whatever is new and return the estimate at ``t_s`` (None before the first pose)."""
        if imu is not None:
            self._omega_flu = imu.gyro_flu_rad_s - self._gyro_bias
            if self._q_wxyz is not None:
                rot = frames.quat_to_rotmat(self._q_wxyz)
                self._accel_enu = rot @ imu.accel_flu_m_s2 - np.array([0.0, 0.0, frames.GRAVITY_M_S2])
        if self._history and not self._track_lost and t_s - self._last_pose_t > self.safety.pose_lost_s:
            self._track_lost = True  # the safety layer calls this pose lost at the same instant
            self.stats.tracks_lost += 1
            self._candidates.clear()
        if pose is not None and pose.frame_number != self._last_frame and pose.tracking_valid:
            self._last_frame = pose.frame_number
            verdict = self._take_pose(t_s, pose)
            self.stats.verdicts[verdict] += 1
            self.stats.last_verdict = verdict
            if verdict in _FUSED:
                self.accepted_pose = pose
        if joints is not None:
            self._alpha = np.asarray(joints.alpha_rad, dtype=float)
            self._dalpha = np.asarray(joints.dalpha_rad_s, dtype=float)
        if not self.initialised:
            return None
        self._predict_to(t_s)
        snap = self._history[-1]
        self._propagate_attitude(t_s)
        rpy = frames.quat_to_euler_zyx(self._q_wxyz)
        drpy = frames.body_rates_to_euler_rates(rpy, self._omega_flu)
        chi = np.concatenate([snap.p, rpy, self._alpha])
        dchi = np.concatenate([snap.v, drpy, self._dalpha])
        return StateEstimate(t_s=t_s, chi=chi, dchi=dchi, pose_age_s=t_s - self._last_pose_t)

    # --- the gate -----------------------------------------------------------------------------

    def _take_pose(self, t_now_s: float, pose: PoseSample) -> PoseVerdict:
        if not is_pose(pose.pos_enu_m, pose.q_wxyz):
            return PoseVerdict.NOT_A_POSE
        t_meas = max(pose.t_s, t_now_s - _HISTORY_S)
        if not self._history:  # the first frame starts the track
            self._restart_track(pose, pose.pos_enu_m, np.zeros(3), np.diag([self.tuning.pos_noise_m ** 2, 0.1]), t_meas)
            return PoseVerdict.ACCEPTED
        if self._track_lost:
            return self._reacquire(pose, t_meas)
        previous, self._previous_frame = self._previous_frame, pose
        breaks = not self._broken and not self._follows(previous, pose, self._history[-1].v)
        self._broken = self._broken or breaks
        verdict = self._gate(pose, t_meas) if self._broken else PoseVerdict.ACCEPTED
        if verdict is PoseVerdict.ACCEPTED:
            self._fuse_pose(t_now_s, pose)
            self._broken = False
        return PoseVerdict.BREAK if breaks and verdict is not PoseVerdict.ACCEPTED else verdict

    def _gate(self, pose: PoseSample, t_meas: float) -> PoseVerdict:
        tn = self.tuning
        base = next((s for s in reversed(self._history) if s.t_s <= t_meas), self._history[0])
        p, v, cov = _propagate(base, t_meas - base.t_s, tn.accel_noise_m_s2)
        anchor = self._anchor
        since_s = max(t_meas - anchor.t_s, 0.0)
        noise_var = tn.pos_noise_m ** 2 + tn.model_error_m ** 2 + (tn.velocity_error_m_s * since_s) ** 2 \
            + (_norm(v) * tn.capture_time_error_s) ** 2
        if not reachable(pose.pos_enu_m, anchor.p, anchor.v, anchor.cov, since_s, noise_var, math.sqrt(tn.gate_chi2),
                         self.safety.max_speed_m_s, self.safety.max_accel_m_s2):
            return PoseVerdict.UNREACHABLE
        if not gate_distance_sq(pose.pos_enu_m - p, cov[0, 0] + noise_var) <= tn.gate_chi2:
            return PoseVerdict.POSITION_INNOVATION
        # the attitude is kept at the newest tick: turn it back to the capture instant with the gyro
        lag_s = max(self._att_t_s - pose.t_s, 0.0)
        q_then = frames.quat_multiply(self._q_wxyz, frames.quat_from_small_rotation(-lag_s * self._omega_flu))
        att_var = tn.att_noise_rad ** 2 + (tn.gyro_drift_rad_s * since_s) ** 2 \
            + (_norm(self._omega_flu) * tn.capture_time_error_s) ** 2
        innovation = frames.rotation_vector(frames.quat_multiply(frames.quat_conjugate(q_then), pose.q_wxyz))
        if not gate_distance_sq(innovation, att_var) <= tn.gate_chi2:
            return PoseVerdict.ATTITUDE_INNOVATION
        return PoseVerdict.ACCEPTED

    def _reacquire(self, pose: PoseSample, t_meas: float) -> PoseVerdict:
        run = self._candidates
        if run and not self._follows(run[-1], pose, None):
            run.clear()
        run.append(pose)
        if len(run) < run.maxlen:
            return PoseVerdict.REACQUIRING
        fit = self._track_fit(list(run), t_meas)
        if fit is None:
            return PoseVerdict.REACQUIRING  # the window slides on
        self._restart_track(pose, *fit, t_meas)
        self._track_lost = False
        run.clear()
        return PoseVerdict.REACQUIRED

    def _follows(self, before: PoseSample, after: PoseSample, velocity_m_s: np.ndarray | None) -> bool:
        """Could ``after`` be the vehicle one frame on from ``before``, moving and turning no faster
        than the limits and, given the vehicle's ``velocity_m_s`` while it is tracked, accelerating
        no harder, to within k σ of the difference of two measurements (their noise, and the capture
        instants' error at the present speed and rotation rate)? While tracked, a step off by less
        than ``smallest_jump_m`` always follows."""
        tn, s, k2 = self.tuning, self.safety, 2.0 * self.tuning.gate_chi2
        dt = after.t_s - before.t_s
        if not dt > 0.0:
            return False
        tracked = velocity_m_s is not None  # a lost track's dead-reckoned velocity means nothing
        speed = _norm(velocity_m_s) if tracked else 0.0
        moved_var = tn.pos_noise_m ** 2 + (speed * tn.capture_time_error_s) ** 2
        turned_var = tn.att_noise_rad ** 2 + (_norm(self._omega_flu) * tn.capture_time_error_s) ** 2
        floor_m = tn.smallest_jump_m if tracked else 0.0
        step_m = after.pos_enu_m - before.pos_enu_m
        turned = _norm(frames.rotation_vector(frames.quat_multiply(frames.quat_conjugate(before.q_wxyz), after.q_wxyz)))
        if not (_norm(step_m) <= s.max_speed_m_s * dt + max(floor_m, math.sqrt(k2 * moved_var))
                and turned <= s.max_rate_rad_s * dt + math.sqrt(k2 * turned_var)):
            return False
        if not tracked:
            return True
        off_course_var = moved_var + (tn.velocity_error_m_s * dt) ** 2
        return _norm(step_m - velocity_m_s * dt) <= max(floor_m, 0.5 * s.max_accel_m_s2 * dt * dt
                                                        + math.sqrt(k2 * off_course_var))

    def _track_fit(self, run: list[PoseSample], t_meas: float) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        """(position and velocity at ``t_meas``, their 2×2 covariance) of a straight line through ``run``;
        None if the run bends more than the acceleration limit allows, or is faster than the speed limit."""
        tn, s = self.tuning, self.safety
        t_rel = np.array([c.t_s for c in run]) - t_meas
        z = np.array([c.pos_enu_m for c in run])
        design = np.stack([np.ones_like(t_rel), t_rel], axis=-1)
        (p, v), *_ = np.linalg.lstsq(design, z, rcond=None)
        # a run at the acceleration limit bends away from its best straight line by a·T²/12 at most
        bend_m = s.max_accel_m_s2 * (t_rel[-1] - t_rel[0]) ** 2 / 12.0 + math.sqrt(tn.gate_chi2) * tn.pos_noise_m
        if np.abs(z - design @ np.stack([p, v])).max() > bend_m or _norm(v) > s.max_speed_m_s:
            return None
        return p, v, tn.pos_noise_m ** 2 * np.linalg.inv(design.T @ design)

    def _restart_track(self, pose: PoseSample, p: np.ndarray, v: np.ndarray, cov: np.ndarray, t_meas: float) -> None:
        """Re-initialise position, velocity and attitude at ``pose``: nothing of the old track is blended in."""
        self._history.clear()
        self._anchor = _Snapshot(t_meas, np.array(p, dtype=float), np.array(v, dtype=float), cov, self._accel_enu.copy())
        self._history.append(self._anchor)
        self._last_pose_t = pose.t_s
        self._previous_frame, self._broken = pose, False
        self._q_wxyz = frames.quat_normalize(pose.q_wxyz)
        if self._att_t_s == -np.inf:
            self._att_t_s = pose.t_s

    # --- attitude ---------------------------------------------------------------------------

    _att_t_s = -np.inf

    def _propagate_attitude(self, t_s: float) -> None:
        dt = t_s - self._att_t_s
        if dt > 0 and np.isfinite(dt):
            half = 0.5 * dt * self._omega_flu
            dq = np.array([1.0, half[0], half[1], half[2]])
            self._q_wxyz = frames.quat_normalize(frames.quat_multiply(self._q_wxyz, dq))
        self._att_t_s = max(self._att_t_s, t_s)

    def _correct_attitude(self, q_meas: np.ndarray) -> None:
        err = frames.quat_multiply(frames.quat_conjugate(self._q_wxyz), q_meas)
        if err[0] < 0:
            err = -err
        small = 2.0 * err[1:4]  # rotation vector of the error, body frame
        self._q_wxyz = frames.quat_normalize(
            frames.quat_multiply(self._q_wxyz, np.concatenate([[1.0], 0.5 * self.tuning.attitude_gain_per_frame * small])))
        self._gyro_bias -= self.tuning.gyro_bias_gain_rad_s_per_rad * small

    # --- translation --------------------------------------------------------------------------

    def _fuse_pose(self, t_now_s: float, pose: PoseSample) -> None:
        self._last_pose_t = pose.t_s
        self._correct_attitude(pose.q_wxyz)
        t_meas = max(pose.t_s, t_now_s - _HISTORY_S)
        # rewind to the newest snapshot at or before the capture instant
        replay: list[_Snapshot] = []
        while len(self._history) > 1 and self._history[-1].t_s > t_meas:
            replay.append(self._history.pop())
        base = self._history[-1]
        p, v, cov = _propagate(base, t_meas - base.t_s, self.tuning.accel_noise_m_s2)
        p, v, cov = _correct(p, v, cov, pose.pos_enu_m, self.tuning.pos_noise_m ** 2)
        self._anchor = _Snapshot(t_meas, p, v, cov, base.accel_enu)
        self._history.append(self._anchor)
        for snap in reversed(replay):  # re-apply the later inputs from the corrected state
            prev = self._history[-1]
            p, v, cov = _propagate(prev, snap.t_s - prev.t_s, self.tuning.accel_noise_m_s2)
            self._history.append(_Snapshot(snap.t_s, p, v, cov, snap.accel_enu))

    def _predict_to(self, t_s: float) -> None:
        last = self._history[-1]
        if t_s > last.t_s:
            p, v, cov = _propagate(last, t_s - last.t_s, self.tuning.accel_noise_m_s2)
            self._history.append(_Snapshot(t_s, p, v, cov, self._accel_enu.copy()))
        while len(self._history) > 2 and self._history[1].t_s < t_s - _HISTORY_S:
            self._history.popleft()


def _propagate(snap: _Snapshot, dt: float, accel_noise: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    if dt <= 0:
        return snap.p.copy(), snap.v.copy(), snap.cov.copy()
    a = snap.accel_enu
    p = snap.p + snap.v * dt + 0.5 * a * dt * dt
    v = snap.v + a * dt
    f = np.array([[1.0, dt], [0.0, 1.0]])
    g = np.array([[0.5 * dt * dt], [dt]])
    cov = f @ snap.cov @ f.T + (g @ g.T) * accel_noise ** 2
    return p, v, cov


def _correct(p: np.ndarray, v: np.ndarray, cov: np.ndarray, z: np.ndarray, r: float):
    s = cov[0, 0] + r
    k = cov[:, 0] / s  # (2,)
    innov = z - p
    p = p + k[0] * innov
    v = v + k[1] * innov
    cov = cov - np.outer(k, cov[0, :])
    return p, v, cov


# --- the gate's tests, pure and batch-safe (a leading batch dimension on every argument); one
# sample takes a scalar path, several times faster than numpy's on 3-vectors, as frames.py does ---

def is_pose(pos_enu_m: np.ndarray, q_wxyz: np.ndarray) -> np.ndarray | bool:
    """Finite, with a unit quaternion to within QUATERNION_NORM_TOLERANCE."""
    pos, q = np.asarray(pos_enu_m, dtype=float), np.asarray(q_wxyz, dtype=float)
    if q.ndim == 1:
        values = pos.tolist() + q.tolist()
        return all(map(math.isfinite, values)) and abs(math.hypot(*values[3:]) - 1.0) <= QUATERNION_NORM_TOLERANCE
    finite = np.isfinite(pos).all(axis=-1) & np.isfinite(q).all(axis=-1)
    with np.errstate(invalid="ignore"):
        return finite & (np.abs(np.linalg.norm(q, axis=-1) - 1.0) <= QUATERNION_NORM_TOLERANCE)


def gate_distance_sq(innovation: np.ndarray, variance: np.ndarray) -> np.ndarray | float:
    """Squared Mahalanobis distance νᵀS⁻¹ν of a 3-vector innovation with S = variance·I."""
    innovation = np.asarray(innovation, dtype=float)
    if innovation.ndim == 1:
        return math.fsum(v * v for v in innovation.tolist()) / variance
    return np.sum(innovation * innovation, axis=-1) / variance


def reachable(pos_enu_m: np.ndarray, p0_m: np.ndarray, v0_m_s: np.ndarray, cov0: np.ndarray, dt_s: np.ndarray,
              noise_var_m2: float, k_sigma: float, max_speed_m_s: float, max_accel_m_s2: float) -> np.ndarray | bool:
    """Could the vehicle, estimated at (p0, v0) with covariance cov0 (2×2 per axis), be measured at
    ``pos_enu_m`` ``dt_s`` later, moving no faster than ``max_speed_m_s`` and accelerating no harder
    than ``max_accel_m_s2``? Each bound is widened by ``k_sigma`` standard deviations of the
    estimate and the measurement."""
    dt = np.asarray(dt_s, dtype=float)
    moved_m = np.asarray(pos_enu_m, dtype=float) - p0_m
    off_course_m = moved_m - v0_m_s * dt[..., None]
    p_var = cov0[..., 0, 0] + noise_var_m2
    extrapolated_var = p_var + 2.0 * dt * cov0[..., 0, 1] + dt * dt * cov0[..., 1, 1]
    if dt.ndim == 0:
        moved, off_course = math.hypot(*moved_m.tolist()), math.hypot(*off_course_m.tolist())
        return (moved <= max_speed_m_s * dt + k_sigma * math.sqrt(p_var)
                and off_course <= 0.5 * max_accel_m_s2 * dt * dt + k_sigma * math.sqrt(extrapolated_var))
    return (np.linalg.norm(moved_m, axis=-1) <= max_speed_m_s * dt + k_sigma * np.sqrt(p_var)) \
        & (np.linalg.norm(off_course_m, axis=-1) <= 0.5 * max_accel_m_s2 * dt * dt + k_sigma * np.sqrt(extrapolated_var))


def _norm(v: np.ndarray) -> float:
    return math.hypot(*v.tolist())
