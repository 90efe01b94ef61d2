"""The bistable gripper as an event model, and the gearmotor that opens it.

The paper characterises its gripper by a handful of measured numbers (section II.C); this module
turns them into a model the plant can step. Tags: SRC = the paper or a datasheet, DER =
arithmetic on those, RECALL = a datasheet figure quoted from memory (check it), ASM = an
assumption to measure on a real gripper.

Trigger force, ``F_tr(P, d) = F_tr0(P) · g(|d|)`` (P = spring pretension, d = contact offset
along the band from its centre):

* ``F_tr0(P) = 4.05 N · exp(−P / 1.43 N)``
  - 4.05 ± 0.11 N without pretension, 140 mm support distance, load centred — SRC;
  - 0.5–1 N over the chosen 2–2.5 N pretension range, 2.37 N used — SRC;
  - a "steep drop" from 0 to 1.25 N and a gradual one up to 3.21 N — SRC (the values are only
    in a figure);
  - the exponential shape, through F_tr0(2.0 N) = 1.0 N (so 1.43 N = 2 N / ln 4.05) — ASM;
  - hence 1.69 / 1.05 / 0.77 / 0.43 N at P = 1.25 / 1.93 / 2.37 / 3.21 N — DER (from the fit).
* ``g(d) = 1 + 0.25 (d / 40 mm)²`` up to 40 mm, then ``1.25 + 2.75 (d − 40 mm) / 20 mm``
  - "a small effect below 40 mm", "almost quadruples at 60 mm" (g(60 mm) = 4) — SRC;
  - the 0.25 at 40 mm, the quadratic and linear pieces — ASM;
  - continued linearly to half the support distance (70 mm), beyond which the contact is outside
    the inner beams and cannot push the slider down: no trigger there — DER/ASM.
  The paper's "80 mm tolerance" (SRC) is the ±40 mm span where g ≤ 1.25.
* Not used: the paper's support-distance fit ``y = 0.008x² − 0.24x + 20.66`` (N, x in mm). As
  printed it gives 38.9 / 63.9 / 98.9 / 143.9 N at 65 / 90 / 115 / 140 mm, rising with x, while
  the text measures its *minimum*, 4.05 N, at 140 mm; read as 0.0008x² it falls, but to 2.74 N at
  140 mm, still not the 4.05 N measured. Only the measured 4.05 N at 140 mm is used, so the
  support distance enters only through the reach (half of it).

Activation time, ``T_act(d) = T0 + (0.17 s − T0) · min(|d|, 35 mm) / 35 mm``: it rises with the
offset and is longest, 0.17 ± 0.005 s, at the largest filmed offset of 35 mm (240 fps) — SRC;
T0 at the centre is not stated (``GripperConfig.activation_time_centre_s``, 0.10 s) — ASM; the
linear rise and the constant beyond 35 mm — ASM.

States (:class:`BandState`): OPEN_ARMED (flat) → TRIGGERING (curling for T_act) →
CLOSED_HOLDING or CLOSED_EMPTY → OPENING (wound flat) → OPEN_ARMED.

Opening, in terms of the line wound onto the spool ``L`` (0 at rest, both cables equal — SRC):

* curled band: the line goes taut at ``L = slack``; its tension rises linearly to
  ``opening_force_n`` at ``L = slack + flatten_travel``, where the band snaps flat and any payload
  is let go — ASM (the paper gives opening forces only in a figure);
* flat band: the snap leaves the line slack; it bottoms out ``flat_stop_travel_m`` further on
  (the outer beams sit 4 mm below the inner ones — SRC; using that as line travel — ASM) and then
  rises with ``stop_stiffness_n_m`` — ASM;
* the band can curl only while ``L ≤ slack``: curling pulls line out of the spool, and with the
  line wound in the slider is held up. So after opening, the band re-arms only once the line is
  unwound back to the slack or less.

One physics step of the plant, in this order (all calls take a leading batch dimension)::

    tension_n = gripper.line_tension_n(spool.line_at_band_m)
    spool.step(dt_s, duty, tension_n)
    contact = band_contact(tip_enu_m, R_enu_band, tip_vel_enu_m_s, obj, cfg.gripper)  # not the held object
    events = gripper.step(dt_s, contact, spool.line_at_band_m, payload_load_n)
    force_on_band_enu_n = gripper.reaction(contact).force_on_band_enu_n

Pure numpy: no I/O, no clocks; the gripper's own ``t_s`` is the sum of the steps.
"""

from __future__ import annotations

import dataclasses
import enum
import math
from dataclasses import dataclass

import numpy as np

from companion.config import GripperConfig
from companion.errors import InputRejected
from companion.frames import GRAVITY_M_S2
from companion.validation import finite_float, finite_vector, one_of, require_finite_array

# --- trigger force and activation time ---------------------------------------------------------

F_TR_NO_PRETENSION_N = 4.05  # SRC: 4.05 ± 0.11 N, 140 mm support distance, centred load
# ASM: the exponential passes through F_tr0(2.0 N) = 1.0 N, the upper end of the paper's band
PRETENSION_SCALE_N = 2.0 / math.log(F_TR_NO_PRETENSION_N / 1.0)  # ≈ 1.43 N (DER)
REFERENCE_SUPPORT_DISTANCE_M = 0.140  # SRC: the base the characterisation used
OFFSET_KNEE_M = 0.040  # SRC: little effect below 40 mm
GAIN_AT_KNEE = 1.25  # ASM
OFFSET_QUADRUPLE_M = 0.060  # SRC
GAIN_AT_QUADRUPLE = 4.0  # SRC: "almost quadruples" at 60 mm
ACTIVATION_MAX_S = 0.17  # SRC: 0.17 ± 0.005 s, the longest measured
ACTIVATION_MAX_OFFSET_M = 0.035  # SRC: the largest filmed offset


def trigger_force_n(pretension_n, offset_m, support_distance_m: float = REFERENCE_SUPPORT_DISTANCE_M):
    """Force needed to curl the band, N; ``inf`` beyond half the support distance (no trigger).

    Broadcasts over arrays; a NaN offset (no contact) gives ``inf``.
    """
    pretension = np.asarray(pretension_n, dtype=float)
    distance = np.abs(np.asarray(offset_m, dtype=float))
    slope_per_m = (GAIN_AT_QUADRUPLE - GAIN_AT_KNEE) / (OFFSET_QUADRUPLE_M - OFFSET_KNEE_M)
    gain = np.where(distance <= OFFSET_KNEE_M,
                    1.0 + (GAIN_AT_KNEE - 1.0) * (distance / OFFSET_KNEE_M) ** 2,
                    GAIN_AT_KNEE + slope_per_m * (distance - OFFSET_KNEE_M))
    force = F_TR_NO_PRETENSION_N * np.exp(-pretension / PRETENSION_SCALE_N) * gain
    return np.where(distance <= 0.5 * support_distance_m, force, np.inf)[()]


def activation_time_s(offset_m, t_centre_s: float):
    """Time the band takes to curl, s: ``t_centre_s`` at the centre, rising to 0.17 s at 35 mm."""
    fraction = np.minimum(np.abs(np.asarray(offset_m, dtype=float)), ACTIVATION_MAX_OFFSET_M) / ACTIVATION_MAX_OFFSET_M
    t_far_s = max(t_centre_s, ACTIVATION_MAX_S)
    return (t_centre_s + (t_far_s - t_centre_s) * fraction)[()]


class BandState(enum.IntEnum):
    OPEN_ARMED = 0  # flat, ready to trigger
    TRIGGERING = 1  # curling, for T_act
    CLOSED_HOLDING = 2  # curled around the payload
    CLOSED_EMPTY = 3  # curled, nothing inside
    OPENING = 4  # wound flat; re-arms once the line is unwound to the slack


# --- objects and band contact ------------------------------------------------------------------

OBJECT_KINDS = ("lying", "standing")


@dataclass(frozen=True)
class SceneObject:
    """A cylinder to grasp.

    ``"lying"``: axis horizontal along ``axis_heading_rad`` (from ENU east, anticlockwise),
    resting on a stand whose top is at ``support_height_m``. ``"standing"``: axis vertical,
    resting on the floor at its bottom face. Either stays where it is until the band holds it.
    """

    kind: str
    centre_enu_m: tuple[float, ...]
    radius_m: float
    length_m: float
    mass_kg: float
    axis_heading_rad: float = 0.0

    def __post_init__(self) -> None:
        one_of("SceneObject.kind", self.kind, OBJECT_KINDS)
        object.__setattr__(self, "centre_enu_m", finite_vector("SceneObject.centre_enu_m", self.centre_enu_m, 3))
        object.__setattr__(self, "radius_m", finite_float("SceneObject.radius_m", self.radius_m, 1e-4, 1.0))
        object.__setattr__(self, "length_m", finite_float("SceneObject.length_m", self.length_m, 1e-4, 2.0))
        object.__setattr__(self, "mass_kg", finite_float("SceneObject.mass_kg", self.mass_kg, 0.0, 20.0))
        object.__setattr__(self, "axis_heading_rad",
                           finite_float("SceneObject.axis_heading_rad", self.axis_heading_rad, -2 * math.pi, 2 * math.pi))

    @property
    def axis_enu(self) -> np.ndarray:
        if self.kind == "standing":
            return np.array([0.0, 0.0, 1.0])
        return np.array([math.cos(self.axis_heading_rad), math.sin(self.axis_heading_rad), 0.0])

    @property
    def support(self) -> str:
        return "stand" if self.kind == "lying" else "floor"

    @property
    def support_height_m(self) -> float:
        """Height of the surface the object rests on."""
        drop_m = self.radius_m if self.kind == "lying" else 0.5 * self.length_m
        return self.centre_enu_m[2] - drop_m

    def tipping_force_n(self, push_height_m: float) -> float:
        """Horizontal push at ``push_height_m`` (world z) that tips a standing object over its rim.

        Moments about the bottom rim: F·h = m·g·r. A lying object sits in its stand: ``inf``.
        """
        lever_m = push_height_m - self.support_height_m
        if self.kind == "lying" or lever_m <= 0.0:
            return math.inf
        return self.mass_kg * GRAVITY_M_S2 * self.radius_m / lever_m


@dataclass(frozen=True)
class BandContact:
    """Penalty contact between the flat band face and one object (arrays over the batch)."""

    in_contact: np.ndarray  # bool
    normal_force_n: np.ndarray  # ≥ 0, compressive
    penetration_m: np.ndarray
    offset_m: np.ndarray  # contact point along the band's x from its centre; NaN without contact
    point_enu_m: np.ndarray  # (..., 3) on the band face; NaN without contact
    force_on_band_enu_n: np.ndarray  # (..., 3)
    object_lateral_m: np.ndarray  # the object's axis along the band's x from its centre
    object_gap_m: np.ndarray  # the object's lowest point above the face's plane, along its normal (< 0: pressed in)


_E_X = np.array([1.0, 0.0, 0.0])
_E_Z = np.array([0.0, 0.0, 1.0])
_XY = np.array([1.0, 1.0, 0.0])
_INF_Z = np.array([0.0, 0.0, np.inf])


def _feasible_interval(start, rate, v_min, v_max, half_length_m):
    """The parameters s in [−half_length, half_length] with v_min ≤ start + s·rate ≤ v_max on every
    axis (last axis of the arrays), as (lo, hi); empty when lo ≥ hi."""
    moving = np.abs(rate) > 1e-12
    safe_rate = np.where(moving, rate, 1.0)
    s1, s2 = (v_min - start) / safe_rate, (v_max - start) / safe_rate
    unbounded = np.where((start >= v_min) & (start <= v_max), np.inf, -np.inf)  # a fixed axis: all or none
    lo = np.where(moving, np.minimum(s1, s2), -unbounded).max(axis=-1)
    hi = np.where(moving, np.maximum(s1, s2), unbounded).min(axis=-1)
    return np.maximum(lo, -half_length_m), np.minimum(hi, half_length_m)


def band_contact(band_centre_enu_m, R_enu_band, band_vel_enu_m_s, obj: SceneObject, cfg: GripperConfig,
                 object_centre_enu_m=None) -> BandContact:
    """Compressive contact of ``obj`` on the band face.

    Band frame (columns of ``R_enu_band``): x the band's long axis, y across it, z the outward
    normal of the face; the face is the ``band_length_m × band_width_m`` rectangle at z = 0 around
    ``band_centre_enu_m`` (the tip of link 2). The object's surface line nearest the face is
    clipped to the rectangle; where it is pushed through the face, the depth of its deepest point
    is the penetration δ, and the middle of the pushed-through part is the contact point (ASM).
    ``F_n = max(0, k·δ + c·δ̇)``, δ̇ from the band centre's velocity along its normal (the object
    is at rest). Band edges do not collide (ASM). Leading batch dimensions on the band pose;
    ``object_centre_enu_m`` (..., 3), where the trials of a batch have the object elsewhere,
    replaces ``obj.centre_enu_m``.
    """
    centre = np.asarray(band_centre_enu_m, dtype=float)
    rot = np.asarray(R_enu_band, dtype=float)
    rot_t = np.swapaxes(rot, -1, -2)
    object_centre = obj.centre_enu_m if object_centre_enu_m is None else object_centre_enu_m
    c = (rot_t @ (np.asarray(object_centre) - centre)[..., None])[..., 0]  # object centre, band frame
    a = rot_t @ obj.axis_enu  # object axis, band frame
    half_length_m, radius_m = 0.5 * obj.length_m, obj.radius_m

    # The object's surface line nearest the face: start + s·a, |s| ≤ half_length. It lies one
    # radius from the axis, across it, towards the face; with the axis along the normal (an end
    # face towards the band) it is the end-face point nearest the band centre.
    across = _E_Z - a[..., 2:3] * a
    across_norm = np.sqrt((across * across).sum(axis=-1, keepdims=True))
    radial = c * _XY
    radial_norm = np.sqrt((radial * radial).sum(axis=-1, keepdims=True))
    end_on = across_norm <= 1e-9
    unit_radial = np.where(radial_norm > 1e-12, radial / np.maximum(radial_norm, 1e-12), _E_X)
    unit_across = np.where(end_on, unit_radial, across / np.maximum(across_norm, 1e-9))
    start = c - np.where(end_on, np.minimum(radius_m, radial_norm), radius_m) * unit_across

    # ... over the face and pushed through it (z < 0)
    v_max = np.array([0.5 * cfg.band_length_m, 0.5 * cfg.band_width_m, 0.0])
    lo, hi = _feasible_interval(start, a, -v_max * _XY - _INF_Z, v_max, half_length_m)
    in_contact = (lo < hi) & (c[..., 2] > 0.0)

    lo, hi = np.where(in_contact, lo, 0.0), np.where(in_contact, hi, 0.0)
    depth = -(start[..., 2] + np.minimum(lo * a[..., 2], hi * a[..., 2]))
    penetration = np.where(in_contact, np.maximum(depth, 0.0), 0.0)
    point_b = (start + (0.5 * (lo + hi))[..., None] * a) * _XY
    point_enu = centre + (rot @ point_b[..., None])[..., 0]

    normal_enu = rot[..., :, 2]
    closing_m_s = (normal_enu * np.asarray(band_vel_enu_m_s, dtype=float)).sum(axis=-1)
    force = np.where(in_contact, np.maximum(cfg.contact_stiffness_n_m * penetration
                                            + cfg.contact_damping_n_s_m * closing_m_s, 0.0), 0.0)
    s_nearest = np.clip(-(c * a).sum(axis=-1), -half_length_m, half_length_m)
    return BandContact(
        in_contact=in_contact,
        normal_force_n=force,
        penetration_m=penetration,
        offset_m=np.where(in_contact, point_b[..., 0], np.nan),
        point_enu_m=np.where(in_contact[..., None], point_enu, np.nan),
        force_on_band_enu_n=-force[..., None] * normal_enu,
        object_lateral_m=c[..., 0] + s_nearest * a[..., 0],
        object_gap_m=start[..., 2] - half_length_m * np.abs(a[..., 2]),
    )


# --- the band's state machine ------------------------------------------------------------------

GRIPPER_EVENTS = ("triggered", "closed_holding", "closed_empty", "broke_away", "released", "rearmed")


_ARMED, _TRIGGERING, _HOLDING, _EMPTY, _OPENING = (int(s) for s in BandState)
_EVENT_TARGET = {"triggered": _TRIGGERING, "closed_holding": _HOLDING, "closed_empty": _EMPTY,
                 "broke_away": _EMPTY, "released": _OPENING, "rearmed": _ARMED}


def _closed(state: np.ndarray) -> np.ndarray:
    return (state == _HOLDING) | (state == _EMPTY)


def _curled(state: np.ndarray) -> np.ndarray:
    return (state == _TRIGGERING) | _closed(state)


def _checked_dt(dt_s: float) -> float:
    if not (math.isfinite(dt_s) and dt_s > 0.0):
        raise InputRejected(f"dt_s = {dt_s!r}: must be finite and > 0")
    return float(dt_s)


class GripperModel:
    """The band's events, stepped each physics step, over a leading batch dimension.

    * OPEN_ARMED → TRIGGERING when ``F_n ≥ F_tr(P, d)`` for ``trigger_confirm_steps`` consecutive
      steps while the slider is free (line wound in ≤ slack); records the trigger time, offset,
      force and activation time.
    * TRIGGERING → CLOSED_HOLDING after T_act(d) if the object stayed captured the whole time
      (its axis within ``capture_radius_m`` of the band centre along the band, its surface within
      ``capture_gap_m`` of the face), else CLOSED_EMPTY.
    * CLOSED_HOLDING → CLOSED_EMPTY ("broke_away") when the payload load passed to :meth:`step`
      exceeds ``hold_force_n``.
    * CLOSED_* → OPENING ("released": flat, payload let go) once ``line_in ≥ slack + flatten_travel``.
    * OPENING → OPEN_ARMED ("rearmed") once ``line_in ≤ slack``.

    Each element makes at most one transition per step. :meth:`step` returns the names of the
    events that happened in any element; ``last_events`` holds the per-element masks.
    """

    def __init__(self, cfg: GripperConfig, batch_shape: tuple[int, ...] = ()):
        self.cfg = cfg
        self.batch_shape = tuple(batch_shape)
        self.t_s = 0.0
        shape = self.batch_shape
        self._state = np.full(shape, int(BandState.OPEN_ARMED), dtype=np.int64)
        self._over_steps = np.zeros(shape, dtype=np.int64)
        self._captured = np.zeros(shape, dtype=bool)
        self._trigger_time_s = np.full(shape, np.nan)
        self._trigger_offset_m = np.full(shape, np.nan)
        self._trigger_force_n = np.full(shape, np.nan)
        self._activation_time_s = np.full(shape, np.nan)
        self.last_events: dict[str, np.ndarray] = {name: np.zeros(shape, dtype=bool) for name in GRIPPER_EVENTS}

    # --- readings (scalars when batch_shape is ()) ---

    def _out(self, values: np.ndarray):
        return values[()] if self.batch_shape == () else values.copy()

    @property
    def state(self):
        return BandState(int(self._state)) if self.batch_shape == () else self._state.copy()

    @property
    def holding(self):
        return self._out(self._state == _HOLDING)

    @property
    def closed(self):
        """The band is curled (what a band switch would read)."""
        return self._out(_curled(self._state))

    @property
    def trigger_time_s(self):
        return self._out(self._trigger_time_s)

    @property
    def trigger_offset_m(self):
        return self._out(self._trigger_offset_m)

    @property
    def trigger_force_n(self):
        return self._out(self._trigger_force_n)

    @property
    def activation_time_s(self):
        return self._out(self._activation_time_s)

    # --- coupling to the plant and the spool ---

    def line_tension_n(self, line_in_m) -> np.ndarray:
        """Tension on the opening cables, N, for this much line wound in (see the module docstring)."""
        cfg = self.cfg
        taut_m = np.asarray(line_in_m, dtype=float) - cfg.cable_slack_m
        curled = _curled(self._state)
        curled_n = cfg.opening_force_n * np.clip(taut_m / max(cfg.flatten_travel_m, 1e-9), 0.0, 1.0)
        flat_n = cfg.stop_stiffness_n_m * np.maximum(taut_m - cfg.flatten_travel_m - cfg.flat_stop_travel_m, 0.0)
        return np.where(curled, curled_n, flat_n)[()]

    def reaction(self, contact: BandContact) -> BandContact:
        """The contact as the band can bear it: capped at the trigger force while curling (the
        slider gives way), none once curled (a held payload is carried by the plant, an empty
        curl is clear of the object — ASM); unchanged while flat."""
        cap = np.where(self._state == _TRIGGERING, self._trigger_force_n, np.where(_closed(self._state), 0.0, np.inf))
        raw = np.asarray(contact.normal_force_n, dtype=float)
        borne = np.minimum(raw, cap)
        scale = np.where(raw > 0.0, borne / np.where(raw > 0.0, raw, 1.0), 0.0)
        return dataclasses.replace(contact, normal_force_n=borne,
                                   force_on_band_enu_n=np.asarray(contact.force_on_band_enu_n) * scale[..., None])

    def step(self, dt_s: float, contact: BandContact | None, line_in_m, payload_load_n=None) -> list[str]:
        """Advance by ``dt_s``; ``contact`` None means no object near the band."""
        cfg = self.cfg
        self.t_s += _checked_dt(dt_s)
        shape, state = self.batch_shape, self._state
        none = np.zeros(shape, dtype=bool)
        line = np.broadcast_to(require_finite_array("line_in_m", line_in_m), shape)
        slider_free = line <= cfg.cable_slack_m

        pressing, captured_now, force, offset = none, none, None, None
        if contact is not None:
            force = np.broadcast_to(contact.normal_force_n, shape)
            offset = np.broadcast_to(contact.offset_m, shape)
            captured_now = np.broadcast_to((np.abs(contact.object_lateral_m) <= cfg.capture_radius_m)
                                           & (contact.object_gap_m <= cfg.capture_gap_m), shape)
            candidates = (state == _ARMED) & slider_free & np.broadcast_to(contact.in_contact, shape)
            if candidates.any():
                pressing = candidates & (force >= trigger_force_n(cfg.pretension_n, offset, cfg.support_distance_m))
        self._over_steps = np.where(pressing, self._over_steps + 1, 0)
        triggered = pressing & (self._over_steps >= cfg.trigger_confirm_steps)

        curling = state == _TRIGGERING
        done = none
        if curling.any():
            self._captured = self._captured & (captured_now | ~curling)
            done = curling & (self.t_s - self._trigger_time_s >= self._activation_time_s - 1e-12)
        broke_away = none
        if payload_load_n is not None:
            load = np.broadcast_to(require_finite_array("payload_load_n", payload_load_n), shape)
            broke_away = (state == _HOLDING) & (load > cfg.hold_force_n)
        wound_flat = line >= cfg.cable_slack_m + cfg.flatten_travel_m
        released = _closed(state) & wound_flat & ~broke_away
        rearmed = (state == _OPENING) & slider_free

        if triggered.any():
            self._trigger_time_s = np.where(triggered, self.t_s, self._trigger_time_s)
            self._trigger_offset_m = np.where(triggered, offset, self._trigger_offset_m)
            self._trigger_force_n = np.where(triggered, force, self._trigger_force_n)
            self._activation_time_s = np.where(triggered, activation_time_s(offset, cfg.activation_time_centre_s),
                                               self._activation_time_s)
            self._captured = np.where(triggered, captured_now, self._captured)

        self.last_events = {"triggered": triggered, "closed_holding": done & self._captured,
                            "closed_empty": done & ~self._captured, "broke_away": broke_away,
                            "released": released, "rearmed": rearmed}
        happened = [name for name in GRIPPER_EVENTS if self.last_events[name].any()]
        for name in happened:
            self._state = np.where(self.last_events[name], _EVENT_TARGET[name], self._state)
        return happened


# --- the opening gearmotor and spool -----------------------------------------------------------

@dataclass(frozen=True)
class GearmotorFigures:
    """A brushed DC gearmotor, described at its output shaft."""

    name: str
    gear_ratio: float
    rated_v: float
    no_load_speed_rad_s: float
    stall_torque_nm: float
    stall_current_a: float
    no_load_current_a: float
    encoder_counts_per_motor_rev: int

    @property
    def resistance_ohm(self) -> float:
        return self.rated_v / self.stall_current_a

    @property
    def torque_constant_nm_per_a(self) -> float:
        """Output torque per amp above the no-load current (the gearbox's losses included)."""
        return self.stall_torque_nm / (self.stall_current_a - self.no_load_current_a)

    @property
    def back_emf_v_s_per_rad(self) -> float:
        """Back-EMF per output rad/s, from the no-load point."""
        return (self.rated_v - self.resistance_ohm * self.no_load_current_a) / self.no_load_speed_rad_s

    @property
    def counts_per_output_rev(self) -> float:
        return self.encoder_counts_per_motor_rev * self.gear_ratio


POLOLU_2373 = GearmotorFigures(
    name="Pololu #2373, 1000:1 Micro Metal Gearmotor HP 6V",
    gear_ratio=986.41,  # SRC: datasheet (nominally 1000:1)
    rated_v=6.0,  # SRC
    no_load_speed_rad_s=31.0 * 2.0 * math.pi / 60.0,  # SRC: 31 rpm at 6 V
    stall_torque_nm=12.0 * 0.0980665,  # SRC: 12 kg·cm at 6 V, Pololu's extrapolation → 1.18 N·m (DER)
    stall_current_a=1.5,  # RECALL: 1.5–1.6 A for the HP 6V class
    no_load_current_a=0.1,  # RECALL
    encoder_counts_per_motor_rev=12,  # RECALL: magnetic encoder kit (#3081), both edges of both channels
)
# → 4.0 Ω, 0.84 N·m/A and 1.73 V·s/rad at the output, 11 837 counts per output rev (DER).

LOW_SUPPLY_V = 4.2  # ASM: the supply of the low-supply fault (a 4.2 V supply is refused by the routine, VM)


class SpoolModel:
    """The opening motor winding both cables onto one spool (quasi-static DC motor model).

    Per step: armature voltage ``V = duty · supply_v`` (the Jrk's PWM average); winding against
    the line tension ``T`` (torque ``T·r`` at the spool) draws ``i = i0 + T·r / K_t`` and turns at
    ``ω = (V − R·i) / K_e``; when that would not move (ω of the wrong sign) the motor stalls at
    ``i = V / R``. The 1000:1 gearbox is not back-drivable (SRC, Pololu forum): with no drive the
    spool holds the line, and unwinding draws only the no-load current (ASM). The motor's rotor
    dynamics (tens of ms) are not modelled (ASM).

    Readings: ``angle_rad`` (spool, +winding), ``speed_rad_s``, ``line_in_m`` (= angle · spool
    radius), ``line_at_band_m`` (what reaches the band: 0 with a broken cable), ``current_a``
    (signed), ``duty``, ``supply_v``, ``line_tension_n``, ``encoder_counts`` (quadrature edges at
    the motor shaft) and ``encoder_angle_rad`` (the counts as a spool angle).

    Fault flags (bool, or bool arrays over the batch; set them at any time):
    ``jam`` (line locked: no travel, stall current), ``broken_cable`` (no load ever; the band is
    not pulled), ``encoder_missing`` (counts stop), ``motor_disconnected`` (no current, no
    motion), ``low_supply`` (the supply sags to ``LOW_SUPPLY_V``).
    """

    def __init__(self, cfg: GripperConfig, supply_v: float, motor: GearmotorFigures = POLOLU_2373,
                 batch_shape: tuple[int, ...] = ()):
        self.cfg = cfg
        self.motor = motor
        self.batch_shape = tuple(batch_shape)
        self.nominal_supply_v = finite_float("supply_v", supply_v, 0.0, 60.0)
        self.jam = False
        self.broken_cable = False
        self.encoder_missing = False
        self.motor_disconnected = False
        self.low_supply = False
        shape = self.batch_shape
        self._angle_rad = np.zeros(shape)
        self._speed_rad_s = np.zeros(shape)
        self._current_a = np.zeros(shape)
        self._duty = np.zeros(shape)
        self._tension_n = np.zeros(shape)
        self._counts = np.zeros(shape, dtype=np.int64)

    @staticmethod
    def _flag(value) -> np.ndarray:
        return np.asarray(value, dtype=bool)

    def _out(self, values: np.ndarray):
        return values[()] if self.batch_shape == () else values.copy()

    def step(self, dt_s: float, duty, band_load_n) -> None:
        """Drive at ``duty`` (−1..1, + winds in) for ``dt_s`` against ``band_load_n`` of line tension."""
        dt = _checked_dt(dt_s)
        shape, m = self.batch_shape, self.motor
        duty = np.clip(np.broadcast_to(require_finite_array("duty", duty), shape), -1.0, 1.0)
        broken, jam = self._flag(self.broken_cable), self._flag(self.jam)
        disconnected = self._flag(self.motor_disconnected)
        load_n = np.where(broken, 0.0, np.maximum(np.broadcast_to(require_finite_array("band_load_n", band_load_n), shape), 0.0))
        volts = np.where(disconnected, 0.0, duty * self._supply_v())

        direction = np.sign(volts)
        running_a = direction * m.no_load_current_a + np.where(
            volts > 0.0, load_n * self.cfg.spool_radius_m / m.torque_constant_nm_per_a, 0.0)
        speed = (volts - m.resistance_ohm * running_a) / m.back_emf_v_s_per_rad
        stalled = (speed * direction <= 0.0) | jam
        self._current_a = np.where(disconnected, 0.0, np.where(stalled, volts / m.resistance_ohm, running_a))
        self._speed_rad_s = np.where(stalled, 0.0, speed)
        self._angle_rad = self._angle_rad + self._speed_rad_s * dt
        self._duty, self._tension_n = duty.copy(), load_n
        edges = np.floor(self._angle_rad * m.counts_per_output_rev / (2.0 * math.pi)).astype(np.int64)
        self._counts = np.where(self._flag(self.encoder_missing), self._counts, edges)

    def _supply_v(self) -> np.ndarray:
        return np.where(self._flag(self.low_supply), LOW_SUPPLY_V, self.nominal_supply_v)

    @property
    def supply_v(self):
        return self._out(np.broadcast_to(self._supply_v(), self.batch_shape))

    @property
    def angle_rad(self):
        return self._out(self._angle_rad)

    @property
    def speed_rad_s(self):
        return self._out(self._speed_rad_s)

    @property
    def line_in_m(self):
        return self._out(self._angle_rad * self.cfg.spool_radius_m)

    @property
    def line_at_band_m(self):
        return self._out(np.where(self._flag(self.broken_cable), 0.0, self._angle_rad * self.cfg.spool_radius_m))

    @property
    def current_a(self):
        return self._out(self._current_a)

    @property
    def duty(self):
        return self._out(self._duty)

    @property
    def line_tension_n(self):
        return self._out(self._tension_n)

    @property
    def encoder_counts(self):
        return self._out(self._counts)

    @property
    def encoder_angle_rad(self):
        return self._out(self._counts * (2.0 * math.pi / self.motor.counts_per_output_rev))
