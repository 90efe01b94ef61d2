"""Controllers (pure numpy, stepped, batch-capable) and the allocation to actuator commands.

``make_controller(name, cfg)`` builds one of:

* ``"adaptive"`` — the paper's law (adaptive.py), with its two documented departures;
* ``"asmc"`` — the baseline, a reconstruction of [liang2022adaptive] (asmc.py);
* ``"pid"`` — a PX4-style cascade (pid.py).

All three take ``update(t_s, chi, dchi, chi_d, dchi_d, ddchi_d)`` and return a
:class:`ControlOutput`; allocation.py turns that into an attitude or actuator setpoint and joint
commands, per ``cfg.control.output_mode`` and ``cfg.joints.mode``.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np

from companion.config import VehicleConfig
from companion.errors import field_error
from companion.core.control.adaptive import AdaptiveController
from companion.core.control.allocation import ControlOutput
from companion.core.control.asmc import AsmcController
from companion.core.control.pid import PidController

CONTROLLERS = {"adaptive": AdaptiveController, "asmc": AsmcController, "pid": PidController}


@runtime_checkable
class Controller(Protocol):
    name: str

    def reset(self) -> None: ...

    def update(self, t_s: float, chi: np.ndarray, dchi: np.ndarray, chi_d: np.ndarray,
               dchi_d: np.ndarray, ddchi_d: np.ndarray) -> ControlOutput: ...


def make_controller(name: str, cfg: VehicleConfig, batch_shape: tuple[int, ...] = ()) -> Controller:
    try:
        cls = CONTROLLERS[name]
    except KeyError:
        raise field_error("controller", name, "must be one of " + ", ".join(map(repr, CONTROLLERS))) from None
    return cls(cfg, batch_shape)


__all__ = ["CONTROLLERS", "ControlOutput", "Controller", "make_controller"]
