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

Each table is a :class:`companion.config.Section`, checked by the same code as a vehicle file:
its fields are the file's keys, with their limits; what the planner reads in radians, or in a
named frame, is a property.

Variants avoid near-copies of a file: ``[variants.case1] approach_speed_m_s = 0.57`` and
``speed_m_s = "$approach_speed_m_s"`` in a step; every variant defines the same parameters, the
first one listed is the default.

The runtime turns the objects into the simulator's scene objects
(``MissionObject.scene_fields()`` matches ``sim.gripper.SceneObject``).
"""

from __future__ import annotations

import abc
import math
import tomllib
import dataclasses
from dataclasses import dataclass
from typing import Any, Mapping

from companion.config import Section, build_section, refuse_unknown_keys, section_path, spec
from companion.errors import ConfigError, MissionError, field_error
from companion.validation import finite_float, one_of

ON_TIMEOUT = ("continue", "abort")

# Hard bounds of the schema itself [ASM]: anything outside is a typo, not a mission.
MAX_COORD_M = 100.0
MAX_HEIGHT_M = 10.0
MAX_SPEED_M_S = 5.0
MAX_DURATION_S = 600.0
MAX_STEPS = 200
MAX_TEXT_CHARS = 200  # names, labels and descriptions are for people reading one line
MAX_ANGLE_DEG = 180.0
PARAM_PREFIX = "$"


# --- the parsed mission --------------------------------------------------------------------------

@dataclass(frozen=True, kw_only=True)
class MissionLimits(Section):
    """The kinematic envelope of a mission (``[limits]``; the angular ones in degrees, read in
    radians through the ``*_rad*`` properties)."""

    max_speed_m_s: float = spec(1.0, lo=0.01, hi=MAX_SPEED_M_S, doc="indoor mocap arena")
    max_accel_m_s2: float = spec(2.0, lo=0.05, hi=10.0, doc="also the blend acceleration of constant-speed legs")
    max_yaw_rate_deg_s: float = spec(45.0, lo=1.0, hi=360.0)
    max_yaw_accel_deg_s2: float = spec(90.0, lo=1.0, hi=2000.0)
    max_joint_speed_deg_s: float = spec(120.0, lo=1.0, hi=462.0, doc="462°/s = the XM430's 8.06 rad/s no-load (SRC)")
    max_joint_accel_deg_s2: float = spec(600.0, lo=1.0, hi=5000.0)
    start_position_tolerance_m: float = spec(0.3, lo=0.01, hi=2.0, doc="measured start vs [vehicle]")
    start_alpha_tolerance_deg: float = spec(10.0, lo=0.1, hi=45.0)
    touchdown_tolerance_m: float = spec(0.05, lo=0.005, hi=0.5, doc="measured height above the start height at touchdown")

    @property
    def max_yaw_rate_rad_s(self) -> float:
        return math.radians(self.max_yaw_rate_deg_s)

    @property
    def max_yaw_accel_rad_s2(self) -> float:
        return math.radians(self.max_yaw_accel_deg_s2)

    @property
    def max_joint_speed_rad_s(self) -> float:
        return math.radians(self.max_joint_speed_deg_s)

    @property
    def max_joint_accel_rad_s2(self) -> float:
        return math.radians(self.max_joint_accel_deg_s2)

    @property
    def start_alpha_tolerance_rad(self) -> float:
        return math.radians(self.start_alpha_tolerance_deg)


@dataclass(frozen=True, kw_only=True)
class VehicleStart(Section):
    """Where the vehicle stands before take-off (``[vehicle]``)."""

    start_position_m: tuple[float, ...] = spec(length=2, lo=-MAX_COORD_M, hi=MAX_COORD_M, doc="x, y on the floor")
    start_alpha_deg: tuple[float, ...] = spec(length=2, lo=-MAX_ANGLE_DEG, hi=MAX_ANGLE_DEG)

    @property
    def position_xy_m(self) -> tuple[float, ...]:
        """(x, y) in the world frame ENU."""
        return self.start_position_m

    @property
    def alpha_rad(self) -> tuple[float, ...]:
        return tuple(math.radians(a) for a in self.start_alpha_deg)


@dataclass(frozen=True, kw_only=True)
class MissionObject(Section, abc.ABC):
    """A cylinder to grasp (``[[objects]]``); its ``kind`` says how it stands, and so which keys it has."""

    kind = ""
    name: str = spec(max_chars=MAX_TEXT_CHARS, doc="objectN when not named, N its place in the file")
    position_m: tuple[float, ...] = spec(length=2, lo=-MAX_COORD_M, hi=MAX_COORD_M, doc="x, y of its centre, world ENU")
    radius_m: float = spec(lo=0.005, hi=0.5)
    length_m: float = spec(lo=0.01, hi=2.0)
    mass_kg: float = spec(lo=0.0, hi=20.0)

    @property
    @abc.abstractmethod
    def centre_enu_m(self) -> tuple[float, float, float]:
        """Its centre in the world frame ENU."""

    @property
    def axis_heading_rad(self) -> float:
        """Its axis' direction from ENU east, anticlockwise (a lying object's)."""
        return 0.0

    def scene_fields(self) -> dict[str, Any]:
        """Keyword arguments for ``sim.gripper.SceneObject``."""
        return {"kind": self.kind, "centre_enu_m": self.centre_enu_m, "radius_m": self.radius_m,
                "length_m": self.length_m, "mass_kg": self.mass_kg, "axis_heading_rad": self.axis_heading_rad}


@dataclass(frozen=True, kw_only=True)
class StandingObject(MissionObject):
    """Upright on the floor."""

    kind = "standing"

    @property
    def centre_enu_m(self) -> tuple[float, float, float]:
        x, y = self.position_m
        return (x, y, 0.5 * self.length_m)


@dataclass(frozen=True, kw_only=True)
class LyingObject(MissionObject):
    """On a stand, its axis horizontal."""

    kind = "lying"
    stand_height_m: float = spec(lo=0.0, hi=MAX_HEIGHT_M, doc="top of the stand")
    axis_heading_deg: float = spec(0.0, lo=-360.0, hi=360.0, doc="axis direction from ENU east, anticlockwise")

    @property
    def centre_enu_m(self) -> tuple[float, float, float]:
        x, y = self.position_m
        return (x, y, self.stand_height_m + self.radius_m)

    @property
    def axis_heading_rad(self) -> float:
        return math.radians(self.axis_heading_deg)


@dataclass(frozen=True, kw_only=True)
class Tray(Section):
    """``[tray]``: where a released object should land (drawn in the log's 3D view; a sweep's
    trial succeeds only when the object lands inside it)."""

    position_m: tuple[float, ...] = spec(length=2, lo=-MAX_COORD_M, hi=MAX_COORD_M, doc="x, y of its centre, world ENU")
    size_m: tuple[float, ...] = spec((0.40, 0.30), length=2, lo=0.05, hi=5.0, doc="its inside, along and across its heading")
    height_m: float = spec(0.08, lo=0.0, hi=1.0, doc="its rim above the floor")
    heading_deg: float = spec(0.0, lo=-360.0, hi=360.0, doc="its long side's direction from ENU east, anticlockwise")

    @property
    def heading_rad(self) -> float:
        return math.radians(self.heading_deg)

    def holds(self, point_enu_m) -> bool:
        """Whether a point (x, y[, z], world ENU) lies over the tray's inside."""
        dx, dy = point_enu_m[0] - self.position_m[0], point_enu_m[1] - self.position_m[1]
        c, s = math.cos(self.heading_rad), math.sin(self.heading_rad)
        along, across = c * dx + s * dy, -s * dx + c * dy
        return abs(along) <= 0.5 * self.size_m[0] and abs(across) <= 0.5 * self.size_m[1]


OBJECT_TYPES: dict[str, type[MissionObject]] = {cls.kind: cls for cls in (LyingObject, StandingObject)}


@dataclass(frozen=True, kw_only=True)
class Step(Section):
    """One ``[[steps]]`` table; ``index`` is its place in the list, not a key of the file."""

    index: int = spec(lo=0)
    label: str = spec("", max_chars=MAX_TEXT_CHARS)

    kind = ""

    @property
    def name(self) -> str:
        return self.label or self.kind

    @property
    def path(self) -> str:
        return f"steps[{self.index}]"


def _check_timing(step: TakeoffStep | GotoStep) -> None:
    present = [key for key in ("duration_s", "speed_m_s") if getattr(step, key) is not None]
    if len(present) != 1:
        raise ConfigError(f"{section_path(step).rstrip('.')}: give exactly one of duration_s or speed_m_s (got {', '.join(present) or 'neither'})")


@dataclass(frozen=True, kw_only=True)
class TakeoffStep(Step):
    """Climb straight up to ``height_m``; yaw turns to the mission heading, the arm to its start pose."""

    height_m: float = spec(lo=0.1, hi=MAX_HEIGHT_M)
    duration_s: float | None = spec(None, lo=0.1, hi=MAX_DURATION_S)
    speed_m_s: float | None = spec(None, lo=0.01, hi=MAX_SPEED_M_S)
    kind = "takeoff"

    def check(self) -> None:
        _check_timing(self)


@dataclass(frozen=True, kw_only=True)
class GotoStep(Step):
    """Fly to ``position_m``: minimum-jerk over ``duration_s``, or at constant ``speed_m_s``.

    ``through``: do not stop there; arrive at full speed and let the next step (a constant-speed
    go-to) turn the corner with a smooth blend.
    """

    position_m: tuple[float, ...] = spec(length=3, lo=-MAX_COORD_M, hi=MAX_COORD_M)
    duration_s: float | None = spec(None, lo=0.1, hi=MAX_DURATION_S)
    speed_m_s: float | None = spec(None, lo=0.01, hi=MAX_SPEED_M_S)
    through: bool = spec(False)
    kind = "goto"

    def check(self) -> None:
        _check_timing(self)
        path = section_path(self)
        if not 0.0 < self.position_m[2] <= MAX_HEIGHT_M:
            raise field_error(f"{path}position_m[2]", self.position_m[2], f"must be within (0, {MAX_HEIGHT_M:g}] (height above the floor)")
        if self.through and self.speed_m_s is None:
            raise field_error(f"{path}through", True, "a go-to flown through needs speed_m_s, not duration_s")

    @property
    def position_enu_m(self) -> tuple[float, ...]:
        """The target in the world frame ENU."""
        return self.position_m


@dataclass(frozen=True, kw_only=True)
class ArmStep(Step):
    alpha1_deg: float = spec(lo=-MAX_ANGLE_DEG, hi=MAX_ANGLE_DEG)
    alpha2_deg: float = spec(lo=-MAX_ANGLE_DEG, hi=MAX_ANGLE_DEG)
    duration_s: float = spec(lo=0.1, hi=MAX_DURATION_S)
    kind = "arm"

    @property
    def alpha_rad(self) -> tuple[float, float]:
        return (math.radians(self.alpha1_deg), math.radians(self.alpha2_deg))


@dataclass(frozen=True, kw_only=True)
class WaitGraspStep(Step):
    timeout_s: float = spec(lo=0.01, hi=MAX_DURATION_S)
    on_timeout: str = spec(choices=ON_TIMEOUT)
    kind = "wait_grasp"


@dataclass(frozen=True, kw_only=True)
class ReleaseStep(Step):
    timeout_s: float = spec(lo=0.1, hi=MAX_DURATION_S)
    kind = "release"


@dataclass(frozen=True, kw_only=True)
class HoldStep(Step):
    duration_s: float = spec(lo=0.01, hi=MAX_DURATION_S)
    kind = "hold"


@dataclass(frozen=True, kw_only=True)
class LandStep(Step):
    speed_m_s: float = spec(lo=0.01, hi=MAX_SPEED_M_S)
    kind = "land"


STEP_TYPES: dict[str, type[Step]] = {cls.kind: cls for cls in (TakeoffStep, GotoStep, ArmStep, WaitGraspStep,
                                                                ReleaseStep, HoldStep, LandStep)}


@dataclass(frozen=True, kw_only=True)
class _MissionHead(Section):
    """``[mission]``."""

    name: str = spec(max_chars=MAX_TEXT_CHARS)
    description: str = spec("", max_chars=MAX_TEXT_CHARS)
    yaw_deg: float = spec(0.0, lo=-MAX_ANGLE_DEG, hi=MAX_ANGLE_DEG)

    def check(self) -> None:
        if not self.name or any(c.isspace() or c == ":" for c in self.name):
            raise field_error(f"{section_path(self)}name", self.name, "must be a non-empty name without spaces or ':'")


@dataclass(frozen=True)
class Mission:
    name: str
    description: str
    yaw_rad: float
    vehicle: VehicleStart
    limits: MissionLimits
    objects: tuple[MissionObject, ...]
    steps: tuple[Step, ...]
    tray: Tray | None = None
    variant: str | None = None
    variants: tuple[str, ...] = ()
    source: str = "<string>"

    @property
    def id(self) -> str:
        return f"{self.name}:{self.variant}" if self.variant else self.name

    @property
    def land_index(self) -> int:
        return len(self.steps) - 1

    @property
    def expects_grasp(self) -> bool:
        """The mission waits for a grasp: a flight that holds nothing did not do what it was for."""
        return any(step.kind == "wait_grasp" for step in self.steps)


# --- parsing ---------------------------------------------------------------------------------------

_TOP_KEYS = {"mission", "vehicle", "limits", "variants", "objects", "steps", "tray"}


def _of_kind(types: Mapping[str, type], data: object, path: str, **given: Any) -> Any:
    """The table at ``path`` built as the type its ``kind`` key names."""
    if not isinstance(data, Mapping):
        raise field_error(path, data, "must be a table")
    if "kind" not in data:
        raise ConfigError(f"{path}.kind: missing (required)")
    kind = one_of(f"{path}.kind", data["kind"], types)
    keys = [f.name for f in dataclasses.fields(types[kind]) if f.name not in given]
    refuse_unknown_keys(f"{path}.", data, [*keys, "kind"])  # the allowed keys named with ``kind`` among them
    return build_section(types[kind], {k: v for k, v in data.items() if k != "kind"}, f"{path}.", **given)


def _substituted(value: Any, path: str, params: Mapping[str, float], used: set[str]) -> Any:
    """``value`` with every "$name" replaced by the chosen variant's number; ``used`` collects the names."""
    if isinstance(value, str) and value.startswith(PARAM_PREFIX):
        param = value[len(PARAM_PREFIX):]
        if param not in params:
            declared = ", ".join(sorted(params)) or "none"
            raise field_error(path, value, f"unknown parameter (declared in [variants]: {declared})")
        used.add(param)
        return params[param]
    if isinstance(value, Mapping):
        return {k: _substituted(v, f"{path}.{k}" if path else k, params, used) for k, v in value.items()}
    if isinstance(value, list):
        return [_substituted(v, f"{path}[{i}]", params, used) for i, v in enumerate(value)]
    return value


def _select_variant(data: Mapping[str, Any], variant: str | None) -> tuple[str | None, tuple[str, ...], dict[str, float]]:
    raw = data.get("variants")
    if raw is None:
        if variant is not None:
            raise field_error("variants", variant, "this mission has no variants")
        return None, (), {}
    if not isinstance(raw, Mapping) or not raw:
        raise field_error("variants", raw, "must be a table of named parameter tables")
    names = tuple(raw)
    first_params: set[str] | None = None
    for name, params in raw.items():
        if not isinstance(params, Mapping):
            raise field_error(f"variants.{name}", params, "must be a table of parameters")
        if first_params is None:
            first_params = set(params)
        elif set(params) != first_params:
            raise field_error(f"variants.{name}", sorted(params), f"must define the same parameters as variants.{names[0]}: {sorted(first_params)}")
        for key, value in params.items():
            finite_float(f"variants.{name}.{key}", value)
    chosen = names[0] if variant is None else variant
    if chosen not in raw:
        raise field_error("variant", chosen, "must be one of " + ", ".join(map(repr, names)))
    return chosen, names, {k: float(v) for k, v in raw[chosen].items()}


def _parse_object(i: int, data: object) -> MissionObject:
    named = {"name": f"object{i}", **data} if isinstance(data, Mapping) else data  # an unnamed one is objectN
    return _of_kind(OBJECT_TYPES, named, f"objects[{i}]")


def _check_order(steps: tuple[Step, ...], objects: tuple[MissionObject, ...]) -> None:
    """Steps out of order: the rules a sequence must keep to be flyable."""
    if len(steps) < 2:
        raise field_error("steps", len(steps), "a mission needs at least a takeoff and a land step")
    if len(steps) > MAX_STEPS:
        raise field_error("steps", len(steps), f"at most {MAX_STEPS} steps")
    if not isinstance(steps[0], TakeoffStep):
        raise field_error("steps[0].kind", steps[0].kind, "the first step must be 'takeoff'")
    if not isinstance(steps[-1], LandStep):
        raise field_error(f"steps[{len(steps) - 1}].kind", steps[-1].kind, "the last step must be 'land'")
    holding = False
    for step in steps[1:-1]:
        if isinstance(step, (TakeoffStep, LandStep)):
            raise field_error(f"{step.path}.kind", step.kind, "takeoff only first and land only last")
        if isinstance(step, WaitGraspStep):
            if not objects:
                raise field_error(f"{step.path}.kind", step.kind, "nothing to grasp: the mission has no [[objects]]")
            if holding:
                raise field_error(f"{step.path}.kind", step.kind, "a grasp is already expected and not yet released")
            holding = True
        if isinstance(step, ReleaseStep):
            if not holding:
                raise field_error(f"{step.path}.kind", step.kind, "a release without a grasp: no wait_grasp before it")
            holding = False
    for step, following in zip(steps, steps[1:]):
        if isinstance(step, GotoStep) and step.through and not (isinstance(following, GotoStep) and following.speed_m_s is not None):
            raise field_error(f"{step.path}.through", True, f"must be followed by a go-to with speed_m_s (steps[{following.index}] is '{following.kind}')")


def parse_mission(data: Mapping[str, Any], source: str = "<mapping>", variant: str | None = None) -> Mission:
    """Build and check a mission from a parsed TOML document; MissionError names the bad field."""
    try:
        return _parse(data, source, variant)
    except ConfigError as exc:  # the tables' and this module's checks: one message shape
        raise MissionError(f"{source}: {exc}") from None


def _parse(data: Mapping[str, Any], source: str, variant: str | None) -> Mission:
    refuse_unknown_keys("", data, _TOP_KEYS)
    chosen, variant_names, params = _select_variant(data, variant)
    used: set[str] = set()
    doc = _substituted({k: v for k, v in data.items() if k != "variants"}, "", params, used)
    unused = sorted(set(params) - used)
    if unused:
        raise field_error(f"variants.{chosen}.{unused[0]}", params[unused[0]], "declared but never referenced as \"$name\"")

    head = build_section(_MissionHead, doc.get("mission"), "mission.")
    start = build_section(VehicleStart, doc.get("vehicle"), "vehicle.")
    objects_raw = doc.get("objects", [])
    if not isinstance(objects_raw, list):
        raise field_error("objects", objects_raw, "must be an array of tables ([[objects]])")
    steps_raw = doc.get("steps")
    if not isinstance(steps_raw, list):
        raise field_error("steps", steps_raw, "must be an array of tables ([[steps]])")
    objects = tuple(_parse_object(i, o) for i, o in enumerate(objects_raw))
    steps = tuple(_of_kind(STEP_TYPES, s, f"steps[{i}]", index=i) for i, s in enumerate(steps_raw))
    _check_order(steps, objects)

    return Mission(name=head.name, description=head.description, yaw_rad=math.radians(head.yaw_deg), vehicle=start,
                   limits=build_section(MissionLimits, doc.get("limits"), "limits."), objects=objects, steps=steps,
                   tray=build_section(Tray, doc["tray"], "tray.") if "tray" in doc else None, variant=chosen, variants=variant_names, source=source)


def parse_mission_text(text: str, source: str = "<string>", variant: str | None = None) -> Mission:
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise MissionError(f"{source}: not valid TOML ({exc})") from None
    return parse_mission(data, source, variant)
