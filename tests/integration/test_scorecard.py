"""The reliability scorecard (benchmarks/scorecard.py) at its CI scale, every item: each must pass
with the counts that make it a pass; the JSON must carry every item, its verdict, its one-line
figure and its counts. This is where CI runs the scorecard."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
SCORECARD = ROOT / "benchmarks" / "scorecard.py"
ITEMS = tuple(f"S{k}" for k in range(1, 16))
SCORECARD_LIMIT_S = 480  # the quick scale aims at 5 min on 2 cores; a loaded CI host gets some slack

pytestmark = pytest.mark.timeout(SCORECARD_LIMIT_S + 30)


@pytest.fixture(scope="module")
def scorecard(tmp_path_factory):
    out = tmp_path_factory.mktemp("scorecard") / "scorecard.json"
    # one item after the other: the arm's bench (S9) beside a flight is the load that makes servos answer late
    run = subprocess.run([sys.executable, str(SCORECARD), "--quick", "--json", str(out), "--jobs", "1"],
                         capture_output=True, text=True, timeout=SCORECARD_LIMIT_S, cwd=ROOT)
    return run, json.loads(out.read_text())


def test_the_json_holds_every_item_with_its_verdict_figure_and_counts(scorecard):
    run, card = scorecard
    assert set(card) >= {"items", "machine", "quick"} and card["quick"] is True
    assert list(card["items"]) == list(ITEMS)
    for item, entry in card["items"].items():
        assert entry["verdict"] in ("pass", "fail"), item
        assert entry["figure"] and "\n" not in entry["figure"], item
        assert isinstance(entry["counts"], dict) and entry["counts"], item
    assert card["machine"]["cpus"] >= 1 and card["machine"]["emulated_px4"]
    for item in ITEMS:  # the table printed for people names every item with its verdict
        assert any(line.split()[:2] == [item, card["items"][item]["verdict"].upper()] for line in run.stdout.splitlines())


def test_every_item_passes_with_the_counts_that_make_it_pass(scorecard):
    run, card = scorecard
    items = card["items"]
    failed = {i: items[i]["figure"] for i in ITEMS if items[i]["verdict"] != "pass"}
    assert not failed, failed
    assert run.returncode == 0

    stream = items["S1"]["counts"]
    assert stream["fewest_per_1s_window"] >= 150 and stream["longest_gap_ms"] < 100 and stream["hold_s"] >= 29.9
    assert items["S2"]["counts"]["latency_ms"] < 300
    for trial in items["S12"]["counts"].values():
        assert trial["takeover"] and trial["climb_m"] <= 0.02 and trial["arming_after_restart"] == 0
    timing = items["S15"]["counts"]
    assert timing["failsafes"] == 0 and timing["p99_ms"] <= 10.0

    fuzz = items["S6"]["counts"]  # the client itself took the 20k (to its count's 1 %): what the socket dropped went again
    assert fuzz["handled"] >= 19_800 and fuzz["escaped"] == 0 and fuzz["decoder_faults"] == 0 and fuzz["alive_after"]

    hygiene = items["S7"]["counts"]
    assert hygiene["frames"] > 0 and hygiene["vehicle_state_changes"] == 0 and hygiene["companion_view_changes"] == 0
    assert hygiene["parameters_unchanged"] and hygiene["idle_preflight_unchanged"]
    assert hygiene["vehicle_counted_foreign"] > 0  # the hostile frames reached the vehicle and were turned away

    missions = items["S8"]["counts"]
    assert missions["missions"] == missions["rejected"] == missions["one_line"] == 200
    assert missions["accepted"] == [] and missions["crashed"] == []

    for mode in ("position", "current"):
        arm = items["S9"]["counts"][mode]
        assert arm["commands"] == 5000 and arm["out_of_limit"] == 0 and arm["alive_after"]
        assert arm["on_the_bus"] > 1000  # enough commands reached the servos to mean something

    cases = items["S11"]["counts"]
    assert len(cases) == 8
    assert all(case["refused"] and not case["armed"] and case["problem"] for case in cases.values())


def test_an_unknown_item_is_one_line_and_exit_code_2(tmp_path):
    run = subprocess.run([sys.executable, str(SCORECARD), "--only", "S6,S16"], capture_output=True, text=True,
                         timeout=120, cwd=ROOT)
    assert run.returncode == 2
    assert run.stderr.count("\n") == 1 and "S16" in run.stderr
