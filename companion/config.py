"""Typed, frozen, validated configuration, read once before arming.

A vehicle file (TOML) maps onto :class:`VehicleConfig`; every section is a frozen dataclass whose
fields carry their limits and the *basis* of their default:

* ``SRC`` — stated in the paper or a named datasheet;
* ``DER`` — arithmetic on sourced figures;
* ``ASM`` — assumed: measure it on your own rig.

Unknown keys, wrong types, NaN/inf and out-of-range values raise :class:`ConfigError` naming the
dotted field, the value and the limit. The shipped default is ``companion/vehicles/s650.toml``.
:class:`Section` and :func:`build_section` check every TOML table the project reads: the vehicle,
the site and the mission files (missions/schema.py).
"""

from __future__ import annotations

import dataclasses
import math
import os
import tomllib
import types
import typing
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any, Iterable, Mapping

from companion.errors import ConfigError, field_error
from companion.validation import (finite_float, finite_vector, is_loopback_host, live_view_endpoint, mavlink_url,
                                  natnet_endpoint, one_of, read_text_file)

CONFIG_VERSION = 1
INF = math.inf


def spec(default: Any = dataclasses.MISSING, *, lo: float = -INF, hi: float = INF, basis: str = "ASM",
         choices: tuple[str, ...] | None = None, length: int | None = None, max_chars: int | None = None,
         doc: str = "") -> Any:
    """A config field with its limits and the basis of its default value; without a default the
    key is required. A list's ``length`` is its default's unless given; ``max_chars`` bounds a string."""
    if isinstance(default, (list, dict)):
        raise TypeError("config defaults must be immutable (use a tuple)")
    if length is None and isinstance(default, tuple):
        length = len(default)
    meta = {"lo": lo, "hi": hi, "basis": basis, "choices": choices, "length": length, "max_chars": max_chars, "doc": doc}
    return field(default=default, metadata=meta)


class Section:
    """Base of every config section: validates its fields once, when built."""

    def __post_init__(self) -> None:
        hints = typing.get_type_hints(type(self))
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            checked = _check_value(f"{section_path(self)}{f.name}", value, hints[f.name], f)
            object.__setattr__(self, f.name, checked)
        self.check()

    def check(self) -> None:
        """Cross-field checks of a section; override where fields constrain each other."""


def section_path(section: object) -> str:
    """The dotted prefix of a section's fields in its file, e.g. ``control.adaptive.`` (empty at the top)."""
    return getattr(section, "_path", "")


def _check_value(name: str, value: Any, hint: Any, f: dataclasses.Field) -> Any:
    lo, hi = f.metadata.get("lo", -INF), f.metadata.get("hi", INF)
    origin = typing.get_origin(hint)
    if origin in (typing.Union, types.UnionType) and type(None) in typing.get_args(hint):
        if value is None:  # an optional key left out
            return None
        (hint,) = (arg for arg in typing.get_args(hint) if arg is not type(None))
        origin = typing.get_origin(hint)
    if hint is float:
        return finite_float(name, value, lo, hi)
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise field_error(name, value, "must be an integer")
        if not lo <= value <= hi:
            raise field_error(name, value, f"must be within [{lo:g}, {hi:g}]")
        return value
    if hint is bool:
        if not isinstance(value, bool):
            raise field_error(name, value, "must be true or false")
        return value
    if hint is str:
        if not isinstance(value, str):
            raise field_error(name, value, "must be a string")
        max_chars = f.metadata.get("max_chars")
        if max_chars is not None and len(value) > max_chars:
            raise field_error(name, value, f"must be at most {max_chars} characters (it has {len(value)})")
        choices = f.metadata.get("choices")
        return one_of(name, value, choices) if choices else value
    if origin is tuple:
        args = typing.get_args(hint)
        if args and args[-1] is Ellipsis and args[0] is float:
            length = f.metadata.get("length")
            if length is None:
                if not isinstance(value, (list, tuple)):
                    raise field_error(name, value, "must be a list of numbers")
                length = len(value)
            return finite_vector(name, value, length, lo, hi)
        if args and args[-1] is Ellipsis and args[0] is str:
            if not isinstance(value, (list, tuple)) or not all(isinstance(v, str) for v in value):
                raise field_error(name, value, "must be a list of strings")
            return tuple(value)
    if isinstance(hint, type) and issubclass(hint, Section):
        if not isinstance(value, hint):
            raise field_error(name, value, f"must be a table ({hint.__name__})")
        return value
    raise TypeError(f"config field {name}: unsupported type {hint!r}")


def refuse_unknown_keys(path: str, data: Mapping[str, Any], allowed: Iterable[str]) -> None:
    """ConfigError on the first key of ``data`` not in ``allowed``, naming it and the allowed ones."""
    allowed = sorted(allowed)
    unknown = sorted(set(data) - set(allowed))
    if unknown:
        raise ConfigError(f"{path}{unknown[0]}: unknown key (allowed: {', '.join(allowed)})")


def _required(f: dataclasses.Field) -> bool:
    return f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING


def build_section(cls: type, data: Mapping[str, Any] | None, path: str = "", **given: Any) -> Any:
    """Build a section from a TOML table, rejecting unknown keys; missing keys take defaults, a key
    without one is required. ``data`` None is a table left out of the file. ``given`` sets fields
    that come from the caller, not the file (a step's place in its list, say)."""
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.name not in given}
    if data is None:
        if any(map(_required, fields.values())):
            raise ConfigError(f"{path.rstrip('.')}: missing table (required)")
        data = {}
    if not isinstance(data, Mapping):
        raise field_error(path.rstrip("."), data, "must be a table")
    refuse_unknown_keys(path, data, fields)
    kwargs = dict(given)
    for name, f in fields.items():
        hint = hints[name]
        if isinstance(hint, type) and issubclass(hint, Section):
            kwargs[name] = build_section(hint, data.get(name), f"{path}{name}.")
        elif name in data:
            kwargs[name] = data[name]
        elif _required(f):
            raise ConfigError(f"{path}{name}: missing (required)")
    obj = cls.__new__(cls)
    object.__setattr__(obj, "_path", path)
    obj.__init__(**kwargs)  # type: ignore[misc]
    return obj


def _sub(cls: type) -> Any:
    return field(default_factory=cls)


# --- the vehicle ---------------------------------------------------------------------------------

@dataclass(frozen=True)
class BodyConfig(Section):
    """The multirotor base: frame, motors, battery, Pi, U2D2."""

    mass_kg: float = spec(2.45, lo=0.1, hi=50.0, basis="ASM", doc="reconstructed so that the UAM totals ≈ 2.9 kg (paper: ≈ 3.0 kg)")
    inertia_kgm2: tuple[float, ...] = spec((0.045, 0.045, 0.080), lo=1e-5, hi=10.0, basis="ASM")
    shoulder_offset_m: tuple[float, ...] = spec((0.0, 0.0, -0.08), lo=-1.0, hi=1.0, basis="ASM", doc="arm shoulder joint in the body FLU frame")


@dataclass(frozen=True)
class LinkConfig(Section):
    mass_kg: float = spec(0.14, lo=0.0, hi=5.0, basis="ASM")
    length_m: float = spec(0.15, lo=0.01, hi=2.0, basis="ASM")
    com_m: float = spec(0.075, lo=0.0, hi=2.0, basis="ASM", doc="centre of mass along the link from its joint")
    inertia_kgm2: tuple[float, ...] = spec((2e-4, 3e-4, 2e-4), lo=0.0, hi=1.0, basis="ASM", doc="about the COM, link axes")


@dataclass(frozen=True)
class Link2Config(LinkConfig):
    """Link 2 carries the gripper at its tip."""

    mass_kg: float = spec(0.30, lo=0.0, hi=5.0, basis="ASM", doc="servo + link + gripper")
    length_m: float = spec(0.20, lo=0.01, hi=2.0, basis="ASM")
    com_m: float = spec(0.12, lo=0.0, hi=2.0, basis="ASM")
    inertia_kgm2: tuple[float, ...] = spec((6e-4, 1e-3, 6e-4), lo=0.0, hi=1.0, basis="ASM")


@dataclass(frozen=True)
class PayloadConfig(Section):
    mass_kg: float = spec(0.2, lo=0.0, hi=5.0, basis="SRC", doc="paper: ≈ 0.2 kg")
    inertia_kgm2: tuple[float, ...] = spec((1e-4, 1e-4, 1e-4), lo=0.0, hi=1.0, basis="ASM")
    offset_m: float = spec(0.0, lo=-0.5, hi=0.5, basis="ASM", doc="COM beyond the tip, along link 2")


@dataclass(frozen=True)
class RotorConfig(Section):
    """X configuration; rotor 1 front-right, numbered as PX4's quad X."""

    arm_length_m: float = spec(0.325, lo=0.05, hi=2.0, basis="DER", doc="S-650: 650 mm motor-to-motor diagonal")
    thrust_max_n: float = spec(20.0, lo=1.0, hi=200.0, basis="ASM", doc="per rotor; SunnySky V4006 + 14\" props ≈ 18–25 N")
    torque_ratio_m: float = spec(0.015, lo=0.0, hi=0.2, basis="ASM", doc="k_m / k_f")
    time_constant_s: float = spec(0.04, lo=0.0, hi=0.5, basis="ASM", doc="first-order motor lag, 14\" props 0.03–0.06 s")


@dataclass(frozen=True)
class JointsConfig(Section):
    """The two XM430-W210-T joints."""

    alpha1_limits_rad: tuple[float, ...] = spec((-0.35, 2.0), lo=-3.2, hi=3.2, basis="ASM")
    alpha2_limits_rad: tuple[float, ...] = spec((-0.2, 2.3), lo=-3.2, hi=3.2, basis="ASM")
    torque_constant_nm_per_a: float = spec(1.30, lo=0.1, hi=10.0, basis="DER", doc="stall torque ÷ stall current at 12 V (e-Manual)")
    current_limit_a: float = spec(2.0, lo=0.0, hi=3.21, basis="ASM", doc="below the default Current Limit 3.21 A")
    stall_torque_nm: float = spec(3.0, lo=0.1, hi=20.0, basis="SRC", doc="XM430-W210-T at 12 V")
    max_speed_rad_s: float = spec(8.06, lo=0.1, hi=50.0, basis="SRC", doc="77 rpm no-load at 12 V")
    viscous_friction_nm_s: float = spec(0.02, lo=0.0, hi=5.0, basis="ASM")
    mode: str = spec("position", choices=("current", "position"), basis="ASM",
                     doc="position: the servo's own loop tracks α_d; current: the law's τα as Goal Current — in physical "
                         "units unstable below a ≈ 1 kHz loop (Λα·dt/J > 2 for link 2), per unit inertia too weak "
                         "to carry the arm's weight (no integral action)")
    zero_offset_counts: tuple[float, ...] = spec((2048.0, 2048.0), lo=-1_048_575.0, hi=1_048_575.0, basis="ASM",
                                                 doc="servo Present Position at α = 0 (2048: the horn's centre mark); calibrate on the arm")
    direction: tuple[float, ...] = spec((1.0, 1.0), lo=-1.0, hi=1.0, basis="ASM",
                                        doc="+1 if increasing servo counts increase α, −1 for a mirrored mounting")

    def check(self) -> None:
        for name in ("alpha1_limits_rad", "alpha2_limits_rad"):
            lo, hi = getattr(self, name)
            if not lo < hi:
                raise field_error(f"{section_path(self)}{name}", (lo, hi), "lower limit must be below upper")
        for i, sign in enumerate(self.direction):
            if sign not in (-1.0, 1.0):
                raise field_error(f"{section_path(self)}direction[{i}]", sign, "must be 1 or -1")


GAIN_KINDS = ("proportional", "derivative", "integral", "adaptive_rate", "leakage", "boundary_layer")
POSITION_ROWS = (0, 1, 2)  # x, y, z of an 8-DOF gain vector (companion.types.Chi)


@dataclass(frozen=True)
class TuningDim:
    """One dimension of a controller's gain search (``aerograsp tune``): a factor on the shipped
    value of the gains field ``field`` (on its entries ``rows``; None: all of them), searched on a
    log scale within [lo, hi]. ``kind`` (GAIN_KINDS) is what the gain does, so that the search
    spaces of different controllers can be seen to cover the same kinds."""

    name: str
    kind: str
    field: str
    lo: float
    hi: float
    rows: tuple[int, ...] | None = None

    def __post_init__(self) -> None:
        if self.kind not in GAIN_KINDS:
            raise ValueError(f"tuning dimension {self.name}: kind {self.kind!r} is not one of {', '.join(GAIN_KINDS)}")
        if not 0.0 < self.lo < 1.0 < self.hi < INF:  # factor 1 (the base gains) lies inside, on a log scale
            raise ValueError(f"tuning dimension {self.name}: bounds [{self.lo:g}, {self.hi:g}] must hold 1 inside (0, ∞)")


def scaled_gains(section: Any, factors: Mapping[str, float]) -> Any:
    """A validated copy of a gains section with each of its ``search_space`` factors applied (a
    missing factor is 1); an unknown name, a non-finite factor or one outside its bounds raises."""
    space = {dim.name: dim for dim in type(section).search_space}
    for name in factors:
        if name not in space:
            raise ConfigError(f"gain factor {name!r}: not in the {type(section).__name__} search space "
                              f"(one of {', '.join(space)})")
    changes: dict[str, Any] = {}
    for name, dim in space.items():
        factor = finite_float(f"gain factor {name}", factors.get(name, 1.0))
        if not dim.lo <= factor <= dim.hi:
            raise field_error(f"gain factor {name}", factor, f"must be within [{dim.lo:g}, {dim.hi:g}]")
        value = changes.get(dim.field, getattr(section, dim.field))
        if isinstance(value, tuple):
            value = tuple(v * factor if dim.rows is None or i in dim.rows else v for i, v in enumerate(value))
        else:
            value = value * factor
        changes[dim.field] = value
    return with_changes(section, **changes)


@dataclass(frozen=True)
class AdaptiveGains(Section):
    """The paper's gains (section IV, used in all experiments)."""

    # Φ sets the P/D ratio of s = ė + Φe, Λ its derivative gain; ν is the leakage and γ the rate
    # of K̂ (K̂ settles at γ‖s‖‖ξ‖ⁱ/νi); δ is the boundary layer of s/√(‖s‖²+δ)
    search_space: typing.ClassVar[tuple[TuningDim, ...]] = (
        TuningDim("phi_position", "proportional", "phi", 0.25, 4.0, POSITION_ROWS),
        TuningDim("lam_position", "derivative", "lam", 0.25, 4.0, POSITION_ROWS),
        TuningDim("adaptation_rate", "adaptive_rate", "adaptation_rate", 0.1, 10.0),
        TuningDim("leakage", "leakage", "nu", 0.1, 10.0),
        TuningDim("boundary_layer", "boundary_layer", "delta", 0.1, 10.0),
    )

    phi: tuple[float, ...] = spec((1.0, 1.0, 1.2, 1.1, 1.1, 1.0, 1.2, 1.2), lo=1e-6, hi=1e3, basis="SRC")
    lam: tuple[float, ...] = spec((2.0, 2.0, 3.5, 1.5, 1.5, 1.2, 3.0, 3.0), lo=0.0, hi=1e4, basis="SRC")
    k_hat0: tuple[float, ...] = spec((0.1, 0.1, 0.1), lo=1e-9, hi=1e4, basis="SRC", doc="K̂0(0), K̂1(0), K̂2(0) > 0")
    nu: tuple[float, ...] = spec((2.0, 5.0, 5.0), lo=1e-6, hi=1e4, basis="SRC")
    delta: float = spec(0.1, lo=1e-9, hi=10.0, basis="SRC")
    adaptation_rate: float = spec(1.0, lo=0.0, hi=1e4, basis="DER", doc="γ in dK̂i/dt = γ‖s‖‖ξ‖ⁱ − νiK̂i: 1 is the "
                                  "printed law; the tuner's adaptive-rate dimension (ν is its leakage)")
    weight_feedforward: bool = spec(True, basis="ASM", doc="departure 1: m̂·g along world z")
    attitude_from_force: bool = spec(True, basis="ASM", doc="departure 2: u1, φd, θd from the world force (off: the mission's roll/pitch, which cannot translate)")
    k_hat_max: float = spec(1e3, lo=1.0, hi=1e9, basis="ASM", doc="anti-windup clamp while saturated")
    gain_units: str = spec("inertia", choices=("inertia", "physical"), basis="ASM",
                           doc="departure 3: 'inertia' reads Λ and ρ per unit of the nominal inertia on x, y, z and "
                               "the joints (τ = D·(−Λs − ρ s/√(‖s‖²+δ))); 'physical' is the printed law, in N and N·m "
                               "(departures 3, 5, 6 off)")
    attitude_gain_units: str = spec("physical", choices=("physical", "inertia"), basis="DER",
                                    doc="departure 3 on φ, θ, ψ: 'physical' reads Λ, ρ as printed in N·m (Λθ/J ≈ 21 s⁻¹: "
                                        "the inner loop, inside the rotors' 25 s⁻¹); 'inertia' per unit of nominal inertia "
                                        "like x, y, z (≈ 1.3 rad/s, tips over in torque mode); only with gain_units = 'inertia'")
    moment_feedforward: bool = spec(True, basis="ASM", doc="departure 5, torque mode: the nominal gravity moment ĝq(χ) "
                                    "(no payload) on φ, θ, ψ; off with gain_units = 'physical'")
    attitude_integrator: bool = spec(True, basis="ASM", doc="departure 6, torque mode: −K_I∫s dt on φ, θ, ψ with PX4's "
                                     "MC_*RATE_I and MC_*_INT_LIM through the torque normalisation; off with gain_units = 'physical'")


@dataclass(frozen=True)
class AsmcGains(Section):
    """Reconstruction of the baseline [liang2022adaptive]; see companion/core/control/asmc.py."""

    # the paper law's dimensions, kind for kind: ε = √δ, so ε's factors are the square roots of δ's
    search_space: typing.ClassVar[tuple[TuningDim, ...]] = (
        TuningDim("phi_position", "proportional", "phi_scale", 0.25, 4.0),
        TuningDim("lam_position", "derivative", "lam_scale", 0.25, 4.0),
        TuningDim("adaptation_rate", "adaptive_rate", "gamma", 0.1, 10.0),
        TuningDim("leakage", "leakage", "sigma", 0.1, 10.0),
        TuningDim("boundary_layer", "boundary_layer", "epsilon", 10 ** -0.5, 10 ** 0.5),
    )

    variant: str = spec("model", choices=("model", "inertia"), basis="ASM")
    epsilon: float = spec(0.316, lo=1e-6, hi=10.0, basis="DER", doc="√δ")
    gamma: tuple[float, ...] = spec((2.0,) * 8, lo=0.0, hi=1e4, basis="ASM")
    sigma: tuple[float, ...] = spec((0.5,) * 8, lo=0.0, hi=1e4, basis="ASM")
    k_hat0: tuple[float, ...] = spec((0.1,) * 8, lo=1e-9, hi=1e4, basis="ASM")
    phi_scale: float = spec(1.0, lo=1e-3, hi=1e3, basis="ASM", doc="× the shared Φ on x, y, z: 1 keeps the tuning "
                            "rule's shared sliding variable (a tuned gain set may move it)")
    lam_scale: float = spec(1.0, lo=1e-3, hi=1e3, basis="ASM", doc="× the shared Λ (K) on x, y, z, as phi_scale")


@dataclass(frozen=True)
class PidGains(Section):
    """A PX4-style cascade (position P → velocity PID → attitude), PX4's default magnitudes."""

    # a PID has no adaptation and no boundary layer: its kinds are P, D (the velocity loop's P
    # acts on the position error's rate) and I
    search_space: typing.ClassVar[tuple[TuningDim, ...]] = (
        TuningDim("pos_p", "proportional", "pos_p", 0.25, 4.0),
        TuningDim("vel_p", "derivative", "vel_p", 0.25, 4.0),
        TuningDim("vel_i", "integral", "vel_i", 0.1, 10.0),
    )

    pos_p: tuple[float, ...] = spec((0.95, 0.95, 1.0), lo=0.0, hi=100.0, basis="SRC", doc="MPC_XY_P, MPC_Z_P")
    vel_p: tuple[float, ...] = spec((1.8, 1.8, 4.0), lo=0.0, hi=100.0, basis="SRC", doc="MPC_XY_VEL_P_ACC, MPC_Z_VEL_P_ACC")
    vel_i: tuple[float, ...] = spec((0.4, 0.4, 2.0), lo=0.0, hi=100.0, basis="SRC", doc="MPC_XY_VEL_I_ACC, MPC_Z_VEL_I_ACC")
    vel_d: tuple[float, ...] = spec((0.2, 0.2, 0.0), lo=0.0, hi=100.0, basis="SRC", doc="MPC_XY_VEL_D_ACC, MPC_Z_VEL_D_ACC")
    joint_p: float = spec(8.0, lo=0.0, hi=1e3, basis="ASM")
    joint_d: float = spec(0.6, lo=0.0, hi=1e3, basis="ASM")


@dataclass(frozen=True)
class ControlConfig(Section):
    output_mode: str = spec("attitude", choices=("attitude", "torque"), basis="ASM")
    hover_thrust_norm: float = spec(0.354, lo=0.05, hi=0.95, basis="DER",
                                    doc="PX4 MPC_THR_HOVER; m g / (4 × thrust_max_n) = 2.89 kg·g / 80 N on the simulated vehicle: measure yours")
    nominal_mass_kg: float = spec(2.89, lo=0.1, hi=50.0, basis="DER", doc="m̂ of the weight feed-forward: the vehicle without payload")
    max_tilt_rad: float = spec(0.6, lo=0.05, hi=1.4, basis="ASM")
    attitude_ref_filter_hz: float = spec(25.0, lo=0.0, hi=200.0, basis="ASM", doc="2nd-order differentiator of φd, θd; 0 = zero derivatives")
    hover_thrust_estimator: bool = spec(True, basis="ASM", doc="departure 4: the hover thrust estimated in flight, as "
                                        "PX4's MPC_USE_HTE (companion/core/control/hover_thrust.py); false: the configured value")
    adaptive: AdaptiveGains = _sub(AdaptiveGains)
    asmc: AsmcGains = _sub(AsmcGains)
    pid: PidGains = _sub(PidGains)


@dataclass(frozen=True)
class LoopConfig(Section):
    rate_hz: float = spec(200.0, lo=10.0, hi=2000.0, basis="ASM")
    stall_timeout_s: float = spec(0.1, lo=0.01, hi=5.0, basis="ASM", doc="guard: no new setpoint for this long → hold, then land")


@dataclass(frozen=True)
class EstimatorConfig(Section):
    """Noise figures of the state estimator and its mocap gate (companion/core/estimation.py),
    matched to the default sensor models (``sim.mocap``, ``sim.imu``)."""

    accel_noise_m_s2: float = spec(0.5, lo=1e-3, hi=100.0, basis="ASM", doc="process noise: IMU noise plus unmodelled forces")
    pos_noise_m: float = spec(0.001, lo=1e-6, hi=0.1, basis="ASM", doc="mocap position noise as seen by the filter")
    attitude_gain_per_frame: float = spec(0.05, lo=0.0, hi=1.0, basis="ASM", doc="complementary pull toward the mocap attitude per accepted frame")
    gyro_bias_gain_rad_s_per_rad: float = spec(0.002, lo=0.0, hi=1.0, basis="ASM", doc="gyro bias correction per accepted frame, per radian of attitude error")
    att_noise_rad: float = spec(0.005, lo=1e-6, hi=0.5, basis="ASM", doc="mocap attitude noise as seen by the gate: 3 × Motive's ≈ 0.1°, as pos_noise_m")
    gyro_drift_rad_s: float = spec(0.02, lo=0.0, hi=1.0, basis="ASM", doc="attitude error the gyro accumulates per second without mocap (residual bias, scale)")
    model_error_m: float = spec(0.003, lo=0.0, hi=1.0, basis="ASM", doc="the filter's own prediction error, which the gate must admit: "
                                "up to 5.6 mm at touchdown in the simulator")
    velocity_error_m_s: float = spec(0.04, lo=0.0, hi=10.0, basis="ASM", doc="velocity error an IMU-driven prediction carries away from "
                                     "mocap (IMU latency, thrust transients), so the gate widens with the time since the last accepted "
                                     "pose; small enough that a 0.3 m jump stays out for over 1 s, past safety.pose_lost_s")
    capture_time_error_s: float = spec(0.02, lo=0.0, hi=1.0, basis="ASM", doc="uncertainty of a frame's capture instant, which moves the "
                                       "measured pose along the vehicle's velocity and rotation: the driver stamps a frame when it reads "
                                       "it, so a busy host stamps it late (on the loaded emulated path a frame's innovation reaches "
                                       "83 ms × its speed), and the network part of the latency is assumed, not measured")
    gate_chi2: float = spec(30.66, lo=1.0, hi=1e3, basis="DER", doc="χ²(3) quantile at 1 − 10⁻⁶: one false rejection per 2.3 h of "
                            "120 Hz frames if the noise model held")
    smallest_jump_m: float = spec(0.1, lo=0.0, hi=5.0, basis="ASM", doc="a frame that steps off the stream by less is still the vehicle: "
                                  "the loaded emulated stream steps up to 9 cm between consecutive frames, while a marker swap or a "
                                  "reflection moves the pose by more (the glitches that matter start at 0.2 m); below it the "
                                  "filter's gain bounds the harm")
    reacquire_frames: int = spec(12, lo=2, hi=1200, basis="ASM", doc="0.1 s at 120 Hz: long enough that a burst of glitches does not "
                                 "pass for a track, and the line fit gives the velocity to ≈ 0.01 m/s at 1 mm noise, at little "
                                 "delay once landing has begun; a line needs 2")


@dataclass(frozen=True)
class MocapSensorConfig(Section):
    rate_hz: float = spec(120.0, lo=1.0, hi=1000.0, basis="SRC")
    latency_s: float = spec(0.010, lo=0.0, hi=0.5, basis="ASM", doc="8–15 ms total to the Pi")
    pos_noise_m: float = spec(0.0003, lo=0.0, hi=0.1, basis="ASM")
    att_noise_rad: float = spec(0.0017, lo=0.0, hi=0.1, basis="ASM", doc="≈ 0.1°")
    dropout_prob: float = spec(0.001, lo=0.0, hi=1.0, basis="ASM", doc="per frame")


@dataclass(frozen=True)
class ImuSensorConfig(Section):
    rate_hz: float = spec(250.0, lo=10.0, hi=8000.0, basis="ASM", doc="PX4 publishes sensor_combined at ≈ 250 Hz over MAVLink HIGHRES_IMU")
    gyro_noise_rad_s: float = spec(0.003, lo=0.0, hi=1.0, basis="ASM")
    gyro_bias_rad_s: float = spec(0.002, lo=0.0, hi=1.0, basis="ASM")
    accel_noise_m_s2: float = spec(0.05, lo=0.0, hi=10.0, basis="ASM")
    accel_bias_m_s2: float = spec(0.02, lo=0.0, hi=10.0, basis="ASM")
    vibration_accel_m_s2_per_n: float = spec(0.15, lo=0.0, hi=10.0, basis="ASM", doc="per rotor, at its rotation rate, "
                                             "per newton of its thrust (imbalance ∝ ω² ∝ thrust): ≈ 1 m/s² each at hover")
    vibration_gyro_rad_s_per_n: float = spec(0.005, lo=0.0, hi=1.0, basis="ASM", doc="the same for the gyro")
    blade_pass_ratio: float = spec(0.5, lo=0.0, hi=5.0, basis="ASM", doc="amplitude at twice the rotation rate "
                                   "(two-blade pass) relative to the rotation rate's")
    rotor_hz_per_sqrt_n: float = spec(28.0, lo=1.0, hi=500.0, basis="ASM", doc="rotation rate per √thrust: ≈ 75 Hz "
                                      "(4500 rpm) for a 14\" prop at 7 N")


@dataclass(frozen=True)
class EncoderConfig(Section):
    counts_per_rev: int = spec(4096, lo=16, hi=1 << 20, basis="SRC", doc="XM430: 0.088° per pulse")


@dataclass(frozen=True)
class WindConfig(Section):
    steady_n: tuple[float, ...] = spec((0.15, 0.0, 0.0), lo=-50.0, hi=50.0, basis="ASM", doc="light indoor draught, world force")
    gust_std_n: float = spec(0.1, lo=0.0, hi=50.0, basis="ASM")
    gust_time_constant_s: float = spec(1.0, lo=0.01, hi=100.0, basis="ASM")


@dataclass(frozen=True)
class OpeningConfig(Section):
    """The gripper's opening routine (companion/core/release.py); calibrate every threshold on the rig."""

    wind_motor_v: float = spec(4.9, lo=0.5, hi=12.0, basis="ASM", doc="average motor voltage winding in (400/600 duty at 7.4 V)")
    unwind_motor_v: float = spec(4.9, lo=0.5, hi=12.0, basis="ASM")
    min_supply_v: float = spec(5.5, lo=0.0, hi=40.0, basis="ASM", doc="refuse to start below this Jrk VIN")
    spin_up_s: float = spec(0.06, lo=0.0, hi=1.0, basis="ASM", doc="ignore the inrush current this long after starting to wind")
    baseline_window_s: float = spec(0.1, lo=0.01, hi=1.0, basis="ASM", doc="learn the no-load current over this window")
    snap_rise_a: float = spec(0.035, lo=0.001, hi=2.0, basis="ASM", doc="current rise above no-load that means the line is loaded")
    snap_fall_fraction: float = spec(0.5, lo=0.05, hi=1.0, basis="ASM", doc="fraction of the rise that must fall away at the snap")
    snap_fall_hold_s: float = spec(0.012, lo=0.0, hi=0.5, basis="ASM")
    min_snap_travel_m: float = spec(0.001, lo=0.0, hi=0.05, basis="ASM", doc="line wound in before a snap can count")
    stall_current_a: float = spec(0.26, lo=0.01, hi=5.0, basis="ASM", doc="≈ 0.13 N·m at the output on the recalled torque constant")
    stall_hold_s: float = spec(0.04, lo=0.0, hi=1.0, basis="ASM")
    stall_speed_m_s: float = spec(0.0005, lo=0.0, hi=0.05, basis="ASM", doc="a loaded spool slower than this counts as stopped")
    max_no_load_travel_m: float = spec(0.015, lo=0.001, hi=0.2, basis="ASM", doc="this much line with no load means a broken or slipping cable")
    encoder_timeout_s: float = spec(0.25, lo=0.01, hi=5.0, basis="ASM", doc="driven with no counts this long: the encoder is missing")
    open_circuit_current_a: float = spec(0.03, lo=0.0, hi=1.0, basis="ASM")
    open_circuit_hold_s: float = spec(0.05, lo=0.0, hi=1.0, basis="ASM")
    wind_speed_m_s: float = spec(0.0078, lo=1e-4, hi=0.5, basis="DER", doc="no-load line speed winding in (31 rpm at 6 V, 3 mm spool); degraded mode only")
    unwind_m: float = spec(0.0005, lo=0.0, hi=0.05, basis="ASM", doc="line paid out beyond where the routine started, so that the cables are slack again and the band can curl")
    unwind_speed_m_s: float = spec(0.0078, lo=1e-4, hi=0.5, basis="DER", doc="timed unwind when there is no encoder")
    settle_s: float = spec(0.05, lo=0.0, hi=1.0, basis="ASM")
    max_attempts: int = spec(2, lo=1, hi=5, basis="ASM", doc="winding attempts before a jam is reported")
    comm_timeout_s: float = spec(0.1, lo=0.005, hi=2.0, basis="ASM", doc="no fresh spool sample this long: stop")
    timeout_s: float = spec(4.0, lo=0.1, hi=60.0, basis="ASM")


@dataclass(frozen=True)
class GripperConfig(Section):
    """The bistable gripper; see sim/gripper.py for where each figure comes from."""

    pretension_n: float = spec(2.37, lo=0.0, hi=5.0, basis="SRC")
    band_length_m: float = spec(0.210, lo=0.05, hi=0.5, basis="SRC")
    support_distance_m: float = spec(0.140, lo=0.05, hi=0.3, basis="SRC")
    contact_stiffness_n_m: float = spec(3000.0, lo=10.0, hi=1e6, basis="ASM")
    contact_damping_n_s_m: float = spec(20.0, lo=0.0, hi=1e4, basis="ASM")
    activation_time_centre_s: float = spec(0.10, lo=0.0, hi=1.0, basis="ASM", doc="T0; the maximum 0.17 s at 35 mm is SRC")
    capture_radius_m: float = spec(0.040, lo=0.0, hi=0.2, basis="ASM")
    hold_force_n: float = spec(20.0, lo=0.0, hi=500.0, basis="ASM")
    spool_radius_m: float = spec(0.003, lo=0.0005, hi=0.05, basis="ASM")
    cable_slack_m: float = spec(0.002, lo=0.0, hi=0.05, basis="ASM")
    flatten_travel_m: float = spec(0.007, lo=0.0, hi=0.05, basis="ASM", doc="line to wind in, past the slack, before the band snaps flat")
    band_width_m: float = spec(0.0275, lo=0.005, hi=0.2, basis="SRC", doc="210 × 27.5 × 0.5 mm spring-steel band")
    opening_force_n: float = spec(20.0, lo=0.1, hi=200.0, basis="ASM", doc="line tension at the snap; the paper gives opening forces only in a figure")
    flat_stop_travel_m: float = spec(0.004, lo=0.0, hi=0.05, basis="ASM", doc="line wound past the snap before the flat band bottoms out (outer beams 4 mm lower, SRC)")
    stop_stiffness_n_m: float = spec(2.0e4, lo=10.0, hi=1e7, basis="ASM", doc="line stiffness once the flat band rests on the base")
    capture_gap_m: float = spec(0.015, lo=0.0, hi=0.2, basis="ASM", doc="object surface farther than this from the band face during the curl is missed")
    trigger_confirm_steps: int = spec(2, lo=1, hi=100, basis="ASM", doc="consecutive physics steps with F_n ≥ F_tr before the band curls")
    opening: OpeningConfig = _sub(OpeningConfig)


@dataclass(frozen=True)
class AeroConfig(Section):
    """Aerodynamic disturbances that grow with the state (sim/plant.py, ``Plant._aero`` and ``_ground_effect_gains``, says where each comes from)."""

    enabled: bool = spec(True, basis="ASM")
    air_density_kg_m3: float = spec(1.2, lo=0.5, hi=1.5, basis="SRC", doc="ISA sea level, 20 °C ≈ 1.20")
    prop_radius_m: float = spec(0.178, lo=0.02, hi=1.0, basis="DER", doc="14\" props (SunnySky V4006 on the S-650)")
    rotor_plane_height_m: float = spec(0.05, lo=-0.5, hi=0.5, basis="ASM", doc="rotor discs above the base COM")
    downwash_exposure: float = spec(0.3, lo=0.0, hi=1.0, basis="ASM", doc="share of the fully developed wake's dynamic "
                                    "pressure the arm sees: it lies between the discs, in the wakes' edges")
    arm_width_m: float = spec(0.03, lo=0.0, hi=0.2, basis="ASM", doc="frontal width of each link under the wake")
    drag_coefficient: float = spec(1.2, lo=0.0, hi=3.0, basis="SRC", doc="a circular cylinder across the flow, Re ≈ 10⁴")
    rotor_drag_per_s: float = spec(0.15, lo=0.0, hi=5.0, basis="ASM", doc="induced (momentum) drag of the rotors: a "
                                   "horizontal force −m·c·v in the rotor plane, scaled by thrust ÷ hover thrust")
    body_drag_area_m2: float = spec(0.05, lo=0.0, hi=2.0, basis="ASM", doc="Cd·A of the frame, battery and arm, each axis")
    ground_effect: bool = spec(True, basis="ASM", doc="Cheeseman–Bennett thrust gain over the floor and the object's stand")
    stand_top_radius_m: float = spec(0.12, lo=0.0, hi=1.0, basis="ASM", doc="the stand under a lying object, seen by the rotors")


@dataclass(frozen=True)
class SimConfig(Section):
    physics_rate_hz: float = spec(1000.0, lo=100.0, hi=20000.0, basis="ASM")
    ground_stiffness_n_m: float = spec(2.0e4, lo=100.0, hi=1e7, basis="ASM")
    ground_damping_n_s_m: float = spec(800.0, lo=0.0, hi=1e6, basis="ASM")
    ground_friction: float = spec(0.6, lo=0.0, hi=5.0, basis="ASM")
    sensors_enabled: bool = spec(True)
    disturbances_enabled: bool = spec(True)
    mocap: MocapSensorConfig = _sub(MocapSensorConfig)
    imu: ImuSensorConfig = _sub(ImuSensorConfig)
    encoder: EncoderConfig = _sub(EncoderConfig)
    wind: WindConfig = _sub(WindConfig)
    aero: AeroConfig = _sub(AeroConfig)


@dataclass(frozen=True)
class TruthTolerances(Section):
    """How far the real vehicle may be from this file: ``--truth randomized`` draws each figure
    uniformly within ± its tolerance (ranges as [lo, hi]). Every default is ASM unless tagged:
    a lab that has weighed and measured its rig narrows them."""

    body_mass_rel: float = spec(0.10, lo=0.0, hi=0.5, basis="ASM", doc="battery variants, cabling, fasteners")
    link_mass_rel: float = spec(0.15, lo=0.0, hi=0.5, basis="ASM", doc="brackets, horn screws, cable runs")
    inertia_rel: float = spec(0.25, lo=0.0, hi=0.9, basis="ASM", doc="never measured on most rigs")
    com_offset_m: float = spec(0.01, lo=0.0, hi=0.1, basis="ASM", doc="base COM from the rotor centre, each body axis")
    arm_mount_offset_m: float = spec(0.01, lo=0.0, hi=0.1, basis="ASM", doc="shoulder joint from its nominal mount, x and z")
    link_com_rel: float = spec(0.15, lo=0.0, hi=0.5, basis="ASM")
    rotor_thrust_rel: float = spec(0.04, lo=0.0, hi=0.3, basis="ASM", doc="per rotor: prop and motor spread of k_f")
    hover_thrust_rel: float = spec(0.06, lo=0.0, hi=0.3, basis="ASM", doc="all rotors: the configured hover thrust against "
                                   "the true one (battery charge, ESC calibration)")
    rotor_time_constant_s: tuple[float, ...] = spec((0.03, 0.06), lo=0.0, hi=0.5, basis="ASM",
                                                    doc="range per rotor: 0.03–0.06 s for 14\" props (reference §7)")
    imu_misalignment_rad: float = spec(0.01, lo=0.0, hi=0.2, basis="ASM", doc="IMU mounting, each axis (≈ 0.6°)")
    servo_backlash_rad: tuple[float, ...] = spec((0.0, 0.0044), lo=0.0, hi=0.1, basis="SRC",
                                                 doc="range: up to the XM series' 15 arcmin (0.25°, e-Manual)")
    servo_compliance_rad_per_nm: tuple[float, ...] = spec((0.0, 0.02), lo=0.0, hi=1.0, basis="ASM",
                                                          doc="range: horn and bracket flex outside the servo's encoder")

    def check(self) -> None:
        for name in ("rotor_time_constant_s", "servo_backlash_rad", "servo_compliance_rad_per_nm"):
            lo, hi = getattr(self, name)
            if not lo <= hi:
                raise field_error(f"{section_path(self)}{name}", (lo, hi), "lower end must not exceed the upper")


@dataclass(frozen=True)
class SafetyConfig(Section):
    pose_stale_s: float = spec(0.15, lo=0.005, hi=5.0, basis="DER", doc="mocap older than this → hold on the inertial "
                               "estimate: 18 frames at Motive's 120 Hz, well inside EKF2's 0.4 s vision budget")
    pose_lost_s: float = spec(0.75, lo=0.01, hi=10.0, basis="DER", doc="older than this → land: a 0.5 s gap is flown "
                              "through on the IMU (≈ 2 cm of drift at a 0.2 m/s² bias), a 1 s gap is not")
    imu_stale_s: float = spec(0.15, lo=0.005, hi=5.0, basis="DER", doc="30 HIGHRES_IMU samples at 200 Hz")
    joints_stale_s: float = spec(0.15, lo=0.005, hi=5.0, basis="DER", doc="7 reads at the arm driver's slowest (50 Hz) cycle")
    confirm_ticks: int = spec(2, lo=1, hi=20, basis="ASM", doc="a hold-class fault must be seen on this many "
                              "consecutive ticks: one late sample on a busy host is not a failsafe")
    link_lost_s: float = spec(3.0, lo=1.5, hi=30.0, basis="DER", doc="no autopilot HEARTBEAT (1 Hz) or telemetry for this "
                              "long: the link counts as lost (3 missed heartbeats; MAVSDK's own heartbeat timeout is 3 s)")
    geofence_min_m: tuple[float, ...] = spec((-3.0, -3.0, -0.1), lo=-1e3, hi=1e3, basis="ASM")
    geofence_max_m: tuple[float, ...] = spec((3.0, 3.0, 3.0), lo=-1e3, hi=1e3, basis="ASM")
    max_tilt_rad: float = spec(0.8, lo=0.05, hi=1.5, basis="ASM")
    max_rate_rad_s: float = spec(6.0, lo=0.1, hi=50.0, basis="ASM")
    hold_s: float = spec(2.0, lo=0.0, hi=60.0, basis="ASM", doc="hold this long before landing when the fault persists")
    land_speed_m_s: float = spec(0.4, lo=0.05, hi=3.0, basis="ASM")
    max_position_error_m: float = spec(1.0, lo=0.05, hi=20.0, basis="ASM")
    max_speed_m_s: float = spec(5.0, lo=0.1, hi=50.0, basis="ASM", doc="the fastest the vehicle can move: a mocap pose "
                                "implying more is rejected (missions may command up to 5 m/s)")
    max_accel_m_s2: float = spec(20.0, lo=0.5, hi=200.0, basis="ASM", doc="the hardest the vehicle can accelerate: a mocap "
                                 "pose implying more is rejected (4 × 20 N on 2.89 kg − g ≈ 18 m/s² straight up)")

    def check(self) -> None:
        if not self.pose_stale_s < self.pose_lost_s:
            raise field_error(f"{section_path(self)}pose_lost_s", self.pose_lost_s, f"must exceed pose_stale_s = {self.pose_stale_s}")
        for i, (lo, hi) in enumerate(zip(self.geofence_min_m, self.geofence_max_m)):
            if not lo < hi:
                raise field_error(f"{section_path(self)}geofence_max_m[{i}]", hi, f"must exceed geofence_min_m[{i}] = {lo}")


@dataclass(frozen=True)
class LandingConfig(Section):
    """The companion's own landing (companion/core/flight_core.py): touchdown, spool-down, hand-over."""

    touchdown_height_m: float = spec(0.03, lo=0.005, hi=0.5, basis="ASM", doc="within this of the resting height ...")
    touchdown_speed_m_s: float = spec(0.1, lo=0.01, hi=1.0, basis="ASM", doc="... and slower than this ...")
    touchdown_hold_s: float = spec(0.5, lo=0.0, hi=10.0, basis="ASM", doc="... for this long: touched down, disarm")
    below_rest_m: float = spec(0.05, lo=0.0, hi=0.5, basis="ASM", doc="the landing reference ends this far under the "
                               "resting height, to press the feet down")
    spool_down_height_m: float = spec(0.06, lo=0.0, hi=1.0, basis="ASM", doc="landing this close to the resting "
                                      "height: ramp the thrust down (the law would hover the vehicle weightless there)")
    spool_down_s: float = spec(1.0, lo=0.1, hi=10.0, basis="ASM", doc="from full to no thrust, like PX4's land "
                               "detector sequence")
    timeout_s: float = spec(30.0, lo=1.0, hi=600.0, basis="ASM", doc="a companion landing not finished by then is "
                            "handed to the autopilot")


@dataclass(frozen=True)
class HardwareConfig(Section):
    """How the vehicle's devices are set up; *where* they are attached is the site's (:class:`SiteConfig`)."""
    natnet_rigid_body: str = spec("uam", basis="ASM", doc="rigid-body name (or numeric id) in Motive")
    natnet_up_axis: str = spec("y", choices=("y", "z"), basis="SRC", doc="Motive streams Y-up by default")
    dynamixel_baud: int = spec(1_000_000, lo=9600, hi=4_500_000, basis="ASM")
    dynamixel_ids: tuple[str, ...] = spec(("1", "2"), basis="ASM")
    jrk_baud: int = spec(115200, lo=1200, hi=1_000_000, basis="ASM")
    dynamixel_watchdog_s: float = spec(0.1, lo=0.02, hi=2.54, basis="ASM", doc="servo Bus Watchdog: the servos stop this long after the bus falls silent (20 ms steps)")
    dynamixel_fast_sync_read: bool = spec(False, basis="ASM", doc="Fast Sync Read (one combined reply); needs servo firmware that has it")
    jrk_crc: bool = spec(False, basis="ASM", doc="CRC-7 on every command; must match the Jrk's 'Enable CRC' setting")
    jrk_serial_timeout_max_s: float = spec(0.1, lo=0.01, hi=1.0, basis="ASM", doc="the Jrk's serial timeout must be set (non-zero) and at most this")
    jrk_soft_current_limit_a: float = spec(0.35, lo=0.05, hi=3.0, basis="ASM", doc="written to the Jrk's RAM at start, both directions; the only current limit a 21v3 has")
    jrk_max_motor_v: float = spec(6.0, lo=1.0, hi=30.0, basis="SRC", doc="Pololu #2373 is a 6 V motor: the Jrk's max duty is set to this ÷ VIN")
    spool_encoder_counts_per_rev: float = spec(11837.0, lo=1.0, hi=1e7, basis="DER", doc="12 counts per motor rev × 986.41")
    band_switch_code: int = spec(0x100, lo=0, hi=0x2FF, basis="ASM", doc="EV_KEY or EV_SW code of the switch (0x100 = BTN_0); value 1 = band closed")


# Keys that once lived in a vehicle file's [hardware] table and now belong to the site file.
MOVED_TO_SITE = {"mavlink": "mavlink", "natnet_host": "natnet", "natnet_local": "natnet_local",
                 "natnet_multicast": "natnet_multicast", "dynamixel": "dynamixel", "jrk": "jrk",
                 "encoder": "encoder", "band_switch": "band_switch"}


@dataclass(frozen=True)
class VehicleConfig(Section):
    version: int = spec(CONFIG_VERSION, lo=CONFIG_VERSION, hi=CONFIG_VERSION)
    name: str = spec("S-650 UAM")
    body: BodyConfig = _sub(BodyConfig)
    link1: LinkConfig = _sub(LinkConfig)
    link2: Link2Config = _sub(Link2Config)
    payload: PayloadConfig = _sub(PayloadConfig)
    rotors: RotorConfig = _sub(RotorConfig)
    joints: JointsConfig = _sub(JointsConfig)
    gripper: GripperConfig = _sub(GripperConfig)
    control: ControlConfig = _sub(ControlConfig)
    loop: LoopConfig = _sub(LoopConfig)
    estimator: EstimatorConfig = _sub(EstimatorConfig)
    sim: SimConfig = _sub(SimConfig)
    truth: TruthTolerances = _sub(TruthTolerances)
    safety: SafetyConfig = _sub(SafetyConfig)
    landing: LandingConfig = _sub(LandingConfig)
    hardware: HardwareConfig = _sub(HardwareConfig)

    def check(self) -> None:
        ratio = self.sim.physics_rate_hz / self.loop.rate_hz
        if abs(ratio - round(ratio)) > 1e-9 or round(ratio) < 1:
            raise field_error("sim.physics_rate_hz", self.sim.physics_rate_hz,
                              f"must be an integer multiple of loop.rate_hz = {self.loop.rate_hz:g}")

    @property
    def total_mass_kg(self) -> float:
        return self.body.mass_kg + self.link1.mass_kg + self.link2.mass_kg


MIN_VIEWER_PREFIX = {4: 16, 6: 64}  # ASM: wider than a lab's network


@dataclass(frozen=True)
class SiteConfig(Section):
    """Where this lab attached the vehicle's devices: the one place that may name a network host.

    Read from the site file (``/etc/aerograsp/site.toml``, or the file ``$AEROGRASP_SITE`` names),
    each field overridable by the command line's endpoint flags. The shipped defaults name only
    local device files: nothing on a network is contacted until a lab writes its Motive PC here.
    """
    mavlink: str = spec("serial:///dev/ttyAMA0:921600", basis="ASM", doc="the autopilot: the Pi's UART wired to TELEM2")
    natnet: str = spec("", basis="ASM", doc="the Motive PC as HOST[:COMMAND_PORT[:DATA_PORT]]; empty: not configured, never contacted")
    natnet_local: str = spec("0.0.0.0", basis="ASM", doc="local address the mocap frames are received on")
    natnet_multicast: str = spec("239.255.42.99", basis="SRC", doc="Motive's default")
    dynamixel: str = spec("/dev/aerograsp-u2d2", basis="ASM", doc="the udev symlink of systemd/99-aerograsp.rules")
    jrk: str = spec("/dev/aerograsp-jrk", basis="ASM", doc="the udev symlink of systemd/99-aerograsp.rules")
    encoder: str = spec("/dev/input/by-path/platform-rotary@0-event", basis="ASM", doc="spool encoder input device (rotary-encoder overlay)")
    band_switch: str = spec("", basis="ASM", doc="input device of the band's closed switch; empty: none fitted")
    live: str = spec("", basis="ASM", doc="the daemon's Foxglove live view as [HOST][:PORT]; empty: off. An empty host "
                                          "is 127.0.0.1 (this computer only); the lab sees it only at the Pi's own "
                                          "address on the lab network, set here")
    live_viewers: str = spec("", basis="ASM", doc="who may watch a live view off this computer: addresses or networks "
                                                  "(CIDR), comma-separated; the service's IP allow-list lets them in")

    def check(self) -> None:
        mavlink_url(f"{section_path(self)}mavlink", self.mavlink)
        if self.live.strip():
            live_view_endpoint(f"{section_path(self)}live", self.live)
        if self.live_viewer_networks() and not (self.live.strip() and not is_loopback_host(self.live_view()[0])):
            raise field_error(f"{section_path(self)}live_viewers", self.live_viewers,
                              "names viewers of a live view that is off or on loopback: set live to this "
                              "computer's address on the lab network")
        if self.natnet:
            natnet_endpoint(f"{section_path(self)}natnet", self.natnet)

    @property
    def natnet_configured(self) -> bool:
        return bool(self.natnet)

    def live_viewer_networks(self) -> tuple[str, ...]:
        """``live_viewers`` as networks (an address is a /32 or /128)."""
        import ipaddress

        networks = []
        name = f"{section_path(self)}live_viewers"
        for item in (part.strip() for part in self.live_viewers.split(",")):
            if not item:
                continue
            try:
                network = ipaddress.ip_network(item, strict=False)
            except ValueError:
                raise field_error(name, item, "must be an IP address or a network in CIDR notation (ADDRESS/BITS)") from None
            widest = MIN_VIEWER_PREFIX[network.version]
            if network.prefixlen < widest:
                raise field_error(name, item, f"is wider than /{widest}: the service's IP allow-list is not per port, "
                                              "so name the lab's own subnet or hosts")
            networks.append(str(network))
        return tuple(networks)

    def live_view(self) -> tuple[str, int] | None:
        """(host, port) of the daemon's live view, or None when it is off (empty)."""
        return live_view_endpoint("live", self.live) if self.live.strip() else None

    def natnet_server(self) -> tuple[str, int, int | None]:
        """(host, command port, data port or None); only when :attr:`natnet_configured`."""
        return natnet_endpoint("natnet", self.natnet)


DEFAULT_SITE_PATH = Path("/etc/aerograsp/site.toml")
SITE_ENV = "AEROGRASP_SITE"
ENDPOINT_FLAGS = ("mavlink", "natnet", "dynamixel", "jrk")  # the site fields the command line can set


def site_path() -> Path | None:
    """The site file in force: ``$AEROGRASP_SITE`` when set, else /etc/aerograsp/site.toml when it exists."""
    env = os.environ.get(SITE_ENV, "")
    if env:
        return Path(env)
    return DEFAULT_SITE_PATH if DEFAULT_SITE_PATH.is_file() else None


def load_site(path: str | Path | None = None, overrides: Mapping[str, str | None] | None = None) -> SiteConfig:
    """The validated site: ``path`` (default :func:`site_path`), then the command line's endpoint flags."""
    p = Path(path) if path is not None else site_path()
    data: dict[str, Any] = {}
    if p is not None:
        data = read_toml(p, "site file")
        if not isinstance(data, dict):
            raise ConfigError(f"site file {p}: must be a TOML table")
    flags = {k: v for k, v in (overrides or {}).items() if v is not None}
    unknown = sorted(set(flags) - set(ENDPOINT_FLAGS))
    if unknown:
        raise ConfigError(f"endpoint {unknown[0]!r}: unknown (allowed: {', '.join(ENDPOINT_FLAGS)})")
    for name, value in flags.items():
        if name == "mavlink":
            mavlink_url("--mavlink", value)
        elif name == "natnet":
            natnet_endpoint("--natnet", value)
        elif not value.strip():
            raise field_error(f"--{name}", value, "must name a device file")
    try:
        return build_section(SiteConfig, {**data, **flags})
    except ConfigError as exc:
        raise ConfigError(f"site file {p}: {exc}" if p is not None else str(exc)) from None


def read_toml(p: Path, what: str) -> Any:
    """A TOML file's table, or one ConfigError line naming the file and what is wrong with it."""
    text = read_text_file(what, p)
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{what} {p}: not valid TOML ({exc})") from None


DEFAULT_VEHICLE = "s650"


def vehicle_path(name: str = DEFAULT_VEHICLE) -> Path:
    return Path(str(resources.files("companion") / "vehicles" / f"{name}.toml"))


def parse_vehicle(data: Mapping[str, Any], source: str = "<mapping>") -> VehicleConfig:
    hardware = data.get("hardware")
    if isinstance(hardware, Mapping):
        moved = sorted(set(hardware) & set(MOVED_TO_SITE))
        if moved:
            raise ConfigError(f"{source}: hardware.{moved[0]}: where a device is attached belongs to the site file, "
                              f"not the vehicle: set {MOVED_TO_SITE[moved[0]]} = ... in {DEFAULT_SITE_PATH} "
                              f"(or ${SITE_ENV}, or the command line's endpoint flags)")
    try:
        return build_section(VehicleConfig, data)
    except ConfigError as exc:
        raise ConfigError(f"{source}: {exc}") from None


def load_vehicle(path: str | Path | None = None) -> VehicleConfig:
    """Read and validate a vehicle file (default: the shipped S-650)."""
    p = Path(path) if path is not None else vehicle_path()
    return parse_vehicle(read_toml(p, "vehicle config"), str(p))


def with_changes(section: Any, **changes: Any) -> Any:
    """A validated copy of a section with some fields replaced (tests, Monte Carlo)."""
    new = dataclasses.replace(section, **changes)
    object.__setattr__(new, "_path", section_path(section))
    return new
