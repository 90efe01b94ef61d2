"""The mission sequencer: steps in, reference χ_d, χ̇_d, χ̈_d and actions out (pure).

``MissionSequencer(mission, start_chi)`` is built before arming, from the measured state on the
floor; it plans the whole mission once from there (:func:`validate_timeline`) and refuses, with a
MissionError, anything outside the mission's limits, the vehicle's geofence or joint limits, or a
start too far from the mission's ``[vehicle]`` pose. Then ``update(t_s, chi_now, band_closed)`` is
called once per tick. Each step's segment is planned when the step starts, from the reference at
that instant, so a wait that lasts longer shifts every later step (no absolute timeline).

Reference: x, y, z from the position trajectory, yaw from the mission heading (turned to during
take-off), α1, α2 from the arm trajectory; roll and pitch references are 0 (the controller derives
φd, θd itself).

Actions (strings the app acts on; it should also log each as an event):

* ``takeoff_done`` — the take-off step ended: the tracked window opens.
* ``grasped`` — ``band_closed`` went from False to True.
* ``grasp_timeout`` / ``grasp_timeout_abort`` — a wait_grasp timed out; with ``on_timeout =
  "abort"`` the mission skips to its land step.
* ``grasp_unconfirmed`` — a wait_grasp timed out with no band switch (``band_closed`` None): the
  mission continues, since a missing sensor is not a missed grasp.
* ``release_start`` — start the gripper's opening routine; report its end with
  :meth:`MissionSequencer.release_done`. ``release_timeout`` if it does not end in time.
* ``land_started`` — the land step began: the tracked window closes.
* ``touchdown_expected`` — the reference has reached the floor (the start height).
* ``mission_complete`` — after that, the measured height is within
  ``limits.touchdown_tolerance_m`` of the floor.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from companion.config import VehicleConfig
from companion.errors import InputRejected, MissionError
from companion.frames import wrap_angle
from companion.types import N_DOF, Chi, Reference

from . import trajectory as tj
from .schema import (
    ArmStep,
    GotoStep,
    HoldStep,
    LandStep,
    Mission,
    ReleaseStep,
    Step,
    TakeoffStep,
    WaitGraspStep,
)

ACTIONS = ("takeoff_done", "grasped", "grasp_timeout", "grasp_timeout_abort", "grasp_unconfirmed",
           "release_start", "release_timeout", "land_started", "touchdown_expected", "mission_complete")
MIN_CLIMB_M = 0.05  # ASM: a take-off must rise at least this far above the start height
_SAMPLES_PER_PIECE = 257  # limit checks sample each piece; peaks are found to within 0.01 % (DER)
_LIMIT_RTOL = 1e-9


@dataclass(frozen=True)
class _State:
    """The reference at a join between steps (accelerations are zero there by construction)."""

    pos: np.ndarray
    vel: np.ndarray
    yaw: float
    arm: np.ndarray


@dataclass(frozen=True)
class _Plan:
    start_s: float
    pos: tj.Piecewise
    yaw: tj.Piecewise
    arm: tj.Piecewise
    end_s: float | None  # None: the step ends on a condition (grasp, release done)
    moving_at_end: bool = False  # a go-to flown through

    def state_at(self, t_s: float) -> _State:
        pos, vel, _ = self.pos.evaluate(t_s)
        return _State(pos=pos, vel=vel if self.moving_at_end else np.zeros(3),
                      yaw=float(self.yaw.evaluate(t_s)[0][0]), arm=self.arm.evaluate(t_s)[0])


@dataclass(frozen=True)
class TimelineEntry:
    index: int
    name: str
    kind: str
    start_s: float
    end_s: float  # condition steps (waits) take no time in the nominal timeline


# --- planning one step ---------------------------------------------------------------------------

def _timing_field(step: Step) -> tuple[str, object]:
    """The field a timing problem is blamed on: the step's duration, else its speed."""
    for name in ("duration_s", "speed_m_s"):
        value = getattr(step, name, None)
        if value is not None:
            return name, value
    return "kind", step.kind


def _plan_step(step: Step, t0_s: float, state: _State, mission: Mission, floor_z_m: float) -> _Plan:
    """The segment of ``step`` starting at ``t0_s`` from the reference ``state``."""
    lim = mission.limits
    speed = getattr(step, "speed_m_s", None)
    if speed is not None and speed > lim.max_speed_m_s:
        raise MissionError(f"{step.path}.speed_m_s = {speed!r}: must not exceed the limit limits.max_speed_m_s = {lim.max_speed_m_s:g}")
    hold_pos, hold_yaw, hold_arm = tj.hold(t0_s, state.pos), tj.hold(t0_s, state.yaw), tj.hold(t0_s, state.arm)
    try:
        if isinstance(step, TakeoffStep):
            if step.height_m < state.pos[2] + MIN_CLIMB_M:
                raise MissionError(f"{step.path}.height_m = {step.height_m!r}: must be at least {MIN_CLIMB_M:g} m above the start height {state.pos[2]:.3f} m")
            target = np.array([state.pos[0], state.pos[1], step.height_m])
            if step.duration_s is not None:
                pos = tj.min_jerk(t0_s, state.pos, target, step.duration_s)
            else:
                pos = tj.cruise(t0_s, state.pos, state.vel, target, step.speed_m_s, lim.max_accel_m_s2, stop=True)
            # Turn the short way and end exactly on the heading: the start is unwrapped toward it.
            yaw_start = mission.yaw_rad - float(wrap_angle(mission.yaw_rad - state.yaw))
            return _Plan(t0_s, pos, tj.min_jerk(t0_s, yaw_start, mission.yaw_rad, pos.duration_s),
                         tj.min_jerk(t0_s, state.arm, mission.vehicle.alpha_rad, pos.duration_s), pos.end_s)
        if isinstance(step, GotoStep):
            if step.duration_s is not None:
                pos = tj.min_jerk(t0_s, state.pos, step.position_enu_m, step.duration_s)
            else:
                pos = tj.cruise(t0_s, state.pos, state.vel, step.position_enu_m, step.speed_m_s,
                                lim.max_accel_m_s2, stop=not step.through)
            return _Plan(t0_s, pos, hold_yaw, hold_arm, pos.end_s, moving_at_end=step.through)
        if isinstance(step, ArmStep):
            arm = tj.min_jerk(t0_s, state.arm, step.alpha_rad, step.duration_s)
            return _Plan(t0_s, hold_pos, hold_yaw, arm, arm.end_s)
        if isinstance(step, HoldStep):
            return _Plan(t0_s, hold_pos, hold_yaw, hold_arm, t0_s + step.duration_s)
        if isinstance(step, (WaitGraspStep, ReleaseStep)):
            return _Plan(t0_s, hold_pos, hold_yaw, hold_arm, None)
        if isinstance(step, LandStep):
            if state.pos[2] <= floor_z_m:
                raise MissionError(f"{step.path}: the reference is already at the floor ({state.pos[2]:.3f} m)")
            target = np.array([state.pos[0], state.pos[1], floor_z_m])
            pos = tj.cruise(t0_s, state.pos, state.vel, target, step.speed_m_s, lim.max_accel_m_s2, stop=True)
            return _Plan(t0_s, pos, hold_yaw, hold_arm, pos.end_s)
    except MissionError as exc:
        message = str(exc)
        if message.startswith(step.path):
            raise
        name, value = _timing_field(step)
        raise MissionError(f"{step.path}.{name} = {value!r}: {message} (limit limits.max_accel_m_s2 = {lim.max_accel_m_s2:g})") from None
    raise TypeError(f"unknown step type {type(step).__name__}")


def _over(peak: float, limit: float) -> bool:
    return peak > limit * (1.0 + _LIMIT_RTOL)


def _check_plan(step: Step, plan: _Plan, mission: Mission, floor_z_m: float, vehicle: VehicleConfig | None = None) -> None:
    """Refuse a planned step that breaks the mission's limits, the floor, or the vehicle's envelope."""
    lim = mission.limits
    field, value = _timing_field(step)
    where = f"{step.path}.{field} = {value!r}"
    _, pos, vel, acc = plan.pos.sample(_SAMPLES_PER_PIECE)
    speed, accel = float(np.max(np.linalg.norm(vel, axis=-1))), float(np.max(np.linalg.norm(acc, axis=-1)))
    if _over(speed, lim.max_speed_m_s):
        raise MissionError(f"{where}: implies a peak speed of {speed:.3g} m/s (limit limits.max_speed_m_s = {lim.max_speed_m_s:g})")
    if _over(accel, lim.max_accel_m_s2):
        raise MissionError(f"{where}: implies a peak acceleration of {accel:.3g} m/s² (limit limits.max_accel_m_s2 = {lim.max_accel_m_s2:g})")
    _, _, yaw_rate, yaw_acc = plan.yaw.sample(_SAMPLES_PER_PIECE)
    for peak, limit, what, key in ((np.max(np.abs(yaw_rate)), lim.max_yaw_rate_rad_s, "yaw rate", "max_yaw_rate_deg_s"),
                                   (np.max(np.abs(yaw_acc)), lim.max_yaw_accel_rad_s2, "yaw acceleration", "max_yaw_accel_deg_s2")):
        if _over(float(peak), limit):
            raise MissionError(f"{where}: implies a peak {what} of {math.degrees(peak):.3g} deg/s{'²' if 'accel' in key else ''} "
                               f"(limit limits.{key} = {math.degrees(limit):g})")
    _, arm, arm_rate, arm_acc = plan.arm.sample(_SAMPLES_PER_PIECE)
    joint_speed_limit = lim.max_joint_speed_rad_s
    if vehicle is not None:
        joint_speed_limit = min(joint_speed_limit, vehicle.joints.max_speed_rad_s)
    for peak, limit, what, key in ((np.max(np.abs(arm_rate)), joint_speed_limit, "joint speed", "max_joint_speed_deg_s"),
                                   (np.max(np.abs(arm_acc)), lim.max_joint_accel_rad_s2, "joint acceleration", "max_joint_accel_deg_s2")):
        if _over(float(peak), limit):
            raise MissionError(f"{where}: implies a peak {what} of {math.degrees(peak):.3g} deg/s{'²' if 'accel' in key else ''} "
                               f"(limit limits.{key} = {math.degrees(limit):g})")
    lowest = float(np.min(pos[:, 2]))
    if lowest < floor_z_m - 1e-9:
        raise MissionError(f"{step.path}: goes down to z = {lowest:.3f} m, below the floor (the start height {floor_z_m:.3f} m)")
    if vehicle is not None:
        _check_vehicle_envelope(step, pos, arm, vehicle)


def _check_vehicle_envelope(step: Step, pos: np.ndarray, arm: np.ndarray, vehicle: VehicleConfig) -> None:
    fence_lo, fence_hi = np.array(vehicle.safety.geofence_min_m), np.array(vehicle.safety.geofence_max_m)
    excess = np.maximum(fence_lo - pos, pos - fence_hi)
    if np.any(excess > 0.0):
        row, axis = np.unravel_index(np.argmax(excess), excess.shape)
        below = pos[row, axis] < fence_lo[axis]
        bound, limit = ("geofence_min_m", fence_lo[axis]) if below else ("geofence_max_m", fence_hi[axis])
        raise MissionError(f"{step.path}: reaches {'xyz'[axis]} = {pos[row, axis]:.3f} m (limit safety.{bound}[{axis}] = {limit:g})")
    for joint, limits in enumerate((vehicle.joints.alpha1_limits_rad, vehicle.joints.alpha2_limits_rad)):
        lo, hi = limits
        worst = arm[:, joint]
        if np.any(worst < lo - 1e-12) or np.any(worst > hi + 1e-12):
            value = float(worst.min() if np.any(worst < lo) else worst.max())
            raise MissionError(f"{step.path}: moves alpha{joint + 1} to {math.degrees(value):.2f} deg "
                               f"(limit joints.alpha{joint + 1}_limits_rad = [{lo:g}, {hi:g}] rad)")


# --- the whole mission ---------------------------------------------------------------------------

def nominal_start_chi(mission: Mission, floor_z_m: float = 0.0) -> np.ndarray:
    """χ on the floor at the mission's ``[vehicle]`` pose. z = 0 is the conservative floor for checks:
    every take-off and landing is at least as long from there as from a real start height."""
    x, y = mission.vehicle.position_xy_m
    return np.array([x, y, floor_z_m, 0.0, 0.0, mission.yaw_rad, *mission.vehicle.alpha_rad])


def _initial_state(start_chi: np.ndarray) -> _State:
    return _State(pos=start_chi[Chi.POS].copy(), vel=np.zeros(3), yaw=float(start_chi[Chi.YAW]),
                  arm=start_chi[Chi.ALPHA].copy())


def validate_timeline(mission: Mission, start_chi=None, vehicle: VehicleConfig | None = None) -> tuple[TimelineEntry, ...]:
    """Plan every step as the sequencer will (waits ending at once) and check each against the
    limits; also the landing a wait_grasp with ``on_timeout = "abort"`` would start. Returns the
    nominal timeline."""
    start = nominal_start_chi(mission) if start_chi is None else _checked_start(start_chi)
    floor_z = float(start[Chi.Z])
    state, t_s, entries = _initial_state(start), 0.0, []
    land = mission.steps[mission.land_index]
    for step in mission.steps:
        plan = _plan_step(step, t_s, state, mission, floor_z)
        _check_plan(step, plan, mission, floor_z, vehicle)
        end_s = plan.end_s if plan.end_s is not None else t_s
        entries.append(TimelineEntry(step.index, step.name, step.kind, t_s, end_s))
        state, t_s = plan.state_at(end_s), end_s
        if isinstance(step, WaitGraspStep) and step.on_timeout == "abort":
            abort = _plan_step(land, t_s, state, mission, floor_z)
            _check_plan(land, abort, mission, floor_z, vehicle)
    return tuple(entries)


def _checked_start(start_chi) -> np.ndarray:
    start = np.asarray(start_chi, dtype=float)
    if start.shape != (N_DOF,) or not np.all(np.isfinite(start)):
        raise MissionError(f"start_chi = {np.asarray(start_chi).tolist()!r}: must be {N_DOF} finite numbers")
    return start


def check_start(mission: Mission, start_chi) -> np.ndarray:
    """The measured start must be where the mission expects the vehicle, within the tolerances."""
    start = _checked_start(start_chi)
    lim = mission.limits
    expected = np.array(mission.vehicle.position_xy_m)
    distance = float(np.linalg.norm(start[Chi.XY] - expected))
    if distance > lim.start_position_tolerance_m:
        raise MissionError(f"vehicle.start_position_m = {list(mission.vehicle.position_xy_m)}: the vehicle stands at "
                           f"{np.round(start[Chi.XY], 3).tolist()}, {distance:.3f} m away "
                           f"(limit limits.start_position_tolerance_m = {lim.start_position_tolerance_m:g})")
    for i, (measured, wanted) in enumerate(zip(start[Chi.ALPHA], mission.vehicle.alpha_rad)):
        if abs(measured - wanted) > lim.start_alpha_tolerance_rad:
            raise MissionError(f"vehicle.start_alpha_deg[{i}] = {math.degrees(wanted):g}: the arm stands at {math.degrees(measured):.2f} deg "
                               f"(limit limits.start_alpha_tolerance_deg = {math.degrees(lim.start_alpha_tolerance_rad):g})")
    return start


class MissionSequencer:
    """Steps a mission on the loop's clock; see the module docstring for the actions."""

    def __init__(self, mission: Mission, start_chi, *, vehicle: VehicleConfig | None = None):
        self.mission = mission
        start = check_start(mission, start_chi)
        self.timeline = validate_timeline(mission, start, vehicle)
        self._floor_z = float(start[Chi.Z])
        self._initial = _initial_state(start)
        self._index = 0
        self._plan: _Plan | None = None
        self._last_reference: Reference | None = None
        self._t_last_s = -math.inf
        self._last_band: bool | None = None
        self._holding = False
        self._grasp_s = -math.inf
        self._release_reported = False
        self._touchdown_expected = False
        self._finished = False
        self._takeoff_end_s: float | None = None
        self._land_start_s: float | None = None

    # -- what the app reads
    @property
    def step_index(self) -> int:
        return self._index

    @property
    def step_name(self) -> str:
        return self.mission.steps[self._index].name

    @property
    def holding(self) -> bool:
        """A grasp was detected and not yet released."""
        return self._holding

    @property
    def finished(self) -> bool:
        return self._finished

    @property
    def landing(self) -> bool:
        """The land step is flying (after an abort too)."""
        return self._land_start_s is not None and not self._finished

    def current_reference(self) -> Reference:
        """The reference of the last update (before the first: the start pose, at rest)."""
        if self._last_reference is None:
            zero = np.zeros(N_DOF)
            chi = np.concatenate([self._initial.pos, [0.0, 0.0, self._initial.yaw], self._initial.arm])
            return Reference(t_s=0.0, chi=chi, dchi=zero, ddchi=zero, step=self.step_name)
        return self._last_reference

    @property
    def tracked_window_s(self) -> tuple[float | None, float | None]:
        """(end of take-off, start of landing); None until it happens. RMS errors are taken over it."""
        return self._takeoff_end_s, self._land_start_s

    def is_tracked(self, t_s: float) -> bool:
        start, end = self._takeoff_end_s, self._land_start_s
        return start is not None and t_s >= start and (end is None or t_s < end)

    def release_done(self) -> None:
        """The gripper's opening routine has finished (only meaningful during a release step)."""
        if isinstance(self.mission.steps[self._index], ReleaseStep) and not self._finished:
            self._release_reported = True

    # -- the tick
    def update(self, t_s: float, chi_now, band_closed: bool | None) -> tuple[Reference, list[str]]:
        if not math.isfinite(t_s):
            raise InputRejected(f"t_s = {t_s!r}: must be finite")
        if t_s < self._t_last_s:
            raise InputRejected(f"t_s = {t_s!r}: earlier than the previous update at {self._t_last_s!r}")
        chi = np.asarray(chi_now, dtype=float)
        if chi.shape != (N_DOF,) or not np.all(np.isfinite(chi)):
            raise InputRejected(f"chi_now = {chi.tolist()!r}: must be {N_DOF} finite numbers")
        self._t_last_s = t_s
        actions: list[str] = []
        if self._plan is None:
            self._start_step(0, t_s, self._initial, actions)
        if band_closed is True and self._last_band is False:
            self._holding, self._grasp_s = True, t_s
            actions.append("grasped")
        self._last_band = band_closed
        self._advance(t_s, float(chi[Chi.Z]), band_closed, actions)
        self._last_reference = self._reference(t_s)
        return self._last_reference, actions

    def _advance(self, t_s: float, z_now_m: float, band_closed: bool | None, actions: list[str]) -> None:
        while not self._finished:
            step, plan = self.mission.steps[self._index], self._plan
            if isinstance(step, WaitGraspStep):
                deadline = plan.start_s + step.timeout_s
                if self._holding:
                    self._next(max(plan.start_s, self._grasp_s), actions)
                elif t_s >= deadline:
                    if band_closed is None:
                        actions.append("grasp_unconfirmed")
                        self._next(deadline, actions)
                    elif step.on_timeout == "abort":
                        actions.append("grasp_timeout_abort")
                        self._start_step(self.mission.land_index, deadline, plan.state_at(deadline), actions)
                    else:
                        actions.append("grasp_timeout")
                        self._next(deadline, actions)
                else:
                    return
            elif isinstance(step, ReleaseStep):
                deadline = plan.start_s + step.timeout_s
                if self._release_reported:
                    self._holding = False
                    self._next(t_s, actions)
                elif t_s >= deadline:
                    actions.append("release_timeout")
                    self._next(deadline, actions)
                else:
                    return
            elif isinstance(step, LandStep):
                if t_s >= plan.end_s:
                    if not self._touchdown_expected:
                        self._touchdown_expected = True
                        actions.append("touchdown_expected")
                    if abs(z_now_m - self._floor_z) <= self.mission.limits.touchdown_tolerance_m:
                        self._finished = True
                        actions.append("mission_complete")
                return
            elif t_s >= plan.end_s:
                self._next(plan.end_s, actions)
            else:
                return

    def _next(self, t_join_s: float, actions: list[str]) -> None:
        if isinstance(self.mission.steps[self._index], TakeoffStep):
            self._takeoff_end_s = t_join_s
            actions.append("takeoff_done")
        self._start_step(self._index + 1, t_join_s, self._plan.state_at(t_join_s), actions)

    def _start_step(self, index: int, t0_s: float, state: _State, actions: list[str]) -> None:
        step = self.mission.steps[index]
        self._index = index
        self._plan = _plan_step(step, t0_s, state, self.mission, self._floor_z)
        self._release_reported = False
        if isinstance(step, ReleaseStep):
            actions.append("release_start")
        if isinstance(step, LandStep):
            self._land_start_s = t0_s
            actions.append("land_started")

    def _reference(self, t_s: float) -> Reference:
        plan = self._plan
        pos, vel, acc = plan.pos.evaluate(t_s)
        yaw, yaw_rate, yaw_acc = plan.yaw.evaluate(t_s)
        arm, arm_rate, arm_acc = plan.arm.evaluate(t_s)
        zero2 = np.zeros(2)
        return Reference(t_s=t_s,
                         chi=np.concatenate([pos, zero2, yaw, arm]),
                         dchi=np.concatenate([vel, zero2, yaw_rate, arm_rate]),
                         ddchi=np.concatenate([acc, zero2, yaw_acc, arm_acc]),
                         step=self.mission.steps[self._index].name)
