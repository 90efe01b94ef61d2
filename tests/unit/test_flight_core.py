"""The flight core: one flight stepped alone and inside a batch gives the same outputs.

The inputs are recorded from a simulated take-off flown through the flight session (the sensors
as the ports deliver them); each other flight of the batch sees the same stream displaced by its
own offset, so a flight leaking into another would show.
"""

from __future__ import annotations

import asyncio
import dataclasses
from pathlib import Path

import numpy as np
import pytest

from companion.app.wiring import sim_backend
from companion.config import load_vehicle
from companion.core.flight_core import AutopilotRequest, CoreInputs, FlightCore
from companion.errors import InputRejected
from companion.runtime.session import FlightSession
from companion.types import Chi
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

    def recording_begin(t_s):
        calls.append(("begin", t_s, None))
        return begin(t_s)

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
            core.begin(t_s)
        else:
            outputs.append(core.step(t_s, lanes(inputs)))
    return outputs


def offsets(n: int) -> np.ndarray:
    rng = np.random.default_rng(11)
    return np.column_stack([rng.uniform(-0.2, 0.2, n), rng.uniform(-0.2, 0.2, n), np.zeros(n)])


@pytest.fixture(scope="module")
def calls():
    return record_flight()


def _numbers(out) -> dict[str, np.ndarray]:
    """Every figure a flight's output carries, for comparison."""
    sp, jc, row = out.setpoint, out.joint_command, out.row
    return {"q_wxyz": sp.q_wxyz, "thrust_norm": np.array(sp.thrust_norm),
            "goal_alpha_rad": jc.goal_alpha_rad, "chi": row.estimate.chi, "dchi": row.estimate.dchi,
            "chi_ref": row.chi_ref, "reference_dchi": row.reference.dchi, "tau": row.control.tau,
            "k_hat": np.asarray(row.control.diagnostics.get("k_hat", np.zeros(1)))}


def test_a_flight_gives_the_same_outputs_alone_and_inside_a_batch_of_64(calls):
    shifts = offsets(BATCH)
    batch = FlightCore(CFG, load_mission(HOVER, vehicle=CFG), batch_size=BATCH)
    batched = replay(batch, calls, lambda inputs: [displaced(inputs, shifts[k]) for k in range(BATCH)])
    assert len(batched) == RECORDED_TICKS
    for k in (0, BATCH - 1):
        alone = replay(FlightCore(CFG, load_mission(HOVER, vehicle=CFG)), calls, lambda inputs: displaced(inputs, shifts[k]))
        for tick, (one, many) in enumerate(zip(alone, batched)):
            other = many[k]
            assert (one.requests, one.running, one.spool_duty, one.spool_stop) == \
                (other.requests, other.running, other.spool_duty, other.spool_stop)
            assert [(e.kind, e.t_s) for e in one.events] == [(e.kind, e.t_s) for e in other.events]
            for name, value in _numbers(one).items():
                np.testing.assert_allclose(_numbers(other)[name], value, rtol=0.0, atol=1e-12,
                                           err_msg=f"flight {k}, tick {tick}: {name}")
    # the flights differ (a batch that broadcast one flight to all would pass the above)
    final = [out.row.estimate.chi[Chi.XY] for out in batched[-1]]
    assert np.ptp(np.array(final)[:, 0]) > 0.2
    # and the law flew: the vehicle is climbing, the reference rising
    assert batched[-1][0].row.reference.dchi[Chi.Z] > 0.0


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
