"""The truth vehicle: drawn within its tolerances, reproducible, apart from the controllers' model,
and out of the brain's reach."""

from __future__ import annotations

import ast
import dataclasses
from pathlib import Path

import numpy as np
import pytest

from companion.config import load_vehicle
from companion.core.control import make_controller
from companion.errors import ConfigError
from companion.model import ModelParams
from sim.plant import Plant, Scene
from sim.truth import make_truth, nominal_truth, randomized_truth
from sim.world import SimWorld

CFG = load_vehicle()
ROOT = Path(__file__).resolve().parents[2]


def test_nominal_truth_is_the_vehicle_file_exactly():
    truth = nominal_truth(CFG)
    deviation = truth.deviation(CFG)
    assert deviation.pop("hover_thrust_rel") == pytest.approx(0.0, abs=0.002)  # the file's 0.354 is rounded
    assert all(value == 0.0 for value in deviation.values())
    plant = Plant(CFG, Scene(), truth=truth)
    assert plant._params == ModelParams.from_vehicle(CFG, with_payload=False)
    assert plant.rotor_thrust_max_n == (CFG.rotors.thrust_max_n,) * 4


def test_randomized_truth_differs_from_the_controllers_model():
    truth = randomized_truth(CFG, seed=0)
    world = SimWorld(CFG, Scene(), seed=0, truth=truth)
    plant_params = world.plant._params
    nominal = ModelParams.from_vehicle(CFG, with_payload=False)
    for name in ("base_mass_kg", "base_inertia_kgm2", "shoulder_offset_m", "link1_mass_kg", "link1_com_m",
                 "link2_mass_kg", "link2_inertia_kgm2"):
        assert getattr(plant_params, name) != getattr(nominal, name), name
    assert len(set(world.plant.rotor_thrust_max_n)) == 4
    # what the controllers and the autopilot stand-in are built from is the nominal file, untouched
    assert world.cfg is CFG
    controller = make_controller("asmc", world.cfg)
    assert controller.model.params == nominal != plant_params


def test_draws_stay_within_the_tolerances_and_depend_on_the_seed_only():
    tol = CFG.truth
    masses = []
    for seed in range(200):
        truth = randomized_truth(CFG, seed)
        d = truth.deviation(CFG)
        assert abs(d["body_mass_rel"]) <= tol.body_mass_rel
        assert max(abs(d["link1_mass_rel"]), abs(d["link2_mass_rel"])) <= tol.link_mass_rel
        assert d["body_inertia_rel_max"] <= tol.inertia_rel
        assert np.all(np.abs(truth.com_offset_m) <= tol.com_offset_m)
        lo, hi = tol.rotor_time_constant_s
        assert all(lo <= tc <= hi for tc in truth.rotor_time_constant_s)
        scale = np.array(truth.rotor_thrust_scale)
        assert np.all(np.abs(scale - 1.0) <= (1 + tol.hover_thrust_rel) * (1 + tol.rotor_thrust_rel) - 1 + 1e-12)
        assert 0.0 <= truth.servo_backlash_rad <= tol.servo_backlash_rad[1]
        masses.append(truth.vehicle.body.mass_kg)
    # uniform within ±10 %: spread over the whole range
    assert min(masses) < CFG.body.mass_kg * 0.92 and max(masses) > CFG.body.mass_kg * 1.08
    assert randomized_truth(CFG, 7) == randomized_truth(CFG, 7)
    assert randomized_truth(CFG, 7) != randomized_truth(CFG, 8)


def test_the_truth_draw_leaves_the_sensors_streams_unchanged():
    nominal = SimWorld(CFG, Scene(), seed=5, truth=nominal_truth(CFG))
    randomized = SimWorld(CFG, Scene(), seed=5, truth=randomized_truth(CFG, 5))
    np.testing.assert_array_equal(nominal.imu_sensor.gyro_bias_flu_rad_s, randomized.imu_sensor.gyro_bias_flu_rad_s)


def test_a_truth_file_names_true_figures_and_keeps_the_rest_nominal(tmp_path):
    drawn = randomized_truth(CFG, 3)
    path = tmp_path / "truth.toml"
    lines = []
    for key, value in drawn.params().items():
        lines.append(f"{key} = {list(value) if isinstance(value, list) else value!r}")
    path.write_text("\n".join(lines) + "\n")
    loaded = make_truth(str(path), CFG, seed=99)
    assert loaded.kind == "file"
    assert dataclasses.replace(loaded, kind=drawn.kind, seed=drawn.seed) == drawn
    path.write_text("body_mass_kg = 3.1\n")
    partial = make_truth(path, CFG, seed=0)
    assert partial.vehicle.body.mass_kg == 3.1 and partial.vehicle.link1 == CFG.link1


@pytest.mark.parametrize("text, named", [("body_mass_kgs = 3.0\n", "body_mass_kgs"),
                                         ("body_mass_kg = nan\n", "body_mass_kg"),
                                         ("rotor_thrust_scale = [1.0, 1.0]\n", "rotor_thrust_scale"),
                                         ("link2_com_m = 0.5\n", "link2_com_m")])
def test_a_bad_truth_file_is_one_error_naming_the_key(tmp_path, text, named):
    path = tmp_path / "truth.toml"
    path.write_text(text)
    with pytest.raises(ConfigError, match=named):
        make_truth(str(path), CFG, seed=0)


def test_an_empty_truth_choice_is_refused():
    with pytest.raises(ConfigError, match="--truth"):
        make_truth("", CFG, seed=0)


def _imports(path: Path) -> set[str]:
    names = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module)
    return names


def test_no_brain_module_can_reach_the_truth():
    """Only the composition root names the simulator; nothing in companion/ or drivers/ imports
    sim.truth, sim.plant or sim.world, so the estimator, the controllers and safety cannot."""
    for folder in ("companion", "drivers", "missions"):
        for path in sorted((ROOT / folder).rglob("*.py")):
            if path.name == "wiring.py":
                continue
            reached = {name for name in _imports(path) if name == "sim" or name.startswith("sim.")}
            assert not reached, f"{path.relative_to(ROOT)} imports {sorted(reached)}"
