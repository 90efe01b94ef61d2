"""``aerograsp tune``: one gain search, the same for every controller, judged on held-out trials.

The search (Optuna's TPE sampler) moves the factors of the controller's ``search_space``
(declared beside its gains in companion/config.py: what each factor scales, its bounds, all on a
log scale, and the kind of gain it is). Each evaluation flies the same K randomized trials of
``aerograsp sweep`` — the *training* trials, sweep seed S, trials 0…K−1 — with the candidate gains,
and scores them with :func:`objective`. The first evaluation is the base gains (every factor 1:
the vehicle file's, i.e. the printed law's, unless ``--gains`` names others), so the search
starts where they stand.

The study lives in the run directory (SQLite, locked against a second search there), so an
interrupted search resumes where it stopped: the sampler is seeded from the seed and the
evaluations already made, so a resumed search goes on to new points, and the same arguments
give the same search. ``--storage`` names a shared database instead (an RDB URL), so that
several machines can search one study, each running ``aerograsp tune`` with the same arguments;
their samplers then also draw on each process's own entropy and count evaluations still in
flight as middling (Optuna's constant liar), so they do not repeat each other.

The result is judged on *held-out* trials (sweep seed S_h ≠ S, trials 0…H−1; ``aerograsp sweep
--seed S_h`` flies them again) that no evaluation flies: the base gains and the best found are
both flown on them, and those are the figures the README and ``tune.json`` report.
:func:`disjoint_seeds` refuses a held-out set that shares a trial seed with the training set, or
with the training set of the search that found the base gains.
"""

from __future__ import annotations

import math
import os
import time
import warnings
from dataclasses import dataclass
from datetime import date
from pathlib import Path
from typing import Callable, Mapping, Sequence

import numpy as np

from companion.config import VehicleConfig, scaled_gains, with_changes
from companion.core.metrics import DOF_KEYS
from companion.errors import ConfigError, field_error

from .gains import GainSet, gains_file_text
from .report import LAW, closed_by
from .sweep import SweepPlan, contents_sha, run_sweep, software_version, summarize_controller, trial_seed

TUNE_FILE = "tune.json"
TABLE_FILE = "tune_table.txt"
STUDY_FILE = "study.sqlite3"
MAX_BUDGET = 10_000
MAX_TRIALS_PER_EVAL = 10_000
# The objective's secondary units (ASM): an RMS of 1 cm or 1° costs 1; so do 10 % of the
# controlled ticks saturated, and a failsafe landing in 10 % of the trials.
RMS_UNIT = {key: (0.01 if key.endswith("_m") else 1.0) for key in DOF_KEYS}
SATURATION_PER_UNIT = 0.1
FAILSAFE_PER_UNIT = 0.1
NO_SUCCESS_RMS = 1e3  # the RMS part when no trial succeeded: worse than any flown, the penalties still count


def closed_columns(cfg: VehicleConfig) -> tuple[str, ...]:
    """The RMS columns the controller itself closes (``report.closed_by``): x, y, z always; φ, θ, ψ
    in torque mode only (the autopilot's otherwise); α1, α2 with the joints in current mode only
    (the servos' own loops' otherwise)."""
    who = closed_by(cfg.control.output_mode, cfg.joints.mode)
    return tuple(key for key in DOF_KEYS if who[key] == LAW)


def secondary_cost(records: Sequence[Mapping], columns: Sequence[str]) -> float:
    """Weighted RMS (the median over the successful trials, as ``sweep`` reports it, per column in
    RMS_UNIT, averaged over ``columns``) plus the saturation and failsafe penalties; ≥ 0, lower is
    better."""
    medians = [summarize_controller(records)["rms"][key]["median"] / RMS_UNIT[key] for key in columns]
    medians = [m for m in medians if math.isfinite(m)]
    rms = float(np.mean(medians)) if medians else NO_SUCCESS_RMS
    saturated = [r["saturated_fraction"] for r in records if math.isfinite(r.get("saturated_fraction", math.nan))]
    saturation = float(np.mean(saturated)) / SATURATION_PER_UNIT if saturated else 0.0
    failsafes = sum(1 for r in records if r["outcome_kind"] == "failsafe_land") / len(records) / FAILSAFE_PER_UNIT
    return rms + saturation + failsafes


def objective(records: Sequence[Mapping], columns: Sequence[str]) -> float:
    """Success rate first: the secondary cost is squashed into [0, 1/(K+1)), less than one more
    success among K trials is worth, and subtracted. Higher is better."""
    trials = len(records)
    if not trials:
        raise ValueError("an evaluation needs at least one trial")
    success_rate = sum(1 for r in records if r["success"]) / trials
    cost = secondary_cost(records, columns)
    return success_rate - cost / (1.0 + cost) / (trials + 1)


def default_heldout_seed(seed: int) -> int:
    """The held-out trials' sweep seed when none is given: the next one (seeds are 32-bit)."""
    return seed + 1 if seed < 2 ** 32 - 1 else seed - 1


def disjoint_seeds(train: Sequence[int], heldout: Sequence[int]) -> None:
    shared = sorted(set(train) & set(heldout))
    if shared:
        raise ConfigError(f"--heldout-seed: its trials share the trial seed {shared[0]} with the training trials; "
                          "choose another --heldout-seed")


@dataclass(frozen=True)
class TuneSetup:
    """What one search is: it names its study, and a resumed study must match it."""

    controller: str
    cfg: VehicleConfig  # the base gains the factors scale (the vehicle file's, or --gains)
    base_gains: GainSet
    mission: object
    budget: int
    trials_per_eval: int
    seed: int
    heldout_trials: int
    heldout_seed: int
    truth: str = "randomized"

    def __post_init__(self) -> None:
        for flag, value, limit in (("--budget", self.budget, MAX_BUDGET),
                                   ("--trials-per-eval", self.trials_per_eval, MAX_TRIALS_PER_EVAL),
                                   ("--heldout-trials", self.heldout_trials, MAX_TRIALS_PER_EVAL)):
            if not 1 <= value <= limit:
                raise field_error(flag, value, f"must be an integer within [1, {limit}]")
        if self.heldout_seed == self.seed:
            raise field_error("--heldout-seed", self.heldout_seed, "must differ from --seed (the training trials')")
        disjoint_seeds(self.train_seeds, self.heldout_seeds)
        disjoint_seeds(self.base_gains.provenance.get("train_seeds", []), self.heldout_seeds)
        for dim in self.space:  # a base set far from the vehicle file's can put a corner out of range
            for factor in (dim.lo, dim.hi):
                try:
                    scaled_gains(self.gains_section, {dim.name: factor})
                except ConfigError as exc:
                    raise ConfigError(f"--gains {self.base_gains.name}: the search's factor {dim.name} × {factor:g} "
                                      f"leaves the gain's range ({exc}); tune from gains nearer the vehicle file's") from None

    @property
    def gains_section(self):
        return getattr(self.cfg.control, self.controller)

    @property
    def space(self):
        return type(self.gains_section).search_space

    @property
    def train_seeds(self) -> list[int]:
        return [trial_seed(self.seed, k) for k in range(self.trials_per_eval)]

    @property
    def heldout_seeds(self) -> list[int]:
        return [trial_seed(self.heldout_seed, k) for k in range(self.heldout_trials)]

    def identity(self) -> dict:
        """What a resumed study must have been made for: the vehicle (gains included) and the
        mission by their contents, the trials, the search space and the software."""
        contents = contents_sha(self.cfg, self.mission)
        return {"controller": self.controller, "mission": self.mission.id, "trials_per_eval": self.trials_per_eval,
                "seed": self.seed, "truth": self.truth, "vehicle_and_mission": contents,
                "software_version": software_version(), "space": [[d.name, d.field, d.lo, d.hi] for d in self.space]}

    def tuned_cfg(self, factors: Mapping[str, float]) -> VehicleConfig:
        # TPE draws a log-scale factor as exp(log): a bound can come back a rounding past itself
        clamped = {dim.name: min(max(float(factors[dim.name]), dim.lo), dim.hi)
                   for dim in self.space if dim.name in factors}
        gains = scaled_gains(self.gains_section, clamped)
        return with_changes(self.cfg, control=with_changes(self.cfg.control, **{self.controller: gains}))


Evaluate = Callable[[VehicleConfig, int, int], list[dict]]  # (cfg, sweep seed, trials) → the trials' records


def sweep_evaluator(setup: TuneSetup, engine) -> Evaluate:
    """Evaluations through ``aerograsp sweep``'s engine (local processes or Dask)."""
    def evaluate(cfg: VehicleConfig, seed: int, trials: int) -> list[dict]:
        plan = SweepPlan(cfg=cfg, mission=setup.mission, controllers=(setup.controller,), trials=trials, seed=seed,
                         truth=setup.truth)
        return run_sweep(plan, engine)["trials"]
    return evaluate


def _judged(records: Sequence[Mapping], columns: Sequence[str]) -> dict:
    summary = summarize_controller(records)
    return {"trials": summary["trials"], "success": summary["success"], "success_rate": summary["success_rate"],
            "wilson95": summary["wilson95"], "failures": summary["failures"],
            "rms_median": {key: summary["rms"][key]["median"] for key in columns},
            "rms_p95": {key: summary["rms"][key]["p95"] for key in columns},
            "objective": objective(records, columns)}


def public_storage(storage: str) -> str:
    """The storage URL with any password masked, for the JSON and for messages."""
    from sqlalchemy.engine import make_url
    from sqlalchemy.exc import ArgumentError

    try:
        return make_url(storage).render_as_string(hide_password=True)
    except ArgumentError:  # not a URL SQLAlchemy can parse: nothing in it to mask
        return storage


def open_study(setup: TuneSetup, storage: str, shared: bool):
    """The study of ``setup`` in ``storage``, created or resumed (a study made for another setup
    is refused), with its sampler seeded for where the search stands (module docstring), the
    evaluations an interrupted run left unfinished marked failed (unless ``shared``), and the base
    gains queued first unless they have been evaluated or are queued or in flight already."""
    import optuna
    from optuna.trial import TrialState

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    name = f"aerograsp-tune-{setup.controller}-{setup.mission.id}-seed{setup.seed}"
    try:
        study = optuna.create_study(study_name=name, storage=storage, direction="maximize", load_if_exists=True)
    except Exception as exc:  # SQLAlchemy's and the database driver's errors have no common base
        raise ConfigError(f"--storage = {public_storage(storage)!r}: cannot open the study there "
                          f"({type(exc).__name__})") from None
    identity = setup.identity()
    made_for = study.user_attrs.get("setup")
    if made_for is None:
        study.set_user_attr("setup", identity)
    elif made_for != identity:
        changed = sorted(k for k in identity if made_for.get(k) != identity[k])
        raise ConfigError(f"--out/--storage: the study {name!r} there was made for another search (it differs in "
                          f"{', '.join(changed)}); give a new --out, or the arguments it was made with")
    entropy = [setup.seed, len(study.trials)] + ([os.getpid(), time.time_ns()] if shared else [])
    sampler_seed = int(np.random.SeedSequence(entropy).generate_state(1, np.uint32)[0])
    with warnings.catch_warnings():  # constant_liar is marked experimental; it has been in Optuna since 2.8
        warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
        study.sampler = optuna.samplers.TPESampler(seed=sampler_seed, constant_liar=shared,
                                                   n_startup_trials=min(10, max(1, setup.budget // 2)))
    if not shared:  # nobody else works on a study in the run directory: what was running was cut short
        for stale in study.get_trials(deepcopy=False, states=(TrialState.RUNNING,)):
            study.tell(stale.number, state=TrialState.FAIL)
    live = (TrialState.COMPLETE, TrialState.WAITING, TrialState.RUNNING)
    if not any(t.user_attrs.get("base_gains") for t in study.get_trials(deepcopy=False, states=live)):
        study.enqueue_trial({dim.name: 1.0 for dim in setup.space}, user_attrs={"base_gains": True})
    return study


def tune(setup: TuneSetup, evaluate: Evaluate, storage: str, progress: Callable[[int, int, float], None] | None = None,
         shared: bool = False) -> dict:
    """Run the search to ``setup.budget`` finished evaluations, then fly the base and the best
    gains on the held-out trials; the document ``tune.json`` holds. ``shared``: other processes
    may work on the study in ``storage`` now (else what it left running was interrupted)."""
    import optuna
    from optuna.distributions import FloatDistribution
    from optuna.trial import TrialState

    wall0 = time.monotonic()
    columns = closed_columns(setup.cfg)
    study = open_study(setup, storage, shared)
    distributions = {dim.name: FloatDistribution(dim.lo, dim.hi, log=True) for dim in setup.space}

    def finished() -> list:
        return study.get_trials(deepcopy=False, states=(TrialState.COMPLETE,))

    while (done := len(finished())) < setup.budget:
        if progress is not None:
            progress(done, setup.budget, study.best_value if done else math.nan)
        trial = study.ask(distributions)
        judged = _judged(evaluate(setup.tuned_cfg(trial.params), setup.seed, setup.trials_per_eval), columns)
        trial.set_user_attr("train", judged)
        study.tell(trial, judged["objective"])
    done = len(finished())
    if progress is not None:
        progress(done, setup.budget, study.best_value)
    best = study.best_trial
    base = next((t for t in finished() if t.user_attrs.get("base_gains")), None)
    best_factors = {dim.name: float(best.params[dim.name]) for dim in setup.space}
    tuned_cfg = setup.tuned_cfg(best_factors)
    base_heldout = _judged(evaluate(setup.cfg, setup.heldout_seed, setup.heldout_trials), columns)
    tuned_heldout = (base_heldout if tuned_cfg == setup.cfg else  # the base gains won: the same flights
                     _judged(evaluate(tuned_cfg, setup.heldout_seed, setup.heldout_trials), columns))
    tuned_gains = getattr(tuned_cfg.control, setup.controller)
    return {
        "controller": setup.controller, "mission": setup.mission.id, "truth": setup.truth,
        "budget": setup.budget, "evaluations": done, "trials_per_eval": setup.trials_per_eval,
        "seed": setup.seed, "heldout_seed": setup.heldout_seed,
        "train_seeds": setup.train_seeds, "heldout_seeds": setup.heldout_seeds,
        "columns": list(columns), "base_gains": setup.base_gains.as_dict(),
        "space": [{"name": d.name, "kind": d.kind, "field": d.field, "rows": d.rows, "lo": d.lo, "hi": d.hi,
                   "log": True} for d in setup.space],
        "best_params": best_factors, "best_objective": best.value, "best_evaluation": best.number,
        "best_gains": {d.field: getattr(tuned_gains, d.field) for d in setup.space},
        "train": best.user_attrs["train"], "heldout": tuned_heldout,
        "base": {"train": base.user_attrs["train"] if base is not None else None, "heldout": base_heldout},
        "history": [{"evaluation": t.number, "objective": t.value, "params": t.params,
                     "success_rate": t.user_attrs["train"]["success_rate"]} for t in finished()],
        "optuna_version": optuna.__version__, "software_version": software_version(),
        "wall_time_s": time.monotonic() - wall0,
    }


def provenance(result: Mapping) -> dict:
    """What a tuned gains file says about the search that found it."""
    return {"controller": result["controller"], "mission": result["mission"], "truth": result["truth"],
            "budget": result["budget"], "trials_per_eval": result["trials_per_eval"], "seed": result["seed"],
            "heldout_seed": result["heldout_seed"], "train_seeds": result["train_seeds"],
            "heldout_seeds": result["heldout_seeds"], "date": date.today().isoformat(),
            "software_version": result["software_version"], "base_gains": result["base_gains"]["name"],
            "factors": result["best_params"], "objective": result["best_objective"],
            "heldout_success_rate": result["heldout"]["success_rate"]}


def write_tuned_gains(result: Mapping, setup: TuneSetup, path: Path) -> Path:
    gains = getattr(setup.tuned_cfg(result["best_params"]).control, setup.controller)
    path.write_text(gains_file_text(setup.controller, gains, provenance(result)), encoding="utf-8")
    return path


def tune_table(result: Mapping) -> str:
    """The base and the tuned gains, on the training and on the held-out trials."""
    columns = result["columns"]
    head = f"{'gains':<14} {'trials':<10} {'success':>9} {'Wilson 95 %':>14}  " + " ".join(f"{c:>11}" for c in columns)
    lines = [f"tune {result['controller']} on {result['mission']}: {result['evaluations']} evaluations of "
             f"{result['trials_per_eval']} trials; held out: {len(result['heldout_seeds'])} trials (median RMS over "
             "the successful ones)", head, "-" * len(head)]
    base = f"base ({result['base_gains']['name']})" if len(result["base_gains"]["name"]) <= 7 else "base"
    rows = ((base, "train", result["base"]["train"]), (base, "held-out", result["base"]["heldout"]),
            ("tuned", "train", result["train"]), ("tuned", "held-out", result["heldout"]))
    for label, which, judged in rows:
        if judged is None:
            continue
        lo, hi = judged["wilson95"]
        cells = " ".join(f"{judged['rms_median'][c]:>11.3f}" for c in columns)
        lines.append(f"{label:<14} {which:<10} {judged['success']:>4}/{judged['trials']:<4} "
                     f"{100 * lo:>6.1f}–{100 * hi:<5.1f} %  {cells}")
    lines.append("factors: " + ", ".join(f"{k} {v:.3g}" for k, v in result["best_params"].items()))
    return "\n".join(lines) + "\n"


class TuneProgressBar:
    """One tqdm bar over the search's evaluations, with the best objective so far."""

    def __init__(self, controller: str, stream=None):
        import sys

        self._controller = controller
        self._stream = stream or sys.stderr
        self._bar = None

    def __call__(self, done: int, budget: int, best: float) -> None:
        from tqdm import tqdm

        if self._bar is None:
            self._bar = tqdm(total=budget, initial=done, desc=f"{self._controller:>8s}", unit="eval", file=self._stream,
                             mininterval=0.2, dynamic_ncols=False, leave=True)
        if math.isfinite(best):
            self._bar.set_postfix_str(f"best objective {best:.4f}", refresh=False)
        self._bar.update(done - self._bar.n)

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()
