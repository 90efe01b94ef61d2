"""The flight core: one pure, synchronous step from the ports' newest samples to every command.

``FlightCore.step(t_s, inputs) -> outputs`` owns what the companion decides in flight: the state
estimator and its mocap gate, the typed faults and the failsafe machine, the mission sequencer,
the control law and its allocation, the hover-thrust estimate (departure 4), the companion's own
landing (touchdown, spool-down, hand-over to the autopilot) and the gripper's release routine.
It takes the latest sample of each port with its timestamp (:class:`CoreInputs`) and returns the
setpoint, the joint command, the spool command, the pose to forward to the autopilot, the
requests to the autopilot (land, disarm), the events and the log row (:class:`CoreOutputs`).
No asyncio, no clock, no I/O: the runtime's ``FlightSession`` reads the ports, steps the core
at the loop's deadlines and writes what it returns.

Before the flight the session calls :meth:`FlightCore.observe` (estimate and forward mocap
only), then :meth:`FlightCore.begin` (a mission from the estimated start) or
:meth:`FlightCore.take_over` (a vehicle found armed in the air: the autopilot lands it).

**Many flights at once.** ``FlightCore(..., batch_size=N)`` steps N independent flights: ``step``
takes N inputs and returns N outputs, and the control law (the part whose cost grows with the
model) runs once over the leading batch dimension. The discrete parts — the estimator's gate,
the failsafe machine, the sequencer, landing and release — keep one small state per flight. A
flight gives the same outputs alone and inside a batch (``tests/unit/test_flight_core.py``).
"""

from __future__ import annotations

import dataclasses
import enum
import math
from dataclasses import dataclass
from typing import Protocol, Sequence

import numpy as np

from companion import frames
from companion.config import LandingConfig, VehicleConfig
from companion.core import safety
from companion.core.control import make_controller
from companion.core.control.allocation import (ControlOutput, to_actuator_setpoint, to_attitude_setpoint,
                                               to_joint_command)
from companion.core.control.hover_thrust import HoverThrustEstimator
from companion.core.estimation import PoseVerdict, StateEstimator
from companion.core.release import OpeningRoutine
from companion.core.safety import Failsafe, FailsafeMachine, Fault, FaultKind
from companion.types import (Chi, DeviceFault, Event, FlightMode, JointCommand, JointState,
                             N_DOF, OutputMode, PoseSample, Reference, Setpoint, SpoolState, StateEstimate,
                             VehicleTelemetry)
from companion.errors import InputRejected
from missions import Mission, MissionSequencer

MOCAP_FORWARD_HZ = 50.0  # ODOMETRY to PX4 at 30–50 Hz [SRC: reference/mavlink-px4.md]
MOCAP_FORWARD_SLACK_S = 0.001  # a tick up to 1 ms early still forwards (loop jitter; the link allows as much)
# ASM: a LAND the autopilot has not taken up by then is asked again (MAVSDK's mode report lags the
# command by up to a few hundred milliseconds; a refused or lost command must not leave it hovering)
LAND_RETRY_S = 1.0


class ReferenceSource(Protocol):
    """Where a flight's reference comes from: the mission sequencer
    (:class:`missions.MissionSequencer`), or a scripted trajectory given to :meth:`FlightCore.begin`."""

    step_name: str
    step_index: int
    finished: bool
    tracked_window_s: tuple[float | None, float | None]  # (end of take-off, start of landing)

    def update(self, t_s: float, chi_now: np.ndarray, band_closed: bool | None) -> tuple[Reference, list[str]]: ...

    def current_reference(self) -> Reference: ...

    def is_tracked(self, t_s: float) -> bool: ...

    def release_done(self) -> None: ...


class OutcomeKind(enum.Enum):
    """How a flight ended, for decisions (a sweep's failure kinds); ``outcome`` is its text."""

    COMPLETED = "completed"
    FAILSAFE_LAND = "failsafe_land"  # the fault that set it is ``outcome_fault``
    AUTOPILOT_DISARMED = "autopilot_disarmed"
    LANDED_EARLY = "landed_early"
    GRASP_TIMEOUT = "grasp_timeout"
    TAKEOVER = "takeover"


class AutopilotRequest(enum.Enum):
    """What the core asks of the autopilot. The session sends LAND before the tick's setpoint
    and DISARM after every other command."""

    LAND = "land"
    DISARM = "disarm"


@dataclass(frozen=True, slots=True)
class CoreInputs:
    """One flight's newest sample from each port, each stamped with its own time, and what the
    session learnt since the last step (commands a device refused, the operator's abort)."""

    pose: PoseSample | None = None
    telemetry: VehicleTelemetry | None = None
    joints: JointState | None = None
    spool: SpoolState | None = None
    arm_fault: DeviceFault | None = None
    spool_fault: DeviceFault | None = None
    refused: tuple[Fault, ...] = ()
    land_request: str | None = None


@dataclass(frozen=True, slots=True)
class TickRow:
    """What the log records of one tick (the session adds the simulator's truth, where there is one)."""

    t_s: float
    estimate: StateEstimate
    reference: Reference
    chi_ref: np.ndarray  # the reference with the controller's φd, θd in the roll/pitch slots
    control: ControlOutput | None
    setpoint: Setpoint | None
    joint_command: JointCommand | None
    spool: SpoolState | None
    step_index: int | None
    tracked: bool
    extra: dict


@dataclass(frozen=True, slots=True)
class CoreOutputs:
    setpoint: Setpoint | None = None
    joint_command: JointCommand | None = None
    spool_duty: float | None = None  # None: leave the spool motor as it is
    spool_stop: bool = False
    mocap_forward: PoseSample | None = None
    requests: tuple[AutopilotRequest, ...] = ()
    events: tuple[Event, ...] = ()
    row: TickRow | None = None
    running: bool = True


class MocapRelay:
    """Which accepted frame goes to the autopilot now: each once, at most MOCAP_FORWARD_HZ, never
    a raw or rejected frame, never a repeat."""

    def __init__(self) -> None:
        self._sent: PoseSample | None = None
        self._sent_t_s = -math.inf

    def due(self, t_s: float, accepted: PoseSample | None) -> PoseSample | None:
        if accepted is None or accepted is self._sent \
                or t_s - self._sent_t_s < 1.0 / MOCAP_FORWARD_HZ - MOCAP_FORWARD_SLACK_S:
            return None
        self._sent, self._sent_t_s = accepted, t_s
        return accepted


def takeover_requests(mode: FlightMode | None) -> tuple[AutopilotRequest, ...]:
    """What a vehicle found armed in the air needs of its autopilot: LAND, unless it already flies
    a landing (which nothing may interrupt)."""
    return () if mode is FlightMode.LAND else (AutopilotRequest.LAND,)


def hold_here(t_s: float, chi_now: np.ndarray, chi_ref: np.ndarray, step: str) -> Reference:
    """Hold the present position with the reference's heading and arm pose."""
    chi = np.asarray(chi_ref, dtype=float).copy()
    chi[Chi.POS] = chi_now[Chi.POS]
    chi[Chi.ROLL_PITCH] = 0.0
    return Reference(t_s=t_s, chi=chi, dchi=np.zeros(N_DOF), ddchi=np.zeros(N_DOF), step=step)


def lane_of(out: ControlOutput, i: int, batch_size: int) -> ControlOutput:
    """Flight ``i`` of a control output batched over ``batch_size`` flights (a diagnostic without
    the batch axis is the same for every flight)."""
    return dataclasses.replace(
        out, force_world_n=out.force_world_n[i], thrust_n=out.thrust_n[i], rpy_des_rad=out.rpy_des_rad[i],
        rpy_rate_des_rad_s=out.rpy_rate_des_rad_s[i], torque_body_flu_nm=out.torque_body_flu_nm[i],
        joint_torque_nm=out.joint_torque_nm[i], tau=out.tau[i],
        diagnostics={k: np.asarray(v)[i] if np.shape(v)[:1] == (batch_size,) else v
                     for k, v in out.diagnostics.items()})


class _Flight:
    """The discrete state of one flight: everything but the control law's."""

    def __init__(self, cfg: VehicleConfig):
        self.cfg = cfg
        self.landing_cfg: LandingConfig = cfg.landing
        self.estimator = StateEstimator(tuning=cfg.estimator, safety=cfg.safety)
        self.hover_thrust = HoverThrustEstimator(cfg.control.hover_thrust_norm) \
            if cfg.control.hover_thrust_estimator else None
        self.failsafe = FailsafeMachine(cfg.safety)
        self.relay = MocapRelay()
        self.sequencer: ReferenceSource | None = None
        self.estimate: StateEstimate | None = None
        self.reference: Reference | None = None  # this step's
        self.dt_s = 0.0  # since the previous step
        self.rest_z_m = math.nan
        self.last_t_s = math.nan
        self.paused_s = 0.0
        self.still_ref: Reference | None = None
        self.land_from: tuple[np.ndarray, float, float] | None = None  # (xy, z0, t0)
        self.autopilot_landing = False
        self.land_requested_t_s = -math.inf
        self.release: OpeningRoutine | None = None
        self.touchdown_since_s = math.nan
        self.spool_down_since_s = math.nan
        self.landing_since_s = math.nan
        self.thrust_z_norm = 0.0  # the vertical part of the collective the rotors deliver (departure 4)
        self.hover_thrust_imu_t_s = -math.inf  # the IMU sample departure 4 fused last
        self.track_counts = (0, 0)  # (tracks lost, re-acquired) already reported
        self.outcome = "completed"
        self.outcome_kind = OutcomeKind.COMPLETED
        self.outcome_fault: FaultKind | None = None  # the fault of a FAILSAFE_LAND outcome
        self.grasp: dict = {"triggered": False, "t_s": None, "offset_mm": None, "held": False, "released_t_s": None}
        self.running = True
        self.events: list[Event] = []  # this step's

    # --- before the flight ------------------------------------------------------------------

    def observe(self, t_s: float, inputs: CoreInputs) -> PoseSample | None:
        tel = inputs.telemetry
        est = self.estimator.update(t_s, inputs.pose, tel.imu if tel is not None else None, inputs.joints)
        self.estimate = est or self.estimate
        return self.relay.due(t_s, self.estimator.accepted_pose)

    def state_problems(self, inputs: CoreInputs) -> list[str]:
        """Why the vehicle may not arm, on the companion's side."""
        est, cfg = self.estimate, self.cfg.safety
        problems = [str(fault) for fault in (safety.device_fault(inputs.arm_fault),
                                             safety.device_fault(inputs.spool_fault)) if fault]
        fault = safety.geofence(est.chi[Chi.POS], cfg)
        if fault:
            problems.append(f"start position outside the geofence ({fault})")
        fault = safety.tilt(est.chi[Chi.ROLL], est.chi[Chi.PITCH], cfg)
        if fault:
            problems.append(f"vehicle not level on the ground ({fault})")
        return problems

    # --- the step ---------------------------------------------------------------------------

    def event(self, t_s: float, kind: str, detail: dict) -> None:
        self.events.append(Event(t_s, kind, detail))

    def note_outcome(self, kind: OutcomeKind, why: str, fault: FaultKind | None = None) -> None:
        """The first reason the flight did not complete is its outcome."""
        if self.outcome_kind is OutcomeKind.COMPLETED:
            self.outcome, self.outcome_kind, self.outcome_fault = why, kind, fault

    def current_reference(self) -> Reference:
        if self.sequencer is not None:
            return self.sequencer.current_reference()
        if self.still_ref is None:
            self.still_ref = hold_here(self.estimate.t_s, self.estimate.chi, self.estimate.chi, "takeover")
        return self.still_ref

    def landing(self) -> bool:
        # the sequencer's land step stays "landing" after it reports mission_complete: until disarmed
        return self.failsafe.state is Failsafe.LAND or \
            (self.sequencer is not None and self.sequencer.tracked_window_s[1] is not None)

    def sense(self, t_s: float, inputs: CoreInputs) -> tuple[Reference | None, list[AutopilotRequest], PoseSample | None]:
        """Everything before the control law: (the reference, or None when the law is not
        flown this step; requests; the pose to forward)."""
        dt = 0.0 if math.isnan(self.last_t_s) else t_s - self.last_t_s
        self.last_t_s, self.dt_s = t_s, dt
        tel = inputs.telemetry
        forward = self.observe(t_s, inputs)
        est = self.estimate
        self._note_mocap_track(t_s)
        requests: list[AutopilotRequest] = []
        if tel is not None and not tel.armed:
            self.note_outcome(OutcomeKind.AUTOPILOT_DISARMED, "disarmed by the autopilot")
            self.event(t_s, "disarmed", {"by": "autopilot"})
            self.running = False
            return None, requests, forward

        if self.autopilot_landing and tel is not None and tel.flight_mode is not FlightMode.LAND \
                and t_s - self.land_requested_t_s >= LAND_RETRY_S:
            self.request_land(t_s, requests, f"the autopilot is in {tel.flight_mode.value if tel.flight_mode else 'no'} "
                                             "mode: LAND again")
        faults = self._faults(t_s, est, inputs)
        previous = self.failsafe.state
        if inputs.land_request:
            self.failsafe.land_now(t_s, safety.abort(inputs.land_request))
        state = self.failsafe.update(t_s, faults)
        if state is not previous:
            self.event(t_s, "failsafe", {"state": state.value, "reason": self.failsafe.reason})
            if state is Failsafe.LAND:
                cause = self.failsafe.cause
                self.note_outcome(OutcomeKind.FAILSAFE_LAND, f"failsafe land: {self.failsafe.reason}",
                                  cause.kind if cause is not None else None)

        band_closed = inputs.spool.band_closed if inputs.spool is not None else None
        if state is Failsafe.NOMINAL and self.sequencer is not None:
            ref, actions = self.sequencer.update(t_s - self.paused_s, est.chi, band_closed)
            self.still_ref = None
            for action in actions:
                self._on_action(t_s, action)
        elif state is Failsafe.HOLD:
            self.paused_s += dt
            if self.still_ref is None:
                self.still_ref = hold_here(t_s, est.chi, self.current_reference().chi, "failsafe hold")
            ref = self.still_ref
        else:
            ref = self._landing_reference(t_s, est, faults, requests)
        self.reference = ref
        return ref, requests, forward

    def finish(self, t_s: float, inputs: CoreInputs, out: ControlOutput | None, setpoint: Setpoint | None,
               requests: list[AutopilotRequest]) -> tuple[Setpoint | None, JointCommand | None, float | None, bool]:
        """Everything after the control law: (setpoint, joint command, spool duty, spool stop)."""
        est, ref = self.estimate, self.reference
        if out is None:
            return None, None, None, False
        if self.landing():
            setpoint = self._landing_setpoint(t_s, est, setpoint, requests)
        self._note_thrust_sent(self.dt_s, setpoint, est)
        joint_command = to_joint_command(out, ref.chi, self.cfg.joints)
        duty, stop = self._drive_release(t_s, inputs.spool)
        return setpoint, joint_command, duty, stop

    def touchdown(self, t_s: float, requests: list[AutopilotRequest]) -> None:
        """After the tick's row: on the ground for long enough, the companion disarms."""
        if self.landing() and self._touched_down(t_s, self.estimate):
            requests.append(AutopilotRequest.DISARM)
            self.failsafe.landed(t_s)
            self.event(t_s, "disarmed", {"by": "companion"})
            if self.sequencer is not None and not self.sequencer.finished:
                self.note_outcome(OutcomeKind.LANDED_EARLY, "landed before the mission ended")
            self.running = False

    def hover_thrust_norm(self, inputs: CoreInputs) -> float | None:
        """Departure 4's estimate (None when it is off): each new IMU sample's vertical specific
        force against the collective the rotors deliver by now, in the air only."""
        if self.hover_thrust is None:
            return None
        tel = inputs.telemetry
        imu = tel.imu if tel is not None else None
        if imu is not None and imu.t_s > self.hover_thrust_imu_t_s:
            self.hover_thrust_imu_t_s = imu.t_s
            up = frames.euler_zyx_to_rotmat(self.estimate.chi[Chi.RPY])[2] @ imu.accel_flu_m_s2
            self.hover_thrust.update(self.dt_s, self.thrust_z_norm, up, tel.in_air)
        return float(self.hover_thrust.hover_thrust_norm)

    def row(self, t_s: float, inputs: CoreInputs, out, setpoint, joint_command) -> TickRow:
        ref = self.reference
        chi_ref = ref.chi.copy()
        if out is not None:
            chi_ref[Chi.ROLL_PITCH] = np.asarray(out.rpy_des_rad)[:2]
        tracked = self.sequencer is not None and self.sequencer.is_tracked(t_s - self.paused_s) \
            and self.failsafe.state is Failsafe.NOMINAL
        extra = {"failsafe": {"state": self.failsafe.state.value, "reason": self.failsafe.reason},
                 "mocap_gate": self.estimator.stats.as_dict()}
        if self.hover_thrust is not None:
            extra["hover_thrust"] = {"hover_thrust_norm": float(self.hover_thrust.hover_thrust_norm),
                                     "std": math.sqrt(float(self.hover_thrust.variance)),
                                     "rejected": int(self.hover_thrust.rejected)}
        return TickRow(t_s=t_s, estimate=self.estimate, reference=ref, chi_ref=chi_ref, control=out,
                       setpoint=setpoint, joint_command=joint_command, spool=inputs.spool,
                       step_index=self.sequencer.step_index if self.sequencer is not None else None,
                       tracked=tracked, extra=extra)

    # --- parts ------------------------------------------------------------------------------

    def request_land(self, t_s: float, requests: list[AutopilotRequest], why: str) -> None:
        """The autopilot lands the vehicle on its own estimate from now on; the law stops."""
        self.autopilot_landing = True
        self.land_requested_t_s = t_s
        self.event(t_s, "autopilot_land", {"why": why})
        if AutopilotRequest.LAND not in requests:
            requests.insert(0, AutopilotRequest.LAND)

    def _note_mocap_track(self, t_s: float) -> None:
        stats = self.estimator.stats
        counts = (stats.tracks_lost, stats.verdicts[PoseVerdict.REACQUIRED])
        for kind, before, now in zip(("mocap track lost", "mocap track reacquired"), self.track_counts, counts):
            if now > before:
                self.event(t_s, kind, {"rejected": stats.rejected})
        self.track_counts = counts

    def _faults(self, t_s: float, est: StateEstimate, inputs: CoreInputs) -> list[Fault]:
        cfg = self.cfg.safety
        tel, joints = inputs.telemetry, inputs.joints
        imu = tel.imu if tel is not None else None
        checks = (
            safety.device_fault(inputs.arm_fault),  # first: a lost bus is why its samples then go stale
            safety.device_fault(inputs.spool_fault),
            *inputs.refused,
            safety.pose_check(est.pose_age_s, cfg),
            safety.stale("imu", t_s - imu.t_s if imu is not None else math.inf, cfg.imu_stale_s),
            safety.stale("joints", t_s - joints.t_s if joints is not None else math.inf, cfg.joints_stale_s),
            safety.finite("state estimate", np.concatenate([est.chi, est.dchi])),
            safety.geofence(est.chi[Chi.POS], cfg),
            safety.tilt(est.chi[Chi.ROLL], est.chi[Chi.PITCH], cfg),
            safety.rates(est.dchi[Chi.RPY], cfg),
            safety.tracking(float(np.linalg.norm(est.chi[Chi.POS] - self.current_reference().chi[Chi.POS])), cfg),
        )
        return [fault for fault in checks if fault]

    def _landing_reference(self, t_s: float, est: StateEstimate, faults: list[Fault],
                           requests: list[AutopilotRequest]) -> Reference:
        if any(f.kind is FaultKind.POSE_LOST for f in faults) and not self.autopilot_landing:
            # without a pose the companion cannot close the loop: the autopilot lands on its own estimate
            self.request_land(t_s, requests, "pose lost")
        base = self.current_reference()
        if self.land_from is None:
            self.land_from = (est.chi[Chi.XY].copy(), float(est.chi[Chi.Z]), t_s)
        xy, z0, t0 = self.land_from
        speed = self.cfg.safety.land_speed_m_s
        target = self.rest_z_m - self.landing_cfg.below_rest_m
        z = max(z0 - speed * (t_s - t0), target)
        chi = base.chi.copy()
        chi[Chi.POS] = (xy[0], xy[1], z)
        chi[Chi.ROLL_PITCH] = 0.0
        dchi = np.zeros(N_DOF)
        dchi[Chi.Z] = -speed if z > target else 0.0
        return Reference(t_s=t_s, chi=chi, dchi=dchi, ddchi=np.zeros(N_DOF), step="failsafe land")

    def _landing_setpoint(self, t_s: float, est: StateEstimate, setpoint: Setpoint,
                          requests: list[AutopilotRequest]) -> Setpoint:
        """Near the floor the thrust ramps down so the vehicle settles on its feet (the law would
        otherwise hover it weightless at the resting height); a landing that takes too long is
        handed to the autopilot."""
        landing = self.landing_cfg
        if math.isnan(self.landing_since_s):
            self.landing_since_s = t_s
        if t_s - self.landing_since_s > landing.timeout_s and not self.autopilot_landing:
            self.request_land(t_s, requests, f"landing not finished in {landing.timeout_s:g} s")
        if est.chi[Chi.Z] > self.rest_z_m + landing.spool_down_height_m and math.isnan(self.spool_down_since_s):
            return setpoint
        if math.isnan(self.spool_down_since_s):
            self.spool_down_since_s = t_s
            self.event(t_s, "spool_down", {})
        factor = max(0.0, 1.0 - (t_s - self.spool_down_since_s) / landing.spool_down_s)
        return dataclasses.replace(setpoint, thrust_norm=float(setpoint.thrust_norm) * factor)

    def _touched_down(self, t_s: float, est: StateEstimate) -> bool:
        landing = self.landing_cfg
        low = est.chi[Chi.Z] <= self.rest_z_m + landing.touchdown_height_m \
            and abs(est.dchi[Chi.Z]) < landing.touchdown_speed_m_s
        if not low:
            self.touchdown_since_s = math.nan
            return False
        if math.isnan(self.touchdown_since_s):
            self.touchdown_since_s = t_s
        return t_s - self.touchdown_since_s >= landing.touchdown_hold_s

    def _note_thrust_sent(self, dt: float, setpoint: Setpoint, est: StateEstimate) -> None:
        """The vertical collective the rotors deliver: what was sent (after any landing override),
        through the nominal rotor lag (the rotors take ``time_constant_s`` to follow)."""
        sent_z = float(setpoint.thrust_norm) * float(frames.body_z_axis_from_euler(est.chi[Chi.RPY])[2])
        tc = self.cfg.rotors.time_constant_s
        follow = 1.0 - math.exp(-dt / tc) if tc > 0.0 else 1.0
        self.thrust_z_norm += follow * (sent_z - self.thrust_z_norm)

    def _on_action(self, t_s: float, action: str) -> None:
        self.event(t_s, action, {})
        if action == "release_start":
            self.release = OpeningRoutine(self.cfg.gripper)
        elif action == "grasp_timeout_abort":
            self.note_outcome(OutcomeKind.GRASP_TIMEOUT, "aborted: no grasp within the timeout")
        elif action == "grasped":
            self.grasp.update(triggered=True, t_s=t_s, held=True)

    def _drive_release(self, t_s: float, spool: SpoolState | None) -> tuple[float | None, bool]:
        if self.release is None:
            return None, False
        duty = self.release.step(t_s, spool)
        if not self.release.done:
            return duty, False
        outcome = self.release.outcome
        self.event(t_s, "release_done", {"outcome": outcome.value if outcome is not None else None})
        self.grasp["released_t_s"] = t_s
        self.sequencer.release_done()
        self.release = None
        return None, True


class FlightCore:
    """The companion's decisions for one flight (``batch_size=None``) or for N at once."""

    def __init__(self, cfg: VehicleConfig, mission: Mission | None, controller: str = "adaptive", *,
                 batch_size: int | None = None):
        self.cfg, self.mission, self.batch_size = cfg, mission, batch_size
        self.controller = make_controller(controller, cfg, () if batch_size is None else (batch_size,))
        self.output_mode = OutputMode(cfg.control.output_mode)
        self.flights = [_Flight(cfg) for _ in range(1 if batch_size is None else batch_size)]

    # --- one flight's view (the session's) ----------------------------------------------------

    @property
    def flight(self) -> _Flight:
        """The one flight of a core built without ``batch_size``."""
        if self.batch_size is not None:
            raise InputRejected(f"batch_size = {self.batch_size}: a batch has no single flight to report on")
        return self.flights[0]

    @property
    def estimate(self) -> StateEstimate | None:
        return self.flight.estimate

    @property
    def estimator(self) -> StateEstimator:
        return self.flight.estimator

    @property
    def failsafe(self) -> FailsafeMachine:
        return self.flight.failsafe

    @property
    def step_name(self) -> str:
        flight = self.flight
        if flight.failsafe.state is not Failsafe.NOMINAL:
            return f"failsafe {flight.failsafe.state.value}"
        return flight.sequencer.step_name if flight.sequencer is not None else "preflight"

    # --- before the flight ------------------------------------------------------------------

    def observe(self, t_s: float, inputs):
        """Estimate and relay mocap only (on the ground, before the flight): the pose to forward."""
        return self._each(inputs, lambda f, i: f.observe(t_s, i))

    def mocap_due(self, t_s: float):
        """The accepted frame due for PX4 now, without a new estimate (while arming)."""
        return self._each(None if self.batch_size is None else [None] * self.batch_size,
                          lambda f, _: f.relay.due(t_s, f.estimator.accepted_pose))

    def state_problems(self, inputs: CoreInputs) -> list[str]:
        return self.flight.state_problems(inputs)

    def begin(self, reference: ReferenceSource | Sequence[ReferenceSource] | None = None) -> None:
        """Fly from where each flight's estimate stands: the mission (its sequencer, from the
        estimated start on the ground), or ``reference`` (one source per flight of a batch)."""
        sources = [None] * len(self.flights) if reference is None else \
            [reference] if self.batch_size is None else list(reference)
        for flight, source in zip(self.flights, sources, strict=True):
            flight.rest_z_m = float(flight.estimate.chi[Chi.Z])
            flight.sequencer = source if source is not None else \
                MissionSequencer(self.mission, flight.estimate.chi, vehicle=self.cfg)

    def take_over(self, t_s: float, mode: FlightMode | None) -> tuple[AutopilotRequest, ...]:
        """A vehicle this process did not launch, armed in the air: the autopilot lands it at once
        on its own estimate; the companion never arms, never enters offboard, never interrupts a
        landing the autopilot is already flying, and never holds first (a hold entered while the
        vehicle moves down dips, then climbs back to where it began)."""
        flight = self.flight
        flight.rest_z_m = 0.0 if math.isnan(flight.rest_z_m) else flight.rest_z_m
        flight.failsafe.land_now(t_s, safety.Fault(FaultKind.TAKEOVER, detail="takeover after restart"))
        flight.outcome, flight.outcome_kind = "takeover: landed", OutcomeKind.TAKEOVER
        flight.autopilot_landing = True
        flight.land_requested_t_s = t_s
        why = ("the autopilot is already landing: watch it down" if mode is FlightMode.LAND
               else "vehicle armed in the air: land")
        flight.event(t_s, "takeover", {"why": why, "autopilot_mode": mode.value if mode is not None else None})
        requests = takeover_requests(mode)
        if requests:
            flight.event(t_s, "autopilot_land", {"why": "takeover"})
        return requests

    def nothing_to_take_over(self, t_s: float) -> None:
        """A takeover whose vehicle touched down and disarmed before this flight looked."""
        self.flight.outcome, self.flight.outcome_kind = "takeover: already on the ground", OutcomeKind.TAKEOVER
        self.flight.event(t_s, "takeover", {"why": "the vehicle is disarmed: nothing to land"})

    def take_events(self) -> tuple[Event, ...]:
        """Events raised outside ``step`` (take-over), handed over once."""
        events = tuple(self.flight.events)
        self.flight.events.clear()
        return events

    # --- the step ---------------------------------------------------------------------------

    def step(self, t_s: float, inputs):
        """One tick: ``inputs`` is a :class:`CoreInputs` (one flight) or a sequence of
        ``batch_size`` of them; the result is a :class:`CoreOutputs` or a list of them."""
        lanes = self._lanes(inputs)
        sensed = []
        for flight, lane_inputs in zip(self.flights, lanes):
            flight.events = []
            if not flight.running:
                sensed.append((None, [], None))
                continue
            sensed.append(flight.sense(t_s, lane_inputs))
        flown = [flight.running and ref is not None and not flight.autopilot_landing
                 for flight, (ref, _, _) in zip(self.flights, sensed)]
        out_all = self._control(t_s, sensed, flown) if any(flown) else None
        results = []
        for k, (flight, lane_inputs, (ref, requests, forward)) in enumerate(zip(self.flights, lanes, sensed)):
            if ref is None:  # not running: this step's events only
                results.append(CoreOutputs(mocap_forward=forward, events=tuple(flight.events), running=False))
                continue
            out = setpoint = None
            if flown[k]:
                out = out_all if self.batch_size is None else lane_of(out_all, k, self.batch_size)
                hover = flight.hover_thrust_norm(lane_inputs)
                setpoint = to_actuator_setpoint(out, self.cfg.rotors, self.cfg.control, hover) \
                    if self.output_mode is OutputMode.TORQUE else to_attitude_setpoint(out, self.cfg.control, hover)
            setpoint, joint_command, duty, stop = flight.finish(t_s, lane_inputs, out, setpoint, requests)
            row = flight.row(t_s, lane_inputs, out, setpoint, joint_command)
            if out is not None:
                flight.touchdown(t_s, requests)
            results.append(CoreOutputs(
                setpoint=setpoint, joint_command=joint_command, spool_duty=duty, spool_stop=stop,
                mocap_forward=forward, requests=tuple(requests), events=tuple(flight.events), row=row,
                running=flight.running))
        return results[0] if self.batch_size is None else results

    def _control(self, t_s: float, sensed, flown) -> ControlOutput:
        """The law over every flight at once; a flight not flown this step (the autopilot lands
        it, or it ended) gets a zero-error placeholder whose output is dropped."""
        if self.batch_size is None:
            est, ref = self.flight.estimate, sensed[0][0]
            return self.controller.update(t_s, est.chi, est.dchi, ref.chi, ref.dchi, ref.ddchi)
        zero = np.zeros(N_DOF)
        rows = []
        for flight, (ref, _, _), fly in zip(self.flights, sensed, flown):
            if fly:
                rows.append((flight.estimate.chi, flight.estimate.dchi, ref.chi, ref.dchi, ref.ddchi))
            else:
                placeholder = ref.chi if ref is not None else zero
                rows.append((placeholder, zero, placeholder, zero, zero))
        chi, dchi, chi_d, dchi_d, ddchi_d = (np.stack(parts) for parts in zip(*rows))
        return self.controller.update(t_s, chi, dchi, chi_d, dchi_d, ddchi_d)

    def _lanes(self, inputs) -> Sequence[CoreInputs]:
        if self.batch_size is None:
            return (inputs,)
        if len(inputs) != self.batch_size:
            raise InputRejected(f"inputs: {len(inputs)} flights given, the core steps {self.batch_size}")
        return inputs

    def _each(self, inputs, fn):
        results = [fn(flight, lane) for flight, lane in zip(self.flights, self._lanes(inputs))]
        return results[0] if self.batch_size is None else results


__all__ = ["AutopilotRequest", "CoreInputs", "CoreOutputs", "FlightCore", "MocapRelay", "OutcomeKind", "ReferenceSource",
           "TickRow",
           "hold_here", "lane_of", "takeover_requests"]
