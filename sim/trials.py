"""Randomized trials: what differs between two flights of one mission in a sweep.

A trial is one seed. :func:`draw_trial` turns it into :class:`TrialConditions` — the true vehicle,
where each object really lies and what it weighs, the draught and its gusts, the mocap latency
and a few mocap dropouts — and :func:`trial_world` builds the :class:`~sim.world.SimWorld` that
flies them. The companion keeps its nominal vehicle file and its mission: it believes the object is
where the mission says and weighs what the vehicle file's payload says. Everything comes from the
trial's seed alone, so trial k of a sweep is the same flight on every engine, on every machine,
and alone through ``aerograsp run --trial SEED`` (``companion/app/sweep.py`` derives trial k's seed
from the sweep's).

The ranges are the sweep's (each ASM: what a lab bench plausibly varies between two attempts),
uniform unless said:

==================  ===========================================================================
object offset       ±40 mm along the band's long axis and ±40 mm across it (the gripper's 80 mm
                    tolerance, SRC, is the along-band span)
payload             0.1–0.4 kg per object
draught             a steady horizontal force of 0–0.5 N from any heading
gusts               standard deviation 0–0.3 N per axis (time constant as the vehicle file's)
mocap latency       5–20 ms
mocap dropouts      0–3 windows of 0.1–0.5 s each, starting anywhere in the mission's nominal span
                    (timed from the vehicle's arming, when the mission starts)
==================  ===========================================================================
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np

from companion.config import VehicleConfig, with_changes
from companion.errors import field_error
from companion.validation import finite_float

from .plant import Scene
from .truth import TruthVehicle, make_truth
from .world import SimWorld

OBJECT_OFFSET_M = 0.040  # ASM, both axes
PAYLOAD_KG = (0.1, 0.4)  # ASM
DRAUGHT_N = (0.0, 0.5)  # ASM: magnitude of the steady horizontal force
GUST_STD_N = (0.0, 0.3)  # ASM
MOCAP_LATENCY_S = (0.005, 0.020)  # ASM
MOCAP_DROPOUTS = (0, 3)  # ASM: how many windows, inclusive
MOCAP_DROPOUT_S = (0.1, 0.5)  # ASM: each window's length
_CONDITIONS_STREAM = 0x7452  # the draws' generator is seeded with (this, trial seed); the truth has its own stream


@dataclass(frozen=True)
class TrialConditions:
    """One trial's draws. Offsets are per scene object, (along the band, across it) in metres."""

    seed: int
    truth: TruthVehicle
    object_offsets_m: tuple[tuple[float, float], ...]
    payload_kg: tuple[float, ...]
    draught_n: tuple[float, float, float]  # world ENU
    gust_std_n: float
    mocap_latency_s: float
    dropouts_s: tuple[tuple[float, float], ...]  # (start, end) of each window, seconds after arming

    def summary(self, nominal: VehicleConfig) -> dict[str, Any]:
        """The JSON a sweep keeps of the trial: every draw, and the truth's deviation from ``nominal``."""
        return {"seed": self.seed, "kind": self.truth.kind, "deviation": self.truth.deviation(nominal),
                "object_offset_along_across_mm": [[round(1000.0 * v, 2) for v in pair] for pair in self.object_offsets_m],
                "payload_kg": [round(m, 4) for m in self.payload_kg],
                "draught_n": [round(v, 4) for v in self.draught_n], "gust_std_n": round(self.gust_std_n, 4),
                "mocap_latency_ms": round(1000.0 * self.mocap_latency_s, 2),
                "mocap_dropouts_s": [[round(a, 3), round(b, 3)] for a, b in self.dropouts_s]}


def _band_axes(scene: Scene) -> tuple[np.ndarray, np.ndarray]:
    """Horizontal unit vectors along and across the band's long axis, which is the base's y axis
    (sim/plant.py, the band frame), so it turns with the vehicle's heading alone."""
    yaw = scene.start_yaw_rad
    return np.array([-math.sin(yaw), math.cos(yaw)]), np.array([math.cos(yaw), math.sin(yaw)])


def draw_trial(cfg: VehicleConfig, scene: Scene, seed: int, truth: str = "randomized",
               window_s: tuple[float, float] = (0.0, 40.0)) -> TrialConditions:
    """Trial ``seed``'s conditions; ``truth`` is the kind of true vehicle (randomized from the
    same seed, or nominal), ``window_s`` the times after arming the mocap dropouts may start in."""
    if truth not in ("randomized", "nominal"):
        raise field_error("--truth", truth, "must be randomized or nominal in a sweep")
    t0 = finite_float("window_s[0]", window_s[0], 0.0)
    t1 = finite_float("window_s[1]", window_s[1], t0)
    rng = np.random.default_rng([_CONDITIONS_STREAM, int(seed)])
    offsets = tuple(tuple(float(v) for v in rng.uniform(-OBJECT_OFFSET_M, OBJECT_OFFSET_M, 2)) for _ in scene.objects)
    payload = tuple(float(rng.uniform(*PAYLOAD_KG)) for _ in scene.objects)
    magnitude, heading = rng.uniform(*DRAUGHT_N), rng.uniform(-math.pi, math.pi)
    draught = (float(magnitude * math.cos(heading)), float(magnitude * math.sin(heading)), 0.0)
    gust = float(rng.uniform(*GUST_STD_N))
    latency = float(rng.uniform(*MOCAP_LATENCY_S))
    count = int(rng.integers(MOCAP_DROPOUTS[0], MOCAP_DROPOUTS[1] + 1))
    starts = np.sort(rng.uniform(t0, t1, count))
    lengths = rng.uniform(*MOCAP_DROPOUT_S, count)
    dropouts = tuple((float(a), float(a + b)) for a, b in zip(starts, lengths))
    return TrialConditions(seed=int(seed), truth=make_truth(truth, cfg, int(seed)), object_offsets_m=offsets,
                           payload_kg=payload, draught_n=draught, gust_std_n=gust, mocap_latency_s=latency,
                           dropouts_s=dropouts)


def trial_scene(scene: Scene, cond: TrialConditions) -> Scene:
    """The room as it really is in the trial: each object moved by its offset, weighing its payload."""
    objects = []
    along, across = _band_axes(scene)
    for obj, (along_m, across_m), mass in zip(scene.objects, cond.object_offsets_m, cond.payload_kg, strict=True):
        x, y, z = obj.centre_enu_m
        dx, dy = along * along_m + across * across_m
        objects.append(dataclasses.replace(obj, centre_enu_m=(x + float(dx), y + float(dy), z), mass_kg=mass))
    return dataclasses.replace(scene, objects=tuple(objects))


def trial_config(cfg: VehicleConfig, cond: TrialConditions) -> VehicleConfig:
    """The simulator's settings of the trial: its mocap latency, draught and gusts (``cfg`` the
    nominal vehicle the companion flies with)."""
    sim = cfg.sim
    return with_changes(cfg, sim=with_changes(sim, mocap=with_changes(sim.mocap, latency_s=cond.mocap_latency_s),
                                              wind=with_changes(sim.wind, steady_n=cond.draught_n,
                                                                gust_std_n=cond.gust_std_n)))


def trial_world(cfg: VehicleConfig, scene: Scene, cond: TrialConditions) -> SimWorld:
    """The simulated world of one trial (``cfg`` the nominal vehicle the companion flies with)."""
    world = SimWorld(trial_config(cfg, cond), trial_scene(scene, cond), seed=cond.seed, truth=cond.truth)
    world.dropouts_after_arming_s = cond.dropouts_s
    return world


def trials_world(cfg: VehicleConfig, scene: Scene, conds: Sequence[TrialConditions]) -> SimWorld:
    """One world of a batch flying several trials side by side, each as :func:`trial_world` flies it."""
    world = SimWorld([trial_config(cfg, c) for c in conds], [trial_scene(scene, c) for c in conds],
                     seed=[c.seed for c in conds], truth=[c.truth for c in conds], batch_shape=(len(conds),))
    world.dropouts_after_arming_s = [c.dropouts_s for c in conds]
    return world


__all__ = ["TrialConditions", "draw_trial", "trial_config", "trial_scene", "trial_world", "trials_world"]
