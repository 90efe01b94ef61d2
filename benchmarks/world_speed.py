"""The simulated world's speed: one trial's world against a world of a batch of trials.

    python benchmarks/world_speed.py [--sizes 1,10,100,1000] [--seconds S] [--repeats N]

Each trial is armed and in offboard, streaming a level attitude setpoint at the vehicle's hover
thrust at 100 Hz with its mocap frames forwarded, as a companion would; it flies its own
randomized trial (``sim.trials``: true vehicle, draught, gusts, mocap latency). A size of 1 is a
world without a batch; larger sizes are one world of that many trials. The figure is simulated
trial-seconds per wall-clock second (best of ``--repeats``), and per trial against one world.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from companion import frames
from companion.config import load_vehicle
from companion.types import AttitudeSetpoint, FlightMode
from sim.plant import Scene
from sim.trials import draw_trial, trial_world, trials_world
from sim.world import SimWorld

CFG = load_vehicle()
TICK_S = 0.01


def _world(size: int):
    conds = [draw_trial(CFG, Scene(), seed) for seed in range(size)]
    return trial_world(CFG, Scene(), conds[0]) if size == 1 else trials_world(CFG, Scene(), conds)


def _lanes(world: SimWorld):
    return [world.lane()] if not world.batch_shape else [world.lane(k) for k in range(world.batch_shape[0])]


def trial_seconds_per_s(size: int, seconds: float, repeats: int) -> float:
    level = AttitudeSetpoint(frames.euler_zyx_to_quat(np.zeros(3)), CFG.control.hover_thrust_norm)
    best = 0.0
    for _ in range(repeats):
        world = _world(size)
        lanes = _lanes(world)
        t = 0.0
        for k in range(1, 51):  # poses flowing, then armed and in offboard
            t = k * TICK_S
            world.step_to(t)
            for lane in lanes:
                pose = lane.mocap()
                if pose is not None:
                    lane.commander.external_pose(pose)
                if k == 40:
                    lane.commander.arm()
                if k >= 40:
                    lane.commander.offboard_setpoint(level)
                if k == 45:
                    lane.commander.set_mode(FlightMode.OFFBOARD)
        start = time.perf_counter()
        for k in range(1, int(round(seconds / TICK_S)) + 1):
            world.step_to(t + k * TICK_S)
            for lane in lanes:
                pose = lane.mocap()
                if pose is not None:
                    lane.commander.external_pose(pose)
                lane.commander.offboard_setpoint(level)
        best = max(best, size * seconds / (time.perf_counter() - start))
    return best


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", default="1,10,100,1000")
    parser.add_argument("--seconds", type=float, default=2.0)
    parser.add_argument("--repeats", type=int, default=2)
    args = parser.parse_args()
    sizes = [int(v) for v in args.sizes.split(",")]
    print(f"{'trials':>8} {'trial-s per s':>14} {'× one world':>12}")
    single = None
    for size in sizes:
        rate = trial_seconds_per_s(size, args.seconds, args.repeats)
        single = rate if size == 1 else single
        ratio = f"{rate / single:>12.1f}" if single else f"{'':>12}"
        print(f"{size:>8} {rate:>14.2f} {ratio}")


if __name__ == "__main__":
    main()
