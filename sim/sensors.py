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
from typing import Sequence

import numpy as np

from companion import frames
from companion.config import EncoderConfig, ImuSensorConfig, MocapSensorConfig
from companion.errors import ConfigError, InputRejected
from companion.model import per_trial
from companion.types import ImuSample, PoseSample
from companion.validation import require_finite_array

from ._ops import one_per_trial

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

    A batch (``batch_shape``) tracks that many vehicles at once, poses (..., 3) and (..., 4): each
    trial has its own random stream (``rng``, one per trial) and may have its own settings
    (``cfg``, one per trial; the frame rate is shared). Its :meth:`latest` is one
    :class:`PoseSample` of arrays over the batch, ``tracking_valid`` False where a trial has no
    frame yet (its figures NaN, its frame number −1).
    """

    def __init__(self, cfg: MocapSensorConfig | Sequence[MocapSensorConfig], rng: np.random.Generator | Sequence[np.random.Generator],
                 enabled: bool = True, batch_shape: tuple[int, ...] = ()):
        self.batch_shape = shape = tuple(int(n) for n in batch_shape)
        self._rngs = one_per_trial("rng", rng, shape, np.random.Generator, shared=False)
        self.enabled = enabled
        self.configure(cfg)
        self.period_s = 1.0 / self.cfg.rate_hz
        self._next_frame = 0
        self._previous: tuple[float, np.ndarray, np.ndarray] | None = None
        self._in_flight: deque[PoseSample] = deque()
        self._latest: PoseSample | None = None
        if shape:
            self._latest = PoseSample(t_s=np.full(shape, np.nan), pos_enu_m=np.full(shape + (3,), np.nan),
                                      q_wxyz=np.full(shape + (4,), np.nan), tracking_valid=np.zeros(shape, dtype=bool),
                                      latency_s=np.full(shape, 0.0 if not enabled else self.latency_s),
                                      frame_number=np.full(shape, -1))
        self._forced: list = []
        self._taken: tuple[float, int] | None = None  # (instant, frames captured) of a batch's last take
        self.frames_captured = 0
        self.frames_lost = np.zeros(shape, dtype=int) if shape else 0

    def configure(self, cfg: MocapSensorConfig | Sequence[MocapSensorConfig]) -> None:
        """The settings from now on (one section, or one per trial of a batch); the frame rate stays."""
        shape = self.batch_shape
        cfgs = one_per_trial("mocap cfg", cfg, shape, MocapSensorConfig)
        rate_hz = getattr(self, "cfg", cfgs[0]).rate_hz
        if any(c.rate_hz != rate_hz for c in cfgs):
            raise ConfigError(f"mocap cfg: rate_hz must stay {rate_hz:g} Hz, shared by every trial")
        self.cfg = cfgs[0]
        self.latency_s = per_trial([c.latency_s for c in cfgs], shape)
        self._pos_noise_m = per_trial([c.pos_noise_m for c in cfgs], shape)
        self._att_noise_rad = per_trial([c.att_noise_rad for c in cfgs], shape)
        self._dropout_prob = per_trial([c.dropout_prob for c in cfgs], shape)

    def force_dropout(self, t0_s, t1_s) -> None:
        """Lose every frame captured in [t0_s, t1_s): floats, or arrays over a batch (a trial
        without this window has NaN for both)."""
        t0, t1 = np.asarray(t0_s, dtype=float), np.asarray(t1_s, dtype=float)
        none = np.isnan(t0) & np.isnan(t1)
        if not np.all(none | (np.isfinite(t0) & np.isfinite(t1) & (t0 <= t1))):
            raise InputRejected(f"force_dropout t1_s = {t1_s!r}: must be finite and ≥ t0_s = {t0_s!r}")
        if not self.batch_shape:
            self._forced.append((float(t0), float(t1)))
            return
        # a batch keeps a table of windows per trial: each trial's goes into its first free slot
        t0, t1 = np.broadcast_to(t0, self.batch_shape), np.broadcast_to(t1, self.batch_shape)
        given = ~np.broadcast_to(none, self.batch_shape)
        if not self._forced:
            self._forced = [np.full(self.batch_shape + (0,), np.nan), np.full(self.batch_shape + (0,), np.nan)]
        starts, ends = self._forced
        free = np.isnan(starts)
        if np.any(given & ~free.any(axis=-1)):
            starts, ends = (np.concatenate([a, np.full(self.batch_shape + (1,), np.nan)], axis=-1) for a in (starts, ends))
            free = np.isnan(starts)
        slot = np.argmax(free, axis=-1)
        rows = np.nonzero(given)
        starts[rows + (slot[rows],)], ends[rows + (slot[rows],)] = t0[rows], t1[rows]
        self._forced = [starts, ends]

    @property
    def next_capture_s(self) -> float:
        """The instant of the next frame; a caller may skip :meth:`record` until the step that crosses it."""
        return self._next_frame * self.period_s if self._previous is not None and self.enabled else -math.inf

    def record(self, t_s: float, pos_enu_m: np.ndarray, q_wxyz: np.ndarray) -> None:
        pos = require_finite_array("pos_enu_m", pos_enu_m).copy()
        q = frames.quat_normalize(require_finite_array("q_wxyz", q_wxyz))
        if not self.enabled:
            self._in_flight.clear()
            self._latest = PoseSample(t_s=t_s if not self.batch_shape else np.full(self.batch_shape, t_s), pos_enu_m=pos,
                                      q_wxyz=q, tracking_valid=True if not self.batch_shape else np.ones(self.batch_shape, bool),
                                      latency_s=self._latest.latency_s if self.batch_shape else 0.0,
                                      frame_number=self._next_frame if not self.batch_shape
                                      else np.full(self.batch_shape, self._next_frame))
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
        # Keep the queue short even if nobody reads: a frame every trial sees is taken in now.
        self._take_visible(t_s)

    @staticmethod
    def _nlerp(q0: np.ndarray, q1: np.ndarray, w: float) -> np.ndarray:
        if q1.ndim == 1:
            q1 = q1 if np.dot(q0, q1) >= 0.0 else -q1
        else:
            q1 = np.where(np.sum(q0 * q1, axis=-1, keepdims=True) >= 0.0, q1, -q1)
        return frames.quat_normalize((1.0 - w) * q0 + w * q1)

    def _capture(self, t_frame_s: float, pos: np.ndarray, q: np.ndarray) -> None:
        # Draw every frame's randomness, lost or not, so a forced window leaves the rest unchanged.
        pos_noise, att_noise, lost = self._draw()
        t = t_frame_s + _TIME_EPS_S
        if not self.batch_shape:
            for t0, t1 in self._forced:
                lost = lost or (t0 <= t < t1)
        elif self._forced:
            starts, ends = self._forced
            lost = lost | np.any((starts <= t) & (t < ends), axis=-1)
        self.frames_captured += 1
        self.frames_lost = self.frames_lost + lost
        if np.all(lost):
            return
        self._in_flight.append(PoseSample(
            t_s=t_frame_s, pos_enu_m=pos + pos_noise,
            q_wxyz=frames.quat_multiply(q, frames.quat_from_small_rotation(att_noise)),
            tracking_valid=True if not self.batch_shape else ~lost, latency_s=self.latency_s, frame_number=self._next_frame))

    def _draw(self):
        """One frame's position noise, attitude noise and loss, from each trial's own stream."""
        if not self.batch_shape:
            rng = self._rngs[0]
            return (rng.normal(0.0, self._pos_noise_m, 3), rng.normal(0.0, self._att_noise_rad, 3),
                    bool(rng.random() < self._dropout_prob))
        draws = [(rng.normal(0.0, sp, 3), rng.normal(0.0, sa, 3), rng.random() < p) for rng, sp, sa, p in zip(
            self._rngs, *(np.broadcast_to(v, self.batch_shape).ravel()
                          for v in (self._pos_noise_m, self._att_noise_rad, self._dropout_prob)))]
        pos, att, lost = zip(*draws)
        shape = self.batch_shape
        return np.reshape(pos, shape + (3,)), np.reshape(att, shape + (3,)), np.reshape(lost, shape)

    def _take_visible(self, t_now_s: float) -> None:
        """Take in the frames visible at ``t_now_s`` (captured at least ``latency_s`` earlier)."""
        queue, t = self._in_flight, t_now_s + _TIME_EPS_S
        if not self.batch_shape:
            while queue and queue[0].t_s + queue[0].latency_s <= t:
                self._latest = queue.popleft()
            return
        if self._taken == (t, self.frames_captured):  # the batch's every lane asks at one instant
            return
        self._taken = (t, self.frames_captured)
        latest = self._latest
        for frame in queue:  # in capture order: a newer frame a trial sees replaces an older one
            seen = frame.tracking_valid & (frame.t_s + frame.latency_s <= t)
            if not np.any(seen):
                continue
            latest = PoseSample(
                t_s=np.where(seen, frame.t_s, latest.t_s), pos_enu_m=np.where(seen[..., None], frame.pos_enu_m, latest.pos_enu_m),
                q_wxyz=np.where(seen[..., None], frame.q_wxyz, latest.q_wxyz), tracking_valid=latest.tracking_valid | seen,
                latency_s=np.where(seen, frame.latency_s, latest.latency_s),
                frame_number=np.where(seen, frame.frame_number, latest.frame_number))
        self._latest = latest
        while queue and np.all(queue[0].t_s + queue[0].latency_s <= t):  # every trial has seen it
            queue.popleft()

    def latest(self, t_now_s: float) -> PoseSample | None:
        """The newest frame visible at ``t_now_s`` (captured at least ``latency_s`` earlier)."""
        self._take_visible(t_now_s)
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

    A batch (``batch_shape``): rates, forces (..., 3) and thrusts (..., 4) over the batch, one
    random stream per trial (``rng``) and, per trial, its own ``misalignment_rad`` (..., 3).
    """

    def __init__(self, cfg: ImuSensorConfig, rng: np.random.Generator | Sequence[np.random.Generator], enabled: bool = True,
                 misalignment_rad=(0.0, 0.0, 0.0), batch_shape: tuple[int, ...] = ()):
        self.cfg = cfg
        self.enabled = enabled
        self.batch_shape = shape = tuple(int(n) for n in batch_shape)
        self._rngs = one_per_trial("rng", rng, shape, np.random.Generator, shared=False)
        self.period_s = 1.0 / cfg.rate_hz

        def drawn(draw, off: np.ndarray) -> np.ndarray:
            """Each trial's draw from its own stream, in the order one trial draws them."""
            if not enabled:
                return np.broadcast_to(off, shape + off.shape).copy()
            return draw(self._rngs[0]) if not shape else np.reshape([draw(r) for r in self._rngs], shape + off.shape)

        self.gyro_bias_flu_rad_s = drawn(lambda r: r.normal(0.0, cfg.gyro_bias_rad_s, 3), np.zeros(3))
        self.accel_bias_flu_m_s2 = drawn(lambda r: r.normal(0.0, cfg.accel_bias_m_s2, 3), np.zeros(3))
        mount = frames.quat_from_rotation_vector(require_finite_array("misalignment_rad", misalignment_rad))
        self._body_to_sensor = np.swapaxes(frames.quat_to_rotmat(np.broadcast_to(mount, shape + (4,))), -1, -2)
        directions = drawn(lambda r: r.normal(size=(2, 4, 3)), np.ones((2, 4, 3)))
        self._vibration_axes = directions / np.linalg.norm(directions, axis=-1, keepdims=True)
        self._rotor_phase_rad = drawn(lambda r: r.uniform(0.0, 2.0 * math.pi, 4), np.zeros(4))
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
            gyro_vib, accel_vib = self._vibration(t_s, rotor_thrust_n)
            gyro_noise, accel_noise = self._noise()
            self._latest = ImuSample(
                t_s=t_s,
                gyro_flu_rad_s=self._to_sensor(gyro) + gyro_vib + self.gyro_bias_flu_rad_s + gyro_noise,
                accel_flu_m_s2=self._to_sensor(accel) + accel_vib + self.accel_bias_flu_m_s2 + accel_noise)
            self._next_sample = math.floor(t_s / self.period_s + _TIME_EPS_S) + 1
        return self._latest

    def _to_sensor(self, body: np.ndarray) -> np.ndarray:
        if not self.batch_shape:
            return self._body_to_sensor @ body
        return np.einsum("...ij,...j->...i", self._body_to_sensor, np.broadcast_to(body, self.batch_shape + (3,)))

    def _noise(self) -> tuple[np.ndarray, np.ndarray]:
        """One sample's white noise (gyro, accelerometer), from each trial's own stream."""
        cfg = self.cfg
        if not self.batch_shape:
            rng = self._rngs[0]
            return rng.normal(0.0, cfg.gyro_noise_rad_s, 3), rng.normal(0.0, cfg.accel_noise_m_s2, 3)
        draws = [(r.normal(0.0, cfg.gyro_noise_rad_s, 3), r.normal(0.0, cfg.accel_noise_m_s2, 3)) for r in self._rngs]
        gyro, accel = zip(*draws)
        return np.reshape(gyro, self.batch_shape + (3,)), np.reshape(accel, self.batch_shape + (3,))

    def _vibration(self, t_s: float, rotor_thrust_n) -> tuple[np.ndarray, np.ndarray]:
        """The rotors' shaking averaged over the last sample period: (gyro, accel)."""
        elapsed = self.period_s if self._last_sample_s is None else t_s - self._last_sample_s
        self._last_sample_s = t_s
        if rotor_thrust_n is None:
            return np.zeros(self.batch_shape + (3,)), np.zeros(self.batch_shape + (3,))
        thrust = np.maximum(np.asarray(rotor_thrust_n, dtype=float), 0.0)
        freq_hz = self.cfg.rotor_hz_per_sqrt_n * np.sqrt(thrust)
        self._rotor_phase_rad = (self._rotor_phase_rad + 2.0 * math.pi * freq_hz * elapsed) % (2.0 * math.pi)
        span = freq_hz * self.period_s
        # the mean of each harmonic's sine over the period that ends at the present phase: the
        # rotation rate (imbalance) and the two-blade pass at twice it
        phase = self._rotor_phase_rad
        mean_wave = (np.sinc(span) * np.sin(phase - math.pi * span)
                     + self.cfg.blade_pass_ratio * np.sinc(2.0 * span) * np.sin(2.0 * (phase - math.pi * span))) * thrust
        axes = self._vibration_axes
        gyro = self.cfg.vibration_gyro_rad_s_per_n * _wave_along(mean_wave, axes[..., 0, :, :])
        accel = self.cfg.vibration_accel_m_s2_per_n * _wave_along(mean_wave, axes[..., 1, :, :])
        return gyro, accel


def _wave_along(wave: np.ndarray, axes: np.ndarray) -> np.ndarray:
    """Each rotor's wave (..., 4) along its axis (..., 4, 3), summed over the rotors: (..., 3)."""
    return wave @ axes if wave.ndim == 1 else (wave[..., None, :] @ axes)[..., 0, :]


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
