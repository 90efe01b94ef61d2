"""The gain search (companion/app/tune.py) and gain sets (companion/app/gains.py), on a synthetic
evaluator: the search spaces, the objective's order, the held-out seeds it never flies, resuming
a study, and gains files that round-trip and refuse what is wrong in them."""

from __future__ import annotations

import math

import numpy as np
import pytest

from companion.app import gains as gainsets
from companion.app import tune
from companion.app.outputs import directory_lock
from companion.app.sweep import trial_seed
from companion.config import GAIN_KINDS, AdaptiveGains, AsmcGains, PidGains, load_vehicle, scaled_gains
from companion.core.control import make_controller
from companion.core.control.adaptive import PaperAdaptation
from companion.core.metrics import DOF_KEYS
from companion.errors import ConfigError
from companion.types import Chi
from missions import load_mission

CFG = load_vehicle()
MISSION = load_mission("pick-and-place", vehicle=CFG)
SLIDING_LAW_KINDS = {"proportional", "derivative", "adaptive_rate", "leakage", "boundary_layer"}


def record(seed: int, success: bool, rms: float = 0.01, saturated: float = 0.0, kind: str = "completed") -> dict:
    return {"seed": seed, "success": success, "failure": None if success else "not_held", "outcome_kind": kind,
            "saturated_fraction": saturated, "rms": {key: rms if key.endswith("_m") else 100 * rms for key in DOF_KEYS}}


def test_the_paper_law_and_the_asmc_search_the_same_kinds_of_gain_and_the_pid_its_own():
    kinds = {cls: {dim.kind for dim in cls.search_space} for cls in (AdaptiveGains, AsmcGains, PidGains)}
    assert kinds[AdaptiveGains] == kinds[AsmcGains] == SLIDING_LAW_KINDS
    assert kinds[PidGains] == {"proportional", "derivative", "integral"}
    for cls in kinds:
        for dim in cls.search_space:
            assert dim.kind in GAIN_KINDS and dim.lo < 1.0 < dim.hi
    # ε = √δ: the ASMC's boundary layer moves by the square root of the paper law's factors
    (delta,) = (d for d in AdaptiveGains.search_space if d.kind == "boundary_layer")
    (epsilon,) = (d for d in AsmcGains.search_space if d.kind == "boundary_layer")
    assert (epsilon.lo, epsilon.hi) == pytest.approx((math.sqrt(delta.lo), math.sqrt(delta.hi)))


@pytest.mark.parametrize("section", [CFG.control.adaptive, CFG.control.asmc, CFG.control.pid])
def test_every_corner_of_a_search_space_is_a_valid_gain_set(section):
    space = type(section).search_space
    for corner in ("lo", "hi"):
        scaled_gains(section, {dim.name: getattr(dim, corner) for dim in space})  # validated, or raises
    assert scaled_gains(section, {}) == section == scaled_gains(section, {dim.name: 1.0 for dim in space})


def test_a_factor_scales_only_the_rows_it_names():
    gains = scaled_gains(CFG.control.adaptive, {"phi_position": 2.0, "leakage": 0.5})
    shipped = CFG.control.adaptive
    assert gains.phi[:3] == tuple(2.0 * v for v in shipped.phi[:3]) and gains.phi[3:] == shipped.phi[3:]
    assert gains.nu == tuple(0.5 * v for v in shipped.nu) and gains.lam == shipped.lam


@pytest.mark.parametrize("factors, message", [
    ({"kp": 2.0}, "not in the AdaptiveGains search space"),
    ({"leakage": math.nan}, "leakage"),
    ({"leakage": 11.0}, "must be within [0.1, 10]"),
])
def test_a_bad_factor_is_refused_by_name(factors, message):
    with pytest.raises(ConfigError, match=message.replace("[", r"\[").replace("]", r"\]")):
        scaled_gains(CFG.control.adaptive, factors)


def test_the_asmc_factors_move_its_own_sliding_variable_on_x_y_z_only():
    base = make_controller("asmc", CFG)
    asmc = scaled_gains(CFG.control.asmc, {"phi_position": 2.0, "lam_position": 3.0})
    from companion.config import with_changes

    tuned = make_controller("asmc", with_changes(CFG, control=with_changes(CFG.control, asmc=asmc)))
    np.testing.assert_array_equal(tuned._phi[Chi.POS], 2.0 * base._phi[Chi.POS])
    np.testing.assert_array_equal(tuned._lam[Chi.POS], 3.0 * base._lam[Chi.POS])
    np.testing.assert_array_equal(tuned._phi[3:], base._phi[3:])
    paper = make_controller("adaptive", with_changes(CFG, control=with_changes(CFG.control, asmc=asmc)))
    np.testing.assert_array_equal(paper._phi, base._phi)  # the paper law's gains are not the ASMC's


def test_the_adaptation_rate_multiplies_the_growth_of_k_hat_and_one_is_the_printed_law():
    from companion.config import with_changes

    def growth(rate: float) -> np.ndarray:
        law = PaperAdaptation(with_changes(CFG.control.adaptive, adaptation_rate=rate))
        e = np.array([0.3, -0.2, 0.1, 0, 0, 0.05, 0, 0])
        law.update(0.01, np.array(False), e, 0.5 * e, np.array(0.4))
        k = law.update(0.01, np.array(False), e, 0.5 * e, np.array(0.4))[1]
        decayed = np.array(CFG.control.adaptive.k_hat0) * np.exp(-np.array(CFG.control.adaptive.nu) * 0.02)  # two steps
        return np.array([k["k_hat0"], k["k_hat1"], k["k_hat2"]]) - decayed

    np.testing.assert_allclose(growth(2.5), 2.5 * growth(1.0), rtol=1e-12)
    assert CFG.control.adaptive.adaptation_rate == 1.0


def test_one_more_success_outweighs_any_tracking_and_penalty():
    columns = tune.closed_columns(CFG)
    assert columns == ("x_m", "y_m", "z_m")  # attitude mode, joints in position mode: PX4 and the servos close the rest
    sloppy = [record(k, True, rms=0.5, saturated=1.0, kind="completed") for k in range(7)] + [record(7, False)]
    crisp = [record(k, True, rms=0.001) for k in range(6)] + [record(6, False), record(7, False, kind="failsafe_land")]
    assert tune.objective(sloppy, columns) > tune.objective(crisp, columns)
    better = [record(k, True, rms=0.005) for k in range(8)]
    worse = [record(k, True, rms=0.02) for k in range(8)]
    saturating = [record(k, True, rms=0.005, saturated=0.3) for k in range(8)]
    assert tune.objective(better, columns) > tune.objective(worse, columns)
    assert tune.objective(better, columns) > tune.objective(saturating, columns)
    nothing = [record(k, False) for k in range(8)]
    one = [record(0, True, rms=0.5, saturated=1.0)] + [record(k, False) for k in range(1, 8)]
    assert -1 / 9 < tune.objective(nothing, columns) < 0 < tune.objective(one, columns)
    crashing = [record(k, False, kind="failsafe_land") for k in range(8)]
    assert tune.objective(crashing, columns) < tune.objective(nothing, columns)  # the penalties still count


def setup(budget: int = 3, **changes) -> tune.TuneSetup:
    args = dict(controller="adaptive", cfg=CFG, base_gains=gainsets.PAPER_GAINS, mission=MISSION, budget=budget,
                trials_per_eval=4, seed=5, heldout_trials=6, heldout_seed=6)
    args.update(changes)
    return tune.TuneSetup(**args)


class SyntheticFlights:
    """Succeeds where Λ on x, y, z is at least 1.5× the paper's; records every evaluation's seeds."""

    def __init__(self):
        self.calls: list[tuple[int, list[int]]] = []

    def __call__(self, cfg, sweep_seed: int, trials: int) -> list[dict]:
        seeds = [trial_seed(sweep_seed, k) for k in range(trials)]
        self.calls.append((sweep_seed, seeds))
        ratio = cfg.control.adaptive.lam[0] / CFG.control.adaptive.lam[0]
        return [record(s, ratio >= 1.5 or k % 2 == 0, rms=0.01 / ratio) for k, s in enumerate(seeds)]


def test_the_search_never_flies_a_held_out_trial_and_judges_the_result_on_them(tmp_path):
    flights = SyntheticFlights()
    s = setup(budget=4)
    result = tune.tune(s, flights, f"sqlite:///{tmp_path / 'study.sqlite3'}")
    search, judging = flights.calls[:4], flights.calls[4:]
    heldout = set(result["heldout_seeds"])
    assert all(seed == 5 and set(seeds) == set(result["train_seeds"]) for seed, seeds in search)
    assert not any(heldout & set(seeds) for _, seeds in search)
    base_won = result["best_params"] == {dim.name: 1.0 for dim in s.space}
    assert [(seed, set(seeds)) for seed, seeds in judging] == [(6, heldout)] * (1 if base_won else 2)  # base, tuned
    assert len(heldout) == 6 and not heldout & set(result["train_seeds"])
    for key in ("controller", "budget", "train_seeds", "heldout_seeds", "best_params", "train", "heldout"):
        assert key in result
    for judged in (result["train"], result["heldout"], result["base"]["heldout"]):
        assert {"success_rate", "wilson95", "rms_median"} <= judged.keys()
    assert result["history"][0]["params"] == {dim.name: 1.0 for dim in s.space}  # it starts at the base gains
    assert result["base"]["train"]["success_rate"] == 0.5
    assert result["best_objective"] == max(h["objective"] for h in result["history"])


def test_an_interrupted_study_resumes_and_a_different_search_is_refused(tmp_path):
    storage = f"sqlite:///{tmp_path / 'study.sqlite3'}"
    first = SyntheticFlights()
    tune.tune(setup(budget=2), first, storage)
    again = SyntheticFlights()
    result = tune.tune(setup(budget=3), again, storage)
    assert len(again.calls) in (2, 3) and result["evaluations"] == 3  # one more evaluation, then the held-out ones
    assert [h["evaluation"] for h in result["history"]] == [0, 1, 2]
    points = [tuple(h["params"].values()) for h in result["history"]]
    assert len(set(points)) == 3  # the resumed sampler goes on to a new point, not the first one again
    with pytest.raises(ConfigError, match="differs in trials_per_eval"):
        tune.tune(setup(budget=3, trials_per_eval=5), SyntheticFlights(), storage)


def test_held_out_trials_must_be_others_than_the_training_ones():
    with pytest.raises(ConfigError, match="--heldout-seed"):
        setup(heldout_seed=5)
    with pytest.raises(ConfigError, match="share the trial seed 3"):
        tune.disjoint_seeds([1, 2, 3], [4, 3])
    assert tune.default_heldout_seed(2 ** 32 - 1) == 2 ** 32 - 2 and tune.default_heldout_seed(0) == 1


def test_a_tuned_gains_file_round_trips_with_its_provenance(tmp_path):
    s = setup(budget=2)
    result = tune.tune(s, SyntheticFlights(), f"sqlite:///{tmp_path / 'study.sqlite3'}")
    path = tune.write_tuned_gains(result, s, tmp_path / "tuned-adaptive.toml")
    cfg, gain_set = gainsets.apply_gains(CFG, "--gains", str(path))
    assert cfg.control.adaptive == scaled_gains(CFG.control.adaptive, result["best_params"])  # exactly
    assert cfg.control.asmc == CFG.control.asmc and cfg.control.pid == CFG.control.pid
    assert gain_set.controller == "adaptive" and set(gainsets.PROVENANCE_KEYS) <= gain_set.provenance.keys()
    assert gain_set.provenance["heldout_seeds"] == result["heldout_seeds"]
    assert gainsets.apply_gains(CFG, "--gains", "paper") == (CFG, gainsets.PAPER_GAINS)


@pytest.mark.parametrize("text, message", [
    ("[control.adaptive]\nkp = 1.0\n", "control.adaptive.kp: unknown key"),
    ("[control.adaptive]\ndelta = nan\n", "delta"),
    ("[control.adaptive]\ndelta = 0.1\n[control.pid]\njoint_p = 1.0\n", "exactly one table"),
    ("[control.lqr]\nk = 1.0\n", "unknown key"),
    ("[provenance]\ncontroller = \"asmc\"\n[control.adaptive]\ndelta = 0.2\n", "provenance.controller"),
    ("[gains]\n", "unknown key"),
    ("[control.adaptive\n", "not valid TOML"),
    ("[provenance]\ndate = 2026-12-18\n[control.adaptive]\ndelta = 0.2\n", "provenance.date"),
    ("[provenance]\nobjective = nan\n[control.adaptive]\ndelta = 0.2\n", "provenance.objective"),
    ("[control.adaptive]\nphi = [1.0, 1.0]\n", "control.adaptive.phi"),
])
def test_a_bad_gains_file_is_refused_naming_what_is_wrong(tmp_path, text, message):
    path = tmp_path / "gains.toml"
    path.write_text(text)
    with pytest.raises(ConfigError, match=message):
        gainsets.apply_gains(CFG, "--gains", str(path))


@pytest.mark.parametrize("value, message", [("", "must be paper"), ("tuned-lqr", "not a shipped gain set"),
                                            ("no/such/file.toml", "names no gains file")])
def test_a_gain_set_that_does_not_exist_is_refused(value, message):
    with pytest.raises(ConfigError, match=message):
        gainsets.apply_gains(CFG, "--gains", value)


def test_an_evaluation_of_the_base_gains_cut_short_is_queued_again(tmp_path):
    storage = f"sqlite:///{tmp_path / 'study.sqlite3'}"
    study = tune.open_study(setup(budget=2), storage, shared=False)
    from optuna.distributions import FloatDistribution

    cut = study.ask({dim.name: FloatDistribution(dim.lo, dim.hi, log=True) for dim in setup().space})
    assert cut.user_attrs.get("base_gains")  # the process died flying it
    result = tune.tune(setup(budget=2), SyntheticFlights(), storage)
    assert result["history"][0]["params"] == {dim.name: 1.0 for dim in setup().space}
    assert result["base"]["train"]["success_rate"] == 0.5


def test_a_second_search_in_the_same_directory_is_refused(tmp_path):
    with directory_lock("--out", tmp_path):
        with pytest.raises(ConfigError, match="another aerograsp sweep or tune is working there"):
            with directory_lock("--out", tmp_path):
                pass
    with directory_lock("--out", tmp_path):  # released with the first
        pass


def test_a_base_gain_set_must_leave_room_for_the_search_and_keep_its_training_trials_out(tmp_path):
    from companion.config import with_changes

    wide = with_changes(CFG, control=with_changes(CFG.control, adaptive=with_changes(CFG.control.adaptive, delta=2.0)))
    with pytest.raises(ConfigError, match="boundary_layer × 10"):
        setup(cfg=wide)
    earlier = gainsets.GainSet("tuned-adaptive", "adaptive", {"train_seeds": [trial_seed(6, 2)]})
    with pytest.raises(ConfigError, match="share the trial seed"):
        setup(base_gains=earlier)


def test_a_stored_password_is_not_written_out():
    assert "hunter2" not in tune.public_storage("postgresql://lab:hunter2@db.example/optuna")
    assert tune.public_storage("sqlite:///study.sqlite3") == "sqlite:///study.sqlite3"


def test_a_gain_set_replaces_only_its_own_controllers_gains(tmp_path):
    from argparse import Namespace

    from companion.app.runner import gains_of, vehicles_with_gains

    path = tmp_path / "tuned-adaptive.toml"
    path.write_text("[control.adaptive]\nphi = [2.0, 2.0, 2.4, 1.1, 1.1, 1.0, 1.2, 1.2]\n")
    base, vehicles, gain_set = vehicles_with_gains(Namespace(vehicle=None, gains=str(path)), ("adaptive", "asmc"))
    assert vehicles["adaptive"].control.adaptive.phi[0] == 2.0
    assert vehicles["asmc"] is base  # the ASMC shares the vehicle file's Φ, Λ, not the tuned law's
    assert gains_of(gain_set, "asmc") is gainsets.PAPER_GAINS and gains_of(gain_set, "adaptive") is gain_set


def test_a_shared_study_leaves_another_machines_evaluation_running_and_adds_its_own(tmp_path):
    from optuna.distributions import FloatDistribution
    from optuna.trial import TrialState

    storage = f"sqlite:///{tmp_path / 'shared.sqlite3'}"
    elsewhere = tune.open_study(setup(budget=3), storage, shared=True)
    in_flight = elsewhere.ask({dim.name: FloatDistribution(dim.lo, dim.hi, log=True) for dim in setup().space})
    result = tune.tune(setup(budget=3), SyntheticFlights(), storage, shared=True)
    assert elsewhere.trials[in_flight.number].state is TrialState.RUNNING  # not taken for an interrupted one
    assert result["evaluations"] == 3 and in_flight.number not in [h["evaluation"] for h in result["history"]]
