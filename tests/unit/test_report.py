"""Reports: RMS values, the paper's tables, figures, and a report rebuilt from logs alone."""

import json
import math
import struct

import numpy as np
import pytest

from companion.errors import ConfigError, LogError
from companion.runtime.flightlog import FlightLog
from companion.app.report import (
    DOF_KEYS,
    NOT_HELD,
    PAPER_TABLE_I,
    PAPER_TABLE_I_PRINTED_REDUCTION_PCT,
    PAPER_TABLE_II,
    RunErrors,
    closed_by,
    comparison_table,
    controller_comparison,
    error_figure,
    find_logs,
    flight_phases,
    paper_rows,
    percent_reduction,
    report_from_log,
    report_from_logs,
    rms_per_dof,
    run_errors,
    save_png,
    tracking_figure,
    truncate,
)
from companion.runtime.flightlog import read_log
from companion.types import Chi, Reference, StateEstimate


RUN_START_UNIX_S = 1_797_500_000.0  # a fixed start: the same bytes on every run (a damage test hits one place)


def _png_size(path):
    with open(path, "rb") as f:
        head = f.read(24)
    assert head[:8] == b"\x89PNG\r\n\x1a\n" and head[12:16] == b"IHDR"
    return struct.unpack(">II", head[16:24])


def test_rms_of_known_signals_per_dof_in_metres_and_degrees():
    t = np.linspace(0.0, 10.0, 10001)[:-1]  # ten whole periods
    ref = np.zeros((t.size, 8))
    ref[:, Chi.YAW] = -math.pi + 0.01
    chi = ref.copy()
    chi[:, Chi.X] = 0.1 * np.sin(2 * np.pi * t)
    chi[:, Chi.Y] = 0.05
    chi[:, Chi.ROLL] = math.radians(3.0) * np.sin(2 * np.pi * t)
    chi[:, Chi.YAW] = math.pi - 0.01  # 0.02 rad the short way round, not 2π − 0.02
    chi[:, Chi.ALPHA1] = math.radians(2.0)
    rms = rms_per_dof(chi, ref)
    assert tuple(rms) == DOF_KEYS
    assert rms["x_m"] == pytest.approx(0.1 / math.sqrt(2), rel=1e-9)
    assert rms["y_m"] == pytest.approx(0.05, rel=1e-12)
    assert rms["z_m"] == 0.0
    assert rms["roll_deg"] == pytest.approx(3.0 / math.sqrt(2), rel=1e-9)
    assert rms["yaw_deg"] == pytest.approx(math.degrees(0.02), rel=1e-9)
    assert rms["alpha1_deg"] == pytest.approx(2.0, rel=1e-12)


def test_rms_counts_only_the_tracked_window():
    chi, ref = np.zeros((100, 8)), np.zeros((100, 8))
    chi[:, Chi.Z] = 0.1
    chi[:10, Chi.Z] = 5.0  # take-off, outside the window
    tracked = np.arange(100) >= 10
    assert rms_per_dof(chi, ref, tracked)["z_m"] == pytest.approx(0.1)
    assert rms_per_dof(chi, ref)["z_m"] > 1.0


def test_the_papers_printed_reductions_are_its_rms_values_truncated_not_rounded():
    exact = percent_reduction(PAPER_TABLE_I["asmc"], PAPER_TABLE_I["adaptive"])
    assert {k: truncate(v) for k, v in exact.items()} == PAPER_TABLE_I_PRINTED_REDUCTION_PCT
    assert exact["y_m"] == pytest.approx(28.571, abs=1e-3) and round(exact["y_m"], 1) == 28.6  # printed 28.5
    assert exact["yaw_deg"] == pytest.approx(31.690, abs=1e-3) and round(exact["yaw_deg"], 1) == 31.7  # printed 31.6
    assert exact["alpha1_deg"] == pytest.approx(49.362, abs=1e-3)  # printed 49.3
    assert exact["x_m"] == pytest.approx(56.25)
    assert PAPER_TABLE_II["case2"]["z_m"] == 0.13 and PAPER_TABLE_II["case3"]["roll_deg"] == 3.25


def test_comparison_table_prints_rms_and_our_reduction_beside_the_papers():
    text = comparison_table(PAPER_TABLE_I, paper_reduction=PAPER_TABLE_I_PRINTED_REDUCTION_PCT)
    lines = text.splitlines()
    asmc = next(line for line in lines if line.startswith("asmc"))
    assert asmc.split()[1:] == ["0.160", "0.070", "0.250", "5.89", "5.86", "4.26", "2.35", "2.24"]
    ours = next(line for line in lines if line.startswith("% reduction, adaptive vs asmc"))
    assert ours.split()[-8:] == ["56.25", "28.57", "48.00", "45.50", "52.05", "31.69", "49.36", "48.21"]
    paper = next(line for line in lines if line.startswith("% reduction, paper (printed)"))
    assert paper.split()[-8:] == ["56.2", "28.5", "48.0", "45.5", "52.0", "31.6", "49.3", "48.2"]
    assert "truncated" in text
    single = comparison_table({"adaptive": PAPER_TABLE_I["adaptive"]}, paper_rows=PAPER_TABLE_II)
    assert "% reduction" not in single and "paper case3" in single


def test_closed_by_names_the_loop_of_each_column_in_every_mode():
    law3 = ["law"] * 3
    assert list(closed_by("attitude", "position").values()) == law3 + ["autopilot"] * 3 + ["servo loop"] * 2
    assert list(closed_by("torque", "position").values()) == law3 + ["law"] * 3 + ["servo loop"] * 2
    assert list(closed_by("attitude", "current").values()) == law3 + ["autopilot"] * 3 + ["law"] * 2
    assert list(closed_by("torque", "current").values()) == ["law"] * 8
    assert tuple(closed_by("torque", "current")) == DOF_KEYS
    with pytest.raises(ConfigError, match="^output_mode = 'rate': must be"):
        closed_by("rate", "position")


def test_a_column_another_loop_closed_is_shown_but_gets_no_reduction():
    attitude = closed_by("attitude", "position")
    text = comparison_table(PAPER_TABLE_I, paper_reduction=PAPER_TABLE_I_PRINTED_REDUCTION_PCT,
                            closers={"asmc": attitude, "adaptive": attitude})
    lines = text.splitlines()
    assert next(line for line in lines if line.startswith("closed by")).split()[2:] == \
        ["law", "law", "law", "autopilot", "autopilot", "autopilot", "servo", "loop", "servo", "loop"]
    ours = next(line for line in lines if line.startswith("% reduction, adaptive vs asmc"))
    assert ours.split()[-8:] == ["56.25", "28.57", "48.00", "—", "—", "—", "—", "—"]
    assert "— in % reduction, roll_deg, pitch_deg, yaw_deg: closed by the autopilot under both controllers: " \
           "not a controller result" in lines
    assert "— in % reduction, alpha1_deg, alpha2_deg: closed by the servo loop under both controllers: " \
           "not a controller result" in lines
    # the paper's printed row stays as printed
    paper = next(line for line in lines if line.startswith("% reduction, paper (printed)"))
    assert paper.split()[-8:] == ["56.2", "28.5", "48.0", "45.5", "52.0", "31.6", "49.3", "48.2"]
    # rows closed by different loops: one "closed by" row each, and that column is not like for like
    mixed = comparison_table(PAPER_TABLE_I, closers={"asmc": closed_by("torque", "position"), "adaptive": attitude})
    assert [line.split()[2] for line in mixed.splitlines() if line.startswith("closed by, ")] == ["asmc", "adaptive"]
    assert "— in % reduction, roll_deg, pitch_deg, yaw_deg: closed by the autopilot for adaptive and the law for " \
           "asmc: not like for like" in mixed.splitlines()


def test_error_figure_is_800_by_600_with_each_grasp_marked(tmp_path):
    t = np.linspace(0.0, 20.0, 401)
    tracked = (t >= 4.5) & (t < 18.0)
    runs = [RunErrors(label=name, t_s=t, error=np.outer(np.sin(t), np.ones(8)) * k, tracked=tracked,
                      grasp_t_s=grasp, rms={"x_m": 0.05 * k}, release_t_s=release)
            for k, (name, grasp, release) in enumerate((("case1", 7.4, 14.0), ("case3", 8.6, 15.5)), 1)]
    fig = error_figure(runs, "position")
    assert len(fig.axes) == 3
    for ax in fig.axes:
        marks = sorted(line.get_xdata()[0] for line in ax.lines if line.get_linestyle() == "--")
        assert marks == [7.4, 8.6]
        releases = sorted(line.get_xdata()[0] for line in ax.lines if line.get_linestyle() == ":")
        assert releases == [14.0, 15.5]
        # the RMS window shaded, from the first to the last tracked tick
        (window,) = ax.patches
        x0, x1 = window.get_x(), window.get_x() + window.get_width()
        assert (x0, x1) == pytest.approx((t[tracked][0], t[tracked][-1]))
        # coinciding curves stay visible: each run drawn thinner than the one before
        widths = [line.get_linewidth() for line in ax.lines if line.get_label() in ("case1", "case3")]
        assert widths[0] > widths[1]
    assert "e = actual − reference" in fig.texts[0].get_text()
    assert [text.get_text() for text in fig.axes[0].texts] == ["RMS case1: 0.050 m\nRMS case3: 0.100 m"]
    with_paper = error_figure(runs, "position", paper={"case1": PAPER_TABLE_II["case1"]})
    assert [text.get_text() for text in with_paper.axes[2].texts] == ["paper case1: 0.110 m"]  # z: no RMS given
    path = save_png(fig, tmp_path / "position.png")
    assert _png_size(path) == (800, 600)
    assert len(error_figure(runs, "arm").axes) == 2


def _write_run(path, controller, x_error_m, grasp_t_s=8.0, rate_hz=100.0, duration_s=20.0, events=(), **modes):
    """A run whose estimate is its reference plus ``x_error_m`` in the tracked window (2 s … 18 s)
    and a large error outside it; steps "takeoff" (0), "goto" (1) and "land" (2); each event is
    written when its instant comes, as the runtime does. ``modes``: ``output_mode``,
    ``joint_mode`` metadata (none by default)."""
    meta = {"controller": controller, "mission": "pick-and-place", "seed": 0, **modes}
    pending = sorted([(2.0, "takeoff_done"), (grasp_t_s, "grasped"), (18.0, "land_started"), *events])
    with FlightLog(path, metadata=meta, start_unix_s=RUN_START_UNIX_S) as log:
        for i in range(int(duration_s * rate_hz)):
            t = i / rate_hz
            while pending and pending[0][0] <= t:
                log.write_event(*pending.pop(0))
            ref_chi = np.array([-0.8 * t / duration_s, 0.0, 1.0, 0.0, 0.0, 0.0, 0.7, 1.2])
            tracked = 2.0 <= t < 18.0
            step_index = 0 if t < 2.0 else 1 if t < 18.0 else 2
            rpy_des = np.array([0.02, -0.01, 0.0])  # the controller's attitude; the mission's roll/pitch is 0
            chi = ref_chi + np.array([x_error_m if tracked else 1.0, 0, 0, 0.02 + math.radians(0.5), -0.01, 0, math.radians(1.5), 0])
            log.write_tick(t, estimate=StateEstimate(t, chi, np.zeros(8)),
                           reference=Reference(t, ref_chi, np.zeros(8), np.zeros(8), step=("takeoff", "goto", "land")[step_index]),
                           control={"rpy_des_rad": rpy_des, "thrust_n": 28.4}, gripper={"band_closed": t >= grasp_t_s},
                           step_index=step_index, tracked=tracked)


def _cut(path, fraction):
    """The first ``fraction`` of the file, as a killed writer or a full disk leaves it."""
    data = path.read_bytes()
    cut = path.with_name(f"cut-{path.name}")
    cut.write_bytes(data[:int(len(data) * fraction)])
    return cut


def test_report_from_a_log_alone_gives_table_summary_and_figures(tmp_path):
    log_path = tmp_path / "adaptive.mcap"
    _write_run(log_path, "adaptive", 0.07)
    report = report_from_log(log_path, tmp_path / "report")
    rms = report.rms["adaptive"]
    assert rms["x_m"] == pytest.approx(0.07, rel=1e-9)  # the take-off and landing errors are left out
    assert rms["alpha1_deg"] == pytest.approx(1.5, rel=1e-9)
    assert rms["roll_deg"] == pytest.approx(0.5, rel=1e-9)  # against φd from /command, not the mission's 0
    assert rms["pitch_deg"] == pytest.approx(0.0, abs=1e-12)
    assert rms["z_m"] == 0.0
    summary = json.loads(report.summary_path.read_text())
    assert summary == report.summary  # report --json returns exactly what report.json holds
    assert summary["partial"] is False and summary["rows"]["adaptive"]["x_m"] == pytest.approx(0.07)
    run = summary["runs"]["adaptive"]
    assert run["grasp_t_s"] == 8.0 and run["truncated"] is False and run["truncation"] is None and run["caveat"] is None
    # no output_mode or joint_mode in the metadata: the shipped attitude and position modes
    assert summary["closed_by"] == {"adaptive": closed_by("attitude", "position")}
    assert "closed by" in report.table
    assert run["tracked_window_s"] == [2.0, pytest.approx(17.99)]
    assert run["log_span_s"] == [0.0, pytest.approx(19.99)] and run["landing_reached"] is True
    assert [(s["index"], s["name"], s["t_s"]) for s in run["steps_reached"]] == [(0, "takeoff", 0.0), (1, "goto", 2.0), (2, "land", 18.0)]
    assert [e["kind"] for e in run["events"]] == ["takeoff_done", "grasped", "land_started"]
    assert "paper asmc" in report.table and report.table_path.read_text() == report.table and "*" not in report.table
    assert report.notice == f"adaptive: {log_path}: whole log, 0.00–19.99 s, 3 mission steps, the last step 2 \"land\"\n"
    assert [p.name for p in report.figures] == ["errors_position.png", "errors_attitude.png", "errors_arm.png",
                                                "tracking_position.png", "tracking_arm.png"]
    assert all(_png_size(p) == (800, 600) for p in report.figures)


def test_the_phases_of_a_flight_come_from_its_events_and_steps(tmp_path):
    """take-off to take-off done, approach, grasp (the step in which the band closed), carry,
    release, landing; each shaded along the top of every figure."""
    steps = [("takeoff", 0.0), ("to pick-up", 2.0), ("grasp swing", 6.0), ("to tray", 8.0), ("release", 14.0),
             ("land", 15.0)]
    events = [(2.0, "takeoff_done"), (7.0, "grasped"), (14.0, "release_start"), (15.0, "land_started")]
    with FlightLog(tmp_path / "run.mcap", metadata={"controller": "adaptive", "mission": "pick-and-place"}) as log:
        for i in range(400):
            t = 0.05 * i
            while events and events[0][0] <= t:
                log.write_event(*events.pop(0))
            index = max(k for k, (_, start) in enumerate(steps) if start <= t)
            chi = np.array([t, 0, 1, 0, 0, 0, 0.5, 1.0])
            log.write_tick(t, estimate=StateEstimate(t, chi + 0.01, np.zeros(8)),
                           reference=Reference(t, chi, np.zeros(8), np.zeros(8), step=steps[index][0]),
                           step_index=index, tracked=2.0 <= t < 15.0)
    record = read_log(tmp_path / "run.mcap")
    assert flight_phases(record) == (("take-off", 0.0, 2.0), ("approach", 2.0, 6.0), ("grasp", 6.0, 8.0),
                                     ("carry", 8.0, 14.0), ("release", 14.0, 15.0), ("landing", 15.0, pytest.approx(19.95)))
    runs = [run_errors(record)]
    fig = tracking_figure(runs, "position")
    x_axis = fig.axes[0]
    assert [t.get_text() for t in x_axis.texts] == ["take-off", "approach", "grasp", "carry", "release", "landing"]
    reference = next(line for line in x_axis.lines if line.get_label() == "reference")
    actual = next(line for line in x_axis.lines if line.get_label() == "adaptive")
    np.testing.assert_allclose(actual.get_ydata() - reference.get_ydata(), 0.01)  # actual − reference, x in metres
    assert len(tracking_figure(runs, "arm").axes) == 2


def test_report_of_two_controllers_prints_the_reduction_where_the_law_closed_the_column(tmp_path):
    _write_run(tmp_path / "a.mcap", "asmc", 0.16, output_mode="torque")
    _write_run(tmp_path / "b.mcap", "adaptive", 0.07, grasp_t_s=8.5, output_mode="torque")
    report = report_from_logs([tmp_path / "a.mcap", tmp_path / "b.mcap"], tmp_path / "out")
    lines = report.table.splitlines()
    line = next(line for line in lines if line.startswith("% reduction, adaptive vs asmc"))
    assert line.split()[-8] == "56.25"
    assert line.split()[-5] == "0.00"  # roll: torque mode, the law's; both runs err by 0.5°
    assert line.split()[-2:] == ["—", "—"]  # the joints: no joint_mode in the metadata, the servos' position loop
    assert next(line for line in lines if line.startswith("closed by")).split()[2:8] == ["law"] * 6
    summary = report.summary
    assert summary["reduction_pct"]["x_m"] == pytest.approx(56.25)
    assert summary["reduction_pct"]["alpha1_deg"] is None and summary["reduction_pct"]["alpha2_deg"] is None
    assert set(summary["reduction_withheld"]) == {"alpha1_deg", "alpha2_deg"}
    assert summary["closed_by"]["adaptive"] == closed_by("torque", "position") == summary["closed_by"]["asmc"]
    assert json.loads(report.summary_path.read_text())["closed_by"] == summary["closed_by"]


def test_a_log_cut_short_is_marked_partial_with_where_it_ends_and_the_steps_it_reaches(tmp_path):
    whole = tmp_path / "adaptive.mcap"
    _write_run(whole, "adaptive", 0.07, duration_s=40.0)  # tracked 2 … 18 s, landing from 18 s
    report = report_from_log(_cut(whole, 0.3), tmp_path / "out")
    run = report.summary["runs"]["adaptive"]
    end_s = run["log_span_s"][1]
    assert 2.0 < end_s < 18.0  # the cut falls inside the tracked window, before landing
    assert report.summary["partial"] is True and run["truncated"] is True and run["landing_reached"] is False
    assert run["truncation"].startswith("cut short: no footer")
    assert run["tracked_window_s"] == [2.0, end_s]
    assert [s["name"] for s in run["steps_reached"]] == ["takeoff", "goto"]
    rows = report.table.splitlines()
    assert any(line.startswith("adaptive *") for line in rows)
    assert f"* adaptive: PARTIAL LOG: it ends at {end_s:.2f} s, in step 1 \"goto\", before landing; RMS over 2.00–{end_s:.2f} s only" in rows
    notice = report.notice.splitlines()
    assert notice[0].startswith(f"adaptive: INCOMPLETE LOG {tmp_path / 'cut-adaptive.mcap'}: cut short")
    assert notice[1] == f"  it ends at t = {end_s:.2f} s, in step 1 \"goto\", before landing: the tracked window ends with the log"
    assert notice[2] == '  steps reached: step 0 "takeoff" 0.00 s, step 1 "goto" 2.00 s'
    assert notice[3].startswith("  events reached: takeoff_done 2.00 s")
    assert json.loads(report.summary_path.read_text()) == report.summary


def test_a_log_damaged_in_the_middle_stops_at_the_damage_and_says_so(tmp_path):
    whole = tmp_path / "adaptive.mcap"
    _write_run(whole, "adaptive", 0.07, duration_s=40.0)
    data = bytearray(whole.read_bytes())
    middle = len(data) // 3
    data[middle:middle + 4096] = bytes(4096)
    damaged = tmp_path / "damaged.mcap"
    damaged.write_bytes(bytes(data))
    run = report_from_log(damaged, tmp_path / "out").summary["runs"]["adaptive"]
    assert run["truncation"].startswith("damaged at byte") and f"of {len(data):,}" in run["truncation"]
    assert run["log_span_s"][1] < 18.0 and run["caveat"].startswith("PARTIAL LOG")


def test_a_partial_row_gets_no_reduction_against_a_whole_one(tmp_path):
    _write_run(tmp_path / "asmc.mcap", "asmc", 0.16, duration_s=40.0)
    _write_run(tmp_path / "adaptive.mcap", "adaptive", 0.07, duration_s=40.0)
    report = report_from_logs([tmp_path / "asmc.mcap", _cut(tmp_path / "adaptive.mcap", 0.3)], tmp_path / "out")
    ours = next(line for line in report.table.splitlines() if line.startswith("% reduction, adaptive vs asmc"))
    assert ours.endswith("  not computed: adaptive marked *")
    assert report.summary["reduction_pct"] == {} and report.summary["runs"]["asmc"]["caveat"] is None


def test_a_grasp_timeout_in_the_log_marks_the_row_as_no_comparison(tmp_path):
    _write_run(tmp_path / "a.mcap", "adaptive", 0.07, events=[(9.0, "grasp_timeout_abort")])
    report = report_from_log(tmp_path / "a.mcap", tmp_path / "out")
    assert f"* adaptive: {NOT_HELD} (grasp_timeout_abort at 9.00 s)" in report.table.splitlines()


def test_a_compare_directory_reports_every_run_one_level_down(tmp_path):
    for controller in ("asmc", "adaptive"):
        (tmp_path / controller).mkdir()
        _write_run(tmp_path / controller / "flight.mcap", controller, 0.1)
    assert find_logs(tmp_path) == [tmp_path / "adaptive" / "flight.mcap", tmp_path / "asmc" / "flight.mcap"]
    assert find_logs(tmp_path / "asmc") == [tmp_path / "asmc" / "flight.mcap"]
    (tmp_path / "empty").mkdir()
    with pytest.raises(LogError, match=f"^{tmp_path / 'empty'}: no flight.mcap in this directory"):
        find_logs(tmp_path / "empty")


def test_a_log_without_ticks_is_a_log_error_naming_the_path(tmp_path):
    FlightLog(tmp_path / "idle.mcap", metadata={"controller": "adaptive"}).close()
    with pytest.raises(LogError, match=f"^{tmp_path / 'idle.mcap'}: no /reference messages, nothing to report"):
        report_from_log(tmp_path / "idle.mcap", tmp_path / "out")


# --- the compare command's rows --------------------------------------------------------------------

def _flight(rms, held=True, outcome="completed", output_mode="attitude", outcome_kind=None, **joint_mode):
    """A flight's summary as runner.fly returns it (``joint_mode`` only when given)."""
    kind = outcome_kind or ("completed" if outcome == "completed" else "grasp_timeout")
    return {"rms": dict(rms), "outcome": outcome, "outcome_kind": kind, "output_mode": output_mode, **joint_mode,
            "grasp": {"triggered": held, "held": held}}


def test_swoop_comparison_shows_table_ii_for_its_case_never_table_is_reductions():
    flights = {"adaptive": _flight(PAPER_TABLE_II["case2"]), "asmc": _flight(PAPER_TABLE_I["asmc"])}
    comparison = controller_comparison("swoop-grasp:case2", flights, grasp_expected=True)
    lines = comparison.table.splitlines()
    paper = next(line for line in lines if line.startswith("% reduction, paper"))
    assert paper.split()[-1] == "mission" and "none: the paper prints no reduction" in paper  # Table II has no ASMC row
    assert not any(line.startswith("% reduction, paper (printed)") for line in lines)
    assert next(line for line in lines if line.startswith("paper case2")).split()[2:] == \
        ["0.080", "0.050", "0.130", "3.84", "2.61", "1.89", "1.53", "1.41"]
    assert not any(line.startswith(("paper asmc", "paper adaptive", "paper case1", "paper case3")) for line in lines)
    assert paper_rows("swoop-grasp:case3") == {"case3": PAPER_TABLE_II["case3"]}
    pick = controller_comparison("pick-and-place", flights, grasp_expected=True).table.splitlines()
    printed = next(line for line in pick if line.startswith("% reduction, paper (printed)"))
    assert printed.split()[-8:] == ["56.2", "28.5", "48.0", "45.5", "52.0", "31.6", "49.3", "48.2"]


def test_a_flight_that_did_not_hold_the_object_is_flagged_and_gets_no_reduction():
    flights = {"adaptive": _flight(PAPER_TABLE_I["adaptive"]), "asmc": _flight(PAPER_TABLE_I["asmc"], held=False)}
    comparison = controller_comparison("pick-and-place", flights, grasp_expected=True)
    lines = comparison.table.splitlines()
    assert next(line for line in lines if line.startswith("asmc")).startswith("asmc *")
    assert next(line for line in lines if line.startswith("adaptive")).split()[1] == "0.070"  # unmarked
    assert f"* asmc: {NOT_HELD}" in lines and NOT_HELD == "not a comparison: flight did not hold the object"
    assert next(line for line in lines if line.startswith("% reduction, adaptive vs asmc")).endswith("not computed: asmc marked *")
    summary = comparison.summary
    assert summary["reduction_pct"] == {}
    assert summary["rows"]["asmc"]["grasp"] == {"triggered": False, "held": False}
    assert summary["rows"]["asmc"]["outcome"] == "completed" and summary["rows"]["asmc"]["caveat"] == NOT_HELD
    assert summary["rows"]["adaptive"]["caveat"] is None and summary["rows"]["adaptive"]["rms"] == PAPER_TABLE_I["adaptive"]
    assert comparison.caveats == {"asmc": NOT_HELD}


def test_flights_that_both_held_compare_and_an_unfinished_one_does_not():
    flights = {c: _flight(PAPER_TABLE_I[c], output_mode="torque", joint_mode="current") for c in ("adaptive", "asmc")}
    held = controller_comparison("pick-and-place", flights, grasp_expected=True)
    assert held.summary["reduction_pct"] == percent_reduction(PAPER_TABLE_I["asmc"], PAPER_TABLE_I["adaptive"])
    assert held.summary["reduction_withheld"] == {}  # the law closed every column
    assert "*" not in held.table
    # a mission with nothing to grasp: not holding is no caveat
    assert controller_comparison("hover", {c: _flight(f["rms"], held=False) for c, f in flights.items()},
                                 grasp_expected=False).summary["reduction_pct"]["x_m"] == pytest.approx(56.25)
    aborted = {**flights, "adaptive": _flight(PAPER_TABLE_I["adaptive"], outcome="aborted: no grasp within the timeout")}
    comparison = controller_comparison("pick-and-place", aborted, grasp_expected=True)
    assert comparison.caveats == {"adaptive": "not a comparison: the flight did not complete (aborted: no grasp within the timeout)"}
    assert comparison.summary["reduction_pct"] == {}


def test_compare_in_attitude_mode_withholds_the_columns_the_autopilot_and_servos_closed():
    flights = {c: _flight(PAPER_TABLE_I[c]) for c in ("adaptive", "asmc")}  # as runner.fly: attitude mode
    comparison = controller_comparison("pick-and-place", flights, grasp_expected=True)
    summary = comparison.summary
    assert summary["closed_by"] == {c: closed_by("attitude", "position") for c in flights}  # no joint_mode: position
    reduction = summary["reduction_pct"]
    assert reduction["x_m"] == pytest.approx(56.25) and reduction["z_m"] == pytest.approx(48.0)
    assert [k for k, v in reduction.items() if v is None] == list(DOF_KEYS[3:])
    assert summary["reduction_withheld"]["pitch_deg"] == "closed by the autopilot under both controllers: not a controller result"
    assert summary["reduction_withheld"]["alpha2_deg"] == "closed by the servo loop under both controllers: not a controller result"
    ours = next(line for line in comparison.table.splitlines() if line.startswith("% reduction, adaptive vs asmc"))
    assert ours.split()[-5:] == ["—"] * 5
    # the arm in current mode: the law's, so compared
    current = {c: _flight(PAPER_TABLE_I[c], joint_mode="current") for c in ("adaptive", "asmc")}
    assert controller_comparison("pick-and-place", current, grasp_expected=True).summary["reduction_pct"]["alpha1_deg"] == \
        pytest.approx(49.36, abs=0.01)
