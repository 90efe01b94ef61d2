"""The emulated backend's report of its own lag: a world that fell behind the wall clock is named
in the summary and in `run`'s output, so that a failure the test host caused is not taken for the
controller's."""

import json

from companion.app.runner import _print_summary
from companion.app.wiring import EMULATOR_LAG_LIMIT_S, Backend, _read_status
from companion.core.metrics import DOF_KEYS


def _backend(report):
    return Backend("emulated", ports=None, rig_status=lambda: report)


def test_a_world_past_the_limit_is_behind_the_wall_clock_and_one_within_it_is_not():
    behind = _backend({"world_t_s": 41.0, "max_lag_s": EMULATOR_LAG_LIMIT_S + 0.001, "max_lag_world_t_s": 11.3})
    kept_up = _backend({"world_t_s": 41.0, "max_lag_s": EMULATOR_LAG_LIMIT_S, "max_lag_world_t_s": 2.0})
    assert behind.rig_report()["behind_wall_clock"] is True
    assert kept_up.rig_report()["behind_wall_clock"] is False
    assert _backend(None).rig_report() is None  # no report written yet
    assert Backend("sim", ports=None).rig_report() is None  # the simulator keeps no wall clock


def test_a_status_file_not_yet_written_cut_short_or_of_another_shape_reads_as_no_report(tmp_path):
    path = tmp_path / "status.json"
    assert _read_status(path) is None
    for text in ('{"max_lag_s": 0.0', "[0.1]", '{"world_t_s": 3.0}', '{"max_lag_s": "0.1"}', '{"max_lag_s": NaN}',
                 '{"max_lag_s": 0.1, "max_lag_world_t_s": "late"}'):
        path.write_text(text, encoding="utf-8")
        assert _read_status(path) is None, text
    path.write_text(json.dumps({"world_t_s": 3.0, "max_lag_s": 0.01, "max_lag_world_t_s": 1.0}), encoding="utf-8")
    assert _read_status(path)["max_lag_s"] == 0.01


def _summary(rig):
    summary = {"controller": "adaptive", "mission": "hover", "rms": dict.fromkeys(DOF_KEYS, 0.01), "sim_time_s": 7.0, "wall_time_s": 7.2,
               "outcome": "completed", "log": "run/flight.mcap",
               "grasp": {"triggered": False, "t_s": None, "released_t_s": None},
               "loop": {"rate_hz": 200.0, "ticks": 1400, "overruns": 3}, "output_mode": "attitude",
               "joint_mode": "position"}
    if rig is not None:
        summary["emulator"] = rig
    return summary


def test_run_says_when_the_host_was_too_slow_for_the_emulated_vehicle(capsys):
    _print_summary(_summary({"world_t_s": 41.0, "max_lag_s": 0.27, "max_lag_world_t_s": 11.3, "behind_wall_clock": True}))
    out = capsys.readouterr().out
    assert "fell 270 ms behind the wall clock (at the emulated world's t = 11.3 s)" in out and "timing is the host's" in out
    _print_summary(_summary({"world_t_s": 41.0, "max_lag_s": 0.27, "max_lag_world_t_s": None, "behind_wall_clock": True}))
    assert "fell 270 ms behind the wall clock (at an unknown time)" in capsys.readouterr().out
    for rig in ({"world_t_s": 41.0, "max_lag_s": 0.004, "max_lag_world_t_s": 0.1, "behind_wall_clock": False}, None):
        _print_summary(_summary(rig))
        assert "behind the wall clock" not in capsys.readouterr().out
