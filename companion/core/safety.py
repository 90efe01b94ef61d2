"""Safety layer 2: pure predicates and the failsafe state machine.

Each predicate returns a :class:`Fault`, or None when the check passes: a kind with the figures
that tripped it; its text (``str(fault)``) is for people, decisions read ``kind`` and
``severity``. The state machine turns faults into a reaction with thresholds from
:class:`~companion.config.SafetyConfig`:

    NOMINAL ──fault──▶ HOLD ──still faulty after hold_s, or severe──▶ LAND ──on ground──▶ DISARMED
       ▲                 │
       └──fault cleared──┘

* HOLD: the companion holds the current position on its estimate (mocap briefly stale, an input
  late, a device's port lost while its driver reconnects); the mission clock stops, and resumes
  if the fault clears within ``hold_s``.
* LAND: a controlled descent by the companion while its pose is usable; when the pose itself is
  lost the autopilot's own land mode is asked for (``autopilot_land``), since the companion can
  no longer close the loop.
* Severe faults (geofence, attitude/rate limits, non-finite state, pose lost, operator abort)
  skip HOLD, at once. A hold-class fault must be present on ``confirm_ticks`` consecutive
  updates first: one sample arriving a few milliseconds late on a busy host is not a fault.

Nothing here reads a clock or a device; ``update`` takes the time and the faults.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass, field

import numpy as np

from companion.config import SafetyConfig
from companion.types import DeviceFault


class Failsafe(enum.Enum):
    NOMINAL = "nominal"
    HOLD = "hold"
    LAND = "land"
    DISARMED = "disarmed"


class Severity(enum.Enum):
    HOLD = "hold"  # hold position; land if it lasts ``hold_s``
    LAND = "land"  # land at once


class FaultKind(enum.Enum):
    """Why the failsafe acts. ``severity`` says how; the value is the log's name for it."""

    DEVICE_LOST = "device lost"  # a driver lost its port and is reconnecting
    COMMAND_REFUSED = "command refused"  # a device refused the last tick's command
    STALE = "stale"  # an input older than its limit
    POSE_LOST = "pose lost"  # no accepted mocap pose for ``pose_lost_s``: the loop cannot close
    NON_FINITE = "non-finite"
    GEOFENCE = "geofence"
    TILT = "tilt"
    RATE = "rate"
    POSITION_ERROR = "position error"
    ABORT = "abort"  # the operator, a signal
    TAKEOVER = "takeover"  # a vehicle found armed in the air after a restart

    @property
    def severity(self) -> Severity:
        return Severity.HOLD if self in (FaultKind.DEVICE_LOST, FaultKind.COMMAND_REFUSED, FaultKind.STALE) \
            else Severity.LAND


@dataclass(frozen=True, slots=True)
class Fault:
    """One failed check: ``subject`` is what failed (an input, an axis, a device, a command),
    ``value`` and ``limit`` the figures in SI units (a geofence's ``limit`` is the violated
    bound), ``detail`` free text from elsewhere (an exception's message)."""

    kind: FaultKind
    subject: str = ""
    value: float = math.nan
    limit: float = math.nan
    detail: str = ""

    @property
    def severity(self) -> Severity:
        return self.kind.severity

    def __str__(self) -> str:
        k = self.kind
        if k is FaultKind.STALE:
            return f"{self.subject} stale ({self.value:.3f} s > {self.limit:.3f} s)"
        if k is FaultKind.POSE_LOST:
            return f"pose lost ({self.value:.3f} s > {self.limit:.3f} s)"
        if k is FaultKind.GEOFENCE:
            return f"geofence: {self.subject} = {self.value:.2f} m outside [{self.detail}]"
        if k is FaultKind.TILT:
            return f"tilt {math.degrees(self.value):.1f}° > {math.degrees(self.limit):.1f}°"
        if k is FaultKind.RATE:
            return f"rate {self.value:.2f} rad/s > {self.limit:.2f} rad/s"
        if k is FaultKind.POSITION_ERROR:
            return f"position error {self.value:.2f} m > {self.limit:.2f} m"
        if k is FaultKind.NON_FINITE:
            return f"non-finite {self.subject}"
        if k is FaultKind.DEVICE_LOST:
            return f"{self.subject} {self.detail}"
        if k is FaultKind.COMMAND_REFUSED:
            return f"{self.subject} refused by the device ({self.detail})"
        if k is FaultKind.TAKEOVER:
            return self.detail
        return f"abort: {self.detail}"


def stale(name: str, age_s: float, limit_s: float) -> Fault | None:
    if not np.isfinite(age_s) or age_s > limit_s:
        return Fault(FaultKind.STALE, name, float(age_s), limit_s)
    return None


def pose_check(age_s: float, cfg: SafetyConfig) -> Fault | None:
    if not np.isfinite(age_s) or age_s > cfg.pose_lost_s:
        return Fault(FaultKind.POSE_LOST, "pose", float(age_s), cfg.pose_lost_s)
    return stale("pose", age_s, cfg.pose_stale_s)


def geofence(pos_enu_m: np.ndarray, cfg: SafetyConfig) -> Fault | None:
    lo, hi = np.asarray(cfg.geofence_min_m), np.asarray(cfg.geofence_max_m)
    outside = (pos_enu_m < lo) | (pos_enu_m > hi)
    if np.any(outside):
        i = int(np.argmax(outside))
        bound = lo[i] if pos_enu_m[i] < lo[i] else hi[i]
        return Fault(FaultKind.GEOFENCE, "xyz"[i], float(pos_enu_m[i]), float(bound), f"{lo[i]:g}, {hi[i]:g}")
    return None


def tilt(roll_rad: float, pitch_rad: float, cfg: SafetyConfig) -> Fault | None:
    # tilt of the thrust axis from vertical: cos(tilt) = cos φ cos θ
    angle = float(np.arccos(np.clip(np.cos(roll_rad) * np.cos(pitch_rad), -1.0, 1.0)))
    if angle > cfg.max_tilt_rad:
        return Fault(FaultKind.TILT, "thrust axis", angle, cfg.max_tilt_rad)
    return None


def rates(omega_rad_s: np.ndarray, cfg: SafetyConfig) -> Fault | None:
    peak = float(np.max(np.abs(omega_rad_s)))
    if peak > cfg.max_rate_rad_s:
        return Fault(FaultKind.RATE, "body rate", peak, cfg.max_rate_rad_s)
    return None


def finite(name: str, value: np.ndarray) -> Fault | None:
    if not np.all(np.isfinite(value)):
        return Fault(FaultKind.NON_FINITE, name)
    return None


def tracking(error_m: float, cfg: SafetyConfig) -> Fault | None:
    if error_m > cfg.max_position_error_m:
        return Fault(FaultKind.POSITION_ERROR, "position", error_m, cfg.max_position_error_m)
    return None


def device_fault(fault: DeviceFault | None) -> Fault | None:
    """A device whose driver lost its port: hold while it reconnects, land if it stays lost."""
    if fault is None:
        return None
    return Fault(FaultKind.DEVICE_LOST, fault.device, detail=f"{fault.kind.value}, reconnecting "
                 f"(attempt {fault.reconnect_attempts}; {fault.detail})")


def command_refused(what: str, why: str) -> Fault:
    """A command a device refused: a reason to hold on the next tick, not the end of the run."""
    return Fault(FaultKind.COMMAND_REFUSED, what, detail=why)


def abort(why: str) -> Fault:
    return Fault(FaultKind.ABORT, detail=why)


@dataclass
class FailsafeMachine:
    """Hold → land → disarm; never back to NOMINAL from LAND. ``cause`` is the fault that set the
    present state (None when nominal, or when it was landed on the ground); ``reason`` its text."""

    cfg: SafetyConfig
    state: Failsafe = Failsafe.NOMINAL
    reason: str = ""
    cause: Fault | None = None
    since_s: float = 0.0
    history: list[tuple[float, Failsafe, str]] = field(default_factory=list)
    faulty_ticks: int = 0  # consecutive updates with a fault while NOMINAL

    def update(self, t_s: float, faults: list[Fault]) -> Failsafe:
        if self.state is Failsafe.DISARMED:
            return self.state
        severe = [f for f in faults if f.severity is Severity.LAND]
        if self.state is Failsafe.NOMINAL:
            self.faulty_ticks = self.faulty_ticks + 1 if faults else 0
            if severe:
                self._go(t_s, Failsafe.LAND, severe[0])
            elif self.faulty_ticks >= self.cfg.confirm_ticks:
                self._go(t_s, Failsafe.HOLD, faults[0])
        elif self.state is Failsafe.HOLD:
            if severe:
                self._go(t_s, Failsafe.LAND, severe[0])
            elif not faults:
                self._go(t_s, Failsafe.NOMINAL, None, "cleared")
            elif t_s - self.since_s >= self.cfg.hold_s:
                self._go(t_s, Failsafe.LAND, faults[0], f"{faults[0]} for {self.cfg.hold_s:g} s")
        elif self.state is Failsafe.LAND and severe and self.cause != severe[0]:
            self.cause, self.reason = severe[0], str(severe[0])  # keep the newest severe cause for the log
        return self.state

    def land_now(self, t_s: float, fault: Fault) -> None:
        if self.state in (Failsafe.NOMINAL, Failsafe.HOLD):
            self._go(t_s, Failsafe.LAND, fault)

    def landed(self, t_s: float) -> None:
        self._go(t_s, Failsafe.DISARMED, None, "on ground")

    def _go(self, t_s: float, state: Failsafe, cause: Fault | None, text: str | None = None) -> None:
        self.state, self.cause, self.since_s = state, cause, t_s
        self.reason = text if text is not None else str(cause)
        self.history.append((t_s, state, self.reason))
