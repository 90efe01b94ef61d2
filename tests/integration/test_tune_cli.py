"""``aerograsp tune`` end to end at CI's scale (the hover mission, two evaluations of one trial,
one held-out trial): the paper's law and the ASMC each run the same search to completion, write
their study, ``tune.json``, the table and a gains file that ``run --gains`` flies. (The search's
logic, resuming included, is judged by ``tests/unit/test_tune.py``; the README's searches fly
pick-and-place.)"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from companion.app.cli import main

HOVER = Path(__file__).parent.parent / "data" / "hover.toml"
TUNE_ARGS = ["--mission", str(HOVER), "--budget", "2", "--trials-per-eval", "1", "--heldout-trials", "1",
             "--workers", "1", "--seed", "3", "--quiet"]


@pytest.fixture(scope="module")
def tuned(tmp_path_factory):
    out = {}
    for controller in ("adaptive", "asmc"):
        base = tmp_path_factory.mktemp(controller)
        code = main(["tune", controller, *TUNE_ARGS, "--out", str(base / "tune"), "--json", str(base / "tune.json")])
        assert code == 0
        out[controller] = (json.loads((base / "tune.json").read_text()), base / "tune")
    return out


@pytest.mark.parametrize("controller", ["adaptive", "asmc"])
def test_each_controller_runs_the_same_search_to_completion(tuned, controller):
    result, directory = tuned[controller]
    assert result["controller"] == controller and result["evaluations"] == result["budget"] == 2
    assert result["train_seeds"] != result["heldout_seeds"] and result["heldout_seed"] == 4
    assert [d["kind"] for d in result["space"]] == ["proportional", "derivative", "adaptive_rate", "leakage",
                                                    "boundary_layer"]
    for judged in (result["train"], result["heldout"], result["base"]["train"], result["base"]["heldout"]):
        assert judged["trials"] == 1 and 0.0 <= judged["success_rate"] <= 1.0
    assert set(result["heldout"]["rms_median"]) == {"x_m", "y_m", "z_m"}  # what the law closes here
    for name in ("study.sqlite3", "tune.json", "tune_table.txt", f"tuned-{controller}.toml"):
        assert (directory / name).stat().st_size > 0


def test_a_tuned_gains_file_flies_and_the_summary_names_it(tuned, tmp_path):
    result, directory = tuned["asmc"]
    gains = directory / "tuned-asmc.toml"
    code = main(["run", str(HOVER), "--controller", "asmc", "--gains", str(gains), "--trial",
                 str(result["heldout_seeds"][0]), "--quiet", "--out", str(tmp_path / "run"),
                 "--json", str(tmp_path / "run.json")])
    summary = json.loads((tmp_path / "run.json").read_text())
    assert code == (0 if summary["outcome_kind"] == "completed" else 6)
    assert summary["gains"]["name"] == str(gains) and summary["gains"]["controller"] == "asmc"
    assert summary["gains"]["provenance"]["factors"] == result["best_params"]
    # the held-out trial flown alone with the tuned gains is the tune's own held-out figure
    assert summary["trial"]["success"] == bool(result["heldout"]["success"])

