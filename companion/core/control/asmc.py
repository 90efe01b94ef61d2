"""The paper's baseline: an adaptive sliding-mode controller, a reconstruction of
[liang2022adaptive] (reference/dynamics-and-control.md §5).

The paper compares against the ASMC of [liang2022adaptive] "with the same sliding variable s",
whose gains "follow that paper, adapted to this vehicle's inertial parameters", and notes that it
needs accurate inertial-parameter knowledge. That paper's text was not available; what follows
is a reconstruction (RECON), not its verified equations. With q̇r = χ̇d − Φe (so s = χ̇ − q̇r) and
q̈r = χ̈d − Φė:

* **Variant A, "model"** (default, ``AsmcGains.variant = "model"``): Slotine–Li certainty
  equivalence with an adaptive switching gain per axis::

      τ = M̂ q̈r + Ĉ q̇r + ĝ − K s − diag(k̂) sat(s/ε),   dk̂j/dt = γj |sj| − σj k̂j,  k̂j(0) > 0

  UUB by ½sᵀMs + Σ(k̂j − kj*)²/(2γj) while the model error plus disturbance stays below k*.
  ĝ holds the weight, so no separate weight feed-forward is added.
* **Variant B, "inertia"**: only the inertia matrix is used, C and g stay in the lumped
  uncertainty, and ρ̂ adapts exactly as in the paper's law (eqs. 9–10)::

      τ = M̂ q̈r − Λ s − ρ̂ sat(s/ε)

  Without ĝ it needs the weight feed-forward of departure 1 like the paper's law.

M̂, Ĉ, ĝ are ``companion.model.UamModel`` with the NOMINAL parameters
``ModelParams.from_vehicle(cfg, with_payload=False)``: exact for the vehicle as built, blind to a
grasped object, which is the mismatch the paper's comparison exploits. The sliding variable, the
output modes, the under-actuated mapping, the attitude-reference filter and the anti-windup rule
are those of the paper's law (``companion.core.control.adaptive``).

Roll and pitch are not independent references here: (φd, θd) come from the very force this law
computes. Their reference accelerations are zero (adaptive.py: a filtered second derivative is
ωn² times the angles' noise, ≈ 1.5 N·m of torque jitter at the vehicle's inertia, enough to
tumble it), so their q̈r = −Φė; and that term acts on the roll/pitch rows only: let into the
position rows through the arm's inertial coupling M̂_pa it would close a loop force → φd → φ̇d →
force of gain ≈ ‖M̂_pa‖ Φ ωn / (m g) ≈ 0.5. In attitude mode the law does not move roll/pitch at
all (the autopilot does), so there they are taken as measured (q̇r = χ̇ on those two, no
acceleration), and the model terms are the x, y, z, ψ, α1, α2 rows.

Tuning rule (the same rule as for the paper's law in adaptive.py): (1) shared gains are the
paper's — Φ, K = Λ (scaled per DOF by the same D as the paper's law, departure 3 of adaptive.py:
per unit of nominal inertia on x, y, z and the joints, as printed on φ, θ, ψ; the switching term
with it), ε = √δ (sat(s/ε) then has the slope of s/√(s²+δ) at s = 0), k̂(0) = 0.1; (2) gains
only this controller has keep the reconstruction's recommended values (γ = 2, σ = 0.5 per axis,
within the recommended γ 1–5, σ 0.1–1; ASM); (3) nothing is re-tuned after seeing a comparison;
(4) in torque mode the attitude rows get the same departures 5 and 6 as the paper's law: the
autopilot's rate integrator, and (Variant B only, Variant A's ĝ holds it already) the nominal
gravity moment. Measured in torque mode (pick-and-place, seed 0): with the attitude rows per
unit of inertia the ASMC too tips over in take-off (tilt past 45.8° at 2.5 s); as printed but
without the integrator it misses the grasp; with both it completes with the object held.
"""

from __future__ import annotations

import numpy as np

from companion.config import AdaptiveGains, AsmcGains
from companion.model import ModelParams
from companion.types import Chi
from companion.core.control.adaptive import LeakyGain, PaperAdaptation, SlidingLawController
from companion.core.control.allocation import ActuatorLimits


def _matvec(m: np.ndarray, v: np.ndarray) -> np.ndarray:
    return np.einsum("...ij,...j->...i", m, v)


class AsmcController(SlidingLawController):
    """The reconstructed ASMC (module docstring), Variant A or B per ``AsmcGains.variant``; ``gains``
    are the paper's law's, which it shares by the tuning rule, ``asmc`` its own."""

    name = "asmc"

    def __init__(self, nominal: ModelParams, gains: AdaptiveGains, asmc: AsmcGains, limits: ActuatorLimits, *,
                 nominal_mass_kg: float, attitude_ref_filter_hz: float, batch_shape: tuple[int, ...] = ()):
        self.variant = asmc.variant
        self.has_gravity_model = asmc.variant == "model"
        self._inv_epsilon = 1.0 / asmc.epsilon
        self._gamma = np.array(asmc.gamma)
        self._integrator = LeakyGain(np.array(asmc.sigma), gains.k_hat_max)
        self._k_initial = np.array(asmc.k_hat0)
        self.adaptation = PaperAdaptation(gains, batch_shape)
        super().__init__(nominal, gains, limits, nominal_mass_kg=nominal_mass_kg,
                         attitude_ref_filter_hz=attitude_ref_filter_hz, batch_shape=batch_shape)
        self._phi[Chi.POS] *= asmc.phi_scale
        self._lam[Chi.POS] *= asmc.lam_scale

    def _reset_adaptation(self) -> None:
        self.k_hat = np.broadcast_to(self._k_initial, self.batch_shape + (8,)).copy()
        self._forcing = np.zeros(self.batch_shape + (8,))
        self.adaptation.reset()

    def _inertial_term(self, chi, qr_ddot):
        """M̂ q̈r, with the roll/pitch part of q̈r acting on the roll/pitch rows only."""
        mass = self.model.mass_matrix(chi)
        attitude_accel = qr_ddot[..., Chi.ROLL_PITCH].copy()
        qr_ddot[..., Chi.ROLL_PITCH] = 0.0
        inertial = _matvec(mass, qr_ddot)
        if self.torque_mode:
            inertial[..., Chi.ROLL_PITCH] += _matvec(mass[..., Chi.ROLL_PITCH, Chi.ROLL_PITCH], attitude_accel)
        return inertial

    def _law(self, dt_s, e, de, s, chi, dchi, ref, dref, ddref):
        qr_dot = dref - self._phi * e
        qr_ddot = ddref - self._phi * de
        if not self.torque_mode:  # the autopilot owns roll/pitch: take them as they are measured
            qr_dot[..., Chi.ROLL_PITCH] = dchi[..., Chi.ROLL_PITCH]
        sat = np.clip(s * self._inv_epsilon, -1.0, 1.0)
        model_tau = self._inertial_term(chi, qr_ddot)
        if self.variant == "model":
            model_tau = model_tau + _matvec(self.model.coriolis(chi, dchi), qr_dot) + self.model.gravity(chi)
            self.k_hat = self._integrator.step(self.k_hat, self._forcing, dt_s, self._saturated)
            self._forcing = self._gamma * np.abs(s) * self.active
            switching = self.k_hat * sat
            diagnostics = {"k_hat": self.k_hat}
        else:
            active = self.active
            s_norm = np.sqrt(((s * active) ** 2).sum(axis=-1))
            rho, diagnostics = self.adaptation.update(dt_s, self._saturated, e * active, de * active, s_norm)
            switching = rho[..., None] * sat
        diagnostics["model_tau"] = model_tau
        tau = (model_tau - self._scale * (self._lam * s + switching)) * self.active
        return tau, diagnostics
