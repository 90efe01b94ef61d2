"""Sensor models of the simulator: motion capture, IMU, joint encoders.

Each is seeded through the ``numpy.random.Generator`` passed in, configured by its section of
``SimConfig``, and switchable off: ``enabled=False`` returns the truth exactly, at once and at
every call (no rate, latency, noise, bias, dropouts or quantisation).

The figures (rates, noise, latency) and their tags are in ``companion/config.py``: 120 Hz mocap
is SRC (the paper); its latency, jitter and dropout rate and all IMU figures are ASM.
"""

from __future__ import annotations

import math
from collections import deque

import numpy as np

from companion import frames
from companion.config import EncoderConfig, ImuSensorConfig, MocapSensorConfig
from companion.errors import InputRejected
from companion.types import ImuSample, PoseSample
from companion.validation import require_finite_array

_TIME_EPS_S = 1e-9  # sample instants on a k/rate grid are compared with this tolerance


class MocapSensor:
    """OptiTrack-like rigid-body tracking of the vehicle.

    :meth:`record` is fed the true pose every physics step. Frames are captured at the instants
    ``k / rate_hz`` (k = 0, 1, …), the pose interpolated between the two records around each
    instant; a frame carries position noise (per axis, ``pos_noise_m``) and attitude noise (a
    body-frame rotation, per axis ``att_noise_rad``), is lost with probability ``dropout_prob``
    or inside a :meth:`force_dropout` window, and becomes visible ``latency_s`` after its capture.
    :meth:`latest` returns the newest visible frame: ``t_s`` is the capture instant,
    ``frame_number`` is k (lost frames leave gaps), ``latency_s`` the configured latency. During a
    dropout no new frame appears; the last one simply ages.
    """

    def __init__(self, cfg: MocapSensorConfig, rng: np.random.Generator, enabled: bool = True):
        self.cfg = cfg
        self.enabled = enabled
        self._rng = rng
        self.period_s = 1.0 / cfg.rate_hz
        self._next_frame = 0
        self._previous: tuple[float, np.ndarray, np.ndarray] | None = None
        self._in_flight: deque[PoseSample] = deque()
        self._latest: PoseSample | None = None
        self._forced: list[tuple[float, float]] = []
        self.frames_captured = 0
        self.frames_lost = 0

    def force_dropout(self, t0_s: float, t1_s: float) -> None:
        """Lose every frame captured in [t0_s, t1_s)."""
        if not (math.isfinite(t0_s) and math.isfinite(t1_s) and t0_s <= t1_s):
            raise InputRejected(f"force_dropout t1_s = {t1_s!r}: must be finite and ≥ t0_s = {t0_s!r}")
        self._forced.append((float(t0_s), float(t1_s)))

    @property
    def next_capture_s(self) -> float:
        """The instant of the next frame; a caller may skip :meth:`record` until the step that crosses it."""
        return self._next_frame * self.period_s if self._previous is not None and self.enabled else -math.inf

    def record(self, t_s: float, pos_enu_m: np.ndarray, q_wxyz: np.ndarray) -> None:
        pos = require_finite_array("pos_enu_m", pos_enu_m).copy()
        q = frames.quat_normalize(require_finite_array("q_wxyz", q_wxyz))
        if not self.enabled:
            self._in_flight.clear()
            self._latest = PoseSample(t_s=t_s, pos_enu_m=pos, q_wxyz=q, frame_number=self._next_frame)
            self._next_frame += 1
            return
        if self._previous is None:
            self._next_frame = math.ceil(t_s / self.period_s - _TIME_EPS_S)
            self._previous = (t_s, pos, q)
        t_prev, pos_prev, q_prev = self._previous
        while self._next_frame * self.period_s <= t_s + _TIME_EPS_S:
            t_frame = self._next_frame * self.period_s
            span = t_s - t_prev
            w = 1.0 if span <= 0.0 else min(max((t_frame - t_prev) / span, 0.0), 1.0)
            self._capture(t_frame, pos_prev + w * (pos - pos_prev), self._nlerp(q_prev, q, w))
            self._next_frame += 1
        self._previous = (t_s, pos, q)
        # Keep the queue short even if nobody reads: drop frames a newer visible one supersedes.
        while len(self._in_flight) >= 2 and self._in_flight[1].t_s + self._in_flight[1].latency_s <= t_s + _TIME_EPS_S:
            self._in_flight.popleft()

    @staticmethod
    def _nlerp(q0: np.ndarray, q1: np.ndarray, w: float) -> np.ndarray:
        q1 = q1 if np.dot(q0, q1) >= 0.0 else -q1
        return frames.quat_normalize((1.0 - w) * q0 + w * q1)

    def _capture(self, t_frame_s: float, pos: np.ndarray, q: np.ndarray) -> None:
        cfg = self.cfg
        # Draw every frame's randomness, lost or not, so a forced window leaves the rest unchanged.
        pos_noise = self._rng.normal(0.0, cfg.pos_noise_m, pos.shape)
        att_noise = self._rng.normal(0.0, cfg.att_noise_rad, q.shape[:-1] + (3,))
        lost = self._rng.random() < cfg.dropout_prob
        lost = lost or any(t0 <= t_frame_s + _TIME_EPS_S and t_frame_s + _TIME_EPS_S < t1 for t0, t1 in self._forced)
        self.frames_captured += 1
        if lost:
            self.frames_lost += 1
            return
        self._in_flight.append(PoseSample(
            t_s=t_frame_s, pos_enu_m=pos + pos_noise,
            q_wxyz=frames.quat_multiply(q, frames.quat_from_small_rotation(att_noise)),
            tracking_valid=True, latency_s=cfg.latency_s, frame_number=self._next_frame))

    def latest(self, t_now_s: float) -> PoseSample | None:
        """The newest frame visible at ``t_now_s`` (captured at least ``latency_s`` earlier)."""
        while self._in_flight and self._in_flight[0].t_s + self._in_flight[0].latency_s <= t_now_s + _TIME_EPS_S:
            self._latest = self._in_flight.popleft()
        return self._latest


class ImuSensor:
    """Gyro and accelerometer (specific force), in the sensor's axes: body FLU turned by the
    mounting's ``misalignment_rad`` (a rotation vector, the truth's).

    Each axis reads truth + a constant turn-on bias (drawn once, per axis N(0, ``*_bias_*``)) +
    white noise (per sample N(0, ``*_noise_*``)) + vibration: each rotor shakes the sensor at its
    rotation rate ``rotor_hz_per_sqrt_n·√f`` and at twice it (the blade pass, ``blade_pass_ratio``
    of the amplitude) along its own direction (drawn once), with an amplitude proportional to its
    thrust f. A sample is the average over the sample period (as
    PX4's integrated HIGHRES_IMU is), so a rotor's sinusoid arrives scaled by sinc(f·T) and
    aliased to the sample rate. Samples are taken on the grid ``k / rate_hz``: :meth:`sample` may
    be called every physics step; it makes a new sample (stamped with the call time) when a grid
    instant has been reached, and otherwise returns the previous one unchanged.
    """

    def __init__(self, cfg: ImuSensorConfig, rng: np.random.Generator, enabled: bool = True,
                 misalignment_rad=(0.0, 0.0, 0.0)):
        self.cfg = cfg
        self.enabled = enabled
        self._rng = rng
        self.period_s = 1.0 / cfg.rate_hz
        self.gyro_bias_flu_rad_s = rng.normal(0.0, cfg.gyro_bias_rad_s, 3) if enabled else np.zeros(3)
        self.accel_bias_flu_m_s2 = rng.normal(0.0, cfg.accel_bias_m_s2, 3) if enabled else np.zeros(3)
        mount = frames.quat_from_rotation_vector(require_finite_array("misalignment_rad", misalignment_rad))
        self._body_to_sensor = frames.quat_to_rotmat(mount).T  # a body vector in the sensor's axes
        directions = rng.normal(size=(2, 4, 3)) if enabled else np.ones((2, 4, 3))
        self._vibration_axes = directions / np.linalg.norm(directions, axis=-1, keepdims=True)
        self._rotor_phase_rad = rng.uniform(0.0, 2.0 * math.pi, 4) if enabled else np.zeros(4)
        self._last_sample_s: float | None = None
        self._next_sample = 0
        self._latest: ImuSample | None = None

    def sample(self, t_s: float, gyro_true_flu: np.ndarray, specific_force_true_flu: np.ndarray,
               rotor_thrust_n: np.ndarray | None = None) -> ImuSample:
        gyro = require_finite_array("gyro_true_flu", gyro_true_flu)
        accel = require_finite_array("specific_force_true_flu", specific_force_true_flu)
        if not self.enabled:
            self._latest = ImuSample(t_s=t_s, gyro_flu_rad_s=gyro.copy(), accel_flu_m_s2=accel.copy())
            return self._latest
        if self._latest is None or t_s + _TIME_EPS_S >= self._next_sample * self.period_s:
            cfg, rng = self.cfg, self._rng
            gyro_vib, accel_vib = self._vibration(t_s, rotor_thrust_n)
            self._latest = ImuSample(
                t_s=t_s,
                gyro_flu_rad_s=self._body_to_sensor @ gyro + gyro_vib + self.gyro_bias_flu_rad_s
                + rng.normal(0.0, cfg.gyro_noise_rad_s, gyro.shape),
                accel_flu_m_s2=self._body_to_sensor @ accel + accel_vib + self.accel_bias_flu_m_s2
                + rng.normal(0.0, cfg.accel_noise_m_s2, accel.shape))
            self._next_sample = math.floor(t_s / self.period_s + _TIME_EPS_S) + 1
        return self._latest

    def _vibration(self, t_s: float, rotor_thrust_n) -> tuple[np.ndarray, np.ndarray]:
        """The rotors' shaking averaged over the last sample period: (gyro, accel)."""
        elapsed = self.period_s if self._last_sample_s is None else t_s - self._last_sample_s
        self._last_sample_s = t_s
        if rotor_thrust_n is None:
            return np.zeros(3), np.zeros(3)
        thrust = np.maximum(np.asarray(rotor_thrust_n, dtype=float), 0.0)
        freq_hz = self.cfg.rotor_hz_per_sqrt_n * np.sqrt(thrust)
        self._rotor_phase_rad = (self._rotor_phase_rad + 2.0 * math.pi * freq_hz * elapsed) % (2.0 * math.pi)
        span = freq_hz * self.period_s
        # the mean of each harmonic's sine over the period that ends at the present phase: the
        # rotation rate (imbalance) and the two-blade pass at twice it
        phase = self._rotor_phase_rad
        mean_wave = (np.sinc(span) * np.sin(phase - math.pi * span)
                     + self.cfg.blade_pass_ratio * np.sinc(2.0 * span) * np.sin(2.0 * (phase - math.pi * span))) * thrust
        gyro = self.cfg.vibration_gyro_rad_s_per_n * (mean_wave @ self._vibration_axes[0])
        accel = self.cfg.vibration_accel_m_s2_per_n * (mean_wave @ self._vibration_axes[1])
        return gyro, accel


class JointEncoder:
    """The XM430's Present Position: the angle rounded to whole counts (4096 per turn, SRC)."""

    def __init__(self, cfg: EncoderConfig, enabled: bool = True):
        self.cfg = cfg
        self.enabled = enabled
        self.step_rad = 2.0 * math.pi / cfg.counts_per_rev

    def measure(self, alpha_rad: np.ndarray) -> np.ndarray:
        alpha = np.asarray(alpha_rad, dtype=float)
        if not self.enabled:
            return alpha.copy()
        return np.floor(alpha / self.step_rad + 0.5) * self.step_rad
