"""Opening the bistable gripper: a pure state machine stepped with spool samples.

The paper opens the gripper by winding both cables onto the spool until the band snaps flat and
the slider resets, then unspooling them again for reuse [SRC: paper §II]. The band can curl
again only once the line is paid back out to its slack (curling pulls line off the spool; see
sim/gripper.py), so the routine unwinds to where it started plus a margin. It follows
reference/pololu-gripper-motor.md §8 [ASM design; every threshold is in
``GripperConfig.opening``, to calibrate on the rig]:

1. Precheck on the first sample: refuse a low supply (VIN below ``min_supply_v``, or the Jrk's
   NoPower) and a motor-driver error; a band switch reading "flat" means there is nothing to do.
2. Wind in at ``wind_motor_v`` average (duty = V / VIN). After ``spin_up_s`` learn the no-load
   current (median over ``baseline_window_s``). Each sample: the current median-filtered over 3,
   the line wound from the encoder and its speed over the *measured* sample period.
3. Snap: the current rose ``snap_rise_a`` above no-load, then fell back by ``snap_fall_fraction``
   of that rise for ``snap_fall_hold_s``, with at least ``min_snap_travel_m`` wound — or the band
   switch went from curled to flat.
4. Stop, settle ``settle_s``, unwind to the start position less ``unwind_m`` (by the encoder, or
   timed at ``unwind_speed_m_s`` from the estimated travel), stop: OPENED, or OPENED_DEGRADED
   when the encoder was missing.

Faults, each a specific outcome:

* jam / stall — current ≥ ``stall_current_a``, or loaded with the spool not turning, for
  ``stall_hold_s`` (the Jrk's own soft or hard overcurrent counts too): back off (unwind to the
  start, at most twice the timed duration, stopping at a stall), retry up to ``max_attempts``,
  and after the last back-off JAMMED — the 1000:1 gearbox is not back-drivable, so without the
  back-off the line would stay loaded;
* broken or slipping cable — ``max_no_load_travel_m`` wound with no load: BROKEN_CABLE;
* missing encoder — NaN angles, or no counts for ``encoder_timeout_s`` at a normal current:
  degraded mode (current-only snap detection, travel estimated at ``wind_speed_m_s``, timed
  unwind);
* disconnected motor — current below ``open_circuit_current_a`` while driven for
  ``open_circuit_hold_s``: MOTOR_DISCONNECTED;
* low supply — LOW_SUPPLY before anything is driven;
* controller errors (any halting flag ``comm_timeout_s`` into a drive, AwaitingCommand
  included: something else stopped the motor) — CONTROLLER_ERROR; no fresh sample for
  ``comm_timeout_s`` — COMM_LOST; ``timeout_s`` overall — TIMEOUT.

The rule for the last command: every step that ends the routine returns 0.0, and so does every
step after it; the caller sends it as ``SpoolMotor.stop_motor()`` once ``done`` (any other value
as ``set_duty()``), and calls ``stop_motor()`` itself when it abandons the routine
(cancellation). The settle pauses before each unwind (duty 0.0) are what let the Jrk driver
clear a latched overcurrent before it drives again.

Pure: no I/O, no clock — time is the ``t_s`` given to :meth:`OpeningRoutine.step`.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass
from statistics import median

from companion.config import GripperConfig
from companion.types import SpoolState

# Jrk G2 error bits [SRC: jrk_protocol.h], as SpoolState.error_flags carries them.
JRK_NO_POWER, JRK_MOTOR_DRIVER = 1 << 1, 1 << 2
JRK_OVERCURRENT = (1 << 6) | (1 << 13)  # soft, hard


class OpeningOutcome(enum.Enum):
    OPENED = "opened"
    OPENED_DEGRADED = "opened_degraded"
    ALREADY_OPEN = "already_open"
    JAMMED = "jammed"
    BROKEN_CABLE = "broken_cable"
    MOTOR_DISCONNECTED = "motor_disconnected"
    LOW_SUPPLY = "low_supply"
    CONTROLLER_ERROR = "controller_error"
    COMM_LOST = "comm_lost"
    TIMEOUT = "timeout"


class Phase(enum.Enum):
    PRECHECK = "precheck"
    WIND = "wind"
    SETTLE = "settle"
    UNWIND = "unwind"
    BACK_OFF = "back_off"
    DONE = "done"


@dataclass
class OpeningReport:
    outcome: OpeningOutcome | None = None
    detail: str = ""
    elapsed_s: float = 0.0
    attempts: int = 0
    degraded: str = ""  # why the encoder is not used; "" while it is
    baseline_a: float = math.nan
    peak_a: float = math.nan
    snap_travel_m: float = math.nan  # wound in this attempt when the band snapped
    wound_m: float = 0.0  # line on the spool relative to the start (estimated when degraded)


class OpeningRoutine:
    """``OpeningRoutine(cfg).step(t_s, spool_state) -> duty``; see the module docstring."""

    def __init__(self, cfg: GripperConfig):
        self.cfg = cfg
        self.o = cfg.opening
        self.report = OpeningReport()
        self.phase = Phase.PRECHECK
        self._t_start: float | None = None
        self._t_prev = 0.0
        self._phase_t0 = 0.0
        self._last_good_t = 0.0
        self._last: SpoolState | None = None
        self._currents: list[float] = []
        self._baseline_samples: list[float] = []
        self._duty = 0.0
        self._angle_start = math.nan
        self._estimate_m = 0.0  # degraded mode: wound line from the commanded direction and speeds
        self._attempt_start_m = 0.0
        self._angle_moved_t = 0.0
        self._low_since: float | None = None
        self._stall_since: float | None = None
        self._fall_since: float | None = None
        self._loaded = False
        self._band_was_closed = False
        self._back_off_s = 0.0

    # --- public ---

    @property
    def outcome(self) -> OpeningOutcome | None:
        return self.report.outcome

    @property
    def done(self) -> bool:
        return self.phase is Phase.DONE

    def step(self, t_s: float, spool: SpoolState | None) -> float:
        """The duty to drive now (−1..1, + winds in); 0.0 means stop."""
        if self.done:
            return 0.0
        if self._t_start is None:
            self._t_start = self._t_prev = self._last_good_t = self._phase_t0 = t_s
        self.report.elapsed_s = t_s - self._t_start
        self._integrate_estimate(t_s)
        sample = self._accept(spool)
        if sample is None:
            if t_s - self._last_good_t > self.o.comm_timeout_s:
                return self._finish(OpeningOutcome.COMM_LOST, f"no fresh spool sample for {t_s - self._last_good_t:.3f} s")
            return self._duty
        self._last_good_t = t_s
        if t_s - self._t_start > self.o.timeout_s:
            return self._finish(OpeningOutcome.TIMEOUT, f"not opened within {self.o.timeout_s} s ({self.phase.value})")
        handler = {Phase.PRECHECK: self._precheck, Phase.WIND: self._wind, Phase.SETTLE: self._settle,
                   Phase.UNWIND: self._unwind, Phase.BACK_OFF: self._back_off}[self.phase]
        duty = handler(t_s, sample)
        self._last = sample
        self._duty = 0.0 if self.done else duty
        return self._duty

    # --- samples and travel ---

    def _accept(self, s: SpoolState | None) -> SpoolState | None:
        if s is None or not (math.isfinite(s.current_a) and math.isfinite(s.supply_v)):
            return None
        if self._last is not None and s.t_s <= self._last.t_s:
            return None
        self._currents = (self._currents + [abs(s.current_a)])[-3:]
        return s

    @property
    def _current_a(self) -> float:
        return median(self._currents)

    def _encoder_ok(self, s: SpoolState) -> bool:
        return not self.report.degraded and math.isfinite(s.spool_angle_rad)

    def _integrate_estimate(self, t_s: float) -> None:
        dt = t_s - self._t_prev
        self._t_prev = t_s
        if self._duty > 0.0:
            self._estimate_m += self.o.wind_speed_m_s * dt
        elif self._duty < 0.0:
            self._estimate_m -= self.o.unwind_speed_m_s * dt

    def _wound_m(self, s: SpoolState) -> float:
        if self._encoder_ok(s):
            return (s.spool_angle_rad - self._angle_start) * self.cfg.spool_radius_m
        return self._estimate_m

    def _degrade(self, why: str, wound_m: float) -> None:
        self.report.degraded = why
        self._estimate_m = wound_m

    # --- transitions ---

    def _finish(self, outcome: OpeningOutcome, detail: str = "") -> float:
        self.report.outcome = outcome
        self.report.detail = detail
        self.phase = Phase.DONE
        self._duty = 0.0
        return 0.0

    def _enter(self, phase: Phase, t_s: float) -> None:
        self.phase = phase
        self._phase_t0 = t_s
        self._angle_moved_t = t_s
        self._low_since = self._stall_since = self._fall_since = None

    def _drive(self, motor_v: float, s: SpoolState) -> float:
        return min(1.0, motor_v / s.supply_v)

    # --- checks shared by the driven phases ---

    def _driven_fault(self, t_s: float, s: SpoolState) -> bool:
        """Controller errors and an open motor circuit while driven (finishes the routine)."""
        o = self.o
        since = t_s - self._phase_t0
        if since > o.comm_timeout_s and s.error_flags and not s.error_flags & JRK_OVERCURRENT:
            self._finish(OpeningOutcome.CONTROLLER_ERROR, f"Jrk error flags {s.error_flags:#06x} while driving")
            return True
        if since >= o.spin_up_s and self._current_a < o.open_circuit_current_a:
            self._low_since = t_s if self._low_since is None else self._low_since
            if t_s - self._low_since >= o.open_circuit_hold_s:
                self._finish(OpeningOutcome.MOTOR_DISCONNECTED,
                             f"{self._current_a * 1000:.0f} mA while driven (< {o.open_circuit_current_a * 1000:.0f} mA)")
                return True
        else:
            self._low_since = None
        return False

    def _stalled(self, t_s: float, s: SpoolState, speed_m_s: float | None) -> bool:
        o = self.o
        over = self._current_a >= o.stall_current_a or bool(s.error_flags & JRK_OVERCURRENT)
        stuck = self._loaded and speed_m_s is not None and abs(speed_m_s) < o.stall_speed_m_s
        if t_s - self._phase_t0 >= o.spin_up_s and (over or stuck):
            self._stall_since = t_s if self._stall_since is None else self._stall_since
            return t_s - self._stall_since >= o.stall_hold_s
        self._stall_since = None
        return False

    # --- phases ---

    def _precheck(self, t_s: float, s: SpoolState) -> float:
        o = self.o
        if s.band_closed is False:
            return self._finish(OpeningOutcome.ALREADY_OPEN, "the band switch reads flat")
        if s.supply_v < o.min_supply_v or s.error_flags & JRK_NO_POWER:
            return self._finish(OpeningOutcome.LOW_SUPPLY,
                                f"VIN {s.supply_v:.2f} V (needs ≥ {o.min_supply_v} V), flags {s.error_flags:#06x}")
        if s.error_flags & JRK_MOTOR_DRIVER:
            return self._finish(OpeningOutcome.CONTROLLER_ERROR, f"Jrk motor driver error (flags {s.error_flags:#06x})")
        self._angle_start = s.spool_angle_rad
        if not math.isfinite(s.spool_angle_rad):
            self._degrade("no encoder", 0.0)
        self._band_was_closed = bool(s.band_closed)
        return self._start_wind(t_s, s)

    def _start_wind(self, t_s: float, s: SpoolState) -> float:
        self.report.attempts += 1
        self._loaded = False
        self.report.peak_a = math.nan
        self._attempt_start_m = self._wound_m(s)
        self._enter(Phase.WIND, t_s)
        return self._drive(self.o.wind_motor_v, s)

    def _wind(self, t_s: float, s: SpoolState) -> float:
        o, rep = self.o, self.report
        if self._driven_fault(t_s, s):
            return 0.0
        since = t_s - self._phase_t0
        i = self._current_a
        speed = None
        if self._encoder_ok(s) and self._last is not None and math.isfinite(self._last.spool_angle_rad):
            speed = (s.spool_angle_rad - self._last.spool_angle_rad) * self.cfg.spool_radius_m / (s.t_s - self._last.t_s)
            if s.spool_angle_rad != self._last.spool_angle_rad:
                self._angle_moved_t = t_s
        rep.wound_m = self._wound_m(s)
        travel = rep.wound_m - self._attempt_start_m
        if self._stalled(t_s, s, speed):
            return self._begin_back_off(t_s, f"stall at {i * 1000:.0f} mA after {travel * 1000:.1f} mm")
        if since < o.spin_up_s:
            return self._drive(o.wind_motor_v, s)
        if math.isnan(rep.baseline_a):
            self._baseline_samples.append(i)
            if since >= o.spin_up_s + o.baseline_window_s:
                rep.baseline_a = median(self._baseline_samples)
            return self._drive(o.wind_motor_v, s)
        rise = i - rep.baseline_a
        if (self._encoder_ok(s) and t_s - self._angle_moved_t >= o.encoder_timeout_s
                and rise < o.snap_rise_a and i >= o.open_circuit_current_a):
            # normal current, no counts: the line has been moving all along at about no-load speed
            self._degrade("no encoder counts while driven", rep.wound_m + (t_s - self._angle_moved_t) * o.wind_speed_m_s)
            rep.wound_m = self._estimate_m
            travel = rep.wound_m - self._attempt_start_m
        if rise >= o.snap_rise_a:
            self._loaded = True
        if self._loaded:
            rep.peak_a = i if math.isnan(rep.peak_a) else max(rep.peak_a, i)
            if i <= rep.peak_a - o.snap_fall_fraction * (rep.peak_a - rep.baseline_a):
                self._fall_since = t_s if self._fall_since is None else self._fall_since
            else:
                self._fall_since = None
        switch_snap = self._band_was_closed and s.band_closed is False
        current_snap = self._fall_since is not None and t_s - self._fall_since >= o.snap_fall_hold_s
        if (switch_snap or current_snap) and travel >= o.min_snap_travel_m:
            rep.snap_travel_m = travel
            self._enter(Phase.SETTLE, t_s)
            return 0.0
        if not self._loaded and travel >= o.max_no_load_travel_m:
            return self._finish(OpeningOutcome.BROKEN_CABLE, f"{travel * 1000:.1f} mm wound with no load")
        return self._drive(o.wind_motor_v, s)

    def _settle(self, t_s: float, s: SpoolState) -> float:
        if t_s - self._phase_t0 >= self.o.settle_s:
            self._enter(Phase.UNWIND, t_s)
            return -self._drive(self.o.unwind_motor_v, s)
        return 0.0

    def _unwound(self, s: SpoolState) -> bool:
        self.report.wound_m = self._wound_m(s)
        return self.report.wound_m <= -self.o.unwind_m

    def _unwind(self, t_s: float, s: SpoolState) -> float:
        if self._driven_fault(t_s, s):
            return 0.0
        if self._stalled(t_s, s, None):
            return self._finish(OpeningOutcome.JAMMED, f"stall while unwinding at {self._current_a * 1000:.0f} mA")
        if self._unwound(s):
            degraded = self.report.degraded
            return self._finish(OpeningOutcome.OPENED_DEGRADED if degraded else OpeningOutcome.OPENED,
                                f"snap after {self.report.snap_travel_m * 1000:.1f} mm" + (f"; {degraded}" if degraded else ""))
        return -self._drive(self.o.unwind_motor_v, s)

    # --- jam handling ---

    def _begin_back_off(self, t_s: float, why: str) -> float:
        self.report.detail = why
        self._enter(Phase.BACK_OFF, t_s)
        return 0.0

    def _back_off(self, t_s: float, s: SpoolState) -> float:
        """Settle, then unwind to the start — at most twice the timed duration, and not into a
        stall — then retry or report the jam."""
        o = self.o
        since = t_s - self._phase_t0
        if since < o.settle_s:
            self._back_off_s = 2.0 * (max(self._wound_m(s), 0.0) + o.unwind_m) / o.unwind_speed_m_s
            return 0.0
        driving_s = since - o.settle_s
        stalled = driving_s >= o.spin_up_s and self._current_a >= o.stall_current_a
        if self._unwound(s) or stalled or driving_s >= self._back_off_s:
            if self.report.attempts >= o.max_attempts:
                return self._finish(OpeningOutcome.JAMMED, f"{self.report.detail}; {self.report.attempts} attempts, backed off")
            return self._start_wind(t_s, s)
        return -self._drive(o.unwind_motor_v, s)
