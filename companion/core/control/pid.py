"""A plain PX4-style cascade: what a user would fly without this project.

Position P → velocity PID → acceleration setpoint (PX4's multicopter position controller, gains
``PidGains`` with PX4's default magnitudes), the acceleration turned into a world force with the
nominal mass, then the same force → (u1, φd, θd) mapping and tilt limit as the adaptive law
(``allocation.attitude_from_force``). The joints get a PD on the reference. In torque mode the
attitude is closed here by the PX4-like attitude P and rate PID below; in attitude mode the
autopilot closes it.

The pieces are the ones the simulated autopilot (``sim/autopilot.py``) is made of, so the
companion's PID and the autopilot's own HOLD/LAND behave alike:

* :class:`PositionCascade` — ``v_sp = P_pos (p_sp − p) + v_ff``,
  ``a_sp = P_vel (v_sp − v) + I_vel ∫(v_sp − v) − D_vel v̇ + a_ff``, with v̇ from a first-order
  filtered difference of the velocity (cut-off ``VEL_DERIV_CUTOFF_HZ``, ASM) and the integrator
  held while the output saturated (PX4 does the same through its anti-reset windup).
* :func:`attitude_rate_setpoint` — quaternion P: ``q_e = q⁻¹ ⊗ q_d``,
  ``ω_sp = K ⊙ 2 sgn(q_e,w) q_e,xyz`` in body axes, clipped to the rate limits. (PX4 in addition
  de-prioritises yaw with MC_YAW_WEIGHT for large errors; not modelled.)
* :class:`RatePid` — ``u = P e + ∫ I e dt − D ω̇`` (K = 1 folded in), the integrator clamped to
  ±MC_*_INT_LIM and held while the mixer saturated; ω̇ from a filtered difference of the gyro
  (cut-off ``GYRO_DERIV_CUTOFF_HZ``). The output is PX4's normalised torque (actuator controls
  −1..1); its physical size is the allocation's normalisation ``u ⊙ (2 L f_max, 2 L f_max,
  4 k f_max)``. Through the inertia J that gives this vehicle rate loops of K·P·τ_full/J: about
  0.15 · 13 N·m / 0.06 kg·m² ≈ 32 s⁻¹ in roll/pitch and 0.2 · 1.2 N·m / 0.085 kg·m² ≈ 2.8 s⁻¹ in
  yaw (DER, arm at its take-off pose). Yaw is slow on this airframe: its full-scale torque is
  only the rotors' drag.

PX4 default gains (SRC: PX4 parameter reference, mc_att_control / mc_rate_control; the frames
FLU here and FRD there differ only in the sign of y and z, which the symmetric gains absorb).
"""

from __future__ import annotations

import numpy as np

from companion.config import PidGains
from companion.frames import (GRAVITY_M_S2, body_torque_to_euler_torque, body_z_axis_from_euler, euler_rate_matrix,
                      euler_zyx_to_quat, quat_conjugate, quat_multiply)
from companion.types import Chi
from companion.core.control.timing import StepTimer
from companion.core.control.allocation import ActuatorLimits, ControlOutput, attitude_from_force, broadcast_copy, limit_tilt, rotor_geometry

MC_ATTITUDE_P = np.array([6.5, 6.5, 2.8])  # SRC: MC_ROLL_P, MC_PITCH_P (long-standing 6.5; some recent trees 4.0), MC_YAW_P
MC_RATE_MAX_RAD_S = np.radians([220.0, 220.0, 200.0])  # SRC: MC_ROLLRATE_MAX, MC_PITCHRATE_MAX, MC_YAWRATE_MAX
MC_RATE_P = np.array([0.15, 0.15, 0.2])  # SRC: MC_ROLLRATE_P, MC_PITCHRATE_P, MC_YAWRATE_P
MC_RATE_I = np.array([0.2, 0.2, 0.1])  # SRC: MC_*RATE_I
MC_RATE_D = np.array([0.003, 0.003, 0.0])  # SRC: MC_*RATE_D
MC_RATE_K = np.array([1.0, 1.0, 1.0])  # SRC: MC_*RATE_K
MC_RATE_INT_LIM = np.array([0.3, 0.3, 0.3])  # SRC: MC_RR_INT_LIM, MC_PR_INT_LIM, MC_YR_INT_LIM
GYRO_DERIV_CUTOFF_HZ = 30.0  # ASM: PX4 low-passes the gyro derivative of the D term (IMU_DGYRO_CUTOFF)
VEL_DERIV_CUTOFF_HZ = 5.0  # ASM: low-pass of the velocity derivative of the velocity D term

E3 = np.array([0.0, 0.0, 1.0])


class FilteredDerivative:
    """The derivative a D term acts on: a backward difference, low-passed (first order, exact)."""

    def __init__(self, cutoff_hz: float, shape: tuple[int, ...]):
        self._wc = 2.0 * np.pi * cutoff_hz
        self._shape = shape
        self.reset()

    def reset(self) -> None:
        self._previous: np.ndarray | None = None
        self.value = np.zeros(self._shape)

    def update(self, dt_s: float, signal: np.ndarray) -> np.ndarray:
        if self._previous is not None and dt_s > 0.0:
            raw = (signal - self._previous) / dt_s
            self.value = self.value - np.expm1(-self._wc * dt_s) * (raw - self.value)
        self._previous = signal
        return self.value


class PositionCascade:
    """PX4 MPC-style position P → velocity PID, world ENU, giving an acceleration setpoint (m/s²)."""

    def __init__(self, gains: PidGains, batch_shape: tuple[int, ...] = ()):
        self._pos_p = np.array(gains.pos_p)
        self._vel_p = np.array(gains.vel_p)
        self._vel_i = np.array(gains.vel_i)
        self._vel_d = np.array(gains.vel_d)
        self._shape = tuple(batch_shape) + (3,)
        self._accel = FilteredDerivative(VEL_DERIV_CUTOFF_HZ, self._shape)
        self.reset()

    def reset(self) -> None:
        self.integral = np.zeros(self._shape)
        self._accel.reset()

    def update(self, dt_s: float, pos_sp, vel_ff, acc_ff, pos, vel, frozen) -> np.ndarray:
        vel = np.asarray(vel, dtype=float)
        accel = self._accel.update(dt_s, vel)
        vel_error = self._pos_p * (np.asarray(pos_sp) - pos) + vel_ff - vel
        self.integral = np.where(np.asarray(frozen)[..., None], self.integral,
                                 self.integral + self._vel_i * vel_error * dt_s)
        return self._vel_p * vel_error + self.integral - self._vel_d * accel + acc_ff


def attitude_rate_setpoint(q_wxyz: np.ndarray, q_des_wxyz: np.ndarray) -> np.ndarray:
    """PX4-style quaternion P: body FLU rate setpoint (rad/s) toward the desired attitude."""
    q_err = quat_multiply(quat_conjugate(q_wxyz), q_des_wxyz)
    sign = np.where(q_err[..., 0:1] < 0.0, -2.0, 2.0)
    return np.clip(MC_ATTITUDE_P * sign * q_err[..., 1:4], -MC_RATE_MAX_RAD_S, MC_RATE_MAX_RAD_S)


class RatePid:
    """PX4-style body-rate PID; output in normalised torque units (module docstring)."""

    def __init__(self, batch_shape: tuple[int, ...] = ()):
        self._shape = tuple(batch_shape) + (3,)
        self._p = MC_RATE_K * MC_RATE_P
        self._i = MC_RATE_K * MC_RATE_I
        self._d = MC_RATE_K * MC_RATE_D
        self._angular_accel = FilteredDerivative(GYRO_DERIV_CUTOFF_HZ, self._shape)
        self.reset()

    def reset(self) -> None:
        self.integral = np.zeros(self._shape)
        self._angular_accel.reset()

    def update(self, dt_s: float, rate_sp: np.ndarray, rate: np.ndarray, frozen) -> np.ndarray:
        rate = np.asarray(rate, dtype=float)
        angular_accel = self._angular_accel.update(dt_s, rate)
        error = rate_sp - rate
        integral = np.clip(self.integral + self._i * error * dt_s, -MC_RATE_INT_LIM, MC_RATE_INT_LIM)
        self.integral = np.where(np.asarray(frozen)[..., None], self.integral, integral)
        return self._p * error + self.integral - self._d * angular_accel


class PidController:
    """The cascade of the module docstring behind the common ``Controller`` interface.

    Gains: PX4's defaults (``PidGains``, the constants above) and ``PidGains.joint_p/joint_d``;
    by the tuning rule of adaptive.py, nothing here is re-tuned after a comparison. The actuator
    ``limits`` also say the output mode; ``nominal_mass_kg`` turns the acceleration into a force.
    """

    name = "pid"

    def __init__(self, gains: PidGains, limits: ActuatorLimits, *, nominal_mass_kg: float,
                 batch_shape: tuple[int, ...] = ()):
        self.batch_shape = tuple(batch_shape)
        self.torque_mode = limits.torque_mode
        self._mass_kg = nominal_mass_kg
        self._joint_p, self._joint_d = gains.joint_p, gains.joint_d
        self._limits = limits
        self._torque_full_scale = rotor_geometry(limits.rotors).torque_full_scale_nm
        self.cascade = PositionCascade(gains, batch_shape)
        self.rates = RatePid(batch_shape)
        self._timer = StepTimer()
        self.reset()

    def reset(self) -> None:
        self._timer.reset()
        self.cascade.reset()
        self.rates.reset()
        self._saturated = np.zeros(self.batch_shape, dtype=bool)

    def update(self, t_s: float, chi, dchi, chi_d, dchi_d, ddchi_d) -> ControlOutput:
        dt = self._timer.elapsed(float(t_s))
        chi, dchi = np.asarray(chi, dtype=float), np.asarray(dchi, dtype=float)
        chi_d, dchi_d, ddchi_d = (broadcast_copy(a, chi.shape) for a in (chi_d, dchi_d, ddchi_d))
        acc = self.cascade.update(dt, chi_d[..., Chi.POS], dchi_d[..., Chi.POS], ddchi_d[..., Chi.POS],
                                  chi[..., Chi.POS], dchi[..., Chi.POS], self._saturated)
        force, tilt_limited = limit_tilt(self._mass_kg * (acc + GRAVITY_M_S2 * E3), self._limits.max_tilt_rad)
        rpy = chi[..., Chi.RPY]
        thrust = np.maximum(np.sum(force * body_z_axis_from_euler(rpy), axis=-1), 0.0)
        rpy_des = np.concatenate([attitude_from_force(force, chi_d[..., Chi.YAW]), chi_d[..., Chi.YAW:Chi.YAW + 1]], axis=-1)
        joint_torque = (-self._joint_p * (chi[..., Chi.ALPHA] - chi_d[..., Chi.ALPHA])
                        - self._joint_d * (dchi[..., Chi.ALPHA] - dchi_d[..., Chi.ALPHA]))
        if self.torque_mode:
            omega = np.einsum("...ij,...j->...i", euler_rate_matrix(rpy), dchi[..., Chi.RPY])
            rate_sp = attitude_rate_setpoint(euler_zyx_to_quat(rpy), euler_zyx_to_quat(rpy_des))
            torque_body = self.rates.update(dt, rate_sp, omega, self._saturated) * self._torque_full_scale
        else:
            torque_body = np.zeros(self.batch_shape + (3,))
        self._saturated = self._limits.saturated(thrust, torque_body, joint_torque) | tilt_limited
        tau = np.concatenate([force, body_torque_to_euler_torque(rpy, torque_body), joint_torque], axis=-1)
        return ControlOutput(
            force_world_n=force, thrust_n=thrust, rpy_des_rad=rpy_des,
            rpy_rate_des_rad_s=np.concatenate([np.zeros(self.batch_shape + (2,)), dchi_d[..., Chi.YAW:Chi.YAW + 1]], axis=-1),
            torque_body_flu_nm=torque_body, joint_torque_nm=joint_torque, tau=tau,
            diagnostics={"saturated": self._saturated, "vel_integral": self.cascade.integral},
            t_s=float(t_s),
        )
