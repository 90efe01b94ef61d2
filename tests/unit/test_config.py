"""The vehicle config is validated once, with errors that name the field, value and limit."""

import math
import re

import pytest

from companion.config import EstimatorConfig, LandingConfig, load_vehicle, parse_vehicle, vehicle_path, with_changes
from companion.errors import ConfigError


def test_shipped_vehicle_loads_with_the_papers_gains():
    cfg = load_vehicle()
    assert cfg.control.adaptive.phi == (1.0, 1.0, 1.2, 1.1, 1.1, 1.0, 1.2, 1.2)
    assert cfg.control.adaptive.lam == (2.0, 2.0, 3.5, 1.5, 1.5, 1.2, 3.0, 3.0)
    assert cfg.control.adaptive.nu == (2.0, 5.0, 5.0)
    assert cfg.total_mass_kg == pytest.approx(2.89)
    assert cfg.payload.mass_kg == 0.2
    assert cfg.estimator == EstimatorConfig()  # the file's [estimator] is the estimator's default tuning
    assert cfg.landing == LandingConfig()


def test_every_number_in_the_shipped_file_says_where_it_comes_from():
    numeric = re.compile(r"^\s*\w+\s*=\s*[\[\-\d]")
    for line in vehicle_path().read_text().splitlines():
        if numeric.match(line) and not line.startswith("version"):
            assert re.search(r"#.*\b(SRC|DER|ASM)\b", line), line


@pytest.mark.parametrize("data, message", [
    ({"body": {"mass_kg": math.nan}}, "body.mass_kg = nan: must be finite"),
    ({"body": {"mass_kg": math.inf}}, "body.mass_kg = inf: must be finite"),
    ({"rotors": {"thrust_max_n": -1.0}}, "rotors.thrust_max_n = -1.0: must be within [1, 200]"),
    ({"rotors": {"thrust_max_nn": 1.0}}, "rotors.thrust_max_nn: unknown key"),
    ({"control": {"output_mode": "rates"}}, "control.output_mode = 'rates': must be one of 'attitude', 'torque'"),
    ({"control": {"adaptive": {"phi": [1.0] * 7}}}, "control.adaptive.phi = [1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0]: must have exactly 8"),
    ({"body": {"mass_kg": "3"}}, "body.mass_kg = '3': must be a number"),
    ({"joints": {"alpha1_limits_rad": [1.0, 0.5]}}, "joints.alpha1_limits_rad"),
    ({"sim": {"physics_rate_hz": 1100.0}}, "must be an integer multiple of loop.rate_hz = 200"),
    ({"safety": {"pose_stale_s": 0.8}}, "safety.pose_lost_s = 0.75: must exceed pose_stale_s"),
    ({"estimator": {"gate_chi2": math.nan}}, "estimator.gate_chi2 = nan: must be finite"),
    ({"estimator": {"pos_noise_m": 0.0}}, "estimator.pos_noise_m = 0.0: must be within [1e-06, 0.1]"),
    ({"estimator": {"reacquire_frames": 1}}, "estimator.reacquire_frames = 1: must be within [2, 1200]"),
    ({"estimator": {"reacquire_frames": 12.0}}, "estimator.reacquire_frames = 12.0: must be an integer"),
])
def test_bad_values_are_rejected_naming_the_field(data, message):
    with pytest.raises(ConfigError) as err:
        parse_vehicle(data)
    assert message in str(err.value)


def test_changes_are_validated_too():
    cfg = load_vehicle()
    with pytest.raises(ConfigError, match="mass_kg"):
        with_changes(cfg.body, mass_kg=math.nan)
    assert with_changes(cfg.body, mass_kg=3.0).mass_kg == 3.0


def test_missing_file_and_bad_toml(tmp_path):
    with pytest.raises(ConfigError, match="no such file"):
        load_vehicle(tmp_path / "none.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[body\nmass_kg = 1")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_vehicle(bad)
