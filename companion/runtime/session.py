"""The companion's lifecycle: preflight → arm → offboard → mission → land → disarm.

One :class:`Companion` owns the ports for one mission. ``run()`` starts the devices in an
``AsyncExitStack`` (so every device is closed, the spool motor stopped and the log closed however
the run ends), waits for the first samples, checks preflight, arms, primes the setpoint stream,
switches to offboard and runs the fixed-rate loop. Each tick: read the newest samples → estimate
→ safety → reference → control → allocation → send. :meth:`Companion.request_land` (SIGINT,
SIGTERM, the operator's abort) makes the next tick start a controlled landing; the run then ends
disarmed with the log closed.

A companion that starts while the vehicle is already armed and in the air (a restarted service)
never takes off again: it has the autopilot land it at once, or lets its landing go on.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from missions import Mission, MissionSequencer

from companion import frames

from companion.core import safety
from companion.config import VehicleConfig
from companion.core.control import make_controller
from companion.core.control.allocation import to_actuator_setpoint, to_attitude_setpoint, to_joint_command
from companion.core.control.hover_thrust import HoverThrustEstimator
from companion.errors import DeviceError, InputRejected, PreflightError
from companion.core.estimation import PoseVerdict, StateEstimator
from companion.runtime.loop import FixedRateLoop, LoopStats
from companion.ports import ArmActuator, Clock, FlightLink, PoseSource, SpoolMotor
from companion.core.release import OpeningRoutine
from companion.core.metrics import rms_per_dof
from companion.core.safety import Failsafe, FailsafeMachine
from companion.types import AttitudeSetpoint, FlightMode, OutputMode, PoseSample, Reference, StateEstimate, VehicleTelemetry

MOCAP_FORWARD_HZ = 50.0  # ODOMETRY to PX4 at 30–50 Hz [SRC: reference/mavlink-px4.md]
MOCAP_FORWARD_SLACK_S = 0.001  # a tick up to 1 ms early still forwards (loop jitter; the link allows as much)
FIRST_SAMPLES_TIMEOUT_S = 5.0
# ASM: how long the autopilot's own checks may take to pass once the vision stream flows (EKF2
# starts fusing it within about a second; a flight that follows another reopens the link)
AUTOPILOT_SETTLE_S = 3.0
PREFLIGHT_RETRY_S = 0.2  # PX4 streams SYS_STATUS (its health) at 5 Hz [SRC: mavlink_main.cpp]
AUTOPILOT_TIMEOUT_S = 10.0
TOUCHDOWN_HEIGHT_M = 0.03  # above the resting height [ASM]
TOUCHDOWN_SPEED_M_S = 0.1  # [ASM]
TOUCHDOWN_HOLD_S = 0.5  # [ASM]
LAND_BELOW_REST_M = 0.05  # the landing reference ends this far under the resting height, to press down [ASM]
SPOOL_DOWN_HEIGHT_M = 0.06  # landing this close to the resting height: ramp the thrust down [ASM]
SPOOL_DOWN_S = 1.0  # from full to no thrust, like PX4's land detector sequence [ASM]
LAND_TIMEOUT_S = 30.0  # a companion landing not finished by then is handed to the autopilot [ASM]
PROGRESS_PERIOD_S = 0.5


@dataclass
class Ports:
    clock: Clock
    pose: PoseSource
    flight: FlightLink
    arm: ArmActuator
    spool: SpoolMotor


@dataclass
class RunResult:
    outcome: str  # "completed", or what ended the mission
    sim_time_s: float
    loop: LoopStats
    rms: dict[str, float]
    grasp: dict
    events: list[tuple[float, str, dict]]
    t_s: np.ndarray
    chi: np.ndarray  # estimated
    chi_ref: np.ndarray  # φd, θd from the controller in the roll/pitch slots
    chi_true: np.ndarray | None
    tracked: np.ndarray
    failsafe_history: list = field(default_factory=list)


async def land_unless_landing(flight: FlightLink, tel: VehicleTelemetry) -> bool:
    """Have the autopilot land, unless it already flies a landing (which nothing may interrupt):
    True when LAND was sent."""
    if tel.flight_mode is FlightMode.LAND:
        return False
    await flight.land()
    return True


class MocapForwarder:
    """Hands the autopilot the estimator's newest accepted frame, each once and at most
    MOCAP_FORWARD_HZ: never a raw or rejected frame, never a repeat."""

    def __init__(self, estimator: StateEstimator, flight: FlightLink):
        self.estimator, self.flight = estimator, flight
        self._sent: PoseSample | None = None
        self._sent_t_s = -math.inf

    async def forward(self, t_s: float) -> None:
        pose = self.estimator.accepted_pose
        if pose is not None and pose is not self._sent \
                and t_s - self._sent_t_s >= 1.0 / MOCAP_FORWARD_HZ - MOCAP_FORWARD_SLACK_S:
            self._sent, self._sent_t_s = pose, t_s
            await self.flight.send_mocap(pose)


class Companion:
    def __init__(self, cfg: VehicleConfig, mission: Mission | None, ports: Ports, controller: str = "adaptive",
                 log=None, progress: Callable[[dict], None] | None = None,
                 truth: Callable[[], tuple[np.ndarray, np.ndarray]] | None = None):
        self.cfg = cfg
        self.mission = mission
        self.sequencer: MissionSequencer | None = None
        self.ports = ports
        self.controller = make_controller(controller, cfg)
        self.output_mode = OutputMode(cfg.control.output_mode)
        self.estimator = StateEstimator(safety=cfg.safety)
        self.hover_thrust = HoverThrustEstimator(cfg.control.hover_thrust_norm) \
            if cfg.control.hover_thrust_estimator else None
        self._thrust_z_norm = 0.0  # the vertical part of the collective the rotors deliver (departure 4)
        self._hover_thrust_imu_t_s = -math.inf  # the IMU sample departure 4 fused last
        self.failsafe = FailsafeMachine(cfg.safety)
        self.log = log
        self.progress = progress
        self.truth = truth
        self.loop: FixedRateLoop | None = None
        self.events: list[tuple[float, str, dict]] = []
        self._rows_t: list[float] = []
        self._rows_chi: list[np.ndarray] = []
        self._rows_ref: list[np.ndarray] = []
        self._rows_true: list[np.ndarray] = []
        self._rows_tracked: list[bool] = []
        self._land_request: str | None = None
        self._estimate: StateEstimate | None = None
        self._rest_z_m = math.nan
        self._paused_s = 0.0
        self._last_t_s = math.nan
        self._still_ref: Reference | None = None
        self._land: tuple[np.ndarray, float, float] | None = None  # (xy, z0, t0)
        self._autopilot_landing = False
        self._release: OpeningRoutine | None = None
        self._touchdown_since = math.nan
        self._spool_down_since = math.nan
        self._landing_since = math.nan
        self._refused_commands: list[str] = []  # this tick's commands a device refused: next tick's reasons
        self._refusing = False
        self._mocap = MocapForwarder(self.estimator, ports.flight)
        self._mocap_track_counts = (0, 0)  # (tracks lost, re-acquired) already reported
        self._next_progress_s = -math.inf
        self._outcome = "completed"
        self._grasp: dict = {"triggered": False, "t_s": None, "offset_mm": None, "held": False, "released_t_s": None}

    # --- public -----------------------------------------------------------------------------

    @property
    def step(self) -> str:
        if self.failsafe.state is not Failsafe.NOMINAL:
            return f"failsafe {self.failsafe.state.value}"
        return self.sequencer.step_name if self.sequencer is not None else "preflight"

    def request_land(self, why: str = "abort requested") -> None:
        """Land now (SIGTERM, SIGINT, the operator's abort); safe to call from a signal handler."""
        self._land_request = why

    async def run(self) -> RunResult:
        p = self.ports
        async with contextlib.AsyncExitStack() as stack:
            stack.push_async_callback(self._close_log)
            for device in (p.pose, p.arm, p.spool):
                await device.start()
                stack.push_async_callback(device.close)
            await p.flight.start(timeout_s=AUTOPILOT_TIMEOUT_S)
            stack.push_async_callback(p.flight.close)
            takeover = await self._preflight()
            if takeover:
                # a vehicle this process did not launch: the autopilot lands it at once on its own
                # estimate; the companion never arms, never enters offboard, never interrupts a
                # landing the autopilot is already flying, and never holds first (a hold entered
                # while the vehicle moves down dips, then climbs back to where it began)
                tel = p.flight.telemetry()
                mode = tel.flight_mode
                self._rest_z_m = 0.0 if math.isnan(self._rest_z_m) else self._rest_z_m
                self.failsafe.land_now(p.clock.now_s(), "takeover after restart")
                self._outcome = "takeover: landed"
                self._autopilot_landing = True
                why = ("the autopilot is already landing: watch it down" if mode is FlightMode.LAND
                       else "vehicle armed in the air: land")
                self._event("takeover", {"why": why, "autopilot_mode": mode.value if mode is not None else None})
                if await land_unless_landing(p.flight, tel):
                    self._event("autopilot land", {"why": "takeover"})
            elif self.mission is None:
                # a takeover whose vehicle touched down and disarmed before this flight looked
                self._outcome = "takeover: already on the ground"
                self._event("takeover", {"why": "the vehicle is disarmed: nothing to land"})
                return self._result(LoopStats(rate_hz=self.cfg.loop.rate_hz))
            else:
                self.sequencer = MissionSequencer(self.mission, self._estimate.chi, vehicle=self.cfg)
                await self._arm_and_offboard()
            self.loop = FixedRateLoop(p.clock, self.cfg.loop.rate_hz, self._tick)
            try:
                stats = await self.loop.run()
            except BaseException:
                await self._emergency_land()
                raise
        return self._result(stats)

    # --- phases -----------------------------------------------------------------------------

    async def _preflight(self) -> bool:
        """Wait for every input, check the autopilot; True when the vehicle is already armed."""
        p = self.ports
        t_end = p.clock.now_s() + FIRST_SAMPLES_TIMEOUT_S
        while True:
            t, tel, est = await self._sense_on_the_ground()
            fresh_pose = est is not None and est.pose_age_s <= self.cfg.safety.pose_stale_s  # not one the gate keeps rejecting
            have = {"mocap pose": fresh_pose, "autopilot telemetry": tel is not None,
                    "arm joints": p.arm.latest() is not None, "spool motor": p.spool.latest() is not None}
            # a few frames settle the filter (and give PX4's EKF2 a vision stream before arming)
            if all(have.values()) and est.t_s - self._first_estimate_t(est) >= 0.5:
                break
            if t > t_end:
                missing = [name for name, ok in have.items() if not ok]
                raise DeviceError(f"no data within {FIRST_SAMPLES_TIMEOUT_S:g} s from: {', '.join(missing)}")
            await p.clock.sleep_until(t + 1.0 / self.cfg.loop.rate_hz)
        if tel.armed:
            # in the air, or not yet known to be on the ground (the land detector's first report
            # can trail the armed state): a vehicle this process did not arm is only ever landed
            return True
        if self.mission is None:
            return False  # a takeover of a vehicle already down: nothing will fly, nothing to check
        t_settled = p.clock.now_s() + AUTOPILOT_SETTLE_S
        while True:  # mocap keeps flowing while the autopilot's checks come good
            problems = await p.flight.preflight_problems()
            problems += self._state_problems(self._estimate) + self._device_faults()
            if not problems:
                break
            if p.clock.now_s() >= t_settled:
                raise PreflightError(problems)
            t_retry = p.clock.now_s() + PREFLIGHT_RETRY_S
            while (t := (await self._sense_on_the_ground())[0]) < t_retry:
                await p.clock.sleep_until(t + 1.0 / self.cfg.loop.rate_hz)
        self._rest_z_m = float(self._estimate.chi[2])
        return False

    async def _sense_on_the_ground(self) -> tuple[float, VehicleTelemetry | None, StateEstimate | None]:
        """One look at every input before the flight, forwarding mocap: (time, telemetry, estimate)."""
        p = self.ports
        t = p.clock.now_s()
        tel = p.flight.telemetry()
        est = self.estimator.update(t, p.pose.latest(), tel.imu if tel is not None else None, p.arm.latest())
        await self._mocap.forward(t)
        self._estimate = est or self._estimate
        return t, tel, est

    _first_t_s = math.nan

    def _first_estimate_t(self, est: StateEstimate) -> float:
        if math.isnan(self._first_t_s):
            self._first_t_s = est.t_s
        return self._first_t_s

    def _state_problems(self, est: StateEstimate) -> list[str]:
        problems = []
        reason = safety.geofence(est.chi[:3], self.cfg.safety)
        if reason:
            problems.append(f"start position outside the geofence ({reason})")
        reason = safety.tilt(est.chi[3], est.chi[4], self.cfg.safety)
        if reason:
            problems.append(f"vehicle not level on the ground ({reason})")
        return problems

    def _device_faults(self) -> list[str]:
        faults = (safety.device_fault(self.ports.arm.fault), safety.device_fault(self.ports.spool.fault))
        return [reason for reason in faults if reason]

    async def _arm_and_offboard(self) -> None:
        p = self.ports
        await p.flight.arm()
        self._event("armed", {})
        level = AttitudeSetpoint(q_wxyz=frames.euler_zyx_to_quat(np.array([0.0, 0.0, self._estimate.chi[5]])), thrust_norm=0.0)
        # PX4 accepts OFFBOARD only once a setpoint stream is flowing
        for _ in range(2):
            await p.flight.send_setpoint(level)
            await self._mocap.forward(p.clock.now_s())
            await p.clock.sleep_until(p.clock.now_s() + 1.0 / self.cfg.loop.rate_hz)
        await p.flight.start_offboard()
        self._event("offboard", {})

    async def _emergency_land(self) -> None:
        with contextlib.suppress(Exception):
            tel = self.ports.flight.telemetry()
            if tel is not None and tel.armed:
                await self.ports.flight.land()
                self._event("autopilot land", {"why": "companion error"})

    async def _close_log(self) -> None:
        if self.log is not None:
            self.log.close()

    # --- the tick ---------------------------------------------------------------------------

    def _note_mocap_track(self) -> None:
        stats = self.estimator.stats
        counts = (stats.tracks_lost, stats.verdicts[PoseVerdict.REACQUIRED])
        kinds = ("mocap track lost", "mocap track reacquired")
        for kind, before, now in zip(kinds, self._mocap_track_counts, counts):
            if now > before:
                self._event(kind, {"rejected": stats.rejected})
        self._mocap_track_counts = counts

    def _current_reference(self) -> Reference:
        if self.sequencer is not None:
            return self.sequencer.current_reference()
        if self._still_ref is None:
            self._still_ref = _still(self._estimate.t_s, self._estimate.chi, self._estimate.chi, "takeover")
        return self._still_ref

    async def _tick(self, t_s: float, k: int) -> bool:
        p = self.ports
        dt = 0.0 if math.isnan(self._last_t_s) else t_s - self._last_t_s
        self._last_t_s = t_s
        tel = p.flight.telemetry()
        joints = p.arm.latest()
        est = self.estimator.update(t_s, p.pose.latest(), tel.imu if tel is not None else None, joints)
        est = self._estimate = est or self._estimate
        await self._mocap.forward(t_s)
        self._note_mocap_track()
        spool = p.spool.latest()
        band_closed = spool.band_closed if spool is not None else None
        if tel is not None and not tel.armed:
            self._note_outcome("disarmed by the autopilot")
            self._event("disarmed", {"by": "autopilot"})
            return False

        reasons = self._reasons(t_s, est, tel, joints)
        previous = self.failsafe.state
        if self._land_request:
            self.failsafe.land_now(t_s, f"abort: {self._land_request}")
            self._land_request = None
        state = self.failsafe.update(t_s, reasons)
        if state is not previous:
            self._event("failsafe", {"state": state.value, "reason": self.failsafe.reason})
            if state is Failsafe.LAND:
                self._note_outcome(f"failsafe land: {self.failsafe.reason}")

        if state is Failsafe.NOMINAL and self.sequencer is not None:
            ref, actions = self.sequencer.update(t_s - self._paused_s, est.chi, band_closed)
            self._still_ref = None
            for action in actions:
                self._on_action(t_s, action)
        elif state is Failsafe.HOLD:
            self._paused_s += dt
            if self._still_ref is None:
                self._still_ref = _still(t_s, est.chi, self._current_reference().chi, "failsafe hold")
            ref = self._still_ref
        else:
            ref = await self._landing_reference(t_s, est, reasons)

        if self._autopilot_landing:
            self._record(t_s, est, ref, None, None, None, spool)
            return True

        out = self.controller.update(t_s, est.chi, est.dchi, ref.chi, ref.dchi, ref.ddchi)
        hover = self._hover_thrust_norm(dt, est, tel)
        setpoint = (to_actuator_setpoint if self.output_mode is OutputMode.TORQUE else to_attitude_setpoint)(
            out, self.cfg, hover)
        if self._landing():
            setpoint = await self._landing_setpoint(t_s, est, setpoint)
        self._note_thrust_sent(dt, setpoint, est)
        # a command a device refuses is a failsafe reason for the next tick, not the end of the run:
        # the autopilot keeps the last setpoint it took, the servos their last goal
        try:
            await p.flight.send_setpoint(setpoint)
        except (InputRejected, DeviceError) as exc:
            self._command_refused(t_s, "setpoint", exc)
        joint_command = to_joint_command(out, ref.chi, self.cfg)
        try:
            p.arm.submit(joint_command)
        except (InputRejected, DeviceError) as exc:
            self._command_refused(t_s, "joint command", exc)
        self._drive_release(t_s, spool)
        self._record(t_s, est, ref, out, setpoint, joint_command, spool)
        if self._landing() and self._touched_down(t_s, est):
            await p.flight.disarm()
            self.failsafe.landed(t_s)
            self._event("disarmed", {"by": "companion"})
            if self.sequencer is not None and not self.sequencer.finished:
                self._note_outcome("landed before the mission ended")
            return False
        return True

    def _command_refused(self, t_s: float, what: str, exc: Exception) -> None:
        if not self._refused_commands and not self._refusing:  # logged when refusals begin, not every tick
            self._event("command refused", {"what": what, "why": str(exc)})
        self._refused_commands.append(f"{what} refused by the device ({exc})")

    def _hover_thrust_norm(self, dt: float, est: StateEstimate, tel: VehicleTelemetry | None) -> float | None:
        """Departure 4's estimate (None when it is off): each new IMU sample's vertical specific
        force against the collective the rotors deliver by now, in the air only."""
        if self.hover_thrust is None:
            return None
        imu = tel.imu if tel is not None else None
        if imu is not None and imu.t_s > self._hover_thrust_imu_t_s:
            self._hover_thrust_imu_t_s = imu.t_s
            up = frames.euler_zyx_to_rotmat(est.chi[3:6])[2] @ imu.accel_flu_m_s2
            self.hover_thrust.update(dt, self._thrust_z_norm, up, tel.in_air)
        return float(self.hover_thrust.hover_thrust_norm)

    def _note_thrust_sent(self, dt: float, setpoint, est: StateEstimate) -> None:
        """The vertical collective the rotors deliver: what was sent (after any landing override),
        through the nominal rotor lag (the rotors take ``time_constant_s`` to follow)."""
        sent_z = float(setpoint.thrust_norm) * float(frames.body_z_axis_from_euler(est.chi[3:6])[2])
        tc = self.cfg.rotors.time_constant_s
        follow = 1.0 - math.exp(-dt / tc) if tc > 0.0 else 1.0
        self._thrust_z_norm += follow * (sent_z - self._thrust_z_norm)

    def _reasons(self, t_s: float, est: StateEstimate, tel, joints) -> list[str]:
        cfg = self.cfg.safety
        imu = tel.imu if tel is not None else None
        refused, self._refused_commands = self._refused_commands, []
        self._refusing = bool(refused)
        checks = (
            *self._device_faults(),  # first: a lost bus is why its samples then go stale
            *refused,
            safety.pose_check(est.pose_age_s, cfg),
            safety.stale("imu", t_s - imu.t_s if imu is not None else math.inf, cfg.imu_stale_s),
            safety.stale("joints", t_s - joints.t_s if joints is not None else math.inf, cfg.joints_stale_s),
            safety.finite("state estimate", np.concatenate([est.chi, est.dchi])),
            safety.geofence(est.chi[:3], cfg),
            safety.tilt(est.chi[3], est.chi[4], cfg),
            safety.rates(est.dchi[3:6], cfg),
            safety.tracking(float(np.linalg.norm(est.chi[:3] - self._current_reference().chi[:3])), cfg),
        )
        return [reason for reason in checks if reason]

    async def _landing_reference(self, t_s: float, est: StateEstimate, reasons: list[str]) -> Reference:
        if any(r.startswith("pose lost") for r in reasons) and not self._autopilot_landing:
            # without a pose the companion cannot close the loop: the autopilot lands on its own estimate
            self._autopilot_landing = True
            self._event("autopilot land", {"why": "pose lost"})
            with contextlib.suppress(DeviceError):
                await self.ports.flight.land()
        base = self._current_reference()
        if self._land is None:
            self._land = (est.chi[:2].copy(), float(est.chi[2]), t_s)
        xy, z0, t0 = self._land
        speed = self.cfg.safety.land_speed_m_s
        target = self._rest_z_m - LAND_BELOW_REST_M
        z = max(z0 - speed * (t_s - t0), target)
        chi = base.chi.copy()
        chi[:3] = (xy[0], xy[1], z)
        chi[3:5] = 0.0
        dchi = np.zeros(8)
        dchi[2] = -speed if z > target else 0.0
        return Reference(t_s=t_s, chi=chi, dchi=dchi, ddchi=np.zeros(8), step="failsafe land")

    async def _landing_setpoint(self, t_s: float, est: StateEstimate, setpoint):
        """Near the floor the thrust ramps down so the vehicle settles on its feet (the law would
        otherwise hover it weightless at the resting height); a landing that takes too long is
        handed to the autopilot."""
        if math.isnan(self._landing_since):
            self._landing_since = t_s
        if t_s - self._landing_since > LAND_TIMEOUT_S and not self._autopilot_landing:
            self._autopilot_landing = True
            self._event("autopilot land", {"why": f"landing not finished in {LAND_TIMEOUT_S:g} s"})
            await self.ports.flight.land()
        if est.chi[2] > self._rest_z_m + SPOOL_DOWN_HEIGHT_M and math.isnan(self._spool_down_since):
            return setpoint
        if math.isnan(self._spool_down_since):
            self._spool_down_since = t_s
            self._event("spool down", {})
        factor = max(0.0, 1.0 - (t_s - self._spool_down_since) / SPOOL_DOWN_S)
        return dataclasses.replace(setpoint, thrust_norm=float(setpoint.thrust_norm) * factor)

    def _landing(self) -> bool:
        # the sequencer's land step stays "landing" after it reports mission_complete: until disarmed
        return self.failsafe.state is Failsafe.LAND or (self.sequencer is not None and self.sequencer.tracked_window_s[1] is not None)

    def _touched_down(self, t_s: float, est: StateEstimate) -> bool:
        low = est.chi[2] <= self._rest_z_m + TOUCHDOWN_HEIGHT_M and abs(est.dchi[2]) < TOUCHDOWN_SPEED_M_S
        if not low:
            self._touchdown_since = math.nan
            return False
        if math.isnan(self._touchdown_since):
            self._touchdown_since = t_s
        return t_s - self._touchdown_since >= TOUCHDOWN_HOLD_S

    def _on_action(self, t_s: float, action: str) -> None:
        self._event(action, {})
        if action == "release_start":
            self._release = OpeningRoutine(self.cfg.gripper)
        elif action == "grasp_timeout_abort":
            self._note_outcome("aborted: no grasp within the timeout")
        elif action == "grasped":
            self._grasp.update(triggered=True, t_s=t_s, held=True)

    def _drive_release(self, t_s: float, spool) -> None:
        if self._release is None:
            return
        duty = self._release.step(t_s, spool)
        if self._release.done:
            self.ports.spool.stop_motor()
            outcome = self._release.outcome
            self._event("release_done", {"outcome": outcome.value if outcome is not None else None})
            self._grasp["released_t_s"] = t_s
            self.sequencer.release_done()
            self._release = None
        else:
            self.ports.spool.set_duty(duty)

    def _note_outcome(self, why: str) -> None:
        if self._outcome == "completed":
            self._outcome = why

    def _event(self, kind: str, detail: dict) -> None:
        t = self.ports.clock.now_s()
        self.events.append((t, kind, detail))
        if self.log is not None:
            self.log.write_event(t, kind, detail)

    def _record(self, t_s, est, ref, out, setpoint, joint_command, spool) -> None:
        chi_ref = ref.chi.copy()
        if out is not None:
            chi_ref[3:5] = np.asarray(out.rpy_des_rad)[:2]
        tracked = self.sequencer is not None and self.sequencer.is_tracked(t_s - self._paused_s) \
            and self.failsafe.state is Failsafe.NOMINAL
        true_chi, true_dchi = self.truth() if self.truth is not None else (None, None)
        self._rows_t.append(t_s)
        self._rows_chi.append(est.chi.copy())
        self._rows_ref.append(chi_ref)
        self._rows_tracked.append(tracked)
        if true_chi is not None:
            self._rows_true.append(np.asarray(true_chi, dtype=float).copy())
        if self.log is not None:
            step_index = self.sequencer.step_index if self.sequencer is not None else None
            extra = {"failsafe": {"state": self.failsafe.state.value, "reason": self.failsafe.reason},
                     "mocap_gate": self.estimator.stats.as_dict()}
            if self.hover_thrust is not None:
                extra["hover_thrust"] = {"hover_thrust_norm": float(self.hover_thrust.hover_thrust_norm),
                                         "std": math.sqrt(float(self.hover_thrust.variance)),
                                         "rejected": int(self.hover_thrust.rejected)}
            gripper = {"band_closed": spool.band_closed, "spool_angle_rad": spool.spool_angle_rad,
                       "spool_current_a": spool.current_a, "spool_duty": spool.duty} if spool is not None else None
            self.log.write_tick(t_s, estimate=est, reference=ref, true_chi=true_chi, true_dchi=true_dchi,
                                control=out, setpoint=setpoint, joint_command=joint_command, gripper=gripper,
                                step_index=step_index, tracked=tracked,
                                extra=extra)
        if self.progress is not None and t_s >= self._next_progress_s:
            self._next_progress_s = t_s + PROGRESS_PERIOD_S
            self.progress({"t_s": t_s, "step": self.step if out is not None else "autopilot land",
                           "pos_error_m": float(np.linalg.norm(est.chi[:3] - ref.chi[:3]))})

    def _result(self, stats: LoopStats) -> RunResult:
        chi = np.array(self._rows_chi).reshape(-1, 8)
        ref = np.array(self._rows_ref).reshape(-1, 8)
        tracked = np.array(self._rows_tracked, dtype=bool)
        return RunResult(
            outcome=self._outcome, sim_time_s=self._last_t_s, loop=stats,
            rms=rms_per_dof(chi, ref, tracked) if tracked.any() else {},
            grasp=dict(self._grasp), events=self.events, t_s=np.array(self._rows_t), chi=chi, chi_ref=ref,
            chi_true=np.array(self._rows_true) if self._rows_true else None, tracked=tracked,
            failsafe_history=list(self.failsafe.history))


def _still(t_s: float, chi_now: np.ndarray, chi_ref: np.ndarray, step: str) -> Reference:
    """Hold the present position with the reference's heading and arm pose."""
    chi = np.asarray(chi_ref, dtype=float).copy()
    chi[:3] = chi_now[:3]
    chi[3:5] = 0.0
    return Reference(t_s=t_s, chi=chi, dchi=np.zeros(8), ddchi=np.zeros(8), step=step)
