"""The sweep's pieces: trial draws from their own seed, the scene and world they make, the
success test and its failure kinds, the Wilson interval and the per-controller summary."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest

from companion.app.sweep import (CHUNKS_PER_WORKER, TrialFailure, chunks, classify, dask_address, failure_key,
                                 summarize_controller, trial_seed, wilson95)
from companion.app.wiring import mission_window_s, scene_for, trial_conditions
from companion.config import load_vehicle
from companion.core.metrics import DOF_KEYS
from companion.errors import AerograspError
from missions import load_mission
from missions.schema import Tray
from sim import trials
from sim.trials import draw_trial, trial_scene, trial_world

CFG = load_vehicle()
HOVER = Path(__file__).parent.parent / "data" / "hover.toml"
PICK = load_mission("pick-and-place", vehicle=CFG)


def test_a_trials_seed_depends_on_the_sweep_seed_and_its_index_only():
    seeds = [trial_seed(7, k) for k in range(200)]
    assert seeds[:10] == [trial_seed(7, k) for k in range(10)]  # the first ten of any sweep of seed 7
    assert len(set(seeds)) == 200
    assert trial_seed(8, 0) != trial_seed(7, 0)
    assert all(0 <= s < 2 ** 32 for s in seeds)


def test_the_same_seed_draws_the_same_trial_and_every_draw_lies_in_its_range():
    scene = scene_for(PICK)
    first = draw_trial(CFG, scene, 12345, window_s=(0.0, 35.0))
    again = draw_trial(CFG, scene, 12345, window_s=(0.0, 35.0))
    assert first.summary(CFG) == again.summary(CFG) and first.truth.params() == again.truth.params()
    counts = set()
    for seed in range(300):
        c = draw_trial(CFG, scene, seed, window_s=(0.0, 35.0))
        assert all(abs(v) <= trials.OBJECT_OFFSET_M for pair in c.object_offsets_m for v in pair)
        assert all(trials.PAYLOAD_KG[0] <= m <= trials.PAYLOAD_KG[1] for m in c.payload_kg)
        assert math.hypot(*c.draught_n[:2]) <= trials.DRAUGHT_N[1] and c.draught_n[2] == 0.0
        assert trials.GUST_STD_N[0] <= c.gust_std_n <= trials.GUST_STD_N[1]
        assert trials.MOCAP_LATENCY_S[0] <= c.mocap_latency_s <= trials.MOCAP_LATENCY_S[1]
        for start, end in c.dropouts_s:
            assert 0.0 <= start <= 35.0 and trials.MOCAP_DROPOUT_S[0] <= end - start <= trials.MOCAP_DROPOUT_S[1]
        counts.add(len(c.dropouts_s))
        assert c.truth.kind == "randomized" and c.truth.seed == seed
    assert counts == {0, 1, 2, 3}
    assert draw_trial(CFG, scene, 3, truth="nominal").truth.kind == "nominal"
    with pytest.raises(AerograspError, match="--truth"):
        draw_trial(CFG, scene, 3, truth="my-file.toml")


def _band_long_axis_enu(scene) -> np.ndarray:
    """The band's long axis in the world as the plant computes it (its band frame's x)."""
    from sim.plant import Plant

    plant = Plant(CFG, scene)
    trig, rot, omega = plant._pose_terms()
    _, axes = plant._band_kinematics(trig, rot, omega, *plant._tip_body(trig))
    return np.array(axes[0], dtype=float)


@pytest.mark.parametrize("yaw_rad", [0.0, math.pi / 2, -0.7])
def test_the_object_moves_along_the_plants_band_axis_and_across_it(yaw_rad):
    base_scene = scene_for(PICK)
    scene = base_scene.__class__(**{**base_scene.__dict__, "start_yaw_rad": yaw_rad})
    cond = type(draw_trial(CFG, scene, 1))(**{**draw_trial(CFG, scene, 1).__dict__,
                                              "object_offsets_m": ((0.03, -0.01),), "payload_kg": (0.35,)})
    moved = trial_scene(scene, cond).objects[0]
    shift = np.subtract(moved.centre_enu_m, scene.objects[0].centre_enu_m)
    band_x = _band_long_axis_enu(scene)
    assert band_x[2] == pytest.approx(0.0, abs=1e-9)  # level on the ground
    assert shift @ band_x == pytest.approx(0.03, abs=1e-12)  # along the band
    assert np.cross(band_x, shift)[2] == pytest.approx(0.01, abs=1e-12)  # −10 mm across, on its right
    assert shift[2] == 0.0 and moved.mass_kg == 0.35


def test_the_trial_world_carries_the_draws_and_the_companion_keeps_its_nominal_vehicle():
    cond = trial_conditions(CFG, PICK, 99)
    world = trial_world(CFG, scene_for(PICK), cond)
    assert world.cfg.sim.mocap.latency_s == cond.mocap_latency_s != CFG.sim.mocap.latency_s
    assert world.cfg.sim.wind.steady_n == cond.draught_n and world.cfg.sim.wind.gust_std_n == cond.gust_std_n
    assert world.truth is cond.truth
    assert world.plant.scene.objects[0].mass_kg == cond.payload_kg[0]
    assert world.mocap_sensor._forced == []  # timed from arming: the mission starts then
    world.step_to(1.2)
    world.commander.external_pose(world.mocap())  # arming needs a fresh vision pose
    world.step_to(1.25)
    assert world.commander.arm().name == "ACCEPTED"
    assert world.mocap_sensor._forced == [(pytest.approx(1.25 + a), pytest.approx(1.25 + b)) for a, b in cond.dropouts_s]
    assert mission_window_s(PICK, CFG) == (0.0, pytest.approx(35.0))  # take-off to the landing, nominally


def test_the_dropout_window_covers_a_swoop_flown_at_its_speed():
    swoop = load_mission("swoop-grasp:case1", vehicle=CFG)
    _, end = mission_window_s(swoop, CFG)
    assert end > sum(getattr(step, "duration_s", None) or 0.0 for step in swoop.steps) + 3.0  # the swoop itself


def test_a_tray_holds_what_lies_inside_its_turned_outline():
    tray = Tray(position_m=(1.0, 0.0), size_m=(0.4, 0.2), heading_deg=90.0)  # long side along world y
    assert tray.holds((1.05, 0.15, 0.0)) and not tray.holds((1.15, 0.0, 0.0)) and not tray.holds((1.0, 0.25))


TRAY = Tray(position_m=(0.5, 0.0), size_m=(0.4, 0.3))


@pytest.mark.parametrize("outcome_kind, grasp, expected", [
    ("completed", {"held": True, "released_t_s": 34.0, "object_landed_enu_m": [0.55, -0.02, 0.04]}, None),
    ("completed", {"held": True, "released_t_s": 34.0, "object_landed_enu_m": [0.9, 0.0, 0.04]}, TrialFailure.MISSED_TRAY),
    ("completed", {"held": True, "released_t_s": None, "object_landed_enu_m": None}, TrialFailure.NOT_RELEASED),
    ("completed", {"held": True, "broke_away": True, "released_t_s": 34.0, "object_landed_enu_m": [0.5, 0, 0]},
     TrialFailure.DROPPED),
    ("completed", {"held": False, "released_t_s": 34.0}, TrialFailure.NOT_HELD),
    ("grasp_timeout", {"held": False}, TrialFailure.GRASP_TIMEOUT),
    ("failsafe_land", {"held": True}, TrialFailure.FAILSAFE_LAND),
    ("autopilot_disarmed", {}, TrialFailure.AUTOPILOT_DISARMED),
    ("landed_early", {}, TrialFailure.LANDED_EARLY),
])
def test_success_is_completed_held_and_released_over_the_tray(outcome_kind, grasp, expected):
    assert classify(outcome_kind, grasp, dataclasses.replace(PICK, tray=TRAY)) is expected


def test_a_mission_without_a_grasp_succeeds_by_completing_and_fault_names_its_failsafe():
    hover = load_mission(str(HOVER), vehicle=CFG)
    assert classify("completed", {}, hover) is None
    assert classify("takeover", {}, hover) is TrialFailure.TAKEOVER
    assert classify("completed", {"held": True, "released_t_s": 3.0, "object_landed_enu_m": [9, 9, 0]},
                    dataclasses.replace(PICK, tray=None)) is None  # no tray: released is enough
    assert failure_key(TrialFailure.FAILSAFE_LAND, "pose lost") == "failsafe_land:pose_lost"
    assert failure_key(TrialFailure.NOT_HELD, None) == "not_held"


def test_wilson_interval_matches_its_closed_form():
    lo, hi = wilson95(8, 10)
    assert (lo, hi) == pytest.approx((0.4902, 0.9433), abs=1e-4)  # the textbook 8/10 at 95 %
    assert wilson95(0, 20)[0] == 0.0 and wilson95(20, 20)[1] == 1.0
    assert wilson95(990, 1000) == pytest.approx((0.9817, 0.9946), abs=1e-4)
    assert all(math.isnan(v) for v in wilson95(0, 0))


def test_chunks_cover_every_trial_once_in_order():
    for trials_n, workers in ((1, 4), (7, 2), (1000, 2), (13, 8)):
        parts = chunks(range(trials_n), workers)
        assert [k for part in parts for k in part] == list(range(trials_n))
        assert len(parts) <= workers * CHUNKS_PER_WORKER
    assert chunks([2, 5, 6, 9], 1) == [(2,), (5,), (6,), (9,)] and chunks([], 2) == []


def test_the_controller_summary_counts_failures_and_takes_quantiles_over_the_successful_trials():
    def record(success, failure, x):
        return {"success": success, "failure": failure, "rms": {key: x for key in DOF_KEYS}}

    records = [record(True, None, v) for v in (1.0, 2.0, 3.0, 4.0)] + [record(False, "grasp_timeout", math.nan),
                                                                       record(False, "not_held", 5.0),
                                                                       record(False, "grasp_timeout", 6.0)]
    s = summarize_controller(records)
    assert (s["trials"], s["success"], s["failures"]) == (7, 4, {"grasp_timeout": 2, "not_held": 1})
    assert s["success_rate"] == pytest.approx(4 / 7) and s["wilson95"] == list(wilson95(4, 7))
    assert s["rms"]["x_m"] == {"median": 2.5, "p95": pytest.approx(np.percentile([1, 2, 3, 4], 95)), "trials": 4}


def test_a_dask_address_is_a_scheduler_url():
    assert dask_address("--dask", "scheduler.example:8786") == "tcp://scheduler.example:8786"
    assert dask_address("--dask", "tcp://sched.lab:8786 ") == "tcp://sched.lab:8786"
    for bad in ("tcp://scheduler.example", "http://h:8786", "tls://h:8786", "h:99999", ":8786", ""):
        with pytest.raises(AerograspError, match="--dask"):
            dask_address("--dask", bad)
