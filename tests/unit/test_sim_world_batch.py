"""A world of a batch of trials (sim/world.py): each trial, with its own vehicle, draught, mocap
latency and dropouts, arming and mode changes at its own times, flies as that trial's own world."""

from __future__ import annotations

import asyncio

import numpy as np
import pytest

from companion import frames
from companion.config import load_vehicle, with_changes
from companion.errors import ConfigError, InputRejected
from companion.types import AttitudeSetpoint, FlightMode, JointMode
from sim.gripper import SceneObject
from sim.plant import Scene
from sim.trials import draw_trial, trial_world, trials_world
from sim.devices import BatchLockstep
from sim.world import SimWorld

CFG = load_vehicle()
SCENE = Scene(objects=(SceneObject(kind="lying", centre_enu_m=(1.5, 0.0, 0.03), radius_m=0.03, length_m=0.12,
                                   mass_kg=0.2),))
TICK_S = 0.01
ARM_S = (0.5, 0.57, 0.5)  # each trial arms at its own time
HOLD_S, LAND_S, END_S = 2.4, 3.2, 4.5


def companion_tick(lane, trial: int, t: float, last_frame: dict) -> None:
    """What a companion does with one trial's world at a 100 Hz tick: forward each new mocap frame,
    arm, stream attitude setpoints, enter offboard, then ask for HOLD and LAND."""
    c = lane.commander
    pose = lane.mocap()
    if pose is not None and pose.frame_number != last_frame.get(trial):
        last_frame[trial] = pose.frame_number
        c.external_pose(pose)
    arm = ARM_S[trial]
    if abs(t - arm) < 1e-9:
        c.arm()
    if arm < t < HOLD_S:
        thrust = 0.0 if t < arm + 0.1 else 0.47 + 0.01 * trial if t < arm + 1.0 else 0.4
        yaw = 0.1 * trial
        c.offboard_setpoint(AttitudeSetpoint(frames.euler_zyx_to_quat(np.array([0.02, -0.01, yaw])), thrust))
    if abs(t - (arm + 0.05)) < 1e-9:
        c.set_mode(FlightMode.OFFBOARD)
    if abs(t - HOLD_S) < 1e-9:
        c.set_mode(FlightMode.HOLD)
    if abs(t - LAND_S) < 1e-9:
        c.land()
    if abs(t - 1.0) < 1e-9:
        lane.set_joint_goal(JointMode.POSITION, np.array([0.1 * trial, 1.5]))
        lane.set_spool_duty(0.3 if trial == 2 else 0.0)


def test_each_trial_of_a_batch_world_flies_as_its_own_world():
    conds = [draw_trial(CFG, SCENE, seed, window_s=(0.0, 2.0)) for seed in (4, 5, 6)]
    batch = trials_world(CFG, SCENE, conds)
    singles = [trial_world(CFG, SCENE, c) for c in conds]
    frames_seen: dict = {}
    single_frames = [dict() for _ in conds]
    for k in range(1, int(round(END_S / TICK_S)) + 1):
        t = k * TICK_S
        batch.step_to(t)
        for i, world in enumerate(singles):
            world.step_to(t)
            companion_tick(batch.lane(i), i, t, frames_seen)
            companion_tick(world.lane(), i, t, single_frames[i])
            mine, theirs = batch.lane(i), world.lane()
            assert mine.commander.mode is theirs.commander.mode and mine.commander.armed == theirs.commander.armed
            np.testing.assert_allclose(batch.plant.chi[i], world.plant.chi, rtol=0.0, atol=1e-9)
            pose, pose_single = mine.mocap(), theirs.mocap()
            assert (pose is None) == (pose_single is None)
            if pose is not None:
                assert pose.frame_number == pose_single.frame_number
    for i, world in enumerate(singles):
        tel, tel_single = batch.lane(i).telemetry(), world.telemetry()
        np.testing.assert_allclose(tel.q_wxyz, tel_single.q_wxyz, rtol=0.0, atol=1e-9)
        assert tel.in_air == tel_single.in_air and tel.armed == tel_single.armed
        assert batch.commanders[i].events == world.commander.events
        np.testing.assert_allclose(batch.estimator.pos_enu_m[i], world.estimator.pos_enu_m, rtol=0.0, atol=1e-9)
        assert batch.lane(i).joint_state().alpha_rad.tolist() == world.joint_state().alpha_rad.tolist()
        assert batch.lane(i).spool_state().spool_angle_rad == pytest.approx(world.spool_state().spool_angle_rad, abs=1e-12)
    events = [[what for _, what in world.commander.events] for world in singles]
    assert all("armed" in e and "mode offboard -> hold" in e and "mode hold -> land" in e for e in events)
    assert max(batch.plant.chi[:, 2]) > 0.8  # they flew
    assert list(batch.mocap_sensor.frames_lost) == [w.mocap_sensor.frames_lost for w in singles]


def test_a_batch_world_says_what_it_shares_and_what_it_does_not():
    batch = SimWorld(CFG, Scene(), seed=3, batch_shape=(2,))
    with pytest.raises(ConfigError, match="commanders"):
        batch.commander
    for reading in (batch.lane, batch.telemetry, batch.mocap):  # a batch has no one trial's world to read
        with pytest.raises(ConfigError, match="lanes"):
            reading()
    with pytest.raises(ConfigError, match="one per trial"):
        SimWorld([CFG, CFG, CFG], Scene(), batch_shape=(2,))
    noisy = with_changes(CFG, sim=with_changes(CFG.sim, imu=with_changes(CFG.sim.imu, gyro_noise_rad_s=0.03)))
    with pytest.raises(ConfigError, match=r"cfg\[1\] differs .* sim.wind and sim.mocap"):
        SimWorld([CFG, noisy], Scene(), batch_shape=(2,))


def test_a_lane_refuses_a_bad_command_at_once_and_keeps_the_last_good_one():
    batch = SimWorld(CFG, Scene(), seed=3, batch_shape=(2,))
    before = [v.copy() for v in batch.joint_goal]
    with pytest.raises(InputRejected, match=r"shape \(3,\)"):
        batch.lane(0).set_joint_goal(JointMode.CURRENT, np.zeros(3))
    with pytest.raises(InputRejected, match="joint goal"):
        batch.lane(0).set_joint_goal(JointMode.CURRENT, np.array([0.0, np.nan]))
    with pytest.raises(InputRejected, match="spool duty"):
        batch.lane(1).set_spool_duty(float("nan"))
    assert all(np.array_equal(a, b) for a, b in zip(batch.joint_goal, before))
    batch.step_to(0.05)  # the world goes on
    assert batch.t_s == pytest.approx(0.05)


def test_the_lockstep_keeps_each_trials_clock_as_its_own_world_would():
    """Trials sleeping to deadlines of their own: each wakes at the physics step its own world's
    lockstep clock would reach; a finished trial holds no one up; a world that cannot step raises
    in every trial still waiting."""
    batch = SimWorld(CFG, Scene(), seed=3, batch_shape=(3,))
    lockstep = BatchLockstep(batch)
    periods = (0.01, 0.0137, 0.005)
    woke: dict[int, list[tuple[float, float]]] = {0: [], 1: [], 2: []}  # (deadline, woken at)

    async def trial(k: int, until_s: float) -> None:
        clock = lockstep.clock(k)
        try:
            while clock.now_s() < until_s:
                deadline = clock.now_s() + periods[k]
                await clock.sleep_until(deadline)
                woke[k].append((deadline, clock.now_s()))
        finally:
            lockstep.finished(k)

    async def main():
        await asyncio.gather(trial(0, 0.2), trial(1, 0.2), trial(2, 0.05))

    asyncio.run(main())
    dt = batch.physics_dt_s
    for k, wakes in woke.items():
        assert wakes and all(abs(t - round(deadline / dt) * dt) < 1e-9 for deadline, t in wakes), k
    assert woke[2][-1][1] < 0.06 and woke[0][-1][1] >= 0.2  # the short trial left; the others went on

    broken = SimWorld(CFG, Scene(), seed=3, batch_shape=(2,))
    broken.plant._q[0][1] = np.nan  # trial 1's state is lost: the world can step no trial on
    failing = BatchLockstep(broken)

    async def sleeper(k: int):
        try:
            await failing.clock(k).sleep_until(0.01)
        except InputRejected as exc:
            return exc
        finally:
            failing.finished(k)

    async def both():
        return await asyncio.gather(sleeper(0), sleeper(1))

    errors = asyncio.run(both())
    assert all(isinstance(e, InputRejected) for e in errors) and failing.failure is errors[0]


def test_the_trials_of_a_batch_world_drive_their_joints_each_in_its_own_mode():
    batch = SimWorld(CFG, Scene(), seed=[7, 8], batch_shape=(2,))
    singles = [SimWorld(CFG, Scene(), seed=seed) for seed in (7, 8)]
    goals = [(JointMode.CURRENT, np.array([0.2, -0.1])), (JointMode.POSITION, np.array([0.3, 1.2]))]
    for i, (mode, goal) in enumerate(goals):
        batch.lane(i).set_joint_goal(mode, goal)
        singles[i].set_joint_goal(mode, goal)
    batch.step_to(0.3)
    for i, world in enumerate(singles):
        world.step_to(0.3)
        mine, theirs = batch.lane(i).joint_state(), world.joint_state()
        np.testing.assert_allclose(mine.current_a, theirs.current_a, rtol=0.0, atol=1e-12)
        np.testing.assert_allclose(batch.plant.chi[i], world.plant.chi, rtol=0.0, atol=1e-12)
    assert batch.lane(0).joint_state().current_a[0] == pytest.approx(0.2, abs=1e-9)  # current mode holds its current
