"""Careless input gets one line naming the field and an exit code, never a traceback, and is
found before anything flies."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import threading
from pathlib import Path

import pytest

from companion.app.cli import EXIT_CODES, main

HOVER = Path(__file__).parent.parent / "data" / "hover.toml"


def one_error_line(capsys, code: int, expected_code: int) -> str:
    out, err = capsys.readouterr()
    lines = err.strip().splitlines()
    assert code == expected_code, err
    assert len(lines) == 1 and "Traceback" not in err, err
    return lines[0]


@pytest.fixture
def in_tmp(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    return tmp_path


def test_a_mission_that_is_not_utf8_or_a_directory(in_tmp, capsys):
    latin1 = in_tmp / "latin1.toml"
    latin1.write_bytes(HOVER.read_bytes() + "# d\xe9part\n".encode("latin-1"))
    line = one_error_line(capsys, main(["run", str(latin1)]), 2)
    assert "latin1.toml" in line and "not UTF-8" in line
    (in_tmp / "somedir").mkdir()
    for name in ("somedir", str(in_tmp / "somedir")):
        line = one_error_line(capsys, main(["validate", name]), 2)
        assert "is a directory" in line
    fifo = in_tmp / "mission.toml"
    os.mkfifo(fifo)  # would block a reader forever
    line = one_error_line(capsys, main(["validate", str(fifo)]), 2)
    assert "not a regular file" in line


@pytest.mark.parametrize("argv, field", [
    (["run", "pick-and-place", "--seed", "-1"], "--seed = -1"),
    (["run", "pick-and-place", "--seed", str(2**32)], "--seed"),
    (["compare", "pick-and-place", "--seed", "-5"], "--seed = -5"),
    (["run", "pick-and-place", "--natnet", "localhost:abc"], "--natnet = 'localhost:abc'"),
    (["run", "pick-and-place", "--backend", "sim", "--mavlink", "udp://:14540"], "--mavlink"),
    (["doctor", "--natnet", "host:1:2:3"], "--natnet"),
    (["logs", "--lines", "0"], "--lines = 0"),
    (["run", "pick-and-place", "--truth", "no-such-truth.toml"], "no-such-truth.toml"),
    (["compare", "pick-and-place", "--truth", ""], "--truth"),
    (["run", "pick-and-place", "--backend", "hardware", "--truth", "nominal"], "--truth = 'nominal'"),
    (["run", "pick-and-place", "--backend", "sim", "--live", "host:port"], "--live = 'host:port'"),
    (["run", "pick-and-place", "--backend", "sim", "--live", "::1:8765"], "IPv6 host goes in brackets"),
    (["run", "pick-and-place", "--trial", "-3"], "--trial = -3"),
    (["run", "pick-and-place", "--trial", "7", "--backend", "emulated"], "--trial = 7"),
    (["run", "pick-and-place", "--trial", "7", "--truth", "my-truth.toml"], "--truth = 'my-truth.toml'"),
    (["sweep", "pick-and-place", "--trials", "0"], "--trials = 0"),
    (["sweep", "pick-and-place", "--workers", "0"], "--workers = 0"),
    (["sweep", "pick-and-place", "--controllers", "adaptive,lqr"], "--controllers = 'adaptive,lqr'"),
    (["sweep", "pick-and-place", "--controllers", "pid,pid"], "--controllers = 'pid,pid'"),
    (["sweep", "pick-and-place", "--dask", "tcp://scheduler.example:8786", "--engine", "processes"], "--dask"),
    (["sweep", "pick-and-place", "--dask", "tcp://scheduler.example"], "--dask = 'tcp://scheduler.example'"),
    (["sweep", "pick-and-place", "--dask", "http://scheduler.example:8786"], "--dask = 'http://scheduler.example:8786'"),
    (["sweep", "pick-and-place", "--seed", "-1"], "--seed = -1"),
    (["sweep", "pick-and-place", "--dask", ""], "--dask = ''"),
    (["sweep", "pick-and-place", "--dask", "tls://scheduler.example:8786"], "--dask = 'tls://scheduler.example:8786'"),
    (["sweep", "pick-and-place", "--dask", "tcp://scheduler.example:8786", "--workers", "2"], "--workers = 2"),
    (["sweep", "pick-and-place", "--workers", "100000"], "--workers = 100000"),
    (["run", "pick-and-place", "--trial", "7", "--seed", "3"], "--seed = 3"),
    (["run", "pick-and-place", "--gains", "nowhere.toml"], "--gains = 'nowhere.toml'"),
    (["compare", "pick-and-place", "--gains", "tuned-lqr"], "--gains = 'tuned-lqr'"),
    (["sweep", "pick-and-place", "--gains", ""], "--gains = ''"),
    (["tune", "adaptive", "--budget", "0"], "--budget = 0"),
    (["tune", "asmc", "--trials-per-eval", "0"], "--trials-per-eval = 0"),
    (["tune", "adaptive", "--heldout-trials", "100001"], "--heldout-trials = 100001"),
    (["tune", "adaptive", "--heldout-seed", "0"], "--heldout-seed = 0"),
    (["tune", "adaptive", "--heldout-seed", "-1"], "--heldout-seed = -1"),
    (["tune", "pid", "--workers", "0"], "--workers = 0"),
    (["tune", "adaptive", "--mission", "nowhere"], "nowhere"),
    (["tune", "adaptive", "--dask", "tcp://scheduler.example:8786", "--engine", "processes"], "--dask"),
])
def test_every_flag_is_checked_on_every_backend(in_tmp, capsys, argv, field):
    line = one_error_line(capsys, main(argv), 2)
    assert field in line
    assert not (in_tmp / "runs").exists()  # refused before a run directory was made


def test_a_truth_file_with_a_bad_figure_is_one_line_before_anything_flies(in_tmp, capsys):
    bad = in_tmp / "truth.toml"
    bad.write_text("body_mass_kg = -1.0\n")
    line = one_error_line(capsys, main(["run", "pick-and-place", "--backend", "sim", "--truth", str(bad)]), 2)
    assert "body_mass_kg = -1.0" in line and "[0.1, 50]" in line
    assert not (in_tmp / "runs").exists()


def test_output_paths_are_checked_before_anything_flies(in_tmp, capsys):
    afile = in_tmp / "afile"
    afile.write_text("x")
    cases = [(["--out", str(afile)], "exists and is not a directory"),
             (["--out", str(afile / "below")], "is a file, not a directory"),
             (["--out", "/proc/aerograsp-run"], "cannot write there"),
             (["--json", "/proc/x.json"], "cannot write there"),
             (["--json", str(in_tmp / "missing-dir" / "s.json")], "does not exist"),
             (["--json", str(in_tmp)], "is a directory")]
    for extra, reason in cases:
        line = one_error_line(capsys, main(["run", "pick-and-place", *extra]), 2)
        assert extra[0] in line and reason in line
        assert not (in_tmp / "runs").exists()  # found before the flight, not after it
    assert afile.read_text() == "x"


def test_json_dash_is_standard_output_alone(in_tmp, capsys):
    code = main(["run", str(HOVER), "--out", str(in_tmp / "run"), "--json", "-"])
    out, err = capsys.readouterr()
    assert code == 0
    summary = json.loads(out)  # nothing but the JSON on stdout: progress and table went to stderr
    assert summary["outcome"] == "completed" and "outcome: completed" in err and "position error" in err
    assert not (in_tmp / "-").exists()
    code = main(["doctor", "--json", "-", "--dynamixel", str(in_tmp / "none"), "--jrk", str(in_tmp / "none")])
    out, err = capsys.readouterr()
    assert code == 3 and set(json.loads(out)) == {"dynamixel", "jrk", "autopilot", "natnet"}
    assert not (in_tmp / "-").exists()


class FakeDaemon:
    """A control socket that answers every request ok and remembers them."""

    def __init__(self, path: Path):
        self.requests: list[dict] = []
        self._server = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        self._server.bind(str(path))
        self._server.listen()
        self._thread = threading.Thread(target=self._serve, daemon=True)
        self._thread.start()

    def _serve(self) -> None:
        while True:
            try:
                conn, _ = self._server.accept()
            except OSError:
                return
            with conn:
                self.requests.append(json.loads(conn.recv(65536).decode()))
                conn.sendall(b'{"ok": true, "message": "ok"}\n')

    def close(self) -> None:
        self._server.close()


def test_kill_without_a_terminal_asks_nothing_and_sends_nothing(in_tmp, capsys, monkeypatch):
    path = in_tmp / "control.sock"
    line = one_error_line(capsys, main(["kill", "--socket", str(path)]), 7)  # no daemon: said before asking
    assert "no daemon" in line
    daemon = FakeDaemon(path)
    try:
        monkeypatch.setattr(sys, "stdin", open(os.devnull))
        line = one_error_line(capsys, main(["kill", "--socket", str(path)]), 2)
        assert "--yes" in line
        assert [r["cmd"] for r in daemon.requests] == ["status"]  # no kill went out
    finally:
        daemon.close()


def test_mavsdk_lines_go_through_python_logging_not_straight_to_the_terminal():
    probe = ("import asyncio, logging\n"
             "logging.basicConfig(level=logging.INFO, format='LOGGED %(name)s %(message)s')\n"
             "from drivers.mavsdk_link import route_mavsdk_log\n"
             "from mavsdk.asyncio import ComponentType, Configuration, Mavsdk\n"
             "async def main():\n"
             "    route_mavsdk_log()\n"
             "    Mavsdk(Configuration.create_with_component_type(ComponentType.COMPANION_COMPUTER))\n"
             "    await asyncio.sleep(0.2)\n"
             "asyncio.run(main())\n")
    done = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    assert "LOGGED mavsdk MAVSDK version" in done.stderr
    assert "|Info" not in done.stdout + done.stderr and "\x1b[" not in done.stdout + done.stderr


def test_the_readme_lists_every_exit_code_the_cli_uses():
    import companion.app.control_socket  # noqa: F401  (defines the daemon's error types)
    from companion.errors import AerograspError

    def all_subclasses(cls):
        for sub in cls.__subclasses__():
            yield sub
            yield from all_subclasses(sub)

    assert {cls.exit_code for cls in all_subclasses(AerograspError)} <= set(EXIT_CODES)
    readme = (Path(__file__).parents[2] / "README.md").read_text(encoding="utf-8")
    for code in EXIT_CODES:
        assert f"| {code} |" in readme
