"""One flight session: the ports on one side, the flight core on the other.

:class:`FlightSession` owns the ports for one flight. ``run()`` starts the devices in an
``AsyncExitStack`` (so every device is closed, the spool motor stopped and the log closed however
the run ends), waits for the first samples, checks preflight, arms, primes the setpoint stream,
switches to offboard and runs the fixed-rate loop. Each tick reads the newest sample of every
port, hands them to :meth:`FlightCore.step <companion.core.flight_core.FlightCore.step>` and
writes what it returns, in this order: the mocap frame to forward, the events, a LAND request,
the setpoint, the joint command, the spool command, the log row and a DISARM request. What a
flight does lives in the core; this module decides only when the flight may start (every input
present, the preflight checks passed, a mission or a takeover) and otherwise waits, reads and writes.
:meth:`FlightSession.request_land` (SIGINT, SIGTERM, the operator's abort) makes the next tick
start a controlled landing; the run then ends disarmed with the log closed.

A session that starts while the vehicle is already armed and in the air (a restarted service)
never takes off again: the autopilot lands it at once, or its landing goes on.
"""

from __future__ import annotations

import contextlib
import math
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from companion import frames
from companion.config import VehicleConfig
from companion.core import safety
from companion.core.flight_core import AutopilotRequest, CoreInputs, CoreOutputs, FlightCore, TickRow, takeover_requests
from companion.core.metrics import rms_per_dof
from companion.errors import DeviceError, InputRejected, PreflightError
from companion.ports import ArmActuator, Clock, FlightLink, PoseSource, SpoolMotor
from companion.runtime.loop import FixedRateLoop, LoopStats
from companion.types import N_DOF, AttitudeSetpoint, Chi, Event, VehicleTelemetry
from missions import Mission

FIRST_SAMPLES_TIMEOUT_S = 5.0
# ASM: how long the autopilot's own checks may take to pass once the vision stream flows (EKF2
# starts fusing it within about a second; a flight that follows another reopens the link)
AUTOPILOT_SETTLE_S = 3.0
PREFLIGHT_RETRY_S = 0.2  # PX4 streams SYS_STATUS (its health) at 5 Hz [SRC: mavlink_main.cpp]
AUTOPILOT_TIMEOUT_S = 10.0
ESTIMATOR_SETTLE_S = 0.5  # a few frames settle the filter (and give PX4's EKF2 a vision stream before arming)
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
    outcome_kind: str  # companion.core.flight_core.OutcomeKind's value
    outcome_fault: str | None  # the FaultKind value of a failsafe_land outcome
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
    saturated_fraction: float = math.nan  # of the ticks the controller commanded: its command saturated


async def start_devices(ports: Ports, stack: contextlib.AsyncExitStack) -> None:
    """Start every port, each closed by ``stack`` however the caller ends."""
    for device in (ports.pose, ports.arm, ports.spool):
        await device.start()
        stack.push_async_callback(device.close)
    await ports.flight.start(timeout_s=AUTOPILOT_TIMEOUT_S)
    stack.push_async_callback(ports.flight.close)


def read_inputs(ports: Ports, refused=(), land_request: str | None = None) -> CoreInputs:
    """The newest sample of every port."""
    return CoreInputs(pose=ports.pose.latest(), telemetry=ports.flight.telemetry(), joints=ports.arm.latest(),
                      spool=ports.spool.latest(), arm_fault=ports.arm.fault, spool_fault=ports.spool.fault,
                      refused=tuple(refused), land_request=land_request)


async def land_unless_landing(flight: FlightLink, tel: VehicleTelemetry) -> bool:
    """Have the autopilot land, unless it already flies a landing (which nothing may interrupt):
    True when LAND was sent."""
    if not takeover_requests(tel.flight_mode):
        return False
    await flight.land()
    return True


class FlightSession:
    """read → :class:`FlightCore` step → write, at the loop's deadlines, for one flight."""

    def __init__(self, cfg: VehicleConfig, mission: Mission | None, ports: Ports, controller: str = "adaptive",
                 log=None, progress: Callable[[dict], None] | None = None,
                 truth: Callable[[], tuple[np.ndarray, np.ndarray]] | None = None):
        self.cfg = cfg
        self.mission = mission
        self.ports = ports
        self.core = FlightCore(cfg, mission, controller)
        self.log = log
        self.progress = progress
        self.truth = truth  # the simulator's true state, for the log only: the core never sees it
        self.loop: FixedRateLoop | None = None
        self.events: list[tuple[float, str, dict]] = []
        self._rows_t: list[float] = []
        self._rows_chi: list[np.ndarray] = []
        self._rows_ref: list[np.ndarray] = []
        self._rows_true: list[np.ndarray] = []
        self._rows_tracked: list[bool] = []
        self._controlled_ticks = 0
        self._saturated_ticks = 0
        self._land_request: str | None = None
        self._refused: list[safety.Fault] = []  # this tick's commands a device refused: next tick's faults
        self._last_t_s = math.nan
        self._next_progress_s = -math.inf

    # --- public -----------------------------------------------------------------------------

    @property
    def step_name(self) -> str:
        return self.core.step_name

    @property
    def failsafe(self):
        return self.core.failsafe

    def request_land(self, why: str = "abort requested") -> None:
        """Land now (SIGTERM, SIGINT, the operator's abort); safe to call from a signal handler."""
        self._land_request = why

    async def run(self) -> RunResult:
        p = self.ports
        async with contextlib.AsyncExitStack() as stack:
            stack.push_async_callback(self._close_log)
            await start_devices(p, stack)
            takeover = await self._preflight()
            if takeover:
                tel = p.flight.telemetry()
                requests = self.core.take_over(p.clock.now_s(), tel.flight_mode)
                if requests:
                    await p.flight.land()
                self._write_events(self.core.take_events())
            elif self.mission is None:
                self.core.nothing_to_take_over(p.clock.now_s())
                self._write_events(self.core.take_events())
                return self._result(LoopStats(rate_hz=self.cfg.loop.rate_hz))
            else:
                self.core.begin()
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
        all_since_s = math.nan  # the estimate's time when every input was first there
        while True:
            t, inputs = await self._observe()
            est = self.core.estimate
            fresh_pose = est is not None and est.pose_age_s <= self.cfg.safety.pose_stale_s  # not one the gate keeps rejecting
            have = {"mocap pose": fresh_pose, "autopilot telemetry": inputs.telemetry is not None,
                    "arm joints": inputs.joints is not None, "spool motor": inputs.spool is not None}
            if all(have.values()):
                all_since_s = est.t_s if math.isnan(all_since_s) else all_since_s
                if est.t_s - all_since_s >= ESTIMATOR_SETTLE_S:
                    break
            if t > t_end:
                missing = [name for name, ok in have.items() if not ok]
                raise DeviceError(f"no data within {FIRST_SAMPLES_TIMEOUT_S:g} s from: {', '.join(missing)}")
            await p.clock.sleep_until(t + 1.0 / self.cfg.loop.rate_hz)
        if inputs.telemetry.armed:
            # in the air, or not yet known to be on the ground (the land detector's first report
            # can trail the armed state): a vehicle this process did not arm is only ever landed
            return True
        if self.mission is None:
            return False  # a takeover of a vehicle already down: nothing will fly, nothing to check
        t_settled = p.clock.now_s() + AUTOPILOT_SETTLE_S
        while True:  # mocap keeps flowing while the autopilot's checks come good
            problems = await p.flight.preflight_problems()
            problems += self.core.state_problems(read_inputs(p))
            if not problems:
                break
            if p.clock.now_s() >= t_settled:
                raise PreflightError(problems)
            t_retry = p.clock.now_s() + PREFLIGHT_RETRY_S
            while (t := (await self._observe())[0]) < t_retry:
                await p.clock.sleep_until(t + 1.0 / self.cfg.loop.rate_hz)
        return False

    async def _observe(self) -> tuple[float, CoreInputs]:
        """One look at every input before the flight, forwarding mocap."""
        p = self.ports
        t = p.clock.now_s()
        inputs = read_inputs(p)
        forward = self.core.observe(t, inputs)
        if forward is not None:
            await p.flight.send_mocap(forward)
        return t, inputs

    async def _arm_and_offboard(self) -> None:
        p = self.ports
        await p.flight.arm()
        self._write_events((Event(p.clock.now_s(), "armed", {}),))
        yaw = self.core.estimate.chi[Chi.YAW]
        level = AttitudeSetpoint(q_wxyz=frames.euler_zyx_to_quat(np.array([0.0, 0.0, yaw])), thrust_norm=0.0)
        # PX4 accepts OFFBOARD only once a setpoint stream is flowing
        for _ in range(2):
            await p.flight.send_setpoint(level)
            forward = self.core.mocap_due(p.clock.now_s())
            if forward is not None:
                await p.flight.send_mocap(forward)
            await p.clock.sleep_until(p.clock.now_s() + 1.0 / self.cfg.loop.rate_hz)
        await p.flight.start_offboard()
        self._write_events((Event(p.clock.now_s(), "offboard", {}),))

    async def _emergency_land(self) -> None:
        with contextlib.suppress(Exception):
            tel = self.ports.flight.telemetry()
            if tel is not None and tel.armed:
                await self.ports.flight.land()
                self._write_events((Event(self.ports.clock.now_s(), "autopilot_land", {"why": "companion error"}),))

    async def _close_log(self) -> None:
        if self.log is not None:
            self.log.close()

    # --- the tick ---------------------------------------------------------------------------

    async def _tick(self, t_s: float, k: int) -> bool:
        p = self.ports
        self._last_t_s = t_s
        refused, self._refused = self._refused, []
        land_request, self._land_request = self._land_request, None
        out: CoreOutputs = self.core.step(t_s, read_inputs(p, refused, land_request))
        if out.mocap_forward is not None:
            await p.flight.send_mocap(out.mocap_forward)
        self._write_events(out.events)
        if AutopilotRequest.LAND in out.requests:
            with contextlib.suppress(DeviceError):  # the core asks again while the autopilot is not landing
                await p.flight.land()
        # a command a device refuses is a failsafe reason for the next tick, not the end of the run:
        # the autopilot keeps the last setpoint it took, the servos their last goal
        if out.setpoint is not None:
            try:
                await p.flight.send_setpoint(out.setpoint)
            except (InputRejected, DeviceError) as exc:
                self._refused.append(safety.command_refused("setpoint", str(exc)))
        if out.joint_command is not None:
            try:
                p.arm.submit(out.joint_command)
            except (InputRejected, DeviceError) as exc:
                self._refused.append(safety.command_refused("joint command", str(exc)))
        if out.spool_stop:
            p.spool.stop_motor()
        elif out.spool_duty is not None:
            p.spool.set_duty(out.spool_duty)
        if self._refused and not refused:  # logged when refusals begin, not every tick
            first = self._refused[0]
            self._write_events((Event(t_s, "command_refused", {"what": first.subject, "why": first.detail}),))
        if out.row is not None:
            self._record(out.row)
        if AutopilotRequest.DISARM in out.requests:
            await p.flight.disarm()
        return out.running

    def _write_events(self, events) -> None:
        for event in events:
            self.events.append((event.t_s, event.kind, event.detail))
            if self.log is not None:
                self.log.write_event(event.t_s, event.kind, event.detail)

    def _record(self, row: TickRow) -> None:
        true_chi, true_dchi = self.truth() if self.truth is not None else (None, None)
        self._rows_t.append(row.t_s)
        self._rows_chi.append(row.estimate.chi.copy())
        self._rows_ref.append(row.chi_ref)
        self._rows_tracked.append(row.tracked)
        if row.control is not None:
            self._controlled_ticks += 1
            self._saturated_ticks += bool(np.any(row.control.diagnostics.get("saturated", False)))
        if true_chi is not None:
            self._rows_true.append(np.asarray(true_chi, dtype=float).copy())
        if self.log is not None:
            spool = row.spool
            gripper = {"band_closed": spool.band_closed, "spool_angle_rad": spool.spool_angle_rad,
                       "spool_current_a": spool.current_a, "spool_duty": spool.duty} if spool is not None else None
            self.log.write_tick(row.t_s, estimate=row.estimate, reference=row.reference, true_chi=true_chi,
                                true_dchi=true_dchi, control=row.control, setpoint=row.setpoint,
                                joint_command=row.joint_command, gripper=gripper, step_index=row.step_index,
                                tracked=row.tracked, chi_ref=row.chi_ref, extra=row.extra)
        if self.progress is not None and row.t_s >= self._next_progress_s:
            self._next_progress_s = row.t_s + PROGRESS_PERIOD_S
            self.progress({"t_s": row.t_s, "step": self.step_name if row.control is not None else "autopilot land",
                           "step_index": row.step_index,
                           "pos_error_m": float(np.linalg.norm(row.estimate.chi[Chi.POS] - row.reference.chi[Chi.POS]))})

    def _result(self, stats: LoopStats) -> RunResult:
        chi = np.array(self._rows_chi).reshape(-1, N_DOF)
        ref = np.array(self._rows_ref).reshape(-1, N_DOF)
        tracked = np.array(self._rows_tracked, dtype=bool)
        flight = self.core.flight
        return RunResult(
            outcome=flight.outcome, outcome_kind=flight.outcome_kind.value,
            outcome_fault=flight.outcome_fault.value if flight.outcome_fault is not None else None,
            sim_time_s=self._last_t_s, loop=stats,
            rms=rms_per_dof(chi, ref, tracked) if tracked.any() else {},
            grasp=dict(flight.grasp), events=self.events, t_s=np.array(self._rows_t), chi=chi, chi_ref=ref,
            chi_true=np.array(self._rows_true) if self._rows_true else None, tracked=tracked,
            failsafe_history=list(flight.failsafe.history),
            saturated_fraction=self._saturated_ticks / self._controlled_ticks if self._controlled_ticks else math.nan)
