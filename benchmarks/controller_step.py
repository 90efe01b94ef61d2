"""Time per controller step: adaptive, ASMC and PID, in both output modes, for one vehicle and
for a batch of 1000 (per-trial time in brackets).

    python benchmarks/controller_step.py [--repeats N]

The state is a hovering vehicle with small errors that change every step, so the controllers do
their full work (no saturation shortcuts). Times are this process's CPU time per step
(``time.process_time``: on a shared machine, other processes then do not count), the best of
``--repeats`` runs with the median in brackets.
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np

from companion.config import load_vehicle, with_changes
from companion.core.control import CONTROLLERS, make_controller

DT_S = 0.005
BATCH = 1000


def _states(batch_shape: tuple[int, ...], steps: int, rng: np.random.Generator):
    chi_d = np.array([0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.2, 1.9])
    chi = chi_d + rng.normal(0.0, 0.02, batch_shape + (steps, 8))
    dchi = rng.normal(0.0, 0.05, batch_shape + (steps, 8))
    return chi, dchi, chi_d


def time_steps(name: str, mode: str, batch_shape: tuple[int, ...], steps: int, repeats: int) -> tuple[float, float]:
    """(best, median) seconds per ``update`` call."""
    base = load_vehicle()
    cfg = with_changes(base, control=with_changes(base.control, output_mode=mode))
    ctl = make_controller(name, cfg, batch_shape)
    chi, dchi, chi_d = _states(batch_shape, steps, np.random.default_rng(0))
    zero = np.zeros(8)
    runs = []
    t_s = 0.0
    for _ in range(repeats):
        start = time.process_time()
        for k in range(steps):
            ctl.update(t_s, chi[..., k, :], dchi[..., k, :], chi_d, zero, zero)
            t_s += DT_S
        runs.append((time.process_time() - start) / steps)
    return min(runs), statistics.median(runs)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    print(f"{'controller':<10} {'mode':<9} {'single step (median)':>22} {'batch of ' + str(BATCH) + ' (median)':>24} {'per trial':>10}")
    for name in CONTROLLERS:
        for mode in ("attitude", "torque"):
            single, single_med = time_steps(name, mode, (), 400, args.repeats)
            batch, batch_med = time_steps(name, mode, (BATCH,), 20, args.repeats)
            print(f"{name:<10} {mode:<9} {single * 1e6:>9.1f} µs ({single_med * 1e6:>6.1f} µs) "
                  f"{batch * 1e3:>10.2f} ms ({batch_med * 1e3:>6.2f} ms) {batch / BATCH * 1e6:>7.2f} µs")


if __name__ == "__main__":
    main()
