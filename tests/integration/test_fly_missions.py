"""Whole missions through the full runtime (asyncio app, fixed-rate loop, estimator, safety) on
the simulator, as `aerograsp run` flies them. Bounds are the issue's; measured values in comments
are from the shipped defaults, seed 0."""

import asyncio
import json
from pathlib import Path

import numpy as np
import pytest

from companion.runtime.session import FlightSession
from companion.app.cli import main
from companion.config import load_vehicle
from companion.runtime.flightlog import read_log
from companion.app.runner import fly
from companion.core.safety import Failsafe
from companion.app.wiring import sim_backend
from missions import load_mission

CFG = load_vehicle()
HOVER = Path(__file__).parent.parent / "data" / "hover.toml"
SUMMARY_KEYS = {"mission", "backend", "controller", "output_mode", "seed", "sim_time_s", "wall_time_s", "outcome",
                "rms", "grasp", "loop", "log"}
RMS_KEYS = {"x_m", "y_m", "z_m", "roll_deg", "pitch_deg", "yaw_deg", "alpha1_deg", "alpha2_deg"}


@pytest.fixture(scope="module")
def pick_and_place(tmp_path_factory):
    out = tmp_path_factory.mktemp("pick")
    return fly(CFG, load_mission("pick-and-place", vehicle=CFG), backend="sim", controller="adaptive", seed=0, out_dir=out)


def test_pick_and_place_grasps_carries_and_releases_over_the_drop_point(pick_and_place):
    s = pick_and_place
    assert s["outcome"] == "completed"
    g = s["grasp"]
    assert g["triggered"] and g["held"]
    assert 10.5 < g["t_s"] < 13.0  # the paper picks up at t ≈ 12 s
    assert abs(g["offset_mm"]) <= 40.0  # within the band's 80 mm tolerance
    assert 30.0 < g["released_t_s"] < 36.0  # the paper drops at t ≈ 31 s
    landed = np.array(g["object_landed_enu_m"])
    assert 0.3 < landed[0] < 0.8 and abs(landed[1]) < 0.1  # under the gripper over the tray at x = 0.8 m
    assert s["rms"]["x_m"] < 0.08 and s["rms"]["y_m"] < 0.08  # the gripper's functional range (paper)
    assert s["loop"]["overruns"] == 0 and s["loop"]["rate_hz"] == 200.0


def test_pick_and_place_run_directory_holds_log_summary_and_figures(pick_and_place):
    log = Path(pick_and_place["log"])
    run_dir = log.parent
    assert SUMMARY_KEYS <= set(pick_and_place) and set(pick_and_place["rms"]) == RMS_KEYS
    assert json.loads((run_dir / "summary.json").read_text())["outcome"] == "completed"
    for group in ("position", "attitude", "arm"):
        assert (run_dir / f"errors_{group}.png").stat().st_size > 10_000
    record = read_log(log)
    kinds = [e.kind for e in record.events]
    for kind in ("armed", "offboard", "takeoff_done", "grasped", "release_start", "release_done", "land_started", "disarmed"):
        assert kind in kinds, kind
    # the estimate follows the simulated truth: the estimator's bounds
    est, truth = record["estimate"]["chi"], record["truth"]["chi"]
    assert np.abs(est[:, 0:3] - truth[:, 0:3]).max() < 0.02
    assert np.degrees(np.abs(est[:, 3:6] - truth[:, 3:6]).max()) < 1.5
    # the servos' encoders read their output shafts; the links sit off them by the truth's horn
    # flex under load (≤ 0.02 rad/N·m) and half its backlash (measured 1.9° at most, seed 0)
    flex = pick_and_place["truth"]["params"]["servo_compliance_rad_per_nm"]
    assert np.degrees(np.abs(est[:, 6:8] - truth[:, 6:8]).max()) < 0.1 + np.degrees(flex * CFG.joints.stall_torque_nm)


SWOOP_CASES = ("case1", "case2", "case3")


@pytest.fixture(scope="module")
def swoops(tmp_path_factory):
    """Each swoop case on the nominal vehicle, seed 0, flown once for the tests below."""
    out = tmp_path_factory.mktemp("swoop")
    return {case: fly(CFG, load_mission(f"swoop-grasp:{case}", vehicle=CFG), backend="sim", seed=0,
                      out_dir=out / case, truth="nominal") for case in SWOOP_CASES}


@pytest.mark.parametrize("case", ["case2", "case3"])
def test_swoop_grasp_grasps_by_approach_speed(swoops, case):
    """The mechanism, on the vehicle the file describes. Case 1 (0.4 m/s) is the gripper's
    marginal case: its band passes the object as close as in a grasping flight (3.9 cm from its
    centre) and grasps or not by the last millimetres; its rate on the truth vehicles is measured
    in README ("Results on the simulator", swoop-grasp), not asserted here."""
    s = swoops[case]
    assert s["outcome"] == "completed"
    assert s["grasp"]["triggered"] and s["grasp"]["held"]
    assert s["rms"]["x_m"] < 0.1 and s["rms"]["z_m"] < 0.15


def test_swoop_grasp_rms_is_close_across_cases(swoops):
    """The paper's repeatability claim (Table II): the three cases' RMS within a factor of two."""
    rows = [swoops[c]["rms"] for c in SWOOP_CASES]
    for key in ("x_m", "y_m", "z_m"):
        values = [r[key] for r in rows]
        assert max(values) < 2.0 * min(values) + 0.01, (key, values)


AIRBORNE_M = 0.55  # the hover mission's 0.6 m, nearly reached


def _fly_when_airborne(mission, act, seed=0):
    """Fly on the sim backend; ``act(world, companion)`` once, when the vehicle first passes
    AIRBORNE_M. Returns (result, world, the instant it acted)."""
    backend = sim_backend(CFG, mission, seed)
    companion = FlightSession(CFG, mission, backend.ports, truth=backend.truth)
    world = backend.world
    acted_s = []

    async def go():
        task = asyncio.create_task(companion.run())
        while not task.done():
            if not acted_s and world.plant.pos_enu_m[2] > AIRBORNE_M:
                acted_s.append(world.t_s)
                act(world, companion)
            await asyncio.sleep(0)
        return task.result()

    result = asyncio.run(go())
    assert acted_s, "the vehicle never got airborne"
    return result, world, acted_s[0]


def test_brief_mocap_dropout_mid_mission_is_survived():
    def drop(world, companion):
        world.mocap_sensor.force_dropout(world.t_s, world.t_s + 0.3)

    result, world, _ = _fly_when_airborne(load_mission(str(HOVER), vehicle=CFG), drop)
    states = [s for _, s, _ in result.failsafe_history]
    assert states[:2] == [Failsafe.HOLD, Failsafe.NOMINAL] and Failsafe.LAND not in states
    assert (result.outcome, result.outcome_kind, result.outcome_fault) == ("completed", "completed", None)
    assert not world.commander.armed and world.plant.on_ground


def test_long_mocap_dropout_ends_in_a_controlled_landing_never_a_crash():
    def drop(world, companion):
        world.mocap_sensor.force_dropout(world.t_s, world.t_s + 60.0)

    result, world, _ = _fly_when_airborne(load_mission(str(HOVER), vehicle=CFG), drop)
    assert result.outcome.startswith("failsafe land: pose lost")
    assert (result.outcome_kind, result.outcome_fault) == ("failsafe_land", "pose lost")
    assert any(kind == "autopilot_land" for _, kind, _ in result.events)
    assert not world.commander.armed and world.plant.on_ground
    rpy = world.plant.chi[3:5]
    assert np.degrees(np.abs(rpy)).max() < 5.0  # upright on its feet
    assert np.linalg.norm(world.plant.pos_enu_m[:2] - result.chi[0, :2]) < 0.5  # down where it took off


@pytest.mark.parametrize("refusals, lands", [(1, False), (10**9, True)])
def test_a_refused_command_is_a_failsafe_reason_not_the_end_of_the_run(refusals, lands):
    """A joint command the arm refuses once is ridden through; one it keeps refusing holds, then
    lands under control — never an exception out of the loop into the emergency land."""
    from companion.errors import InputRejected

    def refuse_joint_commands(world, companion):
        arm, left = companion.ports.arm, [refusals]
        submit = arm.submit

        def refusing(command):
            if left[0] > 0:
                left[0] -= 1
                raise InputRejected("command.goal_alpha_rad = [nan, nan]: must be finite")
            submit(command)

        arm.submit = refusing

    result, world, _ = _fly_when_airborne(load_mission(str(HOVER), vehicle=CFG), refuse_joint_commands)
    kinds = [kind for _, kind, _ in result.events]
    assert kinds.count("command_refused") == 1  # logged when the refusals begin, not every tick
    if lands:
        assert result.outcome.startswith("failsafe land: joint command refused by the device")
        assert (result.outcome_kind, result.outcome_fault) == ("failsafe_land", "command refused")
    else:
        assert result.outcome == "completed"
        assert [state for _, state, _ in result.failsafe_history] == [Failsafe.DISARMED]  # no hold on the way
    assert not world.commander.armed and world.plant.on_ground


def test_operator_abort_mid_flight_lands_and_disarms():
    result, world, abort_s = _fly_when_airborne(load_mission(str(HOVER), vehicle=CFG),
                                                lambda world, companion: companion.request_land("operator"))
    assert result.outcome == "failsafe land: abort: operator"
    assert (result.outcome_kind, result.outcome_fault) == ("failsafe_land", "abort")
    assert not world.commander.armed and world.plant.on_ground
    assert result.sim_time_s - abort_s < 6.0  # 0.6 m at the 0.4 m/s landing speed, plus spool-down


def test_cli_run_writes_the_json_summary(tmp_path, capsys):
    out_json = tmp_path / "s.json"
    assert main(["run", str(HOVER), "--backend", "sim", "--quiet", "--out", str(tmp_path / "run"), "--json", str(out_json)]) == 0
    s = json.loads(out_json.read_text())
    assert SUMMARY_KEYS <= set(s) and s["backend"] == "sim" and s["controller"] == "adaptive"
    assert s["outcome"] == "completed" and s["loop"]["ticks"] > 1000
    printed = capsys.readouterr().out
    assert "RMS tracking error" in printed and "outcome: completed" in printed


def test_cli_auto_backend_says_it_runs_the_simulator(tmp_path, capsys):
    assert main(["run", str(HOVER), "--quiet", "--out", str(tmp_path / "run")]) == 0
    first = capsys.readouterr().out.splitlines()[0]
    assert "running the simulator" in first


def test_cli_report_rebuilds_the_table_from_the_log(pick_and_place, tmp_path, capsys):
    out_json = tmp_path / "r.json"
    assert main(["report", str(Path(pick_and_place["log"]).parent), "--out", str(tmp_path), "--json", str(out_json)]) == 0
    rows = json.loads(out_json.read_text())["rows"]
    (label, rms), = rows.items()
    assert rms["x_m"] == pytest.approx(pick_and_place["rms"]["x_m"], rel=0.05)


def test_cli_validate_and_missions(tmp_path, capsys):
    assert main(["missions"]) == 0
    listed = capsys.readouterr().out
    assert "pick-and-place" in listed and "swoop-grasp:case3" in listed
    assert main(["validate", str(HOVER)]) == 0
    bad = tmp_path / "bad.toml"
    bad.write_text(HOVER.read_text().replace("height_m = 0.6", "height_m = nan"))
    assert main(["validate", str(bad)]) == 2  # a ConfigError/MissionError exit code
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "steps[0].height_m" in err[0] and "nan" in err[0]
