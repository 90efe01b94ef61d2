"""Gain sets: the shipped (printed or reconstructed) gains, named tuned sets, and gain files.

``--gains`` on ``run``, ``compare``, ``sweep`` and ``tune`` takes

* ``paper`` — the vehicle file's gains as they are (the paper's for its law, the reconstruction's
  for the ASMC, PX4's defaults for the PID);
* ``tuned-<controller>`` — a set shipped with the package (``companion/vehicles/gains/``), written
  by ``aerograsp tune``;
* a path to a gains file.

A gains file is TOML: a ``[provenance]`` table (what search wrote it: controller, mission,
budget, seeds, date, software version, the factors it found) and one ``[control.<controller>]``
table whose keys replace the vehicle's. Every key is validated as the vehicle file's own is.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, fields
from importlib import resources
from pathlib import Path
from typing import Any, Mapping

from companion.config import VehicleConfig, build_section, read_toml, refuse_unknown_keys, with_changes
from companion.errors import ConfigError, field_error

PAPER = "paper"
TUNED_PREFIX = "tuned-"
GAINED_CONTROLLERS = ("adaptive", "asmc", "pid")  # each one's gains are the section control.<name>
PROVENANCE_KEYS = ("controller", "mission", "budget", "trials_per_eval", "train_seeds", "heldout_seeds", "date",
                   "software_version", "factors", "objective")


@dataclass(frozen=True)
class GainSet:
    """Where a vehicle's gains came from, for the summary of every flight flown with them."""

    name: str  # "paper", "tuned-adaptive", or the file's path
    controller: str | None  # the controller whose gains it replaces (None: paper)
    provenance: dict

    def as_dict(self) -> dict:
        return {"name": self.name, "controller": self.controller, "provenance": self.provenance}


PAPER_GAINS = GainSet(PAPER, None, {})


def tuned_gains_dir() -> Path:
    return Path(str(resources.files("companion") / "vehicles" / "gains"))


def shipped_names() -> list[str]:
    return sorted(p.stem for p in tuned_gains_dir().glob(f"{TUNED_PREFIX}*.toml"))


def gains_path(flag: str, value: str) -> Path | None:
    """The file ``--gains value`` names (None for the paper's gains)."""
    if not isinstance(value, str) or not value:
        raise field_error(flag, value, f"must be {PAPER}, {TUNED_PREFIX}<controller> or a gains file")
    if value == PAPER:
        return None
    if value.startswith(TUNED_PREFIX) and "/" not in value and not value.endswith(".toml"):
        path = tuned_gains_dir() / f"{value}.toml"
        if not path.is_file():
            raise field_error(flag, value, f"is not a shipped gain set (shipped: {', '.join(shipped_names()) or 'none'}; "
                                           "or give a gains file's path)")
        return path
    path = Path(value)
    if not path.is_file():
        raise field_error(flag, value, "names no gains file (nor paper, nor a shipped tuned-<controller> set)")
    return path


def apply_gains(cfg: VehicleConfig, flag: str, value: str | None) -> tuple[VehicleConfig, GainSet]:
    """``cfg`` with the gain set ``value`` (None or ``paper``: unchanged) and what it was."""
    path = gains_path(flag, value) if value is not None else None
    if path is None:
        return cfg, PAPER_GAINS
    data = read_toml(path, "gains file")
    where = f"gains file {path}: "
    refuse_unknown_keys(where, data, ("provenance", "control"))
    control = data.get("control")
    if not isinstance(control, Mapping) or len(control) != 1:
        raise ConfigError(f"{where}control: must hold exactly one table, control.<controller> "
                          f"(<controller> one of {', '.join(GAINED_CONTROLLERS)})")
    (controller, table), = control.items()
    refuse_unknown_keys(f"{where}control.", control, GAINED_CONTROLLERS)
    section = getattr(cfg.control, controller)
    if not isinstance(table, Mapping):
        raise field_error(f"{where}control.{controller}", table, "must be a table")
    try:  # the file's keys over the vehicle's, every one checked as the vehicle file's own
        gains = build_section(type(section), {**{f.name: getattr(section, f.name) for f in fields(section)}, **table},
                              f"control.{controller}.")
    except ConfigError as exc:
        raise ConfigError(f"{where}{exc}") from None
    provenance = data.get("provenance", {})
    if not isinstance(provenance, Mapping):
        raise field_error(f"{where}provenance", provenance, "must be a table")
    _check_plain(f"{where}provenance", provenance)
    if provenance.get("controller", controller) != controller:
        raise field_error(f"{where}provenance.controller", provenance["controller"],
                          f"must name the controller of its control table ({controller})")
    return (with_changes(cfg, control=with_changes(cfg.control, **{controller: gains})),
            GainSet(value, controller, dict(provenance)))


def _check_plain(path: str, value: Any) -> None:
    """Provenance holds what JSON can: strings, booleans, integers, finite numbers, and lists and
    tables of them (a TOML date, say, could not go into a summary)."""
    if isinstance(value, Mapping):
        for key, item in value.items():
            _check_plain(f"{path}.{key}", item)
    elif isinstance(value, list):
        for i, item in enumerate(value):
            _check_plain(f"{path}[{i}]", item)
    elif isinstance(value, float):
        if not math.isfinite(value):
            raise field_error(path, value, "must be a finite number")
    elif not isinstance(value, (str, bool, int)):
        raise field_error(path, value, "must be a string, a number, a boolean, or a list or table of them")


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        if not math.isfinite(value):
            raise ValueError(f"a gains file holds finite numbers only (got {value!r})")
        return repr(value)  # repr round-trips the float exactly
    if isinstance(value, int):
        return str(value)
    if isinstance(value, str):
        return json.dumps(value, ensure_ascii=False)  # a JSON string is a TOML basic string
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    if isinstance(value, Mapping):
        return "{ " + ", ".join(f"{k} = {_toml_value(v)}" for k, v in value.items()) + " }"
    raise TypeError(f"a gains file cannot hold {type(value).__name__}")


def gains_file_text(controller: str, section: Any, provenance: Mapping[str, Any]) -> str:
    """A gains file: its provenance, then every field of the controller's tuned ``section``."""
    missing = [key for key in PROVENANCE_KEYS if key not in provenance]
    if missing:
        raise ValueError(f"provenance lacks {', '.join(missing)}")
    lines = [f"# Gains for the {controller} controller, found by `aerograsp tune` (see [provenance]).",
             f"# Fly it with --gains <this file>; a set shipped in companion/vehicles/gains/ also by its name, "
             f"--gains {TUNED_PREFIX}{controller}.", "",
             "[provenance]"]
    lines += [f"{key} = {_toml_value(value)}" for key, value in provenance.items()]
    lines += ["", f"[control.{controller}]"]
    lines += [f"{f.name} = {_toml_value(getattr(section, f.name))}" for f in fields(section)]
    return "\n".join(lines) + "\n"
