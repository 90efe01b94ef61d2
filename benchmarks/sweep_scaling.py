"""Sweep throughput against workers, per engine: trials per second and aggregate × real time.

    python benchmarks/sweep_scaling.py [--mission pick-and-place] [--trials 8] [--workers 1,2]
                                       [--engines processes,batched,dask]

Each row is one ``aerograsp sweep`` of the adaptive law over the same trials (seed 0, truth
randomized), timed from the engine's start to the last result (worker start-up included), so
that the rows compare like with like and each engine's per-trial results can be checked against
the first row's: ``exact``, or (the batched engine: its arrays round apart from one trial's
floats in the last bits) every figure equal but the RMS, whose largest relative difference is
shown. ``batch`` is the largest number of trials a worker flew side by side.
"""

from __future__ import annotations

import argparse
import math
import platform
import time

from companion.app.sweep import SweepPlan, engine_for, run_sweep
from companion.config import load_vehicle
from missions import load_mission


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--mission", default="pick-and-place")
    parser.add_argument("--trials", type=int, default=8)
    parser.add_argument("--workers", default="1,2")
    parser.add_argument("--engines", default="processes,batched,dask")
    args = parser.parse_args()
    cfg = load_vehicle()
    plan = SweepPlan(cfg=cfg, mission=load_mission(args.mission, vehicle=cfg), controllers=("adaptive",),
                     trials=args.trials, seed=0)
    print(f"sweep {args.mission}, {args.trials} trials of the adaptive law — {platform.machine()}, "
          f"{platform.python_implementation()} {platform.python_version()}")
    print(f"{'engine':>10} {'workers':>8} {'batch':>6} {'wall (s)':>9} {'trials/s':>9} {'× real time':>12}  "
          "against the first row")
    first = None
    for engine_name in args.engines.split(","):
        for workers in (int(w) for w in args.workers.split(",")):
            t0 = time.perf_counter()
            with engine_for(engine_name, workers, None) as engine:
                batch = max(len(c) for c in engine.chunks(range(args.trials))) if engine_name == "batched" else 1
                result = run_sweep(plan, engine)
            wall = time.perf_counter() - t0
            first = first if first is not None else result["trials"]
            print(f"{engine_name:>10} {workers:>8d} {batch:>6d} {wall:>9.1f} {args.trials / wall:>9.3f} "
                  f"{result['sim_time_s'] / wall:>12.1f}  {agreement(first, result['trials'])}")


def agreement(first: list[dict], trials: list[dict]) -> str:
    """``exact``; else, with every other figure equal, the RMS's largest relative difference."""
    if trials == first:
        return "exact"
    if _without_rms(trials) != _without_rms(first):
        return "DIFFERENT flights"
    worst = max(abs(a["rms"][k] - b["rms"][k]) / abs(b["rms"][k]) for a, b in zip(trials, first)
                for k in b["rms"] if math.isfinite(b["rms"][k]) and b["rms"][k])
    return f"rms within {worst:.0e}"


def _without_rms(records: list[dict]) -> list[dict]:
    return [{k: v for k, v in r.items() if k != "rms"} for r in records]


if __name__ == "__main__":
    main()
