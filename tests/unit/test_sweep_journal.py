"""Nothing a sweep flew is lost: the journal in its directory keeps every finished trial, the same
command resumes where it stopped and gives what one uninterrupted sweep gives, a larger sweep
flies only its new trials, and a directory of another sweep is refused."""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
from pathlib import Path

import pytest

from companion.app import sweep
from companion.app.sweep import JOURNAL_FILE, SweepJournal, SweepPlan, chunks, run_sweep, trial_record, trial_seed
from companion.config import load_vehicle, with_changes
from companion.errors import ConfigError
from companion.runtime.flightlog import dumps_json_safe
from missions import load_mission

CFG = load_vehicle()
HOVER = load_mission(str(Path(__file__).parent.parent / "data" / "hover.toml"), vehicle=CFG)
CONTROLLERS = ("adaptive", "pid")


class ScriptedEngine:
    """Flies nothing: a trial's record follows from its index as a flight's from its seed. It
    stops after ``stop_after`` chunks, as Ctrl-C stops a sweep."""

    name, address = "processes", None

    def __init__(self, workers: int = 1, stop_after: int | None = None):
        self.workers = workers
        self.flown: list[tuple[str, int]] = []
        self._stop_after = stop_after

    def chunks(self, indices):
        return chunks(indices, self.workers)

    def run(self, plan, controller, work):
        for n, chunk in enumerate(work):
            if n == self._stop_after:
                raise KeyboardInterrupt
            self.flown += [(controller, k) for k in chunk]
            yield [_record(plan, controller, k) for k in chunk]


def _record(plan: SweepPlan, controller: str, index: int) -> dict:
    seed = trial_seed(plan.seed, index)
    held = index % 3 != 0
    return trial_record(controller=controller, index=index, seed=seed, outcome="completed", outcome_kind="completed",
                        outcome_fault=None, grasp={"held": held, "t_s": 1.5, "released_t_s": None},
                        rms={"x_m": 0.01 * (index + 1), "yaw_deg": math.nan}, sim_time_s=7.0 + 0.01 * index,
                        truth={"seed": seed, "offset_mm": (1.0 * index, -2.0)}, mission=plan.mission,
                        saturated_fraction=0.0)


def _plan(trials: int = 6, **changes) -> SweepPlan:
    return SweepPlan(**{"cfg": CFG, "mission": HOVER, "controllers": CONTROLLERS, "trials": trials, "seed": 7, **changes})


def _sweep(directory: Path, plan: SweepPlan, engine: ScriptedEngine) -> dict:
    directory.mkdir(exist_ok=True)
    journal = SweepJournal(directory, plan)
    try:
        return run_sweep(plan, engine, journal=journal)
    finally:
        journal.close()


def _as_written(result: dict) -> dict:
    """What sweep.json holds of a result, without the figures of this run alone."""
    return {k: v for k, v in json.loads(dumps_json_safe(result)).items() if k not in ("wall_time_s", "resumed_trials")}


def test_a_sweep_cut_short_resumes_where_it_stopped_and_gives_the_uninterrupted_result(tmp_path):
    whole = _sweep(tmp_path / "whole", _plan(), ScriptedEngine())
    with pytest.raises(KeyboardInterrupt):
        _sweep(tmp_path / "cut", _plan(), ScriptedEngine(stop_after=4))  # adaptive trials 0–3 landed
    again = ScriptedEngine()
    resumed = _sweep(tmp_path / "cut", _plan(), again)
    assert again.flown == [("adaptive", 4), ("adaptive", 5)] + [("pid", k) for k in range(6)]
    assert resumed["resumed_trials"] == 4 and whole["resumed_trials"] == 0
    assert _as_written(resumed) == _as_written(whole)
    assert resumed["trials"][1]["truth"]["offset_mm"] == [1.0, -2.0] and math.isnan(resumed["trials"][1]["rms"]["yaw_deg"])


def test_a_larger_sweep_or_another_controller_flies_only_what_is_new(tmp_path):
    _sweep(tmp_path, _plan(trials=4, controllers=("adaptive",)), ScriptedEngine())
    larger = ScriptedEngine(workers=2)
    result = _sweep(tmp_path, _plan(trials=6), larger)
    assert sorted(larger.flown) == [("adaptive", 4), ("adaptive", 5)] + [("pid", k) for k in range(6)]
    assert _as_written(result) == _as_written(_sweep(tmp_path / "fresh", _plan(trials=6), ScriptedEngine(workers=2)))
    smaller = ScriptedEngine()
    assert [t["index"] for t in _sweep(tmp_path, _plan(trials=2), smaller)["trials"]] == [0, 1, 0, 1]
    assert smaller.flown == []  # every trial it asks for is in the journal


@pytest.mark.parametrize("changes, differs", [
    ({"seed": 8}, "differs in seed (7 there, 8 here)"),
    ({"truth": "nominal"}, "differs in truth ('randomized' there, 'nominal' here)"),
    ({"mission": dataclasses.replace(HOVER, description="another hover")}, "differs in mission_sha ("),
])
def test_a_directory_of_another_sweep_is_refused_naming_what_differs(tmp_path, changes, differs):
    _sweep(tmp_path, _plan(trials=2), ScriptedEngine())
    with pytest.raises(ConfigError, match="flown for another sweep") as refused:
        SweepJournal(tmp_path, _plan(trials=2, **changes))
    assert differs in str(refused.value) and "pass --out DIR for this sweep" in str(refused.value)


def test_the_same_mission_read_from_another_path_is_the_same_sweep(tmp_path):
    _sweep(tmp_path, _plan(trials=2), ScriptedEngine())
    elsewhere = dataclasses.replace(HOVER, source="../tests/data/hover.toml")
    engine = ScriptedEngine()
    _sweep(tmp_path, _plan(trials=2, mission=elsewhere), engine)
    assert engine.flown == []


def test_a_journal_with_no_trial_yet_starts_anew_for_another_sweep(tmp_path):
    with pytest.raises(KeyboardInterrupt):  # Ctrl-C before the first chunk landed
        _sweep(tmp_path, _plan(trials=2), ScriptedEngine(stop_after=0))
    engine = ScriptedEngine()
    _sweep(tmp_path, _plan(trials=2, seed=8), engine)
    assert len(engine.flown) == 4 and json.loads((tmp_path / JOURNAL_FILE).read_text().splitlines()[0])["seed"] == 8


def test_trials_flown_by_other_flight_code_are_refused(tmp_path, monkeypatch):
    _sweep(tmp_path, _plan(trials=2), ScriptedEngine())
    assert len(sweep.flight_code_sha()) == 16 and sweep.flight_code_sha() == sweep.flight_code_sha()
    monkeypatch.setattr(sweep, "flight_code_sha", lambda: "an edited copy")
    with pytest.raises(ConfigError, match="differs in flight_code_sha"):
        SweepJournal(tmp_path, _plan(trials=2))


def test_trials_flown_with_other_gains_are_refused_for_their_controller_only(tmp_path):
    _sweep(tmp_path, _plan(trials=2), ScriptedEngine())
    stiffer = with_changes(CFG, control=dataclasses.replace(
        CFG.control, pid=dataclasses.replace(CFG.control.pid, pos_p=tuple(2 * k for k in CFG.control.pid.pos_p))))
    with pytest.raises(ConfigError, match="its pid trials were flown with another vehicle or gain set"):
        SweepJournal(tmp_path, _plan(trials=2, controller_vehicles=(("pid", stiffer),)))
    SweepJournal(tmp_path, _plan(trials=2, controllers=("adaptive",), controller_vehicles=(("pid", stiffer),))).close()


def test_a_line_cut_short_by_a_crash_is_flown_again_and_damage_elsewhere_is_refused(tmp_path):
    _sweep(tmp_path, _plan(trials=3, controllers=("adaptive",)), ScriptedEngine())
    path = tmp_path / JOURNAL_FILE
    whole = path.read_bytes()
    path.write_bytes(whole + b'{"controller": "adaptive", "vehicle_sha": "')  # the crash came mid-line
    engine = ScriptedEngine()
    _sweep(tmp_path, _plan(trials=4, controllers=("adaptive",)), engine)
    assert engine.flown == [("adaptive", 3)]
    assert path.read_bytes().endswith(b"\n") and len(path.read_bytes().splitlines()) == 5  # the header and 4 trials
    lines = path.read_bytes().splitlines(keepends=True)
    path.write_bytes(b"".join(lines[:2] + [b"{not json\n"] + lines[3:]))
    with pytest.raises(ConfigError, match=f"{JOURNAL_FILE} line 3 is damaged; delete that line"):
        SweepJournal(tmp_path, _plan(trials=4, controllers=("adaptive",)))


def test_a_file_of_that_name_that_is_no_journal_is_refused_and_a_header_cut_short_starts_anew(tmp_path):
    for text in ('{"some": "other file"}\n', "no newline at all"):
        (tmp_path / JOURNAL_FILE).write_text(text, encoding="utf-8")
        with pytest.raises(ConfigError, match="is not an aerograsp sweep journal"):
            SweepJournal(tmp_path, _plan())
    (tmp_path / JOURNAL_FILE).write_text('{"format": "aerograsp sw', encoding="utf-8")
    engine = ScriptedEngine()
    _sweep(tmp_path, _plan(trials=1, controllers=("pid",)), engine)
    assert engine.flown == [("pid", 0)]
    with contextlib.closing(SweepJournal(tmp_path, _plan())) as journal:
        assert journal.done("pid").keys() == {0}
