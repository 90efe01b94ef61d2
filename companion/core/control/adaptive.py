"""The paper's adaptive law (eqs. 7–10) and the scaffolding it shares with the ASMC baseline.

The law, as printed (SRC: the paper, section III-B)::

    e = χ − χd,   s = ė + Φ e,   ξ = [e; ė]
    τ = −Λ s − ρ · s / √(‖s‖² + δ)                (the smooth variant of the paper's remark)
    ρ = K̂0 + K̂1 ‖ξ‖ + K̂2 ‖ξ‖²
    dK̂i/dt = ‖s‖ ‖ξ‖^i − νi K̂i,   K̂i(0) > 0,   i = 0, 1, 2

with the experiments' gains as defaults (``AdaptiveGains``, SRC): Φ = diag(1.0, 1.0, 1.2, 1.1,
1.1, 1.0, 1.2, 1.2), Λ = diag(2.0, 2.0, 3.5, 1.5, 1.5, 1.2, 3.0, 3.0), K̂(0) = 0.1, ν = (2, 5, 5),
δ = 0.1. The norms are taken over every DOF the law runs on, so one scalar ρ, mixing metres and
radians, is shared by all of them.

Stepping. ``update(t_s, ...)`` is pure arithmetic on the given state and the controller's own
memory (K̂, the attitude-reference filter, the last time): no I/O, no clock. K̂ is integrated
over the actual interval since the previous call, with the forcing ‖s‖‖ξ‖^i of that previous call
held (exact exponential for the leakage, so any interval is stable); the first call after
``reset()`` integrates nothing. Every array may carry a leading batch shape.

Departures from the printed law: each explicit, switchable and tested
---------------------------------------------------------------------

1. **Weight feed-forward** (``AdaptiveGains.weight_feedforward``, ASM). The desired world force
   is ``F = τp + m̂ g e3`` with the nominal mass ``ControlConfig.nominal_mass_kg``. Without it
   the law cannot lift the vehicle: on the ground 1 m below the reference s_z = −1.2, and with
   K̂ settled (K̂0 ≈ ‖s‖/ν0 = 0.6) the lift is Λz·1.2 + ρ ≈ 4.2 + 1.0 ≈ 5.2 N — against a weight
   of 28.3 N (DER). ~29 N of lift would need ‖s‖ of order 10, metres of error. In a PX4 setup the
   same role is played by the hover-thrust value. (tests/integration/test_closed_loop.py flies
   both on the plant.)
2. **Under-actuated mapping** (``AdaptiveGains.attitude_from_force``, ASM; reference §4.3). A
   quadrotor can push only along its thrust axis, so the paper's "u1 follows from τp" is made
   concrete: ``u1 = F · R e3`` (the part of F the rotors deliver at the present attitude) and
   φd = asin((Fx sψd − Fy cψd)/‖F‖), θd = atan2(Fx cψd + Fy sψd, Fz), after limiting the tilt of F
   to ``ControlConfig.max_tilt_rad``. The attitude DOFs then track (φd, θd) instead of the
   mission's roll/pitch. Their rates come from a critically damped 2nd-order filter at
   ``ControlConfig.attitude_ref_filter_hz`` (ASM, 20–30 Hz; 0 gives the raw angles and zero
   rates); their accelerations are taken as zero (the filter's would be ωn² times the angles'
   noise — the printed law does not use χ̈d anyway, the ASMC would feed it into its torques). In torque mode the roll/pitch errors of step k use the filter output driven by
   step k−1's (φd, θd): the angles come from the very force this step computes, so a strictly
   causal filter is the only consistent order. The first step starts the filter at the measured
   attitude (bumpless). Without the mapping a horizontal τp is simply not realisable (test).

3. **Gains per unit of inertia on x, y, z and the joints, as printed on φ, θ, ψ**
   (``AdaptiveGains.gain_units = "inertia"``, the default, and ``attitude_gain_units``; ASM, the
   bounds DER). τ = D (−Λ s − ρ s/√(‖s‖² + δ)) with one scale D_j per DOF (:func:`gain_scale`).
   The paper does not state the units of Λ and ρ; read in one unit on every DOF they cannot be
   what flew. Each reading makes DOF j a loop of rate Λ_j D_j / M̂_jj (the diagonal of the nominal
   M̂ at hover, arm at (0°, 90°)), and that rate must lie below the actuator's bandwidth and the
   sampled-data limit 2/dt (400 s⁻¹ at 200 Hz), and, for the inner loop φ, θ of the
   under-actuated cascade (departure 2), well above the position loop it serves (≥ 5×,
   reference §4.3). On this vehicle (DER)::

       DOF        M̂_jj (kg, kg·m²)   per unit of inertia (D = M̂_jj)   as printed (D = 1)
       x, y, z    2.89               Λ = 2, 2, 3.5 s⁻¹                 0.7, 0.7, 1.2 s⁻¹
       φ, θ       0.065, 0.070       1.5 s⁻¹: slower than x, y         23, 21 s⁻¹ (rotors: 1/τ = 25 s⁻¹)
       ψ          0.085              1.2 s⁻¹                           14 s⁻¹
       α1, α2     0.013, 0.0053      3 s⁻¹                             228, 564 s⁻¹: α2 beyond 2/dt

   So the joints are per unit of inertia (as printed, link 2 diverges at 200 Hz; per unit of
   inertia in current mode it sags under its weight, tests/integration/test_closed_loop.py: the
   shipped joints run in the servos' position mode); x, y, z too, where both readings are
   admissible, since the printed Λx = 2 N·s/m on 2.9 kg is a position loop near 0.8 rad/s whose
   lag alone exceeds the paper's 0.07 m RMS in x; and φ, θ, ψ as printed, in N·m·s/rad, the only
   reading that makes the attitude the inner loop — the size of PX4's own pitch-rate gain on this
   airframe (MC_PITCHRATE_P 0.15 × 13 N·m = 1.95 N·m·s/rad). Per unit of inertia the attitude
   rows are a 1.3 rad/s loop of stiffness Φ Λ D ≈ 0.1 N·m/rad against the folded arm's 0.33 N·m:
   in torque mode pick-and-place fails in take-off, with or without the departures 5 and 6
   below (measured: tilt 46.8° at 3.0 s on the nominal plant; on the truth vehicle of seed 0 the
   1 m position-error limit at 3.8 s, the ASMC tilting past 45.8° at 2.5 s). In attitude mode
   only ψ's row changes, and only in ``tau`` (the autopilot closes φ, θ, ψ). The adaptation
   (eq. 10) is untouched; only constant nominal figures enter, the same knowledge as the weight
   feed-forward's m̂. ``attitude_gain_units = "inertia"`` gives the attitude rows D = M̂_jj as
   well, for comparison.

Departure 4 is the hover thrust estimated in flight (companion/core/control/hover_thrust.py).

Departures 5 and 6 act only in torque mode, on the attitude rows the law closes there and the
autopilot closes in attitude mode. Without integral action the law carries a moment on those
rows only through a standing sliding error, s_θ = moment/Λθ, and the thrust axis then sits off
the one the position rows asked for: as printed (departure 3) the folded arm's 0.33 N·m stands
for a 12° pitch error, and the truth vehicle's unmodelled centre-of-mass offset adds its own.

5. **Moment feed-forward** (``AdaptiveGains.moment_feedforward``, ASM): τq += ĝq(χ), the
   nominal gravity moment (companion/model.py, no payload) — departure 1 carried to the
   rotational rows, the same knowledge as m̂ (the vehicle as built). It carries the arm's moment
   as the arm moves (0.33 N·m folded, 0.73 N·m at the pre-grasp pose) with no lag. Measured
   without it (departures 3 and 6 on): the x error reaches −0.16 m during the pre-grasp swing,
   the band triggers late (13.0–13.8 s against 11.6 s) and the grasp is missed on every seed
   tried (8); on two of them the loop then diverges (tumble). The ASMC's Variant A holds ĝ already.
6. **Attitude integrator** (``AdaptiveGains.attitude_integrator``, ASM; gains SRC): τq +=
   −K_I ∫ s dt on φ, θ, ψ, K_I and its clamp PX4's MC_*RATE_I and MC_*_INT_LIM through the
   actuator-control normalisation (2.6, 2.6, 0.12 N·m/rad; ±3.9, ±3.9, ±0.36 N·m): the
   integrator the autopilot's rate loop puts on these rows in attitude mode, nothing re-tuned.
   It takes the moments no nominal model holds: the held object's (≈ 0.56 N·m at the carry
   pose) and the truth vehicle's offsets. Measured without it (departures 3 and 5 on): no grasp,
   the position standing 0.4 m off in x (RMS) and 0.2 m in y; on the nominal plant, grasped but
   then held 0.85 m behind the reference and dropped at x = −0.35 m instead of over the tray.

With all of them, pick-and-place in torque mode completes with the object held and released
over the tray (seeds 0–3; attitude RMS against the law's own roll/pitch reference 0.1°, 1.7–2.1°,
0.1°; tests/integration/test_torque_mode.py). ``gain_units = "physical"`` is the printed law:
D = 1 and departures 5 and 6 off (tests/integration/test_closed_loop.py flies it); in torque
mode it stands off until the position-error failsafe lands it. The ASMC's K s and switching term
are scaled by the same D and get the same departures 5 and 6 (the tuning rule below).

Output modes (``ControlConfig.output_mode``)
--------------------------------------------

* ``"torque"``: all 8 DOFs through the law (norms over the whole s ∈ R⁸ and ξ ∈ R¹⁶); the
  body torques are τ_body = W⁻ᵀ τq (departures 5 and 6 included), the joints take τα.
* ``"attitude"``: the law runs on position, yaw and arm (6 DOFs: the norms are over those);
  the output is (φd, θd, ψd) and u1 for the autopilot's attitude loop. Yaw errors enter s and
  ξ (and so raise ρ for every axis), but the yaw sent is ψd itself, since the autopilot closes
  yaw; the law's yaw term is reported in ``tau`` only.

Anti-windup (the rule, for every adaptive gain in this package)
---------------------------------------------------------------

While the previous step's command saturated — its exact rotor allocation outside [0, f_max]
(torque mode), normalised thrust above 1 (attitude mode), the tilt limit, or a joint beyond its
current limit — the forcing ‖s‖‖ξ‖^i is withheld: dK̂i/dt = −νi K̂i, so the estimates never grow
while the actuators cannot act on them. At all times K̂i ≤ ``AdaptiveGains.k_hat_max``. The
attitude integral of departure 6 holds likewise, as PX4's rate integrator does.

What the printed gains do on this vehicle in physical units (tests/integration/test_closed_loop.py)
----------------------------------------------------------------------------------------------------

The law has no integral action and ρ stays small (K̂i settle near ‖s‖‖ξ‖^i/νi), so a constant
load is carried by a standing error: a 0.2 kg payload leaves z ≈ 0.41 m low (the equilibrium
Λz s + ρ s/√(s²+δ) = Δm g); in torque mode the folded arm's gravity moment (≈ 0.34 N·m) is
carried by a standing pitch error, and the position stands off by tens of centimetres
(attitude mode avoids it: the autopilot's rate integrator takes the moment). Φx = 1, Λx = 2
give an underdamped position loop near 0.8 rad/s (≈ 20 % overshoot on a step). In joint current
mode Λα = 3 N·m·s/rad at 200 Hz exceeds the sampled-data limit 2J/dt of link 2 (J ≈ 0.0053 kg·m²):
run that loop at ≥ 500 Hz or use the servos' position mode.

Tuning rule (the same rule for the ASMC baseline in asmc.py and for every comparison)
-------------------------------------------------------------------------------------

(1) Gains the controllers share are identical and are the paper's experimental values: Φ; Λ
(the ASMC's K), read in the same units per DOF (departure 3's D); the smoothing width δ (the
ASMC's boundary layer ε = √δ, which gives sat(s/ε) the same slope at s = 0 as s/√(s²+δ));
initial adaptive gains 0.1. (2) Gains only one controller
has keep the value of its own source: ν from the paper; the ASMC's per-axis γ, σ from the range
recommended for the reconstruction. (3) Nothing is re-tuned after seeing a comparison. (4) What
carries the attitude rows' moments in torque mode (departures 5, 6) is the same for both: the
nominal gravity (the ASMC's own ĝ, or the feed-forward) and the autopilot's rate integrator.
"""

from __future__ import annotations

import abc

import numpy as np

from companion.config import AdaptiveGains, RotorConfig
from companion.frames import GRAVITY_M_S2, body_z_axis_from_euler, euler_torque_to_body_torque
from companion.model import ModelParams, UamModel
from companion.types import Chi
from companion.core.control.timing import StepTimer
from companion.core.control.allocation import ActuatorLimits, ControlOutput, attitude_from_force, broadcast_copy, limit_tilt, rotor_geometry

_POWERS = np.arange(3.0)  # ‖ξ‖^i, i = 0, 1, 2
TORQUE_DOFS = np.arange(8)
ATTITUDE_MODE_DOFS = np.array([Chi.X, Chi.Y, Chi.Z, Chi.YAW, Chi.ALPHA1, Chi.ALPHA2])  # the autopilot closes φ, θ


# The configuration D is taken at: hover, level, the arm in the swoop posture (mid-range) [ASM].
_SCALE_POSE_ALPHA_RAD = (0.0, np.pi / 2)
BASE_ATTITUDE_DOFS = Chi.RPY  # φ, θ, ψ: the rows the rotors' torques act on


def gain_scale(gains: AdaptiveGains, nominal: UamModel) -> np.ndarray:
    """D of departure 3, per DOF: the diagonal of the nominal M̂ (no payload) at hover with the arm
    at (0°, 90°) on x, y, z and the joints; 1 on φ, θ, ψ unless ``attitude_gain_units`` is
    ``"inertia"``; ones everywhere for ``gain_units = "physical"`` (the printed law)."""
    if gains.gain_units == "physical":
        return np.ones(8)
    chi = np.array([0.0, 0.0, 1.0, 0.0, 0.0, 0.0, *_SCALE_POSE_ALPHA_RAD])
    scale = np.diagonal(nominal.mass_matrix(chi)).copy()
    if gains.attitude_gain_units == "physical":
        scale[BASE_ATTITUDE_DOFS] = 1.0
    return scale


class LeakyGain:
    """Integrates dk/dt = forcing − leak·k exactly over a step with the forcing held; the forcing
    is withheld where ``frozen`` (anti-windup) and k is clipped to at most ``k_max``."""

    def __init__(self, leak: np.ndarray, k_max: float):
        self.leak = np.asarray(leak, dtype=float)
        self._leaks = self.leak > 0.0
        self._leak_safe = np.where(self._leaks, self.leak, 1.0)
        self.k_max = k_max

    def step(self, k: np.ndarray, forcing: np.ndarray, dt_s: float, frozen: np.ndarray) -> np.ndarray:
        if dt_s <= 0.0:
            return k
        gain = np.where(self._leaks, -np.expm1(-self.leak * dt_s) / self._leak_safe, dt_s)
        if frozen.any():
            forcing = forcing * ~frozen[..., None]
        return np.minimum(k * np.exp(-self.leak * dt_s) + forcing * gain, self.k_max)


class AttitudeReferenceFilter:
    """(φd, θd) → their filtered values and rates: ÿ = ωn²(u − y) − 2ωn ẏ, ωn = 2π f, critically
    damped; advanced exactly for an input held over the step. Its second derivative is not
    offered: it is ωn² times the mapped angles' noise (≈ 25 rad/s² per mrad at 25 Hz)."""

    def __init__(self, cutoff_hz: float, batch_shape: tuple[int, ...] = ()):
        self._wn = 2.0 * np.pi * cutoff_hz
        self._shape = tuple(batch_shape) + (2,)
        self.reset()

    def reset(self) -> None:
        self.value = np.zeros(self._shape)
        self.rate = np.zeros(self._shape)
        self.input = np.zeros(self._shape)

    def start(self, value: np.ndarray) -> None:
        self.value = np.array(np.broadcast_to(value, self._shape), dtype=float)
        self.rate = np.zeros(self._shape)
        self.input = self.value.copy()

    def advance(self, dt_s: float) -> None:
        if self._wn == 0.0:
            self.value = self.input.copy()
            return
        wn = self._wn
        offset = self.value - self.input
        b = self.rate + wn * offset
        decay = np.exp(-wn * dt_s)
        self.value = self.input + (offset + b * dt_s) * decay
        self.rate = (self.rate - wn * b * dt_s) * decay


class AttitudeLoad:
    """Departures 5 and 6 on φ, θ, ψ (torque mode): the nominal gravity moment ĝq(χ) of the vehicle
    as built, and the autopilot's rate integrator −K_I ∫ s dt, K_I and its clamp PX4's MC_*RATE_I
    and MC_*_INT_LIM through the actuator-control normalisation (allocation.py). The integral
    advances over the elapsed interval with the previous step's s held, and holds while that step
    saturated (the anti-windup rule)."""

    def __init__(self, nominal: UamModel, rotors: RotorConfig, batch_shape: tuple[int, ...], feedforward: bool,
                 integrator: bool):
        from companion.core.control.pid import MC_RATE_I, MC_RATE_INT_LIM  # pid.py builds on this module: imported when used

        self._model = nominal if feedforward else None
        full_scale_nm = rotor_geometry(rotors).torque_full_scale_nm
        self._gain = MC_RATE_I * full_scale_nm if integrator else np.zeros(3)
        self._limit_nm = MC_RATE_INT_LIM * full_scale_nm
        self._shape = tuple(batch_shape) + (3,)
        self.reset()

    def reset(self) -> None:
        self.integral_nm = np.zeros(self._shape)
        self._forcing = np.zeros(self._shape)

    def torque(self, dt_s: float, chi: np.ndarray, s_attitude: np.ndarray, frozen: np.ndarray) -> np.ndarray:
        """The Euler torques (..., 3) to add to the law's τq this step."""
        forcing = self._forcing * ~frozen[..., None]
        self.integral_nm = np.clip(self.integral_nm - forcing * dt_s, -self._limit_nm, self._limit_nm)
        self._forcing = self._gain * s_attitude
        if self._model is None:
            return self.integral_nm
        return self.integral_nm + self._model.gravity(chi)[..., BASE_ATTITUDE_DOFS]


class SlidingLawController(abc.ABC):
    """What the paper's law and the ASMC share: the sliding variable s = ė + Φe on the chosen
    DOFs, the departures (module docstring), allocation-side saturation and the output.

    A subclass provides ``_law(dt_s, e, de, s, chi, dchi, ref, dref, ddref)`` returning the
    generalised force τ (..., 8) (zero on DOFs the law does not run on) and its diagnostics,
    and ``_reset_adaptation()``; ``has_gravity_model`` says whether τ already holds the weight.

    Built from its parts, not the vehicle file: the ``nominal`` model parameters (the vehicle as
    built, no payload), the paper's ``gains`` (Φ, Λ, δ and the departures, which the ASMC shares),
    the actuator ``limits`` (which also say the output mode), the m̂ of the weight feed-forward and
    the cut-off of the attitude-reference filter (``ControlConfig``).
    """

    name = ""
    has_gravity_model = False

    def __init__(self, nominal: ModelParams, gains: AdaptiveGains, limits: ActuatorLimits, *, nominal_mass_kg: float,
                 attitude_ref_filter_hz: float, batch_shape: tuple[int, ...] = ()):
        self.model = UamModel(nominal)
        self.batch_shape = tuple(batch_shape)
        self.torque_mode = limits.torque_mode
        self.dofs = TORQUE_DOFS if self.torque_mode else ATTITUDE_MODE_DOFS
        self.active = np.zeros(8)  # 1 on the DOFs the law runs on: masks instead of gathers in the loop
        self.active[self.dofs] = 1.0
        self._phi = np.array(gains.phi)
        self._lam = np.array(gains.lam)
        self._scale = gain_scale(gains, self.model)
        beyond_printed = self.torque_mode and gains.gain_units != "physical"
        moment_feedforward = beyond_printed and not self.has_gravity_model and gains.moment_feedforward
        integrator = beyond_printed and gains.attitude_integrator
        self._attitude_load = (AttitudeLoad(self.model, limits.rotors, self.batch_shape, moment_feedforward, integrator)
                               if moment_feedforward or integrator else None)
        self._map_attitude = gains.attitude_from_force
        feedforward = gains.weight_feedforward and not self.has_gravity_model
        self._weight_n = np.array([0.0, 0.0, nominal_mass_kg * GRAVITY_M_S2 if feedforward else 0.0])
        self._limits = limits
        self._ref_filter = AttitudeReferenceFilter(attitude_ref_filter_hz, self.batch_shape)
        self._timer = StepTimer()
        self.reset()

    def reset(self) -> None:
        self._timer.reset()
        self._saturated = np.zeros(self.batch_shape, dtype=bool)
        self._ref_filter.reset()
        if self._attitude_load is not None:
            self._attitude_load.reset()
        self._reset_adaptation()

    @abc.abstractmethod
    def _reset_adaptation(self) -> None: ...

    @abc.abstractmethod
    def _law(self, dt_s, e, de, s, chi, dchi, ref, dref, ddref) -> tuple[np.ndarray, dict]: ...

    def update(self, t_s: float, chi, dchi, chi_d, dchi_d, ddchi_d) -> ControlOutput:
        first = not self._timer.started
        dt = self._timer.elapsed(float(t_s))
        chi = np.asarray(chi, dtype=float)
        dchi = np.asarray(dchi, dtype=float)
        shape = chi.shape
        ref, dref, ddref = broadcast_copy(chi_d, shape), broadcast_copy(dchi_d, shape), broadcast_copy(ddchi_d, shape)
        if self._map_attitude:
            if first:
                self._ref_filter.start(chi[..., Chi.ROLL_PITCH])
            else:
                self._ref_filter.advance(dt)
            ref[..., Chi.ROLL_PITCH] = self._ref_filter.value
            dref[..., Chi.ROLL_PITCH] = self._ref_filter.rate
            ddref[..., Chi.ROLL_PITCH] = 0.0

        e = chi - ref
        e[..., Chi.RPY] = (e[..., Chi.RPY] + np.pi) % (2.0 * np.pi) - np.pi
        de = dchi - dref
        s = de + self._phi * e
        tau, diagnostics = self._law(dt, e, de, s, chi, dchi, ref, dref, ddref)
        if self._attitude_load is not None:
            load = self._attitude_load
            tau[..., BASE_ATTITUDE_DOFS] += load.torque(dt, chi, s[..., BASE_ATTITUDE_DOFS], self._saturated)
            diagnostics["attitude_integral_nm"] = load.integral_nm

        force, tilt_limited = limit_tilt(tau[..., Chi.POS] + self._weight_n, self._limits.max_tilt_rad)
        rpy = chi[..., Chi.RPY]
        thrust = np.maximum((force * body_z_axis_from_euler(rpy)).sum(axis=-1), 0.0)
        if self._map_attitude:
            mapped = attitude_from_force(force, ref[..., Chi.YAW])
            self._ref_filter.input = mapped
        else:
            mapped = ref[..., Chi.ROLL_PITCH]
        if self.torque_mode:
            torque_body = euler_torque_to_body_torque(rpy, tau[..., Chi.RPY])
            roll_pitch = ref[..., Chi.ROLL_PITCH]  # what the attitude DOFs tracked this step
        else:
            torque_body = np.zeros(self.batch_shape + (3,))
            roll_pitch = mapped  # sent now: the autopilot's own loop tracks it
        joint_torque = tau[..., Chi.ALPHA]
        self._saturated = self._limits.saturated(thrust, torque_body, joint_torque) | tilt_limited

        diagnostics["saturated"] = self._saturated
        return ControlOutput(
            force_world_n=force,
            thrust_n=thrust,
            rpy_des_rad=np.concatenate([roll_pitch, ref[..., Chi.YAW:Chi.YAW + 1]], axis=-1),
            rpy_rate_des_rad_s=dref[..., Chi.RPY],
            torque_body_flu_nm=torque_body,
            joint_torque_nm=joint_torque,
            tau=tau,
            diagnostics=diagnostics,
            t_s=float(t_s),
        )


class PaperAdaptation:
    """K̂0, K̂1, K̂2 of eq. (10) and ρ of eq. (9) over the DOFs a law runs on."""

    def __init__(self, gains: AdaptiveGains, batch_shape: tuple[int, ...] = ()):
        self._k_initial = np.array(gains.k_hat0)
        self._integrator = LeakyGain(np.array(gains.nu), gains.k_hat_max)
        self._rate = gains.adaptation_rate
        self._shape = tuple(batch_shape) + (3,)
        self.reset()

    def reset(self) -> None:
        self.k_hat = np.broadcast_to(self._k_initial, self._shape).copy()
        self._forcing = np.zeros(self._shape)

    def update(self, dt_s: float, frozen: np.ndarray, e_a: np.ndarray, de_a: np.ndarray,
               s_norm: np.ndarray) -> tuple[np.ndarray, dict]:
        """Integrate K̂ over the elapsed ``dt_s`` (previous forcing held, withheld if ``frozen``),
        then ρ at the present ‖ξ‖; the present forcing is kept for the next step. ``e_a``, ``de_a``
        hold the errors of the law's DOFs (zero elsewhere)."""
        xi_norm = np.sqrt((e_a * e_a).sum(axis=-1) + (de_a * de_a).sum(axis=-1))
        self.k_hat = self._integrator.step(self.k_hat, self._forcing, dt_s, frozen)
        powers = xi_norm[..., None] ** _POWERS
        rho = (self.k_hat * powers).sum(axis=-1)
        self._forcing = (self._rate * s_norm)[..., None] * powers
        return rho, {"k_hat0": self.k_hat[..., 0], "k_hat1": self.k_hat[..., 1], "k_hat2": self.k_hat[..., 2],
                     "rho": rho, "s_norm": s_norm, "xi_norm": xi_norm}


class AdaptiveController(SlidingLawController):
    """The paper's law (module docstring), in the configured output mode."""

    name = "adaptive"

    def __init__(self, nominal: ModelParams, gains: AdaptiveGains, limits: ActuatorLimits, *, nominal_mass_kg: float,
                 attitude_ref_filter_hz: float, batch_shape: tuple[int, ...] = ()):
        self.adaptation = PaperAdaptation(gains, batch_shape)
        self._delta = gains.delta
        super().__init__(nominal, gains, limits, nominal_mass_kg=nominal_mass_kg,
                         attitude_ref_filter_hz=attitude_ref_filter_hz, batch_shape=batch_shape)

    @property
    def k_hat(self) -> np.ndarray:
        return self.adaptation.k_hat

    def _reset_adaptation(self) -> None:
        self.adaptation.reset()

    def _law(self, dt_s, e, de, s, chi, dchi, ref, dref, ddref):
        active = self.active
        s_a = s * active
        s_sq = (s_a * s_a).sum(axis=-1)
        rho, diagnostics = self.adaptation.update(dt_s, self._saturated, e * active, de * active, np.sqrt(s_sq))
        tau = -self._scale * (self._lam * s_a + (rho / np.sqrt(s_sq + self._delta))[..., None] * s_a)
        return tau, diagnostics
