"""The in-process ``sim`` devices pass the same contract suites as the real drivers.

Time is the world's: each rig advances through a :class:`LockstepClock`, and the truth the
checks compare against is read from the plant.
"""

from __future__ import annotations

import asyncio
from contextlib import asynccontextmanager

import numpy as np
import pytest

from companion.config import load_vehicle, with_changes
from companion.types import Chi, JointState, PoseSample
from sim.devices import LockstepClock, SimArm, SimFlightLink, SimPoseSource, SimSpool
from sim.plant import Scene
from sim.world import SimWorld
from tests.contract.arm_contract import ARM_CHECKS, ArmRig
from tests.contract.flight_link_contract import FLIGHT_LINK_CHECKS, LinkUnderTest
from tests.contract.pose_source_contract import PoseSourceContract, PoseSourceRig
from tests.contract.runner import run_check
from tests.contract.spool_contract import SPOOL_CHECKS, SpoolRig

pytestmark = pytest.mark.timeout(30)

CFG = load_vehicle()
SEED = 11


def lockstep_advance(clock: LockstepClock):
    async def advance(duration_s: float) -> None:
        await clock.sleep_until(clock.now_s() + duration_s)
    return advance


# --- PoseSource ----------------------------------------------------------------------------------

async def sim_pose_rig() -> PoseSourceRig:
    """Until ``begin_tracking`` every mocap frame is lost (the body is not tracked); from then on
    the sensor runs with the vehicle's configured dropout rate."""
    untracked = with_changes(CFG.sim.mocap, dropout_prob=1.0)
    world = SimWorld(with_changes(CFG, sim=with_changes(CFG.sim, mocap=untracked)), Scene(), seed=SEED)

    def begin_tracking() -> None:
        world.mocap_sensor.configure(CFG.sim.mocap)

    async def close() -> None:
        return None

    return PoseSourceRig(source=SimPoseSource(world), begin_tracking=begin_tracking,
                         advance=lockstep_advance(LockstepClock(world)), close=close)


class TestSimPoseSourceContract(PoseSourceContract):
    @pytest.fixture
    def rig_factory(self):
        return sim_pose_rig


# --- FlightLink ----------------------------------------------------------------------------------

@asynccontextmanager
async def sim_link(params=None, vehicle_present=True):
    world = SimWorld(CFG, Scene(), seed=SEED, px4_params=params)
    clock = LockstepClock(world)
    link = SimFlightLink(world, autopilot_present=vehicle_present)

    def pose() -> PoseSample:
        pos, q = world.true_pose()
        return PoseSample(t_s=world.t_s, pos_enu_m=pos, q_wxyz=q)

    try:
        yield LinkUnderTest(link=link, pose=pose, advance=lockstep_advance(clock),
                            hover_thrust_norm=CFG.control.hover_thrust_norm)
    finally:
        await link.close()


@pytest.mark.parametrize("check", FLIGHT_LINK_CHECKS, ids=lambda c: c.__name__)
def test_flight_link_contract(check):
    asyncio.run(check(sim_link))


# --- ArmActuator ---------------------------------------------------------------------------------

def arm_rig_factory(mode: str):
    @asynccontextmanager
    async def factory():
        cfg = with_changes(CFG, joints=with_changes(CFG.joints, mode=mode))
        world = SimWorld(cfg, Scene(start_alpha_rad=(0.2, 1.0)), seed=SEED)
        plant = world.plant

        def truth() -> JointState:
            return JointState(t_s=plant.t_s, alpha_rad=plant.chi[Chi.ALPHA].copy(), dalpha_rad_s=plant.dchi[Chi.ALPHA].copy(),
                              current_a=np.asarray(plant.joint_current_a, dtype=float).copy())

        def applied_goal():
            goal_mode, goal = world.joint_goal
            return goal_mode, goal.copy()

        arm = SimArm(world)
        await arm.start()
        try:
            yield ArmRig(arm=arm, joints=cfg.joints, truth=truth, applied_goal=applied_goal,
                         advance=lockstep_advance(LockstepClock(world)))
        finally:
            await arm.close()
    return factory


@pytest.mark.parametrize("mode", ["current", "position"])
@pytest.mark.parametrize("check", ARM_CHECKS, ids=lambda c: c.__name__)
def test_arm_contract(check, mode):
    run_check(check, arm_rig_factory(mode))


# --- SpoolMotor ----------------------------------------------------------------------------------

@asynccontextmanager
async def sim_spool_rig():
    world = SimWorld(CFG, Scene(), seed=SEED)
    spool = SimSpool(world)
    await spool.start()
    try:
        yield SpoolRig(spool=spool, truth=world.spool_state, applied_duty=lambda: world.spool_state().duty,
                       has_encoder=True, advance=lockstep_advance(LockstepClock(world)))
    finally:
        await spool.close()


@pytest.mark.parametrize("check", SPOOL_CHECKS, ids=lambda c: c.__name__)
def test_spool_contract(check):
    run_check(check, sim_spool_rig)
