"""A mission flown on many randomized truth vehicles: how often each controller completes and
holds the object, and the median and p95 of each RMS column.

    python benchmarks/truth_seeds.py [--mission pick-and-place] [--controllers adaptive,asmc,pid]
        [--seeds 0-19] [--truth randomized] [--set control.adaptive.nu=0.5,5,5] [--workers 2] [--json FILE]

Each flight is ``aerograsp run MISSION --controller C --seed N --truth T`` (the sim backend, the
whole runtime, lockstep); the seed draws the truth vehicle, the sensors' noise and the wind.
``--set`` changes one field of the vehicle file for every flight (repeatable): the sensitivity of
a gain is measured by flying the same seeds with it changed. The README's tables come from here.
"""

from __future__ import annotations

import argparse
import json
import math
import platform
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

from companion.config import VehicleConfig, load_vehicle, with_changes
from companion.app.report import DOF_KEYS


def _parse_seeds(text: str) -> list[int]:
    seeds = []
    for part in text.split(","):
        lo, sep, hi = part.partition("-")
        seeds.extend(range(int(lo), int(hi) + 1) if sep else [int(lo)])
    return seeds


def apply_settings(cfg: VehicleConfig, settings: list[str]) -> VehicleConfig:
    """``section.sub.field=value`` (numbers, comma lists, true/false, text) applied to ``cfg``."""
    for setting in settings:
        path, _, raw = setting.partition("=")
        keys = path.split(".")
        value: object
        if raw in ("true", "false"):
            value = raw == "true"
        else:
            try:
                numbers = [float(v) for v in raw.split(",")]
                value = tuple(numbers) if "," in raw else numbers[0]
            except ValueError:
                value = raw
        chain = [cfg]
        for key in keys[:-1]:
            chain.append(getattr(chain[-1], key))
        new = with_changes(chain[-1], **{keys[-1]: value})
        for parent, key in zip(reversed(chain[:-1]), reversed(keys[:-1])):
            new = with_changes(parent, **{key: new})
        cfg = new
    return cfg


def fly_one(job: tuple) -> dict:
    from companion.app.runner import fly
    from missions import load_mission

    mission_name, controller, seed, truth, settings, vehicle = job
    cfg = apply_settings(load_vehicle(vehicle), settings)
    mission = load_mission(mission_name, vehicle=cfg)
    with tempfile.TemporaryDirectory() as tmp:
        summary = fly(cfg, mission, controller=controller, seed=seed, out_dir=Path(tmp) / "run", truth=truth)
    return {"controller": controller, "seed": seed, "outcome": summary["outcome"], "held": summary["grasp"]["held"],
            "rms": summary["rms"], "deviation": (summary["truth"] or {}).get("deviation"),
            "wall_time_s": summary["wall_time_s"], "sim_time_s": summary["sim_time_s"]}


def table(flights: list[dict], controllers: list[str]) -> tuple[str, dict]:
    lines = [f"{'controller':<10} {'ok':>6}  " + " ".join(f"{k:>17}" for k in DOF_KEYS)]
    lines.append(f"{'':<10} {'':>6}  " + " ".join(f"{'median / p95':>17}" for _ in DOF_KEYS))
    result = {}
    for controller in controllers:
        mine = [f for f in flights if f["controller"] == controller]
        ok = [f for f in mine if f["outcome"] == "completed" and f["held"]]
        rms = {k: np.array([f["rms"][k] for f in ok if f["rms"][k] is not None and math.isfinite(f["rms"][k])])
               for k in DOF_KEYS}
        stats = {k: {"median": float(np.median(v)) if v.size else math.nan,
                     "p95": float(np.percentile(v, 95)) if v.size else math.nan} for k, v in rms.items()}
        failures: dict[str, int] = {}
        for f in mine:
            if not (f["outcome"] == "completed" and f["held"]):
                kind = f["outcome"] if f["outcome"] != "completed" else "completed without holding"
                failures[kind] = failures.get(kind, 0) + 1
        result[controller] = {"flights": len(mine), "completed_and_held": len(ok), "rms": stats, "failures": failures}
        cells = " ".join(f"{stats[k]['median']:>8.3f} {stats[k]['p95']:>8.3f}" for k in DOF_KEYS)
        lines.append(f"{controller:<10} {len(ok):>3}/{len(mine):<2}  {cells}")
        for kind, n in sorted(failures.items()):
            lines.append(f"{'':<10} {n:>3} × {kind}")
    return "\n".join(lines), result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--mission", default="pick-and-place")
    parser.add_argument("--controllers", default="adaptive,asmc,pid")
    parser.add_argument("--seeds", default="0-19")
    parser.add_argument("--truth", default="randomized")
    parser.add_argument("--vehicle", type=Path)
    parser.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--json", type=Path)
    args = parser.parse_args()
    controllers = [c for c in args.controllers.split(",") if c]
    seeds = _parse_seeds(args.seeds)
    apply_settings(load_vehicle(args.vehicle), args.set)  # a bad setting fails before anything flies
    jobs = [(args.mission, c, s, args.truth, args.set, args.vehicle) for c in controllers for s in seeds]
    wall0 = time.monotonic()
    with ProcessPoolExecutor(max_workers=args.workers) as pool:
        flights = list(pool.map(fly_one, jobs))
    text, result = table(flights, controllers)
    print(f"{args.mission}, truth {args.truth}, seeds {args.seeds}, settings {args.set or 'none'} — "
          f"{platform.machine()}, {platform.python_implementation()} {platform.python_version()}, "
          f"{args.workers} workers, {time.monotonic() - wall0:.0f} s")
    print("completed and held; RMS over the flights that did")
    print(text)
    if args.json:
        args.json.write_text(json.dumps({"mission": args.mission, "truth": args.truth, "seeds": seeds,
                                         "settings": args.set, "controllers": result, "flights": flights}, indent=1))


if __name__ == "__main__":
    main()
