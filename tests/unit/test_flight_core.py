"""The flight core: one flight stepped alone and inside a batch gives the same outputs.

The inputs are recorded from a simulated take-off flown through the flight session (the sensors
as the ports deliver them); each other flight of the batch sees the same stream displaced by its
own offset, so a flight leaking into another would show.
"""

from __future__ import annotations

import asyncio
import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest

from companion.app.wiring import sim_backend
from companion.config import load_vehicle
from companion.core.flight_core import LAND_RETRY_S, AutopilotRequest, CoreInputs, FlightCore
from companion.errors import InputRejected
from companion.runtime.session import FlightSession
from companion.types import Chi, FlightMode
from missions import load_mission

HOVER = Path(__file__).parents[1] / "data" / "hover.toml"
CFG = load_vehicle()
BATCH = 64
RECORDED_TICKS = 160  # 0.8 s at 200 Hz: the take-off's start, the law's adaptation running


class _Recorded(Exception):
    """Ends the recording flight once enough ticks are in."""


def record_flight() -> list[tuple[str, float, CoreInputs | None]]:
    mission = load_mission(HOVER, vehicle=CFG)
    backend = sim_backend(CFG, mission, seed=4)
    session = FlightSession(CFG, mission, backend.ports)
    core, calls = session.core, []
    observe, begin, step = core.observe, core.begin, core.step

    def recording_observe(t_s, inputs):
        calls.append(("observe", t_s, inputs))
        return observe(t_s, inputs)

    def recording_begin():
        calls.append(("begin", math.nan, None))
        return begin()

    def recording_step(t_s, inputs):
        calls.append(("step", t_s, inputs))
        if sum(kind == "step" for kind, _, _ in calls) >= RECORDED_TICKS:
            raise _Recorded
        return step(t_s, inputs)

    core.observe, core.begin, core.step = recording_observe, recording_begin, recording_step
    with pytest.raises(_Recorded):
        asyncio.run(session.run())
    return calls


def displaced(inputs: CoreInputs | None, offset_m: np.ndarray) -> CoreInputs | None:
    if inputs is None or inputs.pose is None:
        return inputs
    return dataclasses.replace(inputs, pose=dataclasses.replace(inputs.pose, pos_enu_m=inputs.pose.pos_enu_m + offset_m))


def replay(core: FlightCore, calls, lanes) -> list:
    """Feed every recorded call to ``core``; ``lanes(inputs)`` gives what it takes. Returns the steps' outputs."""
    outputs = []
    for kind, t_s, inputs in calls:
        if kind == "observe":
            core.observe(t_s, lanes(inputs))
        elif kind == "begin":
            core.begin()
        else:
            outputs.append(core.step(t_s, lanes(inputs)))
    return outputs


def offsets(n: int) -> np.ndarray:
    rng = np.random.default_rng(11)
    return np.column_stack([rng.uniform(-0.2, 0.2, n), rng.uniform(-0.2, 0.2, n), np.zeros(n)])


@pytest.fixture(scope="module")
def calls():
    return record_flight()


POSE_DROPPED = 5  # loses its pose from the third tick: holds, then the autopilot lands it
DISARMED = 9  # its autopilot reports disarmed from tick 120: the flight ends
DROP_FROM_TICK, DISARM_FROM_TICK = 2, 120


def lane_inputs(k: int, shifts: np.ndarray, steps_from_call: int):
    """Flight ``k``'s view of the recorded stream, displaced, and for two flights cut short
    (``steps_from_call``: how many recorded calls come before the first step)."""
    calls_seen = iter(range(10 ** 9))

    def view(inputs):
        call = next(calls_seen)
        out = displaced(inputs, shifts[k])
        tick = call - steps_from_call
        if out is None or tick < 0:
            return out
        if k == POSE_DROPPED and tick >= DROP_FROM_TICK:
            out = dataclasses.replace(out, pose=None)
        if k == DISARMED and tick >= DISARM_FROM_TICK:
            out = dataclasses.replace(out, telemetry=dataclasses.replace(out.telemetry, armed=False))
        return out
    return view


def _numbers(out) -> dict[str, np.ndarray]:
    """Every figure a flight's output carries, for comparison."""
    numbers: dict[str, np.ndarray] = {}
    if out.setpoint is not None:
        numbers.update(q_wxyz=out.setpoint.q_wxyz, thrust_norm=np.array(out.setpoint.thrust_norm))
    if out.joint_command is not None:
        numbers["goal_alpha_rad"] = out.joint_command.goal_alpha_rad
    if out.mocap_forward is not None:
        numbers["mocap_forward"] = out.mocap_forward.pos_enu_m
    row = out.row
    if row is not None:
        numbers.update(chi=row.estimate.chi, dchi=row.estimate.dchi, chi_ref=row.chi_ref,
                       reference_dchi=row.reference.dchi)
        if row.control is not None:
            numbers["tau"] = row.control.tau
            numbers.update({f"diagnostics.{k}": np.asarray(v) for k, v in row.control.diagnostics.items()})
    return numbers


def test_a_flight_gives_the_same_outputs_alone_and_inside_a_batch_of_64(calls):
    first_step = next(i for i, (kind, _, _) in enumerate(c for c in calls if c[0] != "begin") if kind == "step")
    shifts = offsets(BATCH)
    batch = FlightCore(CFG, load_mission(HOVER, vehicle=CFG), batch_size=BATCH)
    views = [lane_inputs(k, shifts, first_step) for k in range(BATCH)]
    batched = replay(batch, calls, lambda inputs: [view(inputs) for view in views])
    assert len(batched) == RECORDED_TICKS
    for k in (0, POSE_DROPPED, DISARMED, BATCH - 1):
        alone = replay(FlightCore(CFG, load_mission(HOVER, vehicle=CFG)), calls, lane_inputs(k, shifts, first_step))
        for tick, (one, many) in enumerate(zip(alone, batched)):
            other = many[k]
            assert (one.requests, one.running, one.spool_duty, one.spool_stop) == \
                (other.requests, other.running, other.spool_duty, other.spool_stop)
            assert [(e.t_s, e.kind, e.detail) for e in one.events] == [(e.t_s, e.kind, e.detail) for e in other.events]
            mine, theirs = _numbers(one), _numbers(other)
            assert mine.keys() == theirs.keys(), (k, tick)
            for name, value in mine.items():
                np.testing.assert_allclose(theirs[name], value, rtol=0.0, atol=1e-12,
                                           err_msg=f"flight {k}, tick {tick}: {name}")
    last = batched[-1]
    # the flights differ (a batch that broadcast one flight to all would pass the above) ...
    final = [out.row.estimate.chi[Chi.XY] for k, out in enumerate(last) if k not in (POSE_DROPPED, DISARMED)]
    assert np.ptp(np.array(final)[:, 0]) > 0.2
    # ... the law flew: the vehicle is climbing, the reference rising ...
    assert last[0].row.reference.dchi[Chi.Z] > 0.0 and last[0].setpoint is not None
    # ... one flight's autopilot lands it (the law's output for it dropped), one has ended
    assert last[POSE_DROPPED].setpoint is None and last[POSE_DROPPED].running
    assert sum(AutopilotRequest.LAND in out[POSE_DROPPED].requests for out in batched) == 1
    assert not last[DISARMED].running and last[DISARMED].row is None
    assert [e.kind for out in batched for e in out[DISARMED].events if e.kind == "disarmed"] == ["disarmed"]


def test_the_batch_takes_exactly_one_input_per_flight(calls):
    core = FlightCore(CFG, load_mission(HOVER, vehicle=CFG), batch_size=4)
    with pytest.raises(InputRejected, match="3 flights given, the core steps 4"):
        core.observe(0.0, [CoreInputs()] * 3)


def test_a_pose_lost_in_flight_asks_the_autopilot_to_land_once(calls):
    """The decision is the core's: once the accepted pose is older than ``pose_lost_s`` it asks
    for LAND and stops flying the law (the autopilot lands on its own estimate)."""
    core = FlightCore(CFG, load_mission(HOVER, vehicle=CFG))
    outputs = replay(core, calls, lambda inputs: inputs)
    last_t = calls[-1][1]
    without_pose = dataclasses.replace(calls[-1][2], pose=None)
    period = 1.0 / CFG.loop.rate_hz
    asked = []
    for k in range(1, int(CFG.safety.pose_lost_s / period) + 10):
        out = core.step(last_t + k * period, without_pose)
        asked += [(k, r) for r in out.requests]
    assert [r for _, r in asked] == [AutopilotRequest.LAND]
    pose_age_s = last_t + asked[0][0] * period - calls[-1][2].pose.t_s  # from the newest frame's capture
    assert CFG.safety.pose_lost_s < pose_age_s <= CFG.safety.pose_lost_s + period  # at the first tick past the limit
    assert out.setpoint is None and out.running
    assert outputs[-1].setpoint is not None


def test_a_land_the_autopilot_has_not_taken_up_is_asked_again_until_it_lands(calls):
    """A LAND refused or lost on the link must not leave the vehicle to PX4's offboard-loss action."""
    core = FlightCore(CFG, load_mission(HOVER, vehicle=CFG))
    replay(core, calls, lambda inputs: inputs)
    t, inputs = calls[-1][1], dataclasses.replace(calls[-1][2], pose=None)
    period, asked = 1.0 / CFG.loop.rate_hz, []
    for k in range(1, int((CFG.safety.pose_lost_s + 2.5 * LAND_RETRY_S) / period)):
        asked += [t + k * period for r in core.step(t + k * period, inputs).requests if r is AutopilotRequest.LAND]
    assert len(asked) == 3 and np.allclose(np.diff(asked), LAND_RETRY_S, atol=period)
    landing = dataclasses.replace(inputs, telemetry=dataclasses.replace(inputs.telemetry, flight_mode=FlightMode.LAND))
    t_last = t + k * period
    again = [r for j in range(1, int(3 * LAND_RETRY_S / period)) for r in core.step(t_last + j * period, landing).requests]
    assert again == []  # the autopilot flies its landing: nothing interrupts it
