"""Wall time against simulated time of whole missions through the full runtime in lockstep.

    python benchmarks/mission_speed.py [--mission pick-and-place] [--repeats 3]

Flies the mission on the ``sim`` backend exactly as ``aerograsp run`` does (the flight session
and its core at 200 Hz: estimator, safety, controller; 1 kHz plant, flight log), without writing figures, and prints
the real-time factor (simulated seconds per wall second) per run and the best of the repeats.
"""

from __future__ import annotations

import argparse
import asyncio
import platform
import tempfile
import time
from pathlib import Path

from companion.runtime.session import FlightSession
from companion.config import load_vehicle
from companion.runtime.flightlog import FlightLog
from companion.app.wiring import sim_backend
from missions import load_mission


def fly_once(cfg, mission, seed: int, log_dir: Path) -> tuple[float, float, str]:
    backend = sim_backend(cfg, mission, seed)
    log = FlightLog(log_dir / f"seed{seed}.mcap", metadata={"mission": mission.id, "controller": "adaptive"})
    session = FlightSession(cfg, mission, backend.ports, log=log, truth=backend.truth)
    t0 = time.perf_counter()
    result = asyncio.run(session.run())
    return time.perf_counter() - t0, result.sim_time_s, result.outcome


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--mission", default="pick-and-place")
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    cfg = load_vehicle()
    mission = load_mission(args.mission, vehicle=cfg)
    print(f"{args.mission} through the full runtime, lockstep sim backend — {platform.machine()}, "
          f"{platform.python_implementation()} {platform.python_version()}")
    print(f"{'run':>4} {'sim time (s)':>13} {'wall time (s)':>14} {'× real time':>12}  outcome")
    best = 0.0
    with tempfile.TemporaryDirectory() as tmp:
        for k in range(args.repeats):
            wall, sim, outcome = fly_once(cfg, mission, k, Path(tmp))
            best = max(best, sim / wall)
            print(f"{k:>4} {sim:>13.1f} {wall:>14.2f} {sim / wall:>12.1f}  {outcome}")
    print(f"best: {best:.1f}× real time (aim ≥ 20×)")


if __name__ == "__main__":
    main()
