"""The reconstructed ASMC baseline: its two variants as written in asmc.py, inverse dynamics on
the reference with an exact model, the nominal model that leaves the payload out, per-axis
adaptation, and the shared tuning rule."""


import numpy as np
import pytest

from companion import frames
from companion.config import load_vehicle, with_changes
from companion.core.control import make_controller
from companion.core.control.adaptive import gain_scale
from companion.model import ModelParams, UamModel
from companion.types import Chi

_SHIPPED = load_vehicle()
# These tests pin the law as printed (N and N·m, departure 3 off) with the law's joint torques sent
# as Goal Current; the shipped defaults (gains per unit inertia, servo position mode) are tested
# where they are named.
CFG = with_changes(_SHIPPED, joints=with_changes(_SHIPPED.joints, mode="current"),
                  control=with_changes(_SHIPPED.control, adaptive=with_changes(_SHIPPED.control.adaptive, gain_units="physical")))
G = frames.GRAVITY_M_S2
PHI = np.array(CFG.control.adaptive.phi)
LAM = np.array(CFG.control.adaptive.lam)
EPS = CFG.control.asmc.epsilon
CHI = np.array([0.3, -0.2, 0.8, 0.05, -0.03, 0.2, 0.4, 1.5])
DCHI = np.array([0.1, 0.2, -0.1, 0.02, -0.01, 0.05, 0.3, -0.2])
CHI_D = np.array([0.0, 0.0, 1.0, 0.0, 0.0, 0.1, 0.5, 1.4])
DCHI_D = np.array([0.05, 0.0, 0.1, 0.0, 0.0, 0.02, 0.1, 0.0])
DDCHI_D = np.array([0.2, -0.1, 0.1, 0.0, 0.0, 0.0, 0.3, -0.2])
NOMINAL = UamModel(ModelParams.from_vehicle(CFG, with_payload=False))
WITH_PAYLOAD = UamModel(ModelParams.from_vehicle(CFG, with_payload=True))


def cfg_with(output_mode="torque", **asmc):
    ctl = CFG.control
    return with_changes(CFG, control=with_changes(ctl, output_mode=output_mode, asmc=with_changes(ctl.asmc, **asmc)))


def _inertial(chi, qr_ddot):
    """M̂ q̈r with the roll/pitch part of q̈r on the roll/pitch rows only (asmc.py)."""
    mass = NOMINAL.mass_matrix(chi)
    others = qr_ddot.copy()
    others[Chi.ROLL_PITCH] = 0.0
    out = mass @ others
    out[Chi.ROLL_PITCH] += mass[Chi.ROLL_PITCH, Chi.ROLL_PITCH] @ qr_ddot[Chi.ROLL_PITCH]
    return out


def _first_step_reference():
    """The torque-mode reference of the first step: roll/pitch start at the measured attitude."""
    ref, dref, ddref = CHI_D.copy(), DCHI_D.copy(), DDCHI_D.copy()
    ref[Chi.ROLL_PITCH], dref[Chi.ROLL_PITCH], ddref[Chi.ROLL_PITCH] = CHI[Chi.ROLL_PITCH], 0.0, 0.0
    return ref, dref, ddref


def test_variant_a_is_certainty_equivalence_plus_per_axis_switching():
    out = make_controller("asmc", cfg_with(variant="model")).update(0.0, CHI, DCHI, CHI_D, DCHI_D, DDCHI_D)
    ref, dref, ddref = _first_step_reference()
    e, de = CHI - ref, DCHI - dref
    s = de + PHI * e
    qr_dot, qr_ddot = dref - PHI * e, ddref - PHI * de
    expected = (_inertial(CHI, qr_ddot) + NOMINAL.coriolis(CHI, DCHI) @ qr_dot + NOMINAL.gravity(CHI)
                - LAM * s - 0.1 * np.clip(s / EPS, -1, 1))
    np.testing.assert_allclose(out.tau, expected, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(out.force_world_n, expected[Chi.POS], rtol=1e-12)  # ĝ holds the weight: no feed-forward


def test_variant_b_uses_the_inertia_only_and_the_papers_adaptation():
    out = make_controller("asmc", cfg_with(variant="inertia")).update(0.0, CHI, DCHI, CHI_D, DCHI_D, DDCHI_D)
    ref, dref, ddref = _first_step_reference()
    e, de = CHI - ref, DCHI - dref
    s = de + PHI * e
    xi = np.sqrt(e @ e + de @ de)
    rho = 0.1 * (1 + xi + xi ** 2)
    expected = _inertial(CHI, ddref - PHI * de) - LAM * s - rho * np.clip(s / EPS, -1, 1)
    np.testing.assert_allclose(out.tau, expected, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(out.force_world_n, expected[Chi.POS] + [0, 0, CFG.control.nominal_mass_kg * G], rtol=1e-12)
    assert out.diagnostics["rho"] == pytest.approx(rho)


def test_on_the_reference_variant_a_is_the_exact_inverse_dynamics():
    chi, dchi, ddchi_d = CHI.copy(), DCHI.copy(), DDCHI_D.copy()
    dchi[Chi.ROLL_PITCH] = ddchi_d[Chi.ROLL_PITCH] = 0.0  # the first step's roll/pitch reference: measured, at rest
    out = make_controller("asmc", cfg_with(variant="model")).update(0.0, chi, dchi, chi, dchi, ddchi_d)
    np.testing.assert_allclose(NOMINAL.forward_dynamics(chi, dchi, out.tau), ddchi_d, atol=1e-9)


def test_the_nominal_model_leaves_the_payload_out():
    ctl = make_controller("asmc", cfg_with())
    chi = np.array([0, 0, 1, 0.1, -0.05, 0.3, 0.785, 0.611])  # pre-grasp arm pose, 45°/35°
    np.testing.assert_array_equal(ctl.model.mass_matrix(chi), NOMINAL.mass_matrix(chi))
    payload = CFG.payload.mass_kg
    d_mass = WITH_PAYLOAD.mass_matrix(chi) - ctl.model.mass_matrix(chi)
    np.testing.assert_allclose(d_mass[Chi.POS, Chi.POS], payload * np.eye(3), atol=1e-12)
    d_gravity = WITH_PAYLOAD.gravity(chi) - ctl.model.gravity(chi)
    assert d_gravity[Chi.Z] == pytest.approx(payload * G)
    assert abs(d_gravity[Chi.ALPHA2]) > 0.1  # the payload's weight on the elbow is unknown to the ASMC


def test_per_axis_gains_adapt_only_on_the_axes_the_law_runs_on():
    ctl = make_controller("asmc", cfg_with("attitude", variant="model"))
    for k in range(201):
        ctl.update(0.005 * k, CHI, DCHI, CHI_D, DCHI_D, np.zeros(8))
    gamma, sigma = np.array(CFG.control.asmc.gamma), np.array(CFG.control.asmc.sigma)
    s = (DCHI - DCHI_D) + PHI * (CHI - CHI_D)
    dofs = [Chi.X, Chi.Y, Chi.Z, Chi.YAW, Chi.ALPHA1, Chi.ALPHA2]
    steady = gamma[dofs] * np.abs(s[dofs]) / sigma[dofs]
    np.testing.assert_allclose(ctl.k_hat[dofs], steady + (0.1 - steady) * np.exp(-sigma[dofs] * 1.0), rtol=1e-12)
    np.testing.assert_allclose(ctl.k_hat[Chi.ROLL_PITCH], 0.1 * np.exp(-sigma[Chi.ROLL_PITCH] * 1.0), rtol=1e-12)  # leak only


def test_batch_steps_like_independent_controllers():
    cfg = cfg_with()
    rng = np.random.default_rng(8)
    chi = CHI + rng.normal(0, 0.1, (3, 8))
    batch = make_controller("asmc", cfg, batch_shape=(3,))
    singles = [make_controller("asmc", cfg) for _ in range(3)]
    for k in range(5):
        out = batch.update(0.005 * k, chi, DCHI, CHI_D, DCHI_D, DDCHI_D)
        for i, single in enumerate(singles):
            np.testing.assert_allclose(out.tau[i], single.update(0.005 * k, chi[i], DCHI, CHI_D, DCHI_D, DDCHI_D).tau,
                                       rtol=1e-11, atol=1e-12)


def test_tuning_rule_shared_gains_are_the_papers():
    gains = CFG.control
    assert gains.asmc.epsilon == pytest.approx(np.sqrt(gains.adaptive.delta), abs=1e-3)  # same slope at s = 0
    np.testing.assert_array_equal(gains.asmc.k_hat0, 0.1)
    np.testing.assert_array_equal(gains.adaptive.k_hat0, 0.1)
    # K is the paper's Λ: changing Λ changes the ASMC's linear gain
    doubled = with_changes(CFG, control=with_changes(gains, output_mode="torque",
                                                     adaptive=with_changes(gains.adaptive, lam=tuple(2 * LAM))))
    base = make_controller("asmc", cfg_with()).update(0.0, CHI, DCHI, CHI_D, DCHI_D, DDCHI_D)
    stiff = make_controller("asmc", doubled).update(0.0, CHI, DCHI, CHI_D, DCHI_D, DDCHI_D)
    ref, dref, _ = _first_step_reference()
    s = (DCHI - dref) + PHI * (CHI - ref)
    np.testing.assert_allclose(stiff.tau - base.tau, -LAM * s, rtol=1e-9, atol=1e-12)


def per_axis(variant="model", **fields):
    """Torque mode, the gains per unit of inertia (departure 3 of adaptive.py) and the given AdaptiveGains fields."""
    gains = with_changes(CFG.control.adaptive, gain_units="inertia", **fields)
    ctl = with_changes(CFG.control, output_mode="torque", adaptive=gains, asmc=with_changes(CFG.control.asmc, variant=variant))
    return with_changes(CFG, control=ctl)


def test_the_gain_rule_per_axis_scales_the_asmcs_k_as_the_papers_lambda():
    """Departure 3 of adaptive.py, the same D for both laws: Λ doubled changes τ by −D Λ s."""
    cfg = per_axis()
    base = make_controller("asmc", cfg).update(0.0, CHI, DCHI, CHI_D, DCHI_D, DDCHI_D)
    stiff = make_controller("asmc", per_axis(lam=tuple(2 * LAM))).update(0.0, CHI, DCHI, CHI_D, DCHI_D, DDCHI_D)
    ref, dref, _ = _first_step_reference()
    s = (DCHI - dref) + PHI * (CHI - ref)
    d = gain_scale(cfg.control.adaptive, NOMINAL)
    np.testing.assert_array_equal(d[Chi.RPY], 1.0)  # the attitude rows as printed
    np.testing.assert_allclose(stiff.tau - base.tau, -d * LAM * s, rtol=1e-9, atol=1e-12)


def test_in_torque_mode_the_attitude_rows_get_the_same_load_departures_as_the_papers_law():
    """Departure 6 (the rate integrator) for both variants; departure 5 (the nominal gravity moment)
    for Variant B only: Variant A's ĝ holds it already."""
    for variant in ("model", "inertia"):
        plain = make_controller("asmc", per_axis(variant, moment_feedforward=False, attitude_integrator=False))
        loaded = make_controller("asmc", per_axis(variant))
        first = loaded.update(0.0, CHI, DCHI, CHI_D, DCHI_D, DDCHI_D).tau - plain.update(0.0, CHI, DCHI, CHI_D, DCHI_D, DDCHI_D).tau
        fed = NOMINAL.gravity(CHI)[Chi.RPY] if variant == "inertia" else np.zeros(3)
        np.testing.assert_allclose(first[Chi.RPY], fed, atol=1e-12)
        np.testing.assert_array_equal(first[[Chi.X, Chi.Y, Chi.Z, Chi.ALPHA1, Chi.ALPHA2]], 0.0)
        later = loaded.update(0.005, CHI, DCHI, CHI_D, DCHI_D, DDCHI_D)
        assert np.all(later.diagnostics["attitude_integral_nm"] != 0.0)
