"""The simulated plant: equilibria, ground, rotors, servos, wind, grasp and release, batches."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from companion.config import load_vehicle, with_changes
from companion.errors import ConfigError, InputRejected
from companion.types import Chi, JointMode
from sim.gripper import BandState, SceneObject
from sim.plant import FOOT_POSITIONS_BODY_M, ROTOR_YAW_SIGN, Plant, Scene
from sim.truth import randomized_truth

CFG = load_vehicle()
CALM = with_changes(CFG, sim=with_changes(CFG.sim, disturbances_enabled=False))
WEIGHT_N = CFG.total_mass_kg * 9.80665
HANGING = (0.0, 0.0)  # arm straight down: the whole COM sits under the base COM
AIR = Scene(start_pos_enu_m=(0.0, 0.0, 1.0), start_alpha_rad=HANGING)
# A lying cylinder on the floor right under the band when the arm swings to α = (0°, 90°).
OBJECT = SceneObject(kind="lying", centre_enu_m=(-0.2, 0.0, 0.03), radius_m=0.03, length_m=0.12, mass_kg=0.2)


def feet_z(plant: Plant) -> np.ndarray:
    return np.array([plant.model.point_position(plant.chi, "base", f)[..., 2] for f in FOOT_POSITIONS_BODY_M])


def kinds(plant: Plant) -> list[str]:
    return [kind for _, kind, _ in plant.events]


# --- equilibria and the ground ---------------------------------------------------------------------

def test_hover_equilibrium_keeps_altitude():
    plant = Plant(CALM, AIR)
    plant.set_rotor_thrust_cmd(np.full(4, WEIGHT_N / 4))
    plant.step(500)
    assert not plant.on_ground
    assert abs(plant.ddchi[Chi.Z]) < 1e-9
    assert np.abs(plant.chi - np.array([0, 0, 1.0, 0, 0, 0, 0, 0])).max() < 1e-9
    assert plant.specific_force_flu_m_s2 == pytest.approx([0.0, 0.0, 9.80665], abs=1e-9)


def test_resting_on_the_floor_stays_put():
    plant = Plant(CALM, Scene())  # folded arm, rotors off
    assert plant.on_ground
    plant.step(1000)
    settled = plant.chi
    plant.step(1000)
    assert plant.on_ground
    assert 0.0 > feet_z(plant).min() > -0.005  # loaded, penetration bounded (mm)
    assert np.abs(plant.chi[Chi.XY] - settled[Chi.XY]).max() < 1e-6  # no creep
    assert np.abs(plant.dchi).max() < 1e-6
    assert plant.specific_force_flu_m_s2[2] == pytest.approx(9.80665, rel=1e-3)
    assert "liftoff" not in kinds(plant)


def test_thrust_above_weight_takes_off_and_below_lands():
    plant = Plant(CALM, Scene(start_alpha_rad=HANGING))
    rest_z = plant.chi[Chi.Z]
    plant.set_rotor_thrust_cmd(np.full(4, 1.3 * WEIGHT_N / 4))
    plant.step(500)
    assert not plant.on_ground and plant.chi[Chi.Z] > rest_z + 0.15
    assert kinds(plant).count("liftoff") == 1
    plant.set_rotor_thrust_cmd(np.full(4, 0.7 * WEIGHT_N / 4))
    plant.step(2500)
    assert plant.on_ground and "touchdown" in kinds(plant)
    plant.set_rotor_thrust_cmd(np.zeros(4))
    plant.step(1000)
    assert plant.chi[Chi.Z] == pytest.approx(rest_z, abs=1e-3)
    assert np.abs(plant.dchi).max() < 1e-3


# --- rotors -------------------------------------------------------------------------------------------

def test_motor_lag_reaches_63_percent_after_one_time_constant():
    plant = Plant(CALM, Scene())
    plant.set_rotor_thrust_cmd(np.full(4, 10.0))
    steps = round(CFG.rotors.time_constant_s / plant.dt_s)
    plant.step(steps - 1)
    assert np.all(plant.rotor_thrust_n < 10.0 * (1 - math.exp(-1)))
    plant.step(1)
    assert plant.rotor_thrust_n == pytest.approx(np.full(4, 10.0 * (1 - math.exp(-1))), rel=1e-12)


def test_each_rotor_saturates_on_its_own():
    plant = Plant(CALM, Scene())
    plant.set_rotor_thrust_cmd([30.0, -5.0, 10.0, 25.0])
    plant.step(1000)
    f_max = CFG.rotors.thrust_max_n
    assert plant.rotor_thrust_n == pytest.approx([f_max, 0.0, 10.0, f_max], abs=1e-6)


@pytest.mark.parametrize("rotor", range(4))
def test_yaw_roll_pitch_sign_of_each_rotor(rotor):
    """Extra thrust on one rotor: yaw by its spin (1, 2 CCW → −ψ̈), roll/pitch by its corner."""
    plant = Plant(CALM, AIR)
    thrust = np.full(4, WEIGHT_N / 4)
    thrust[rotor] += 2.0
    plant.set_rotor_thrust_cmd(thrust)
    plant.step(5)
    dd = plant.ddchi
    x_sign, y_sign = (1, -1, 1, -1)[rotor], (-1, 1, 1, -1)[rotor]  # front/rear, left/right
    assert np.sign(dd[5]) == ROTOR_YAW_SIGN[rotor]
    assert np.sign(dd[3]) == y_sign  # thrust on the left (+y) rolls right side down: +φ̈
    assert np.sign(dd[4]) == -x_sign  # thrust at the front pitches the nose up: −θ̈


# --- joints -----------------------------------------------------------------------------------------

def test_current_mode_clips_to_the_current_limit():
    plant = Plant(CALM, Scene())
    plant.set_joint_goal(JointMode.CURRENT, [5.0, -0.5])
    plant.step(1)
    limit = CFG.joints.current_limit_a
    assert plant.joint_current_a == pytest.approx([limit, -0.5], rel=1e-2)  # near stall: ω ≈ 0


def test_position_mode_holds_the_goal():
    plant = Plant(CALM, Scene())
    goal = np.array([0.3, 1.5])
    plant.set_joint_goal(JointMode.POSITION, goal)
    plant.step(1500)
    assert np.abs(plant.chi[Chi.ALPHA] - goal).max() < math.radians(3)  # proportional only: a small gravity sag
    assert np.abs(plant.dchi[Chi.ALPHA]).max() < 1e-3


# --- wind ---------------------------------------------------------------------------------------------

def test_wind_pushes_the_free_vehicle_downwind():
    steady = (2.0, -1.0, 0.0)
    windy = with_changes(CFG, sim=with_changes(CFG.sim, wind=with_changes(CFG.sim.wind, steady_n=steady, gust_std_n=0.0),
                                               aero=with_changes(CFG.sim.aero, enabled=False)))
    plant = Plant(windy, AIR)
    plant.set_rotor_thrust_cmd(np.full(4, WEIGHT_N / 4))
    plant.step(100)
    v = plant.vel_enu_m_s[0:2]
    assert np.dot(v, steady[0:2]) / (np.linalg.norm(v) * np.linalg.norm(steady[0:2])) > 0.999
    # before the push has tilted the thrust, the linear momentum is the wind's impulse
    momentum = plant.model.mass_matrix(plant.chi)[0:3] @ plant.dchi
    assert momentum == pytest.approx(np.array(steady) * 0.1, rel=0.05, abs=1e-3)
    calm = Plant(CALM, AIR)
    calm.set_rotor_thrust_cmd(np.full(4, WEIGHT_N / 4))
    calm.step(100)
    assert np.abs(calm.vel_enu_m_s).max() < 1e-9


# --- aerodynamics and the truth vehicle ------------------------------------------------------------

STILL_AIR = with_changes(CFG, sim=with_changes(CFG.sim, wind=with_changes(CFG.sim.wind, steady_n=(0.0, 0.0, 0.0),
                                                                          gust_std_n=0.0)))


def _vertical_accel(cfg, z_m, alpha=HANGING):
    plant = Plant(cfg, Scene(start_pos_enu_m=(0.0, 0.0, z_m), start_alpha_rad=alpha))
    plant.set_rotor_thrust_cmd(np.full(4, WEIGHT_N / 4))
    plant.step(1)
    return plant.ddchi[Chi.Z]


def test_ground_effect_lifts_by_cheeseman_bennett_near_the_floor():
    aero = CFG.sim.aero
    no_ground_effect = with_changes(STILL_AIR, sim=with_changes(STILL_AIR.sim, aero=with_changes(aero, ground_effect=False)))
    for z_m in (0.40, 1.0):
        lift = _vertical_accel(STILL_AIR, z_m) - _vertical_accel(no_ground_effect, z_m)
        gain = 1.0 / (1.0 - (aero.prop_radius_m / (4.0 * (z_m + aero.rotor_plane_height_m))) ** 2)
        assert lift * CFG.total_mass_kg == pytest.approx((gain - 1.0) * WEIGHT_N, rel=1e-6)


def test_downwash_presses_a_level_arm_and_spares_a_hanging_one():
    aero = with_changes(CFG.sim.aero, ground_effect=False)
    wake_only = with_changes(STILL_AIR, sim=with_changes(STILL_AIR.sim, aero=aero))
    level = (math.pi / 2, 0.0)  # the arm along body −x, under the rear rotors' discs
    assert _vertical_accel(wake_only, 3.0) == pytest.approx(_vertical_accel(CALM, 3.0), abs=1e-12)

    def wake_wrench(alpha):
        plant = Plant(wake_only, Scene(start_pos_enu_m=(0.0, 0.0, 3.0), start_alpha_rad=alpha))
        trig, rot, _ = plant._pose_terms()
        return plant._aero(plant._ops, trig, rot, WEIGHT_N)[1]  # at rest: no drag, the wake alone

    half_span = CFG.rotors.arm_length_m / math.sqrt(2)
    exposed = (CFG.link1.length_m + CFG.link2.length_m) - (half_span - aero.prop_radius_m)
    q = (WEIGHT_N / 4) / (math.pi * aero.prop_radius_m ** 2)
    expected_n = aero.downwash_exposure * aero.drag_coefficient * aero.arm_width_m * q * exposed
    _, _, down, _, pitch, _, tau1, tau2 = wake_wrench(level)
    assert -down == pytest.approx(expected_n, rel=1e-9)
    assert tau1 < 0.0 and tau2 < 0.0 and pitch < 0.0  # with gravity: folds the arm down, the nose up
    half_down = -wake_wrench((math.pi / 4, 0.0))[2]
    assert 0.0 < half_down < -down  # grows with the arm's angle


def test_servo_flex_and_backlash_lie_outside_the_encoder():
    from sim.truth import nominal_truth
    import dataclasses

    truth = dataclasses.replace(nominal_truth(CALM), servo_compliance_rad_per_nm=0.02, servo_backlash_rad=0.004)
    plant = Plant(CALM, Scene(start_alpha_rad=(1.2, 0.3)), truth=truth)
    plant.set_joint_goal(JointMode.POSITION, np.array([1.2, 0.3]))
    plant.step(2000)
    motor = plant.joint_current_a * CFG.joints.torque_constant_nm_per_a
    expected = plant.chi[Chi.ALPHA] + 0.02 * motor + 0.002 * np.tanh(motor / 0.02)
    np.testing.assert_allclose(plant.servo_angle_rad, expected, atol=1e-4)
    # the servo holds its own shaft at the goal; the link sags below it by the flex
    assert abs(plant.servo_angle_rad[0] - 1.2) < abs(plant.chi[Chi.ALPHA1] - 1.2)
    assert abs(plant.chi[Chi.ALPHA1] - plant.servo_angle_rad[0]) > math.radians(0.3)


def test_a_forward_centre_of_mass_pitches_the_nose_down_under_equal_thrusts():
    import dataclasses
    from sim.truth import nominal_truth

    offset = 0.01
    truth = dataclasses.replace(nominal_truth(CALM), com_offset_m=(offset, 0.0, 0.0))
    plant = Plant(CALM, AIR, truth=truth)
    plant.set_rotor_thrust_cmd(np.full(4, WEIGHT_N / 4))
    plant.step(1)
    # the rotors' centre lies 1 cm behind the COM: τy = 4 · f · 1 cm, θ > 0 is nose down
    assert plant.ddchi[Chi.PITCH] > 0.0 and abs(plant.ddchi[Chi.ROLL]) < 1e-9
    np.testing.assert_allclose(plant.frame_centre_enu_m, plant.pos_enu_m - [offset, 0.0, 0.0], atol=1e-6)


def test_a_rotor_of_the_truth_vehicle_gives_its_own_thrust_per_command():
    from sim.truth import randomized_truth

    truth = randomized_truth(CFG, 11)
    plant = Plant(CALM, AIR, truth=truth)
    plant.set_motor_outputs(np.full(4, 0.5))
    np.testing.assert_allclose(plant._thrust_cmd, 0.5 * CFG.rotors.thrust_max_n * np.array(truth.rotor_thrust_scale))


# --- grasp, carry, release ---------------------------------------------------------------------------

def grasp(plant: Plant, steps: int = 400) -> None:
    plant.set_joint_goal(JointMode.POSITION, [0.0, math.pi / 2])  # swing the band face down onto the object
    plant.step(steps)


def test_band_kinematics_match_the_model():
    """The plant's own (fast) band-centre pose, velocity and force mapping equal the model's
    tip_pose, tip Jacobian J and J_tipᵀF."""
    rng = np.random.default_rng(3)
    n = 20
    chi = np.column_stack([rng.normal(0, 1, (n, 3)), rng.uniform(-1, 1, (n, 3)), rng.uniform(-0.3, 2.2, (n, 2))])
    dchi, force = rng.normal(0, 1, (n, 8)), rng.normal(0, 5, (n, 3))
    plant = Plant(CALM, Scene(), batch_shape=(n,))
    plant._q, plant._dq = [chi[:, k] for k in range(8)], [dchi[:, k] for k in range(8)]  # a state to inspect
    trig, rot, omega = plant._pose_terms()
    tip_body, from_shoulder, from_elbow = plant._tip_body(trig)
    vel, axes = plant._band_kinematics(trig, rot, omega, tip_body, from_shoulder, from_elbow)
    model = plant.model
    tip, r_band = model.tip_pose(chi)
    jac = model.point_jacobian(chi, "link2", (0.0, 0.0, -CFG.link2.length_m))
    assert np.abs(plant._matrix(axes) - r_band).max() < 1e-14
    assert np.abs(np.stack(vel, -1) - np.einsum("nij,nj->ni", jac, dchi)).max() < 1e-13
    r = np.stack(rot, -1).reshape(n, 3, 3)
    assert np.abs(chi[:, Chi.POS] + np.einsum("nij,nj->ni", r, np.stack([tip_body[0], 0 * tip_body[0], tip_body[1]], -1))
                  - tip).max() < 1e-14
    wrench = plant._tip_wrench(rot, [force[:, k] for k in range(3)], tip_body, from_shoulder, from_elbow)
    w = np.stack(wrench, -1)
    zero = np.zeros((n, 8))
    assert np.abs(model.forward_dynamics_body(chi, zero, w[:, 0:3], w[:, 3:6], w[:, 6:8])
                  - model.forward_dynamics(chi, zero, np.einsum("nji,nj->ni", jac, force))).max() < 1e-9


def test_grasp_attaches_the_payload_and_release_drops_it():
    plant = Plant(CALM, Scene(objects=(OBJECT,)))
    m_empty = plant.model.mass_matrix(plant.chi)[0, 0]
    grasp(plant)
    assert plant.gripper.state is BandState.CLOSED_HOLDING and plant.holding
    assert kinds(plant)[:3] == ["triggered", "closed_holding", "payload_attached"]
    assert plant.model.mass_matrix(plant.chi)[0, 0] - m_empty == pytest.approx(OBJECT.mass_kg, abs=1e-12)
    assert not plant.objects_present[0]
    assert plant.contact is None  # the object left the world: no more band contact

    plant.set_spool_duty(1.0)  # wind the line in until the band snaps flat
    for _ in range(3000):
        plant.step()
        if not plant.holding:
            break
    plant.set_spool_duty(0.0)
    plant.step(200)
    assert "released" in kinds(plant) and "payload_landed" in kinds(plant)
    assert plant.model.mass_matrix(plant.chi)[0, 0] == pytest.approx(m_empty, abs=1e-12)
    tip, _ = plant.model.tip_pose(plant.chi)
    assert np.linalg.norm(plant.landed_enu_m[0:2] - tip[0:2]) < 0.02
    assert plant.landed_enu_m[2] == pytest.approx(OBJECT.radius_m)


# --- batches ----------------------------------------------------------------------------------------

def test_batch_with_identical_seeds_matches_a_single_trial():
    scene = Scene(start_pos_enu_m=(0.0, 0.0, 1.0), start_alpha_rad=HANGING)
    thrust = np.full(4, WEIGHT_N / 4)
    single = Plant(CFG, scene, seed=11)  # wind and gusts on
    batch = Plant(CFG, scene, seed=np.full(3, 11), batch_shape=(3,))
    other = Plant(CFG, scene, seed=12)
    for plant in (single, batch, other):
        plant.set_rotor_thrust_cmd(thrust)
        plant.step(1500)  # past one block of pre-drawn gust noise
    # trials of a batch are bit-identical; the float path (libm) and numpy's may differ in the last bit
    assert np.array_equal(batch.chi, np.broadcast_to(batch.chi[0], (3, 8)))
    assert np.abs(batch.chi[0] - single.chi).max() < 1e-12
    assert np.abs(other.chi - single.chi).max() > 1e-4
    seeded = Plant(CFG, scene, seed=11, batch_shape=(2,))  # an int seed: trial k uses seed + k
    seeded.set_rotor_thrust_cmd(thrust)
    seeded.step(1500)
    assert np.abs(seeded.chi - np.stack([single.chi, other.chi])).max() < 1e-12


def test_batch_grasp_matches_single_trial_per_trial():
    """Per-trial events: one trial swings onto the object, the other keeps its arm folded."""
    scene = Scene(objects=(OBJECT,))
    single = Plant(CALM, scene)
    grasp(single, 300)
    batch = Plant(CALM, scene, batch_shape=(2,))
    goals = np.array([[0.0, math.pi / 2], [0.0, math.radians(110)]])
    batch.set_joint_goal(JointMode.POSITION, goals)
    batch.step(300)
    assert list(batch.holding) == [True, False]
    assert list(batch.objects_present[0]) == [False, True]
    assert np.abs(batch.chi[0] - single.chi).max() < 1e-12
    attached = [d["trial"] for _, kind, d in batch.events if kind == "payload_attached"]
    assert attached == [(0,)]
    m = batch.model.mass_matrix(batch.chi)
    assert m[0, 0, 0] - m[1, 0, 0] == pytest.approx(OBJECT.mass_kg)


DIFFERING_TRUTHS = [randomized_truth(CFG, seed) for seed in (1, 2, 3)]


def _trials_that_differ(scene: Scene):
    """Three trials as a sweep draws them: their own true vehicle, draught, gusts, and the object
    moved and weighing its own; the third one's lies beyond the band's reach."""
    draws = [((0.0, 0.0), 0.2, 0.0, 0.0), ((0.03, 0.02), 0.35, 0.4, 0.2), ((0.0, 0.09), 0.15, 0.2, 0.3)]
    cfgs, scenes = [], []
    for (dx, dy), mass_kg, steady_n, gust_n in draws:
        wind = with_changes(CFG.sim.wind, steady_n=(steady_n, -0.5 * steady_n, 0.0), gust_std_n=gust_n)
        cfgs.append(with_changes(CFG, sim=with_changes(CFG.sim, wind=wind)))
        moved = tuple(dataclasses.replace(o, centre_enu_m=(o.centre_enu_m[0] + dx, o.centre_enu_m[1] + dy, o.centre_enu_m[2]),
                                          mass_kg=mass_kg) for o in scene.objects)
        scenes.append(dataclasses.replace(scene, objects=moved))
    return cfgs, scenes, DIFFERING_TRUTHS, np.array([5, 6, 7])


def _each_trial_flies_as_its_own_plant(scene: Scene, drive) -> list[list[str]]:
    cfgs, scenes, truths, seeds = _trials_that_differ(scene)
    batch = Plant(cfgs, scenes, seed=seeds, batch_shape=(3,), truth=truths)
    drive(batch, (0, 1, 2))
    kinds_per_trial = []
    for k, (c, s, t) in enumerate(zip(cfgs, scenes, truths)):
        single = Plant(c, s, seed=int(seeds[k]), truth=t)
        drive(single, (k,))
        assert np.abs(batch.chi[k] - single.chi).max() < 1e-12
        assert np.abs(batch.dchi[k] - single.dchi).max() < 1e-12
        assert [(t_s, kind) for t_s, kind, d in batch.events if d["trial"] == (k,)] == \
            [(t_s, kind) for t_s, kind, _ in single.events]
        kinds_per_trial.append([kind for _, kind, _ in single.events])
    return kinds_per_trial


def _weights_n(plant: Plant, trials, share: float) -> np.ndarray:
    """Each rotor's thrust command: ``share`` of each trial's true weight, a quarter per rotor."""
    weights = np.array([share * DIFFERING_TRUTHS[k].total_mass_kg * 9.80665 / 4.0 for k in trials])
    return np.repeat(weights[:, None], 4, 1) if plant.batch_shape else np.full(4, weights[0])


def _each_own(plant: Plant, trials, values) -> np.ndarray:
    """Trial k's entry of ``values`` for each trial flown (an array over a batch, one value alone)."""
    picked = np.array([values[k] for k in trials], dtype=float)
    return picked if plant.batch_shape else picked[0]


def test_a_batch_of_different_trials_grasps_and_releases_as_each_trial_alone():
    """Per-trial truths, winds and objects in one batch: each trial's grasp, release and landing
    happen at the ticks of the same trial flown alone, its state within the last bits. The
    first lets its object go while the second still holds its own in the rotors' wake."""
    def drive(plant: Plant, trials) -> None:
        grasp(plant, 250)
        plant.set_rotor_thrust_cmd(_weights_n(plant, trials, 0.6))  # wind and ground effect on a lightened vehicle
        plant.step(200)
        plant.set_spool_duty(_each_own(plant, trials, [1.0, 0.0, 1.0]))
        plant.step(800)
        plant.set_spool_duty(_each_own(plant, trials, [0.0, 1.0, 0.0]))
        plant.step(800)
        plant.set_spool_duty(0.0)
        plant.step(100)

    kinds_per_trial = _each_trial_flies_as_its_own_plant(Scene(objects=(OBJECT,)), drive)
    assert kinds_per_trial[0][:3] == ["triggered", "closed_holding", "payload_attached"]
    assert "payload_landed" in kinds_per_trial[1]
    assert kinds_per_trial[2] == []  # its object lies out of reach


def test_a_batch_of_different_vehicles_in_gusts_flies_as_each_vehicle_alone():
    """Equal thrusts summing to each vehicle's weight, open loop: each truth's own COM offset,
    rotor lags, mass and gusts tip it its own way, and the batch follows every one of them."""
    finals = []

    def drive(plant: Plant, trials) -> None:
        plant.set_rotor_thrust_cmd(_weights_n(plant, trials, 1.0))
        plant.step(1100)  # past one block of pre-drawn gust noise
        finals.append(plant.chi)

    _each_trial_flies_as_its_own_plant(AIR, drive)
    batch = finals[0]
    assert np.ptp(batch[:, Chi.ROLL]) > 0.1  # the trials differ


def test_a_trial_touches_down_in_a_batch_as_alone_while_another_stays_on_the_floor():
    """The feet's friction springs start where a trial's feet first touch, whatever the other
    trials of the batch do meanwhile."""
    def drive(plant: Plant, trials) -> None:
        plant.set_rotor_thrust_cmd(_thrusts(plant, trials, [1.1, 0.5]))  # the first hops, the second stays put
        plant.step(300)
        plant.set_rotor_thrust_cmd(_thrusts(plant, trials, [0.85, 0.5]))  # and comes down again, drifting
        plant.step(1200)

    scene = Scene(start_alpha_rad=HANGING)  # the whole COM under the rotors: it lifts and lands upright
    batch = Plant(CALM, scene, batch_shape=(2,))
    drive(batch, (0, 1))
    for k in range(2):
        single = Plant(CALM, scene, seed=k)
        drive(single, (k,))
        assert np.abs(batch.chi[k] - single.chi).max() < 1e-12
        assert [(t, kind) for t, kind, d in batch.events if d["trial"] == (k,)] == [(t, kind) for t, kind, _ in single.events]
    assert [kind for _, kind, d in batch.events if d["trial"] == (0,)] == ["liftoff", "touchdown"]


def _thrusts(plant: Plant, trials, shares) -> np.ndarray:
    """Each trial's rotor thrusts: its share of the weight, a little more on the front rotors so
    that it tilts and slides as it lands."""
    rows = np.array([[1.002, 0.998, 1.002, 0.998]]) * np.array([[shares[k]] for k in trials]) * WEIGHT_N / 4.0
    return rows if plant.batch_shape else rows[0]


def test_trials_of_a_batch_may_not_differ_in_what_they_share():
    cfgs, scenes, truths, _ = _trials_that_differ(Scene(objects=(OBJECT,)))
    with pytest.raises(ConfigError, match="one per trial"):
        Plant(cfgs[:2], scenes[0], batch_shape=(3,))
    heavier = with_changes(cfgs[1], gripper=with_changes(cfgs[1].gripper, hold_force_n=2 * cfgs[1].gripper.hold_force_n))
    with pytest.raises(ConfigError, match=r"cfg\[1\]\.gripper differs"):
        Plant([cfgs[0], heavier, cfgs[2]], scenes[0], batch_shape=(3,))
    elsewhere = dataclasses.replace(scenes[2], start_yaw_rad=1.0)
    with pytest.raises(ConfigError, match=r"scene\[2\]: differs"):
        Plant(cfgs[0], [scenes[0], scenes[1], elsewhere], batch_shape=(3,))


def test_non_finite_commands_are_rejected():
    plant = Plant(CALM, Scene())
    with pytest.raises(InputRejected, match="thrust_n"):
        plant.set_rotor_thrust_cmd([1.0, float("nan"), 1.0, 1.0])
    with pytest.raises(InputRejected):
        plant.set_joint_goal(JointMode.POSITION, [0.0, float("inf")])


def test_each_trial_of_a_batch_grasps_its_own_object_of_two():
    """Two objects, each trial with the other one under its band: each grasps as it would alone,
    though the other trial's object is the nearer one to the other trial."""
    far = dataclasses.replace(OBJECT, centre_enu_m=(3.0, 2.0, 0.03))
    scenes = [Scene(objects=(OBJECT, far)), Scene(objects=(far, OBJECT))]
    batch = Plant(CALM, scenes, batch_shape=(2,))
    grasp(batch, 400)
    for k, scene in enumerate(scenes):
        single = Plant(CALM, scene, seed=k)
        grasp(single, 400)
        assert np.abs(batch.chi[k] - single.chi).max() < 1e-12
        assert [(t, kind) for t, kind, d in batch.events if d["trial"] == (k,)] == [(t, kind) for t, kind, _ in single.events]
        assert "closed_holding" in kinds(single)
