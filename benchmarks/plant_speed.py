"""Plant speed: physics steps per second for one trial, trial-steps per second for batches.

    python benchmarks/plant_speed.py [--repeats N] [--big-batch N]

Cases: hovering in the air (rotors at the hover thrust, wind and gusts on), resting on the floor
(four feet in contact), the band pressing an object (contact, gripper event model and the
grasp: the band-contact geometry runs every step), and the same with each trial of the batch its
own sweep trial (``sim.trials``: true vehicle, draught, gusts, the object's place and mass).
The default vehicle config, 1 kHz physics.
Each figure is the best of ``--repeats`` timed runs: the machine is shared, and interference
only ever slows a run down. Aims: ≥ 20 000 steps/s for one trial,
≥ 1 000 000 trial-steps/s for a batch of 1000 (2-core machine).
"""

from __future__ import annotations

import argparse
import math
import time

import numpy as np

from companion import _uam_dynamics as gen
from companion.config import load_vehicle
from companion.model import ModelParams, UamModel
from companion.types import JointMode
from sim.gripper import SceneObject
from sim.plant import Plant, Scene
from sim.trials import draw_trial, trial_config, trial_scene

BATCH = 1000
CFG = load_vehicle()
HOVER_N = CFG.total_mass_kg * 9.80665 / 4.0
OBJECT = SceneObject(kind="lying", centre_enu_m=(-0.2, 0.0, 0.03), radius_m=0.03, length_m=0.12, mass_kg=0.2)


def _plant(case: str, batch_shape: tuple[int, ...]) -> Plant:
    shape = batch_shape + (4,)
    if case == "hover":
        # the arm hanging straight down keeps the whole COM under the thrust: a true equilibrium
        plant = Plant(CFG, Scene(start_pos_enu_m=(0.0, 0.0, 1.0), start_alpha_rad=(0.0, 0.0)), seed=1,
                      batch_shape=batch_shape)
        plant.set_rotor_thrust_cmd(np.full(shape, HOVER_N))
    elif case == "ground":
        plant = Plant(CFG, Scene(), seed=1, batch_shape=batch_shape)
    elif case == "contact":  # the band on the object
        plant = Plant(CFG, Scene(objects=(OBJECT,)), seed=1, batch_shape=batch_shape)
        plant.set_joint_goal(JointMode.POSITION, np.broadcast_to([0.0, math.pi / 2], batch_shape + (2,)))
    else:  # the band on the object, every trial its own
        scene = Scene(objects=(OBJECT,))
        conds = [draw_trial(CFG, scene, seed) for seed in range(max(1, math.prod(batch_shape)))]
        cfgs, scenes = [trial_config(CFG, c) for c in conds], [trial_scene(scene, c) for c in conds]
        truths = [c.truth for c in conds]
        if batch_shape:
            plant = Plant(cfgs, scenes, seed=np.arange(len(conds)), batch_shape=batch_shape, truth=truths)
        else:
            plant = Plant(cfgs[0], scenes[0], seed=0, truth=truths[0])
        plant.set_joint_goal(JointMode.POSITION, np.broadcast_to([0.0, math.pi / 2], batch_shape + (2,)))
    plant.step(2)
    return plant


def steps_per_s(case: str, batch_shape: tuple[int, ...], steps: int, repeats: int) -> float:
    runs = []
    for _ in range(repeats):
        plant = _plant(case, batch_shape)
        start = time.perf_counter()
        plant.step(steps)
        runs.append(steps / (time.perf_counter() - start))
    return max(runs) * max(1, int(np.prod(batch_shape)))


def model_call_us(batch: int, repeats: int) -> dict[str, float]:
    """Median µs per call of the generated forward dynamics, bias and M."""
    model = UamModel(ModelParams.from_vehicle(CFG, with_payload=True))
    rng = np.random.default_rng(0)
    shape = () if batch == 1 else (batch,)
    chi, dchi, tau = (rng.normal(0.0, 0.3, shape + (8,)) for _ in range(3))
    calls = {"forward_dynamics": lambda: model.forward_dynamics(chi, dchi, tau),
             "bias": lambda: model.bias(chi, dchi), "mass_matrix": lambda: model.mass_matrix(chi)}
    if batch == 1:  # what the plant calls: floats in, a tuple out
        trig = tuple(math.sin(a) if i % 2 == 0 else math.cos(a) for a in (0.1, 0.2, 0.3, 0.4, 1.9) for i in range(2))
        calls["generated, floats"] = lambda: gen.forward_dynamics_body_wrench(trig, [0.1] * 8, [1.0] * 8, model.constants)
    out = {}
    n = 2000 if batch == 1 else 20
    for name, call in calls.items():
        runs = []
        for _ in range(repeats):
            start = time.perf_counter()
            for _ in range(n):
                call()
            runs.append((time.perf_counter() - start) / n)
        out[name] = min(runs) * 1e6
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--big-batch", type=int, default=10000, help="an extra batch size, to show the per-call overhead (0: skip)")
    args = parser.parse_args()
    sizes = [(), (BATCH,)] + ([(args.big_batch,)] if args.big_batch else [])
    print(f"{'case':<22} " + " ".join(f"{('1 trial' if not s else f'batch {s[0]}'):>16}" for s in sizes))
    for case, label in (("hover", "hovering, wind on"), ("ground", "resting on the floor"), ("contact", "band on the object"),
                        ("trials", "... each its own trial")):
        figures = []
        for shape in sizes:
            steps = 2000 if not shape else max(20, 200000 // shape[0])
            figures.append(steps_per_s(case, shape, steps, args.repeats))
        print(f"{label:<22} " + " ".join(f"{f:>16,.0f}" for f in figures))
    print("(steps/s for one trial, trial-steps/s for batches)\n")
    single, batched = model_call_us(1, args.repeats), model_call_us(BATCH, args.repeats)
    print(f"{'model call':<22} {'1 trial':>12} {'batch ' + str(BATCH):>14} {'(per trial)':>12}")
    for name, us in single.items():
        b = batched.get(name)
        tail = f"{b:>11.0f} µs {b / BATCH:>9.2f} µs" if b is not None else ""
        print(f"{name:<22} {us:>9.1f} µs {tail}")


if __name__ == "__main__":
    main()
