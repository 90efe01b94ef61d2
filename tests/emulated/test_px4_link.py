"""The real MAVSDK flight link against the PX4 emulator, over UDP on 127.0.0.1.

Covered here: the FlightLink contract; the exact fields on the wire (attitude quaternion,
thrust and type_mask; actuator controls; ODOMETRY frame, covariance and rate); telemetry
arriving in ENU/FLU; hold, re-entry into offboard and kill; the stall guard, tested by blocking
the event loop on purpose; and a controller flying the emulated vehicle through the link.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import math
import re
import socket
import time

import numpy as np
import pytest

from companion import frames
from companion.config import load_vehicle, with_changes
from companion.core.control import make_controller
from companion.core.control.allocation import to_attitude_setpoint
from companion.errors import ConfigError, DeviceError, PreflightError
from companion.core.estimation import StateEstimator
from companion.runtime.loop import WallClock
from companion.preflight import link_age_s
from companion.types import ActuatorSetpoint, AttitudeSetpoint, FlightMode, JointMode, PoseSample
from drivers.mavsdk_link import MavsdkLink, check_url, pose_covariance
from sim.emulators.px4 import DEFAULT_PX4_VERSION, Px4Emulator
from sim.plant import Scene
from sim.world import SimWorld
from tests.contract.flight_link_contract import (FLIGHT_LINK_CHECKS, LinkUnderTest, arm_with_mocap, armed_in_offboard,
                                                 keep_streaming, level_setpoint, started, wait_for)

pytestmark = pytest.mark.timeout(20)

FROM_MAVSDK = (1, 195)  # MAVSDK as a companion computer
SET_ATTITUDE_PAYLOAD_LEN = 39  # MAVLink 2 truncates the all-zero thrust_body extension
# This shared 2-core machine stalls whole processes for ~100 ms now and then, so tests that do
# not stall on purpose use a stall guard that tolerates that; the guard's own test uses 0.3 s.
TOLERANT_STALL_S = 1.0
GUARD_TEST_STALL_S = 0.6  # short enough to test, long enough that a loaded 2-core CI host does not trip it early


def vehicle_config(stall_timeout_s: float = TOLERANT_STALL_S, **control):
    cfg = load_vehicle()
    return with_changes(cfg, loop=with_changes(cfg.loop, stall_timeout_s=stall_timeout_s),
                        control=with_changes(cfg.control, **control))


@contextlib.asynccontextmanager
async def emulated(cfg=None, params=None, px4_version=DEFAULT_PX4_VERSION, scene=None, companion_port=None):
    """(link under test, PX4 emulator, the link's clock) over a fresh world; the link is not started."""
    cfg = cfg or vehicle_config()
    world = SimWorld(cfg, scene or Scene(), seed=3)
    clock = WallClock()
    with Px4Emulator(world, params=params, px4_version=px4_version, companion_port=companion_port) as emulator:
        link = MavsdkLink(cfg, clock, emulator.url)
        h = LinkUnderTest(link=link, pose=lambda: world_pose(world, emulator.world_lock, clock), advance=asyncio.sleep,
                          hover_thrust_norm=cfg.control.hover_thrust_norm)
        try:
            yield h, emulator, clock
        finally:
            await link.close()
    assert emulator.error is None


@contextlib.asynccontextmanager
async def make_emulated(params=None, vehicle_present=True):
    """The contract's factory: an emulated vehicle, or a silent UDP port when absent."""
    if vehicle_present:
        async with emulated(params=params) as (h, _, _):
            yield h
        return
    cfg = vehicle_config()
    clock = WallClock()
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as silent:
        silent.bind(("127.0.0.1", 0))
        link = MavsdkLink(cfg, clock, f"udpout://127.0.0.1:{silent.getsockname()[1]}")
        rest = PoseSample(t_s=0.0, pos_enu_m=np.zeros(3), q_wxyz=np.array([1.0, 0.0, 0.0, 0.0]))
        yield LinkUnderTest(link=link, pose=lambda: rest, advance=asyncio.sleep,
                            hover_thrust_norm=cfg.control.hover_thrust_norm)
        await link.close()


def run(coro):
    return asyncio.run(coro)


@pytest.mark.parametrize("check", FLIGHT_LINK_CHECKS, ids=lambda check: check.__name__)
def test_flight_link_contract(check):
    run(check(make_emulated))


def test_start_timeout_names_the_url_and_the_timeout():
    async def scenario():
        async with make_emulated(vehicle_present=False) as h:
            with pytest.raises(DeviceError) as err:
                await h.link.start(timeout_s=0.3)
            assert h.link.url in str(err.value) and "0.3 s" in str(err.value)

    run(scenario())


def test_connection_urls_are_checked_before_connecting():
    assert check_url("serial:///dev/ttyAMA0:921600") == "serial:///dev/ttyAMA0:921600"
    for bad in ("udp://:14540", "serial:///dev/ttyAMA0", "/dev/ttyAMA0", "tcp://1.2.3.4:5760"):
        with pytest.raises(ConfigError, match="mavlink = "):
            check_url(bad)


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def test_udpin_url_listens_for_the_vehicle():
    port = free_udp_port()

    async def scenario():
        async with emulated(companion_port=port) as (h, emulator, _):
            assert h.link.url == f"udpin://127.0.0.1:{port}"
            await started(h)
            assert h.link.telemetry() is not None and emulator.heartbeats_from_companion > 0

    run(scenario())


async def wait_for_record(records: list, predicate, within_s: float = 2.0):
    for _ in range(round(within_s / 0.01)):
        found = [r for r in records if predicate(r)]
        if found:
            return found[-1]
        await asyncio.sleep(0.01)
    raise AssertionError("the emulator never received the expected message")


def same_rotation(q_a, q_b) -> bool:
    return abs(abs(float(np.dot(q_a, q_b))) - 1.0) < 1e-6


def test_attitude_setpoint_on_the_wire_is_ned_frd_with_thrust_and_mask_7():
    async def scenario():
        async with emulated() as (h, emulator, _):
            await h.link.start(timeout_s=5.0)
            # nose east (ENU yaw 0) is heading 90° in NED
            await h.link.send_setpoint(AttitudeSetpoint(q_wxyz=np.array([1.0, 0.0, 0.0, 0.0]), thrust_norm=0.42))
            sp = await wait_for_record(emulator.setpoints, lambda r: abs(r.thrust - 0.42) < 1e-6)
            assert np.allclose(sp.q_ned_frd, [math.cos(math.pi / 4), 0.0, 0.0, math.sin(math.pi / 4)], atol=1e-6)
            assert sp.type_mask == 7  # body rates ignored; attitude and thrust used
            assert sp.thrust_body == (0.0, 0.0, 0.0)
            assert sp.payload_len == SET_ATTITUDE_PAYLOAD_LEN
            assert sp.source == FROM_MAVSDK

            # roll 10°, pitch 5° (nose down in FLU) at ENU yaw 30° → NED roll 10°, pitch −5°, heading 60°
            q_enu = frames.euler_zyx_to_quat(np.radians([10.0, 5.0, 30.0]))
            await h.link.send_setpoint(AttitudeSetpoint(q_wxyz=q_enu, thrust_norm=0.55))
            sp = await wait_for_record(emulator.setpoints, lambda r: abs(r.thrust - 0.55) < 1e-6)
            assert same_rotation(sp.q_ned_frd, frames.euler_zyx_to_quat(np.radians([10.0, -5.0, 60.0])))
            assert same_rotation(sp.q_ned_frd, frames.quat_enu_flu_to_ned_frd(q_enu))

    run(scenario())


def test_torque_mode_sends_group_0_controls_and_is_refused_on_px4_1_14_and_later():
    torque_cfg = vehicle_config(output_mode="torque")
    setpoint = ActuatorSetpoint(torque_norm_flu=np.array([0.1, 0.2, -0.3]), thrust_norm=0.6)

    async def scenario():
        async with emulated(cfg=torque_cfg, px4_version=(1, 13, 3)) as (h, emulator, _):
            await started(h)
            await h.link.send_setpoint(setpoint)
            sent = await wait_for_record(emulator.actuator_controls, lambda r: True)
            assert sent.group == 0
            assert np.allclose(sent.controls, [0.1, -0.2, 0.3, 0.6, 0, 0, 0, 0], atol=1e-6)  # FLU → FRD, throttle
            assert emulator.counters.actuator_controls_ignored == 0
            assert await h.link.preflight_problems() == []
            with pytest.raises(ConfigError, match="output_mode"):
                await h.link.send_setpoint(level_setpoint(0.3))
        async with emulated(cfg=torque_cfg, px4_version=(1, 15, 4)) as (h, emulator, _):
            await started(h)
            problems = await h.link.preflight_problems()
            assert len(problems) == 1 and "PX4 1.15.4 ignores actuator controls" in problems[0]
            await h.link.send_setpoint(setpoint)
            await wait_for_record(emulator.actuator_controls, lambda r: True)
            await asyncio.sleep(0.05)
            assert emulator.counters.actuator_controls_ignored >= 1

    run(scenario())


def test_mocap_goes_out_as_local_frd_vision_odometry_at_30_to_50_hz():
    async def scenario():
        async with emulated() as (h, emulator, clock):
            await h.link.start(timeout_s=5.0)
            q_enu = frames.euler_zyx_to_quat(np.array([0.02, -0.01, 0.3]))
            t_end = clock.now_s() + 1.5
            while clock.now_s() < t_end:  # 120 Hz frames, walking east
                t = clock.now_s()
                await h.link.send_mocap(PoseSample(t_s=t, pos_enu_m=np.array([0.1 * t, 0.5, 1.2]), q_wxyz=q_enu))
                await asyncio.sleep(1 / 120)
            await asyncio.sleep(0.05)
            records = list(emulator.odometry)
            rate_hz = (len(records) - 1) / (records[-1].t_wall_s - records[0].t_wall_s)
            assert 30.0 <= rate_hz <= 50.0
            last = records[-1]
            assert (last.frame_id, last.child_frame_id, last.estimator_type) == (20, 12, 2)  # LOCAL_FRD, BODY_FRD, VISION
            assert len(last.pose_covariance) == 21
            assert np.allclose(last.pose_covariance, pose_covariance(), rtol=1e-6)
            assert math.isnan(last.velocity_covariance[0])
            north, east, down = last.pos_ned_m
            assert (north, down) == pytest.approx((0.5, -1.2), abs=1e-6) and east > 0.0
            assert same_rotation(last.q_ned_frd, frames.quat_enu_flu_to_ned_frd(q_enu))
            assert emulator.counters.odometry_good == len(records)

            # invalid or replayed poses never reach the autopilot
            before, rejected = len(emulator.odometry), h.link.stats.rejected
            bad = (PoseSample(t_s=clock.now_s() + 10, pos_enu_m=np.array([np.nan, 0, 1]), q_wxyz=q_enu),
                   PoseSample(t_s=clock.now_s() + 10, pos_enu_m=np.zeros(3), q_wxyz=q_enu, tracking_valid=False),
                   PoseSample(t_s=clock.now_s() + 10, pos_enu_m=np.zeros(3), q_wxyz=2 * q_enu),
                   PoseSample(t_s=0.0, pos_enu_m=np.zeros(3), q_wxyz=q_enu))
            for pose in bad:
                await asyncio.sleep(0.025)  # past the rate limit, so each one is judged
                await h.link.send_mocap(pose)
            await asyncio.sleep(0.05)
            assert len(emulator.odometry) == before
            assert h.link.stats.rejected - rejected == len(bad)

    run(scenario())


def test_telemetry_arrives_in_enu_flu():
    async def scenario():
        async with emulated(scene=Scene(start_yaw_rad=0.5)) as (h, _, _):
            await started(h)
            samples = []
            for _ in range(25):  # medians over 0.5 s: contact chatter on the floor makes single IMU spikes
                await keep_streaming(h, 0.02)
                samples.append(h.link.telemetry())
            tel = samples[-1]
            roll, pitch, yaw = np.median([frames.quat_to_euler_zyx(t.q_wxyz) for t in samples], axis=0)
            assert yaw == pytest.approx(0.5, abs=0.02) and abs(roll) < 0.02 and abs(pitch) < 0.02
            accel = np.median([t.imu.accel_flu_m_s2 for t in samples], axis=0)
            assert accel == pytest.approx([0.0, 0.0, frames.GRAVITY_M_S2], abs=0.3)  # resting: +g along up
            assert np.all(np.abs(np.median([t.imu.gyro_flu_rad_s for t in samples], axis=0)) < 0.05)
            assert tel.health_ok and not tel.in_air
            assert tel.flight_mode is FlightMode.POSITION
            # PX4 streams BATTERY_STATUS at 0.5 Hz and the first one may pass before MAVSDK subscribed
            for _ in range(150):
                if math.isfinite(h.link.telemetry().battery_v):
                    break
                await keep_streaming(h, 0.02)
            assert h.link.telemetry().battery_v > 10.0

    run(scenario())


def test_a_dead_link_goes_stale_refuses_preflight_and_the_parameters_are_read_again_when_it_is_back():
    """The autopilot falls silent while the companion is idle (its last sample still says
    disarmed and healthy), then comes back reconfigured on the same port, as a rebooted PX4 would."""
    base = vehicle_config()
    cfg = with_changes(base, safety=with_changes(base.safety, link_lost_s=2.0))
    limit_s = cfg.safety.link_lost_s
    port = free_udp_port()

    async def scenario():
        world, clock = SimWorld(cfg, Scene(), seed=3), WallClock()
        first = Px4Emulator(world, companion_port=port).start()
        link = MavsdkLink(cfg, clock, first.url)
        h = LinkUnderTest(link=link, pose=lambda: world_pose(world, first.world_lock, clock), advance=asyncio.sleep,
                          hover_thrust_norm=cfg.control.hover_thrust_norm)
        try:
            await started(h)
            await keep_streaming(h, 1.0)  # the mocap the autopilot's own pre-arm checks want
            tel = link.telemetry()
            assert clock.now_s() - tel.t_s < 0.5 and clock.now_s() - tel.heartbeat_t_s < 1.5  # stamped on arrival
            assert await link.preflight_problems() == []
            first.close()
            died_s = clock.now_s()
            while link_age_s(link.telemetry(), clock.now_s()) <= limit_s:
                assert clock.now_s() - died_s < limit_s + 5.0, "the dead link never went stale"
                await keep_streaming(h, 0.1)
            assert not link.telemetry().armed and link.telemetry().health_ok  # only the age tells
            problems = await link.preflight_problems()
            assert len(problems) == 1 and "autopilot link: stale" in problems[0], problems
            assert f"limit safety.link_lost_s = {limit_s:g} s" in problems[0]
            assert float(re.search(r"for (\d+\.\d) s", problems[0]).group(1)) >= limit_s
            with pytest.raises(PreflightError, match="autopilot link: stale"):
                await link.arm()

            world.commander.params["SYS_FAILURE_EN"] = 1  # it comes back with failure injection on
            with Px4Emulator(world, companion_port=port, world_lock=first.world_lock):
                await wait_for(h, lambda tel: link_age_s(tel, clock.now_s()) < 1.5, within_s=5.0)
                await keep_streaming(h, 1.0)
                problems = await link.preflight_problems()
                assert "SYS_FAILURE_EN = 1: failure injection is enabled; set 0 for flight" in problems, problems
                assert not [p for p in problems if p.startswith("autopilot link")]
        finally:
            await link.close()
            first.close()

    run(scenario())


def test_stall_guard_takes_a_stalled_loop_to_hold_then_land():
    cfg = vehicle_config(stall_timeout_s=GUARD_TEST_STALL_S)

    async def scenario():
        async with emulated(cfg=cfg) as (h, emulator, _):
            await started(h)
            await arm_with_mocap(h)
            setpoint = level_setpoint(0.5 * cfg.control.hover_thrust_norm)
            await keep_streaming(h, 0.1, setpoint)
            await h.link.start_offboard()
            await keep_streaming(h, 0.3, setpoint)
            assert not h.link.stall_guard.tripped  # a 50 Hz stream never trips it
            await h.link.send_setpoint(setpoint)
            last_sent = time.monotonic()
            time.sleep(cfg.loop.stall_timeout_s + cfg.safety.hold_s + 0.6)  # the event loop is stuck; MAVSDK keeps re-sending
            changes = [c for c in emulator.mode_history if c.t_wall_s > last_sent]
            assert [c.mode for c in changes] == [FlightMode.HOLD, FlightMode.LAND]
            t_hold, t_land = (c.t_wall_s for c in changes)
            assert t_hold - last_sent >= cfg.loop.stall_timeout_s
            assert t_land - t_hold >= cfg.safety.hold_s - 0.05
            resent = [r for r in emulator.setpoints if last_sent < r.t_wall_s < t_hold]
            assert resent  # PX4 alone would never have noticed the stall
            assert not [r for r in emulator.setpoints if r.t_wall_s > t_hold + 0.1]  # the re-send has stopped
            with pytest.raises(DeviceError, match="stall guard"):
                await h.link.send_setpoint(setpoint)

    run(scenario())


def test_hold_ends_the_stream_then_offboard_again_and_kill_disarms_in_the_air():
    async def scenario():
        async with emulated() as (h, emulator, _):
            await started(h)
            lift = await armed_in_offboard(h, thrust_norm=min(1.0, 1.3 * h.hover_thrust_norm))
            await wait_for(h, lambda tel: tel.in_air, within_s=3.0, setpoint=lift)
            await h.link.hold()
            await wait_for(h, lambda tel: tel.flight_mode is FlightMode.HOLD, within_s=1.0)
            t_hold = next(c.t_wall_s for c in emulator.mode_history if c.mode is FlightMode.HOLD)
            await keep_streaming(h, 0.5)  # mocap only: the guard no longer watches for setpoints
            assert not [r for r in emulator.setpoints if r.t_wall_s > t_hold + 0.1]  # MAVSDK's re-send ended
            assert not h.link.stall_guard.tripped

            await keep_streaming(h, 0.1, lift)
            await h.link.start_offboard()
            await wait_for(h, lambda tel: tel.flight_mode is FlightMode.OFFBOARD, within_s=1.0, setpoint=lift)
            await keep_streaming(h, 0.3, lift)
            await h.link.kill()
            tel = await wait_for(h, lambda tel: not tel.armed, within_s=1.0)
            assert tel.in_air  # motors off while climbing: kill does not wait for the ground

    run(scenario())


def test_end_to_end_the_controller_flies_through_the_wire():
    """Estimator + PID cascade + allocation → MavsdkLink → MAVLink → emulated PX4 → plant, and back.

    Take off to 0.5 m above the resting height in 2 s, hover, then PX4's own Land: the height is
    held within 0.1 m over the last second of the hover, and the vehicle ends on the ground, disarmed.
    """
    base = vehicle_config()
    cfg = with_changes(base, joints=with_changes(base.joints, mode="position"),
                       sim=with_changes(base.sim, disturbances_enabled=False))
    rate_hz, climb_m, climb_s, hover_s = 100.0, 0.5, 2.0, 3.0

    async def scenario():
        async with emulated(cfg=cfg) as (h, emulator, clock):
            world, lock = emulator.world, emulator.world_lock
            estimator, controller = StateEstimator(tuning=cfg.estimator, safety=cfg.safety), make_controller("pid", cfg)

            def estimate(t_s):
                with lock:  # the mocap model's frames, moved from world time onto the loop's clock
                    pose, joints, offset_s = world.mocap(), world.joint_state(), t_s - world.t_s
                if pose is not None:
                    pose = dataclasses.replace(pose, t_s=pose.t_s + offset_s)
                tel = h.link.telemetry()
                return estimator.update(t_s, pose, tel.imu if tel is not None else None, joints)

            await started(h)
            est = estimate(clock.now_s())
            start = est.chi.copy()
            with lock:
                world.set_joint_goal(JointMode.POSITION, start[6:8])
            await arm_with_mocap(h)
            t0 = clock.now_s()
            heights, offboard = [], False
            k = 0
            while (t := clock.now_s()) - t0 < climb_s + hover_s:
                est = estimate(t) or est
                s, ds, dds = smoothstep((t - t0) / climb_s)
                chi_d = start.copy()
                chi_d[2] += climb_m * s
                dchi_d, ddchi_d = np.zeros(8), np.zeros(8)
                dchi_d[2], ddchi_d[2] = climb_m * ds / climb_s, climb_m * dds / climb_s ** 2
                out = controller.update(t, est.chi, est.dchi, chi_d, dchi_d, ddchi_d)
                await h.link.send_mocap(world_pose(world, lock, clock))
                await h.link.send_setpoint(to_attitude_setpoint(out, cfg.control))
                if not offboard:
                    await h.link.start_offboard()
                    offboard = True
                if t - t0 > climb_s + hover_s - 1.0:
                    heights.append(est.chi[2] - start[2])
                k += 1
                await clock.sleep_until(t0 + k / rate_hz)
            tel = h.link.telemetry()
            assert tel.flight_mode is FlightMode.OFFBOARD and tel.in_air
            assert np.max(np.abs(np.array(heights) - climb_m)) < 0.1
            await h.link.land()
            for _ in range(int(12.0 * rate_hz)):
                await h.link.send_mocap(world_pose(world, lock, clock))
                if not h.link.telemetry().armed:
                    break
                await asyncio.sleep(1 / rate_hz)
            tel = h.link.telemetry()
            assert not tel.armed and not tel.in_air
            assert not h.link.stall_guard.tripped and emulator.counters.rejected_setpoints == 0

    run(scenario())


def smoothstep(u: float) -> tuple[float, float, float]:
    """5th-order 0 → 1 over u ∈ [0, 1] and its first two derivatives in u."""
    u = min(max(u, 0.0), 1.0)
    return 10 * u**3 - 15 * u**4 + 6 * u**5, 30 * u**2 - 60 * u**3 + 30 * u**4, 60 * u - 180 * u**2 + 120 * u**3


def world_pose(world, lock, clock) -> PoseSample:
    with lock:
        pos, q = world.true_pose()
    return PoseSample(t_s=clock.now_s(), pos_enu_m=pos, q_wxyz=q)


def test_land_now_lands_a_holding_vehicle_and_leaves_a_landing_or_a_disarmed_one_alone():
    """`aerograsp land`, the unit's last resort once the service cannot restart: over the link alone."""
    from companion.config import SiteConfig
    from companion.app.daemon import land_now

    cfg = vehicle_config()

    def airborne(mode):
        world = SimWorld(cfg, Scene(start_pos_enu_m=(0.0, 0.0, 1.0)), seed=3)
        world.commander.armed, world.commander.took_off = True, True
        world.commander.set_mode(mode)
        return world

    for world, said, mode_after in ((airborne(FlightMode.HOLD), "LAND commanded (was hold, in the air)", FlightMode.LAND),
                                    (airborne(FlightMode.LAND), "the autopilot is already landing", FlightMode.LAND),
                                    (SimWorld(cfg, Scene(), seed=3), "disarmed: nothing to land", FlightMode.POSITION)):
        with Px4Emulator(world) as emulator:
            assert run(land_now(cfg, SiteConfig(mavlink=emulator.url))) == said
            commands = [c.command for c in list(emulator.commands)]
            assert world.commander.mode is mode_after
        assert emulator.error is None
        landing_commands = [c for c in commands if c in (21, 176)]  # MAV_CMD_NAV_LAND, DO_SET_MODE
        assert len(landing_commands) == (1 if said.startswith("LAND") else 0)
