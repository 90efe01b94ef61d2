"""The ``sim`` backend: in-process implementations of the ports over a :class:`SimWorld`.

They behave like the devices: the flight link must be armed and in offboard before the vehicle
moves under the companion's setpoints, refuses offboard before a setpoint, and reports its mode;
the pose source only yields frames the mocap sensor model produced (rate, latency, dropouts);
the arm's readings are quantised like the Dynamixel's; the spool reports like the Jrk. Input is
checked as the drivers check it: a bad goal or duty raises InputRejected, counts in
``stats.rejected`` and never reaches the plant; goals are clamped in software before they do.
The same contract suites (tests/contract) run against these and against the real drivers.

The clock is the world's: :class:`LockstepClock` advances the physics to each deadline, so the
loop runs as fast as the CPU allows; :class:`PacedClock` does the same at wall-clock pace.
"""

from __future__ import annotations

import asyncio
import math
import time

import numpy as np

from companion.errors import DeviceError, InputRejected, PreflightError, field_error
from companion.ports import LinkStats
from companion.types import (
    DeviceFault,
    FlightMode,
    JointCommand,
    JointMode,
    JointState,
    PoseSample,
    Setpoint,
    SpoolState,
    VehicleTelemetry,
)
from companion.validation import submitted_joint_goal

from .world import CommandResult, SimWorld


class LockstepClock:
    """Virtual time: ``sleep_until`` steps the world to the deadline and yields once."""

    def __init__(self, world: SimWorld):
        self.world = world

    def now_s(self) -> float:
        return self.world.t_s

    async def sleep_until(self, deadline_s: float) -> None:
        self.world.step_to(deadline_s)
        await asyncio.sleep(0)


class BatchLockstep:
    """Virtual time for the trials of a world of a batch flown side by side, each by its own
    session on one event loop. A trial's clock (:meth:`clock`) waits in ``sleep_until`` until
    every trial still flying waits too; the world then steps to the nearest deadline and wakes
    the trials whose deadline it reached, in trial order: each trial's clock keeps the times a
    :class:`LockstepClock` of its own world would."""

    def __init__(self, world: SimWorld):
        self.world = world
        self._waiting: dict[int, tuple[float, asyncio.Future]] = {}
        self._flying = set(range(world.batch_shape[0]))
        self.failure: Exception | None = None  # why the world could not step: every trial's sleep raises it

    def clock(self, trial: int) -> "TrialClock":
        return TrialClock(self, trial)

    async def sleep_until(self, trial: int, deadline_s: float) -> None:
        if self.failure is not None:
            raise self.failure
        future = asyncio.get_running_loop().create_future()
        self._waiting[trial] = (deadline_s, future)
        self._advance()
        await future

    def finished(self, trial: int) -> None:
        """Trial ``trial`` flies no more: the others no longer wait for it."""
        self._flying.discard(trial)
        self._waiting.pop(trial, None)
        self._advance()

    def _advance(self) -> None:
        waiting = self._waiting
        if self.failure is not None or not waiting or len(waiting) < len(self._flying):
            return
        world = self.world
        try:
            world.step_to(min(deadline for deadline, _ in waiting.values()))
        except Exception as exc:  # the world is every trial's: none of them can go on in it
            self.failure = exc
            for _, future in waiting.values():
                if not future.done():
                    future.set_exception(exc)
            waiting.clear()
            return
        reached = world.t_s + 0.5 * world.physics_dt_s  # as far as step_to goes for a deadline
        for trial in sorted(waiting):
            deadline, future = waiting[trial]
            if deadline <= reached:
                del waiting[trial]
                if not future.done():  # (a trial's task cancelled while it waited)
                    future.set_result(None)


class TrialClock:
    """One trial's clock of a :class:`BatchLockstep`."""

    def __init__(self, lockstep: BatchLockstep, trial: int):
        self._lockstep, self.trial = lockstep, trial

    def now_s(self) -> float:
        return self._lockstep.world.t_s

    async def sleep_until(self, deadline_s: float) -> None:
        await self._lockstep.sleep_until(self.trial, deadline_s)


class PacedClock(LockstepClock):
    """Lockstep physics held to wall-clock pace (``--realtime``)."""

    def __init__(self, world: SimWorld):
        super().__init__(world)
        self._wall0 = time.monotonic() - world.t_s

    async def sleep_until(self, deadline_s: float) -> None:
        self.world.step_to(deadline_s)
        delay = self._wall0 + deadline_s - time.monotonic()
        await asyncio.sleep(max(delay, 0.0))


class SimPoseSource:
    def __init__(self, world: SimWorld):
        self._world = world
        self._stats = LinkStats()
        self._last_frame = -1
        self._running = False

    async def start(self) -> None:
        self._running = True

    async def close(self) -> None:
        self._running = False

    def latest(self) -> PoseSample | None:
        if not self._running:
            return None
        pose = self._world.mocap()
        if pose is not None and pose.frame_number != self._last_frame:
            gap = pose.frame_number - self._last_frame - 1
            if self._last_frame >= 0 and gap > 0:
                self._stats.dropped += gap
            self._last_frame = pose.frame_number
            self._stats.received += 1
        return pose

    @property
    def stats(self) -> LinkStats:
        return self._stats


def _check(result: CommandResult, what: str) -> None:
    if result is not CommandResult.ACCEPTED:
        raise DeviceError(f"{what}: autopilot answered {result.name}")


class SimFlightLink:
    """``autopilot_present=False`` is a link on which nothing answers: ``start`` lets
    ``timeout_s`` of world time pass and raises, as the real link does on a silent port."""

    def __init__(self, world: SimWorld, autopilot_present: bool = True):
        self._world = world
        self._autopilot_present = autopilot_present
        self._stats = LinkStats()
        self._connected = False
        self._sent_any = False

    async def start(self, timeout_s: float) -> None:
        if not (math.isfinite(timeout_s) and timeout_s > 0.0):
            raise field_error("timeout_s", timeout_s, "must be a positive number of seconds")
        if not self._autopilot_present:
            self._world.step_to(self._world.t_s + timeout_s)
            await asyncio.sleep(0)
            raise DeviceError(f"no autopilot answered within {timeout_s:g} s")
        self._connected = True

    async def close(self) -> None:
        self._connected = False

    async def preflight_problems(self) -> list[str]:
        from companion.preflight import parameter_problems

        return parameter_problems(self._world.commander.params, self._world.cfg)

    async def arm(self) -> None:
        problems = await self.preflight_problems()
        if problems:
            raise PreflightError(problems)
        _check(self._world.commander.arm(), "arm")

    async def disarm(self) -> None:
        _check(self._world.commander.disarm(), "disarm")

    async def kill(self) -> None:
        _check(self._world.commander.kill(), "kill")

    async def start_offboard(self) -> None:
        if not self._sent_any:
            raise DeviceError("start offboard: no setpoint sent yet (the autopilot needs a stream first)")
        _check(self._world.commander.set_mode(FlightMode.OFFBOARD), "start offboard")

    async def hold(self) -> None:
        _check(self._world.commander.set_mode(FlightMode.HOLD), "hold")

    async def land(self) -> None:
        _check(self._world.commander.land(), "land")

    async def send_setpoint(self, setpoint: Setpoint) -> None:
        self._world.commander.offboard_setpoint(setpoint)
        self._sent_any = True
        self._stats.received += 1

    async def send_mocap(self, pose: PoseSample) -> None:
        self._world.commander.external_pose(pose)

    def telemetry(self) -> VehicleTelemetry | None:
        return self._world.telemetry() if self._connected else None

    @property
    def stats(self) -> LinkStats:
        return self._stats


class SimArm:
    """The two joints in the configured ``joints.mode``; goals are clamped to ``current_limit_a``
    (current mode) or to the joint limits (position mode) before they reach the plant, whose end
    stops then keep a current-driven joint inside its range."""

    def __init__(self, world: SimWorld):
        self._world = world
        joints = world.cfg.joints
        self.mode = JointMode.CURRENT if joints.mode == "current" else JointMode.POSITION
        self._current_limit_a = joints.current_limit_a
        limits = np.array([joints.alpha1_limits_rad, joints.alpha2_limits_rad])
        self._lo_rad, self._hi_rad = limits[:, 0], limits[:, 1]
        self._stats = LinkStats()
        self._running = False

    async def start(self) -> None:
        self._running = True

    async def close(self) -> None:
        if self._running:
            # like the driver: hold the present position rather than go limp in the air
            self._world.set_joint_goal(JointMode.POSITION, self._world.servo_angle_rad)
        self._running = False

    def submit(self, command: JointCommand) -> None:
        goal = submitted_joint_goal(command, self.mode, running=self._running, stats=self._stats)
        if goal is None:
            return
        current = self.mode is JointMode.CURRENT
        if current:
            goal = np.clip(goal, -self._current_limit_a, self._current_limit_a)
        else:
            goal = np.clip(goal, self._lo_rad, self._hi_rad)
        self._world.set_joint_goal(self.mode, goal)
        self._stats.received += 1

    def latest(self) -> JointState | None:
        return self._world.joint_state() if self._running else None

    @property
    def fault(self) -> DeviceFault | None:
        return None  # an in-process arm has no port to lose

    @property
    def stats(self) -> LinkStats:
        return self._stats


class SimSpool:
    def __init__(self, world: SimWorld):
        self._world = world
        self._stats = LinkStats()
        self._running = False

    async def start(self) -> None:
        self._running = True

    async def close(self) -> None:
        self._world.set_spool_duty(0.0)
        self._running = False

    def set_duty(self, duty: float) -> None:
        if isinstance(duty, bool) or not isinstance(duty, (int, float, np.floating, np.integer)) \
                or not math.isfinite(duty) or not -1.0 <= duty <= 1.0:
            self._stats.rejected += 1
            raise InputRejected(f"spool duty = {duty!r}: must be a finite number within [-1, 1]")
        if not self._running:
            self._stats.rejected += 1
            return
        self._world.set_spool_duty(duty)
        self._stats.received += 1

    def stop_motor(self) -> None:
        self._world.set_spool_duty(0.0)

    def latest(self) -> SpoolState | None:
        return self._world.spool_state() if self._running else None

    @property
    def fault(self) -> DeviceFault | None:
        return None  # an in-process spool has no port to lose

    @property
    def stats(self) -> LinkStats:
        return self._stats
