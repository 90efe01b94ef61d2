"""The real vehicle the simulator flies: drawn from the nominal vehicle file and its tolerances.

A real airframe never matches its model. The controllers, the companion's estimator and the
PX4 stand-in are given the nominal :class:`VehicleConfig` only; the plant and the sensors are
given a :class:`TruthVehicle`, and nothing outside ``sim/`` can reach one (a test checks the
imports). Three kinds (``--truth``):

* ``nominal`` — the vehicle file exactly: every deviation is zero;
* ``randomized`` (the default) — each figure drawn uniformly within ± the ``[truth]`` tolerance
  of the vehicle file (``TruthTolerances``; ranges drawn within [lo, hi]), from the run's seed on
  the truth's own random stream, so drawing it leaves every other random process unchanged;
* a file — a TOML table of true figures under the keys of :meth:`TruthVehicle.params`; a key
  left out keeps its nominal value.

What differs, and where it acts:

* base, link masses, inertias, link COMs, the arm's mount and the base COM's offset from the
  rotor centre (body FLU): the plant's rigid-body model, its rotor and foot positions;
* per-rotor thrust: the true thrust per unit motor command, relative to the nominal
  ``thrust_max_n`` (a common factor — the hover thrust the lab configured is off by it — times a
  per-rotor spread), and per-rotor time constants;
* the IMU's misalignment (a fixed rotation between the body and the sensor; its turn-on biases
  are the sensor model's, ``sim.imu``, drawn per run);
* the servos: backlash and the compliance of the horn and bracket, both outside the servo's
  encoder, so the arm's reading is the servo's output, not where the link is.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from companion.config import VehicleConfig, read_toml, with_changes
from companion.errors import ConfigError, field_error
from companion.frames import GRAVITY_M_S2
from companion.validation import finite_float, finite_vector

TRUTH_STREAM = 0x7E57  # the truth's own random stream, apart from every sensor's and the wind's


@dataclass(frozen=True)
class TruthVehicle:
    """The true vehicle. ``vehicle`` is the nominal config with its physical sections replaced by
    the true values (``body.shoulder_offset_m`` is taken from the true COM); the rest are the
    truths a vehicle file has no field for."""

    kind: str
    seed: int | None
    vehicle: VehicleConfig
    com_offset_m: tuple[float, float, float]
    rotor_thrust_scale: tuple[float, float, float, float]
    rotor_time_constant_s: tuple[float, float, float, float]
    imu_misalignment_rad: tuple[float, float, float]
    servo_backlash_rad: float
    servo_compliance_rad_per_nm: float

    @property
    def total_mass_kg(self) -> float:
        return self.vehicle.total_mass_kg

    def params(self) -> dict[str, Any]:
        """Every true figure, under the keys a truth file uses."""
        v = self.vehicle
        return {
            "body_mass_kg": v.body.mass_kg, "body_inertia_kgm2": list(v.body.inertia_kgm2),
            "shoulder_offset_m": list(v.body.shoulder_offset_m), "com_offset_m": list(self.com_offset_m),
            "link1_mass_kg": v.link1.mass_kg, "link1_com_m": v.link1.com_m, "link1_inertia_kgm2": list(v.link1.inertia_kgm2),
            "link2_mass_kg": v.link2.mass_kg, "link2_com_m": v.link2.com_m, "link2_inertia_kgm2": list(v.link2.inertia_kgm2),
            "rotor_thrust_scale": list(self.rotor_thrust_scale),
            "rotor_time_constant_s": list(self.rotor_time_constant_s),
            "imu_misalignment_rad": list(self.imu_misalignment_rad),
            "servo_backlash_rad": self.servo_backlash_rad,
            "servo_compliance_rad_per_nm": self.servo_compliance_rad_per_nm,
        }

    def deviation(self, nominal: VehicleConfig) -> dict[str, float]:
        """How far the truth is from the nominal vehicle, in the figures that matter to a controller."""
        v = self.vehicle
        scale = float(np.mean(self.rotor_thrust_scale))
        hover_true = self.total_mass_kg * GRAVITY_M_S2 / (4.0 * nominal.rotors.thrust_max_n * scale)
        inertia_true = np.array(v.body.inertia_kgm2)
        return {
            "total_mass_rel": self.total_mass_kg / nominal.total_mass_kg - 1.0,
            "body_mass_rel": v.body.mass_kg / nominal.body.mass_kg - 1.0,
            "link1_mass_rel": v.link1.mass_kg / nominal.link1.mass_kg - 1.0 if nominal.link1.mass_kg else 0.0,
            "link2_mass_rel": v.link2.mass_kg / nominal.link2.mass_kg - 1.0 if nominal.link2.mass_kg else 0.0,
            "body_inertia_rel_max": float(np.max(np.abs(inertia_true / np.array(nominal.body.inertia_kgm2) - 1.0))),
            "com_offset_norm_m": float(np.linalg.norm(self.com_offset_m)),
            "rotor_thrust_spread_rel": float(np.ptp(self.rotor_thrust_scale)),
            # the configured MPC_THR_HOVER against what this vehicle needs
            "hover_thrust_rel": hover_true / nominal.control.hover_thrust_norm - 1.0,
            "imu_misalignment_deg": math.degrees(float(np.linalg.norm(self.imu_misalignment_rad))),
        }

    def summary(self, nominal: VehicleConfig) -> dict[str, Any]:
        return {"kind": self.kind, "seed": self.seed, "params": self.params(), "deviation": self.deviation(nominal)}


def nominal_truth(cfg: VehicleConfig) -> TruthVehicle:
    tc = cfg.rotors.time_constant_s
    return TruthVehicle(kind="nominal", seed=None, vehicle=cfg, com_offset_m=(0.0, 0.0, 0.0),
                        rotor_thrust_scale=(1.0,) * 4, rotor_time_constant_s=(tc,) * 4,
                        imu_misalignment_rad=(0.0, 0.0, 0.0), servo_backlash_rad=0.0, servo_compliance_rad_per_nm=0.0)


def randomized_truth(cfg: VehicleConfig, seed: int) -> TruthVehicle:
    """A vehicle drawn within the tolerances of ``cfg.truth`` from ``seed`` (see the module docstring)."""
    tol = cfg.truth
    rng = np.random.default_rng([TRUTH_STREAM, int(seed)])

    def rel(value: float, tolerance: float) -> float:
        return float(value * (1.0 + rng.uniform(-tolerance, tolerance)))

    def rels(values, tolerance: float) -> tuple[float, ...]:
        return tuple(rel(v, tolerance) for v in values)

    def within(bounds) -> float:
        return float(rng.uniform(bounds[0], bounds[1]))

    com = [float(v) for v in rng.uniform(-tol.com_offset_m, tol.com_offset_m, 3)]
    mount = rng.uniform(-tol.arm_mount_offset_m, tol.arm_mount_offset_m, 2)
    sx, sy, sz = cfg.body.shoulder_offset_m
    # the shoulder as the plant needs it: from the true COM (the model keeps the arm's plane
    # through the COM, so a sideways COM offset acts through the rotors and feet only)
    table: dict[str, Any] = {
        "com_offset_m": com, "shoulder_offset_m": [sx + float(mount[0]) - com[0], sy, sz + float(mount[1]) - com[2]],
        "body_mass_kg": rel(cfg.body.mass_kg, tol.body_mass_rel),
        "body_inertia_kgm2": rels(cfg.body.inertia_kgm2, tol.inertia_rel)}
    for name in ("link1", "link2"):
        link = getattr(cfg, name)
        table[f"{name}_mass_kg"] = rel(link.mass_kg, tol.link_mass_rel)
        table[f"{name}_com_m"] = min(rel(link.com_m, tol.link_com_rel), link.length_m)
        table[f"{name}_inertia_kgm2"] = rels(link.inertia_kgm2, tol.inertia_rel)
    common = 1.0 + rng.uniform(-tol.hover_thrust_rel, tol.hover_thrust_rel)
    table["rotor_thrust_scale"] = [float(common * (1.0 + rng.uniform(-tol.rotor_thrust_rel, tol.rotor_thrust_rel)))
                                   for _ in range(4)]
    table["rotor_time_constant_s"] = [within(tol.rotor_time_constant_s) for _ in range(4)]
    table["imu_misalignment_rad"] = [float(v) for v in rng.uniform(-tol.imu_misalignment_rad, tol.imu_misalignment_rad, 3)]
    table["servo_backlash_rad"] = within(tol.servo_backlash_rad)
    table["servo_compliance_rad_per_nm"] = within(tol.servo_compliance_rad_per_nm)
    return truth_from_table(cfg, table, "randomized truth", kind="randomized", seed=int(seed))


_VECTOR_KEYS = {"body_inertia_kgm2": (3, 1e-5, 10.0), "shoulder_offset_m": (3, -1.0, 1.0), "com_offset_m": (3, -0.2, 0.2),
                "link1_inertia_kgm2": (3, 0.0, 1.0), "link2_inertia_kgm2": (3, 0.0, 1.0),
                "rotor_thrust_scale": (4, 0.3, 3.0), "rotor_time_constant_s": (4, 0.0, 0.5),
                "imu_misalignment_rad": (3, -0.5, 0.5)}
_SCALAR_KEYS = {"body_mass_kg": (0.1, 50.0), "link1_mass_kg": (0.0, 5.0), "link1_com_m": (0.0, 2.0),
                "link2_mass_kg": (0.0, 5.0), "link2_com_m": (0.0, 2.0), "servo_backlash_rad": (0.0, 0.2),
                "servo_compliance_rad_per_nm": (0.0, 1.0)}


def truth_from_table(cfg: VehicleConfig, table: Mapping[str, Any], source: str = "<table>", kind: str = "file",
                     seed: int | None = None) -> TruthVehicle:
    """The true vehicle a table of figures names (:meth:`TruthVehicle.params`' keys), the rest
    nominal; every figure checked against its limit, whoever wrote the table."""
    unknown = sorted(set(table) - set(_VECTOR_KEYS) - set(_SCALAR_KEYS))
    if unknown:
        raise ConfigError(f"{source}: {unknown[0]}: unknown truth key (allowed: "
                          f"{', '.join(sorted({*_VECTOR_KEYS, *_SCALAR_KEYS}))})")
    values = nominal_truth(cfg).params()
    for key, raw in table.items():
        name = f"{source}: {key}"
        if key in _VECTOR_KEYS:
            width, lo, hi = _VECTOR_KEYS[key]
            values[key] = list(finite_vector(name, raw, width, lo, hi))
        else:
            lo, hi = _SCALAR_KEYS[key]
            values[key] = finite_float(name, raw, lo, hi)
    for link in ("link1", "link2"):
        length = getattr(cfg, link).length_m
        if values[f"{link}_com_m"] > length:
            raise field_error(f"{source}: {link}_com_m", values[f"{link}_com_m"], f"must lie on the link (≤ {length:g} m)")
    body = with_changes(cfg.body, mass_kg=values["body_mass_kg"], inertia_kgm2=tuple(values["body_inertia_kgm2"]),
                        shoulder_offset_m=tuple(values["shoulder_offset_m"]))
    links = {link: with_changes(getattr(cfg, link), mass_kg=values[f"{link}_mass_kg"], com_m=values[f"{link}_com_m"],
                                inertia_kgm2=tuple(values[f"{link}_inertia_kgm2"])) for link in ("link1", "link2")}
    return TruthVehicle(kind=kind, seed=seed, vehicle=with_changes(cfg, body=body, **links),
                        com_offset_m=tuple(values["com_offset_m"]), rotor_thrust_scale=tuple(values["rotor_thrust_scale"]),
                        rotor_time_constant_s=tuple(values["rotor_time_constant_s"]),
                        imu_misalignment_rad=tuple(values["imu_misalignment_rad"]),
                        servo_backlash_rad=values["servo_backlash_rad"],
                        servo_compliance_rad_per_nm=values["servo_compliance_rad_per_nm"])


def make_truth(choice: str | Path, cfg: VehicleConfig, seed: int) -> TruthVehicle:
    """The true vehicle of ``--truth`` (nominal, randomized or a truth file's path) for a run of ``seed``."""
    if choice == "nominal":
        return nominal_truth(cfg)
    if choice == "randomized":
        return randomized_truth(cfg, seed)
    if not str(choice).strip():
        raise field_error("--truth", choice, "must be nominal, randomized or a truth file")
    path = Path(choice)
    table = read_toml(path, "truth file")
    return truth_from_table(cfg, table, str(path))
