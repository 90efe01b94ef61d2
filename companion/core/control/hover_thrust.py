"""The hover thrust, estimated in flight: departure 4 (``ControlConfig.hover_thrust_estimator``).

Every controller here turns its thrust in newtons into PX4's normalised collective through the
hover-thrust calibration, ``thrust_norm = h · u1 / (m̂ g)`` (companion/core/control/allocation.py).
With the configured ``h = hover_thrust_norm`` that is exact only on the vehicle the file
describes: a real airframe 10 % heavier, or rotors 5 % weaker, leaves a standing thrust deficit
that the paper's law, having no integral action, carries as a height error (measured on the
randomized truth vehicles: README, "Mass uncertainty"). PX4 meets the same problem with its
hover-thrust estimator (``mc_hover_thrust_estimator``, on by default as ``MPC_USE_HTE``); this is
that estimator, for the companion's own thrust conversion:

* state: the hover thrust h (normalised), a random walk with process noise ``HTE_HT_NOISE``
  (SRC: PX4 default 0.0036 /s), initial uncertainty ``HTE_HT_ERR_INIT`` (SRC: 0.1);
* measurement: the vertical specific force the IMU reads, f_up = (R·f_imu)_z, against the model
  f_up = g · T_z / h, T_z the vertical part of the collective the rotors deliver (what was sent,
  through the nominal rotor lag), so climbs and descents inform it too, not only hovers; what the
  model leaves out (drag, ground effect, the wake on the arm) is learnt as hover thrust, as PX4's
  estimator learns it;
* innovation gate ``HTE_ACC_GATE`` (SRC: 3 standard deviations); measurement noise fixed at
  ``ACCEL_NOISE_M_S2`` (ASM: the rotors' vibration in a 200 Hz IMU sample; PX4 adapts it);
* fused only in the air, and bounded to ± ``MAX_RELATIVE_ERROR`` of the configured value (ASM):
  a wildly different estimate is a fault to report, not a calibration to follow.

Pure arithmetic on a leading batch shape; no I/O, no clock.
"""

from __future__ import annotations

import numpy as np

from companion.frames import GRAVITY_M_S2

PROCESS_NOISE_PER_S = 0.0036  # SRC: HTE_HT_NOISE
INITIAL_STD = 0.1  # SRC: HTE_HT_ERR_INIT
GATE_SD = 3.0  # SRC: HTE_ACC_GATE
ACCEL_NOISE_M_S2 = 1.5  # ASM
MAX_RELATIVE_ERROR = 0.3  # ASM
MIN_THRUST_Z = 0.05  # below this the measurement says nothing about h (free fall, idle)


class HoverThrustEstimator:
    """A one-state Kalman filter of the hover thrust (module docstring)."""

    def __init__(self, configured_norm: float, batch_shape: tuple[int, ...] = ()):
        self.configured_norm = float(configured_norm)
        self._shape = tuple(batch_shape)
        self._lo = self.configured_norm * (1.0 - MAX_RELATIVE_ERROR)
        self._hi = self.configured_norm * (1.0 + MAX_RELATIVE_ERROR)
        self.reset()

    def reset(self) -> None:
        self.hover_thrust_norm = np.full(self._shape, self.configured_norm)
        self.variance = np.full(self._shape, INITIAL_STD ** 2)
        self.rejected = np.zeros(self._shape, dtype=int)

    def update(self, dt_s: float, thrust_z_norm, specific_force_up_m_s2, in_air) -> np.ndarray:
        """Predict over ``dt_s``, then fuse one measurement where ``in_air``; returns h."""
        self.variance = self.variance + PROCESS_NOISE_PER_S ** 2 * max(float(dt_s), 0.0)
        h = self.hover_thrust_norm
        thrust_z = np.asarray(thrust_z_norm, dtype=float)
        measured = np.asarray(specific_force_up_m_s2, dtype=float)
        usable = np.asarray(in_air, dtype=bool) & (thrust_z > MIN_THRUST_Z) & np.isfinite(measured)
        jacobian = -GRAVITY_M_S2 * thrust_z / (h * h)
        innovation = np.where(usable, measured - GRAVITY_M_S2 * thrust_z / h, 0.0)
        innovation_var = jacobian * jacobian * self.variance + ACCEL_NOISE_M_S2 ** 2
        accepted = usable & (innovation * innovation <= GATE_SD ** 2 * innovation_var)
        self.rejected = self.rejected + (usable & ~accepted)
        gain = np.where(accepted, self.variance * jacobian / innovation_var, 0.0)
        self.hover_thrust_norm = np.clip(h + gain * innovation, self._lo, self._hi)
        self.variance = (1.0 - gain * jacobian) * self.variance
        return self.hover_thrust_norm
