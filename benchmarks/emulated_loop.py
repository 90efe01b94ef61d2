"""Overruns of the real-time loop on the emulated backend: the real drivers against the emulators.

    python benchmarks/emulated_loop.py [--mission pick-and-place] [--repeats 3] [--controller adaptive]

Flies the mission through the emulated backend as ``aerograsp run MISSION --backend emulated``
does (the emulators, and the plant behind them, in their own process; MAVSDK, NatNet, Dynamixel
and Jrk drivers in this one), on the shipped vehicle as its own truth (nominal), and prints, per flight, the loop's ticks and overruns (a tick that ends past the next deadline),
the share of overruns (aim ≤ 1 %), the tick's own duration (median, p99, max), how late the
ticks started (p99, max), so that an overrun can be told apart: a long tick, or a late wake-up,
and how far the emulated vehicle's world fell behind the wall clock (the rig's lag: on a host too
slow for the emulators the companion is fed old states, whatever its own loop does).
"""

from __future__ import annotations

import argparse
import asyncio
import math
import platform
import tempfile
from pathlib import Path

import numpy as np

from companion.app.wiring import emulated_backend
from companion.config import load_vehicle
from companion.runtime.flightlog import FlightLog
from companion.runtime.logview import LogScene
from companion.runtime.session import FlightSession
from missions import load_mission


class TimedSession(FlightSession):
    """A flight session that keeps each tick's start lateness and duration on the session's clock."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.lateness_s: list[float] = []
        self.duration_s: list[float] = []

    async def _tick(self, t_s: float, k: int) -> bool:
        if k == 0:  # the loop's origin, to the microseconds between its start and its first tick
            self._t0_s = t_s
        self.lateness_s.append(t_s - (self._t0_s + k * self.loop.period_s))
        running = await super()._tick(t_s, k)
        self.duration_s.append(self.ports.clock.now_s() - t_s)
        return running


def fly_emulated(cfg, mission, seed: int, controller: str, log_path: Path):
    with emulated_backend(cfg, mission, seed) as backend:
        log = FlightLog(log_path, metadata={"mission": mission.id, "controller": controller},
                        scene=LogScene.of(cfg, mission))
        try:
            session = TimedSession(cfg, mission, backend.ports, controller=controller, log=log)
        except BaseException:  # the session closes its log once it runs
            log.close()
            raise
        result = asyncio.run(session.run())
        rig = backend.rig_report()
    return result, np.asarray(session.lateness_s), np.asarray(session.duration_s), rig


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--mission", default="pick-and-place")
    parser.add_argument("--controller", default="adaptive")
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    cfg = load_vehicle()
    mission = load_mission(args.mission, vehicle=cfg)
    print(f"{args.mission} on the emulated backend, {cfg.loop.rate_hz:g} Hz — {platform.machine()}, "
          f"{platform.python_implementation()} {platform.python_version()}")
    print(f"{'seed':>4} {'ticks':>6} {'overruns':>9} {'share':>7} {'tick p50/p99/max (ms)':>24} "
          f"{'late p99/max (ms)':>18} {'rig lag (ms)':>12}  outcome")
    worst = 0.0
    with tempfile.TemporaryDirectory() as tmp:
        for seed in range(args.repeats):
            result, late, took, rig = fly_emulated(cfg, mission, seed, args.controller, Path(tmp) / f"seed{seed}.mcap")
            loop = result.loop
            share = loop.overruns / max(loop.ticks, 1)
            worst = max(worst, share)
            ms = 1e3
            print(f"{seed:>4} {loop.ticks:>6} {loop.overruns:>9} {share:>7.2%} "
                  f"{np.median(took) * ms:>8.2f} /{np.percentile(took, 99) * ms:>6.2f} /{took.max() * ms:>6.1f} "
                  f"{np.percentile(late, 99) * ms:>9.2f} /{late.max() * ms:>6.1f} "
                  f"{(rig['max_lag_s'] * ms if rig else math.nan):>12.0f}  {result.outcome}")
    print(f"worst share of overruns: {worst:.2%} (aim ≤ 1 %)")


if __name__ == "__main__":
    main()
