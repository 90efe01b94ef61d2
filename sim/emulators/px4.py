"""A PX4-like MAVLink vehicle on UDP loopback: the MAVLink front-end of a :class:`SimWorld`.

MAVSDK accepts it as PX4 [reference/mavlink-px4.md §10]. What it does:

* It sends HEARTBEAT at 1 Hz from sysid 1 / compid 1 with PX4's custom-mode encoding, plus an
  extra one at once whenever arming, mode or health changes. OFFBOARD therefore shows
  immediately after the switch; without that echo MAVSDK stops streaming after ≈ 4 s.
* It answers each COMMAND_LONG / COMMAND_INT with exactly one COMMAND_ACK, sent at once. The
  ACK is addressed to the sender. Unused parameters arrive as NaN and are guarded.
* The world's ``commander`` makes every decision: arming, modes, offboard freshness, the
  offboard-loss failsafe, landing and auto-disarm. This module only translates MAVLink into
  commander calls and world state into MAVLink.
* Parameters: PARAM_REQUEST_LIST / READ / SET over the commander's ``params``. INT32 values
  use PX4's bytewise encoding: the int's bytes are sent as the float field.
* Telemetry: the streams PX4's *onboard* MAVLink mode sends by default, at its rates
  (``DEFAULT_STREAM_RATES_HZ``), limited to those PX4 emits on this vehicle indoors: no GNSS, RC,
  airspeed or distance sensor, camera or gimbal. As on PX4, each message goes out only when its
  source has something to say. The emulated EKF2 is aided while an external-vision pose is younger
  than ``EV_FRESH_S`` and then reports the true state; unaided it holds its last position, at rest.
  LOCAL_POSITION_NED follows the PX4 version: only while aided up to 1.13, every update from 1.14.
  EKF2 has a global position (GLOBAL_POSITION_INT, HOME_POSITION) only while aided and once
  SET_GPS_GLOBAL_ORIGIN has given it an origin, which it reports in GPS_GLOBAL_ORIGIN. On the
  wire everything is NED/FRD, converted from the world's ENU/FLU through ``companion.frames``.
* SET_MESSAGE_INTERVAL sets any message the emulator can build to a rate, stops it (−1) or
  restores PX4's default (0; off when PX4 has none). MAV_CMD_REQUEST_MESSAGE (and the legacy
  GET_HOME_POSITION and REQUEST_AUTOPILOT_CAPABILITIES) sends one at once. As on PX4, an interval
  for HEARTBEAT or for a message it cannot build is FAILED, and a request it has nothing to send
  for (a home without a global position, say) is DENIED.
* The commander's events go out as STATUSTEXT, as PX4 tells the operator why it refused to arm.
* Setpoints: SET_ATTITUDE_TARGET drives the commander's attitude setpoint. ``thrust_body`` is
  decoded from the raw payload, since pymavlink's ``common`` lacks it. Rate-only setpoints
  (mask 128) are counted, not flown. SET_ACTUATOR_CONTROL_TARGET (group 0) drives the mixer
  directly, but only when the emulated PX4 version is ≤ 1.13; later versions ignore it, as the
  real PX4 does.
* ODOMETRY with frame LOCAL_FRD (20) and a VISION/VIO/UNKNOWN estimator type is the external
  vision EKF2 fuses. It goes to ``commander.external_pose``. Other frames are counted as
  wrong-frame; MOCAP estimator type is counted as ignored, since PX4 routes it to a topic EKF2
  does not read.
* Messages from system ids other than the companion's are ignored and counted.

One thread steps the world to wall-clock time in short chunks, so the link stays responsive,
and records what it saw (modes, setpoints, odometry, commands) for tests to read. It holds
``world_lock`` whenever it touches the world. Other emulators on the same world (joints, spool,
mocap) should take that lock around their own world calls; it can be passed in to share one.
"""

from __future__ import annotations

import math
import select
import socket
import struct
import threading
import time
from contextlib import AbstractContextManager
from dataclasses import dataclass
from typing import Mapping

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from companion import frames
from companion.types import ActuatorSetpoint, AttitudeSetpoint, FlightMode, PoseSample

from ..world import EV_FRESH_S, IDLE_THRUST_NORM, CommandResult, SimWorld

VEHICLE_SYSID = 1
AUTOPILOT_COMPID = 1
DEFAULT_PX4_VERSION = (1, 15, 4)  # a current release; (1, 13, x) for the actuator-control mode
FORCE_MAGIC = 21196.0  # COMPONENT_ARM_DISARM param2: force (disarm in the air = kill)
PHYSICS_CHUNK_S = 0.005  # physics advanced between socket polls
MAX_DATAGRAMS_PER_POLL = 64
_DUE_TOLERANCE_S = 1e-4  # a stream this close to due is sent now rather than after another poll [ASM]

# PX4 main modes and AUTO sub-modes [SRC: PX4 px4_custom_mode.h]
_MAIN_MANUAL, _MAIN_POSCTL, _MAIN_AUTO, _MAIN_OFFBOARD, _MAIN_STABILIZED = 1, 3, 4, 6, 7
_SUB_TAKEOFF, _SUB_LOITER, _SUB_RTL, _SUB_LAND = 2, 3, 5, 6
_MODE_ENCODING = {
    FlightMode.MANUAL: (_MAIN_MANUAL, 0),
    FlightMode.STABILIZED: (_MAIN_STABILIZED, 0),
    FlightMode.POSITION: (_MAIN_POSCTL, 0),
    FlightMode.HOLD: (_MAIN_AUTO, _SUB_LOITER),
    FlightMode.OFFBOARD: (_MAIN_OFFBOARD, 0),
    FlightMode.TAKEOFF: (_MAIN_AUTO, _SUB_TAKEOFF),
    FlightMode.LAND: (_MAIN_AUTO, _SUB_LAND),
    FlightMode.RETURN: (_MAIN_AUTO, _SUB_RTL),
    FlightMode.TERMINATE: (_MAIN_MANUAL, 0),  # PX4 reports termination as MANUAL + FLIGHT_TERMINATION state
}

# PX4's INT32 parameters among those served (enums, bitmasks, booleans); the rest are REAL32.
INT32_PARAMS = frozenset({
    "COM_OBL_RC_ACT", "COM_RC_IN_MODE", "COM_RCL_EXCEPT", "NAV_DLL_ACT", "NAV_RCL_ACT", "EKF2_EV_CTRL",
    "EKF2_HGT_REF", "EKF2_AID_MASK", "EKF2_HGT_MODE", "SYS_FAILURE_EN", "COM_DLL_EXCEPT", "EKF2_NOAID_TOUT",
})

# The streams PX4's onboard MAVLink mode sends by default, at its rates [SRC: PX4-Autopilot
# src/modules/mavlink/mavlink_main.cpp, streams_mode_onboard, main at 002d0ab4fd6a (2026); the
# MAVLINK_MODE_ONBOARD case of configure_streams_to_default at 51c6bbd58af3 (PX4 ≤ 1.13) has the
# same rate for every stream below]. Listed are those PX4 emits on this vehicle: a PX4
# stream sends only when its uORB topic is published, and here nothing publishes the sources of
# CAMERA_TRIGGER, CAMERA_IMAGE_CAPTURED, MOUNT_ORIENTATION, GIMBAL_* (no camera, no gimbal),
# DISTANCE_SENSOR, OBSTACLE_DISTANCE, OPTICAL_FLOW_RAD (no such sensor), GPS_RAW_INT, GPS2_RAW,
# GPS_STATUS, GNSS_INTEGRITY (no GNSS), RC_CHANNELS (no RC receiver), WIND_COV (EKF2 estimates
# wind only with airspeed or drag fusion), NAV_CONTROLLER_OUTPUT, POSITION_TARGET_GLOBAL_INT,
# ORBIT_EXECUTION_STATUS, TIME_ESTIMATE_TO_TARGET (fixed-wing, mission and orbit controllers),
# DEBUG*, NAMED_VALUE_FLOAT, nor [ASM: none of that hardware] ESC_INFO, ESC_STATUS, RAW_RPM,
# EFI_STATUS, HYGROMETER_SENSOR, ADSB_VEHICLE, OPEN_DRONE_ID_*.
# PX4 does send these, but they are not emulated (no MAVSDK Telemetry subscription reads them, and
# the world does not expose their source): SERVO_OUTPUT_RAW_0 10 Hz, POSITION_TARGET_LOCAL_NED
# 10 Hz, VIBRATION 0.5 Hz, LINK_NODE_STATUS 1 Hz, AVAILABLE_MODES 0.3 Hz, CURRENT_MODE 0.5 Hz.
DEFAULT_STREAM_RATES_HZ = {
    mavlink.MAVLINK_MSG_ID_HEARTBEAT: 1.0,  # SRC: mavlink_main.cpp, "constant rate stream, rate never adjusted"
    mavlink.MAVLINK_MSG_ID_TIMESYNC: 10.0,  # SRC
    mavlink.MAVLINK_MSG_ID_HIGHRES_IMU: 50.0,  # SRC
    mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 30.0,  # SRC
    mavlink.MAVLINK_MSG_ID_ATTITUDE: 100.0,  # SRC
    mavlink.MAVLINK_MSG_ID_ALTITUDE: 10.0,  # SRC
    mavlink.MAVLINK_MSG_ID_ODOMETRY: 30.0,  # SRC
    mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: 50.0,  # SRC
    mavlink.MAVLINK_MSG_ID_ATTITUDE_TARGET: 10.0,  # SRC
    mavlink.MAVLINK_MSG_ID_BATTERY_STATUS: 0.5,  # SRC
    mavlink.MAVLINK_MSG_ID_ESTIMATOR_STATUS: 1.0,  # SRC
    mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 5.0,  # SRC
    mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 50.0,  # SRC
    mavlink.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN: 1.0,  # SRC; sent only when the origin changes
    mavlink.MAVLINK_MSG_ID_HOME_POSITION: 0.5,  # SRC
    mavlink.MAVLINK_MSG_ID_PING: 1.0,  # SRC
    mavlink.MAVLINK_MSG_ID_SCALED_PRESSURE: 1.0,  # SRC (main; absent from the ≤ 1.13 table)
    mavlink.MAVLINK_MSG_ID_SYS_STATUS: 5.0,  # SRC
    mavlink.MAVLINK_MSG_ID_SYSTEM_TIME: 1.0,  # SRC
    mavlink.MAVLINK_MSG_ID_VFR_HUD: 10.0,  # SRC
}
# LOCAL_POSITION_NED on every EKF2 update, valid or not, from this version on [SRC: PX4 PR 20389,
# merged 2022-10, "always publish on update, not just when xy and v_xy valid"]
LOCAL_POSITION_UNAIDED_FROM = (1, 14)

_SENSORS = (mavlink.MAV_SYS_STATUS_SENSOR_3D_GYRO | mavlink.MAV_SYS_STATUS_SENSOR_3D_ACCEL
            | mavlink.MAV_SYS_STATUS_SENSOR_3D_MAG | mavlink.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
            | mavlink.MAV_SYS_STATUS_SENSOR_VISION_POSITION | mavlink.MAV_SYS_STATUS_AHRS
            | mavlink.MAV_SYS_STATUS_SENSOR_BATTERY | mavlink.MAV_SYS_STATUS_PREARM_CHECK)
_EV_DEPENDENT = mavlink.MAV_SYS_STATUS_SENSOR_VISION_POSITION | mavlink.MAV_SYS_STATUS_PREARM_CHECK
_CAPABILITIES = (mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_FLOAT | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
                 | mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_INT | mavlink.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
                 | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
                 | mavlink.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET
                 | mavlink.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
                 | mavlink.MAV_PROTOCOL_CAPABILITY_FLIGHT_TERMINATION | mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2)
_ATTITUDE_MASK_THRUST_BODY = 32  # not in pymavlink 2.4.50's common dialect
_ATTITUDE_MASK_IGNORE_THROTTLE = 64
_ATTITUDE_MASK_IGNORE_ATTITUDE = 128
_THRUST_BODY_OFFSET = 39  # byte offset of thrust_body[3] in the SET_ATTITUDE_TARGET payload
_MAVLINK2_HEADER_LEN = 10
_FUSED_ESTIMATORS = (mavlink.MAV_ESTIMATOR_TYPE_UNKNOWN, mavlink.MAV_ESTIMATOR_TYPE_VISION,
                     mavlink.MAV_ESTIMATOR_TYPE_VIO)
_UINT16_UNKNOWN = 0xFFFF
_HIGHRES_IMU_FIELDS = (0b111111 | mavlink.HIGHRES_IMU_UPDATED_ABS_PRESSURE | mavlink.HIGHRES_IMU_UPDATED_PRESSURE_ALT
                       | mavlink.HIGHRES_IMU_UPDATED_TEMPERATURE)  # accel, gyro and the barometer
# EKF2's solution status fusing vision position, height and velocity, and unaided
# [SRC: Ekf::get_ekf_soln_status; ASM: vision is its only height source]
_AIDED_SOLUTION = (mavlink.ESTIMATOR_ATTITUDE | mavlink.ESTIMATOR_VELOCITY_HORIZ | mavlink.ESTIMATOR_VELOCITY_VERT
                   | mavlink.ESTIMATOR_POS_HORIZ_REL | mavlink.ESTIMATOR_POS_HORIZ_ABS | mavlink.ESTIMATOR_POS_VERT_ABS
                   | mavlink.ESTIMATOR_PRED_POS_HORIZ_REL | mavlink.ESTIMATOR_PRED_POS_HORIZ_ABS)
_UNAIDED_SOLUTION = mavlink.ESTIMATOR_ATTITUDE | mavlink.ESTIMATOR_CONST_POS_MODE
_STATUSTEXT_LEN = 50  # SRC: MAVLink STATUSTEXT text[50]; longer events are cut, not chunked [ASM]
ROOM_TEMPERATURE_DEGC = 20.0  # ASM
ROOM_ALTITUDE_M = 0.0  # the room's floor in the standard atmosphere [ASM: sea level]
SEA_LEVEL_PRESSURE_PA = 101325.0  # SRC: ISA
ISA_LAPSE_PER_M = 0.0065 / 288.15  # SRC: ISA troposphere, lapse rate / sea-level temperature
ISA_PRESSURE_EXPONENT = 5.25588  # SRC: ISA troposphere, g M / (R L)
EARTH_RADIUS_M = 6371000.0  # SRC: PX4 lib/geo CONSTANTS_RADIUS_OF_EARTH


@dataclass(frozen=True)
class Estimate:
    """What the emulated EKF2 publishes as its local position and velocity (NED)."""

    pos_ned_m: np.ndarray
    vel_ned_m_s: np.ndarray
    aided: bool  # fusing external vision: position and velocity valid


@dataclass(frozen=True)
class ModeChange:
    t_wall_s: float
    t_world_s: float  # the commander's clock: its timeouts (COM_OF_LOSS_T, …) run on this one
    mode: FlightMode


@dataclass(frozen=True)
class SetpointRecord:
    """One SET_ATTITUDE_TARGET as it arrived (NED/FRD, raw fields)."""

    t_wall_s: float
    t_world_s: float
    type_mask: int
    q_ned_frd: tuple[float, float, float, float]
    body_rates_frd_rad_s: tuple[float, float, float]
    thrust: float
    thrust_body: tuple[float, float, float]
    payload_len: int
    source: tuple[int, int]


@dataclass(frozen=True)
class ActuatorRecord:
    t_wall_s: float
    group: int
    controls: tuple[float, ...]


@dataclass(frozen=True)
class OdometryRecord:
    t_wall_s: float
    frame_id: int
    child_frame_id: int
    estimator_type: int
    pos_ned_m: tuple[float, float, float]
    q_ned_frd: tuple[float, float, float, float]
    pose_covariance: tuple[float, ...]
    velocity_covariance: tuple[float, ...]
    quality: int


@dataclass(frozen=True)
class CommandRecord:
    t_wall_s: float
    command: int
    params: tuple[float, ...]
    result: int


@dataclass
class EmulatorCounters:
    foreign: int = 0  # from a system id other than the companion's
    bad_frames: int = 0  # CRC errors, truncated frames
    odometry_good: int = 0
    odometry_wrong_frame: int = 0
    odometry_ignored_estimator: int = 0
    odometry_rejected: int = 0  # non-finite pose
    rate_setpoints_ignored: int = 0
    actuator_controls_ignored: int = 0
    rejected_setpoints: int = 0  # non-finite or zero-norm
    params_refused: int = 0


class _DatagramWriter:
    """The file pymavlink's encoder writes to: one datagram per message, to the companion."""

    def __init__(self, sock: socket.socket):
        self.sock = sock
        self.peer: tuple[str, int] | None = None
        self.send_errors = 0

    def write(self, data: bytes) -> None:
        if self.peer is not None:
            try:
                self.sock.sendto(data, self.peer)
            except OSError:  # the companion's port went away: like a radio link, keep going
                self.send_errors += 1


class Px4Emulator:
    """A PX4-like vehicle over ``world``; ``url`` is what MAVSDK connects to.

    By default the emulator binds an ephemeral port and learns the companion's address from the
    first message it receives (``udpout://`` on the MAVSDK side). With ``companion_port`` it
    sends to a MAVSDK that listens there instead (``udpin://``).
    """

    def __init__(self, world: SimWorld, *, params: Mapping[str, float] | None = None,
                 px4_version: tuple[int, int, int] = DEFAULT_PX4_VERSION, host: str = "127.0.0.1",
                 companion_port: int | None = None, companion_sysid: int = 1,
                 stream_rates_hz: Mapping[int, float] | None = None, world_lock: AbstractContextManager | None = None):
        self.world = world
        self.world_lock = world_lock if world_lock is not None else threading.RLock()
        world.commander.params.update(params or {})
        self.px4_version = tuple(px4_version)
        self.companion_sysid = companion_sysid
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._sock.bind((host, 0))
        self._sock.setblocking(False)
        self._writer = _DatagramWriter(self._sock)
        self._companion_port = companion_port
        if companion_port is not None:
            self._writer.peer = (host, companion_port)
        self._encoder = mavlink.MAVLink(self._writer, srcSystem=VEHICLE_SYSID, srcComponent=AUTOPILOT_COMPID)
        self._parser = mavlink.MAVLink(None)
        self._parser.robust_parsing = True
        self._periods_s = {msg_id: 1.0 / hz for msg_id, hz in {**DEFAULT_STREAM_RATES_HZ, **(stream_rates_hz or {})}.items()}
        self._next_due: dict[int, float] = {}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="px4-emulator", daemon=True)
        self._wall0 = math.nan
        self._world_t0 = world.t_s
        # home: where the vehicle rests at start-up [ASM: PX4 sets it there, level, at the start heading]
        self._home_ned_m = frames.enu_to_ned(world.plant.pos_enu_m)
        q_start_ned_frd = frames.quat_enu_flu_to_ned_frd(world.plant.q_wxyz)
        self._home_heading_rad = float(frames.quat_to_euler_zyx(q_start_ned_frd)[2])
        self._held_pos_ned_m = np.zeros(3)  # EKF2 starts at its local origin
        self._attitude_t_s = math.nan
        self._attitude: tuple[np.ndarray, np.ndarray] | None = None
        self._global_origin: tuple[float, float, float] | None = None  # lat °, lon °, alt m AMSL
        self._announced_origin: tuple[float, float, float] | None = None
        self._events_told = len(world.commander.events)
        self._ping_seq = 0
        self._shown_state: tuple | None = None
        self.counters = EmulatorCounters()
        self.mode_history: list[ModeChange] = []
        self.setpoints: list[SetpointRecord] = []
        self.actuator_controls: list[ActuatorRecord] = []
        self.odometry: list[OdometryRecord] = []
        self.commands: list[CommandRecord] = []
        self.heartbeats_from_companion = 0
        # while armed: how far the world fell furthest behind wall-clock time, and the world's time
        # then; one tuple, replaced whole, so that another thread never reads half of it
        self.max_lag: tuple[float, float] = (0.0, math.nan)
        self.world_t_s = 0.0  # the world's time after the last physics chunk, for other threads
        self.error: Exception | None = None  # what stopped the emulator thread, if anything

    # --- lifecycle ------------------------------------------------------------------------------

    @property
    def port(self) -> int:
        return self._sock.getsockname()[1]

    @property
    def stream_rates_hz(self) -> dict[int, float]:
        """The telemetry streams now scheduled, by message id."""
        return {msg_id: 1.0 / period_s for msg_id, period_s in self._periods_s.items()}

    @property
    def url(self) -> str:
        """The MAVSDK connection URL for this vehicle (``udpout://`` unless a companion port was given)."""
        host = self._sock.getsockname()[0]
        if self._companion_port is not None:
            return f"udpin://{host}:{self._companion_port}"
        return f"udpout://{host}:{self.port}"

    def start(self) -> "Px4Emulator":
        self._wall0 = time.monotonic()
        self._thread.start()
        return self

    def close(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join()
        self._sock.close()

    def __enter__(self) -> "Px4Emulator":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()

    # --- the thread -------------------------------------------------------------------------------

    def _run(self) -> None:
        try:
            self._serve()
        except Exception as exc:  # a crashed vehicle goes silent, as a dead autopilot would
            self.error = exc
            raise

    def _serve(self) -> None:
        while not self._stop.is_set():
            with self.world_lock:
                self._receive()
                now = time.monotonic()
                target_s = self._world_t0 + (now - self._wall0)
                self.world.step_to(min(target_s, self.world.t_s + PHYSICS_CHUNK_S))
                self.world_t_s = self.world.t_s
                lag_s = target_s - self.world_t_s
                if lag_s > self.max_lag[0] and self.world.commander.armed:
                    self.max_lag = (lag_s, self.world_t_s)
                self._show_state(now)
                self._send_streams(now)
            next_due = min(self._next_due.values(), default=now + PHYSICS_CHUNK_S)
            behind = target_s - self.world.t_s > PHYSICS_CHUNK_S
            wait_s = 0.0 if behind else min(PHYSICS_CHUNK_S, max(0.0, next_due - now))
            select.select([self._sock], [], [], wait_s)

    def _receive(self) -> None:
        for _ in range(MAX_DATAGRAMS_PER_POLL):
            try:
                data, address = self._sock.recvfrom(65535)
            except BlockingIOError:
                return
            for msg in self._parser.parse_buffer(data) or []:
                if msg.get_type() == "BAD_DATA":
                    self.counters.bad_frames += 1
                elif msg.get_srcSystem() != self.companion_sysid:
                    self.counters.foreign += 1
                else:
                    if self._companion_port is None and self._writer.peer != address:
                        # like PX4 on UDP: answer wherever the companion speaks from (a restarted
                        # companion comes back on a new port); a first contact gets a heartbeat at once
                        self._writer.peer = address
                        self._send_heartbeat()
                    self._handle(msg, time.monotonic())

    def _handle(self, msg, now: float) -> None:
        handler = self._handlers.get(msg.get_type())
        if handler is not None:
            handler(self, msg, now)
            self._show_state(now)

    # --- commands ---------------------------------------------------------------------------

    def _on_command_long(self, msg, now: float) -> None:
        if msg.target_system not in (0, VEHICLE_SYSID):
            return
        params = (msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7)
        self._command(msg, msg.command, params, now)

    def _on_command_int(self, msg, now: float) -> None:
        if msg.target_system not in (0, VEHICLE_SYSID):
            return
        params = (msg.param1, msg.param2, msg.param3, msg.param4, float(msg.x), float(msg.y), msg.z)
        self._command(msg, msg.command, params, now)

    def _command(self, msg, command: int, params: tuple[float, ...], now: float) -> None:
        result, reply = self._execute(command, params)
        self.commands.append(CommandRecord(now, command, params, int(result)))
        self._encoder.send(mavlink.MAVLink_command_ack_message(
            command, int(result), 0, 0, msg.get_srcSystem(), msg.get_srcComponent()))
        if reply is not None:
            self._encoder.send(reply)

    def _execute(self, command: int, p: tuple[float, ...]):
        """(MAV_RESULT, message to send after the ACK or None)."""
        c = self.world.commander
        if command == mavlink.MAV_CMD_COMPONENT_ARM_DISARM:
            arm = _as_int(p[0])
            if arm == 1:
                return c.arm(), None  # a forced arm gets the same checks: the commander has no bypass
            if arm == 0:
                return (c.kill() if p[1] == FORCE_MAGIC else c.disarm()), None
            return CommandResult.DENIED, None
        if command == mavlink.MAV_CMD_DO_SET_MODE:
            mode = _decode_mode(p[0], p[1], p[2])
            return (c.set_mode(mode) if mode is not None else CommandResult.UNSUPPORTED), None
        if command == mavlink.MAV_CMD_NAV_LAND:
            return c.land(), None
        if command == mavlink.MAV_CMD_DO_FLIGHTTERMINATION:
            return (c.kill() if _as_int(p[0]) == 1 else CommandResult.ACCEPTED), None
        if command == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL:
            return self._set_interval(_as_int(p[0]), p[1]), None
        if command == mavlink.MAV_CMD_REQUEST_MESSAGE:
            return self._request(_as_int(p[0]))
        if command == mavlink.MAV_CMD_GET_HOME_POSITION:
            return self._request(mavlink.MAVLINK_MSG_ID_HOME_POSITION)
        if command == mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            return self._request(mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
        return CommandResult.UNSUPPORTED, None

    def _request(self, msg_id: int | None):
        """PX4 builds the message at once; DENIED when it has nothing to send [SRC: mavlink_receiver.cpp
        handle_request_message_command]."""
        if msg_id == mavlink.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN:
            self._announced_origin = None  # the on-change stream sends on request too
        builder = self._builders.get(msg_id)
        reply = builder(self) if builder is not None else None
        return (CommandResult.ACCEPTED if reply is not None else CommandResult.DENIED), reply

    def _set_interval(self, msg_id: int | None, interval_us: float) -> CommandResult:
        # FAILED for HEARTBEAT and for what has no stream [SRC: mavlink_receiver.cpp set_message_interval]
        if msg_id not in self._builders or msg_id == mavlink.MAVLINK_MSG_ID_HEARTBEAT or not math.isfinite(interval_us):
            return CommandResult.FAILED
        if interval_us < 0:
            self._periods_s.pop(msg_id, None)
        elif interval_us == 0:
            if msg_id in DEFAULT_STREAM_RATES_HZ:
                self._periods_s[msg_id] = 1.0 / DEFAULT_STREAM_RATES_HZ[msg_id]
            else:
                self._periods_s.pop(msg_id, None)
        else:
            self._periods_s[msg_id] = interval_us * 1e-6
        self._next_due.pop(msg_id, None)
        return CommandResult.ACCEPTED

    # --- setpoints and odometry ----------------------------------------------------------------

    def _on_set_attitude_target(self, msg, now: float) -> None:
        if msg.target_system != VEHICLE_SYSID:
            return
        raw = msg.get_msgbuf()
        payload = bytes(raw[_MAVLINK2_HEADER_LEN:_MAVLINK2_HEADER_LEN + raw[1]]) if raw[0] == mavlink.PROTOCOL_MARKER_V2 else b""
        thrust_body = struct.unpack_from("<3f", payload.ljust(_THRUST_BODY_OFFSET + 12, b"\0"), _THRUST_BODY_OFFSET)
        record = SetpointRecord(now, self.world.t_s, msg.type_mask, tuple(msg.q),
                                (msg.body_roll_rate, msg.body_pitch_rate, msg.body_yaw_rate),
                                msg.thrust, thrust_body, len(payload), (msg.get_srcSystem(), msg.get_srcComponent()))
        self.setpoints.append(record)
        if msg.type_mask & _ATTITUDE_MASK_IGNORE_ATTITUDE:
            self.counters.rate_setpoints_ignored += 1  # the commander flies attitude setpoints only
            return
        if msg.type_mask & _ATTITUDE_MASK_IGNORE_THROTTLE:
            self.counters.rejected_setpoints += 1  # no thrust: not proof of life for PX4 either
            return
        q_ned = np.asarray(msg.q, dtype=float)
        thrust = -thrust_body[2] if msg.type_mask & _ATTITUDE_MASK_THRUST_BODY else msg.thrust
        if not (np.all(np.isfinite(q_ned)) and np.linalg.norm(q_ned) > 0.5 and math.isfinite(thrust)):
            self.counters.rejected_setpoints += 1
            return
        q_enu = frames.quat_ned_frd_to_enu_flu(q_ned)
        self.world.commander.offboard_setpoint(AttitudeSetpoint(q_wxyz=q_enu, thrust_norm=float(thrust), t_s=self.world.t_s))

    def _on_set_actuator_control_target(self, msg, now: float) -> None:
        if msg.target_system != VEHICLE_SYSID:
            return
        self.actuator_controls.append(ActuatorRecord(now, msg.group_mlx, tuple(msg.controls)))
        controls = np.asarray(msg.controls[:4], dtype=float)
        if self.px4_version[:2] > (1, 13) or msg.group_mlx != 0:
            self.counters.actuator_controls_ignored += 1  # control allocation (1.14+) has no such input
            return
        if not np.all(np.isfinite(controls)):
            self.counters.rejected_setpoints += 1
            return
        torque_flu = frames.frd_to_flu(controls[:3])
        self.world.commander.offboard_setpoint(
            ActuatorSetpoint(torque_norm_flu=torque_flu, thrust_norm=float(controls[3]), t_s=self.world.t_s))

    def _on_odometry(self, msg, now: float) -> None:
        record = OdometryRecord(now, msg.frame_id, msg.child_frame_id, msg.estimator_type, (msg.x, msg.y, msg.z),
                                tuple(msg.q), tuple(msg.pose_covariance), tuple(msg.velocity_covariance), msg.quality)
        self.odometry.append(record)
        if msg.frame_id != mavlink.MAV_FRAME_LOCAL_FRD:
            self.counters.odometry_wrong_frame += 1
            return
        if msg.estimator_type not in _FUSED_ESTIMATORS:
            self.counters.odometry_ignored_estimator += 1
            return
        pos_ned = np.array([msg.x, msg.y, msg.z], dtype=float)
        q_ned = np.asarray(msg.q, dtype=float)
        if not (np.all(np.isfinite(pos_ned)) and np.all(np.isfinite(q_ned)) and np.linalg.norm(q_ned) > 0.5):
            self.counters.odometry_rejected += 1
            return
        self.counters.odometry_good += 1
        self.world.commander.external_pose(PoseSample(
            t_s=self.world.t_s, pos_enu_m=frames.ned_to_enu(pos_ned), q_wxyz=frames.quat_ned_frd_to_enu_flu(q_ned)))

    def _on_set_gps_global_origin(self, msg, now: float) -> None:
        if msg.target_system != VEHICLE_SYSID:
            return
        lat_deg, lon_deg, alt_m = msg.latitude * 1e-7, msg.longitude * 1e-7, msg.altitude * 1e-3
        if abs(lat_deg) <= 90.0 and abs(lon_deg) <= 180.0:
            self._global_origin = (lat_deg, lon_deg, alt_m)  # EKF2 takes it: it is not GNSS-aided
        _, reply = self._request(mavlink.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN)  # PX4 answers with the origin
        if reply is not None:
            self._encoder.send(reply)

    # --- parameters -----------------------------------------------------------------------------

    def _on_param_request_list(self, msg, now: float) -> None:
        if msg.target_system == VEHICLE_SYSID:
            for index, name in enumerate(self._param_names()):
                self._send_param(name, index)

    def _on_param_request_read(self, msg, now: float) -> None:
        if msg.target_system != VEHICLE_SYSID:
            return
        names = self._param_names()
        if msg.param_index >= 0:
            if msg.param_index < len(names):
                self._send_param(names[msg.param_index], msg.param_index)
        elif msg.param_id in names:
            self._send_param(msg.param_id, names.index(msg.param_id))

    def _on_param_set(self, msg, now: float) -> None:
        if msg.target_system != VEHICLE_SYSID:
            return
        names = self._param_names()
        expected = _param_type(msg.param_id)
        if msg.param_id not in names or msg.param_type != expected:
            self.counters.params_refused += 1  # PX4 refuses unknown names and type mismatches silently
            return
        value = _decode_param(msg.param_value, expected)
        if not math.isfinite(value):
            self.counters.params_refused += 1
            return
        self.world.commander.params[msg.param_id] = value
        self._send_param(msg.param_id, names.index(msg.param_id))

    def _param_names(self) -> list[str]:
        return sorted(self.world.commander.params)

    def _send_param(self, name: str, index: int) -> None:
        kind = _param_type(name)
        value = self.world.commander.params[name]
        self._encoder.send(mavlink.MAVLink_param_value_message(
            name.encode(), _encode_param(value, kind), kind, len(self.world.commander.params), index))

    # --- small replies ------------------------------------------------------------------------

    def _on_heartbeat(self, msg, now: float) -> None:
        self.heartbeats_from_companion += 1

    def _on_timesync(self, msg, now: float) -> None:
        if msg.tc1 == 0:
            self._encoder.send(mavlink.MAVLink_timesync_message(time.monotonic_ns(), msg.ts1))

    def _on_ping(self, msg, now: float) -> None:
        if msg.target_system == 0:
            self._encoder.send(mavlink.MAVLink_ping_message(msg.time_usec, msg.seq, msg.get_srcSystem(),
                                                            msg.get_srcComponent()))

    _handlers = {
        "COMMAND_LONG": _on_command_long,
        "COMMAND_INT": _on_command_int,
        "SET_ATTITUDE_TARGET": _on_set_attitude_target,
        "SET_ACTUATOR_CONTROL_TARGET": _on_set_actuator_control_target,
        "ODOMETRY": _on_odometry,
        "SET_GPS_GLOBAL_ORIGIN": _on_set_gps_global_origin,
        "PARAM_REQUEST_LIST": _on_param_request_list,
        "PARAM_REQUEST_READ": _on_param_request_read,
        "PARAM_SET": _on_param_set,
        "HEARTBEAT": _on_heartbeat,
        "TIMESYNC": _on_timesync,
        "PING": _on_ping,
    }

    # --- outgoing state ---------------------------------------------------------------------

    def _ev_fresh(self) -> bool:
        return self.world.t_s - self.world.commander.ev_pose_t_s <= EV_FRESH_S

    def _show_state(self, now: float) -> None:
        """Tell new commander events; record and announce (extra HEARTBEAT, SYS_STATUS first) any
        change of mode, arming or health."""
        c = self.world.commander
        self._tell_events()
        state = (c.mode, c.armed, self._ev_fresh())
        if state == self._shown_state:
            return
        previous, self._shown_state = self._shown_state, state
        if previous is None or previous[0] is not state[0]:
            self.mode_history.append(ModeChange(now, self.world.t_s, state[0]))
        if self._writer.peer is not None:
            self._encoder.send(self._sys_status())
            self._send_heartbeat()

    def _send_streams(self, now: float) -> None:
        if self._writer.peer is None:
            return
        for msg_id, period_s in list(self._periods_s.items()):
            due = self._next_due.get(msg_id, now)  # a stream just (re)configured goes out at once
            if now + _DUE_TOLERANCE_S >= due:
                # then on a grid of its period counted from start-up, so that streams of commensurate
                # rates fall due together and share one world snapshot
                slots_s = math.floor((now + _DUE_TOLERANCE_S - self._wall0) / period_s) + 1
                self._next_due[msg_id] = self._wall0 + slots_s * period_s
                message = self._builders[msg_id](self)
                if message is not None:
                    self._encoder.send(message)

    def _tell_events(self) -> None:
        events = self.world.commander.events
        if self._writer.peer is not None:
            for _, what in events[self._events_told:]:
                # [ASM: PX4 reports refusals and failsafes as critical, the rest as information]
                refused = "denied" in what or "failsafe" in what
                severity = mavlink.MAV_SEVERITY_CRITICAL if refused else mavlink.MAV_SEVERITY_INFO
                self._encoder.send(mavlink.MAVLink_statustext_message(severity, what.encode()[:_STATUSTEXT_LEN]))
        self._events_told = len(events)

    def _send_heartbeat(self) -> None:
        self._encoder.send(self._heartbeat())

    def _heartbeat(self):
        c = self.world.commander
        main, sub = _MODE_ENCODING.get(c.mode, (_MAIN_POSCTL, 0))
        base_mode = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (mavlink.MAV_MODE_FLAG_SAFETY_ARMED if c.armed else 0)
        if c.mode is FlightMode.TERMINATE:
            status = mavlink.MAV_STATE_FLIGHT_TERMINATION
        else:
            status = mavlink.MAV_STATE_ACTIVE if c.armed else mavlink.MAV_STATE_STANDBY
        return mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4, base_mode,
                                                 (main << 16) | (sub << 24), status, 3)

    def _sys_status(self):
        health = _SENSORS if self._ev_fresh() else _SENSORS & ~_EV_DEPENDENT
        volts_mv = int(self.world.telemetry().battery_v * 1000)
        return mavlink.MAVLink_sys_status_message(_SENSORS, _SENSORS, health, 0, volts_mv, -1, -1, 0, 0, 0, 0, 0, 0)

    def _battery_status(self):
        volts_mv = int(self.world.telemetry().battery_v * 1000)
        return mavlink.MAVLink_battery_status_message(
            0, mavlink.MAV_BATTERY_FUNCTION_ALL, mavlink.MAV_BATTERY_TYPE_LIPO, 0x7FFF,
            [volts_mv] + [_UINT16_UNKNOWN] * 9, -1, -1, -1, -1)

    def _extended_sys_state(self):
        c = self.world.commander
        if self.world.plant.on_ground:
            landed = mavlink.MAV_LANDED_STATE_ON_GROUND
        elif c.mode is FlightMode.LAND:
            landed = mavlink.MAV_LANDED_STATE_LANDING
        else:
            landed = mavlink.MAV_LANDED_STATE_IN_AIR
        return mavlink.MAVLink_extended_sys_state_message(mavlink.MAV_VTOL_STATE_UNDEFINED, landed)

    # --- what the emulated EKF2 and sensors report ------------------------------------------------

    def _attitude_ned_frd(self) -> tuple[np.ndarray, np.ndarray]:
        """(q_ned_frd, body rates FRD in rad/s): the PX4 stand-in's own estimate (sim/px4_estimator.py),
        as EKF2's. Computed once per world step: several streams fall due together and the
        conversion is not cheap."""
        t_s, est = self.world.t_s, self.world.estimator
        if self._attitude_t_s != t_s:
            self._attitude = (frames.quat_enu_flu_to_ned_frd(est.q_wxyz), frames.flu_to_frd(est.rates_flu_rad_s))
            self._attitude_t_s = t_s
        return self._attitude

    def _heading_rad(self) -> float:
        """Heading in NED, [0, 2π)."""
        q_ned_frd, _ = self._attitude_ned_frd()
        return float(frames.quat_to_euler_zyx(q_ned_frd)[2]) % (2 * math.pi)

    def _estimate(self) -> Estimate:
        """Aided, the stand-in's estimated position and velocity; unaided, EKF2 holds the last
        position, at rest [ASM: its constant-position mode, without the dead-reckoning drift]."""
        if self._ev_fresh():
            est = self.world.estimator
            self._held_pos_ned_m = frames.enu_to_ned(est.pos_enu_m)
            return Estimate(self._held_pos_ned_m, frames.enu_to_ned(est.vel_enu_m_s), aided=True)
        return Estimate(self._held_pos_ned_m, np.zeros(3), aided=False)

    def _has_global_position(self, estimate: Estimate) -> bool:
        return estimate.aided and self._global_origin is not None

    def _geodetic(self, pos_ned_m: np.ndarray) -> tuple[float, float, float]:
        """(lat °, lon °, alt m AMSL) of a local NED position, about EKF2's global origin."""
        lat0_deg, lon0_deg, alt0_m = self._global_origin
        north_m, east_m, down_m = map(float, pos_ned_m)
        # DER: flat-earth projection about the origin; PX4's azimuthal-equidistant one differs by far
        # less than a millimetre across a room
        lat_deg = lat0_deg + math.degrees(north_m / EARTH_RADIUS_M)
        lon_deg = lon0_deg + math.degrees(east_m / (EARTH_RADIUS_M * math.cos(math.radians(lat0_deg))))
        return lat_deg, lon_deg, alt0_m - down_m

    def _baro_altitude_m(self) -> float:
        """The barometer's altitude AMSL: the room's plus the height in it [ASM: no baro noise or drift]."""
        return ROOM_ALTITUDE_M + float(self.world.plant.pos_enu_m[2])

    def _pressure_hpa(self) -> float:
        """Standard-atmosphere pressure at the barometer's altitude [DER: ISA troposphere]."""
        pa = SEA_LEVEL_PRESSURE_PA * (1.0 - ISA_LAPSE_PER_M * self._baro_altitude_m()) ** ISA_PRESSURE_EXPONENT
        return pa / 100.0

    def _thrust_norm(self) -> float:
        """The collective thrust PX4 is commanding, 0..1."""
        c = self.world.commander
        if not c.armed:
            return 0.0
        if c.mode is FlightMode.OFFBOARD and c.setpoint is not None:
            return float(c.setpoint.thrust_norm)
        # [ASM: PX4's own controllers idle on the ground and hover near MPC_THR_HOVER]
        return IDLE_THRUST_NORM if self.world.plant.on_ground else float(c.params["MPC_THR_HOVER"])

    # --- message builders: the message now, or None when PX4 would send nothing ---------------

    def _timesync(self):
        return mavlink.MAVLink_timesync_message(0, time.monotonic_ns())  # PX4 asks; the companion answers

    def _ping(self):
        self._ping_seq = (self._ping_seq + 1) & 0xFFFFFFFF
        return mavlink.MAVLink_ping_message(self._boot_us(), self._ping_seq, 0, 0)  # to everyone

    def _system_time(self):
        # [ASM: the companion has set PX4's clock, so PX4 sends the host's]
        return mavlink.MAVLink_system_time_message(time.time_ns() // 1000, self._boot_ms())

    def _attitude(self):
        q_ned_frd, rates_frd_rad_s = self._attitude_ned_frd()
        roll_rad, pitch_rad, yaw_rad = frames.quat_to_euler_zyx(q_ned_frd)
        return mavlink.MAVLink_attitude_message(self._boot_ms(), float(roll_rad), float(pitch_rad), float(yaw_rad),
                                                *map(float, rates_frd_rad_s))

    def _attitude_quaternion(self):
        q_ned_frd, rates_frd_rad_s = self._attitude_ned_frd()
        return mavlink.MAVLink_attitude_quaternion_message(self._boot_ms(), *map(float, q_ned_frd),
                                                           *map(float, rates_frd_rad_s))

    def _attitude_target(self):
        """The offboard attitude setpoint being flown. PX4 also reports its own controllers' in
        HOLD and LAND, which the world does not expose."""
        c = self.world.commander
        if c.mode is not FlightMode.OFFBOARD or not isinstance(c.setpoint, AttitudeSetpoint):
            return None
        q_ned_frd = frames.quat_enu_flu_to_ned_frd(c.setpoint.q_wxyz)
        # body rates: PX4's attitude-controller output, not modelled [ASM: 0]
        return mavlink.MAVLink_attitude_target_message(self._boot_ms(), 0, list(map(float, q_ned_frd)), 0.0, 0.0, 0.0,
                                                       float(c.setpoint.thrust_norm))

    def _highres_imu(self):
        imu = self.world.imu()
        if imu is None:
            return None
        acc_frd_m_s2, gyro_frd_rad_s = frames.flu_to_frd(imu.accel_flu_m_s2), frames.flu_to_frd(imu.gyro_flu_rad_s)
        return mavlink.MAVLink_highres_imu_message(int(imu.t_s * 1e6), *map(float, acc_frd_m_s2),
                                                   *map(float, gyro_frd_rad_s), 0.0, 0.0, 0.0, self._pressure_hpa(),
                                                   0.0, self._baro_altitude_m(), ROOM_TEMPERATURE_DEGC,
                                                   _HIGHRES_IMU_FIELDS)

    def _scaled_imu(self):
        imu = self.world.imu()
        if imu is None:
            return None
        acc_frd_mg = frames.flu_to_frd(imu.accel_flu_m_s2) / frames.GRAVITY_M_S2 * 1000.0
        gyro_frd_mrad_s = frames.flu_to_frd(imu.gyro_flu_rad_s) * 1000.0
        return mavlink.MAVLink_scaled_imu_message(self._boot_ms(), *map(_int16, acc_frd_mg),
                                                  *map(_int16, gyro_frd_mrad_s), 0, 0, 0,
                                                  round(ROOM_TEMPERATURE_DEGC * 100))  # no magnetometer model

    def _scaled_pressure(self):
        # no differential-pressure (airspeed) sensor: PX4 leaves press_diff at 0
        return mavlink.MAVLink_scaled_pressure_message(self._boot_ms(), self._pressure_hpa(), 0.0,
                                                       round(ROOM_TEMPERATURE_DEGC * 100), 0)

    def _local_position_ned(self):
        estimate = self._estimate()
        if not estimate.aided and self.px4_version[:2] < LOCAL_POSITION_UNAIDED_FROM:
            return None
        return mavlink.MAVLink_local_position_ned_message(self._boot_ms(), *map(float, estimate.pos_ned_m),
                                                          *map(float, estimate.vel_ned_m_s))

    def _odometry(self):
        """EKF2's odometry, published on every update, aided or not [SRC: EKF2 PublishOdometry]; the
        layout of PX4 ≥ 1.14 (velocity in NED, so the child frame is LOCAL_NED too)."""
        estimate = self._estimate()
        q_ned_frd, rates_frd_rad_s = self._attitude_ned_frd()
        unknown = [math.nan] * 21  # [ASM: the emulated EKF2 reports no variances]
        return mavlink.MAVLink_odometry_message(
            self._boot_us(), mavlink.MAV_FRAME_LOCAL_NED, mavlink.MAV_FRAME_LOCAL_NED,
            *map(float, estimate.pos_ned_m), list(map(float, q_ned_frd)), *map(float, estimate.vel_ned_m_s),
            *map(float, rates_frd_rad_s), unknown, unknown, 0, mavlink.MAV_ESTIMATOR_TYPE_AUTOPILOT, 0)

    def _altitude(self):
        """Baro altitude always; the estimator's heights only while aided [SRC: ALTITUDE.hpp; ASM:
        vision is EKF2's only height source]."""
        estimate = self._estimate()
        baro_m, unknown = self._baro_altitude_m(), math.nan
        if not estimate.aided:
            return mavlink.MAVLink_altitude_message(self._boot_us(), baro_m, *[unknown] * 5)
        down_m = float(estimate.pos_ned_m[2])
        if self._global_origin is not None:  # a global height, and a home altitude to be relative to
            amsl_m, relative_m = self._global_origin[2] - down_m, float(self._home_ned_m[2]) - down_m
        else:
            amsl_m, relative_m = baro_m, -down_m
        return mavlink.MAVLink_altitude_message(self._boot_us(), baro_m, amsl_m, -down_m, relative_m, unknown, unknown)

    def _vfr_hud(self):
        estimate = self._estimate()
        vel_ned_m_s = estimate.vel_ned_m_s
        if self._has_global_position(estimate):
            alt_m = self._geodetic(estimate.pos_ned_m)[2]
        else:
            alt_m = self._baro_altitude_m()  # PX4's fall-back
        climb_m_s = -float(vel_ned_m_s[2]) if estimate.aided else 0.0  # PX4 leaves it 0 when invalid
        return mavlink.MAVLink_vfr_hud_message(
            math.nan, math.hypot(float(vel_ned_m_s[0]), float(vel_ned_m_s[1])),  # no airspeed sensor: NaN
            int(math.degrees(self._heading_rad())), round(100.0 * self._thrust_norm()), alt_m, climb_m_s)

    def _estimator_status(self):
        """Solution flags by EKF2's rules [SRC: Ekf::get_ekf_soln_status, vision aiding position,
        height and velocity]; innovations and accuracies of an exact estimate [ASM]."""
        aided = self._estimate().aided
        flags = _AIDED_SOLUTION if aided else _UNAIDED_SOLUTION
        accuracy_m = 0.0 if aided else math.nan
        return mavlink.MAVLink_estimator_status_message(self._boot_us(), flags, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0,
                                                        accuracy_m, accuracy_m)

    def _global_position_int(self):
        estimate = self._estimate()
        if not self._has_global_position(estimate):
            return None  # EKF2 publishes no global position
        lat_deg, lon_deg, alt_m = self._geodetic(estimate.pos_ned_m)
        home_alt_m = self._geodetic(self._home_ned_m)[2]
        vel_ned_cm_s = estimate.vel_ned_m_s * 100.0
        return mavlink.MAVLink_global_position_int_message(
            self._boot_ms(), round(lat_deg * 1e7), round(lon_deg * 1e7), round(alt_m * 1000),
            round((alt_m - home_alt_m) * 1000), *map(_int16, vel_ned_cm_s),
            round(math.degrees(self._heading_rad()) * 100) % 36000)

    def _gps_global_origin(self):
        origin = self._global_origin
        if origin is None or origin == self._announced_origin:
            return None  # PX4 sends it when the origin changes, and on request
        self._announced_origin = origin
        lat_deg, lon_deg, alt_m = origin
        return mavlink.MAVLink_gps_global_origin_message(round(lat_deg * 1e7), round(lon_deg * 1e7),
                                                         round(alt_m * 1000), self._boot_us())

    def _home_position(self):
        if not self._has_global_position(self._estimate()):
            return None  # PX4 sends home only once it has a global one [SRC: HOME_POSITION.hpp, valid_hpos]
        lat_deg, lon_deg, alt_m = self._geodetic(self._home_ned_m)
        q_home = frames.euler_zyx_to_quat(np.array([0.0, 0.0, self._home_heading_rad]))
        return mavlink.MAVLink_home_position_message(
            round(lat_deg * 1e7), round(lon_deg * 1e7), round(alt_m * 1000), *map(float, self._home_ned_m),
            list(map(float, q_home)), 0.0, 0.0, 0.0, self._boot_us())

    def _autopilot_version(self):
        major, minor, patch = self.px4_version
        release = 255  # FIRMWARE_VERSION_TYPE_OFFICIAL
        return mavlink.MAVLink_autopilot_version_message(
            _CAPABILITIES, (major << 24) | (minor << 16) | (patch << 8) | release, 0, 0, 0,
            [0] * 8, [0] * 8, [0] * 8, 0, 0, 0, [0] * 18)

    def _boot_us(self) -> int:
        return int((self.world.t_s - self._world_t0) * 1e6)

    def _boot_ms(self) -> int:
        return int((self.world.t_s - self._world_t0) * 1000) & 0xFFFFFFFF

    _builders = {
        mavlink.MAVLINK_MSG_ID_HEARTBEAT: _heartbeat,
        mavlink.MAVLINK_MSG_ID_TIMESYNC: _timesync,
        mavlink.MAVLINK_MSG_ID_PING: _ping,
        mavlink.MAVLINK_MSG_ID_SYSTEM_TIME: _system_time,
        mavlink.MAVLINK_MSG_ID_SYS_STATUS: _sys_status,
        mavlink.MAVLINK_MSG_ID_BATTERY_STATUS: _battery_status,
        mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: _extended_sys_state,
        mavlink.MAVLINK_MSG_ID_ATTITUDE: _attitude,
        mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: _attitude_quaternion,
        mavlink.MAVLINK_MSG_ID_ATTITUDE_TARGET: _attitude_target,
        mavlink.MAVLINK_MSG_ID_HIGHRES_IMU: _highres_imu,
        mavlink.MAVLINK_MSG_ID_SCALED_IMU: _scaled_imu,  # PX4 has the stream; off on an onboard link
        mavlink.MAVLINK_MSG_ID_SCALED_PRESSURE: _scaled_pressure,
        mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED: _local_position_ned,
        mavlink.MAVLINK_MSG_ID_ODOMETRY: _odometry,
        mavlink.MAVLINK_MSG_ID_ALTITUDE: _altitude,
        mavlink.MAVLINK_MSG_ID_VFR_HUD: _vfr_hud,
        mavlink.MAVLINK_MSG_ID_ESTIMATOR_STATUS: _estimator_status,
        mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: _global_position_int,
        mavlink.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN: _gps_global_origin,
        mavlink.MAVLINK_MSG_ID_HOME_POSITION: _home_position,
        mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION: _autopilot_version,
    }


# --- encodings ------------------------------------------------------------------------------------

def _int16(value: float) -> int:
    """A scaled reading for an int16 field, saturated rather than wrapped."""
    return int(min(max(round(float(value)), -32768), 32767))


def _as_int(value: float) -> int | None:
    """A COMMAND_LONG parameter as an integer; None for NaN (unused) or inf."""
    return int(round(value)) if math.isfinite(value) else None


def _decode_mode(base_mode: float, main: float, sub: float) -> FlightMode | None:
    """DO_SET_MODE parameters → the mode asked for, or None when it is not a PX4 custom mode."""
    base, main_mode, sub_mode = _as_int(base_mode), _as_int(main), _as_int(sub)
    if base is None or not base & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED or main_mode is None:
        return None
    if main_mode == _MAIN_OFFBOARD:
        return FlightMode.OFFBOARD
    for mode, (m, s) in _MODE_ENCODING.items():
        if m == main_mode and (m != _MAIN_AUTO or s == sub_mode) and mode is not FlightMode.TERMINATE:
            return mode
    return None


def _param_type(name: str) -> int:
    return mavlink.MAV_PARAM_TYPE_INT32 if name in INT32_PARAMS else mavlink.MAV_PARAM_TYPE_REAL32


def _encode_param(value: float, kind: int) -> float:
    if kind == mavlink.MAV_PARAM_TYPE_INT32:
        return struct.unpack("<f", struct.pack("<i", int(value)))[0]
    return float(value)


def _decode_param(wire: float, kind: int) -> float:
    if kind == mavlink.MAV_PARAM_TYPE_INT32:
        return float(struct.unpack("<i", struct.pack("<f", wire))[0])
    return float(wire)
