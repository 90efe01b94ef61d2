"""``aerograsp tune``: one gain search, the same for every controller, judged on held-out trials.

The search (Optuna's TPE sampler) moves the factors of the controller's ``search_space``
(declared beside its gains in companion/config.py: what each factor scales, its bounds, all on a
log scale, and the kind of gain it is). Each evaluation flies the same K randomized trials of
``aerograsp sweep`` — the *training* trials, sweep seed S, trials 0…K−1 — with the candidate gains,
and scores them with :func:`objective`. The first evaluation is the shipped gains (every factor
1), so the search starts where the printed law stands.

The study lives in the run directory (SQLite), so an interrupted search resumes where it
stopped; ``--storage`` names a shared database instead (an RDB URL), so that several machines
can search one study, each running ``aerograsp tune`` with the same arguments.

The result is judged on *held-out* trials (sweep seed S_h ≠ S, trials 0…H−1) that no evaluation
flies: the shipped gains and the best found are both flown on them, and those are the figures
the README and ``tune.json`` report. :func:`disjoint_seeds` refuses a held-out set that shares a
trial seed with the training set.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from datetime import date
from pathlib import Path
from typing import Callable, Mapping, Sequence

import numpy as np

from companion.config import VehicleConfig, scaled_gains, with_changes
from companion.core.metrics import DOF_KEYS
from companion.errors import ConfigError, field_error

from .gains import GainSet, gains_file_text
from .sweep import SweepPlan, run_sweep, software_version, summarize_controller, trial_seed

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
ATTITUDE_MODE_OPEN = ("roll_deg", "pitch_deg")  # in attitude mode the autopilot closes roll and pitch


def closed_columns(cfg: VehicleConfig) -> tuple[str, ...]:
    """The RMS columns the controller itself closes: all of them in torque mode; in attitude
    mode the autopilot closes roll and pitch."""
    if cfg.control.output_mode == "torque":
        return DOF_KEYS
    return tuple(key for key in DOF_KEYS if key not in ATTITUDE_MODE_OPEN)


def secondary_cost(records: Sequence[Mapping], columns: Sequence[str]) -> float:
    """Weighted RMS (median over the successful trials, per column in RMS_UNIT, averaged over
    ``columns``) plus the saturation and failsafe penalties; ≥ 0, lower is better. With no
    successful trial the RMS part is infinite."""
    successes = [r for r in records if r["success"]]
    if successes:
        rms = np.mean([np.median([r["rms"][key] for r in successes]) / RMS_UNIT[key] for key in columns])
    else:
        rms = math.inf
    saturated = [r["saturated_fraction"] for r in records if math.isfinite(r.get("saturated_fraction", math.nan))]
    saturation = float(np.mean(saturated)) / SATURATION_PER_UNIT if saturated else 0.0
    failsafes = sum(1 for r in records if r["outcome_kind"] == "failsafe_land") / len(records) / FAILSAFE_PER_UNIT
    return float(rms + saturation + failsafes) if math.isfinite(rms) else math.inf


def objective(records: Sequence[Mapping], columns: Sequence[str]) -> float:
    """Success rate first: the secondary cost is squashed into [0, 1/(K+1)), less than one more
    success among K trials is worth, and subtracted. Higher is better."""
    trials = len(records)
    if not trials:
        raise ValueError("an evaluation needs at least one trial")
    success_rate = sum(1 for r in records if r["success"]) / trials
    cost = secondary_cost(records, columns)
    squashed = 1.0 if math.isinf(cost) else cost / (1.0 + cost)
    return success_rate - squashed / (trials + 1)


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
    cfg: VehicleConfig  # the base gains the factors scale (the shipped ones, or --gains)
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
        """What a resumed study must have been made for."""
        return {"controller": self.controller, "mission": self.mission.id, "trials_per_eval": self.trials_per_eval,
                "seed": self.seed, "truth": self.truth, "base_gains": self.base_gains.name,
                "output_mode": self.cfg.control.output_mode,
                "space": [[d.name, d.field, d.lo, d.hi] for d in self.space]}

    def tuned_cfg(self, factors: Mapping[str, float]) -> VehicleConfig:
        gains = scaled_gains(self.gains_section, factors)
        return with_changes(self.cfg, control=with_changes(self.cfg.control, **{self.controller: gains}))


Evaluate = Callable[[VehicleConfig, int, int], list[dict]]  # (cfg, sweep seed, trials) → the trials' records


def sweep_evaluator(setup: TuneSetup, engine) -> Evaluate:
    """Evaluations through ``aerograsp sweep``'s engine (local processes or Dask)."""
    def evaluate(cfg: VehicleConfig, seed: int, trials: int) -> list[dict]:
        plan = SweepPlan(cfg=cfg, mission=setup.mission, controllers=(setup.controller,), trials=trials, seed=seed,
                         truth=setup.truth)
        return run_sweep(plan, engine)["trials"]
    return evaluate


def _rms_medians(summary: Mapping, columns: Sequence[str]) -> dict:
    return {key: summary["rms"][key]["median"] for key in columns}


def _judged(records: Sequence[Mapping], columns: Sequence[str]) -> dict:
    summary = summarize_controller(records)
    return {"trials": summary["trials"], "success": summary["success"], "success_rate": summary["success_rate"],
            "wilson95": summary["wilson95"], "failures": summary["failures"],
            "rms_median": _rms_medians(summary, columns),
            "rms_p95": {key: summary["rms"][key]["p95"] for key in columns},
            "objective": objective(records, columns)}


def open_study(setup: TuneSetup, storage: str):
    """The study of ``setup`` in ``storage``, created or resumed (a study made for another setup
    is refused); its unfinished evaluations from an interrupted run are marked failed."""
    import optuna

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    name = f"aerograsp-tune-{setup.controller}-{setup.mission.id}-seed{setup.seed}"
    sampler = optuna.samplers.TPESampler(seed=setup.seed, n_startup_trials=min(10, max(1, setup.budget // 2)))
    try:
        study = optuna.create_study(study_name=name, storage=storage, sampler=sampler, direction="maximize",
                                    load_if_exists=True)
    except Exception as exc:  # SQLAlchemy's and the database driver's errors have no common base
        raise ConfigError(f"--storage = {storage!r}: cannot open the study there ({type(exc).__name__}: {exc})") from None
    identity = setup.identity()
    made_for = study.user_attrs.get("setup")
    if made_for is None:
        study.set_user_attr("setup", identity)
        study.enqueue_trial({dim.name: 1.0 for dim in setup.space}, user_attrs={"shipped_gains": True})
    elif made_for != identity:
        changed = sorted(k for k in identity if made_for.get(k) != identity[k])
        raise ConfigError(f"--out/--storage: the study {name!r} there was made for another search (it differs in "
                          f"{', '.join(changed)}); give a new --out, or the arguments it was made with")
    return study


def tune(setup: TuneSetup, evaluate: Evaluate, storage: str, progress: Callable[[int, int, float], None] | None = None,
         local_storage: bool = True) -> dict:
    """Run the search to ``setup.budget`` finished evaluations, then fly the shipped and the best
    gains on the held-out trials; the document ``tune.json`` holds."""
    import optuna
    from optuna.distributions import FloatDistribution
    from optuna.trial import TrialState

    wall0 = time.monotonic()
    columns = closed_columns(setup.cfg)
    study = open_study(setup, storage)
    if local_storage:  # nobody else works on a study in the run directory: what was running was interrupted
        for stale in study.get_trials(deepcopy=False, states=(TrialState.RUNNING,)):
            study.tell(stale.number, state=TrialState.FAIL)
    distributions = {dim.name: FloatDistribution(dim.lo, dim.hi, log=True) for dim in setup.space}

    def finished() -> list:
        return study.get_trials(deepcopy=False, states=(TrialState.COMPLETE,))

    while (done := len(finished())) < setup.budget:
        if progress is not None:
            progress(done, setup.budget, study.best_value if done else math.nan)
        trial = study.ask(distributions)
        records = evaluate(setup.tuned_cfg(trial.params), setup.seed, setup.trials_per_eval)
        if sorted(r["seed"] for r in records) != sorted(setup.train_seeds):
            raise AssertionError("an evaluation flew trials other than the training trials")
        judged = _judged(records, columns)
        trial.set_user_attr("train", judged)
        study.tell(trial, judged["objective"])
    done = len(finished())
    if progress is not None:
        progress(done, setup.budget, study.best_value)
    best = study.best_trial
    shipped = next((t for t in finished() if t.user_attrs.get("shipped_gains")), None)
    best_factors = {dim.name: float(best.params[dim.name]) for dim in setup.space}
    heldout = {label: _judged(evaluate(cfg, setup.heldout_seed, setup.heldout_trials), columns)
               for label, cfg in (("shipped", setup.cfg), ("tuned", setup.tuned_cfg(best_factors)))}
    return {
        "controller": setup.controller, "mission": setup.mission.id, "truth": setup.truth,
        "budget": setup.budget, "evaluations": done, "trials_per_eval": setup.trials_per_eval,
        "seed": setup.seed, "heldout_seed": setup.heldout_seed,
        "train_seeds": setup.train_seeds, "heldout_seeds": setup.heldout_seeds,
        "columns": list(columns), "base_gains": setup.base_gains.as_dict(),
        "space": [{"name": d.name, "kind": d.kind, "field": d.field, "rows": d.rows, "lo": d.lo, "hi": d.hi,
                   "log": True} for d in setup.space],
        "best_params": best_factors, "best_objective": best.value, "best_evaluation": best.number,
        "best_gains": {d.field: getattr(getattr(setup.tuned_cfg(best_factors).control, setup.controller), d.field)
                       for d in setup.space},
        "train": best.user_attrs["train"], "heldout": heldout["tuned"],
        "shipped": {"train": shipped.user_attrs["train"] if shipped is not None else None,
                    "heldout": heldout["shipped"]},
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
    """The shipped and the tuned gains, on the training and on the held-out trials."""
    columns = result["columns"]
    head = f"{'gains':<8} {'trials':<10} {'success':>9} {'Wilson 95 %':>14}  " + " ".join(f"{c:>11}" for c in columns)
    lines = [f"tune {result['controller']} on {result['mission']}: {result['evaluations']} evaluations of "
             f"{result['trials_per_eval']} trials; held out: {len(result['heldout_seeds'])} trials (median RMS over "
             "the successful ones)", head, "-" * len(head)]
    rows = (("shipped", "train", result["shipped"]["train"]), ("shipped", "held-out", result["shipped"]["heldout"]),
            ("tuned", "train", result["train"]), ("tuned", "held-out", result["heldout"]))
    for label, which, judged in rows:
        if judged is None:
            continue
        lo, hi = judged["wilson95"]
        cells = " ".join(f"{judged['rms_median'][c]:>11.3f}" for c in columns)
        lines.append(f"{label:<8} {which:<10} {judged['success']:>4}/{judged['trials']:<4} "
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
