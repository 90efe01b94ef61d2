"""``aerograsp sweep`` end to end, on the short hover mission (CI's budget): the same trials on
one local worker process and on a two-worker Dask cluster on loopback give exactly the same
per-trial results, the batched engine (the trials side by side in one world) the same flights
to the rounding of its arrays, ``aerograsp run --trial SEED`` flies a trial alone to the same result with
its log and figures, the same sweep again flies only its new trials, and Ctrl-C stops a sweep at
once, keeping the trials that finished. (The grasp and the tray are judged by
``tests/unit/test_sweep.py``; the README's sweeps fly pick-and-place.)"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from companion.app.cli import main
from companion.app.sweep import trial_seed
from companion.core.metrics import DOF_KEYS

HOVER = Path(__file__).parent.parent / "data" / "hover.toml"
TRIALS = 3
SWEEP_ARGS = ["sweep", str(HOVER), "--trials", str(TRIALS), "--controllers", "pid", "--seed", "11", "--quiet"]
WORKERS = {"processes": "1", "dask": "2", "batched": "1"}  # one worker flies every trial in turn, two share them


@pytest.fixture(scope="module")
def sweeps(tmp_path_factory):
    out = {}
    for engine in ("processes", "dask", "batched"):
        base = tmp_path_factory.mktemp(engine)
        code = main([*SWEEP_ARGS, "--engine", engine, "--workers", WORKERS[engine], "--out", str(base / "sweep"),
                     "--json", str(base / "sweep.json")])
        assert code == 0
        out[engine] = (json.loads((base / "sweep.json").read_text()), base / "sweep")
    return out


def test_the_sweep_json_holds_every_key_the_issue_names(sweeps):
    result, directory = sweeps["processes"]
    assert {"mission", "truth", "seed", "engine", "wall_time_s", "sim_time_s", "controllers", "trials"} <= result.keys()
    assert (result["mission"], result["truth"], result["seed"], result["engine"]) == ("hover", "randomized", 11,
                                                                                     "processes")
    summary = result["controllers"]["pid"]
    assert {"trials", "success", "success_rate", "wilson95", "failures", "rms"} <= summary.keys()
    assert summary["trials"] == TRIALS and set(summary["rms"]) == set(DOF_KEYS)
    assert summary["success"] == sum(t["success"] for t in result["trials"])
    assert sum(summary["failures"].values()) == TRIALS - summary["success"]
    assert result["sim_time_s"] == pytest.approx(sum(t["sim_time_s"] for t in result["trials"]))
    for k, trial in enumerate(result["trials"]):
        assert trial["seed"] == trial_seed(11, k) and trial["index"] == k
        assert {"controller", "seed", "outcome", "held", "success", "rms", "truth"} <= trial.keys()
        assert trial["truth"]["seed"] == trial["seed"] and trial["truth"]["object_offset_along_across_mm"] == []
        assert trial["success"] == (trial["failure"] is None) == (trial["outcome_kind"] == "completed")
    for name in ("sweep.json", "sweep_table.txt", "success_rate.png", "rms_distributions.png"):
        assert (directory / name).stat().st_size > 0
    assert "Wilson 95 %" in (directory / "sweep_table.txt").read_text()


def test_one_process_and_a_loopback_dask_cluster_agree_trial_by_trial(sweeps):
    by_processes, _ = sweeps["processes"]
    by_dask, _ = sweeps["dask"]
    assert (by_processes["workers"], by_dask["workers"]) == (1, 2)
    assert by_dask["engine"] == "dask" and by_dask["dask_address"].startswith("tcp://127.0.0.1:")
    assert by_dask["trials"] == by_processes["trials"]  # every figure of every trial, exactly
    assert by_dask["controllers"] == by_processes["controllers"]


def test_the_batched_engine_flies_the_same_trials_side_by_side(sweeps):
    """One world of the three trials, each flown by its own session: the same outcome, the same
    ticks and the same draws; the RMS figures differ only by the rounding of the batch's numpy
    arrays against one trial's Python floats. (Hover has no object: the README's 30 pick-and-place
    trials, measured the same way, cover the grasp and the release.)"""
    by_processes, _ = sweeps["processes"]
    batched, _ = sweeps["batched"]
    assert (batched["engine"], batched["workers"]) == ("batched", 1)
    for mine, theirs in zip(batched["trials"], by_processes["trials"], strict=True):
        assert {k: v for k, v in mine.items() if k != "rms"} == {k: v for k, v in theirs.items() if k != "rms"}
        for key in DOF_KEYS:  # above: outcome, sim_time_s, grasp_t_s, released_t_s, held, truth …
            assert mine["rms"][key] == pytest.approx(theirs["rms"][key], rel=1e-6, abs=1e-12)


def test_run_trial_flies_a_sweep_trial_alone_to_the_same_result(sweeps, tmp_path):
    trial = sweeps["processes"][0]["trials"][2]
    code = main(["run", str(HOVER), "--trial", str(trial["seed"]), "--controller", "pid", "--quiet",
                 "--out", str(tmp_path / "run"), "--json", str(tmp_path / "run.json")])
    summary = json.loads((tmp_path / "run.json").read_text())
    assert code == (0 if summary["outcome_kind"] == "completed" else 6)
    assert summary["seed"] == trial["seed"] and summary["outcome"] == trial["outcome"]
    assert summary["sim_time_s"] == trial["sim_time_s"]  # the same ticks, to the last
    assert summary["rms"] == trial["rms"]  # bit for bit: the same flight, with a log
    assert summary["trial"]["success"] == trial["success"] and summary["trial"]["failure"] == trial["failure"]
    assert {k: v for k, v in summary["trial"].items() if k not in ("success", "failure")} == trial["truth"]
    assert (tmp_path / "run" / "flight.mcap").stat().st_size > 0 and (tmp_path / "run" / "errors_position.png").exists()


def test_the_same_sweep_again_flies_only_its_new_trials(sweeps, tmp_path):
    """Its journal resumes a sweep: the same command with one trial more, on a copy of its
    directory, flies that trial alone and keeps the others' results to the last digit."""
    before, directory = sweeps["processes"]
    shutil.copytree(directory, tmp_path / "sweep")
    args = [*SWEEP_ARGS, "--trials", str(TRIALS + 1), "--workers", "1", "--out", str(tmp_path / "sweep"),
            "--json", str(tmp_path / "sweep.json")]
    assert main(args) == 0
    after = json.loads((tmp_path / "sweep.json").read_text())
    assert after["resumed_trials"] == TRIALS and after["trials"][:TRIALS] == before["trials"]
    assert after["trials"][TRIALS]["seed"] == trial_seed(11, TRIALS)
    assert len((tmp_path / "sweep" / "trials.jsonl").read_text().splitlines()) == 1 + TRIALS + 1


def test_ctrl_c_stops_a_sweep_at_once_with_its_workers(tmp_path):
    """The terminal's SIGINT reaches the whole process group: the workers leave it to the sweep,
    which stops them without waiting for the trials under way and exits 130 in one line."""
    process = subprocess.Popen([sys.executable, "-m", "companion.app.cli", *SWEEP_ARGS, "--trials", "40",
                                "--workers", "2", "--out", str(tmp_path / "sweep")],
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
    time.sleep(4.0)  # the workers are flying (forty trials take over a minute)
    os.killpg(process.pid, signal.SIGINT)
    _, err = process.communicate(timeout=20)
    assert process.returncode == 130 and "interrupted" in err and "Traceback" not in err, err
    deadline = time.monotonic() + 5.0  # multiprocessing's resource tracker leaves once the sweep has gone
    while _group_alive(process.pid) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert not _group_alive(process.pid)  # no worker left behind
    assert not (tmp_path / "sweep" / "sweep.json").exists()
    header, *landed = (tmp_path / "sweep" / "trials.jsonl").read_text().splitlines()  # what finished is kept
    assert json.loads(header)["seed"] == 11
    for line in landed:  # whole trials only, each the one its index names
        trial = json.loads(line)["trial"]
        assert trial["seed"] == trial_seed(11, trial["index"]) and isinstance(trial["success"], bool)


def _group_alive(pgid: int) -> bool:
    try:
        os.killpg(pgid, 0)
    except ProcessLookupError:
        return False
    return True
