"""What a MAVSDK 4.x user reads from the PX4 emulator, through MAVSDK's own Telemetry plugin.

The client here is written the way MAVSDK's examples are (``Mavsdk`` → ``first_autopilot`` →
``TelemetryAsync``, ``ActionAsync``, ``OffboardAsync``, ``MocapAsync``), not through the project's
flight link. The vehicle is this one indoors: external vision from mocap, no GNSS, no RC, no
airspeed or distance sensor. Which MAVLink message feeds each subscription is MAVSDK's
``telemetry_impl.cpp``; what PX4 streams on an onboard link, and when, is in the emulator.

Every subscription PX4 serves here yields its first sample within 1 s of subscribing, or two
periods of its stream when that is longer. position_velocity_ned waits for fused vision on PX4
≤ 1.13 only: from 1.14 PX4 streams LOCAL_POSITION_NED unaided too (EKF2's held origin). The
global-position ones wait for fused vision and a global origin; the rest never come. Loopback only.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import time

import numpy as np
import pytest
from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
from mavsdk.asyncio.plugins.action import ActionAsync, ActionError
from mavsdk.asyncio.plugins.mocap import (
    AngularVelocityBody,
    Covariance,
    MocapAsync,
    Odometry,
    PositionBody,
    Quaternion,
    SpeedBody,
)
from mavsdk.asyncio.plugins.offboard import Attitude, OffboardAsync
from mavsdk.asyncio.plugins.telemetry import FlightMode, LandedState, StatusTextType, TelemetryAsync, VtolState
from pymavlink.dialects.v20 import common as mavlink

from companion import frames
from companion.config import load_vehicle
from sim.emulators.px4 import EARTH_RADIUS_M, Px4Emulator
from sim.plant import Scene
from sim.world import SimWorld

pytestmark = pytest.mark.timeout(90)

FIRST_SAMPLE_S = 1.0  # the contract: a subscription's first sample within 1 s [ASM]
CONNECT_TIMEOUT_S = 10.0  # MAVSDK needs about one heartbeat; a loaded CI host more [ASM]
VISION_RATE_HZ = 30.0  # PX4 asks for 30–50 Hz of external vision [SRC: PX4 external position estimation]
ORIGIN = (47.397742, 8.545594, 488.0)  # lat °, lon °, alt m AMSL [ASM: any valid point will do]
PX4_1_13, PX4_1_15 = (1, 13, 3), (1, 15, 4)

# MAVSDK Telemetry subscription → the MAVLink message it is built from [SRC: MAVSDK telemetry_impl.cpp]
SERVED_WITHOUT_VISION = {
    "attitude_euler": mavlink.MAVLINK_MSG_ID_ATTITUDE,
    "attitude_quaternion": mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION,
    "attitude_angular_velocity_body": mavlink.MAVLINK_MSG_ID_ATTITUDE,
    "imu": mavlink.MAVLINK_MSG_ID_HIGHRES_IMU,
    "altitude": mavlink.MAVLINK_MSG_ID_ALTITUDE,
    "scaled_pressure": mavlink.MAVLINK_MSG_ID_SCALED_PRESSURE,
    "fixedwing_metrics": mavlink.MAVLINK_MSG_ID_VFR_HUD,
    "in_air": mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE,
    "landed_state": mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE,
    "vtol_state": mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE,
    "battery": mavlink.MAVLINK_MSG_ID_BATTERY_STATUS,  # SYS_STATUS's voltage only until the first one
    "rc_status": mavlink.MAVLINK_MSG_ID_SYS_STATUS,
    "health_all_ok": mavlink.MAVLINK_MSG_ID_SYS_STATUS,
    "armed": mavlink.MAVLINK_MSG_ID_HEARTBEAT,
    "flight_mode": mavlink.MAVLINK_MSG_ID_HEARTBEAT,
    "health": mavlink.MAVLINK_MSG_ID_HEARTBEAT,
    "unix_epoch_time": mavlink.MAVLINK_MSG_ID_SYSTEM_TIME,
    "odometry": mavlink.MAVLINK_MSG_ID_ODOMETRY,  # EKF2's, aided or not
}
# LOCAL_POSITION_NED: only with fused vision on PX4 ≤ 1.13, on every EKF2 update from 1.14
LOCAL_POSITION = {"position_velocity_ned": mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED}
# EKF2 publishes a global position only with a global origin and an aided local position
GLOBAL_POSITION = {
    "position": mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,
    "velocity_ned": mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,
    "heading": mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,
    "home": mavlink.MAVLINK_MSG_ID_HOME_POSITION,
}
# Never on this vehicle (no GNSS, distance sensor, wind estimate, simulator ground truth, RAW_IMU
# stream, actuator streams on an onboard link); SCALED_IMU only once asked for
NEVER_SERVED = ("gps_info", "raw_gps", "distance_sensor", "wind", "ground_truth", "raw_imu",
                "actuator_output_status", "actuator_control_target", "scaled_imu")
SILENCE_S = 2.0  # how long a subscription that must stay silent is watched [ASM]
STATUS_TEXT_WITHIN_S = 2.0  # from subscribing, across the refused arm [ASM]


@contextlib.asynccontextmanager
async def connected(px4_version=PX4_1_15):
    """(emulator, MAVSDK system) over a fresh world, the way MAVSDK's examples connect."""
    world = SimWorld(load_vehicle(), Scene(), seed=5)
    with Px4Emulator(world, px4_version=px4_version) as emulator:
        mavsdk = Mavsdk(Configuration.create_with_component_type(ComponentType.COMPANION_COMPUTER))
        try:
            await mavsdk.add_any_connection(emulator.url)
            system = await mavsdk.first_autopilot(CONNECT_TIMEOUT_S)
            assert system is not None, "MAVSDK did not discover the emulated PX4"
            yield emulator, system
        finally:
            mavsdk.destroy()
    assert emulator.error is None


def first_sample_within_s(emulator: Px4Emulator, msg_id: int) -> float:
    """1 s, or two periods of the feeding stream when that is longer."""
    rates_hz = emulator.stream_rates_hz
    return max(FIRST_SAMPLE_S, 2.0 / rates_hz[msg_id]) if msg_id in rates_hz else FIRST_SAMPLE_S


async def first_sample(telemetry: TelemetryAsync, name: str, within_s: float):
    """The first sample of ``subscribe_<name>`` within ``within_s`` of subscribing, or None."""
    samples = getattr(telemetry, f"subscribe_{name}")()
    try:
        return await asyncio.wait_for(anext(samples), within_s)
    except asyncio.TimeoutError:
        return None
    finally:
        await samples.aclose()


async def first_samples(emulator, telemetry, feeds: dict[str, int]) -> dict:
    names = list(feeds)
    got = await asyncio.gather(*(first_sample(telemetry, name, first_sample_within_s(emulator, feeds[name]))
                                 for name in names))
    return dict(zip(names, got))


async def yielded(telemetry, names, within_s: float) -> list[str]:
    """Those of ``names`` whose subscription yielded within ``within_s``."""
    got = await asyncio.gather(*(first_sample(telemetry, name, within_s) for name in names))
    return [name for name, sample in zip(names, got) if sample is not None]


def true_pose_ned(emulator: Px4Emulator) -> tuple[np.ndarray, np.ndarray]:
    with emulator.world_lock:
        pos_enu, q_enu_flu = emulator.world.true_pose()
    return frames.enu_to_ned(pos_enu), frames.quat_enu_flu_to_ned_frd(q_enu_flu)


@contextlib.asynccontextmanager
async def vision_fed(emulator: Px4Emulator, system):
    """Mocap forwarded as EKF2 fuses it (ODOMETRY, LOCAL_FRD, VISION) at 30 Hz while inside."""
    mocap = MocapAsync(system)
    unknown = math.nan

    async def feed():
        while True:
            (north, east, down), (w, x, y, z) = true_pose_ned(emulator)
            await mocap.set_odometry(Odometry(
                time_usec=0, frame_id=Odometry.MavFrame.LOCAL_FRD, position_body=PositionBody(north, east, down),
                q=Quaternion(w, x, y, z), speed_body=SpeedBody(unknown, unknown, unknown),
                angular_velocity_body=AngularVelocityBody(unknown, unknown, unknown),
                pose_covariance=Covariance([unknown]), velocity_covariance=Covariance([unknown]), reset_counter=0,
                estimator_type=Odometry.MavEstimatorType.VISION, quality_percent=100))
            await asyncio.sleep(1.0 / VISION_RATE_HZ)

    task = asyncio.create_task(feed())
    try:
        await asyncio.sleep(0.2)  # a few frames: EKF2 fuses from the first one
        yield
    finally:
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await task


def run(coro):
    return asyncio.run(coro)


def test_every_subscription_px4_serves_without_vision_yields():
    async def scenario():
        async with connected() as (emulator, system):
            telemetry = TelemetryAsync(system)
            got = await first_samples(emulator, telemetry, {**SERVED_WITHOUT_VISION, **LOCAL_POSITION})
            assert [name for name, sample in got.items() if sample is None] == []

            _, q_ned_frd = true_pose_ned(emulator)
            roll, pitch, yaw = np.degrees(frames.quat_to_euler_zyx(q_ned_frd))
            euler = got["attitude_euler"]
            assert (euler.roll_deg, euler.pitch_deg, euler.yaw_deg) == pytest.approx((roll, pitch, yaw), abs=1.0)
            q = got["attitude_quaternion"]
            assert abs(float(np.dot([q.w, q.x, q.y, q.z], q_ned_frd))) == pytest.approx(1.0, abs=1e-3)
            assert got["imu"].acceleration_frd.down_m_s2 == pytest.approx(-frames.GRAVITY_M_S2, abs=0.5)
            assert not got["armed"] and not got["in_air"] and got["landed_state"] is LandedState.ON_GROUND
            assert got["vtol_state"] is VtolState.UNDEFINED and got["flight_mode"] is FlightMode.POSCTL
            assert not got["rc_status"].is_available
            assert got["battery"].voltage_v > 10.0
            assert abs(got["unix_epoch_time"] * 1e-6 - time.time()) < 60.0
            assert math.isnan(got["fixedwing_metrics"].airspeed_m_s)  # no airspeed sensor
            assert math.isfinite(got["altitude"].altitude_monotonic_m)  # the barometer's
            assert math.isnan(got["altitude"].altitude_local_m)  # no height estimate without vision
            assert not got["health_all_ok"]  # MAVSDK wants a GNSS-healthy global position
            # PX4 1.15 streams LOCAL_POSITION_NED and ODOMETRY unaided: EKF2 holds its origin, at rest
            held = got["position_velocity_ned"]
            assert (held.position.north_m, held.position.east_m, held.position.down_m) == (0.0, 0.0, 0.0)
            assert (held.velocity.north_m_s, held.velocity.east_m_s, held.velocity.down_m_s) == (0.0, 0.0, 0.0)
            odometry = got["odometry"].position_body
            assert (odometry.x_m, odometry.y_m, odometry.z_m) == (0.0, 0.0, 0.0)
            assert int(got["odometry"].frame_id) == 0  # PX4's LOCAL_NED, which MAVSDK's MavFrame lacks: UNDEF

    run(scenario())


@pytest.mark.parametrize("px4_version", [PX4_1_13, PX4_1_15], ids=["px4-1.13", "px4-1.15"])
def test_position_subscriptions_wait_for_fused_vision_and_a_global_origin(px4_version):
    async def scenario():
        async with connected(px4_version) as (emulator, system):
            telemetry, action = TelemetryAsync(system), ActionAsync(system)
            unaided = list(GLOBAL_POSITION) + (list(LOCAL_POSITION) if px4_version < (1, 14) else [])
            watch_s = max(first_sample_within_s(emulator, msg_id) for msg_id in GLOBAL_POSITION.values())
            assert await yielded(telemetry, unaided, watch_s) == []

            async with vision_fed(emulator, system):
                local = await first_samples(emulator, telemetry, {
                    **LOCAL_POSITION, "odometry": mavlink.MAVLINK_MSG_ID_ODOMETRY})
                pos_ned, _ = true_pose_ned(emulator)
                p = local["position_velocity_ned"].position
                assert (p.north_m, p.east_m, p.down_m) == pytest.approx(tuple(pos_ned), abs=0.02)
                p = local["odometry"].position_body
                assert (p.x_m, p.y_m, p.z_m) == pytest.approx(tuple(pos_ned), abs=0.02)
                assert await yielded(telemetry, list(GLOBAL_POSITION), watch_s) == []  # no origin yet

                await action.set_gps_global_origin(*ORIGIN)
                got = await first_samples(emulator, telemetry, GLOBAL_POSITION)
                assert [name for name, sample in got.items() if sample is None] == []
                lat0, lon0, alt0 = ORIGIN
                position = got["position"]
                north_m = math.radians(position.latitude_deg - lat0) * EARTH_RADIUS_M
                east_m = math.radians(position.longitude_deg - lon0) * EARTH_RADIUS_M * math.cos(math.radians(lat0))
                assert (north_m, east_m) == pytest.approx(tuple(pos_ned[:2]), abs=0.05)
                assert position.absolute_altitude_m == pytest.approx(alt0 - pos_ned[2], abs=0.05)
                assert position.relative_altitude_m == pytest.approx(0.0, abs=0.05)  # resting at home
                assert got["home"].latitude_deg == pytest.approx(position.latitude_deg, abs=1e-6)
                _, q_ned_frd = true_pose_ned(emulator)
                heading_deg = math.degrees(frames.quat_to_euler_zyx(q_ned_frd)[2]) % 360.0
                assert got["heading"].heading_deg == pytest.approx(heading_deg, abs=1.0)
                assert abs(got["velocity_ned"].north_m_s) < 0.05

    run(scenario())


def test_subscriptions_px4_does_not_serve_here_stay_silent_and_scaled_imu_streams_once_asked():
    async def scenario():
        async with connected() as (emulator, system):
            telemetry = TelemetryAsync(system)
            async with vision_fed(emulator, system):
                assert await yielded(telemetry, list(NEVER_SERVED), SILENCE_S) == []
                await telemetry.set_rate_scaled_imu(10.0)  # PX4 has the stream, off on an onboard link
                imu = await first_sample(telemetry, "scaled_imu", FIRST_SAMPLE_S)
                assert imu is not None
                assert imu.acceleration_frd.down_m_s2 == pytest.approx(-frames.GRAVITY_M_S2, abs=0.5)

    run(scenario())


def test_status_text_says_why_arming_was_denied():
    async def scenario():
        async with connected() as (emulator, system):
            telemetry, action = TelemetryAsync(system), ActionAsync(system)
            texts = asyncio.create_task(first_sample(telemetry, "status_text", STATUS_TEXT_WITHIN_S))
            await asyncio.sleep(0.1)
            with pytest.raises(ActionError):
                await action.arm()  # no external vision yet
            text = await texts
            assert text is not None and text.type is StatusTextType.CRITICAL
            assert "arming denied" in text.text

    run(scenario())


async def measured_rate_hz(telemetry: TelemetryAsync, name: str, window_s: float) -> float:
    count = 0

    async def count_samples():
        nonlocal count
        async for _ in getattr(telemetry, f"subscribe_{name}")():
            count += 1

    task = asyncio.create_task(count_samples())
    await asyncio.sleep(0.3)  # not counted: samples still on their way at the previous rate
    count = 0
    await asyncio.sleep(window_s)
    rate_hz = count / window_s
    task.cancel()
    with contextlib.suppress(asyncio.CancelledError):
        await task
    return rate_hz


def test_set_rate_attitude_euler_changes_the_measured_attitude_rate():
    slow_asked_hz, fast_asked_hz = 5.0, 50.0  # [ASM: a 10× step, both well inside what the link carries]

    async def scenario():
        async with connected() as (emulator, system):
            telemetry = TelemetryAsync(system)
            attitude = mavlink.MAVLINK_MSG_ID_ATTITUDE
            assert emulator.stream_rates_hz[attitude] == pytest.approx(100.0)  # PX4's onboard default
            await telemetry.set_rate_attitude_euler(slow_asked_hz)
            assert emulator.stream_rates_hz[attitude] == pytest.approx(slow_asked_hz)
            slow_hz = await measured_rate_hz(telemetry, "attitude_euler", 3.0)
            assert slow_hz == pytest.approx(slow_asked_hz, rel=0.4)
            await telemetry.set_rate_attitude_euler(fast_asked_hz)
            # a loaded host may lose some of the fast samples, never make the slow ones many more
            assert await measured_rate_hz(telemetry, "attitude_euler", 2.0) > 4.0 * slow_hz
            await telemetry.set_rate_attitude_euler(-1.0)  # MAVSDK sends interval −1: stop
            assert attitude not in emulator.stream_rates_hz
            assert await measured_rate_hz(telemetry, "attitude_euler", 1.0) == 0.0
            await telemetry.set_rate_attitude_euler(0.0)  # interval 0: PX4's default again
            assert emulator.stream_rates_hz[attitude] == pytest.approx(100.0)
            assert await measured_rate_hz(telemetry, "attitude_euler", 2.0) > 4.0 * slow_hz

    run(scenario())


def test_the_mavsdk_example_sequence_runs_to_the_end():
    """Connect, read attitude, position and health, set a rate, arm, offboard attitude, stop, disarm."""
    async def scenario():
        async with connected() as (emulator, system):
            telemetry, action, offboard = TelemetryAsync(system), ActionAsync(system), OffboardAsync(system)
            heartbeat_s = first_sample_within_s(emulator, mavlink.MAVLINK_MSG_ID_HEARTBEAT)
            assert await first_sample(telemetry, "attitude_euler", FIRST_SAMPLE_S) is not None
            async with vision_fed(emulator, system):
                assert await first_sample(telemetry, "position_velocity_ned", FIRST_SAMPLE_S) is not None
                health = await first_sample(telemetry, "health", heartbeat_s)
                assert health.is_armable and health.is_local_position_ok
                await telemetry.set_rate_attitude_euler(50.0)
                await action.arm()
                await offboard.set_attitude(Attitude(0.0, 0.0, 0.0, 0.0))  # zero thrust: it stays on the floor
                await offboard.start()
                assert await first_sample(telemetry, "flight_mode", heartbeat_s) is FlightMode.OFFBOARD
                assert await first_sample(telemetry, "attitude_euler", FIRST_SAMPLE_S) is not None
                await offboard.stop()
                assert await first_sample(telemetry, "flight_mode", heartbeat_s) is FlightMode.HOLD
                await action.disarm()
                assert await first_sample(telemetry, "armed", heartbeat_s) is False

    run(scenario())
