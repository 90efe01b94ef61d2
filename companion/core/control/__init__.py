"""Controllers (pure numpy, stepped, batch-capable) and the allocation to actuator commands.

``make_controller(name, cfg)`` builds one of:

* ``"adaptive"`` — the paper's law (adaptive.py), with its two documented departures;
* ``"asmc"`` — the baseline, a reconstruction of [liang2022adaptive] (asmc.py);
* ``"pid"`` — a PX4-style cascade (pid.py).

All three take ``update(t_s, chi, dchi, chi_d, dchi_d, ddchi_d)`` and return a
:class:`ControlOutput`; allocation.py turns that into an attitude or actuator setpoint and joint
commands, per ``cfg.control.output_mode`` and ``cfg.joints.mode``.

``make_controller`` is the one place that reads the whole vehicle: each controller is handed only
its parts (the nominal model, its own gains, the actuator limits).
"""

from __future__ import annotations

from typing import Any, Callable, Protocol, runtime_checkable

import numpy as np

from companion.config import VehicleConfig
from companion.errors import field_error
from companion.model import ModelParams
from companion.core.control.adaptive import AdaptiveController
from companion.core.control.allocation import ActuatorLimits, ControlOutput
from companion.core.control.asmc import AsmcController
from companion.core.control.pid import PidController


@runtime_checkable
class Controller(Protocol):
    name: str

    def reset(self) -> None: ...

    def update(self, t_s: float, chi: np.ndarray, dchi: np.ndarray, chi_d: np.ndarray,
               dchi_d: np.ndarray, ddchi_d: np.ndarray) -> ControlOutput: ...


def _sliding_law_parts(cfg: VehicleConfig) -> dict[str, Any]:
    """What the paper's law and the ASMC are built from (adaptive.SlidingLawController)."""
    ctl = cfg.control
    return {"nominal": ModelParams.from_vehicle(cfg, with_payload=False), "gains": ctl.adaptive,
            "limits": ActuatorLimits.from_config(ctl, cfg.rotors, cfg.joints),
            "nominal_mass_kg": ctl.nominal_mass_kg, "attitude_ref_filter_hz": ctl.attitude_ref_filter_hz}


def _adaptive(cfg: VehicleConfig, batch_shape: tuple[int, ...]) -> Controller:
    return AdaptiveController(**_sliding_law_parts(cfg), batch_shape=batch_shape)


def _asmc(cfg: VehicleConfig, batch_shape: tuple[int, ...]) -> Controller:
    return AsmcController(**_sliding_law_parts(cfg), asmc=cfg.control.asmc, batch_shape=batch_shape)


def _pid(cfg: VehicleConfig, batch_shape: tuple[int, ...]) -> Controller:
    ctl = cfg.control
    return PidController(ctl.pid, ActuatorLimits.from_config(ctl, cfg.rotors, cfg.joints),
                         nominal_mass_kg=ctl.nominal_mass_kg, batch_shape=batch_shape)


CONTROLLERS: dict[str, Callable[[VehicleConfig, tuple[int, ...]], Controller]] = {
    "adaptive": _adaptive, "asmc": _asmc, "pid": _pid}


def make_controller(name: str, cfg: VehicleConfig, batch_shape: tuple[int, ...] = ()) -> Controller:
    """The controller ``name`` for the vehicle ``cfg``, stepping a batch of ``batch_shape`` trials."""
    try:
        build = CONTROLLERS[name]
    except KeyError:
        raise field_error("controller", name, "must be one of " + ", ".join(map(repr, CONTROLLERS))) from None
    return build(cfg, batch_shape)


__all__ = ["CONTROLLERS", "ControlOutput", "Controller", "make_controller"]
