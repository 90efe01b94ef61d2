"""End to end at wall-clock time: the companion app with every real driver — MAVSDK to the PX4
emulator, the NatNet client, the Dynamixel arm and the Jrk spool — against the emulators in their
own process, as `aerograsp run MISSION --backend emulated` flies it: the whole pick-and-place, from
arming through the grasp and the release to a clean disarm."""

import json
import subprocess
import sys
from pathlib import Path

from companion.app.wiring import EMULATOR_LAG_LIMIT_S
from companion.runtime.flightlog import read_log

DATA = Path(__file__).parent.parent / "data"


def test_pick_and_place_grasps_and_releases_through_every_real_driver(tmp_path):
    """`aerograsp run pick-and-place --backend emulated`: the whole scenario 1 at wall clock, with
    the bounds the simulator run meets (tests/integration/test_fly_missions.py)."""
    summary_path = tmp_path / "summary.json"
    run = subprocess.run(
        [sys.executable, "-m", "companion.app.cli", "run", "pick-and-place", "--backend", "emulated",
         "--vehicle", str(DATA / "emulated-vehicle.toml"), "--quiet", "--out", str(tmp_path / "run"),
         "--json", str(summary_path)],
        capture_output=True, text=True, timeout=240)
    assert run.returncode == 0, run.stdout[-2000:] + run.stderr[-2000:]
    s = json.loads(summary_path.read_text())
    rig = s.get("emulator")  # the emulators' report: a world behind the wall clock explains a failure here
    assert s["backend"] == "emulated" and s["outcome"] == "completed", rig
    assert 0.0 <= rig["max_lag_s"] < 5.0 and rig["world_t_s"] > 30.0
    assert rig["behind_wall_clock"] == (rig["max_lag_s"] > EMULATOR_LAG_LIMIT_S)
    g = s["grasp"]
    assert g["triggered"] and g["held"] and 10.5 < g["t_s"] < 13.0 and 30.0 < g["released_t_s"] < 36.0
    # measured: x 0.056 m, y 0.013 m, as on the simulator (0.051, 0.013)
    assert s["rms"]["x_m"] < 0.08 and s["rms"]["y_m"] < 0.08
    record = read_log(s["log"])
    kinds = [e.kind for e in record.events]
    assert kinds.index("armed") < kinds.index("offboard") < kinds.index("takeoff_done") < kinds.index("land_started")
    assert kinds[-1] == "disarmed" and "release_done" in kinds and "failsafe" not in kinds[kinds.index("land_started"):]
    z = record["estimate"]["chi"][:, 2]
    assert z.max() > 0.9 and z[-1] < z[0] + 0.05  # it flew to 1 m and ended on the floor
