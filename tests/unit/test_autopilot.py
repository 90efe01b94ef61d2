"""The PX4 stand-in (sim/autopilot.py): PX4's mixer table and motor numbering, the full scales the
companion's torque mode assumes, desaturation, PX4's default gains in the first-step responses,
and its closed loops on a rigid quadrotor while it flies on its OWN estimator (sim/px4_estimator.py)
fed noisy IMU samples and delayed vision poses made from the quadrotor — never on its truth.
Also: nothing in sim/ imports the companion's brain.

The geometry here is the test's own (PX4's quad_x.toml, FRD positions turned FLU), so that the
wrench of the motor outputs is computed independently of both the stand-in and the companion."""

from __future__ import annotations

import ast
import math
from collections import deque
from pathlib import Path

import numpy as np
import pytest

from companion import frames
from companion.config import load_vehicle
from companion.types import ActuatorSetpoint, AttitudeSetpoint, ImuSample, PoseSample
from sim.autopilot import (Demand, DemandKind, MC_ATT_P, MC_RATE_D, MC_RATE_I, MC_RATE_MAX_RAD_S, MC_RATE_P, MC_YAW_WEIGHT, MIX_PITCH,
                           MIX_ROLL, MIX_THRUST, MIX_YAW, MPC_XY_P, MPC_XY_VEL_I_ACC, MPC_XY_VEL_P_ACC, MPC_Z_P,
                           MPC_Z_VEL_P_ACC, Px4StandIn)
from sim.px4_estimator import Px4Estimator

CFG = load_vehicle()
G = frames.GRAVITY_M_S2
MASS_KG = CFG.control.nominal_mass_kg
F_MAX_N = CFG.rotors.thrust_max_n
ARM_M = CFG.rotors.arm_length_m
K_YAW_M = CFG.rotors.torque_ratio_m
HOVER = MASS_KG * G / (4 * F_MAX_N)  # the rigid quadrotor's true hover thrust, given to PX4 as MPC_THR_HOVER
PARAMS = {"MPC_THR_HOVER": HOVER, "MPC_LAND_SPEED": 0.7}
INERTIA = np.array(CFG.body.inertia_kgm2)
LEVEL = np.array([1.0, 0.0, 0.0, 0.0])
EV_DELAY_S = 0.010  # the configured EKF2_EV_DELAY (sim/world.py CONFIGURED_PARAMS)
REPO = Path(__file__).resolve().parents[2]

# PX4 quad_x.toml: rotor positions (FRD, unit arm) and spin; in FLU y flips, and a CCW rotor's
# reaction torque turns the body clockwise seen from above: −k per newton about FLU z (up)
QUAD_X_FRD = ((0.707107, 0.707107, "CCW"), (-0.707107, -0.707107, "CCW"), (0.707107, -0.707107, "CW"),
              (-0.707107, 0.707107, "CW"))
ROTOR_XY_FLU = np.array([(ARM_M * x, -ARM_M * y) for x, y, _ in QUAD_X_FRD])
ROTOR_YAW = np.array([-K_YAW_M if spin == "CCW" else K_YAW_M for _, _, spin in QUAD_X_FRD])


def wrench(motor_outputs):
    """(collective N, body torque FLU N·m) of motor outputs 0..1 on nominal rotors (thrust linear)."""
    f = np.asarray(motor_outputs, dtype=float) * F_MAX_N
    return f.sum(), np.array([ROTOR_XY_FLU[:, 1] @ f, -ROTOR_XY_FLU[:, 0] @ f, ROTOR_YAW @ f])


# --- the mixer -------------------------------------------------------------------------------------

def test_the_mixer_is_px4s_quad_x_table():
    s = 0.707107
    # the generated table, rows motor 1..4: roll, pitch, yaw, thrust (FRD)
    table = np.column_stack([MIX_ROLL, MIX_PITCH, MIX_YAW, MIX_THRUST])
    np.testing.assert_allclose(table, [[-s, s, 1, 1], [s, -s, 1, 1], [s, s, -1, 1], [-s, -s, -1, 1]])
    # and it is the geometry's: roll = −y, pitch = +x (FRD), yaw = +1 for CCW rotors
    for (x, y, spin), roll, pitch, yaw in zip(QUAD_X_FRD, MIX_ROLL, MIX_PITCH, MIX_YAW):
        assert (roll, pitch, yaw) == pytest.approx((-y, x, 1.0 if spin == "CCW" else -1.0))


def test_a_roll_command_raises_the_left_motors_3_and_2():
    """FLU roll + (left side up) is FRD roll + (right wing down): the left motors, front-left 3 and
    rear-left 2, speed up. FLU pitch + is nose down (FRD pitch −): the rear motors 2 and 4 speed up.
    FLU yaw + is nose left (FRD yaw −): the clockwise rotors 3 and 4, whose drag turns the body
    anticlockwise, speed up."""
    ap = Px4StandIn(CFG, params=PARAMS)
    base = ap.actuators(ActuatorSetpoint(np.zeros(3), 0.4))
    np.testing.assert_allclose(base, 0.4)
    for torque, up in (((0.1, 0, 0), [2, 3]), ((0, 0.1, 0), [2, 4]), ((0, 0, 0.1), [3, 4])):
        out = ap.actuators(ActuatorSetpoint(np.array(torque), 0.4))
        raised = sorted(int(i) + 1 for i in np.nonzero(out > 0.4 + 1e-9)[0])
        lowered = sorted(int(i) + 1 for i in np.nonzero(out < 0.4 - 1e-9)[0])
        assert raised == up and lowered == sorted(set([1, 2, 3, 4]) - set(up)), torque


def test_unit_controls_are_the_companions_full_scales_on_a_nominal_vehicle():
    """companion/core/control/allocation.py assumes a unit control means 4 f_max of collective,
    2 L f_max of roll or pitch and 4 k f_max of yaw torque: PX4's table gives exactly that."""
    ap = Px4StandIn(CFG, params=PARAMS)
    torque_norm = np.array([0.05, -0.02, 0.1])
    thrust, torque = wrench(ap.actuators(ActuatorSetpoint(torque_norm, 0.4)))
    assert thrust == pytest.approx(4 * F_MAX_N * 0.4, rel=1e-6)
    full_scale = np.array([2 * ARM_M * F_MAX_N, 2 * ARM_M * F_MAX_N, 4 * K_YAW_M * F_MAX_N])
    np.testing.assert_allclose(torque, torque_norm * full_scale, rtol=1e-5)
    assert not ap.mixer_saturated


def test_desaturation_keeps_roll_and_pitch_over_yaw_and_never_adds_thrust():
    ap = Px4StandIn(CFG, params=PARAMS)
    full_scale = np.array([2 * ARM_M * F_MAX_N, 2 * ARM_M * F_MAX_N, 4 * K_YAW_M * F_MAX_N])
    # roll fits, yaw on top drives two motors below zero: yaw gives way, roll is delivered in full
    demand = np.array([0.3, 0.0, -0.6])
    out = ap.actuators(ActuatorSetpoint(demand, 0.3))
    assert out.min() >= 0.0 and out.max() <= 1.0
    thrust, torque = wrench(out)
    np.testing.assert_allclose(torque[:2], demand[:2] * full_scale[:2], rtol=1e-5, atol=1e-9)
    assert 0.0 < torque[2] / (demand[2] * full_scale[2]) < 0.5  # (0.088 of the 0.6 asked)
    # near full thrust the collective is reduced so that the roll fits under 1
    out = ap.actuators(ActuatorSetpoint(np.array([0.4, 0.0, 0.0]), 0.95))
    thrust, torque = wrench(out)
    assert torque[0] == pytest.approx(0.4 * full_scale[0], rel=1e-5) and thrust < 4 * F_MAX_N * 0.95
    # near zero thrust air mode is off: roll is cut down, the collective is never raised for it
    out = ap.actuators(ActuatorSetpoint(np.array([0.5, 0.0, 0.0]), 0.05))
    thrust, torque = wrench(out)
    assert thrust <= 4 * F_MAX_N * 0.05 + 1e-9 and 0.0 < torque[0] < 0.5 * full_scale[0]
    assert ap.saturation_positive[0] and not ap.saturation_negative[0]  # roll + would lower a motor at 0


def test_a_batch_mixes_each_trial_as_one():
    demands = [(np.array([0.05, -0.02, 0.1]), 0.4), (np.array([0.3, -0.2, 0.8]), 0.5), (np.array([0.5, 0, 0]), 0.05)]
    batch = Px4StandIn(CFG, batch_shape=(3,), params=PARAMS)
    out = batch.actuators(ActuatorSetpoint(np.array([d for d, _ in demands]), np.array([t for _, t in demands])))
    for k, (torque, thrust) in enumerate(demands):
        np.testing.assert_allclose(out[k], Px4StandIn(CFG, params=PARAMS).actuators(ActuatorSetpoint(torque, thrust)),
                                   atol=1e-12)


# --- PX4's default gains ------------------------------------------------------------------------------

def _demand(trial: int, k: int) -> Demand:
    """Trial ``trial``'s demand at period ``k``: each trial changes its way in at its own times."""
    tilt = frames.euler_zyx_to_quat(np.array([0.1 * math.sin(0.05 * k + trial), -0.05, 0.3 * trial]))
    attitude = Demand(DemandKind.ATTITUDE, attitude=AttitudeSetpoint(tilt, 0.4 + 0.01 * trial))
    hold = Demand(DemandKind.POSITION, pos_sp_enu_m=np.array([0.2 * trial, -0.1, 1.0]), yaw_sp_rad=0.2 * trial,
                  vel_sp_enu_m_s=np.array([0.0, 0.0, -0.7 if trial == 2 else 0.0]), reset_position=k in (0, 40, 60))
    torque = Demand(DemandKind.ACTUATORS, actuators=ActuatorSetpoint(np.array([0.02 * math.sin(0.1 * k), 0.3, -0.01]), 0.45))
    script = {0: (attitude, hold, hold, attitude), 1: (torque, torque, attitude, torque), 2: (hold, hold, hold, hold),
              3: (Demand(DemandKind.OFF), attitude, hold, Demand(DemandKind.OFF))}[trial]
    return script[min(k // 20, 3)] if k < 40 else script[2 if k < 60 else 3]


def test_a_batch_of_autopilots_follows_each_trials_own_demands():
    """Four trials, each changing between attitude, position, torque mode and off at its own
    ticks: every trial's outputs and integrators are those of its own autopilot, its position
    controller reset when its position mode begins."""
    n = 4
    batch = Px4StandIn(CFG, batch_shape=(n,))
    singles = [Px4StandIn(CFG) for _ in range(n)]
    kinds_seen = set()
    for k in range(80):
        q = frames.euler_zyx_to_quat(np.array([[0.05 * math.cos(0.07 * k + i), 0.02 * i, 0.1 * i] for i in range(n)]))
        rates = np.array([[0.1 * math.sin(0.2 * k), -0.05 * i, 0.02] for i in range(n)])
        accel = np.array([[0.5, -0.2 * i, 0.0] for i in range(n)])
        pos = np.array([[0.01 * k, 0.1 * i, 0.9] for i in range(n)])
        vel = np.array([[0.1, -0.02 * k, 0.05 * i] for i in range(n)])
        landed = np.array([k < 5, False, False, k > 70])
        demands = [_demand(i, k) for i in range(n)]
        kinds_seen.update(d.kind for d in demands)
        out = batch.drive(0.004, Demand.stack(demands, (n,)), q, rates, accel, landed, pos, vel)
        for i, single in enumerate(singles):
            mine = single.drive(0.004, demands[i], q[i], rates[i], accel[i], bool(landed[i]), pos[i], vel[i])
            np.testing.assert_allclose(out[i], mine, rtol=0.0, atol=1e-12)
            np.testing.assert_allclose([v[i] for v in batch.rate_integral], single.rate_integral, rtol=0.0, atol=1e-12)
            np.testing.assert_allclose([v[i] for v in batch.vel_integral], single.vel_integral, rtol=0.0, atol=1e-12)
            assert [bool(v[i]) for v in batch.saturation_positive + batch.saturation_negative] == \
                [bool(v) for v in single.saturation_positive + single.saturation_negative]
    assert kinds_seen == set(DemandKind)


def test_first_step_responses_carry_px4s_attitude_and_rate_gains():
    """First step from rest, integrators empty: torque = MC_*RATE_P · rate setpoint, the rate
    setpoint MC_*_P · 2 sin(error/2) (yaw: scaled by MC_YAW_WEIGHT, MC_YAW_P divided by it), the
    D term −MC_*RATE_D · angular acceleration."""
    full_scale = np.array([2 * ARM_M * F_MAX_N, 2 * ARM_M * F_MAX_N, 4 * K_YAW_M * F_MAX_N])
    small = 0.01
    for axis in range(3):
        ap = Px4StandIn(CFG, params=PARAMS)
        rpy = np.zeros(3)
        rpy[axis] = small
        out = ap.attitude(0.004, AttitudeSetpoint(frames.euler_zyx_to_quat(rpy), 0.4), LEVEL, np.zeros(3), np.zeros(3))
        _, torque = wrench(out)
        if axis < 2:
            rate_sp = MC_ATT_P[axis] * 2 * math.sin(small / 2)
        else:
            rate_sp = MC_ATT_P[2] / MC_YAW_WEIGHT * 2 * math.sin(MC_YAW_WEIGHT * small / 2)
        assert torque[axis] == pytest.approx(MC_RATE_P[axis] * rate_sp * full_scale[axis], rel=1e-5)
        assert np.abs(np.delete(torque, axis)).max() < 1e-9 * full_scale.max()
    # D on the measured angular acceleration, opposing it
    ap = Px4StandIn(CFG, params=PARAMS)
    _, torque = wrench(ap.attitude(0.004, AttitudeSetpoint(LEVEL, 0.4), LEVEL, np.zeros(3), np.array([10.0, 0, 0])))
    assert torque[0] == pytest.approx(-MC_RATE_D[0] * 10.0 * full_scale[0], rel=1e-5)
    # a large error is limited to MC_ROLLRATE_MAX; the integrator then takes I·e·dt, reduced by (1 − (e/400°/s)²)
    ap = Px4StandIn(CFG, params=PARAMS)
    far = AttitudeSetpoint(frames.euler_zyx_to_quat(np.array([1.2, 0, 0])), 0.55)  # room for the full roll
    _, torque = wrench(ap.attitude(0.004, far, LEVEL, np.zeros(3), np.zeros(3)))
    limit = MC_RATE_MAX_RAD_S[0]
    assert torque[0] == pytest.approx(MC_RATE_P[0] * limit * full_scale[0], rel=1e-5)
    assert ap.rate_integral[0] == pytest.approx((1 - (220 / 400) ** 2) * MC_RATE_I[0] * limit * 0.004)


def test_first_step_of_position_control_carries_px4s_mpc_gains():
    """An offset dz: the collective is MPC_THR_HOVER (1 + MPC_Z_VEL_P_ACC · MPC_Z_P · dz / g); an
    offset dx: the horizontal acceleration is MPC_XY_VEL_P_ACC · MPC_XY_P · dx, i.e. a collective of
    hover · √(1 + (a/g)²), and the integrator takes MPC_XY_VEL_I_ACC · MPC_XY_P · dx · dt."""
    ap = Px4StandIn(CFG, params=PARAMS)
    out = ap.position_hold(0.004, [0, 0, 0.1], np.zeros(3), 0.0, np.zeros(3), np.zeros(3), LEVEL, np.zeros(3),
                           np.zeros(3))
    assert out.mean() == pytest.approx(HOVER * (1 + MPC_Z_VEL_P_ACC * MPC_Z_P * 0.1 / G), rel=1e-9)
    ap = Px4StandIn(CFG, params=PARAMS)
    out = ap.position_hold(0.004, [0.2, 0, 0], np.zeros(3), 0.0, np.zeros(3), np.zeros(3), LEVEL, np.zeros(3),
                           np.zeros(3))
    accel = MPC_XY_VEL_P_ACC * MPC_XY_P * 0.2
    assert out.mean() == pytest.approx(HOVER * math.hypot(1.0, accel / G), rel=1e-9)
    assert ap.vel_integral[0] == pytest.approx(MPC_XY_VEL_I_ACC * MPC_XY_P * 0.2 * 0.004)
    # toward +x (east, the nose): pitch nose down, the rear motors 2 and 4 work harder
    assert out[1] > out[0] and out[3] > out[2]


def test_rate_integrator_holds_while_the_mixer_saturates_and_while_landed():
    ap = Px4StandIn(CFG, params=PARAMS)
    sp = AttitudeSetpoint(frames.euler_zyx_to_quat(np.array([1.0, 0, 0])), 0.02)  # almost no thrust to roll with
    ap.attitude(0.004, sp, LEVEL, np.zeros(3), np.zeros(3))
    assert ap.saturation_positive[0]
    held = ap.rate_integral[0]
    for _ in range(50):
        ap.attitude(0.004, sp, LEVEL, np.zeros(3), np.zeros(3))
    assert ap.rate_integral[0] == held
    ap = Px4StandIn(CFG, params=PARAMS)
    small = AttitudeSetpoint(frames.euler_zyx_to_quat(np.array([0.05, 0, 0])), 0.4)
    for _ in range(50):
        ap.attitude(0.004, small, LEVEL, np.zeros(3), np.zeros(3), landed=True)
    assert ap.rate_integral == [0.0, 0.0, 0.0]


# --- closed loops: a rigid quadrotor, the stand-in on its own estimator ----------------------------

class RigidQuad:
    """p, v (ENU), q (FLU in ENU), ω (FLU); rotors from motor outputs with the configured lag."""

    def __init__(self, pos=(0.0, 0.0, 1.0), q=LEVEL):
        self.pos, self.vel = np.array(pos, float), np.zeros(3)
        self.q, self.omega = np.array(q, float), np.zeros(3)
        self.rotor_n = np.full(4, MASS_KG * G / 4)
        self.thrust_n = MASS_KG * G

    def step(self, motor_outputs, dt=0.001):
        target = np.clip(motor_outputs, 0.0, 1.0) * F_MAX_N
        self.rotor_n += (target - self.rotor_n) * (1.0 - math.exp(-dt / CFG.rotors.time_constant_s))
        self.thrust_n, torque = wrench(self.rotor_n / F_MAX_N)
        axis = frames.quat_to_rotmat(self.q)[:, 2]
        self.vel += dt * (axis * self.thrust_n / MASS_KG - [0, 0, G])
        self.pos += dt * self.vel
        self.omega += dt * (torque - np.cross(self.omega, INERTIA * self.omega)) / INERTIA
        self.q = frames.quat_normalize(self.q + 0.5 * dt * frames.quat_multiply(self.q, np.r_[0.0, self.omega]))

    @property
    def rpy(self):
        return frames.quat_to_euler_zyx(self.q)


class Rig:
    """The quadrotor at 1 kHz; its IMU at 250 Hz (the configured noise, a turn-on bias); vision poses
    at 50 Hz (mocap noise) reaching the estimator EKF2_EV_DELAY after capture; the stand-in at 250 Hz
    on the estimator's outputs only."""

    def __init__(self, quad: RigidQuad, seed=0, pose_delay_s=EV_DELAY_S):
        self.quad, self.rng = quad, np.random.default_rng(seed)
        self.ap = Px4StandIn(CFG, params=PARAMS)
        self.est = Px4Estimator(250.0)
        imu, mocap = CFG.sim.imu, CFG.sim.mocap
        self.gyro_bias = self.rng.normal(0.0, imu.gyro_bias_rad_s, 3)
        self.accel_bias = self.rng.normal(0.0, imu.accel_bias_m_s2, 3)
        self.imu_cfg, self.mocap_cfg, self.pose_delay_s = imu, mocap, pose_delay_s
        self.inbox: deque[tuple[float, PoseSample]] = deque()
        self.step_k, self.t_s = 0, 0.0

    def fly(self, seconds, command):
        """``command(rig)`` → motor outputs, every 4 ms; returns the true (rpy, position) at each ms."""
        rpy, pos = [], []
        u = np.full(4, HOVER)
        for _ in range(int(round(seconds / 0.001))):
            if self.step_k % 4 == 0:
                u = command(self)
            self.quad.step(u)
            self.step_k += 1
            self.t_s = self.step_k * 0.001
            if self.step_k % 4 == 0:
                self._imu()
            if self.step_k % 20 == 0:
                self._capture()
            while self.inbox and self.inbox[0][0] <= self.t_s + 1e-9:
                arrival, pose = self.inbox.popleft()
                self.est.vision(pose, arrival, EV_DELAY_S)
            rpy.append(self.quad.rpy)
            pos.append(self.quad.pos.copy())
        return np.array(rpy), np.array(pos)

    def _imu(self):
        q, imu = self.quad, self.imu_cfg
        gyro = q.omega + self.gyro_bias + self.rng.normal(0.0, imu.gyro_noise_rad_s, 3)
        specific_force = np.array([0.0, 0.0, q.thrust_n / MASS_KG])
        accel = specific_force + self.accel_bias + self.rng.normal(0.0, imu.accel_noise_m_s2, 3)
        self.est.imu(ImuSample(self.t_s, gyro, accel))

    def _capture(self):
        m = self.mocap_cfg
        noise = frames.quat_from_small_rotation(self.rng.normal(0.0, m.att_noise_rad, 3))
        pose = PoseSample(self.t_s, self.quad.pos + self.rng.normal(0.0, m.pos_noise_m, 3),
                          frames.quat_multiply(self.quad.q, noise))
        self.inbox.append((self.t_s + self.pose_delay_s, pose))

    # what the commander passes: the estimate
    def attitude(self, sp):
        e = self.est
        return self.ap.attitude(0.004, sp, e.q_wxyz, e.rates_flu_rad_s, e.angular_accel_flu_rad_s2)

    def hold(self, target, vel_sp=np.zeros(3), yaw=0.0):
        e = self.est
        return self.ap.position_hold(0.004, target, vel_sp, yaw, e.pos_enu_m, e.vel_enu_m_s, e.q_wxyz,
                                     e.rates_flu_rad_s, e.angular_accel_flu_rad_s2)


def hovering_rig(seed=0) -> Rig:
    """Two seconds of PX4's own HOLD first, so that the estimator has aligned and learnt its biases."""
    rig = Rig(RigidQuad(), seed=seed)
    rig.fly(2.0, lambda r: r.hold(np.array([0.0, 0.0, 1.0])))
    return rig


def test_roll_step_settles_on_the_estimate():
    rig = hovering_rig()
    sp = AttitudeSetpoint(frames.euler_zyx_to_quat(np.array([0.3, 0, 0])), HOVER)
    rpy, _ = rig.fly(1.0, lambda r: r.attitude(sp))
    roll = rpy[:, 0]
    assert np.argmax(roll > 0.27) * 0.001 < 0.4  # 90 % of the step (MC_ROLL_P = 6.5 s⁻¹; measured 0.29 s)
    assert roll.max() < 0.3 * 1.05  # (measured: no overshoot)
    assert np.abs(roll[-300:] - 0.3).max() < 0.01
    assert np.abs(rpy[:, 2]).max() < 0.01  # no yaw coupling


def test_yaw_step_is_slow_but_settles():
    rig = hovering_rig()
    sp = AttitudeSetpoint(frames.euler_zyx_to_quat(np.array([0, 0, 0.3])), HOVER)
    rpy, _ = rig.fly(4.0, lambda r: r.attitude(sp))
    yaw = rpy[:, 2]
    # MC_YAW_P 2.8 s⁻¹ over a rate loop of MC_YAWRATE_P · 1.2 N·m / 0.08 kg·m² ≈ 3 s⁻¹: underdamped
    # (measured: 90 % at 0.67 s, 23 % overshoot, within 4 mrad from 3 s)
    assert 0.3 < np.argmax(yaw > 0.27) * 0.001 < 1.5
    assert yaw.max() < 0.3 * 1.35
    assert np.abs(yaw[-1000:] - 0.3).max() < 0.01


def test_position_hold_recovers_an_offset_and_land_descends_at_mpc_land_speed():
    rig = Rig(RigidQuad(pos=(0.5, -0.3, 0.8)))
    hold_at = np.array([0.0, 0.0, 1.0])
    _, pos = rig.fly(8.0, lambda r: r.hold(hold_at))
    err = np.linalg.norm(pos - hold_at, axis=-1)
    assert err[-1000:].max() < 0.02  # PX4's soft default MPC gains (measured 21 mm at 5 s, 5 mm at 7–8 s)
    assert pos[:, 0].min() > -0.1  # overshoot below 0.1 m on the 0.5 m offset (measured 6.5 cm)

    def land(r):  # as the commander flies LAND: hold x, y; z at its estimate, descending at MPC_LAND_SPEED
        target = hold_at.copy()
        target[2] = r.est.pos_enu_m[2]
        return r.hold(target, np.array([0.0, 0.0, -PARAMS["MPC_LAND_SPEED"]]))

    _, pos = rig.fly(2.0, land)
    sink_rate = (pos[-1, 2] - pos[-501, 2]) / 0.5
    # (measured 0.75 m/s: the velocity PI, P 4 and I 2 s⁻¹, answers the setpoint's step with 9 %
    # overshoot at 1 s and settles in its 1.7 s mode; PX4's own trajectory generator would ramp it)
    assert sink_rate == pytest.approx(-PARAMS["MPC_LAND_SPEED"], abs=0.07)
    assert np.linalg.norm(pos[:, 0:2] - hold_at[0:2], axis=-1).max() < 0.03


# --- nothing in sim/ imports the companion's brain ---------------------------------------------------

FORBIDDEN = ("companion.core.control", "companion.core.estimation", "companion.core.safety", "companion.runtime.session")
BASE_MODULES = {"companion", "companion.frames", "companion.types", "companion.config", "companion.validation",
                "companion.errors"}
FIRST_PARTY = ("companion", "sim", "missions", "drivers")


def _module_file(name: str) -> Path | None:
    path = REPO.joinpath(*name.split("."))
    for candidate in (path.with_suffix(".py"), path / "__init__.py"):
        if candidate.is_file():
            return candidate
    return None


def _imports(name: str) -> set[str]:
    """Every module ``name`` imports anywhere in its source (top level or inside a function),
    first-party ones resolved to module names; ``from a import b`` counts ``a.b`` if it is a module."""
    path = _module_file(name)
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                parts = package.split(".")
                base = ".".join(parts[:len(parts) - node.level + 1] + ([base] if base else []))
            found.add(base)
            found.update(f"{base}.{alias.name}" for alias in node.names if _module_file(f"{base}.{alias.name}"))
    return {m for m in found if m.split(".")[0] in FIRST_PARTY and _module_file(m)}


def _reach(start: str) -> dict[str, list[str]]:
    """The first-party modules ``start`` reaches through imports, each with a path to it."""
    paths, todo = {start: [start]}, [start]
    while todo:
        current = todo.pop()
        parents = [".".join(current.split(".")[:k]) for k in range(1, current.count(".") + 1)]
        for nxt in sorted(_imports(current) | set(parents)):
            if nxt not in paths:
                paths[nxt] = paths[current] + [nxt]
                todo.append(nxt)
    return paths


SIM_MODULES = sorted(".".join(p.relative_to(REPO).with_suffix("").parts).removesuffix(".__init__")
                     for p in (REPO / "sim").rglob("*.py"))
@pytest.mark.parametrize("module", SIM_MODULES)
def test_no_sim_module_reaches_the_companions_brain(module):
    reached = _reach(module)
    bad = {m: " → ".join(path) for m, path in reached.items() if m.startswith(FORBIDDEN)}
    assert not bad, bad


def test_the_px4_stand_in_imports_only_companions_base_modules():
    assert len(SIM_MODULES) > 10 and "sim.autopilot" in SIM_MODULES
    for module in ("sim.autopilot", "sim.px4_estimator"):
        companion = {m for m in _imports(module) if m.split(".")[0] == "companion"}
        assert companion <= BASE_MODULES, (module, companion - BASE_MODULES)
