"""Safety layer 2: pure predicates and the failsafe state machine.

Each predicate returns a short reason string, or None when the check passes. The state machine
turns reasons into a reaction with thresholds from :class:`~companion.config.SafetyConfig`:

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

Nothing here reads a clock or a device; ``update`` takes the time and the reasons.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field

import numpy as np

from companion.config import SafetyConfig
from companion.types import DeviceFault


class Failsafe(enum.Enum):
    NOMINAL = "nominal"
    HOLD = "hold"
    LAND = "land"
    DISARMED = "disarmed"


SEVERE_PREFIXES = ("geofence", "tilt", "rate", "non-finite", "pose lost", "abort", "position error")


def stale(name: str, age_s: float, limit_s: float) -> str | None:
    if not np.isfinite(age_s) or age_s > limit_s:
        return f"{name} stale ({age_s:.3f} s > {limit_s:.3f} s)"
    return None


def pose_check(age_s: float, cfg: SafetyConfig) -> str | None:
    if not np.isfinite(age_s) or age_s > cfg.pose_lost_s:
        return f"pose lost ({age_s:.3f} s > {cfg.pose_lost_s:.3f} s)"
    return stale("pose", age_s, cfg.pose_stale_s)


def geofence(pos_enu_m: np.ndarray, cfg: SafetyConfig) -> str | None:
    lo, hi = np.asarray(cfg.geofence_min_m), np.asarray(cfg.geofence_max_m)
    outside = (pos_enu_m < lo) | (pos_enu_m > hi)
    if np.any(outside):
        axis = "xyz"[int(np.argmax(outside))]
        return f"geofence: {axis} = {pos_enu_m[int(np.argmax(outside))]:.2f} m outside [{lo[int(np.argmax(outside))]:g}, {hi[int(np.argmax(outside))]:g}]"
    return None


def tilt(roll_rad: float, pitch_rad: float, cfg: SafetyConfig) -> str | None:
    # tilt of the thrust axis from vertical: cos(tilt) = cos φ cos θ
    angle = float(np.arccos(np.clip(np.cos(roll_rad) * np.cos(pitch_rad), -1.0, 1.0)))
    if angle > cfg.max_tilt_rad:
        return f"tilt {np.degrees(angle):.1f}° > {np.degrees(cfg.max_tilt_rad):.1f}°"
    return None


def rates(omega_rad_s: np.ndarray, cfg: SafetyConfig) -> str | None:
    peak = float(np.max(np.abs(omega_rad_s)))
    if peak > cfg.max_rate_rad_s:
        return f"rate {peak:.2f} rad/s > {cfg.max_rate_rad_s:.2f} rad/s"
    return None


def finite(name: str, value: np.ndarray) -> str | None:
    if not np.all(np.isfinite(value)):
        return f"non-finite {name}"
    return None


def tracking(error_m: float, cfg: SafetyConfig) -> str | None:
    if error_m > cfg.max_position_error_m:
        return f"position error {error_m:.2f} m > {cfg.max_position_error_m:.2f} m"
    return None


def device_fault(fault: DeviceFault | None) -> str | None:
    """A device whose driver lost its port: hold while it reconnects, land if it stays lost."""
    if fault is None:
        return None
    return f"{fault.device} {fault.kind.value}, reconnecting (attempt {fault.reconnect_attempts}; {fault.detail})"


def is_severe(reason: str) -> bool:
    return reason.startswith(SEVERE_PREFIXES)


@dataclass
class FailsafeMachine:
    """Hold → land → disarm; never back to NOMINAL from LAND."""

    cfg: SafetyConfig
    state: Failsafe = Failsafe.NOMINAL
    reason: str = ""
    since_s: float = 0.0
    history: list[tuple[float, Failsafe, str]] = field(default_factory=list)
    faulty_ticks: int = 0  # consecutive updates with a reason while NOMINAL

    def update(self, t_s: float, reasons: list[str]) -> Failsafe:
        if self.state is Failsafe.DISARMED:
            return self.state
        severe = [r for r in reasons if is_severe(r)]
        if self.state is Failsafe.NOMINAL:
            self.faulty_ticks = self.faulty_ticks + 1 if reasons else 0
            if severe:
                self._go(t_s, Failsafe.LAND, severe[0])
            elif self.faulty_ticks >= self.cfg.confirm_ticks:
                self._go(t_s, Failsafe.HOLD, reasons[0])
        elif self.state is Failsafe.HOLD:
            if severe:
                self._go(t_s, Failsafe.LAND, severe[0])
            elif not reasons:
                self._go(t_s, Failsafe.NOMINAL, "cleared")
            elif t_s - self.since_s >= self.cfg.hold_s:
                self._go(t_s, Failsafe.LAND, f"{reasons[0]} for {self.cfg.hold_s:g} s")
        elif self.state is Failsafe.LAND and severe and self.reason != severe[0]:
            self.reason = severe[0]  # keep the newest severe cause for the log
        return self.state

    def land_now(self, t_s: float, why: str) -> None:
        if self.state in (Failsafe.NOMINAL, Failsafe.HOLD):
            self._go(t_s, Failsafe.LAND, why)

    def landed(self, t_s: float) -> None:
        self._go(t_s, Failsafe.DISARMED, "on ground")

    def _go(self, t_s: float, state: Failsafe, reason: str) -> None:
        self.state, self.reason, self.since_s = state, reason, t_s
        self.history.append((t_s, state, reason))
