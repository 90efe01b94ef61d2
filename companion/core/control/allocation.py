"""From the control law's generalised forces to what the actuators take.

The laws in this package produce a :class:`ControlOutput`: a desired world force, the collective
thrust ``u1`` and desired roll/pitch/yaw that realise it, body torques (torque mode) and joint
torques. This module turns that into the three things the hardware accepts, and holds the
geometry both the companion and the simulated autopilot use.

Rotors (PX4 quad X order, body FLU, arm length ``L`` from the centre to each motor,
``a = L/√2``)::

    rotor  position (x, y)   spin (seen from above)   yaw torque on the body per newton
    1      ( a, −a)  front-right   CCW                  −k
    2      (−a,  a)  rear-left     CCW                  −k
    3      ( a,  a)  front-left    CW                   +k
    4      (−a, −a)  rear-right    CW                   +k

with ``k = k_m/k_f`` (``RotorConfig.torque_ratio_m``). Thrust acts along body +z, so
``τx = Σ y_i f_i``, ``τy = −Σ x_i f_i``, ``τz = Σ ±k f_i``.

**Normalisation of actuator controls** (PX4 ≤ 1.13 control group 0). PX4's normalised quad-X
mixer (``quad_x``, SRC: PX4 mixer_multirotor_normalized) sets each rotor command
``c_i = thrust + roll·r_i + pitch·p_i + yaw·y_i`` with ``|r_i| = |p_i| = 0.7071`` and
``|y_i| = 1``, and ``c_i ∈ [0, 1]``. With a linear thrust curve (``THR_MDL_FAC = 0``) a command
``c`` is ``c·f_max`` newtons, so a unit control on each axis means, on this vehicle (DER):

* thrust: ``T = 4 f_max · thrust_norm``  (80 N at the default 20 N rotors);
* roll, pitch: ``τ = 2 L f_max · u``   (13.0 N·m; ``4 · 0.7071 · a · f_max``);
* yaw: ``τ = 4 k f_max · u``           (1.2 N·m).

These are scales, not reachable maxima: the torques a real rotor set can give at a thrust level
are what :func:`mix_x` leaves after desaturation. The FLU torques here differ from PX4's FRD
controls only in the sign of pitch and yaw; the PX4-facing code flips them through frames.py.

**Attitude mode thrust** (PX4 ``SET_ATTITUDE_TARGET``): ``thrust_norm = hover_thrust_norm · u1 /
(m̂ g)`` — the hover-thrust calibration a lab measures as ``MPC_THR_HOVER`` (ASM). It agrees with
the actuator normalisation above when ``hover_thrust_norm = m g / (4 f_max)``.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field

import numpy as np

from companion.config import ControlConfig, JointsConfig, RotorConfig
from companion.frames import GRAVITY_M_S2, euler_zyx_to_quat, stack_components
from companion.types import ActuatorSetpoint, AttitudeSetpoint, Chi, JointCommand, JointMode

# Rotor layout in units of a = L/√2 (FLU), and the sign of each rotor's yaw reaction torque.
_ROTOR_X = np.array([1.0, -1.0, 1.0, -1.0])
_ROTOR_Y = np.array([-1.0, 1.0, 1.0, -1.0])
_ROTOR_YAW = np.array([-1.0, -1.0, 1.0, 1.0])
_MIX_TOL_N = 1e-9  # N: tolerance of the rotor-range check


@dataclass(frozen=True)
class ControlOutput:
    """One step of a controller, in physical units. Every array carries the batch shape ``...``.

    ``tau`` is the generalised force [τp (world N), τq (Euler-angle N·m), τα (N·m)] the law
    computed; ``force_world_n`` is the world force the thrust is to realise (weight included);
    ``thrust_n``/``rpy_des_rad`` are that force as a collective thrust and an attitude;
    ``torque_body_flu_nm`` is zero in attitude mode (the autopilot closes attitude there).
    """

    force_world_n: np.ndarray
    thrust_n: np.ndarray
    rpy_des_rad: np.ndarray
    rpy_rate_des_rad_s: np.ndarray
    torque_body_flu_nm: np.ndarray
    joint_torque_nm: np.ndarray
    tau: np.ndarray
    diagnostics: dict[str, np.ndarray] = field(default_factory=dict)
    t_s: float = 0.0


@dataclass(frozen=True)
class RotorGeometry:
    """Effectiveness of the four rotors and the full-scale values of the normalised controls."""

    half_span_m: float  # a = L/√2
    thrust_max_n: float
    torque_ratio_m: float

    @property
    def thrust_full_scale_n(self) -> float:
        return 4.0 * self.thrust_max_n

    @property
    def torque_full_scale_nm(self) -> np.ndarray:
        lever = 2.0 * np.sqrt(2.0) * self.half_span_m * self.thrust_max_n  # = 2 L f_max
        return np.array([lever, lever, 4.0 * self.torque_ratio_m * self.thrust_max_n])

    @property
    def effectiveness(self) -> np.ndarray:
        """B with [T, τx, τy, τz] = B · f (rotor thrusts in N)."""
        a, k = self.half_span_m, self.torque_ratio_m
        return np.stack([np.ones(4), a * _ROTOR_Y, -a * _ROTOR_X, k * _ROTOR_YAW])

    def wrench(self, rotor_thrust_n: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(collective thrust, body torque FLU) of rotor thrusts (..., 4)."""
        w = np.asarray(rotor_thrust_n, dtype=float) @ self.effectiveness.T
        return w[..., 0], w[..., 1:4]


@functools.lru_cache(maxsize=16)
def rotor_geometry(rotors: RotorConfig) -> RotorGeometry:
    return RotorGeometry(rotors.arm_length_m / np.sqrt(2.0), rotors.thrust_max_n, rotors.torque_ratio_m)


def _rotor_parts(thrust_n, torque_body_flu_nm, geo: RotorGeometry):
    """Per-rotor shares (..., 4) of the collective, roll/pitch and yaw demand: their sum is the
    exact allocation f = B⁻¹ [T, τ] (the rows of B are orthogonal for the X layout, so
    B⁻¹ = Bᵀ diag(1/4, 1/4a², 1/4a², 1/4k²))."""
    torque = np.asarray(torque_body_flu_nm, dtype=float)
    base = np.asarray(thrust_n, dtype=float)[..., None] / 4.0
    rp = (torque[..., 0:1] * _ROTOR_Y - torque[..., 1:2] * _ROTOR_X) / (4.0 * geo.half_span_m)
    k = geo.torque_ratio_m
    yaw = torque[..., 2:3] * _ROTOR_YAW / (4.0 * k) if k > 0 else np.zeros_like(rp)
    return base, rp, yaw


def _outside_rotor_range(exact: np.ndarray, f_max: float) -> np.ndarray:
    return (exact.min(axis=-1) < -_MIX_TOL_N) | (exact.max(axis=-1) > f_max + _MIX_TOL_N)


def allocation_saturated(thrust_n, torque_body_flu_nm, rotors: RotorConfig) -> np.ndarray:
    """Whether the exact allocation of this demand leaves a rotor outside [0, f_max] — the
    package's one definition of rotor saturation (the mixer then gives something up)."""
    geo = rotor_geometry(rotors)
    base, rp, yaw = _rotor_parts(thrust_n, torque_body_flu_nm, geo)
    return _outside_rotor_range(base + rp + yaw, geo.thrust_max_n)


def mix_x_report(thrust_n: np.ndarray, torque_body_flu_nm: np.ndarray,
                 rotors: RotorConfig) -> tuple[np.ndarray, np.ndarray]:
    """Rotor thrusts (..., 4) in [0, f_max] for a collective thrust and body torques, and whether
    the demand saturated (:func:`allocation_saturated`).

    Desaturation, in priority order (PX4's multicopter mixer without air mode):

    1. roll/pitch are scaled down until their spread fits one rotor's range;
    2. at low thrust roll/pitch are scaled down further rather than adding thrust;
    3. at high thrust the collective is reduced so that roll/pitch fit under ``f_max``;
    4. yaw gets what headroom is left on every rotor (scaled, never the other axes).

    A demand the rotors can meet passes unchanged.
    """
    geo = rotor_geometry(rotors)
    f_max = geo.thrust_max_n
    base, rp, yaw = _rotor_parts(thrust_n, torque_body_flu_nm, geo)
    exact = base + rp + yaw
    saturated = _outside_rotor_range(exact, f_max)
    if not saturated.any():
        return exact, saturated
    base = np.minimum(np.maximum(base, 0.0), f_max)

    spread = rp.max(axis=-1, keepdims=True) - rp.min(axis=-1, keepdims=True)
    rp = rp * np.minimum(1.0, f_max / np.maximum(spread, _MIX_TOL_N))
    dip = -rp.min(axis=-1, keepdims=True)  # rp sums to zero over the rotors, so dip ≥ 0
    rp = rp * np.where(dip > base, base / np.maximum(dip, _MIX_TOL_N), 1.0)
    mixed = base + rp
    mixed = mixed - np.maximum(mixed.max(axis=-1, keepdims=True) - f_max, 0.0)

    room_up = np.divide(f_max - mixed, yaw, out=np.full_like(yaw, np.inf), where=yaw > 0)
    room_down = np.divide(mixed, -yaw, out=np.full_like(yaw, np.inf), where=yaw < 0)
    yaw_scale = np.minimum(np.maximum(np.minimum(room_up, room_down).min(axis=-1, keepdims=True), 0.0), 1.0)
    rotor = np.minimum(np.maximum(mixed + yaw_scale * yaw, 0.0), f_max)
    return np.where(saturated[..., None], rotor, exact), saturated


def mix_x(thrust_n: np.ndarray, torque_body_flu_nm: np.ndarray, rotors: RotorConfig) -> np.ndarray:
    """Rotor thrusts (..., 4), PX4 quad-X order, after desaturation (see :func:`mix_x_report`)."""
    return mix_x_report(thrust_n, torque_body_flu_nm, rotors)[0]


# --- the under-actuated quadrotor: world force → thrust and attitude ------------------------------

def broadcast_copy(value, shape: tuple[int, ...]) -> np.ndarray:
    """A fresh float array of ``shape`` holding ``value`` (a reference shared by a batch, say)."""
    if np.shape(value) == shape:
        return np.array(value, dtype=float)
    out = np.empty(shape)
    out[...] = value
    return out


def limit_tilt(force_world_n: np.ndarray, max_tilt_rad: float) -> tuple[np.ndarray, np.ndarray]:
    """Shorten the horizontal part of a desired force so that it tilts at most ``max_tilt_rad``
    from world up (the vertical part is kept; a downward demand levels the vehicle). Returns the
    limited force and where the limit acted."""
    f = np.asarray(force_world_n, dtype=float)
    horizontal = np.sqrt(f[..., 0] * f[..., 0] + f[..., 1] * f[..., 1])
    allowed = np.maximum(f[..., 2], 0.0) * np.tan(max_tilt_rad)
    limited = horizontal > allowed
    if not limited.any():
        return f, limited
    keep = np.where(limited, allowed / np.maximum(horizontal, 1e-12), 1.0)
    return np.concatenate([f[..., 0:2] * keep[..., None], f[..., 2:3]], axis=-1), limited


def attitude_from_force(force_world_n: np.ndarray, yaw_rad: np.ndarray) -> np.ndarray:
    """(φd, θd) whose thrust axis points along the world force at yaw ψd (reference §4.3):
    φd = asin((Fx sψ − Fy cψ)/‖F‖), θd = atan2(Fx cψ + Fy sψ, Fz). Exact: R(φd, θd, ψd) e3 ∥ F."""
    f = np.asarray(force_world_n, dtype=float)
    fx, fy, fz = f[..., 0], f[..., 1], f[..., 2]
    cp, sp = np.cos(yaw_rad), np.sin(yaw_rad)
    norm = np.maximum(np.sqrt(fx * fx + fy * fy + fz * fz), 1e-12)
    sin_roll = np.minimum(np.maximum((fx * sp - fy * cp) / norm, -1.0), 1.0)
    return stack_components(f.shape[:-1], np.arcsin(sin_roll), np.arctan2(fx * cp + fy * sp, fz))


# --- limits and saturation -------------------------------------------------------------------------

@dataclass(frozen=True)
class ActuatorLimits:
    """What the actuators take — body torques (torque mode) or an attitude and a thrust — and how
    much of it, in the units of :class:`ControlOutput` (built once per config)."""

    rotors: RotorConfig
    torque_mode: bool
    thrust_norm_per_n: float  # attitude mode: hover_thrust_norm / (m̂ g)
    joint_torque_max_nm: float  # Kt · current limit (current mode); inf in position mode
    max_tilt_rad: float

    @classmethod
    def from_config(cls, control: ControlConfig, rotors: RotorConfig, joints: JointsConfig) -> "ActuatorLimits":
        """From the output mode, thrust calibration and tilt limit of ``control`` (not its gains)."""
        joint_max = joints.torque_constant_nm_per_a * joints.current_limit_a if joints.mode == "current" else np.inf
        return cls(rotors, control.output_mode == "torque",
                   control.hover_thrust_norm / (control.nominal_mass_kg * GRAVITY_M_S2), joint_max, control.max_tilt_rad)

    def saturated(self, thrust_n: np.ndarray, torque_body_flu_nm: np.ndarray,
                  joint_torque_nm: np.ndarray) -> np.ndarray:
        """Whether this command asks more than the actuators give: a rotor outside [0, f_max]
        (torque mode) or normalised thrust above 1 (attitude mode), or a joint beyond its
        current limit."""
        if self.torque_mode:
            rotor_sat = allocation_saturated(thrust_n, torque_body_flu_nm, self.rotors)
        else:
            rotor_sat = np.asarray(thrust_n) * self.thrust_norm_per_n > 1.0
        return rotor_sat | (np.abs(joint_torque_nm) > self.joint_torque_max_nm).any(axis=-1)


# --- what goes to the devices ------------------------------------------------------------------------

def _scalar_or_array(x: np.ndarray) -> float | np.ndarray:
    return float(x) if np.ndim(x) == 0 else x


def to_attitude_setpoint(out: ControlOutput, control: ControlConfig, hover_thrust_norm=None) -> AttitudeSetpoint:
    """Attitude mode: q_d from (φd, θd, ψd), thrust 0..1 through the hover-thrust calibration
    ``thrust_norm = h · u1 / (m̂ g)``, h the configured ``hover_thrust_norm`` or, given, the
    in-flight estimate (companion/core/control/hover_thrust.py)."""
    hover = control.hover_thrust_norm if hover_thrust_norm is None else hover_thrust_norm
    per_n = hover / (control.nominal_mass_kg * GRAVITY_M_S2)
    thrust = np.clip(np.asarray(out.thrust_n) * per_n, 0.0, 1.0)
    return AttitudeSetpoint(euler_zyx_to_quat(out.rpy_des_rad), _scalar_or_array(thrust), out.t_s)


def to_actuator_setpoint(out: ControlOutput, rotors: RotorConfig, control: ControlConfig,
                         hover_thrust_norm=None) -> ActuatorSetpoint:
    """Torque mode: normalised controls (module docstring) of what the mixer can deliver, so
    that a saturated demand arrives at the autopilot already desaturated with roll/pitch first.
    An in-flight hover-thrust estimate, given, scales the collective by its ratio to the
    configured ``hover_thrust_norm``."""
    geo = rotor_geometry(rotors)
    thrust_n, torque = geo.wrench(mix_x(out.thrust_n, out.torque_body_flu_nm, rotors))
    torque_norm = np.clip(torque / geo.torque_full_scale_nm, -1.0, 1.0)
    calibration = 1.0 if hover_thrust_norm is None else np.asarray(hover_thrust_norm) / control.hover_thrust_norm
    thrust_norm = np.clip(thrust_n / geo.thrust_full_scale_n * calibration, 0.0, 1.0)
    return ActuatorSetpoint(torque_norm, _scalar_or_array(thrust_norm), out.t_s)


def to_joint_command(out: ControlOutput, chi_d: np.ndarray, joints: JointsConfig) -> JointCommand:
    """XM430 goals. Current mode: Goal Current = τ / Kt (DER: stall torque ÷ stall current),
    clipped to ±current limit. Position mode: the reference joint angles, clipped to the joint
    limits (the servo's own position loop then holds them)."""
    if joints.mode == "current":
        current = np.clip(np.asarray(out.joint_torque_nm) / joints.torque_constant_nm_per_a,
                          -joints.current_limit_a, joints.current_limit_a)
        return JointCommand(JointMode.CURRENT, goal_current_a=current)
    lo = np.array([joints.alpha1_limits_rad[0], joints.alpha2_limits_rad[0]])
    hi = np.array([joints.alpha1_limits_rad[1], joints.alpha2_limits_rad[1]])
    return JointCommand(JointMode.POSITION, goal_alpha_rad=np.clip(np.asarray(chi_d)[..., Chi.ALPHA], lo, hi))
