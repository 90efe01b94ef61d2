"""The paper's adaptive law: eqs. (7)–(10) as printed, exact K̂ integration over the actual
intervals, batch use, both output modes, the departures and the anti-windup rule."""


import numpy as np
import pytest

from companion import frames
from companion.config import load_vehicle, with_changes
from companion.core.control import make_controller
from companion.core.control.adaptive import ATTITUDE_MODE_DOFS, AttitudeReferenceFilter, gain_scale
from companion.core.control.allocation import rotor_geometry
from companion.core.control.pid import MC_RATE_I, MC_RATE_INT_LIM
from companion.frames import body_z_axis_from_euler, euler_torque_to_body_torque
from companion.errors import InputRejected
from companion.model import ModelParams, UamModel
from companion.types import Chi

_SHIPPED = load_vehicle()
# These tests pin the law as printed (N and N·m, departure 3 off) with the law's joint torques sent
# as Goal Current; the shipped defaults (gains per unit inertia, servo position mode) are tested
# where they are named.
CFG = with_changes(_SHIPPED, joints=with_changes(_SHIPPED.joints, mode="current"),
                  control=with_changes(_SHIPPED.control, adaptive=with_changes(_SHIPPED.control.adaptive, gain_units="physical")))
G = frames.GRAVITY_M_S2
WEIGHT_N = CFG.control.nominal_mass_kg * G
PHI = np.array(CFG.control.adaptive.phi)
LAM = np.array(CFG.control.adaptive.lam)
CHI = np.array([0.3, -0.2, 0.8, 0.05, -0.03, 0.2, 0.1, 1.8])
DCHI = np.array([0.1, 0.2, -0.1, 0.02, -0.01, 0.05, 0.3, -0.2])
CHI_D = np.array([0.0, 0.0, 1.0, 0.0, 0.0, 0.1, 0.0, 1.9])
DCHI_D = np.array([0.05, 0.0, 0.1, 0.0, 0.0, 0.0, 0.0, 0.0])
Z8 = np.zeros(8)


def cfg_with(output_mode="attitude", control=None, **adaptive):
    ctl = CFG.control
    return with_changes(CFG, control=with_changes(ctl, output_mode=output_mode, **(control or {}),
                                                  adaptive=with_changes(ctl.adaptive, **adaptive)))


def paper_law(e, de, k_hat):
    """Eqs. (7)–(9) with the smooth s/√(‖s‖²+δ), over the DOFs given."""
    dofs = slice(None) if len(e) == 8 else ATTITUDE_MODE_DOFS
    phi, lam = PHI[dofs], LAM[dofs]
    s = de + phi * e
    xi = np.sqrt(e @ e + de @ de)
    rho = k_hat[0] + k_hat[1] * xi + k_hat[2] * xi ** 2
    return -lam * s - rho * s / np.sqrt(s @ s + CFG.control.adaptive.delta)


def test_attitude_mode_is_the_printed_law_on_position_yaw_and_arm():
    ctl = make_controller("adaptive", cfg_with("attitude"))
    out = ctl.update(0.0, CHI, DCHI, CHI_D, DCHI_D, Z8)
    dofs = ATTITUDE_MODE_DOFS
    e, de = (CHI - CHI_D)[dofs], (DCHI - DCHI_D)[dofs]
    np.testing.assert_allclose(out.tau[dofs], paper_law(e, de, np.full(3, 0.1)), rtol=1e-12)
    np.testing.assert_array_equal(out.tau[Chi.ROLL_PITCH], 0.0)
    np.testing.assert_array_equal(out.torque_body_flu_nm, 0.0)
    force = out.tau[Chi.POS] + [0, 0, WEIGHT_N]  # departure 1
    np.testing.assert_allclose(out.force_world_n, force, rtol=1e-12)
    assert out.thrust_n == pytest.approx(force @ body_z_axis_from_euler(CHI[Chi.RPY]))
    assert out.rpy_des_rad[2] == CHI_D[Chi.YAW]
    axis = frames.euler_zyx_to_rotmat(out.rpy_des_rad)[:, 2]
    np.testing.assert_allclose(np.cross(axis, force), 0.0, atol=1e-12)  # departure 2: thrust along F
    assert out.diagnostics["s_norm"] == pytest.approx(np.linalg.norm(de + PHI[dofs] * e))


def test_torque_mode_runs_all_eight_dofs_and_maps_torques_to_the_body():
    ctl = make_controller("adaptive", cfg_with("torque"))
    out = ctl.update(0.0, CHI, DCHI, CHI_D, DCHI_D, Z8)
    # first step: the roll/pitch reference starts at the measured attitude (bumpless)
    ref = CHI_D.copy()
    ref[Chi.ROLL_PITCH] = CHI[Chi.ROLL_PITCH]
    e, de = CHI - ref, DCHI - DCHI_D
    np.testing.assert_allclose(out.tau, paper_law(e, de, np.full(3, 0.1)), rtol=1e-12)
    np.testing.assert_allclose(out.torque_body_flu_nm, euler_torque_to_body_torque(CHI[Chi.RPY], out.tau[Chi.RPY]), rtol=1e-12)
    np.testing.assert_array_equal(out.joint_torque_nm, out.tau[Chi.ALPHA])
    assert out.diagnostics["xi_norm"] == pytest.approx(np.sqrt(e @ e + de @ de))


def test_k_hat_is_integrated_exactly_over_the_actual_intervals():
    cfg = cfg_with("attitude")
    regular, irregular = make_controller("adaptive", cfg), make_controller("adaptive", cfg)
    t0 = 3.0
    times_regular = t0 + np.arange(0, 201) * 0.005
    rng = np.random.default_rng(3)
    times_irregular = np.concatenate([[t0], t0 + np.cumsum(rng.uniform(0.001, 0.012, 400))])
    times_irregular = np.append(times_irregular[times_irregular < t0 + 1.0], t0 + 1.0)
    for ctl, times in ((regular, times_regular), (irregular, times_irregular)):
        for t in times:
            out = ctl.update(t, CHI, DCHI, CHI_D, DCHI_D, Z8)
    dofs = ATTITUDE_MODE_DOFS
    e, de = (CHI - CHI_D)[dofs], (DCHI - DCHI_D)[dofs]
    s_norm, xi = np.linalg.norm(de + PHI[dofs] * e), np.sqrt(e @ e + de @ de)
    nu = np.array(cfg.control.adaptive.nu)
    steady = s_norm * xi ** np.arange(3) / nu  # held error: dK̂/dt = ‖s‖‖ξ‖^i − ν K̂
    exact = steady + (0.1 - steady) * np.exp(-nu * 1.0)
    np.testing.assert_allclose(regular.k_hat, exact, rtol=1e-12)
    np.testing.assert_allclose(irregular.k_hat, exact, rtol=1e-12)
    assert out.diagnostics["k_hat1"] == irregular.k_hat[1]


def test_first_step_integrates_nothing_and_reset_restarts():
    ctl = make_controller("adaptive", cfg_with("attitude"))
    ctl.update(100.0, CHI, DCHI, CHI_D, DCHI_D, Z8)
    np.testing.assert_array_equal(ctl.k_hat, [0.1, 0.1, 0.1])
    ctl.update(100.5, CHI, DCHI, CHI_D, DCHI_D, Z8)
    assert np.all(ctl.k_hat != 0.1)
    ctl.reset()
    np.testing.assert_array_equal(ctl.k_hat, [0.1, 0.1, 0.1])
    ctl.update(0.0, CHI, DCHI, CHI_D, DCHI_D, Z8)  # time may restart after reset
    with pytest.raises(InputRejected, match="t_s"):
        ctl.update(-0.01, CHI, DCHI, CHI_D, DCHI_D, Z8)


@pytest.mark.parametrize("mode", ["attitude", "torque"])
def test_a_batch_steps_like_independent_controllers(mode):
    cfg = cfg_with(mode)
    rng = np.random.default_rng(5)
    chi = CHI + rng.normal(0, 0.2, (4, 8))
    dchi = DCHI + rng.normal(0, 0.2, (4, 8))
    batch = make_controller("adaptive", cfg, batch_shape=(4,))
    singles = [make_controller("adaptive", cfg) for _ in range(4)]
    for k in range(20):
        t = 0.005 * k
        out = batch.update(t, chi + 0.01 * k, dchi, CHI_D, DCHI_D, Z8)
        for i, single in enumerate(singles):
            ref = single.update(t, chi[i] + 0.01 * k, dchi[i], CHI_D, DCHI_D, Z8)
            np.testing.assert_allclose(out.tau[i], ref.tau, rtol=1e-12, atol=1e-14)
            np.testing.assert_allclose(out.rpy_des_rad[i], ref.rpy_des_rad, rtol=1e-12, atol=1e-14)
            np.testing.assert_allclose(out.diagnostics["rho"][i], ref.diagnostics["rho"], rtol=1e-12)


def _settle(ctl, chi, chi_d, seconds, dt=0.005):
    for k in range(int(round(seconds / dt)) + 1):
        out = ctl.update(k * dt, chi, Z8, chi_d, Z8, Z8)
    return out


def test_departure_1_without_the_weight_feedforward_the_law_cannot_lift():
    on_ground = np.array([0, 0, 0.0, 0, 0, 0, 0, 1.92])
    one_metre_up = on_ground + [0, 0, 1.0, 0, 0, 0, 0, 0]
    printed = _settle(make_controller("adaptive", cfg_with("attitude", weight_feedforward=False)),
                      on_ground, one_metre_up, 20.0)
    # K̂ has settled (ν ≥ 2 /s over 20 s): K̂0 ≈ ‖s‖/ν0 = 0.6, lift ≈ Λz·1.2 + ρ ≈ 5.2 N
    assert printed.diagnostics["k_hat0"] == pytest.approx(0.6, rel=1e-3)
    assert printed.force_world_n[2] < 0.2 * WEIGHT_N
    fed = _settle(make_controller("adaptive", cfg_with("attitude")), on_ground, one_metre_up, 20.0)
    assert fed.force_world_n[2] == pytest.approx(printed.force_world_n[2] + WEIGHT_N)
    hover = _settle(make_controller("adaptive", cfg_with("attitude")), one_metre_up, one_metre_up, 1.0)
    np.testing.assert_allclose(hover.force_world_n, [0, 0, WEIGHT_N], atol=1e-12)


def test_departure_2_without_the_mapping_a_horizontal_force_is_lost():
    chi = np.array([-0.5, 0.3, 1.0, 0, 0, 0.4, 0, 1.92])  # 0.5 m behind, 0.3 m beside the reference
    chi_d = np.array([0, 0, 1.0, 0, 0, 0.4, 0, 1.92])
    mapped = _settle(make_controller("adaptive", cfg_with("torque")), chi, chi_d, 0.5)
    axis = frames.euler_zyx_to_rotmat(mapped.rpy_des_rad)[:, 2]
    force = mapped.force_world_n
    assert np.hypot(force[0], force[1]) > 0.5
    # the attitude DOFs track the filtered (φd, θd): parallel to F up to the filter's lag
    assert np.linalg.norm(np.cross(axis, force)) / np.linalg.norm(force) < 1e-3
    unmapped = _settle(make_controller("adaptive", cfg_with("torque", attitude_from_force=False)), chi, chi_d, 0.5)
    np.testing.assert_array_equal(unmapped.rpy_des_rad[:2], 0.0)  # the mission's level attitude
    level_axis = frames.euler_zyx_to_rotmat(unmapped.rpy_des_rad)[:, 2]
    realisable = unmapped.thrust_n * level_axis
    np.testing.assert_array_equal(realisable[:2], 0.0)  # what the rotors can push sideways: nothing
    assert np.hypot(*unmapped.force_world_n[:2]) > 0.5


def test_attitude_reference_filter_is_exact_for_a_held_step_and_zero_cutoff_passes_through():
    wn = 2 * np.pi * 25.0
    filt = AttitudeReferenceFilter(25.0)
    filt.start(np.zeros(2))
    step = np.array([0.2, -0.1])
    filt.input = step
    rng = np.random.default_rng(2)
    t = 0.0
    for dt in rng.uniform(0.0005, 0.01, 30):  # any step pattern lands on the continuous solution
        filt.advance(dt)
        t += dt
        decay = np.exp(-wn * t)
        np.testing.assert_allclose(filt.value, step * (1 - (1 + wn * t) * decay), rtol=1e-9, atol=1e-15)
        np.testing.assert_allclose(filt.rate, step * wn ** 2 * t * decay, rtol=1e-9, atol=1e-15)
    assert t > 0.1 and np.all(np.abs(filt.value - step) < 1e-6)
    raw = AttitudeReferenceFilter(0.0)
    raw.start(np.zeros(2))
    raw.input = step
    raw.advance(0.005)
    np.testing.assert_array_equal(raw.value, step)
    np.testing.assert_array_equal(raw.rate, 0.0)


def _hold_error(ctl, chi, chi_d, steps):
    for k in range(steps):
        out = ctl.update(0.005 * k, chi, Z8, chi_d, Z8, Z8)
        yield out


def test_anti_windup_no_growth_while_saturated():
    below = np.array([0, 0, 0.0, 0, 0, 0, 0, 1.92])
    goal = below + [0, 0, 1.5, 0, 0, 0, 0, 0]  # asks for ≈ 35–38 N
    # hover at 0.9 of full thrust leaves 31.5 N: every step saturates, and K̂ only leaks
    tight = make_controller("adaptive", cfg_with("attitude", control={"hover_thrust_norm": 0.9}))
    k_prev = tight.k_hat.copy()
    for out in _hold_error(tight, below, goal, 100):
        assert out.diagnostics["saturated"]
        assert np.all(tight.k_hat <= k_prev)
        k_prev = tight.k_hat.copy()
    # the same error with thrust to spare: the adaptation grows as eq. (10) says
    roomy = make_controller("adaptive", cfg_with("attitude"))
    for out in _hold_error(roomy, below, goal, 100):
        assert not out.diagnostics["saturated"]
    assert roomy.k_hat.min() > 0.4
    # and K̂ never passes k_hat_max
    capped = make_controller("adaptive", cfg_with("attitude", control={"hover_thrust_norm": 0.05}, k_hat_max=1.0))
    for out in _hold_error(capped, below, goal + [0, 0, 1.5, 0, 0, 0, 0, 0], 100):
        assert not out.diagnostics["saturated"]
    np.testing.assert_array_equal(capped.k_hat, 1.0)


def per_axis(output_mode="torque", **fields):
    """CFG with the gains per unit of inertia (departure 3) and the given AdaptiveGains fields."""
    gains = with_changes(CFG.control.adaptive, gain_units="inertia", **fields)
    return with_changes(CFG, control=with_changes(CFG.control, output_mode=output_mode, adaptive=gains))


NOMINAL = UamModel(ModelParams.from_vehicle(CFG, with_payload=False))
M_HAT = np.diagonal(NOMINAL.mass_matrix(np.array([0, 0, 1.0, 0, 0, 0, 0, np.pi / 2])))
PRINTED_ROWS = {"moment_feedforward": False, "attitude_integrator": False}  # departures 5, 6 off


def test_departure_3_gains_per_unit_inertia_on_position_and_joints_as_printed_on_attitude():
    """τ = D·(printed law), D = diag M̂ at hover with the arm at (0°, 90°) on x, y, z, α1, α2 and 1
    on φ, θ, ψ; ``attitude_gain_units = "inertia"`` is the previous rule, D = diag M̂ throughout."""
    d = gain_scale(per_axis().control.adaptive, NOMINAL)
    np.testing.assert_allclose(d[Chi.POS], CFG.control.nominal_mass_kg, rtol=1e-9)
    np.testing.assert_array_equal(d[Chi.RPY], 1.0)
    np.testing.assert_allclose(d[Chi.ALPHA], M_HAT[Chi.ALPHA], rtol=1e-12)
    np.testing.assert_allclose(gain_scale(per_axis(attitude_gain_units="inertia").control.adaptive, NOMINAL), M_HAT, rtol=1e-12)
    np.testing.assert_array_equal(gain_scale(cfg_with("torque").control.adaptive, NOMINAL), np.ones(8))  # "physical": the printed law
    for cfg in (per_axis(**PRINTED_ROWS), per_axis(attitude_gain_units="inertia", **PRINTED_ROWS)):
        printed = make_controller("adaptive", cfg_with("torque")).update(0.0, CHI, DCHI, CHI_D, DCHI_D, Z8)
        scaled = make_controller("adaptive", cfg).update(0.0, CHI, DCHI, CHI_D, DCHI_D, Z8)
        np.testing.assert_allclose(scaled.tau, gain_scale(cfg.control.adaptive, NOMINAL) * printed.tau, rtol=1e-12)


def test_departure_3_why_per_unit_of_inertia_the_attitude_rows_cannot_hold_the_folded_arm():
    """The pitch torque per radian of a small held pitch error (no rates): Φθ (Λθ + K̂0/√δ) D. Per
    unit of inertia it is ≈ 0.14 N·m/rad, so the folded arm's 0.33 N·m would need ≈ 2.4 rad of
    error; as printed ≈ 2.0 N·m/rad, 0.17 rad. And the printed reading is the one that puts the
    attitude loop (Λθ/J ≈ 21 s⁻¹) above 5× the position loop and below the rotors' 1/τ = 25 s⁻¹."""
    folded = np.array([0, 0, 1.0, 0, 0, 0, 0, np.radians(110.0)])
    arm_moment_nm = NOMINAL.gravity(folded)[Chi.PITCH]
    assert arm_moment_nm == pytest.approx(0.33, abs=0.01)
    pitched = folded + [0, 0, 0, 0, 0.01, 0, 0, 0]

    def stiffness(cfg):
        ctl = make_controller("adaptive", cfg)
        ctl.update(0.0, folded, Z8, folded, Z8, Z8)  # the first step starts the roll/pitch reference here
        return -ctl.update(0.005, pitched, Z8, folded, Z8, Z8).tau[Chi.PITCH] / 0.01

    per_inertia, printed = stiffness(per_axis(attitude_gain_units="inertia", **PRINTED_ROWS)), stiffness(per_axis(**PRINTED_ROWS))
    slope = PHI[Chi.PITCH] * (LAM[Chi.PITCH] + 0.1 / np.sqrt(CFG.control.adaptive.delta))  # K̂0(0) = 0.1
    assert per_inertia == pytest.approx(slope * M_HAT[Chi.PITCH], rel=0.02) and arm_moment_nm / per_inertia > 2.0
    assert printed == pytest.approx(slope, rel=0.02) and arm_moment_nm / printed < 0.2
    assert 5 * LAM[Chi.X] < LAM[Chi.PITCH] / M_HAT[Chi.PITCH] < 1.0 / CFG.rotors.time_constant_s


def test_departure_5_feeds_the_nominal_gravity_moment_forward_on_the_attitude_rows_in_torque_mode():
    no_load = make_controller("adaptive", per_axis(**PRINTED_ROWS)).update(0.0, CHI, DCHI, CHI_D, DCHI_D, Z8)
    fed = make_controller("adaptive", per_axis(attitude_integrator=False)).update(0.0, CHI, DCHI, CHI_D, DCHI_D, Z8)
    expected = no_load.tau.copy()
    expected[Chi.RPY] += NOMINAL.gravity(CHI)[Chi.RPY]  # the vehicle as built: no payload
    np.testing.assert_allclose(fed.tau, expected, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(fed.torque_body_flu_nm, euler_torque_to_body_torque(CHI[Chi.RPY], fed.tau[Chi.RPY]), rtol=1e-12)
    # attitude mode: the autopilot closes those rows, nothing is added
    in_attitude = make_controller("adaptive", per_axis("attitude")).update(0.0, CHI, DCHI, CHI_D, DCHI_D, Z8)
    np.testing.assert_array_equal(in_attitude.tau[Chi.ROLL_PITCH], 0.0)


def test_departure_6_integrates_the_attitude_sliding_error_with_the_autopilots_rate_integrator():
    """−K_I ∫ s dt on φ, θ, ψ, K_I = PX4's MC_*RATE_I through the torque normalisation, the previous
    step's s held over each interval; clamped at PX4's MC_*_INT_LIM; held while saturated."""
    cfg = per_axis(moment_feedforward=False)
    k_i = MC_RATE_I * rotor_geometry(CFG.rotors).torque_full_scale_nm
    np.testing.assert_allclose(k_i, [2.6, 2.6, 0.12], rtol=0.01)
    ctl, printed = make_controller("adaptive", cfg), make_controller("adaptive", per_axis(**PRINTED_ROWS))
    level = CHI.copy()
    level[Chi.ROLL_PITCH] = 0.0
    chi_d = level.copy()
    chi_d[Chi.YAW] = level[Chi.YAW] - 0.05  # a held yaw error: ψ is not re-referenced by the mapping
    times = np.cumsum(np.r_[0.0, np.random.default_rng(4).uniform(0.002, 0.008, 60)])
    for t in times:
        out, ref = ctl.update(t, level, Z8, chi_d, Z8, Z8), printed.update(t, level, Z8, chi_d, Z8, Z8)
        assert not out.diagnostics["saturated"]
    s_yaw = PHI[Chi.YAW] * 0.05
    integral = out.diagnostics["attitude_integral_nm"]
    assert integral[2] == pytest.approx(-k_i[2] * s_yaw * times[-1], rel=1e-9)
    np.testing.assert_allclose(out.tau[Chi.YAW] - ref.tau[Chi.YAW], integral[2], rtol=1e-12)
    # the clamp, and a reset clears the integral
    for t in times[-1] + 0.03 * np.arange(1, 3000):  # 90 s: K_I s t passes the clamp
        out = ctl.update(t, level, Z8, chi_d, Z8, Z8)
    limit = MC_RATE_INT_LIM * rotor_geometry(CFG.rotors).torque_full_scale_nm
    assert out.diagnostics["attitude_integral_nm"][2] == pytest.approx(-limit[2])
    ctl.reset()
    np.testing.assert_array_equal(ctl.update(0.0, level, Z8, chi_d, Z8, Z8).diagnostics["attitude_integral_nm"], 0.0)
    # saturated (the rotors cannot give what is asked): the integral holds
    tight = make_controller("adaptive", with_changes(cfg, rotors=with_changes(CFG.rotors, thrust_max_n=7.0)))
    for k in range(20):
        out = tight.update(0.005 * k, level, Z8, chi_d, Z8, Z8)
        assert out.diagnostics["saturated"]
    np.testing.assert_array_equal(out.diagnostics["attitude_integral_nm"], 0.0)


def test_departures_5_and_6_are_off_for_the_printed_law_and_in_attitude_mode():
    for cfg in (cfg_with("torque"), per_axis("attitude")):
        out = make_controller("adaptive", cfg).update(0.0, CHI, DCHI, CHI_D, DCHI_D, Z8)
        assert "attitude_integral_nm" not in out.diagnostics


def test_a_batch_in_torque_mode_with_every_departure_steps_like_independent_controllers():
    cfg = per_axis()
    rng = np.random.default_rng(6)
    chi = CHI + rng.normal(0, 0.1, (3, 8))
    batch = make_controller("adaptive", cfg, batch_shape=(3,))
    singles = [make_controller("adaptive", cfg) for _ in range(3)]
    for k in range(10):
        out = batch.update(0.005 * k, chi + 0.01 * k, DCHI, CHI_D, DCHI_D, Z8)
        for i, single in enumerate(singles):
            ref = single.update(0.005 * k, chi[i] + 0.01 * k, DCHI, CHI_D, DCHI_D, Z8)
            np.testing.assert_allclose(out.tau[i], ref.tau, rtol=1e-12, atol=1e-14)
            np.testing.assert_allclose(out.diagnostics["attitude_integral_nm"][i], ref.diagnostics["attitude_integral_nm"],
                                       rtol=1e-12, atol=1e-15)
