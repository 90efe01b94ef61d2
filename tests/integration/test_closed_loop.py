"""Closed loops on the simulated UAM through the flight core: the simulated world (the plant at
1 kHz, its sensors, the PX4 stand-in at 250 Hz on its own estimate) stepped by ``SimWorld.step_to``,
and ``FlightCore.step`` at 200 Hz on what the sensors deliver (its estimator, failsafe, control law
and allocation), with a scripted reference in place of a mission.

Unless a test says otherwise: attitude mode, the arm's servos in position mode (see
``test_current_mode_needs_a_faster_loop_than_200_hz`` for why), no wind, the nominal vehicle as the
simulator's truth, and the hover-thrust calibration that matches the simulated rotors
(m g / 4 f_max). Flights start with the autopilot's own HOLD while the companion's estimator takes
up the mocap stream; those that start in the air then have one second of the same law holding the
start pose before it is reset and the flight begins, so that the plant's start-up transient (the
arm settling onto its servos, the autopilot's rate integrator taking up the arm's moment) is not
charged to the flight. (PX4's HOLD on its own estimate leaves the vehicle swinging by several
centimetres for seconds after that transient, which would be.)
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest

from companion.config import load_vehicle, with_changes
from companion.core.control import make_controller
from companion.core.flight_core import CoreInputs, FlightCore
from companion.runtime.session import ESTIMATOR_SETTLE_S
from companion.frames import GRAVITY_M_S2
from companion.model import ModelParams, UamModel
from companion.types import N_DOF, Chi, FlightMode, Reference
from sim.gripper import SceneObject
from sim.plant import Plant, Scene
from sim.world import SimWorld

_SHIPPED = load_vehicle()
# These tests pin the law as printed (N and N·m, departure 3 off) with the law's joint torques sent
# as Goal Current, on the configured hover thrust (departure 4 off: a take-over in the air has no
# record of the thrust the autopilot was giving); the shipped defaults (gains per unit inertia,
# servo position mode) are tested where they are named.
BASE = with_changes(_SHIPPED, joints=with_changes(_SHIPPED.joints, mode="current"),
                    control=with_changes(_SHIPPED.control, hover_thrust_estimator=False,
                                         adaptive=with_changes(_SHIPPED.control.adaptive, gain_units="physical")))
G = GRAVITY_M_S2
TAKEOFF_ALPHA = (0.0, np.radians(110.0))  # SRC: scenario 1
ARM_DOWN = (0.0, 0.0)
ATTITUDE_DOFS = [Chi.X, Chi.Y, Chi.Z, Chi.YAW, Chi.ALPHA1, Chi.ALPHA2]
# PX4's HOLD, on an estimate that aligned its tilt from one IMU sample in the air (≈ 5° off through
# the IMU's turn-on bias), swings the vehicle by up to 9 cm and is within 5 mm after 7.5 s
# (measured): tests that need the take-over to begin at the reference wait that long
RECENTRED_S = 8.0


def vehicle(output_mode="attitude", joints="position", wind=False, adaptive=None, **control):
    ctl = BASE.control
    control.setdefault("hover_thrust_norm", ctl.nominal_mass_kg * G / (4 * BASE.rotors.thrust_max_n))
    ctl = with_changes(ctl, output_mode=output_mode, adaptive=with_changes(ctl.adaptive, **(adaptive or {})), **control)
    return with_changes(BASE, control=ctl, joints=with_changes(BASE.joints, mode=joints),
                        sim=with_changes(BASE.sim, disturbances_enabled=wind))


@dataclass
class Flight:
    t_s: np.ndarray  # core steps, from the take-over
    chi: np.ndarray  # true state at those steps
    dchi: np.ndarray
    chi_est: np.ndarray  # what the law saw
    dchi_est: np.ndarray
    chi_d: np.ndarray
    tau: np.ndarray
    diagnostics: dict
    plant: Plant
    events: list


class Scripted:
    """A reference given as a function of the time since the take-over, tracked throughout."""

    step_name, step_index, finished = "scripted", 0, False

    def __init__(self, reference, t0_s: float):
        self._reference, self._t0_s = reference, t0_s
        self.tracked_window_s = (t0_s, None)
        self._last: Reference | None = None

    def update(self, t_s, chi_now, band_closed):
        chi, dchi, ddchi = self._reference(t_s - self._t0_s)
        self._last = Reference(t_s, np.asarray(chi, dtype=float), np.asarray(dchi, dtype=float),
                               np.asarray(ddchi, dtype=float), self.step_name)
        return self._last, []

    def current_reference(self) -> Reference:
        return self._last if self._last is not None else self.update(self._t0_s, None, None)[0]

    def is_tracked(self, t_s: float) -> bool:
        return True

    def release_done(self) -> None:
        pass


def hold(chi_d):
    chi_d, zero = np.asarray(chi_d, dtype=float), np.zeros(N_DOF)
    return lambda t: (chi_d, zero, zero)


def _inputs(world: SimWorld) -> CoreInputs:
    return CoreInputs(pose=world.mocap(), telemetry=world.telemetry(), joints=world.joint_state(),
                      spool=world.spool_state())


def fly(cfg, name, seconds, reference, scene=None, settle_s=1.0, seed=0, loop_hz=None, watch=None) -> Flight:
    scene = scene or Scene(start_pos_enu_m=(0.0, 0.0, 1.0), start_alpha_rad=TAKEOFF_ALPHA)
    if loop_hz:
        cfg = with_changes(cfg, loop=with_changes(cfg.loop, rate_hz=loop_hz))
    world = SimWorld(cfg, scene, seed=seed)
    commander = world.commander
    commander.armed, commander.armed_t_s = True, world.t_s
    if not world.plant.on_ground:
        commander.took_off = True
        commander.set_mode(FlightMode.HOLD)  # PX4 holds while the estimators take up the mocap stream
    core = FlightCore(cfg, None, name)
    period = 1.0 / cfg.loop.rate_hz
    log = {"t": [], "chi": [], "dchi": [], "chi_est": [], "dchi_est": [], "chi_d": [], "tau": []}
    diagnostics: dict[str, list] = {}

    def tick(t: float, record: bool) -> None:
        world.step_to(t)
        chi, dchi = world.plant.chi, world.plant.dchi
        out = core.step(t, _inputs(world))
        assert out.running and out.setpoint is not None, out.events
        if out.mocap_forward is not None:
            commander.external_pose(out.mocap_forward)
        commander.offboard_setpoint(out.setpoint)
        goal = out.joint_command
        world.set_joint_goal(goal.mode, goal.goal_current_a if goal.goal_current_a is not None else goal.goal_alpha_rad)
        if commander.mode is not FlightMode.OFFBOARD:
            assert commander.set_mode(FlightMode.OFFBOARD) == 0  # the setpoint stream flows
        if not record:
            return
        row = out.row
        for key, value in (("t", t - t0), ("chi", chi), ("dchi", dchi), ("chi_est", row.estimate.chi),
                           ("dchi_est", row.estimate.dchi), ("chi_d", row.reference.chi), ("tau", row.control.tau)):
            log[key].append(value)
        for key, value in row.control.diagnostics.items():
            diagnostics.setdefault(key, []).append(np.copy(value))
        if watch:
            watch(t - t0, world.plant)

    t = 0.0
    # PX4 holds while the companion's filter takes up a few frames, then for the rest of ``settle_s``
    while core.estimate is None or core.estimate.t_s < ESTIMATOR_SETTLE_S or t < settle_s:
        world.step_to(t)
        forward = core.observe(t, _inputs(world))
        if forward is not None:
            commander.external_pose(forward)
        t += period
    t0 = t
    core.begin(Scripted(reference, t0))
    for k in range(int(round(seconds / period))):
        tick(t0 + k * period, record=True)
    events = [(t - t0, kind, detail) for t, kind, detail in world.plant.events]
    return Flight(*(np.array(log[key]) for key in ("t", "chi", "dchi", "chi_est", "dchi_est", "chi_d", "tau")),
                  {k: np.array(v) for k, v in diagnostics.items()}, world.plant, events)


def start_pose(alpha=TAKEOFF_ALPHA, z=1.0):
    return np.array([0.0, 0.0, z, 0.0, 0.0, 0.0, *alpha])


# --- hover, step, modes ----------------------------------------------------------------------------

def test_hover_holds_position_under_mocap_noise():
    # PX4's HOLD first, until it has re-centred after the start-up (RECENTRED_S)
    flight = fly(vehicle(), "adaptive", 6.0, hold(start_pose()), settle_s=RECENTRED_S)
    err = np.linalg.norm(flight.chi[:, 0:3] - flight.chi_d[:, 0:3], axis=-1)
    assert err[0] < 0.005
    assert err.max() < 0.03  # m, over the whole 6 s after the take-over (measured 0.010)
    assert np.sqrt(np.mean(err[flight.t_s > 2.0] ** 2)) < 0.012  # (measured 0.008)
    assert np.abs(flight.chi[:, 3:5]).max() < np.radians(2.0)


def test_step_in_x_is_tracked_with_bounded_overshoot():
    goal = start_pose() + [0.5, 0, 0, 0, 0, 0, 0, 0]
    flight = fly(vehicle(), "adaptive", 10.0, hold(goal), settle_s=RECENTRED_S)
    x = flight.chi[:, 0]
    overshoot = (x.max() - 0.5) / 0.5
    assert 0.1 < overshoot < 0.35  # the paper's Φx = 1, Λx = 2: an underdamped ≈ 0.8 rad/s loop (measured 26 %)
    assert abs(x[-1] - 0.5) < 0.02  # after 10 s (measured 0.1 mm)
    assert np.abs(flight.chi[:, 2] - 1.0).max() < 0.01  # altitude held through the move
    assert np.abs(flight.chi[:, 1]).max() < 0.01


@pytest.mark.parametrize("mode", ["attitude", "torque"])
@pytest.mark.parametrize("name", ["adaptive", "asmc", "pid"])
def test_attitude_and_torque_modes_both_fly(name, mode):
    # the arm hangs straight down: no gravity moment on the base (see the next test)
    scene = Scene(start_pos_enu_m=(0.0, 0.0, 1.0), start_alpha_rad=ARM_DOWN)
    goal = start_pose(ARM_DOWN) + [0.5, 0, 0, 0, 0, 0, 0, 0]
    flight = fly(vehicle(mode), name, 8.0, hold(goal), scene=scene)
    x = flight.chi[:, 0]
    # after 8 s (measured: adaptive 3 cm attitude, 2 cm torque; ASMC 1 mm attitude, 3 cm torque; PID 1–2 mm)
    assert abs(x[-1] - 0.5) < 0.05
    # (measured overshoot: adaptive 26 % attitude, 33 % torque; PID 13–14 %; ASMC none attitude, 9 % torque)
    assert x.max() < 0.5 * 1.35
    assert np.abs(flight.chi[:, 2] - 1.0).max() < 0.01
    assert np.abs(flight.chi[:, 3:5]).max() < np.radians(6.0)
    if mode == "torque":
        assert np.all(flight.tau[:, 3:5] != 0.0)  # roll and pitch are driven from the companion


def test_torque_mode_pays_the_arms_gravity_moment_with_a_static_pitch_error():
    """With the arm folded back (take-off pose) its weight pitches the base with g_θ ≈ 0.34 N·m.
    The printed law has no integral action, so the pitch channel supplies that torque only through
    a standing sliding error (its robust term ρ s/√(s²+δ) shares it with Λθ s: measured ρ 0.15–2.4 N,
    s_θ −0.10 to −0.20); the thrust axis then sits off the desired one and the vehicle is carried
    away from its reference (measured 0.9–1.2 m over 6–8 s, still swinging). Attitude mode does
    not have this: the autopilot's rate integrator carries the moment."""
    cfg = vehicle("torque")
    # the stand-off grows past the failsafe's tracking limit: that would land it, this test watches it
    cfg = with_changes(cfg, safety=with_changes(cfg.safety, max_position_error_m=5.0))
    flight = fly(cfg, "adaptive", 8.0, hold(start_pose()))
    g_theta = flight.plant.model.gravity(flight.chi[-1])[4]  # the true model (nothing held)
    assert g_theta == pytest.approx(0.34, abs=0.02)
    late = flight.t_s > 6.0
    assert flight.tau[late, 4].mean() == pytest.approx(g_theta, rel=0.15)  # the law's pitch torque carries it
    assert np.abs(flight.chi[late, 0]).min() > 0.3  # and the vehicle stands off (measured 0.9–1.2 m)


def test_current_mode_needs_a_faster_loop_than_200_hz():
    """Λα = 3 N·m·s/rad acts on ė like a damper; sampled every dt it is stable only while
    Λα·dt/J < 2. Link 2's inertia about the elbow is m2·lc2² + I2 ≈ 0.0053 kg·m² (DER), so at
    200 Hz Λα·dt/J ≈ 2.8 (the arm leaves its pose), at 1 kHz 0.57 (it holds)."""
    j2 = BASE.link2.mass_kg * BASE.link2.com_m ** 2 + BASE.link2.inertia_kgm2[1]
    assert 3.0 * 0.005 / j2 > 2.0 > 3.0 * 0.001 / j2
    pose = start_pose()
    slow = fly(vehicle(joints="current"), "adaptive", 1.0, hold(pose))
    fast = fly(vehicle(joints="current"), "adaptive", 1.0, hold(pose), loop_hz=1000.0)
    assert np.abs(slow.chi[:, 6:8] - pose[6:8]).max() > 0.3
    assert np.abs(fast.chi[:, 6:8] - pose[6:8]).max() < 0.1


def test_current_mode_cannot_carry_the_arm_with_gains_per_unit_inertia():
    """Why the shipped joints run in the servo's position mode: per unit of inertia the law's joint
    torque is D·Λα·s ≈ 0.016 N·m per rad/s of s on link 2, and with no integral action it can
    carry the folded arm's ≈ 0.35 N·m of weight only through a sliding error of tens of rad/s: the
    arm sags (it no longer diverges as in physical units, but it does not hold)."""
    pose = start_pose()
    sagging = fly(vehicle(joints="current", adaptive={"gain_units": "inertia"}), "adaptive", 1.0, hold(pose))
    assert np.abs(sagging.chi[:, 6:8] - pose[6:8]).max() > 0.3
    held = fly(vehicle(joints="position", adaptive={"gain_units": "inertia"}), "adaptive", 1.0, hold(pose))
    assert np.abs(held.chi[:, 6:8] - pose[6:8]).max() < 0.05


def test_gains_per_unit_inertia_track_a_step_faster_than_the_printed_units():
    """The printed Λx = 2 N·s/m, Φx = 1 on 2.9 kg is a ≈ 0.8 rad/s loop; per unit of mass it is
    ≈ 1.4 rad/s (ΛΦ = 2 s⁻²): the same 0.5 m step is within 5 cm sooner."""
    goal = start_pose() + [0.5, 0, 0, 0, 0, 0, 0, 0]

    def settled_s(flight):
        outside = np.abs(flight.chi[:, 0] - 0.5) > 0.05
        return flight.t_s[np.nonzero(outside)[0][-1]]

    printed = fly(vehicle(), "adaptive", 8.0, hold(goal))
    per_inertia = fly(vehicle(adaptive={"gain_units": "inertia"}), "adaptive", 8.0, hold(goal))
    assert settled_s(per_inertia) < 0.7 * settled_s(printed)
    assert abs(per_inertia.chi[-1, 0] - 0.5) < 0.02


# --- the two departures -------------------------------------------------------------------------

def test_weight_feedforward_is_needed_to_leave_the_ground():
    on_ground = Scene(start_pos_enu_m=(0.0, 0.0, 0.0), start_alpha_rad=TAKEOFF_ALPHA)
    goal = start_pose(z=1.0)
    printed = fly(vehicle(adaptive={"weight_feedforward": False}), "adaptive", 3.0, hold(goal), scene=on_ground,
                  settle_s=0.0)
    rest_z = printed.chi[0, 2]
    assert printed.chi[:, 2].max() < rest_z + 0.01  # never leaves the floor
    assert not any(kind == "liftoff" for _, kind, _ in printed.events)
    fed = fly(vehicle(), "adaptive", 3.0, hold(goal), scene=on_ground, settle_s=0.0)
    assert any(kind == "liftoff" for _, kind, _ in fed.events)
    assert 0.9 < fed.chi[-1, 2] < 1.2  # (measured 1.11 m at 3 s)


# --- adaptation: boundedness, Lyapunov, payload --------------------------------------------------

def test_adaptive_estimates_stay_bounded_over_a_long_run_with_disturbances():
    """Wind (0.3 N steady + 0.2 N gusts) and a slow circle of 0.3 m radius for 24 s."""
    centre = start_pose()
    w = 2 * np.pi / 8.0

    def circle(t):
        chi, dchi, ddchi = centre.copy(), np.zeros(8), np.zeros(8)
        chi[0:2] += 0.3 * np.array([np.cos(w * t) - 1.0, np.sin(w * t)])
        dchi[0:2] = 0.3 * w * np.array([-np.sin(w * t), np.cos(w * t)])
        ddchi[0:2] = -0.3 * w * w * np.array([np.cos(w * t), np.sin(w * t)])
        return chi, dchi, ddchi

    flight = fly(vehicle(wind=True), "adaptive", 24.0, circle, seed=3)
    k_hat = np.column_stack([flight.diagnostics[f"k_hat{i}"] for i in range(3)])
    middle, last = (flight.t_s > 8) & (flight.t_s <= 16), flight.t_s > 16
    assert np.all(k_hat > 0.0)
    assert np.all(k_hat[flight.t_s > 8].max(axis=0) < [0.35, 0.08, 0.05])  # (measured 0.21, 0.031, 0.012)
    # no drift: the last third's mean K̂ within 15 % of the second third's (measured −5 %, −8 %,
    # −10 %; the windows' peaks differ by up to 12 % with the gusts, so the means are compared)
    assert np.all(k_hat[last].mean(axis=0) < 1.15 * k_hat[middle].mean(axis=0))
    assert flight.diagnostics["s_norm"][flight.t_s > 8].max() < 0.7  # (measured 0.43)
    # the circle's 0.785 rad/s is at the printed gains' bandwidth: the error is large but bounded
    assert np.linalg.norm(flight.chi[last, 0:3] - flight.chi_d[last, 0:3], axis=-1).max() < 0.55


def test_lyapunov_function_decreases_outside_its_ultimate_bound():
    """V = ½ sᵀ M s + ½ Σ (K̂i − Ki*)² on the law's DOFs (x, y, z, ψ, α1, α2), with the plant's
    true M and s from the true state. K* is chosen as (sup‖φ‖, 0, 0): the tightest constant bound
    of the lumped uncertainty φ = M ṡ + C s − τ measured along this very run (the proof only needs
    ‖φ‖ ≤ K0* + K1*‖ξ‖ + K2*‖ξ‖²). The proof's rate ϱ = min(λmin(Λ), νi/2) / max(m̄/2, 1/2) and
    ζ = ½ Σ νi Ki*² give the ultimate bound B = ζ/ϱ. K̂1(0) = K̂2(0) = 20 (allowed: K̂i(0) > 0)
    start V far outside B while the vehicle hovers in wind. (Measured: K0* = 1.15 N, ϱ = 0.69,
    B = 1.9, V(0) = 400; 115 steps outside B, inside from t = 0.575 s.)"""
    gains = {"k_hat0": (0.1, 20.0, 20.0)}
    cfg = vehicle(wind=True, adaptive=gains)
    flight = fly(cfg, "adaptive", 4.0, hold(start_pose()), seed=5)
    a = ATTITUDE_DOFS
    phi = np.array(cfg.control.adaptive.phi)
    lam, nu = np.array(cfg.control.adaptive.lam)[a], np.array(cfg.control.adaptive.nu)
    e = flight.chi - flight.chi_d
    s = (flight.dchi + phi * e)[:, a]
    model = flight.plant.model
    mass = model.mass_matrix(flight.chi)[:, a][:, :, a]
    coriolis = model.coriolis(flight.chi, flight.dchi)[:, a][:, :, a]
    s_dot = np.gradient(s, flight.t_s, axis=0)
    lumped = np.einsum("kij,kj->ki", mass, s_dot) + np.einsum("kij,kj->ki", coriolis, s) - flight.tau[:, a]
    k_star = np.array([np.linalg.norm(lumped[1:-1], axis=-1).max(), 0.0, 0.0])
    m_bar = np.linalg.eigvalsh(mass).max()
    rate = min(lam.min(), nu.min() / 2) / max(m_bar / 2, 0.5)
    bound = 0.5 * np.sum(nu * k_star ** 2) / rate
    k_hat = np.column_stack([flight.diagnostics[f"k_hat{i}"] for i in range(3)])
    lyapunov = 0.5 * np.einsum("ki,kij,kj->k", s, mass, s) + 0.5 * np.sum((k_hat - k_star) ** 2, axis=-1)

    outside = lyapunov[:-1] > bound
    assert lyapunov[0] > 50 * bound and outside.sum() >= 50
    assert np.all(lyapunov[1:][outside] < lyapunov[:-1][outside])  # decreasing wherever outside B
    assert np.all(lyapunov <= max(lyapunov[0], bound))  # V ≤ max{V(0), B}
    assert np.all(lyapunov[flight.t_s > 3.0] < bound)  # and ultimately inside


def test_payload_grasped_mid_flight_is_absorbed():
    """The arm at (0°, 90°) holds the band face down over a 0.2 kg cylinder lying on a stand;
    a 5 cm dip of the reference at t = 2–4 s presses the band on it, the gripper triggers and
    the plant carries the payload from then on. The law is not told: it sees a 1.96 N weight
    deficit, which it carries through a standing z error (no integral action): at rest
    Λz s + ρ s/√(s²+δ) = Δm g with K̂i = ‖s‖‖ξ‖^i/νi."""
    alpha = (0.0, np.pi / 2)
    pose = start_pose(alpha)
    tip = UamModel(ModelParams.from_vehicle(BASE, with_payload=False)).tip_pose(pose)[0]
    radius = 0.04
    cylinder = SceneObject("lying", (tip[0], tip[1], tip[2] - 0.02 - radius), radius, 0.15, BASE.payload.mass_kg)
    scene = Scene(start_pos_enu_m=(0.0, 0.0, 1.0), start_alpha_rad=alpha, objects=(cylinder,))

    def dip(t):
        chi, dchi, ddchi = pose.copy(), np.zeros(8), np.zeros(8)
        if 2.0 <= t <= 4.0:
            phase = np.pi * (t - 2.0)
            chi[2] -= 0.025 * (1 - np.cos(phase))
            dchi[2] = -0.025 * np.pi * np.sin(phase)
            ddchi[2] = -0.025 * np.pi ** 2 * np.cos(phase)
        return chi, dchi, ddchi

    plant_models = {}
    flight = fly(vehicle(), "adaptive", 13.0, dip, scene=scene, settle_s=RECENTRED_S,
                 watch=lambda t, plant: plant_models.setdefault("before", plant.model))
    attached = [t for t, kind, _ in flight.events if kind == "payload_attached"]
    assert len(attached) == 1 and 2.0 < attached[0] < 4.5
    t_grasp = attached[0]

    # the law's equilibrium for the weight deficit, from its own equations
    gains = BASE.control.adaptive
    phi_z, lam_z, nu = gains.phi[2], gains.lam[2], np.array(gains.nu)
    deficit = BASE.payload.mass_kg * G
    errors = np.linspace(0.01, 1.0, 20000)
    s_z = phi_z * errors
    rho = s_z * np.sum(errors[:, None] ** (2 * np.arange(3)) / nu, axis=-1)
    lift = lam_z * s_z + rho * s_z / np.sqrt(s_z ** 2 + gains.delta)
    predicted_sag = errors[np.argmin(np.abs(lift - deficit))]  # ≈ 0.41 m

    ez = flight.chi[:, 2] - flight.chi_d[:, 2]
    before = flight.t_s < 2.0
    assert np.abs(ez[before]).max() < 0.02
    after = flight.t_s > t_grasp
    assert (-ez[after]).max() < 1.25 * predicted_sag  # the transient overshoots the equilibrium (measured 1.15×)
    late = flight.t_s > 10.0
    assert -ez[late].mean() == pytest.approx(predicted_sag, rel=0.1)  # and it settles there
    assert np.ptp(ez[late]) < 0.01  # settled (measured 3 mm)
    assert np.abs(flight.chi[late, 0:2] - flight.chi_d[late, 0:2]).max() < 0.05

    # the ASMC's nominal model: exact before the grasp, blind to the payload after it
    asmc = make_controller("asmc", vehicle())
    chi = flight.chi[-1]
    true_before, true_after = plant_models["before"], flight.plant.model
    np.testing.assert_allclose(asmc.model.mass_matrix(chi), true_before.mass_matrix(chi), rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(asmc.model.gravity(chi), true_before.gravity(chi), rtol=1e-12, atol=1e-12)
    d_mass = true_after.mass_matrix(chi) - asmc.model.mass_matrix(chi)
    np.testing.assert_allclose(d_mass[0:3, 0:3], BASE.payload.mass_kg * np.eye(3), atol=1e-9)
    assert (true_after.gravity(chi) - asmc.model.gravity(chi))[2] == pytest.approx(deficit, rel=1e-9)
