"""The PX4 emulator speaks MAVLink like PX4: checked with a bare pymavlink companion, no MAVSDK.

Every exchange runs on 127.0.0.1 with an ephemeral port; the emulator thread steps the world at
wall-clock pace.
"""

from __future__ import annotations

import math
import socket
import struct
import time

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink

from companion import frames
from companion.config import load_vehicle
from companion.types import ActuatorSetpoint, FlightMode
from sim.emulators.px4 import EARTH_RADIUS_M, Px4Emulator
from sim.plant import Scene
from sim.world import SimWorld

pytestmark = pytest.mark.timeout(20)

COMPANION = (1, 195)  # what MAVSDK uses as a companion computer
OFFBOARD_MODE = 6 << 16
HOLD_MODE = (4 << 16) | (3 << 24)
LAND_MODE = (4 << 16) | (6 << 24)
NAN = math.nan
MAV_FRAME_MOCAP_NED = 14  # "RESERVED_14" in pymavlink 2.4.50's common dialect
REST_JITTER_M = 0.01  # how far a vehicle resting on its feet moves between two readings [ASM]


class RawCompanion:
    """A minimal MAVLink peer: sends from (sysid, compid), collects what the vehicle sends back."""

    def __init__(self, emulator: Px4Emulator, sysid: int = COMPANION[0], compid: int = COMPANION[1]):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.01)
        self.vehicle = ("127.0.0.1", emulator.port)
        self.encoder = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=compid)
        self.parser = mavlink.MAVLink(None)
        self.inbox: list = []

    def send(self, msg) -> None:
        self.sock.sendto(msg.pack(self.encoder), self.vehicle)
        self.encoder.seq = (self.encoder.seq + 1) % 256

    def send_raw(self, frame: bytes) -> None:
        self.sock.sendto(frame, self.vehicle)

    def _receive(self, duration_s: float) -> list:
        got = []
        end = time.monotonic() + duration_s
        while time.monotonic() < end:
            try:
                data = self.sock.recv(65535)
            except socket.timeout:
                continue
            got += self.parser.parse_buffer(data) or []
        return got

    def pump(self, duration_s: float) -> list:
        """Everything not yet looked at, plus what arrives within ``duration_s``."""
        got, self.inbox = self.inbox + self._receive(duration_s), []
        return got

    def wait_for(self, predicate, within_s: float = 2.0, keep_sending=None):
        """The first message, in arrival order, that meets ``predicate``; later ones stay in the inbox."""
        end = time.monotonic() + within_s
        while True:
            while self.inbox:
                msg = self.inbox.pop(0)
                if predicate(msg):
                    return msg
            if time.monotonic() > end:
                raise AssertionError("the vehicle did not send the expected message")
            if keep_sending is not None:
                self.send(keep_sending())
            self.inbox += self._receive(0.02)

    def command(self, command: int, *params: float):
        p = list(params) + [NAN] * (7 - len(params))
        self.send(mavlink.MAVLink_command_long_message(1, 1, command, 0, *p))

    def close(self) -> None:
        self.sock.close()


def heartbeat(msg) -> bool:
    return msg.get_type() == "HEARTBEAT"


def ack_for(command: int):
    return lambda msg: msg.get_type() == "COMMAND_ACK" and msg.command == command


def odometry(frame_id: int = mavlink.MAV_FRAME_LOCAL_FRD, estimator: int = mavlink.MAV_ESTIMATOR_TYPE_VISION,
             pos_ned_m=(0.0, 0.0, 0.0), q_ned_frd=(1.0, 0.0, 0.0, 0.0)):
    cov = [1e-6] * 21
    return mavlink.MAVLink_odometry_message(0, frame_id, mavlink.MAV_FRAME_BODY_FRD, *map(float, pos_ned_m),
                                            [float(v) for v in q_ned_frd],
                                            NAN, NAN, NAN, NAN, NAN, NAN, cov, [NAN] * 21, 0, estimator, 100)


def true_odometry(emulator) -> "mavlink.MAVLink_odometry_message":
    """What the companion forwards: the vehicle's pose as the mocap sees it (here exactly). The
    emulator reports its EKF2 stand-in's estimate, which follows the vision it is given."""
    with emulator.world_lock:
        plant = emulator.world.plant
        return odometry(pos_ned_m=frames.enu_to_ned(plant.pos_enu_m), q_ned_frd=frames.quat_enu_flu_to_ned_frd(plant.q_wxyz))


def attitude_target(thrust: float, type_mask: int = 7):
    return mavlink.MAVLink_set_attitude_target_message(0, 1, 1, type_mask, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, thrust)


@pytest.fixture
def make_vehicle():
    """Start an emulated vehicle (parameter overrides, PX4 version, scene) and a companion talking to it."""
    started = []

    def make(params=None, px4_version=(1, 15, 4), scene=None):
        world = SimWorld(load_vehicle(), scene or Scene(), seed=1)
        emulator = Px4Emulator(world, params=params, px4_version=px4_version).start()
        companion = RawCompanion(emulator)
        started.append((emulator, companion))
        companion.send(mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_ONBOARD_CONTROLLER,
                                                         mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0, 3))
        companion.wait_for(heartbeat)
        return emulator, companion

    yield make
    for emulator, companion in started:
        companion.close()
        emulator.close()
        assert emulator.error is None


@pytest.fixture
def vehicle(make_vehicle):
    return make_vehicle()


def arm_with_vision(companion: RawCompanion) -> None:
    for _ in range(5):
        companion.send(odometry())
        companion.pump(0.02)
    companion.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1.0)
    assert companion.wait_for(ack_for(400)).result == mavlink.MAV_RESULT_ACCEPTED


def test_heartbeat_identifies_px4_quadrotor_in_position_mode(vehicle):
    _, companion = vehicle
    hb = companion.wait_for(heartbeat)
    assert (hb.type, hb.autopilot) == (mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4)
    assert hb.base_mode & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    assert not hb.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED
    assert hb.custom_mode == 3 << 16  # POSCTL
    assert hb.get_srcSystem() == 1 and hb.get_srcComponent() == 1
    beats = [m for m in companion.pump(2.5) if heartbeat(m)]
    assert len(beats) >= 2  # 1 Hz or more


def test_each_command_gets_exactly_one_ack_addressed_to_its_sender(vehicle):
    _, companion = vehicle
    companion.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1.0)  # the other six params are NaN
    acks = [m for m in companion.pump(0.6) if ack_for(400)(m)]
    assert len(acks) == 1
    assert acks[0].result == mavlink.MAV_RESULT_DENIED  # no external vision yet
    assert (acks[0].target_system, acks[0].target_component) == COMPANION


def test_arming_needs_fresh_vision_in_local_frd_and_is_echoed_at_once(vehicle):
    emulator, companion = vehicle
    for _ in range(5):
        companion.send(odometry(frame_id=MAV_FRAME_MOCAP_NED))
        companion.send(odometry(estimator=mavlink.MAV_ESTIMATOR_TYPE_MOCAP))
    companion.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1.0)
    assert companion.wait_for(ack_for(400)).result == mavlink.MAV_RESULT_DENIED
    assert emulator.counters.odometry_wrong_frame == 5
    assert emulator.counters.odometry_ignored_estimator == 5
    assert emulator.counters.odometry_good == 0
    arm_with_vision(companion)
    hb = companion.wait_for(heartbeat, within_s=0.2)  # the extra heartbeat, not the next 1 Hz one
    assert hb.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED
    assert emulator.counters.odometry_good == 5


def test_offboard_needs_a_fresh_setpoint_stream_then_shows_in_the_heartbeat(vehicle):
    _, companion = vehicle
    arm_with_vision(companion)
    companion.command(mavlink.MAV_CMD_DO_SET_MODE, 129.0, 6.0, 0.0)
    assert companion.wait_for(ack_for(176)).result == mavlink.MAV_RESULT_TEMPORARILY_REJECTED
    for _ in range(5):
        companion.send(attitude_target(0.1))
        companion.pump(0.02)
    companion.command(mavlink.MAV_CMD_DO_SET_MODE, 129.0, 6.0, 0.0)
    assert companion.wait_for(ack_for(176)).result == mavlink.MAV_RESULT_ACCEPTED
    hb = companion.wait_for(heartbeat, within_s=0.2)
    assert hb.custom_mode == OFFBOARD_MODE


def test_offboard_loss_runs_the_configured_hold(make_vehicle):
    emulator, companion = make_vehicle(params={"COM_OF_LOSS_T": 0.3, "COM_OBL_RC_ACT": 5.0})
    arm_with_vision(companion)
    companion.send(attitude_target(0.1))
    companion.command(mavlink.MAV_CMD_DO_SET_MODE, 129.0, 6.0, 0.0)
    companion.wait_for(ack_for(176))
    hb = companion.wait_for(lambda m: heartbeat(m) and m.custom_mode != OFFBOARD_MODE, within_s=2.0,
                            keep_sending=odometry)
    assert hb.custom_mode == HOLD_MODE
    hold = next(change for change in emulator.mode_history if change.mode is FlightMode.HOLD)
    assert hold.t_world_s - emulator.setpoints[-1].t_world_s > 0.3  # not before COM_OF_LOSS_T


def test_offboard_loss_runs_the_configured_land(make_vehicle):
    _, companion = make_vehicle(params={"COM_OF_LOSS_T": 0.3, "COM_OBL_RC_ACT": 4.0})
    arm_with_vision(companion)
    companion.send(attitude_target(0.1))
    companion.command(mavlink.MAV_CMD_DO_SET_MODE, 129.0, 6.0, 0.0)
    companion.wait_for(ack_for(176))
    hb = companion.wait_for(lambda m: heartbeat(m) and m.custom_mode != OFFBOARD_MODE, within_s=2.0,
                            keep_sending=odometry)
    assert hb.custom_mode == LAND_MODE


def test_land_then_kill(vehicle):
    emulator, companion = vehicle
    arm_with_vision(companion)
    companion.command(mavlink.MAV_CMD_NAV_LAND)
    assert companion.wait_for(ack_for(21)).result == mavlink.MAV_RESULT_ACCEPTED
    assert companion.wait_for(heartbeat, within_s=0.2).custom_mode == LAND_MODE
    companion.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0.0, 21196.0)
    assert companion.wait_for(ack_for(400)).result == mavlink.MAV_RESULT_ACCEPTED
    assert not emulator.world.commander.armed


def test_parameters_list_read_and_set_with_bytewise_integers(vehicle):
    emulator, companion = vehicle
    companion.send(mavlink.MAVLink_param_request_list_message(1, 1))
    values = [m for m in companion.pump(0.5) if m.get_type() == "PARAM_VALUE"]
    names = {m.param_id: m for m in values}
    assert len(values) == values[0].param_count == len(emulator.world.commander.params)
    act = names["COM_OBL_RC_ACT"]
    assert act.param_type == mavlink.MAV_PARAM_TYPE_INT32
    assert struct.unpack("<i", struct.pack("<f", act.param_value))[0] == 4  # Land, as bytes, not 4.0
    assert names["MPC_THR_HOVER"].param_type == mavlink.MAV_PARAM_TYPE_REAL32
    # the configured vehicle's hover thrust, as a float (REAL32 carries it unchanged to 1e-7)
    assert names["MPC_THR_HOVER"].param_value == pytest.approx(emulator.world.cfg.control.hover_thrust_norm, abs=1e-6)

    companion.send(mavlink.MAVLink_param_set_message(1, 1, b"COM_OF_LOSS_T", 0.5, mavlink.MAV_PARAM_TYPE_REAL32))
    echo = companion.wait_for(lambda m: m.get_type() == "PARAM_VALUE" and m.param_id == "COM_OF_LOSS_T")
    assert echo.param_value == pytest.approx(0.5)
    assert emulator.world.commander.params["COM_OF_LOSS_T"] == pytest.approx(0.5)

    # an INT32 parameter written as a float would store the float's bits: PX4 refuses it
    companion.send(mavlink.MAVLink_param_set_message(1, 1, b"COM_OBL_RC_ACT", 5.0, mavlink.MAV_PARAM_TYPE_REAL32))
    companion.pump(0.2)
    assert emulator.world.commander.params["COM_OBL_RC_ACT"] == 4.0
    assert emulator.counters.params_refused == 1

    companion.send(mavlink.MAVLink_param_request_read_message(1, 1, b"EKF2_HGT_REF", -1))
    read = companion.wait_for(lambda m: m.get_type() == "PARAM_VALUE" and m.param_id == "EKF2_HGT_REF")
    assert struct.unpack("<i", struct.pack("<f", read.param_value))[0] == 3


def test_thrust_body_is_decoded_from_the_raw_payload(vehicle):
    emulator, companion = vehicle
    msg = attitude_target(0.0, type_mask=7 | 32)
    base = msg.unpacker.pack(msg.time_boot_ms, *msg.q, msg.body_roll_rate, msg.body_pitch_rate, msg.body_yaw_rate,
                             msg.thrust, msg.target_system, msg.target_component, msg.type_mask)
    frame = msg._pack(companion.encoder, msg.crc_extra, base + struct.pack("<3f", 0.0, 0.0, -0.42))
    companion.send_raw(frame)
    companion.pump(0.1)
    record = emulator.setpoints[-1]
    assert record.payload_len == 51 and record.thrust_body == pytest.approx((0.0, 0.0, -0.42))
    assert emulator.world.commander.setpoint.thrust_norm == pytest.approx(0.42)  # collective = −thrust_body z


def test_attitude_target_arrives_in_enu_flu_at_the_commander(vehicle):
    emulator, companion = vehicle
    q_ned = frames.euler_zyx_to_quat(np.radians([10.0, -5.0, 60.0]))  # NED/FRD roll, pitch, heading
    companion.send(mavlink.MAVLink_set_attitude_target_message(0, 1, 1, 7, list(q_ned), 0, 0, 0, 0.3))
    companion.pump(0.1)
    sp = emulator.world.commander.setpoint
    rpy_enu = np.degrees(frames.quat_to_euler_zyx(sp.q_wxyz))
    assert rpy_enu == pytest.approx([10.0, 5.0, 30.0], abs=1e-4)  # pitch flips, yaw_enu = 90° − heading
    assert sp.thrust_norm == pytest.approx(0.3)


def test_actuator_controls_drive_the_mixer_on_px4_1_13(make_vehicle):
    emulator, companion = make_vehicle(px4_version=(1, 13, 3))
    companion.send(mavlink.MAVLink_set_actuator_control_target_message(0, 0, 1, 1, [0.1, -0.2, 0.3, 0.6, 0, 0, 0, 0]))
    companion.pump(0.1)
    sp = emulator.world.commander.setpoint
    assert isinstance(sp, ActuatorSetpoint)
    assert sp.torque_norm_flu == pytest.approx([0.1, 0.2, -0.3])  # FRD → FLU
    assert sp.thrust_norm == pytest.approx(0.6)


def test_actuator_controls_are_ignored_from_px4_1_14(vehicle):
    emulator, companion = vehicle
    companion.send(mavlink.MAVLink_set_actuator_control_target_message(0, 0, 1, 1, [0.1, -0.2, 0.3, 0.6, 0, 0, 0, 0]))
    companion.pump(0.1)
    assert emulator.world.commander.setpoint is None
    assert emulator.counters.actuator_controls_ignored == 1


def test_messages_from_a_foreign_system_are_ignored(vehicle):
    emulator, _ = vehicle
    intruder = RawCompanion(emulator, sysid=42, compid=190)
    intruder.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1.0)
    intruder.send(attitude_target(0.9))
    assert not [m for m in intruder.pump(0.6) if m.get_type() == "COMMAND_ACK"]
    assert emulator.counters.foreign == 2
    assert emulator.world.commander.setpoint is None and not emulator.world.commander.armed
    intruder.close()


def of_type(messages: list, kind: str) -> list:
    return [m for m in messages if m.get_type() == kind]


def true_position_ned(emulator: Px4Emulator) -> np.ndarray:
    with emulator.world_lock:
        return frames.enu_to_ned(emulator.world.plant.pos_enu_m)


def test_px4_1_13_streams_local_position_only_with_external_vision(make_vehicle):
    emulator, companion = make_vehicle(px4_version=(1, 13, 3))
    assert not of_type(companion.pump(0.3), "LOCAL_POSITION_NED")
    companion.send(true_odometry(emulator))
    got = companion.pump(0.3)
    local = of_type(got, "LOCAL_POSITION_NED")[-1]
    assert (local.x, local.y, local.z) == pytest.approx(tuple(true_position_ned(emulator)), abs=REST_JITTER_M)
    status = of_type(got, "SYS_STATUS")[-1]
    prearm = mavlink.MAV_SYS_STATUS_PREARM_CHECK | mavlink.MAV_SYS_STATUS_SENSOR_VISION_POSITION
    assert status.onboard_control_sensors_health & prearm == prearm


def test_px4_1_15_streams_local_position_and_odometry_unaided_held_at_rest(vehicle):
    emulator, companion = vehicle
    got = companion.pump(0.3)
    status = of_type(got, "SYS_STATUS")[-1]
    assert not status.onboard_control_sensors_health & mavlink.MAV_SYS_STATUS_SENSOR_VISION_POSITION
    held = of_type(got, "LOCAL_POSITION_NED")  # EKF2's origin, where it started, at rest
    assert held and all((m.x, m.y, m.z, m.vx, m.vy, m.vz) == (0.0,) * 6 for m in held)
    odom = of_type(got, "ODOMETRY")[-1]
    assert (odom.x, odom.y, odom.z) == (0.0, 0.0, 0.0)
    assert (odom.frame_id, odom.child_frame_id, odom.estimator_type) == (
        mavlink.MAV_FRAME_LOCAL_NED, mavlink.MAV_FRAME_LOCAL_NED, mavlink.MAV_ESTIMATOR_TYPE_AUTOPILOT)
    unaided = companion.wait_for(lambda m: m.get_type() == "ESTIMATOR_STATUS", within_s=1.5)
    assert unaided.flags & mavlink.ESTIMATOR_CONST_POS_MODE

    companion.send(true_odometry(emulator))
    got = companion.pump(0.3)
    pos_ned = tuple(true_position_ned(emulator))
    local, odom = of_type(got, "LOCAL_POSITION_NED")[-1], of_type(got, "ODOMETRY")[-1]
    assert (local.x, local.y, local.z) == pytest.approx(pos_ned, abs=REST_JITTER_M)
    assert (odom.x, odom.y, odom.z) == pytest.approx(pos_ned, abs=REST_JITTER_M)
    aided = companion.wait_for(lambda m: m.get_type() == "ESTIMATOR_STATUS", within_s=1.5,
                               keep_sending=lambda: true_odometry(emulator))
    assert aided.flags & mavlink.ESTIMATOR_POS_HORIZ_REL and not aided.flags & mavlink.ESTIMATOR_CONST_POS_MODE


def test_attitude_angles_are_the_quaternions_euler_angles(make_vehicle):
    emulator, companion = make_vehicle(scene=Scene(start_yaw_rad=0.5))  # nose 0.5 rad left of east
    companion.send(true_odometry(emulator))  # with no magnetometer, EKF2 takes its heading from vision
    got = companion.pump(0.3)
    quaternions = {m.time_boot_ms: m for m in of_type(got, "ATTITUDE_QUATERNION")}
    pairs = [(euler, quaternions[euler.time_boot_ms]) for euler in of_type(got, "ATTITUDE")
             if euler.time_boot_ms in quaternions]
    assert pairs
    for euler, quat in pairs:
        rpy_rad = frames.quat_to_euler_zyx(np.array([quat.q1, quat.q2, quat.q3, quat.q4]))
        assert (euler.roll, euler.pitch, euler.yaw) == pytest.approx(tuple(rpy_rad), abs=1e-6)
        assert (euler.rollspeed, euler.pitchspeed, euler.yawspeed) == pytest.approx(
            (quat.rollspeed, quat.pitchspeed, quat.yawspeed), abs=1e-6)
    heading_rad = float(frames.yaw_enu_to_ned(0.5)) % (2 * math.pi)
    assert of_type(got, "ATTITUDE")[-1].yaw % (2 * math.pi) == pytest.approx(heading_rad, abs=0.01)
    assert abs(of_type(got, "VFR_HUD")[-1].heading - math.degrees(heading_rad)) <= 1.0


def test_barometer_streams_always_and_estimator_heights_only_with_vision(vehicle):
    emulator, companion = vehicle
    got = companion.pump(0.3)
    with emulator.world_lock:
        height_m = float(emulator.world.plant.pos_enu_m[2])
    altitude = of_type(got, "ALTITUDE")[-1]
    assert altitude.altitude_monotonic == pytest.approx(height_m, abs=REST_JITTER_M)  # the room at sea level
    assert math.isnan(altitude.altitude_local) and math.isnan(altitude.altitude_amsl)
    pressure = of_type(got, "SCALED_PRESSURE")[-1]
    assert pressure.press_abs == pytest.approx(1013.25 - 0.12 * height_m, abs=0.01)  # ≈ 12 Pa per metre
    assert of_type(got, "HIGHRES_IMU")[-1].abs_pressure == pytest.approx(pressure.press_abs, abs=0.01)
    hud = of_type(got, "VFR_HUD")[-1]
    assert math.isnan(hud.airspeed) and hud.groundspeed == 0.0 and hud.throttle == 0
    assert hud.alt == pytest.approx(height_m, abs=REST_JITTER_M)
    companion.send(true_odometry(emulator))
    altitude = of_type(companion.pump(0.3), "ALTITUDE")[-1]
    assert altitude.altitude_local == pytest.approx(height_m, abs=REST_JITTER_M)
    assert altitude.altitude_relative == pytest.approx(altitude.altitude_local)  # no home altitude yet


def test_global_position_needs_an_origin_and_vision(vehicle):
    emulator, companion = vehicle
    companion.command(mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAVLINK_MSG_ID_HOME_POSITION)
    assert companion.wait_for(ack_for(512)).result == mavlink.MAV_RESULT_DENIED  # no global position, no home
    lat_e7, lon_e7, alt_mm = 473977420, 85455940, 488000
    companion.send(mavlink.MAVLink_set_gps_global_origin_message(1, lat_e7, lon_e7, alt_mm))
    origin = companion.wait_for(lambda m: m.get_type() == "GPS_GLOBAL_ORIGIN", within_s=0.5)
    assert (origin.latitude, origin.longitude, origin.altitude) == (lat_e7, lon_e7, alt_mm)
    got = companion.pump(1.2)
    assert not of_type(got, "GPS_GLOBAL_ORIGIN")  # sent again only when it changes
    assert not of_type(got, "GLOBAL_POSITION_INT") and not of_type(got, "HOME_POSITION")  # not aided yet

    companion.send(true_odometry(emulator))
    gpos = companion.wait_for(lambda m: m.get_type() == "GLOBAL_POSITION_INT", within_s=0.5)
    north_m, east_m, down_m = true_position_ned(emulator)
    assert (gpos.lat - lat_e7) * 1e-7 == pytest.approx(math.degrees(north_m / EARTH_RADIUS_M), abs=2e-7)
    assert gpos.alt == pytest.approx(alt_mm - down_m * 1000, abs=REST_JITTER_M * 1000)
    assert gpos.relative_alt == pytest.approx(0, abs=REST_JITTER_M * 1000)  # at home
    companion.command(mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAVLINK_MSG_ID_HOME_POSITION)
    assert companion.wait_for(ack_for(512)).result == mavlink.MAV_RESULT_ACCEPTED
    home = companion.wait_for(lambda m: m.get_type() == "HOME_POSITION", within_s=0.5)
    assert (home.latitude, home.longitude) == pytest.approx((gpos.lat, gpos.lon), abs=1)
    assert (home.x, home.y, home.z) == pytest.approx((north_m, east_m, down_m), abs=REST_JITTER_M)
    assert not of_type(companion.pump(0.1), "GPS_GLOBAL_ORIGIN")
    companion.command(mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN)
    assert companion.wait_for(lambda m: m.get_type() == "GPS_GLOBAL_ORIGIN", within_s=0.5).latitude == lat_e7


def test_arming_denial_goes_out_as_a_critical_status_text(vehicle):
    _, companion = vehicle
    companion.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1.0)
    text = companion.wait_for(lambda m: m.get_type() == "STATUSTEXT", within_s=0.5)
    assert text.severity == mavlink.MAV_SEVERITY_CRITICAL and "arming denied" in text.text


def test_attitude_target_reports_the_offboard_setpoint_in_ned_frd(vehicle):
    _, companion = vehicle
    arm_with_vision(companion)
    assert not of_type(companion.pump(0.3), "ATTITUDE_TARGET")  # not in offboard
    q_enu = frames.euler_zyx_to_quat(np.radians([4.0, 3.0, 30.0]))
    q_ned = frames.quat_enu_flu_to_ned_frd(q_enu)
    setpoint = mavlink.MAVLink_set_attitude_target_message(0, 1, 1, 7, list(q_ned), 0, 0, 0, 0.2)
    companion.send(setpoint)
    companion.command(mavlink.MAV_CMD_DO_SET_MODE, 129.0, 6.0, 0.0)
    target = companion.wait_for(lambda m: m.get_type() == "ATTITUDE_TARGET", within_s=0.5,
                                keep_sending=lambda: setpoint)
    assert abs(float(np.dot(target.q, q_ned))) == pytest.approx(1.0, abs=1e-6)
    assert target.thrust == pytest.approx(0.2)
    assert of_type(companion.pump(0.3), "VFR_HUD")[-1].throttle == 20


def test_scaled_imu_streams_on_request_in_px4_units(vehicle):
    _, companion = vehicle
    companion.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, mavlink.MAVLINK_MSG_ID_SCALED_IMU, 0.0)
    companion.wait_for(ack_for(511))
    assert not of_type(companion.pump(0.3), "SCALED_IMU")  # 0 = PX4's default, and it has none on this link
    companion.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, mavlink.MAVLINK_MSG_ID_SCALED_IMU, 20_000.0)
    assert companion.wait_for(ack_for(511)).result == mavlink.MAV_RESULT_ACCEPTED
    samples = of_type(companion.pump(0.5), "SCALED_IMU")
    assert len(samples) >= 5
    assert np.median([m.zacc for m in samples]) == pytest.approx(-1000, abs=50)  # −1 g along FRD z at rest, mG
    assert samples[-1].temperature == 2000  # cdegC


def test_message_interval_sets_disables_and_restores_a_stream(vehicle):
    emulator, companion = vehicle
    attitude = mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION
    companion.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, attitude, 10_000.0)
    assert companion.wait_for(ack_for(511)).result == mavlink.MAV_RESULT_ACCEPTED
    assert emulator.stream_rates_hz[attitude] == pytest.approx(100.0)
    companion.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, attitude, -1.0)
    companion.wait_for(ack_for(511))
    companion.pump(0.1)
    assert not [m for m in companion.pump(0.3) if m.get_type() == "ATTITUDE_QUATERNION"]
    companion.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, attitude, 0.0)
    companion.wait_for(ack_for(511))
    assert emulator.stream_rates_hz[attitude] == pytest.approx(50.0)
    for unsettable in (9999.0, mavlink.MAVLINK_MSG_ID_HEARTBEAT):  # PX4 answers FAILED to both
        companion.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, unsettable, 10_000.0)
        assert companion.wait_for(ack_for(511)).result == mavlink.MAV_RESULT_FAILED
