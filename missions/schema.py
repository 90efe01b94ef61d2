"""The mission file format (TOML) and its schema.

A mission file has these tables (degrees at the file edge, radians inside)::

    [mission]      name, description, yaw_deg (the heading flown throughout)
    [vehicle]      start_position_m = [x, y] on the floor, start_alpha_deg = [α1, α2]
    [limits]       optional: the kinematic envelope every step is checked against
    [variants.*]   optional: named parameter sets, referenced as "$name" in numeric fields
    [[objects]]    the scene objects to grasp
    [[steps]]      takeoff, goto, arm, wait_grasp, release, hold, land

Positions are those of the base's centre of mass (χ's x, y, z) in the world frame ENU.
Everything is checked when the file is parsed: unknown keys, wrong types, NaN/inf, out-of-range
values and steps out of order raise :class:`~companion.errors.MissionError` naming the dotted
field (``steps[3].speed_m_s``), the value and the limit. Timing against the limits (a go-to too
fast for ``limits.max_speed_m_s``) is checked by :func:`missions.sequencer.validate_timeline`,
which plans every step exactly as the sequencer will fly it; :func:`missions.load_mission` runs
both.

Variants avoid near-copies of a file: ``[variants.case1] approach_speed_m_s = 0.57`` and
``speed_m_s = "$approach_speed_m_s"`` in a step; every variant defines the same parameters, the
first one listed is the default.

The objects are plain dataclasses here; the runtime turns them into the simulator's scene objects
(``MissionObject.scene_fields()`` matches ``sim.gripper.SceneObject``).
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass
from typing import Any, Mapping

from companion.errors import ConfigError, MissionError, field_error
from companion.validation import finite_float

OBJECT_KINDS = ("lying", "standing")
ON_TIMEOUT = ("continue", "abort")

# Hard bounds of the schema itself [ASM]: anything outside is a typo, not a mission.
MAX_COORD_M = 100.0
MAX_HEIGHT_M = 10.0
MAX_DURATION_S = 600.0
MAX_STEPS = 200
MAX_TEXT_CHARS = 200  # names, labels and descriptions are for people reading one line
MAX_ANGLE_DEG = 180.0
PARAM_PREFIX = "$"


def _fail(field: str, value: object, limit: str) -> MissionError:
    return MissionError(str(field_error(field, value, limit)))


# --- the parsed mission --------------------------------------------------------------------------

@dataclass(frozen=True)
class MissionLimits:
    """The kinematic envelope of a mission (file keys in degrees; fields here in radians)."""

    max_speed_m_s: float = 1.0  # ASM: indoor mocap arena
    max_accel_m_s2: float = 2.0  # ASM: also the blend acceleration of constant-speed legs
    max_yaw_rate_rad_s: float = math.radians(45.0)  # ASM
    max_yaw_accel_rad_s2: float = math.radians(90.0)  # ASM
    max_joint_speed_rad_s: float = math.radians(120.0)  # ASM: XM430 no-load 8.06 rad/s is SRC
    max_joint_accel_rad_s2: float = math.radians(600.0)  # ASM
    start_position_tolerance_m: float = 0.3  # ASM: measured start vs [vehicle]
    start_alpha_tolerance_rad: float = math.radians(10.0)  # ASM
    touchdown_tolerance_m: float = 0.05  # ASM: measured height above the start height at touchdown


# file key -> (field, unit factor to SI, lower, upper in file units)
_LIMIT_KEYS: dict[str, tuple[str, float, float, float]] = {
    "max_speed_m_s": ("max_speed_m_s", 1.0, 0.01, 5.0),
    "max_accel_m_s2": ("max_accel_m_s2", 1.0, 0.05, 10.0),
    "max_yaw_rate_deg_s": ("max_yaw_rate_rad_s", math.pi / 180, 1.0, 360.0),
    "max_yaw_accel_deg_s2": ("max_yaw_accel_rad_s2", math.pi / 180, 1.0, 2000.0),
    "max_joint_speed_deg_s": ("max_joint_speed_rad_s", math.pi / 180, 1.0, 462.0),  # 462°/s = 8.06 rad/s SRC
    "max_joint_accel_deg_s2": ("max_joint_accel_rad_s2", math.pi / 180, 1.0, 5000.0),
    "start_position_tolerance_m": ("start_position_tolerance_m", 1.0, 0.01, 2.0),
    "start_alpha_tolerance_deg": ("start_alpha_tolerance_rad", math.pi / 180, 0.1, 45.0),
    "touchdown_tolerance_m": ("touchdown_tolerance_m", 1.0, 0.005, 0.5),
}
LIMIT_FILE_KEY = {fld: key for key, (fld, *_rest) in _LIMIT_KEYS.items()}


@dataclass(frozen=True)
class VehicleStart:
    position_xy_m: tuple[float, float]
    alpha_rad: tuple[float, float]


@dataclass(frozen=True)
class MissionObject:
    """A cylinder to grasp: ``lying`` on a stand (axis horizontal) or ``standing`` on the floor."""

    name: str
    kind: str
    centre_enu_m: tuple[float, float, float]
    radius_m: float
    length_m: float
    mass_kg: float
    support_height_m: float  # top of the stand (lying) or 0, the floor (standing)
    axis_heading_rad: float = 0.0  # lying: axis direction from ENU east, anticlockwise

    def scene_fields(self) -> dict[str, Any]:
        """Keyword arguments for ``sim.gripper.SceneObject``."""
        return {"kind": self.kind, "centre_enu_m": self.centre_enu_m, "radius_m": self.radius_m,
                "length_m": self.length_m, "mass_kg": self.mass_kg, "axis_heading_rad": self.axis_heading_rad}


@dataclass(frozen=True)
class Step:
    index: int
    label: str

    kind = ""

    @property
    def name(self) -> str:
        return self.label or self.kind

    @property
    def path(self) -> str:
        return f"steps[{self.index}]"


@dataclass(frozen=True)
class TakeoffStep(Step):
    """Climb straight up to ``height_m``; yaw turns to the mission heading, the arm to its start pose."""

    height_m: float
    duration_s: float | None
    speed_m_s: float | None
    kind = "takeoff"


@dataclass(frozen=True)
class GotoStep(Step):
    """Fly to ``position_enu_m``: minimum-jerk over ``duration_s``, or at constant ``speed_m_s``.

    ``through``: do not stop there; arrive at full speed and let the next step (a constant-speed
    go-to) turn the corner with a smooth blend.
    """

    position_enu_m: tuple[float, float, float]
    duration_s: float | None
    speed_m_s: float | None
    through: bool
    kind = "goto"


@dataclass(frozen=True)
class ArmStep(Step):
    alpha_rad: tuple[float, float]
    duration_s: float
    kind = "arm"


@dataclass(frozen=True)
class WaitGraspStep(Step):
    timeout_s: float
    on_timeout: str
    kind = "wait_grasp"


@dataclass(frozen=True)
class ReleaseStep(Step):
    timeout_s: float
    kind = "release"


@dataclass(frozen=True)
class HoldStep(Step):
    duration_s: float
    kind = "hold"


@dataclass(frozen=True)
class LandStep(Step):
    speed_m_s: float
    kind = "land"


@dataclass(frozen=True)
class Mission:
    name: str
    description: str
    yaw_rad: float
    vehicle: VehicleStart
    limits: MissionLimits
    objects: tuple[MissionObject, ...]
    steps: tuple[Step, ...]
    variant: str | None = None
    variants: tuple[str, ...] = ()
    source: str = "<string>"

    @property
    def id(self) -> str:
        return f"{self.name}:{self.variant}" if self.variant else self.name

    @property
    def land_index(self) -> int:
        return len(self.steps) - 1


# --- reading fields ------------------------------------------------------------------------------

class _Table:
    """One TOML table with its dotted path; every read is checked, unknown keys are refused."""

    def __init__(self, data: object, path: str, params: Mapping[str, float]):
        if data is None:
            raise MissionError(f"{path}: missing table (required)")
        if not isinstance(data, Mapping):
            raise _fail(path, data, "must be a table")
        self.data, self.path, self.params = dict(data), path, params

    def field(self, key: str) -> str:
        return f"{self.path}.{key}" if self.path else key

    def refuse_unknown(self, allowed: set[str]) -> None:
        unknown = sorted(set(self.data) - allowed)
        if unknown:
            raise MissionError(f"{self.field(unknown[0])}: unknown key (allowed: {', '.join(sorted(allowed))})")

    def has(self, key: str) -> bool:
        return key in self.data

    def _raw(self, key: str, required: bool) -> Any:
        if key not in self.data:
            if required:
                raise MissionError(f"{self.field(key)}: missing (required)")
            return None
        return self.data[key]

    def _resolve(self, name: str, value: Any) -> Any:
        if isinstance(value, str) and value.startswith(PARAM_PREFIX):
            param = value[len(PARAM_PREFIX):]
            if param not in self.params:
                declared = ", ".join(sorted(self.params)) or "none"
                raise _fail(name, value, f"unknown parameter (declared in [variants]: {declared})")
            return self.params[param]
        return value

    def number(self, key: str, lo: float, hi: float, *, required: bool = True, default: float | None = None) -> float | None:
        value = self._raw(key, required)
        if value is None:
            return default
        return finite_float(self.field(key), self._resolve(self.field(key), value), lo, hi)

    def vector(self, key: str, length: int, lo: float, hi: float, *, required: bool = True) -> tuple[float, ...] | None:
        value = self._raw(key, required)
        if value is None:
            return None
        name = self.field(key)
        if not isinstance(value, list):
            raise _fail(name, value, f"must be a list of {length} numbers")
        if len(value) != length:
            raise _fail(name, value, f"must have exactly {length} elements")
        return tuple(finite_float(f"{name}[{i}]", self._resolve(f"{name}[{i}]", v), lo, hi) for i, v in enumerate(value))

    def string(self, key: str, *, required: bool = True, default: str = "", choices: tuple[str, ...] = ()) -> str:
        value = self._raw(key, required)
        if value is None:
            return default
        if not isinstance(value, str):
            raise _fail(self.field(key), value, "must be a string")
        if len(value) > MAX_TEXT_CHARS:
            raise _fail(self.field(key), value, f"must be at most {MAX_TEXT_CHARS} characters (it has {len(value)})")
        if choices and value not in choices:
            raise _fail(self.field(key), value, "must be one of " + ", ".join(map(repr, choices)))
        return value

    def boolean(self, key: str, default: bool) -> bool:
        value = self._raw(key, False)
        if value is None:
            return default
        if not isinstance(value, bool):
            raise _fail(self.field(key), value, "must be true or false")
        return value

    def one_of_timing(self, *keys: str) -> str:
        present = [k for k in keys if k in self.data]
        if len(present) != 1:
            raise MissionError(f"{self.path}: give exactly one of {' or '.join(keys)} (got {', '.join(present) or 'neither'})")
        return present[0]


# --- parsing ---------------------------------------------------------------------------------------

_TOP_KEYS = {"mission", "vehicle", "limits", "variants", "objects", "steps"}
_COMMON_STEP_KEYS = {"kind", "label"}
_STEP_KEYS = {
    "takeoff": {"height_m", "duration_s", "speed_m_s"},
    "goto": {"position_m", "duration_s", "speed_m_s", "through"},
    "arm": {"alpha1_deg", "alpha2_deg", "duration_s"},
    "wait_grasp": {"timeout_s", "on_timeout"},
    "release": {"timeout_s"},
    "hold": {"duration_s"},
    "land": {"speed_m_s"},
}
STEP_KINDS = tuple(_STEP_KEYS)


def _select_variant(data: Mapping[str, Any], variant: str | None) -> tuple[str | None, tuple[str, ...], dict[str, float]]:
    raw = data.get("variants")
    if raw is None:
        if variant is not None:
            raise _fail("variants", variant, "this mission has no variants")
        return None, (), {}
    if not isinstance(raw, Mapping) or not raw:
        raise _fail("variants", raw, "must be a table of named parameter tables")
    names = tuple(raw)
    first_params: set[str] | None = None
    for name, params in raw.items():
        if not isinstance(params, Mapping):
            raise _fail(f"variants.{name}", params, "must be a table of parameters")
        if first_params is None:
            first_params = set(params)
        elif set(params) != first_params:
            raise _fail(f"variants.{name}", sorted(params), f"must define the same parameters as variants.{names[0]}: {sorted(first_params)}")
        for key, value in params.items():
            finite_float(f"variants.{name}.{key}", value)
    chosen = names[0] if variant is None else variant
    if chosen not in raw:
        raise _fail("variant", chosen, "must be one of " + ", ".join(map(repr, names)))
    return chosen, names, {k: float(v) for k, v in raw[chosen].items()}


def _parse_limits(data: object) -> MissionLimits:
    if data is None:
        return MissionLimits()
    table = _Table(data, "limits", {})
    table.refuse_unknown(set(_LIMIT_KEYS))
    values = {}
    for key, (fld, factor, lo, hi) in _LIMIT_KEYS.items():
        if table.has(key):
            values[fld] = table.number(key, lo, hi) * factor
    return MissionLimits(**values)


def _parse_object(i: int, data: object, params: Mapping[str, float]) -> MissionObject:
    t = _Table(data, f"objects[{i}]", params)
    kind = t.string("kind", choices=OBJECT_KINDS)
    allowed = {"name", "kind", "position_m", "radius_m", "length_m", "mass_kg"}
    allowed |= {"stand_height_m", "axis_heading_deg"} if kind == "lying" else set()
    t.refuse_unknown(allowed)
    x, y = t.vector("position_m", 2, -MAX_COORD_M, MAX_COORD_M)
    radius = t.number("radius_m", 0.005, 0.5)
    length = t.number("length_m", 0.01, 2.0)
    mass = t.number("mass_kg", 0.0, 20.0)
    if kind == "lying":
        support = t.number("stand_height_m", 0.0, MAX_HEIGHT_M)
        centre_z = support + radius
        heading = math.radians(t.number("axis_heading_deg", -360.0, 360.0, required=False, default=0.0))
    else:
        support, centre_z, heading = 0.0, 0.5 * length, 0.0
    return MissionObject(name=t.string("name", required=False, default=f"object{i}"), kind=kind,
                         centre_enu_m=(x, y, centre_z), radius_m=radius, length_m=length, mass_kg=mass,
                         support_height_m=support, axis_heading_rad=heading)


def _parse_step(i: int, data: object, params: Mapping[str, float]) -> Step:
    t = _Table(data, f"steps[{i}]", params)
    kind = t.string("kind", choices=STEP_KINDS)
    t.refuse_unknown(_COMMON_STEP_KEYS | _STEP_KEYS[kind])
    common = {"index": i, "label": t.string("label", required=False)}
    if kind == "takeoff":
        timing = t.one_of_timing("duration_s", "speed_m_s")
        return TakeoffStep(**common, height_m=t.number("height_m", 0.1, MAX_HEIGHT_M),
                           duration_s=t.number("duration_s", 0.1, MAX_DURATION_S) if timing == "duration_s" else None,
                           speed_m_s=t.number("speed_m_s", 0.01, 5.0) if timing == "speed_m_s" else None)
    if kind == "goto":
        timing = t.one_of_timing("duration_s", "speed_m_s")
        position = t.vector("position_m", 3, -MAX_COORD_M, MAX_COORD_M)
        if not 0.0 < position[2] <= MAX_HEIGHT_M:
            raise _fail(f"{t.path}.position_m[2]", position[2], f"must be within (0, {MAX_HEIGHT_M:g}] (height above the floor)")
        through = t.boolean("through", False)
        if through and timing != "speed_m_s":
            raise _fail(f"{t.path}.through", True, "a go-to flown through needs speed_m_s, not duration_s")
        return GotoStep(**common, position_enu_m=position, through=through,
                        duration_s=t.number("duration_s", 0.1, MAX_DURATION_S) if timing == "duration_s" else None,
                        speed_m_s=t.number("speed_m_s", 0.01, 5.0) if timing == "speed_m_s" else None)
    if kind == "arm":
        alpha = (math.radians(t.number("alpha1_deg", -MAX_ANGLE_DEG, MAX_ANGLE_DEG)),
                 math.radians(t.number("alpha2_deg", -MAX_ANGLE_DEG, MAX_ANGLE_DEG)))
        return ArmStep(**common, alpha_rad=alpha, duration_s=t.number("duration_s", 0.1, MAX_DURATION_S))
    if kind == "wait_grasp":
        return WaitGraspStep(**common, timeout_s=t.number("timeout_s", 0.01, MAX_DURATION_S),
                             on_timeout=t.string("on_timeout", choices=ON_TIMEOUT))
    if kind == "release":
        return ReleaseStep(**common, timeout_s=t.number("timeout_s", 0.1, MAX_DURATION_S))
    if kind == "hold":
        return HoldStep(**common, duration_s=t.number("duration_s", 0.01, MAX_DURATION_S))
    return LandStep(**common, speed_m_s=t.number("speed_m_s", 0.01, 5.0))


def _check_order(steps: tuple[Step, ...], objects: tuple[MissionObject, ...]) -> None:
    """Steps out of order: the rules a sequence must keep to be flyable."""
    if len(steps) < 2:
        raise _fail("steps", len(steps), "a mission needs at least a takeoff and a land step")
    if len(steps) > MAX_STEPS:
        raise _fail("steps", len(steps), f"at most {MAX_STEPS} steps")
    if not isinstance(steps[0], TakeoffStep):
        raise _fail("steps[0].kind", steps[0].kind, "the first step must be 'takeoff'")
    if not isinstance(steps[-1], LandStep):
        raise _fail(f"steps[{len(steps) - 1}].kind", steps[-1].kind, "the last step must be 'land'")
    holding = False
    for step in steps[1:-1]:
        if isinstance(step, (TakeoffStep, LandStep)):
            raise _fail(f"{step.path}.kind", step.kind, "takeoff only first and land only last")
        if isinstance(step, WaitGraspStep):
            if not objects:
                raise _fail(f"{step.path}.kind", step.kind, "nothing to grasp: the mission has no [[objects]]")
            if holding:
                raise _fail(f"{step.path}.kind", step.kind, "a grasp is already expected and not yet released")
            holding = True
        if isinstance(step, ReleaseStep):
            if not holding:
                raise _fail(f"{step.path}.kind", step.kind, "a release without a grasp: no wait_grasp before it")
            holding = False
    for step, following in zip(steps, steps[1:]):
        if isinstance(step, GotoStep) and step.through and not (isinstance(following, GotoStep) and following.speed_m_s is not None):
            raise _fail(f"{step.path}.through", True, f"must be followed by a go-to with speed_m_s (steps[{following.index}] is '{following.kind}')")


def _unused_parameters(data: Any, params: Mapping[str, float]) -> set[str]:
    used: set[str] = set()

    def walk(v: Any) -> None:
        if isinstance(v, str) and v.startswith(PARAM_PREFIX):
            used.add(v[len(PARAM_PREFIX):])
        elif isinstance(v, Mapping):
            for x in v.values():
                walk(x)
        elif isinstance(v, list):
            for x in v:
                walk(x)

    walk({k: v for k, v in data.items() if k != "variants"})
    return set(params) - used


def parse_mission(data: Mapping[str, Any], source: str = "<mapping>", variant: str | None = None) -> Mission:
    """Build and check a mission from a parsed TOML document; MissionError names the bad field."""
    try:
        return _parse(data, source, variant)
    except MissionError as exc:
        raise MissionError(f"{source}: {exc}") from None
    except ConfigError as exc:  # from companion.validation: same message shape
        raise MissionError(f"{source}: {exc}") from None


def _parse(data: Mapping[str, Any], source: str, variant: str | None) -> Mission:
    top = _Table(data, "", {})
    top.refuse_unknown(_TOP_KEYS)
    chosen, variant_names, params = _select_variant(data, variant)
    unused = _unused_parameters(data, params)
    if unused:
        raise _fail(f"variants.{chosen}.{sorted(unused)[0]}", params[sorted(unused)[0]], "declared but never referenced as \"$name\"")

    head = _Table(data.get("mission"), "mission", params)
    head.refuse_unknown({"name", "description", "yaw_deg"})
    name = head.string("name")
    if not name or any(c.isspace() or c == ":" for c in name):
        raise _fail("mission.name", name, "must be a non-empty name without spaces or ':'")

    veh = _Table(data.get("vehicle"), "vehicle", params)
    veh.refuse_unknown({"start_position_m", "start_alpha_deg"})
    start_xy = veh.vector("start_position_m", 2, -MAX_COORD_M, MAX_COORD_M)
    start_alpha = tuple(math.radians(a) for a in veh.vector("start_alpha_deg", 2, -MAX_ANGLE_DEG, MAX_ANGLE_DEG))

    objects_raw = data.get("objects", [])
    if not isinstance(objects_raw, list):
        raise _fail("objects", objects_raw, "must be an array of tables ([[objects]])")
    steps_raw = data.get("steps")
    if not isinstance(steps_raw, list):
        raise _fail("steps", steps_raw, "must be an array of tables ([[steps]])")
    objects = tuple(_parse_object(i, o, params) for i, o in enumerate(objects_raw))
    steps = tuple(_parse_step(i, s, params) for i, s in enumerate(steps_raw))
    _check_order(steps, objects)

    return Mission(name=name, description=head.string("description", required=False),
                   yaw_rad=math.radians(head.number("yaw_deg", -MAX_ANGLE_DEG, MAX_ANGLE_DEG, required=False, default=0.0)),
                   vehicle=VehicleStart(position_xy_m=start_xy, alpha_rad=start_alpha),
                   limits=_parse_limits(data.get("limits")), objects=objects, steps=steps,
                   variant=chosen, variants=variant_names, source=source)


def parse_mission_text(text: str, source: str = "<string>", variant: str | None = None) -> Mission:
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise MissionError(f"{source}: not valid TOML ({exc})") from None
    return parse_mission(data, source, variant)
