"""The FlightLink port over MAVSDK 4.x: PX4 through MAVLink.

On the vehicle the link is the Pi's UART to the flight controller's TELEM port
(``serial:///dev/ttyAMA0:921600``); in SITL and against ``sim/emulators/px4.py`` it is UDP.

mavsdk 4.x is a ctypes binding over MAVSDK's C library, not the gRPC package of 3.x that most
examples show: there is no ``System()`` and no ``mavsdk_server``. How this module uses it:

* **Connection** through the asyncio layer: ``Mavsdk(...).add_any_connection(url)``, then
  ``first_autopilot(timeout_s)``, which returns None on timeout.
* **One plugin object per role** (Action, Offboard, Telemetry, Mocap, Param, Info), built on the
  discovered system's synchronous handle (``System._system``: mavsdk 4.x's asyncio ``System``
  wraps the synchronous one, and its ``*Async`` plugins each create a plugin of their own).
  One shared instance matters: MAVSDK keeps the 20 Hz setpoint re-send in the Offboard plugin
  instance, and the stall guard must stop that very instance.

  - Calls that wait for an ACK (arm, offboard start/stop, land, parameters) run in this link's
    own thread pool, so the event loop never blocks on the autopilot.
  - Setpoints and mocap are called directly: the C call queues the message and returns, so a
    thread hop per call would buy nothing (benchmarks/link_rates.py compares the two).
  - Telemetry arrives as callbacks on MAVSDK's thread, which store the newest sample. It keeps
    flowing while the event loop is stalled. Each sample is stamped on arrival with the injected
    clock, the attitude in ``t_s`` and the HEARTBEAT (MAVSDK reports the armed state once per
    HEARTBEAT) in ``heartbeat_t_s``: a dead link leaves its last sample in place, and only its
    age shows that it is dead.
* **Frames**: PX4 speaks NED/FRD. The conversion happens here, at the boundary, and only through
  ``companion.frames``; everything this link hands out is ENU/FLU.

**Preflight.** First the link itself (``companion.preflight.link_problems``): telemetry older
than ``safety.link_lost_s`` is a lost link, and nothing else is asked of it. Then the parameters,
read in one PARAM_REQUEST_LIST and judged by ``companion.preflight.parameter_problems``, the
rules every flight link shares. A read that passes stands for this link session, so that a full
parameter list does not cross the link every second; they are read again after a link loss (the
autopilot may come back rebooted or reconfigured), before every arming, and while they have
problems (so that a fix shows). This link adds what only the real autopilot can tell: its health
report (calibration, its own pre-arm checks, which need the mocap already flowing) and, in
``torque`` mode, its version. Output modes:
``attitude`` (SET_ATTITUDE_TARGET) works with every PX4 release that has offboard attitude
control; ``torque`` (SET_ACTUATOR_CONTROL_TARGET group 0) only up to PX4 1.13, because control
allocation replaced the mixers in 1.14. ``arm`` refuses with PreflightError while any problem
remains.

**Stall guard.** MAVSDK re-sends the last setpoint at 20 Hz from its own thread, even while the
Python loop is stuck, so PX4's offboard-loss failsafe never fires for a hung controller
[reference/mavlink-px4.md §4.3]. A guard thread with its own ``time.monotonic`` clock watches
the time since the last setpoint while offboard is active. After ``loop.stall_timeout_s`` it
calls the synchronous plugin objects from its own thread: ``Offboard.stop()`` (DO_SET_MODE
AUTO.LOITER, which also ends MAVSDK's re-send), then after ``safety.hold_s``, ``Action.land()``.
These calls need MAVSDK's threads only, not the event loop. This was checked against the
emulator with the loop blocked in ``time.sleep`` (tests/emulated/test_px4_link.py). If the
vehicle refuses HOLD, the guard falls back to ``Action.hold()``, then to land. Once the guard
has taken over, ``send_setpoint`` raises DeviceError: the failsafe owns the vehicle.

**Mocap.** Poses go out as ODOMETRY, the message EKF2 fuses. Frame LOCAL_FRD (20) and estimator
type VISION (2) are set because the MAVSDK defaults go elsewhere: frame MOCAP_NED, and PX4
routes MOCAP-type odometry to ``vehicle_mocap_odometry``, which EKF2 ignores [SRC: PX4
mavlink_receiver]. The pose covariance has 21 values; an empty one is rejected. The rate is
held to at most ``MOCAP_MAX_RATE_HZ``.
"""

from __future__ import annotations

import asyncio
import logging
import math
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from typing import Callable

import numpy as np

from mavsdk import LogLevel, log_subscribe
from mavsdk.asyncio import ComponentType, Configuration, Mavsdk, MavsdkConnectionError
from mavsdk.autopilot import Autopilot
from mavsdk.exceptions import MavsdkError
from mavsdk.plugins.action import Action
from mavsdk.plugins.info import Info, InfoError
from mavsdk.plugins.mocap import (
    AngularVelocityBody,
    Covariance,
    Mocap,
    Odometry,
    PositionBody,
    SpeedBody,
)
from mavsdk.plugins.mocap import Quaternion as MocapQuaternion
from mavsdk.plugins.offboard import ActuatorControl, ActuatorControlGroup, Attitude, Offboard
from mavsdk.plugins.param import Param
from mavsdk.plugins.telemetry import FlightMode as MavsdkFlightMode
from mavsdk.plugins.telemetry import Telemetry

from companion import frames
from companion.config import VehicleConfig
from companion.errors import DeviceError, InputRejected, PreflightError, field_error
from companion.ports import Clock, LinkStats
from companion.preflight import link_problems, parameter_problems
from companion.types import (
    ActuatorSetpoint,
    AttitudeSetpoint,
    FlightMode,
    ImuSample,
    OutputMode,
    PoseSample,
    Setpoint,
    VehicleTelemetry,
)
from companion.validation import mavlink_url, require_finite_array

MOCAP_MAX_RATE_HZ = 50.0  # EKF2 wants 30–50 Hz of external vision [SRC: PX4 external position estimation]
_MOCAP_RATE_SLACK_S = 0.001  # a pose handed over up to 1 ms early still goes out (loop jitter)
MOCAP_POS_STD_M = 0.002  # pose uncertainty declared to EKF2 [ASM: OptiTrack, calibrated room]
MOCAP_ATT_STD_RAD = 0.005  # [ASM]; EKF2_EVP_NOISE / EKF2_EVA_NOISE bound both from below
# Telemetry rates asked of PX4 (SET_MESSAGE_INTERVAL) [ASM: enough for a 200 Hz loop's estimator]
ATTITUDE_RATE_HZ = 100.0
IMU_RATE_HZ = 200.0
TORQUE_MODE_MAX_PX4 = (1, 13)  # SET_ACTUATOR_CONTROL_TARGET ignored from PX4 1.14 on [SRC: PX4 issue 21058]
_REPORT_WAIT_S = 2.0  # how long preflight waits for the first health and version reports
_COMMAND_WORKERS = 2
_GUARD_LAND_ATTEMPTS = 3
_GUARD_RETRY_S = 0.5
_QUAT_NORM_TOLERANCE = 1e-3

_FLIGHT_MODES = {
    MavsdkFlightMode.MANUAL: FlightMode.MANUAL,
    MavsdkFlightMode.STABILIZED: FlightMode.STABILIZED,
    MavsdkFlightMode.POSCTL: FlightMode.POSITION,
    MavsdkFlightMode.HOLD: FlightMode.HOLD,
    MavsdkFlightMode.OFFBOARD: FlightMode.OFFBOARD,
    MavsdkFlightMode.TAKEOFF: FlightMode.TAKEOFF,
    MavsdkFlightMode.LAND: FlightMode.LAND,
    MavsdkFlightMode.RETURN_TO_LAUNCH: FlightMode.RETURN,
}

# Row-major upper triangle of the 6×6 pose covariance (x, y, z, roll, pitch, yaw): the diagonal
# sits at these indices of the 21 values.
_DIAGONAL_INDICES = (0, 6, 11, 15, 18, 20)


_MAVSDK_LOGGER = logging.getLogger("mavsdk")
_MAVSDK_LEVELS = {LogLevel.DEBUG: logging.DEBUG, LogLevel.INFO: logging.INFO, LogLevel.WARN: logging.WARNING,
                  LogLevel.ERROR: logging.ERROR}


def _log_through_python(level: LogLevel, message: str, file: str | None, line: int) -> bool:
    _MAVSDK_LOGGER.log(_MAVSDK_LEVELS.get(level, logging.INFO), "%s", message)
    return True  # MAVSDK's own coloured line on stdout is not printed


def route_mavsdk_log() -> None:
    """MAVSDK's C++ core prints coloured lines straight to stdout; send them through Python's
    logging instead (logger ``mavsdk``), where the CLI's verbosity applies."""
    log_subscribe(_log_through_python)


_HEALTH_FIELDS = ("is_gyrometer_calibration_ok", "is_accelerometer_calibration_ok", "is_magnetometer_calibration_ok",
                  "is_local_position_ok", "is_global_position_ok", "is_home_position_ok", "is_armable")


def check_url(url: str) -> str:
    """A MAVSDK connection URL this link can use, or a ConfigError saying how to write one."""
    return mavlink_url("mavlink", url)


def pose_covariance() -> list[float]:
    """The 21-value pose covariance declared with every forwarded pose."""
    values = [0.0] * 21
    variances = (MOCAP_POS_STD_M ** 2,) * 3 + (MOCAP_ATT_STD_RAD ** 2,) * 3
    for index, variance in zip(_DIAGONAL_INDICES, variances):
        values[index] = variance
    return values


class StallGuard:
    """Beside the loop: no new setpoint for ``timeout_s`` → hold, then land after ``hold_s``.

    A thread with its own monotonic clock; ``hold`` and ``land`` are blocking calls that must
    work while the event loop is stuck (the synchronous MAVSDK plugin methods do).
    """

    def __init__(self, timeout_s: float, hold_s: float, hold: Callable[[], None], land: Callable[[], None]):
        self.timeout_s = timeout_s
        self.hold_s = hold_s
        self._hold = hold
        self._land = land
        self._poll_s = min(timeout_s / 5.0, 0.01)
        self._last_setpoint_mono = time.monotonic()
        self._watching = False
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="stall-guard", daemon=True)
        self.tripped_mono: float | None = None
        self.actions: list[tuple[float, str]] = []  # (monotonic s, what happened)

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join()

    def feed(self) -> None:
        self._last_setpoint_mono = time.monotonic()

    def watch(self) -> None:
        self.feed()
        self._watching = True

    def unwatch(self) -> None:
        self._watching = False

    @property
    def tripped(self) -> bool:
        return self.tripped_mono is not None

    def _run(self) -> None:
        while not self._stop.wait(self._poll_s):
            if self._watching and time.monotonic() - self._last_setpoint_mono > self.timeout_s:
                self._take_over()
                return

    def _take_over(self) -> None:
        self._watching = False
        self.tripped_mono = time.monotonic()
        age = self.tripped_mono - self._last_setpoint_mono
        self._note(f"no setpoint for {age * 1e3:.0f} ms (limit {self.timeout_s * 1e3:.0f} ms): hold")
        if not self._attempt("hold", self._hold):
            self._note("hold refused: landing now")
        elif self._stop.wait(self.hold_s):
            return
        for _ in range(_GUARD_LAND_ATTEMPTS):
            if self._attempt("land", self._land) or self._stop.wait(_GUARD_RETRY_S):
                return
        self._note("land refused: the stream is stopped, so PX4's offboard-loss action takes over")

    def _attempt(self, what: str, action: Callable[[], None]) -> bool:
        try:
            action()
        except (MavsdkError, RuntimeError) as exc:
            self._note(f"{what} failed: {exc}")
            return False
        self._note(f"{what} accepted")
        return True

    def _note(self, what: str) -> None:
        self.actions.append((time.monotonic(), what))


class MavsdkLink:
    """PX4 over MAVSDK 4.x; see the module docstring. Telemetry times are on ``clock``."""

    def __init__(self, cfg: VehicleConfig, clock: Clock, url: str,
                 mocap_max_rate_hz: float = MOCAP_MAX_RATE_HZ):
        self.cfg = cfg
        self.url = check_url(url)
        self.output_mode = OutputMode(cfg.control.output_mode)
        if not (math.isfinite(mocap_max_rate_hz) and 0.0 < mocap_max_rate_hz <= MOCAP_MAX_RATE_HZ):
            raise field_error("mocap_max_rate_hz", mocap_max_rate_hz, f"must be within (0, {MOCAP_MAX_RATE_HZ:g}] Hz")
        self._mocap_interval_s = 1.0 / mocap_max_rate_hz - _MOCAP_RATE_SLACK_S
        self._clock = clock
        self._stats = LinkStats(extra={"setpoints_sent": 0, "mocap_forwarded": 0, "mocap_rate_limited": 0,
                                       "rate_requests_failed": [], "close_errors": []})
        self._mavsdk: Mavsdk | None = None
        self._executor: ThreadPoolExecutor | None = None
        self._guard: StallGuard | None = None
        self._closed = False
        self._setpoint_sent = False
        self._offboard_active = False
        self._params_passed = False  # read on this link session and fit to fly
        self._last_mocap_s = -math.inf
        self._last_mocap_pose_t_s = -math.inf
        # newest telemetry, written by MAVSDK's callback thread
        self._attitude: tuple[float, np.ndarray] | None = None
        self._rates_flu = np.zeros(3)
        self._armed: bool | None = None
        self._heartbeat_t_s = math.nan
        self._mode: FlightMode | None = None
        self._in_air = False
        self._commanded = False  # this link sent the vehicle a command (arm, mode, kill)
        self._land_accepted = False  # its last command was a LAND the autopilot accepted
        self._imu: ImuSample | None = None
        self._battery_v = math.nan
        self._health = None

    # --- lifecycle ------------------------------------------------------------------------------

    async def start(self, timeout_s: float) -> None:
        if self._closed:
            raise DeviceError(f"flight link {self.url}: closed; make a new link")
        if not (math.isfinite(timeout_s) and timeout_s > 0):
            raise field_error("timeout_s", timeout_s, "must be a positive number of seconds")
        route_mavsdk_log()
        self._mavsdk = Mavsdk(Configuration.create_with_component_type(ComponentType.COMPANION_COMPUTER))
        try:
            await self._mavsdk.add_any_connection(self.url)
        except MavsdkConnectionError as exc:
            await self.close()
            raise DeviceError(f"mavlink = {self.url!r}: cannot open the connection ({exc})") from None
        system = await self._mavsdk.first_autopilot(timeout_s)
        if system is None:
            await self.close()
            raise DeviceError(f"no autopilot answered on {self.url} within {timeout_s:g} s: check the cable or port, "
                              "the baud rate and that PX4 runs MAVLink on that port")
        try:
            await self._attach(system)
        except BaseException:
            await self.close()
            raise

    async def _attach(self, system) -> None:
        autopilot = await system.autopilot_type()
        if autopilot != Autopilot.PX4:
            raise DeviceError(f"the autopilot on {self.url} is {autopilot.name}, not PX4")
        raw = system._system
        self._action, self._offboard, self._telemetry = Action(raw), Offboard(raw), Telemetry(raw)
        self._mocap, self._param, self._info = Mocap(raw), Param(raw), Info(raw)
        self._executor = ThreadPoolExecutor(max_workers=_COMMAND_WORKERS, thread_name_prefix="mavsdk-command")
        self._subscribe()
        for name, rate_hz in (("attitude_quaternion", ATTITUDE_RATE_HZ), ("imu", IMU_RATE_HZ)):
            try:
                await self._run(getattr(self._telemetry, f"set_rate_{name}"), rate_hz)
            except MavsdkError as exc:
                self._stats.extra["rate_requests_failed"].append(f"{name} at {rate_hz:g} Hz: {exc}")
        self._guard = StallGuard(self.cfg.loop.stall_timeout_s, self.cfg.safety.hold_s,
                                 hold=self._guard_hold, land=self._action.land)
        self._guard.start()

    async def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        if self._guard is not None:
            self._guard.stop()
        if self._executor is not None:
            # leave the vehicle safe: stop the stream (unless the guard already has), land or disarm.
            # Only a link that commanded the vehicle does so: a link that only watched (the daemon's
            # idle monitor) must not interrupt what the autopilot is flying, and a landing already
            # under way is left alone.
            if self._offboard_active and not self._guard.tripped:
                await self._close_step("stop offboard", self._offboard.stop)
            if self._armed and self._commanded and self._mode is not FlightMode.LAND and not self._land_accepted:
                await self._close_step("land" if self._in_air else "disarm",
                                       self._action.land if self._in_air else self._action.disarm)
            self._executor.shutdown(wait=True)
        self._offboard_active = False
        if self._mavsdk is not None:
            self._mavsdk.destroy()
            self._mavsdk = None

    async def _close_step(self, what: str, call: Callable[[], object]) -> None:
        try:
            await self._run(call)
        except MavsdkError as exc:
            self._stats.extra["close_errors"].append(f"{what}: {exc}")

    # --- preflight and commands ---------------------------------------------------------------

    async def preflight_problems(self) -> list[str]:
        self._require_started()
        problems = link_problems(await self._wait_for(self.telemetry), self._clock.now_s(), self.cfg)
        if problems:
            self._params_passed = False
            return problems
        problems = await self._parameter_problems()
        problems += await self._health_problems()
        problems += await self._output_mode_problems()
        return problems

    async def arm(self) -> None:
        self._params_passed = False  # the arming decision reads them afresh
        problems = await self.preflight_problems()
        if problems:
            raise PreflightError(problems)
        await self._command("arm", self._action.arm)

    async def disarm(self) -> None:
        self._require_started()
        await self._command("disarm", self._action.disarm)
        self._leave_offboard()

    async def kill(self) -> None:
        self._require_started()
        self._leave_offboard()
        await self._command("kill", self._action.kill)

    async def start_offboard(self) -> None:
        self._require_started()
        if not self._setpoint_sent:
            raise DeviceError("start_offboard: no setpoint sent yet; PX4 accepts OFFBOARD only with the setpoint "
                              "stream already running (call send_setpoint first)")
        await self._command("start offboard", self._offboard.start)
        self._offboard_active = True
        self._guard.watch()

    async def hold(self) -> None:
        self._require_started()
        was_offboard = self._leave_offboard()
        # Offboard.stop() is PX4's Hold and also ends MAVSDK's setpoint re-send
        await self._command("hold", self._offboard.stop if was_offboard else self._action.hold)

    async def land(self) -> None:
        self._require_started()
        self._leave_offboard()
        await self._command("land", self._action.land)

    def _leave_offboard(self) -> bool:
        was_offboard = self._offboard_active
        self._offboard_active = False
        if self._guard is not None:
            self._guard.unwatch()
        return was_offboard

    # --- setpoints and mocap ------------------------------------------------------------------

    async def send_setpoint(self, setpoint: Setpoint) -> None:
        self._require_started()
        if self._guard.tripped:
            raise DeviceError("setpoint refused: the stall guard took the vehicle to hold/land "
                              f"({self._guard.actions[0][1]})")
        if isinstance(setpoint, AttitudeSetpoint):
            self._require_mode(OutputMode.ATTITUDE, setpoint)
            self._call_offboard(self._offboard.set_attitude, attitude_message(setpoint))
        elif isinstance(setpoint, ActuatorSetpoint):
            self._require_mode(OutputMode.TORQUE, setpoint)
            self._call_offboard(self._offboard.set_actuator_control, actuator_message(setpoint))
        else:
            raise InputRejected(f"setpoint = {setpoint!r}: must be an AttitudeSetpoint or ActuatorSetpoint")
        self._guard.feed()
        self._setpoint_sent = True
        self._stats.extra["setpoints_sent"] += 1

    async def send_mocap(self, pose: PoseSample) -> None:
        """Forward one pose as ODOMETRY; invalid, replayed or too-frequent poses stay here (counted)."""
        self._require_started()
        now_s = self._clock.now_s()
        if now_s - self._last_mocap_s < self._mocap_interval_s:
            self._stats.extra["mocap_rate_limited"] += 1
            return
        try:
            message = odometry_message(pose)
        except InputRejected:
            self._stats.rejected += 1
            return
        if pose.t_s <= self._last_mocap_pose_t_s:
            self._stats.rejected += 1  # a replayed pose would tell EKF2 the vehicle stands still
            return
        try:
            self._mocap.set_odometry(message)
        except MavsdkError as exc:
            raise DeviceError(f"mocap forward on {self.url}: {exc}") from None
        self._last_mocap_s = now_s
        self._last_mocap_pose_t_s = pose.t_s
        self._stats.extra["mocap_forwarded"] += 1

    def _require_mode(self, mode: OutputMode, setpoint: Setpoint) -> None:
        if self.output_mode is not mode:
            raise field_error("control.output_mode", self.output_mode.value,
                              f"a {type(setpoint).__name__} needs output_mode = {mode.value!r}")

    def _call_offboard(self, call: Callable[[object], object], message: object) -> None:
        try:
            call(message)
        except MavsdkError as exc:
            raise DeviceError(f"setpoint on {self.url}: {exc}") from None

    # --- telemetry --------------------------------------------------------------------------------

    def telemetry(self) -> VehicleTelemetry | None:
        attitude, mode, armed = self._attitude, self._mode, self._armed
        if self._closed or attitude is None or mode is None or armed is None:
            return None
        t_s, q_wxyz = attitude
        health = self._health
        health_ok = health is None or (health.is_gyrometer_calibration_ok and health.is_accelerometer_calibration_ok
                                       and health.is_local_position_ok)
        return VehicleTelemetry(t_s=t_s, armed=armed, flight_mode=mode, in_air=self._in_air, q_wxyz=q_wxyz,
                                rates_flu_rad_s=self._rates_flu, imu=self._imu, battery_v=self._battery_v,
                                health_ok=health_ok, heartbeat_t_s=self._heartbeat_t_s)

    @property
    def stats(self) -> LinkStats:
        self._stats.extra["guard"] = ([what for _, what in self._guard.actions] if self._guard is not None else [])
        return self._stats

    @property
    def stall_guard(self) -> StallGuard | None:
        return self._guard

    def _subscribe(self) -> None:
        t = self._telemetry
        t.subscribe_attitude_quaternion(self._on_attitude)
        t.subscribe_attitude_angular_velocity_body(self._on_rates)
        t.subscribe_imu(self._on_imu)
        t.subscribe_armed(self._on_armed)
        t.subscribe_flight_mode(self._on_mode)
        t.subscribe_in_air(self._on_in_air)
        t.subscribe_battery(self._on_battery)
        t.subscribe_health(self._on_health)

    def _accept(self, name: str, values: list[float]) -> np.ndarray | None:
        try:
            arr = require_finite_array(name, values)
        except InputRejected:
            self._stats.rejected += 1
            return None
        self._stats.received += 1
        return arr

    def _on_attitude(self, q, _user_data) -> None:
        q_ned_frd = self._accept("attitude q", [q.w, q.x, q.y, q.z])
        if q_ned_frd is not None and np.linalg.norm(q_ned_frd) > 0.5:
            self._attitude = (self._clock.now_s(), frames.quat_ned_frd_to_enu_flu(q_ned_frd))

    def _on_rates(self, rates, _user_data) -> None:
        rates_frd = self._accept("body rates", [rates.roll_rad_s, rates.pitch_rad_s, rates.yaw_rad_s])
        if rates_frd is not None:
            self._rates_flu = frames.frd_to_flu(rates_frd)

    def _on_imu(self, imu, _user_data) -> None:
        a, w = imu.acceleration_frd, imu.angular_velocity_frd
        sample = self._accept("imu", [a.forward_m_s2, a.right_m_s2, a.down_m_s2,
                                      w.forward_rad_s, w.right_rad_s, w.down_rad_s])
        if sample is not None:
            self._imu = ImuSample(t_s=self._clock.now_s(), gyro_flu_rad_s=frames.frd_to_flu(sample[3:]),
                                  accel_flu_m_s2=frames.frd_to_flu(sample[:3]))

    def _on_armed(self, armed, _user_data) -> None:
        # MAVSDK calls this once per HEARTBEAT, changed or not: it dates the heartbeat
        self._heartbeat_t_s = self._clock.now_s()
        self._armed = bool(armed)

    def _on_mode(self, mode, _user_data) -> None:
        self._mode = _FLIGHT_MODES.get(mode, FlightMode.UNKNOWN)
        if self._mode is FlightMode.LAND:
            self._land_accepted = False  # shown now: should the mode leave LAND, close() lands again

    def _on_in_air(self, in_air, _user_data) -> None:
        self._in_air = bool(in_air)

    def _on_battery(self, battery, _user_data) -> None:
        if math.isfinite(battery.voltage_v):
            self._battery_v = float(battery.voltage_v)

    def _on_health(self, health, _user_data) -> None:
        if not any(getattr(health, name, False) for name in _HEALTH_FIELDS):
            return  # MAVSDK's default before the first SYS_STATUS, not a report: wait for one
        self._health = health

    # --- internals ----------------------------------------------------------------------------

    def _require_started(self) -> None:
        if self._closed:
            raise DeviceError(f"flight link {self.url}: closed")
        if self._executor is None:
            raise DeviceError(f"flight link {self.url}: not started (call start first)")

    async def _run(self, call: Callable, *args):
        return await asyncio.get_running_loop().run_in_executor(self._executor, call, *args)

    async def _command(self, what: str, call: Callable[[], object]) -> None:
        self._commanded, self._land_accepted = True, False
        try:
            await self._run(call)
        except MavsdkError as exc:
            result = getattr(exc, "result", None)
            raise DeviceError(f"{what}: the autopilot on {self.url} answered "
                              f"{result.name if result is not None else exc}") from None
        self._land_accepted = what == "land"  # the heartbeat may not show LAND yet: no second one on close

    def _guard_hold(self) -> None:
        try:
            self._offboard.stop()
        except MavsdkError:
            self._action.hold()

    async def _parameter_problems(self) -> list[str]:
        if self._params_passed:
            return []
        params = await self._read_params()
        if params:
            problems = parameter_problems(params, self.cfg)
        else:
            problems = [f"parameters: none received from the autopilot on {self.url}; check the link and retry"]
        self._params_passed = not problems
        return problems

    async def _read_params(self) -> dict[str, float]:
        everything = await self._run(self._param.get_all_params)
        params = {p.name: float(p.value) for p in everything.int_params}
        params.update({p.name: float(p.value) for p in everything.float_params})
        return params

    async def _health_problems(self) -> list[str]:
        health = await self._wait_for(lambda: self._health)
        if health is None:
            return [f"health: no report from the autopilot within {_REPORT_WAIT_S:g} s (it comes with each HEARTBEAT)"]
        problems = []
        if not health.is_gyrometer_calibration_ok:
            problems.append("health: gyrometer not calibrated; calibrate the sensors in QGroundControl")
        if not health.is_accelerometer_calibration_ok:
            problems.append("health: accelerometer not calibrated; calibrate the sensors in QGroundControl")
        if not health.is_armable:
            problems.append("health: the autopilot's own pre-arm checks fail (e.g. no external-vision position "
                            "yet: forward mocap before arming); read its messages in QGroundControl")
        return problems

    async def _output_mode_problems(self) -> list[str]:
        if self.output_mode is not OutputMode.TORQUE:
            return []

        def version():
            try:
                return self._info.get_version()
            except InfoError:
                return None

        v = await self._wait_for(version)
        if v is None:
            return ["control.output_mode = 'torque': the PX4 version is unknown (no AUTOPILOT_VERSION), so it cannot "
                    "be confirmed to be ≤ 1.13, the last to accept actuator controls; use output_mode = 'attitude'"]
        if (v.flight_sw_major, v.flight_sw_minor) > TORQUE_MODE_MAX_PX4:
            return [f"control.output_mode = 'torque': PX4 {v.flight_sw_major}.{v.flight_sw_minor}.{v.flight_sw_patch} "
                    "ignores actuator controls (SET_ACTUATOR_CONTROL_TARGET) since 1.14; use output_mode = 'attitude'"]
        return []

    async def _wait_for(self, probe: Callable[[], object]):
        deadline = time.monotonic() + _REPORT_WAIT_S
        while True:
            value = probe()
            if value is not None or time.monotonic() > deadline:
                return value
            await asyncio.sleep(0.05)


# --- messages: ENU/FLU in, NED/FRD MAVSDK types out -----------------------------------------------

def attitude_message(setpoint: AttitudeSetpoint) -> Attitude:
    """An ENU/FLU attitude setpoint as MAVSDK's NED/FRD roll/pitch/yaw in degrees + thrust."""
    q_enu_flu = require_finite_array("setpoint.q_wxyz", setpoint.q_wxyz)
    if q_enu_flu.shape != (4,) or abs(np.linalg.norm(q_enu_flu) - 1.0) > _QUAT_NORM_TOLERANCE:
        raise InputRejected(f"setpoint.q_wxyz = {q_enu_flu.tolist()!r}: must be a unit quaternion (w, x, y, z)")
    thrust = _unit_interval("setpoint.thrust_norm", setpoint.thrust_norm)
    roll_deg, pitch_deg, yaw_deg = np.degrees(frames.quat_to_euler_zyx(frames.quat_enu_flu_to_ned_frd(q_enu_flu)))
    return Attitude(float(roll_deg), float(pitch_deg), float(yaw_deg), thrust)


def actuator_message(setpoint: ActuatorSetpoint) -> ActuatorControl:
    """Normalised FLU torques + thrust as PX4 ≤ 1.13 control group 0: roll, pitch, yaw (FRD), throttle."""
    torque_flu = require_finite_array("setpoint.torque_norm_flu", setpoint.torque_norm_flu)
    if torque_flu.shape != (3,) or np.any(np.abs(torque_flu) > 1.0):
        raise InputRejected(f"setpoint.torque_norm_flu = {torque_flu.tolist()!r}: must be 3 values within [-1, 1]")
    thrust = _unit_interval("setpoint.thrust_norm", setpoint.thrust_norm)
    torque_frd = frames.flu_to_frd(torque_flu)
    return ActuatorControl([ActuatorControlGroup([float(v) for v in torque_frd] + [thrust])])


def odometry_message(pose: PoseSample) -> Odometry:
    """A mocap pose (ENU/FLU) as the ODOMETRY EKF2 fuses: LOCAL_FRD, VISION, 21-value covariance."""
    if not pose.tracking_valid:
        raise InputRejected("pose.tracking_valid = False: the mocap lost the rigid body")
    pos_enu = require_finite_array("pose.pos_enu_m", pose.pos_enu_m)
    q_enu_flu = require_finite_array("pose.q_wxyz", pose.q_wxyz)
    if abs(np.linalg.norm(q_enu_flu) - 1.0) > _QUAT_NORM_TOLERANCE:
        raise InputRejected(f"pose.q_wxyz = {q_enu_flu.tolist()!r}: must be a unit quaternion")
    north, east, down = frames.enu_to_ned(pos_enu)
    w, x, y, z = frames.quat_enu_flu_to_ned_frd(q_enu_flu)
    unknown = math.nan
    return Odometry(
        time_usec=0,  # MAVSDK stamps autopilot time; EKF2_EV_DELAY accounts for the mocap latency
        frame_id=Odometry.MavFrame.LOCAL_FRD,
        position_body=PositionBody(float(north), float(east), float(down)),
        q=MocapQuaternion(float(w), float(x), float(y), float(z)),
        speed_body=SpeedBody(unknown, unknown, unknown),
        angular_velocity_body=AngularVelocityBody(unknown, unknown, unknown),
        pose_covariance=Covariance(pose_covariance()),
        velocity_covariance=Covariance([unknown]),
        reset_counter=0,
        estimator_type=Odometry.MavEstimatorType.VISION,
        quality_percent=100,
    )


def _unit_interval(name: str, value: float) -> float:
    v = float(value)
    if not (math.isfinite(v) and 0.0 <= v <= 1.0):
        raise InputRejected(f"{name} = {value!r}: must be within [0, 1]")
    return v
