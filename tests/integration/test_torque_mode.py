"""Pick-and-place with every DOF through the law (torque mode), through the full runtime on the
simulator as `aerograsp run pick-and-place --vehicle tests/data/torque-mode.toml` flies it: the
attitude columns are then the law's own loop, not the autopilot's (companion/app/report.py,
``closed_by``). One flight of the paper's law, seed 0; measured values in comments."""

import json
from pathlib import Path

import numpy as np
import pytest

from companion.config import load_vehicle
from companion.runtime.flightlog import read_log
from companion.model import ModelParams, UamModel
from companion.app.report import closed_by
from companion.app.runner import fly
from missions import load_mission

CFG = load_vehicle(Path(__file__).parent.parent / "data" / "torque-mode.toml")
CARRY_ALPHA_RAD = np.radians([45.0, 70.0])  # the arm's pose after the grasp (SRC: scenario 1)


@pytest.fixture(scope="module")
def flight(tmp_path_factory):
    out = tmp_path_factory.mktemp("torque")
    return fly(CFG, load_mission("pick-and-place", vehicle=CFG), backend="sim", controller="adaptive", seed=0, out_dir=out)


def test_torque_mode_flies_pick_and_place_and_its_attitude_columns_are_the_laws(flight):
    assert CFG.control.output_mode == "torque" and CFG.joints.mode == "position"
    assert flight["outcome"] == "completed"
    g = flight["grasp"]
    assert g["triggered"] and g["held"]
    landed = np.array(g["object_landed_enu_m"])
    assert 0.3 < landed[0] < 0.8 and abs(landed[1]) < 0.1  # released over the tray at x = 0.8 m (measured 0.53)
    rms = flight["rms"]
    # against the roll/pitch the law's own attitude rows tracked (measured 0.13°, 1.70°, 0.11°)
    assert rms["roll_deg"] < 1.0 and rms["pitch_deg"] < 3.0 and rms["yaw_deg"] < 1.0
    assert rms["x_m"] < 0.2 and rms["y_m"] < 0.08  # (measured 0.11, 0.01)
    report = json.loads((Path(flight["log"]).parent / "report.json").read_text())
    assert report["closed_by"] == {"adaptive": closed_by("torque", "position")}
    assert report["closed_by"]["adaptive"]["pitch_deg"] == "law"


def test_the_attitude_integrator_takes_up_the_payloads_moment(flight):
    """Departure 6: no nominal model holds the payload; after the grasp the pitch integral grows
    by about the moment the held object adds at the carry pose (measured +0.59 N·m)."""
    record = read_log(flight["log"])
    diagnostics = record["diagnostics"]
    t_s, integral_nm = diagnostics["t_s"], diagnostics["attitude_integral_nm"]
    grasp_s = flight["grasp"]["t_s"]

    def mean_pitch_integral(start_s, end_s):
        return integral_nm[(t_s > start_s) & (t_s < end_s), 1].mean()

    chi = np.array([0.0, 0.0, 1.0, 0.0, 0.0, 0.0, *CARRY_ALPHA_RAD])
    payload_moment_nm = (UamModel(ModelParams.from_vehicle(CFG, with_payload=True)).gravity(chi)
                         - UamModel(ModelParams.from_vehicle(CFG, with_payload=False)).gravity(chi))[4]
    assert payload_moment_nm == pytest.approx(0.56, abs=0.02)
    taken_up = mean_pitch_integral(grasp_s + 4.0, grasp_s + 8.0) - mean_pitch_integral(grasp_s - 2.5, grasp_s - 0.3)
    assert taken_up == pytest.approx(payload_moment_nm, rel=0.4)
