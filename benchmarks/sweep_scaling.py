"""Sweep throughput against workers, per engine: trials per second and aggregate × real time.

    python benchmarks/sweep_scaling.py [--mission pick-and-place] [--trials 8] [--workers 1,2] [--engines processes,dask]

Each row is one ``aerograsp sweep`` of the adaptive law over the same trials (seed 0, truth
randomized), timed from the engine's start to the last result (worker start-up included), so
that the rows compare like with like and each engine's per-trial results can be checked equal.
"""

from __future__ import annotations

import argparse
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
    parser.add_argument("--engines", default="processes,dask")
    args = parser.parse_args()
    cfg = load_vehicle()
    plan = SweepPlan(cfg=cfg, mission=load_mission(args.mission, vehicle=cfg), controllers=("adaptive",),
                     trials=args.trials, seed=0)
    print(f"sweep {args.mission}, {args.trials} trials of the adaptive law — {platform.machine()}, "
          f"{platform.python_implementation()} {platform.python_version()}")
    print(f"{'engine':>10} {'workers':>8} {'wall (s)':>9} {'trials/s':>9} {'× real time':>12}  same trials as the first row")
    first = None
    for engine_name in args.engines.split(","):
        for workers in (int(w) for w in args.workers.split(",")):
            t0 = time.perf_counter()
            with engine_for(engine_name, workers, None) as engine:
                result = run_sweep(plan, engine)
            wall = time.perf_counter() - t0
            first = first if first is not None else result["trials"]
            print(f"{engine_name:>10} {workers:>8d} {wall:>9.1f} {args.trials / wall:>9.3f} "
                  f"{result['sim_time_s'] / wall:>12.1f}  {result['trials'] == first}")


if __name__ == "__main__":
    main()
