"""Allocation: rotor geometry and PX4's quad-X normalisation, desaturation priorities, the
under-actuated force → attitude mapping, and the device commands."""

import numpy as np
import pytest

from companion import frames
from companion.config import load_vehicle, with_changes
from companion.core.control.allocation import (
    ControlOutput, allocation_saturated, attitude_from_force, limit_tilt, mix_x, mix_x_report, rotor_geometry,
    to_actuator_setpoint, to_attitude_setpoint, to_joint_command)
from companion.frames import body_torque_to_euler_torque, body_z_axis_from_euler, euler_torque_to_body_torque
from companion.types import JointMode

_SHIPPED = load_vehicle()
# These tests pin the law as printed (N and N·m, departure 3 off) with the law's joint torques sent
# as Goal Current; the shipped defaults (gains per unit inertia, servo position mode) are tested
# where they are named.
CFG = with_changes(_SHIPPED, joints=with_changes(_SHIPPED.joints, mode="current"),
                  control=with_changes(_SHIPPED.control, adaptive=with_changes(_SHIPPED.control.adaptive, gain_units="physical")))
ROTORS = CFG.rotors
GEO = rotor_geometry(ROTORS)
RNG = np.random.default_rng(11)
# PX4's normalised quad-X mixer (roll, pitch, yaw per motor, FRD), mixer_multirotor_normalized
PX4_QUAD_X = np.array([[-0.707107, 0.707107, 1.0], [0.707107, -0.707107, 1.0],
                       [0.707107, 0.707107, -1.0], [-0.707107, -0.707107, -1.0]])


def _output(thrust_n, torque=(0.0, 0.0, 0.0), rpy=(0.0, 0.0, 0.0), joint=(0.0, 0.0)) -> ControlOutput:
    z3 = np.zeros(3)
    return ControlOutput(z3, np.asarray(thrust_n, float), np.asarray(rpy, float), z3, np.asarray(torque, float),
                         np.asarray(joint, float), np.zeros(8), {}, t_s=1.5)


def test_full_scale_is_px4s_normalised_quad_x_mixer_on_this_vehicle():
    # 2 L f_max = 13 N·m (roll, pitch), 4 k f_max = 1.2 N·m (yaw), 4 f_max = 80 N
    np.testing.assert_allclose(GEO.torque_full_scale_nm, [13.0, 13.0, 1.2])
    assert GEO.thrust_full_scale_n == 80.0
    hover = 0.4 * np.ones(4) * ROTORS.thrust_max_n
    for axis, frd_to_flu in ((0, 1.0), (1, -1.0), (2, -1.0)):
        u_frd = 0.1
        torque = np.zeros(3)
        torque[axis] = frd_to_flu * u_frd * GEO.torque_full_scale_nm[axis]
        rotor = mix_x(4 * hover[0], torque, ROTORS)
        np.testing.assert_allclose((rotor - hover) / ROTORS.thrust_max_n, u_frd * PX4_QUAD_X[:, axis], atol=1e-6)


def test_rotor_order_and_spin_directions():
    hover = 30.0
    roll_left_up = mix_x(hover, np.array([1.0, 0, 0]), ROTORS)  # +x FLU: left side rises
    assert roll_left_up[[1, 2]].min() > roll_left_up[[0, 3]].max()  # rotors 2 (rear-left), 3 (front-left)
    nose_down = mix_x(hover, np.array([0, 1.0, 0]), ROTORS)  # +y FLU: nose goes down
    assert nose_down[[1, 3]].min() > nose_down[[0, 2]].max()  # rotors 2, 4 are at the rear
    yaw_ccw = mix_x(hover, np.array([0, 0, 0.2]), ROTORS)  # CW rotors 3, 4 react counter-clockwise
    assert yaw_ccw[[2, 3]].min() > yaw_ccw[[0, 1]].max()


def test_feasible_demands_pass_the_mixer_unchanged():
    thrust = RNG.uniform(20, 50, 200)
    torque = RNG.uniform(-1, 1, (200, 3)) * [1.5, 1.5, 0.15]
    rotor, saturated = mix_x_report(thrust, torque, ROTORS)
    assert not saturated.any()
    t_back, tq_back = GEO.wrench(rotor)
    np.testing.assert_allclose(t_back, thrust, atol=1e-9)
    np.testing.assert_allclose(tq_back, torque, atol=1e-9)


def test_desaturation_keeps_roll_and_pitch_over_yaw():
    demand = np.array([2.0, -1.0, 1.0])  # yaw far beyond what is left at 30 N collective
    rotor, saturated = mix_x_report(30.0, demand, ROTORS)
    thrust, torque = GEO.wrench(rotor)
    assert saturated and np.all((rotor >= 0) & (rotor <= ROTORS.thrust_max_n))
    np.testing.assert_allclose(torque[:2], demand[:2], atol=1e-9)  # roll/pitch in full
    assert 0.0 < torque[2] < demand[2]  # yaw gets the headroom that was left
    np.testing.assert_allclose(thrust, 30.0, atol=1e-9)


def test_desaturation_at_the_thrust_limits():
    # near full thrust the collective gives way to roll; near zero thrust roll is scaled, no thrust added
    rotor, saturated = mix_x_report(78.0, np.array([3.0, 0.0, 0.0]), ROTORS)
    thrust, torque = GEO.wrench(rotor)
    assert saturated and rotor.max() <= ROTORS.thrust_max_n + 1e-12
    assert torque[0] == pytest.approx(3.0) and thrust < 78.0
    rotor, saturated = mix_x_report(2.0, np.array([3.0, 0.0, 0.0]), ROTORS)
    thrust, torque = GEO.wrench(rotor)
    assert saturated and rotor.min() >= 0.0
    assert thrust == pytest.approx(2.0) and 0.0 < torque[0] < 3.0


def test_saturation_flag_agrees_with_the_mixer():
    thrust = RNG.uniform(0, 80, 500)
    torque = RNG.normal(0, 1, (500, 3)) * [4, 4, 0.4]
    rotor, saturated = mix_x_report(thrust, torque, ROTORS)
    np.testing.assert_array_equal(saturated, allocation_saturated(thrust, torque, ROTORS))
    t_back, tq_back = GEO.wrench(rotor)
    delivered = np.isclose(t_back, thrust) & np.all(np.isclose(tq_back, torque), axis=-1)
    np.testing.assert_array_equal(delivered, ~saturated)


def test_attitude_from_force_points_the_thrust_axis_along_the_force():
    force = RNG.normal(0, 5, (300, 3)) + [0, 0, 28]
    yaw = RNG.uniform(-3, 3, 300)
    roll_pitch = attitude_from_force(force, yaw)
    rpy = np.column_stack([roll_pitch, yaw])
    axis = body_z_axis_from_euler(rpy)
    np.testing.assert_allclose(axis, frames.euler_zyx_to_rotmat(rpy)[..., :, 2], atol=1e-12)
    u1 = np.sum(force * axis, axis=-1)
    np.testing.assert_allclose(u1[:, None] * axis, force, atol=1e-9)  # τp = R e3 u1 exactly


def test_limit_tilt_keeps_the_vertical_and_caps_the_angle():
    force = np.array([[30.0, 0, 28.0], [1.0, 1.0, 28.0], [5.0, 0.0, -3.0]])
    limited, acted = limit_tilt(force, 0.6)
    np.testing.assert_array_equal(acted, [True, False, True])
    np.testing.assert_allclose(limited[:, 2], force[:, 2])
    tilt = np.arctan2(np.hypot(limited[:, 0], limited[:, 1]), limited[:, 2])
    assert tilt[0] == pytest.approx(0.6) and limited[1] == pytest.approx(force[1])
    np.testing.assert_allclose(limited[2, :2], 0.0)  # a downward demand levels the vehicle


def test_euler_torque_mapping_preserves_power():
    rpy = np.column_stack([RNG.uniform(-1, 1, 50), RNG.uniform(-1.2, 1.2, 50), RNG.uniform(-3, 3, 50)])
    tau_q = RNG.normal(size=(50, 3))
    euler_rates = RNG.normal(size=(50, 3))
    tau_body = euler_torque_to_body_torque(rpy, tau_q)
    omega = np.einsum("...ij,...j->...i", frames.euler_rate_matrix(rpy), euler_rates)
    np.testing.assert_allclose(np.sum(tau_body * omega, -1), np.sum(tau_q * euler_rates, -1), atol=1e-10)
    np.testing.assert_allclose(body_torque_to_euler_torque(rpy, tau_body), tau_q, atol=1e-10)


def test_attitude_setpoint_uses_the_hover_calibration():
    ctl = CFG.control
    hover_n = ctl.nominal_mass_kg * frames.GRAVITY_M_S2
    sp = to_attitude_setpoint(_output(hover_n, rpy=(0.1, -0.2, 0.5)), CFG.control)
    assert sp.thrust_norm == pytest.approx(ctl.hover_thrust_norm)
    np.testing.assert_allclose(sp.q_wxyz, frames.euler_zyx_to_quat(np.array([0.1, -0.2, 0.5])))
    assert sp.t_s == 1.5
    assert to_attitude_setpoint(_output(10 * hover_n), CFG.control).thrust_norm == 1.0


def test_actuator_setpoint_normalises_what_the_mixer_delivers():
    sp = to_actuator_setpoint(_output(32.0, torque=(1.3, -0.65, 0.06)), CFG.rotors, CFG.control)
    np.testing.assert_allclose(sp.torque_norm_flu, [0.1, -0.05, 0.05])
    assert sp.thrust_norm == pytest.approx(0.4)
    sat = to_actuator_setpoint(_output(30.0, torque=(2.0, -1.0, 1.0)), CFG.rotors, CFG.control)
    assert abs(sat.torque_norm_flu[2]) < 1.0 / 1.2  # the yaw the rotors could not give is not sent


def test_joint_commands_current_and_position_modes():
    kt, limit = CFG.joints.torque_constant_nm_per_a, CFG.joints.current_limit_a
    cmd = to_joint_command(_output(28.0, joint=(0.65, -9.0)), np.zeros(8), CFG.joints)
    assert cmd.mode is JointMode.CURRENT
    np.testing.assert_allclose(cmd.goal_current_a, [0.65 / kt, -limit])
    position_cfg = with_changes(CFG, joints=with_changes(CFG.joints, mode="position"))
    chi_d = np.array([0, 0, 1, 0, 0, 0, 2.5, 0.7])
    cmd = to_joint_command(_output(28.0), chi_d, position_cfg.joints)
    assert cmd.mode is JointMode.POSITION and cmd.goal_current_a is None
    np.testing.assert_allclose(cmd.goal_alpha_rad, [CFG.joints.alpha1_limits_rad[1], 0.7])
