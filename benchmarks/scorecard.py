"""The reliability scorecard (issue 11): fifteen hostile conditions, each measured, each judged.

    python benchmarks/scorecard.py [--quick] [--json FILE] [--only S1,S5,...] [--jobs N] [--seed N] [--keep DIR]

Every item runs the project's real drivers (MAVSDK, the NatNet client, the Dynamixel SDK, the Jrk
driver) against the project's emulators (``sim.emulated.EmulatedVehicle``: the plant behind the
PX4/MAVLink, NatNet, Dynamixel 2.0 and Jrk G2 emulators), on 127.0.0.1 and ptys only. The
emulated vehicle is served from a thread of this process, so the scorecard reads what the PX4
emulator recorded (modes, setpoints, odometry, commands, with their arrival times), samples the
plant's true state at 50 Hz, and injects faults into the emulators. The companion under test runs
in a process of its own: ``aerograsp run … --backend hardware`` or ``aerograsp serve``, pointed at
the emulators by a site file, or, where an item must reach inside it (S2, S7), the flight session in a
spawned interpreter; only S11 (no flight) runs it in this process. Vehicle files: "shipped" is
companion/vehicles/s650.toml; "test host" is tests/data/emulated-vehicle.toml (stall guard 0.5 s,
servo watchdog 0.5 s, Jrk timeout 0.3 s, for a loaded 2-core host); an item about one of those
margins runs the test host's file with that margin at its shipped value. Missions are generated:
take off to 1 m in 2 s, hold, land at 0.5 m/s. The companion's clock is put on this process's
monotonic clock by the ARM command: its arrival at the emulator against the log's ``armed`` event.
A flight that ends, or never starts, before its fault is due has measured nothing: it is flown
again, up to three times in all (on a loaded host the servos' start-up replies come late now and
then), and the failed attempts are reported in the item's counts.

What each item does, exactly:

* S1  One hover on the shipped vehicle, 600 s (``--quick``: 30 s) of hold. Pass: every 1 s window
      of the hold holds ≥ 150 SET_ATTITUDE_TARGET arrivals at the emulator, no gap between
      arrivals is ≥ 100 ms, and the hold lasted its full length. Shares its flight with S15.
* S2  The Companion flying a hover; a task in it blocks its event loop for 2 s (MAVSDK's threads and
      the stall guard keep running). Test-host vehicle with the shipped stall guard. Pass: the
      emulator sees HOLD (or LAND) commanded < 300 ms after the last ``send_setpoint`` returned.
* S3  ``aerograsp run`` SIGKILLed in hover (the emulated PX4 as configured: COM_OF_LOSS_T 1 s,
      COM_OBL_RC_ACT Land). Pass: the emulated commander leaves OFFBOARD for HOLD or LAND within
      COM_OF_LOSS_T of the last setpoint on its own clock (to its 4 ms decision step and the 5 ms
      recording step), and the vehicle ends disarmed on the ground.
* S4  Mocap gaps in hover: the NatNet emulator sends no frame for 0.2 s and, 2.5 s later, 0.5 s
      (one flight); 1 s (a second); 6 s (a third). Deviation = the largest distance of the true
      position from where it was at the gap's start, over the gap and 1 s after. Pass: 0.2 s ≤
      0.10 m and the mission goes on; 0.5 s ≤ 0.30 m and goes on; 1 s: a failsafe landing, disarmed
      on the ground within 1 m of the loss point; 6 s: the vehicle descends ≥ 0.3 m during the
      gap and ends disarmed on the ground after a failsafe landing.
* S5  10,000 invalid NatNet frames from the server's socket over ≈ 10 s of hover, between the real
      120 Hz frames: NaN and ±inf positions, a wrong rigid body, stale stamps (0.1–2 s old),
      repeated frame numbers, non-unit quaternions (each also displaced 0.2–5 m) and position
      jumps of 0.2–5 m. Pass: no ODOMETRY on the wire within the window is non-finite or ≥ 0.10 m
      from the emulator's mocap pose, and no tick's estimate in the flight log is ≥ 0.05 m from
      it (a fused 0.2 m jump moves the estimate ≈ 0.05 m). The frames are built beforehand and
      only numbered as they go; a real stream slowed below 90 % of its rate is "not measured".
* S6  100,000 (``--quick``: 20,000) fuzzed datagrams (random bytes; mutated, truncated, bit-flipped,
      over-counted and re-sized frames of every NatNet version; random other messages) sent to a
      started NatNet client from its server's socket. Pass: no exception reaches the event loop,
      none escapes the parser into the client's last line of defence, and the client still
      publishes the real stream afterwards.
* S7  A UDP relay between MAVSDK and the PX4 emulator injects MAVLink both ways in bursts: foreign
      system ids (kill, arm, land, mode and parameter commands; heartbeats claiming another state)
      and the same from the real ids with a bad CRC or cut short; idle (a started link) and in hover
      (the flight session flying). Pass: over every burst the vehicle's armed state and mode and the
      companion's view of armed state, mode and in-air never change, the vehicle's parameters are
      the same after as before, and idle preflight says the same after as before.
* S8  200 malformed missions generated from the shipped pick-and-place and the emulated hover
      (NaN/inf, unknown keys, wrong types, negative durations, outside the geofence, overspeed,
      joints beyond their limits, missing fields and tables, steps out of order, unknown steps,
      broken TOML, …) loaded as ``aerograsp run`` loads them. Pass: every one raises MissionError
      whose message is one line (and both bases load).
* S9  10,000 random arm commands (5,000 with the servos in position mode, 5,000 in current mode;
      wrong modes and shapes, NaN, ±inf, huge and ordinary values) to the Dynamixel driver, each
      given time to reach the bus; every goal written is read off the pty by a relay. Pass: every
      goal the commands lead to is within the joint limits (position) or ``joints.current_limit_a``
      (current), to one servo unit, and the driver is alive at the end.
* S10 In hover, the pty between the Dynamixel driver and the servos is closed (a USB unplug): the
      driver sees its port die, the servos see the bus fall silent. Test-host vehicle with the
      shipped servo watchdog. Pass: both servos stopped (bus watchdog tripped or torque off)
      < 250 ms after the unplug; a failsafe landing, disarmed on the ground, exit code 6 (the
      mission did not complete); and a failsafe in the log that names the arm, not only its
      stale joints (the log's text is read here on purpose: it is what the operator is told).
* S11 Eight emulated PX4s each with one parameter mis-set (COM_OF_LOSS_T 0.1 and 5 s,
      COM_OBL_RC_ACT Position, EKF2_EV_CTRL 0, EKF2_HGT_REF GPS, MPC_THR_HOVER 0.6, RC required
      without COM_RCL_EXCEPT, SYS_FAILURE_EN 1), the flight session asked to fly. Pass: PreflightError
      every time, no arming command on the wire, one problem line naming the parameter.
* S12 The daemon SIGKILLed in hover (and, second, SIGSTOPped 3 s then SIGKILLed), PX4 set to hold on
      offboard loss, a new daemon started. Pass: its flight is a takeover that ends disarmed on
      the ground with no arming or OFFBOARD on the wire, and the true height never rises
      > 0.02 m above its lowest point from the moment the new daemon is up.
* S13 The daemon SIGTERMed in hover, 5 times (``--quick``: 2), a fresh vehicle each time. Pass:
      exit code 0, the vehicle disarmed on the ground, the flight log complete (its footer read)
      and ending with ``disarmed``.
* S14 ``aerograsp run`` SIGKILLed at a random instant from 0.5 s after arming to the landing, 10
      times (``--quick``: 2). Pass: every flight log reads, and its last tick is ≤ 1 s before the kill.
* S15 The first 137 s (``--quick``: 30 s) of S1's hold, shipped vehicle; the tick interval is the gap
      between successive ticks' times in the flight log. Pass: no failsafe in that time, and the p99 tick
      interval within 5 ms of the 5 ms period (the aim ≤ 5 ms read as the p99 excess over the
      period: intervals average their period, so "≤ 5 ms" of the interval itself needs no jitter).

Which figures need the Pi to be believed: S15 (loop timing) and S1 on a loaded host (the setpoint
rate is the loop's rate); this machine's tails are the shared VM's, not a Pi's.

Scheduling: S1 and S15 run first and alone (their flight's figures are loop timings). Then, with
``--jobs`` N > 1 (default 2), the items that fly no vehicle (S6, S8, S9, S11) run in one copy of
this script beside N − 1 copies that fly the others (a flight takes about a core here; S2's 300 ms
budget is about three times the stall guard's reaction measured). The
JSON: ``{"items": {"S1": {"verdict", "figure", "counts", "wall_s"}, …}, "machine": {…}, "quick",
"seed", "wall_s"}``; the exit code is 0 only when every item run passes (2 for a bad argument).
"""

from __future__ import annotations

import argparse
import asyncio
import concurrent.futures
import contextlib
import dataclasses
import gc
import importlib.metadata
import json
import math
import os
import platform
import select
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
import tomllib
import traceback
import tty
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from companion.core.flight_core import MOCAP_FORWARD_HZ
from companion.runtime.session import FlightSession
from companion.config import VehicleConfig, load_site, load_vehicle, with_changes
from companion.app.control_socket import request
from companion.errors import AerograspError, DeviceError, InputRejected, LogError, MissionError, PreflightError
from companion.runtime.flightlog import FlightRecord, read_log
from companion.runtime.loop import WallClock
from companion.core.safety import Failsafe
from companion.types import Chi, FlightMode, JointCommand, JointMode, PoseSample
from companion.app.wiring import hardware_backend, scene_for
from missions import load_mission
from missions.schema import MAX_DURATION_S
from sim.emulated import GIL_SWITCH_INTERVAL_S, EmulatedVehicle
from sim.emulators import dynamixel as dxl
from sim.emulators import natnet as motive
from sim.emulators.px4 import PHYSICS_CHUNK_S
from sim.world import AUTOPILOT_DIVIDER, MAVLINK_DELAY_S

ROOT = Path(__file__).resolve().parents[1]
TEST_HOST_VEHICLE = ROOT / "tests" / "data" / "emulated-vehicle.toml"
EMULATED_HOVER = ROOT / "tests" / "data" / "emulated-hover.toml"
PICK_AND_PLACE = ROOT / "missions" / "builtin" / "pick-and-place.toml"
CLI = [sys.executable, "-m", "companion.app.cli"]
ITEMS = tuple(f"S{k}" for k in range(1, 16))
ALONE = ("S1", "S15")  # loop timings: nothing else of the scorecard runs beside their flight
BENCH = ("S6", "S8", "S9", "S11")  # no vehicle flies: these run beside the flights

HOVER_HEIGHT_M = 1.0
TAKEOFF_S = 2.0
LAND_SPEED_M_S = 0.5
IN_HOVER_M = 0.8  # true height that says the take-off is nearly done
SETTLE_S = 0.5  # into the hold before a fault, so the take-off transient is over
TRUTH_PERIOD_S = 0.02
EMULATOR_START_TIMEOUT_S = 20.0
COMPANION_START_S = 25.0  # process start, device hand-over and take-off on a loaded host
LANDED_TIMEOUT_S = 40.0
TAIL_CHARS = 160
MISSION_NOT_COMPLETED = 6  # aerograsp's exit code when a failsafe, an abort or a timeout ended the mission
MOTIVE_CLOCK_HZ = 10_000_000  # EmulatedVehicle leaves NatNetEmulator's HighResClockFrequency at its default
VEHICLE_BODY_ID = 1  # and its rigid-body id
FIRST_FRAME_NUMBER = 1  # and its first frame number
NATNET_RATE_HZ = 120.0  # and its frame rate


class ScorecardError(Exception):
    """A step of an item could not be carried out (a timeout, a process that died): the item fails."""


class NotReached(ScorecardError):
    """The flight ended, or never started, before the fault was due: nothing was measured yet, so the
    flight is tried again (up to ``FLIGHT_ATTEMPTS``) and the failed attempts are reported."""


FLIGHT_ATTEMPTS = 3


def until_reached(attempt: Callable[[int], Any]) -> tuple[Any, list[str]]:
    """``attempt(k)`` for k = 1, 2, … until one gets to its fault; (its value, why the others did not)."""
    unreached = []
    for k in range(1, FLIGHT_ATTEMPTS):
        try:
            return attempt(k), unreached
        except NotReached as exc:
            unreached.append(str(exc))
    try:
        return attempt(FLIGHT_ATTEMPTS), unreached
    except NotReached as exc:
        raise NotReached(f"{exc} (attempt {FLIGHT_ATTEMPTS} of {FLIGHT_ATTEMPTS})") from None


def trial(attempt: Callable[[int], dict]) -> dict:
    """One trial of a many-trial item: its counts, tried again if it did not get to its fault."""
    try:
        counts, unreached = until_reached(attempt)
    except ScorecardError as exc:
        return {"not_measured": str(exc), "pass": False}
    return counts | ({"unreached_attempts": unreached} if unreached else {})


def unmeasured(trials: list[dict]) -> str:
    """For a figure: how many trials measured nothing, and the first one's reason."""
    missed = [t["not_measured"] for t in trials if "not_measured" in t]
    return f"; {len(missed)} not measured ({missed[0]})" if missed else ""


def retried(attempt: Callable[[int], "Result"]) -> "Result":
    """One flight's item, tried again when the flight did not get to its fault."""
    result, unreached = until_reached(attempt)
    if unreached:
        result.counts["unreached_attempts"] = unreached
    return result


@dataclass(frozen=True)
class Scale:
    quick: bool
    hover_s: float  # S1
    fuzz_datagrams: int  # S6
    sigterm_trials: int  # S13
    sigkill_trials: int  # S14
    timing_hover_s: float  # S15: the audit's 137 s hover at full scale; at the CI scale S1's


QUICK = Scale(True, 30.0, 20_000, 2, 2, 30.0)
FULL = Scale(False, 600.0, 100_000, 5, 10, 137.0)


@dataclass
class Result:
    passed: bool
    figure: str
    counts: dict = field(default_factory=dict)
    wall_s: float = math.nan

    def as_json(self) -> dict:
        return {"verdict": "pass" if self.passed else "fail", "figure": self.figure, "counts": self.counts,
                "wall_s": round(self.wall_s, 1)}


@dataclass
class Run:
    """What every item gets: the scale, a seed, a scratch directory, the selected items."""

    scale: Scale
    seed: int
    tmp: Path
    selected: tuple[str, ...]
    shared: dict = field(default_factory=dict)

    def scratch(self, name: str) -> Path:
        path = self.tmp / name
        path.mkdir(parents=True, exist_ok=True)
        return path

    def rng(self, item: str) -> np.random.Generator:
        return np.random.default_rng([self.seed, int(item[1:])])


# --- small helpers ------------------------------------------------------------------------------

def toml_text(data: dict) -> str:
    """TOML for plain data: scalars (NaN and ±inf as TOML's literals), lists, tables, arrays of tables."""

    def value(v: Any) -> str:
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, int):
            return str(v)
        if isinstance(v, float):
            return "nan" if math.isnan(v) else ("inf" if v > 0 else "-inf") if math.isinf(v) else repr(v)
        if isinstance(v, str):
            return json.dumps(v, ensure_ascii=False)
        if isinstance(v, list):
            return "[" + ", ".join(value(x) for x in v) + "]"
        if isinstance(v, dict):
            return "{" + ", ".join(f"{json.dumps(str(k))} = {value(x)}" for k, x in v.items()) + "}"
        raise TypeError(f"no TOML for {type(v).__name__}")

    def is_table_array(v: Any) -> bool:
        return isinstance(v, list) and bool(v) and all(isinstance(x, dict) for x in v)

    lines: list[str] = []

    def table(prefix: str, d: dict) -> None:
        for k, v in d.items():
            if not isinstance(v, dict) and not is_table_array(v):
                lines.append(f"{json.dumps(str(k))} = {value(v)}")
        for k, v in d.items():
            name = f"{prefix}{json.dumps(str(k))}"
            if isinstance(v, dict):
                lines.append(f"\n[{name}]")
                table(f"{name}.", v)
            elif is_table_array(v):
                for item in v:
                    lines.append(f"\n[[{name}]]")
                    table(f"{name}.", item)

    table("", data)
    return "\n".join(lines) + "\n"


def hover_mission(directory: Path, hold_s: float, name: str = "scorecard-hover") -> Path:
    """Take off to 1 m, hold ``hold_s`` (in steps the schema allows), land."""
    holds, left = [], hold_s
    while left > 1e-9:
        holds.append({"kind": "hold", "duration_s": min(left, MAX_DURATION_S)})
        left -= holds[-1]["duration_s"]
    data = {"mission": {"name": name, "description": f"take off to {HOVER_HEIGHT_M:g} m, hold {hold_s:g} s, land"},
            "vehicle": {"start_position_m": [0.0, 0.0], "start_alpha_deg": [0.0, 110.0]},
            "steps": [{"kind": "takeoff", "height_m": HOVER_HEIGHT_M, "duration_s": TAKEOFF_S}, *holds,
                      {"kind": "land", "speed_m_s": LAND_SPEED_M_S}]}
    path = directory / f"{name}.toml"
    path.write_text(toml_text(data), encoding="utf-8")
    return path


def vehicle_file(directory: Path, label: str, shipped: tuple[tuple[str, str], ...] = ()) -> Path:
    """The test host's vehicle file with the ``(section, key)`` margins in ``shipped`` put back to
    the shipped vehicle's values."""
    if not shipped:
        return TEST_HOST_VEHICLE
    data = tomllib.loads(TEST_HOST_VEHICLE.read_text(encoding="utf-8"))
    reference = load_vehicle()
    for section, key in shipped:
        data.setdefault(section, {})[key] = getattr(getattr(reference, section), key)
    data["name"] = f"S-650 UAM (test host, {label})"
    path = directory / "vehicle.toml"
    path.write_text(toml_text(data), encoding="utf-8")
    return path


def hover_flight(directory: Path, hold_s: float, label: str = "",
                 shipped: tuple[tuple[str, str], ...] = ()) -> tuple[Path, VehicleConfig, Path]:
    """(vehicle file, its config, hover mission file) of one scorecard flight in ``directory``."""
    vehicle = vehicle_file(directory, label, shipped)
    return vehicle, load_vehicle(vehicle), hover_mission(directory, hold_s)


SHIPPED_STALL_GUARD = (("loop", "stall_timeout_s"),)
SHIPPED_SERVO_WATCHDOG = (("hardware", "dynamixel_watchdog_s"),)


def window_rates(times: np.ndarray, start: float, end: float) -> tuple[int, float]:
    """(fewest arrivals in any 1 s window inside [start, end], longest gap in s, the edges included)."""
    times = np.sort(times[(times >= start) & (times <= end)])
    starts = np.concatenate([[start], times[times <= end - 1.0]])
    counts = np.searchsorted(times, starts + 1.0, side="left") - np.searchsorted(times, starts, side="left")
    edges = np.concatenate([[start], times, [end]])
    return (int(counts.min()) if counts.size else 0), float(np.diff(edges).max())


def interpolate(t_query: np.ndarray, t: np.ndarray, values: np.ndarray) -> np.ndarray:
    return np.stack([np.interp(t_query, t, values[:, k]) for k in range(values.shape[1])], axis=-1)


def failsafe_events(record: FlightRecord, state: Failsafe | None = None) -> list:
    return [e for e in record.events if e.kind == "failsafe" and (state is None or e.detail.get("state") == state.value)]


def names_the_arm(reason: Any) -> bool:
    """Whether a logged failsafe reason tells the operator it was the arm (the port's name in the
    flight session), rather than only that its joint readings went stale. This reads the log's text on
    purpose: what the operator is told is the thing judged."""
    return isinstance(reason, str) and "arm" in reason.replace("-", " ").split()


def quiet_logging() -> None:
    """Only errors from the drivers and MAVSDK: the items report what they measure themselves."""
    import logging

    logging.basicConfig(level=logging.ERROR, format="scorecard: %(name)s: %(message)s")


def ms(seconds: float) -> str:
    return f"{1000.0 * seconds:.0f} ms" if math.isfinite(seconds) else "never"


# --- the emulated vehicle in a thread of this process ---------------------------------------------

@dataclass(frozen=True)
class VehicleState:
    t_s: float  # monotonic
    pos_enu_m: np.ndarray  # the plant's true position
    mocap_enu_m: np.ndarray  # the newest mocap frame the emulator streams
    armed: bool
    mode: FlightMode
    on_ground: bool


class EmulatorHost:
    """``EmulatedVehicle`` served from its own event-loop thread; its true state sampled at 50 Hz."""

    def __init__(self, cfg: VehicleConfig, mission, seed: int, px4_params: dict[str, float] | None = None):
        self.cfg = cfg
        self.scene = scene_for(mission)
        self.seed = seed
        self.px4_params = px4_params
        self.vehicle: EmulatedVehicle | None = None
        self.endpoints: dict | None = None
        self.truth: list[VehicleState] = []
        self._error: BaseException | None = None
        self._ready = threading.Event()
        self._done = threading.Event()
        self._loop: asyncio.AbstractEventLoop | None = None
        self._stop: asyncio.Event | None = None
        self._threads: list[threading.Thread] = []
        self.gc_pauses: list[tuple[float, float]] = []  # (monotonic start, duration s)
        self._gc_started = 0.0

    @classmethod
    def for_mission(cls, cfg: VehicleConfig, mission_path: Path, seed: int,
                    px4_params: dict[str, float] | None = None) -> "EmulatorHost":
        return cls(cfg, load_mission(mission_path, vehicle=cfg), seed, px4_params)

    def _on_gc(self, phase: str, info: dict) -> None:
        if phase == "start":
            self._gc_started = time.monotonic()
        else:
            self.gc_pauses.append((self._gc_started, time.monotonic() - self._gc_started))

    def longest_gc_pause_s(self, t0: float, t1: float) -> float:
        return max((d for t, d in self.gc_pauses if t0 <= t <= t1), default=0.0)

    def __enter__(self) -> "EmulatorHost":
        sys.setswitchinterval(GIL_SWITCH_INTERVAL_S)  # what `aerograsp emulate` sets for its device threads
        gc.callbacks.append(self._on_gc)  # a collection stops every emulator: the rig's own stalls
        server = threading.Thread(target=lambda: asyncio.run(self._serve()), name="scorecard-emulator", daemon=True)
        server.start()
        self._threads.append(server)
        if not self._ready.wait(EMULATOR_START_TIMEOUT_S) or self.vehicle is None:
            self.__exit__(None, None, None)
            raise ScorecardError(f"the emulated vehicle did not start: {self._error!r}")
        sampler = threading.Thread(target=self._sample, name="scorecard-truth", daemon=True)
        sampler.start()
        self._threads.append(sampler)
        return self

    def __exit__(self, *exc) -> None:
        with contextlib.suppress(ValueError):
            gc.callbacks.remove(self._on_gc)
        self._done.set()
        if self._loop is not None and self._stop is not None:
            self._loop.call_soon_threadsafe(self._stop.set)
        for thread in self._threads:
            thread.join(timeout=15.0)

    async def _serve(self) -> None:
        self._loop, self._stop = asyncio.get_running_loop(), asyncio.Event()
        try:
            vehicle = EmulatedVehicle(self.cfg, self.scene, self.seed, self.px4_params)
            async with vehicle as endpoints:
                self.vehicle, self.endpoints = vehicle, endpoints
                self._ready.set()
                await self._stop.wait()
        except BaseException as exc:  # reported by __enter__ or by the next wait
            self._error = exc
        finally:
            self._ready.set()

    def _sample(self) -> None:
        while not self._done.wait(TRUTH_PERIOD_S):
            self.truth.append(self.state())

    # --- reading and driving it ---

    @property
    def px4(self):
        return self.vehicle.px4

    @property
    def natnet(self) -> motive.NatNetEmulator:
        return self.vehicle.natnet

    def state(self) -> VehicleState:
        world = self.vehicle.world
        with self.vehicle.world_lock:
            mocap = world.mocap()
            c = world.commander
            return VehicleState(time.monotonic(), world.plant.pos_enu_m.copy(),
                                mocap.pos_enu_m.copy() if mocap is not None else np.full(3, np.nan),
                                c.armed, c.mode, bool(world.plant.on_ground))

    def in_loop(self, function: Callable, *args) -> Any:
        """Run ``function(*args)`` on the emulators' event loop (the NatNet server lives there)."""
        future: concurrent.futures.Future = concurrent.futures.Future()

        def call() -> None:
            try:
                future.set_result(function(*args))
            except BaseException as exc:
                future.set_exception(exc)

        self._loop.call_soon_threadsafe(call)
        return future.result(timeout=10.0)

    def run_coroutine(self, coroutine) -> concurrent.futures.Future:
        return asyncio.run_coroutine_threadsafe(coroutine, self._loop)

    def wait_for(self, predicate: Callable[[VehicleState], bool], timeout_s: float, what: str,
                 companion: "Process | Daemon | None" = None,
                 failure: type[ScorecardError] = ScorecardError) -> VehicleState:
        t_end = time.monotonic() + timeout_s
        while True:
            if self.px4.error is not None:
                raise ScorecardError(f"the PX4 emulator stopped: {self.px4.error!r}")
            state = self.state()
            if predicate(state):
                return state
            ended = companion.ended() if companion is not None else None
            if ended is not None:
                raise failure(f"{ended}, before {what}")
            if time.monotonic() > t_end:
                raise failure(f"no {what} within {timeout_s:g} s")
            time.sleep(0.02)

    def hold_started(self, timeout_s: float = COMPANION_START_S, companion: "Process | Daemon | None" = None) -> float:
        """Wait until the mission's hold has run ``SETTLE_S``; the monotonic time its hold began.
        NotReached when the companion never got there."""
        self.wait_for(lambda s: s.mode is FlightMode.OFFBOARD and s.pos_enu_m[2] > IN_HOVER_M, timeout_s,
                      "take-off to the hover height", companion, NotReached)
        offboard = next(c.t_wall_s for c in self.px4.mode_history if c.mode is FlightMode.OFFBOARD)
        hold_start = offboard + TAKEOFF_S
        time.sleep(max(0.0, hold_start + SETTLE_S - time.monotonic()))
        ended = companion.ended() if companion is not None else None
        if ended is not None:
            raise NotReached(f"{ended}, in the take-off")
        return hold_start

    def landed(self, timeout_s: float = LANDED_TIMEOUT_S, companion: "Process | Daemon | None" = None) -> VehicleState:
        return self.wait_for(lambda s: not s.armed and s.on_ground, timeout_s, "disarmed on the ground", companion)

    def truth_between(self, t0: float, t1: float) -> list[VehicleState]:
        return [s for s in list(self.truth) if t0 <= s.t_s <= t1]

    def arm_time(self) -> float:
        """When the first accepted ARM command arrived (monotonic)."""
        for c in list(self.px4.commands):
            if c.command == mavlink.MAV_CMD_COMPONENT_ARM_DISARM and c.params[0] == 1 and c.result == 0:
                return c.t_wall_s
        return math.nan

    def arm_commands_after(self, t_s: float) -> int:
        return sum(1 for c in list(self.px4.commands)
                   if c.t_wall_s > t_s and c.command == mavlink.MAV_CMD_COMPONENT_ARM_DISARM and c.params[0] == 1)

    def site_file(self, path: Path, *, mavlink_url: str | None = None, dynamixel: str | None = None) -> Path:
        e = self.endpoints
        natnet = e["natnet"]
        site = {"mavlink": mavlink_url or e["mavlink"],
                "natnet": f"{natnet['host']}:{natnet['command_port']}:{natnet['data_port']}",
                "natnet_local": natnet["host"], "dynamixel": dynamixel or e["dynamixel"], "jrk": e["jrk"],
                "encoder": e["encoder"], "band_switch": e.get("band_switch", "")}
        path.write_text(toml_text(site), encoding="utf-8")
        return path


def clock_offset_s(record: FlightRecord, host: EmulatorHost) -> float:
    """Monotonic time minus companion time: the ARM command's arrival against the log's ``armed``
    event (written once the ACK is back, so a log time maps at most one round trip early)."""
    armed = next((e.t_s for e in record.events if e.kind == "armed"), math.nan)
    return host.arm_time() - armed


# --- processes of the companion -----------------------------------------------------------------

class Process:
    """A companion command in its own process, its output in a file."""

    def __init__(self, args: list[str], output: Path):
        self.output = output
        env = {k: v for k, v in os.environ.items() if k not in ("NOTIFY_SOCKET", "WATCHDOG_USEC")}
        with open(output, "wb") as out:
            self._popen = subprocess.Popen(CLI + args, stdin=subprocess.DEVNULL, stdout=out, stderr=subprocess.STDOUT,
                                           env=env, cwd=ROOT)
        self.pid = self._popen.pid

    def returncode(self) -> int | None:
        return self._popen.poll()

    def ended(self) -> str | None:
        """How the command ended, once it has."""
        code = self._popen.poll()
        return None if code is None else f"the companion exited ({code}): {self.tail()}"

    def signal(self, sig: int) -> float:
        """Send ``sig``; the monotonic time it was sent."""
        t = time.monotonic()
        self._popen.send_signal(sig)
        return t

    def wait(self, timeout_s: float) -> int:
        try:
            return self._popen.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            self.stop()
            raise ScorecardError(f"the companion did not exit within {timeout_s:g} s: {self.tail()}") from None

    def flight_over(self, run_dir: Path, timeout_s: float) -> str:
        """Wait for ``aerograsp run``'s flight to end, not for the figures it draws afterwards: its
        run directory's summary (written first) appears, or it exits; then stop it. The outcome."""
        summary, t_end = run_dir / "summary.json", time.monotonic() + timeout_s
        while not summary.exists() and self._popen.poll() is None:
            if time.monotonic() > t_end:
                self.stop()
                raise ScorecardError(f"the flight did not end within {timeout_s:g} s: {self.tail()}")
            time.sleep(0.1)
        time.sleep(0.1)  # the summary is written in one call; let it finish
        self.stop()
        return json.loads(summary.read_text())["outcome"] if summary.exists() else f"no summary: {self.tail()}"

    def stop(self) -> None:
        if self._popen.poll() is None:
            self._popen.kill()
            self._popen.wait(timeout=10.0)

    def tail(self) -> str:
        """What the command said last about how it ended: its outcome or error line, or the
        exception that ended it."""
        lines = [line.strip() for line in self.output.read_text(errors="replace").splitlines() if line.strip()]
        said = [k for k, line in enumerate(lines) if line.startswith(("outcome:", "aerograsp ", "Traceback"))]
        if not said:
            return (lines[-1] if lines else "")[:TAIL_CHARS]
        last = lines[-1] if lines[said[-1]].startswith("Traceback") else lines[said[-1]]
        return last[:TAIL_CHARS]

    def __enter__(self) -> "Process":
        return self

    def __exit__(self, *exc) -> None:
        self.stop()


def fly(host: EmulatorHost, directory: Path, mission: Path, vehicle: Path | None,
        site: Path | None = None) -> tuple[Process, Path]:
    """``aerograsp run MISSION --backend hardware`` against the host's emulators (or the devices
    ``site`` names); (process, run dir)."""
    out = directory / "run"
    site = site or host.site_file(directory / "site.toml")
    args = ["run", str(mission), "--backend", "hardware", "--site", str(site), "--out", str(out),
            "--json", str(directory / "summary.json")]
    if vehicle is not None:
        args += ["--vehicle", str(vehicle)]
    return Process(args, directory / "output.txt"), out


class Daemon:
    """``aerograsp serve --backend hardware`` against the host's emulators, driven over its socket."""

    def __init__(self, host: EmulatorHost, directory: Path, vehicle: Path):
        directory.mkdir(parents=True, exist_ok=True)
        self.socket = directory / "control.sock"
        self._next_status_s = -math.inf
        site = host.site_file(directory / "site.toml")
        self.process = Process(["serve", "--backend", "hardware", "--config", str(vehicle), "--site", str(site),
                                "--socket", str(self.socket), "--runs-dir", str(directory / "runs")],
                               directory / "output.txt")

    def call(self, **message) -> dict | None:
        try:
            return request(self.socket, message, timeout_s=5.0)
        except (AerograspError, OSError):
            return None

    def ended(self) -> str | None:
        """How the daemon, or the flight it was asked for, ended, once it has (asked at most 2 Hz)."""
        ended = self.process.ended()
        if ended is not None or time.monotonic() < self._next_status_s:
            return ended
        self._next_status_s = time.monotonic() + 0.5
        status = self.call(cmd="status")
        if status is not None and status["daemon"]["state"] == "idle" and status.get("last_run"):
            return f"the daemon's flight ended: {status['last_run']['outcome'][:TAIL_CHARS]}"
        return None

    def wait(self, predicate: Callable[[dict], bool], timeout_s: float, what: str,
             failure: type[ScorecardError] = ScorecardError) -> dict:
        t_end = time.monotonic() + timeout_s
        while time.monotonic() < t_end:
            if self.process.returncode() is not None:
                raise failure(f"the daemon exited ({self.process.returncode()}) before {what}: {self.process.tail()}")
            status = self.call(cmd="status")
            if status is not None and predicate(status):
                return status
            time.sleep(0.1)
        raise failure(f"no {what} within {timeout_s:g} s: {self.process.tail()}")

    def ready(self) -> None:
        self.wait(lambda s: s["daemon"]["state"] == "idle" and s["preflight"] == {"problems": []},
                  COMPANION_START_S, "idle daemon with a clean preflight", NotReached)

    def start(self, mission: Path) -> Path:
        reply = self.call(cmd="start", mission=str(mission))
        if not reply or not reply.get("ok"):
            raise NotReached(f"start refused: {reply}")
        return Path(reply["run_dir"])


# --- S1, S15: one long hover on the shipped vehicle -----------------------------------------------

@dataclass
class LongHover:
    outcome: str
    hold_s: float  # planned
    hold_start_s: float  # monotonic
    hold_end_s: float  # monotonic: the landing's start, or whatever ended the hold first
    setpoint_times: np.ndarray  # monotonic arrivals at the emulator
    tick_times: np.ndarray  # companion clock
    offset_s: float
    failsafes: list  # (monotonic, state, reason)
    ending: str  # what ended the flight: its summary's outcome, or the companion's last words
    longest_gc_pause_ms: float  # the emulator host's, in the hold: every emulator stood still that long
    unreached: list = field(default_factory=list)  # earlier attempts that never took off

    def cut_short(self, wanted_s: float) -> str:
        """Why the hold ended before ``wanted_s``, for a figure; empty when it did not."""
        return "" if self.hold_end_s - self.hold_start_s >= wanted_s - 0.1 else f"; the hold was cut short: {self.ending}"


def long_hover(run: Run) -> LongHover:
    """The one hover S1 and S15 share (flown for the longer of the two): flown once, or failed once."""
    if "long_hover" not in run.shared:
        hold_s = max([run.scale.hover_s] * ("S1" in run.selected) + [run.scale.timing_hover_s] * ("S15" in run.selected))
        try:
            hover, unreached = until_reached(lambda k: _long_hover(run, hold_s, k))
            hover.unreached = unreached
            run.shared["long_hover"] = hover
        except ScorecardError as exc:
            run.shared["long_hover"] = exc
    if isinstance(run.shared["long_hover"], ScorecardError):
        raise run.shared["long_hover"]
    return run.shared["long_hover"]


def _long_hover(run: Run, hold_s: float, attempt: int) -> LongHover:
    directory = run.scratch(f"long-hover-{attempt}")
    cfg = load_vehicle()
    mission = hover_mission(directory, hold_s)
    with EmulatorHost.for_mission(cfg, mission, run.seed) as host:
        process, out = fly(host, directory, mission, vehicle=None)
        with process:
            outcome = process.flight_over(out, hold_s + 2 * COMPANION_START_S)
        try:
            record = read_log(out / "flight.mcap")
        except LogError:
            raise NotReached(f"no flight log: {process.tail()}") from None
        offset = clock_offset_s(record, host)
        kinds = {e.kind: e.t_s for e in reversed(record.events)}
        if "takeoff_done" not in kinds:
            raise NotReached(f"the take-off was never done: {process.tail()}")
        start = kinds["takeoff_done"] + offset
        ticks = record["estimate"]["t_s"]
        # the hold ends where the mission's landing, a failsafe landing or the autopilot's begins
        endings = [e.t_s for e in record.events if e.kind in ("land_started", "autopilot_land")]
        endings += [e.t_s for e in failsafe_events(record, Failsafe.LAND)]
        end = min([t for t in endings if t > kinds["takeoff_done"]], default=ticks[-1]) + offset
        failsafes = [(e.t_s + offset, e.detail.get("state"), e.detail.get("reason")) for e in failsafe_events(record)]
        return LongHover(outcome, hold_s, start, end, np.array([r.t_wall_s for r in list(host.px4.setpoints)]),
                         ticks, offset, failsafes, outcome, round(1000 * host.longest_gc_pause_s(start, end), 1))


def s1_setpoint_stream(run: Run) -> Result:
    hover = long_hover(run)
    duration = run.scale.hover_s
    end = min(hover.hold_end_s, hover.hold_start_s + duration)
    lasted = end - hover.hold_start_s
    fewest, gap = window_rates(hover.setpoint_times, hover.hold_start_s, end)
    passed = fewest >= 150 and gap < 0.1 and lasted >= duration - 0.1
    return Result(passed, f"fewest {fewest} setpoints in a 1 s window, longest gap {ms(gap)}, over {lasted:.0f} s of "
                          f"hold (shipped vehicle){hover.cut_short(duration)}",
                  {"hold_s": round(lasted, 1), "fewest_per_1s_window": fewest, "longest_gap_ms": round(1000 * gap, 1),
                   "setpoints": int(np.sum((hover.setpoint_times >= hover.hold_start_s) & (hover.setpoint_times <= end))),
                   "failsafes": len([f for f in hover.failsafes if hover.hold_start_s <= f[0] <= end]),
                   "outcome": hover.outcome, "host_longest_gc_pause_ms": hover.longest_gc_pause_ms,
                   "unreached_attempts": hover.unreached})


def s15_loop_timing(run: Run) -> Result:
    hover = long_hover(run)
    period = 1.0 / load_vehicle().loop.rate_hz
    end = min(hover.hold_end_s, hover.hold_start_s + run.scale.timing_hover_s)
    ticks = hover.tick_times + hover.offset_s
    ticks = ticks[(ticks >= hover.hold_start_s) & (ticks <= end)]
    intervals = np.diff(ticks)
    p50, p99 = np.percentile(intervals, [50, 99]) if intervals.size else (math.nan, math.nan)
    worst = float(intervals.max()) if intervals.size else math.nan
    failsafes = [f for f in hover.failsafes if hover.hold_start_s <= f[0] <= end]
    lasted = end - hover.hold_start_s
    passed = not failsafes and lasted >= run.scale.timing_hover_s - 0.1 and p99 - period <= 0.005
    reasons = sorted({f"{f[1]}: {f[2]}" for f in failsafes})
    return Result(passed, f"tick interval p50 {1000 * p50:.1f} / p99 {1000 * p99:.1f} / max {1000 * worst:.0f} ms over "
                          f"{lasted:.0f} s (period {1000 * period:g} ms), {len(failsafes)} failsafes (shipped vehicle)"
                          f"{hover.cut_short(run.scale.timing_hover_s)}",
                  {"hold_s": round(lasted, 1), "ticks": int(ticks.size), "p50_ms": round(1000 * p50, 2),
                   "p99_ms": round(1000 * p99, 2), "max_ms": round(1000 * worst, 1),
                   "over_2_periods": int(np.sum(intervals > 2 * period)), "failsafes": len(failsafes),
                   "failsafe_reasons": reasons[:5], "unreached_attempts": hover.unreached})


# --- S2: the event loop blocked in hover -----------------------------------------------------------

class SendTimes:
    """The flight link as the flight session sees it, noting when each ``send_setpoint`` returned."""

    def __init__(self, link):
        self._link = link
        self.last_send_s = math.nan

    async def send_setpoint(self, setpoint) -> None:
        await self._link.send_setpoint(setpoint)
        self.last_send_s = time.monotonic()

    def __getattr__(self, name: str):
        return getattr(self._link, name)


BLOCK_S = 2.0


def _blocking_companion(vehicle: str, mission_path: str, site: str, connection) -> None:
    """S2's companion, in a process of its own: fly, and block the event loop for ``BLOCK_S`` in hover.
    Sends back (monotonic) when the block began and when the last ``send_setpoint`` returned."""
    quiet_logging()
    cfg = load_vehicle(vehicle)
    mission = load_mission(mission_path, vehicle=cfg)
    ports = hardware_backend(cfg, load_site(site)).ports
    link = ports.flight = SendTimes(ports.flight)
    companion = FlightSession(cfg, mission, ports)

    async def scenario() -> dict:
        flight = asyncio.create_task(companion.run())
        while companion.step_name != "hold":
            if flight.done():
                return {"trouble": f"the flight ended before the hover: {flight.exception() or flight.result().outcome}"}
            await asyncio.sleep(0.05)
        await asyncio.sleep(SETTLE_S)
        if companion.step_name != "hold":
            return {"trouble": f"the hover was interrupted before the block ({companion.step_name})"}
        t_block = time.monotonic()
        time.sleep(BLOCK_S)  # on purpose: the event loop is stuck, every other thread runs
        with contextlib.suppress(AerograspError):
            await flight
        return {"block_s": t_block, "last_send_s": link.last_send_s}

    connection.send(asyncio.run(scenario()))


def s2_blocked_loop(run: Run) -> Result:
    return retried(lambda k: _blocked_loop(run, k))


def _blocked_loop(run: Run, attempt: int) -> Result:
    import multiprocessing

    directory = run.scratch(f"S2-{attempt}")
    vehicle, cfg, mission = hover_flight(directory, 8.0, "shipped stall guard", SHIPPED_STALL_GUARD)
    with EmulatorHost.for_mission(cfg, mission, run.seed) as host:
        site = host.site_file(directory / "site.toml")
        context = multiprocessing.get_context("spawn")  # a fresh interpreter, as `aerograsp run` would be
        receiver, sender = context.Pipe(duplex=False)
        child = context.Process(target=_blocking_companion, args=(str(vehicle), str(mission), str(site), sender))
        child.start()
        try:
            if not receiver.poll(COMPANION_START_S + 30.0):
                raise ScorecardError("the companion reported nothing")
            report = receiver.recv()
        finally:
            child.join(timeout=30.0)
            if child.is_alive():
                child.kill()
        if "trouble" in report:
            raise NotReached(report["trouble"])
        last = report["last_send_s"]
        after = [c for c in list(host.px4.mode_history) if c.t_wall_s > last]
        taken = next((c for c in after if c.mode in (FlightMode.HOLD, FlightMode.LAND)), None)
        latency = taken.t_wall_s - last if taken is not None else math.inf
        ended = host.landed()
    passed = latency < 0.3
    return Result(passed, f"{taken.mode.value.upper() if taken else 'no HOLD'} on the wire {ms(latency)} after the last "
                          f"setpoint, loop blocked {BLOCK_S:g} s in hover (shipped stall guard "
                          f"{cfg.loop.stall_timeout_s:g} s)",
                  {"latency_ms": round(1000 * latency, 1) if math.isfinite(latency) else None,
                   "modes_after": [c.mode.value for c in after], "stall_timeout_s": cfg.loop.stall_timeout_s,
                   "block_after_last_send_ms": round(1000 * (report["block_s"] - last), 1),
                   "landed_after_block_s": round(ended.t_s - report["block_s"], 1)})


# --- S3: SIGKILL in hover ------------------------------------------------------------------------

def s3_sigkill(run: Run) -> Result:
    return retried(lambda k: _sigkill(run, k))


def _sigkill(run: Run, attempt: int) -> Result:
    directory = run.scratch(f"S3-{attempt}")
    vehicle, cfg, mission = hover_flight(directory, 10.0)
    with EmulatorHost.for_mission(cfg, mission, run.seed) as host:
        process, _ = fly(host, directory, mission, vehicle)
        with process:
            host.hold_started(companion=process)
            t_kill = process.signal(signal.SIGKILL)
            process.wait(10.0)
            ended = host.landed()
        loss_s = host.vehicle.world.commander.params["COM_OF_LOSS_T"]
        last = list(host.px4.setpoints)[-1]
        taken = next((c for c in list(host.px4.mode_history)
                      if c.t_world_s > last.t_world_s and c.mode in (FlightMode.HOLD, FlightMode.LAND)), None)
        # PX4 counts COM_OF_LOSS_T from the last setpoint it received: the link's delay later
        decision_s = MAVLINK_DELAY_S + AUTOPILOT_DIVIDER * host.vehicle.world.physics_dt_s + PHYSICS_CHUNK_S
    after = taken.t_world_s - last.t_world_s if taken is not None else math.inf
    passed = after <= loss_s + decision_s
    return Result(passed, f"{taken.mode.value.upper() if taken else 'no failsafe'} {after:.3f} s after the last setpoint "
                          f"(COM_OF_LOSS_T {loss_s:g} s), disarmed on the ground {ended.t_s - t_kill:.1f} s after the kill",
                  {"failsafe_after_last_setpoint_s": round(after, 4) if math.isfinite(after) else None,
                   "mode": taken.mode.value if taken else None, "com_of_loss_t_s": loss_s,
                   "disarmed_after_kill_s": round(ended.t_s - t_kill, 2)})


# --- S4: mocap gaps --------------------------------------------------------------------------------

@dataclass
class GapOutcome:
    gap_s: float
    deviation_m: float
    went_on: bool  # still flying the mission 1 s after the gap, no failsafe landing meanwhile
    landed: bool  # a failsafe landing began after the gap's start, and the vehicle ended disarmed on the ground
    landed_from_loss_m: float
    descent_m: float  # height lost during the gap
    not_measured: str | None = None  # why the gap could not be judged (the landing after an earlier gap, …)


def _drop_mocap(host: EmulatorHost, gap_s: float) -> float:
    """No NatNet frame for ``gap_s`` from now; the monotonic time the gap began."""
    def drop() -> float:
        host.natnet.drop_frames(round(gap_s * NATNET_RATE_HZ))
        return time.monotonic()

    return host.in_loop(drop)


def _gap_flight(run: Run, name: str, gaps: tuple[tuple[float, float], ...], hold_s: float,
                attempt: int) -> list[GapOutcome]:
    """One flight with mocap gaps ``(seconds into the hold, length)``."""
    directory = run.scratch(f"S4-{name}-{attempt}")
    vehicle, cfg, mission = hover_flight(directory, hold_s)
    with EmulatorHost.for_mission(cfg, mission, run.seed) as host:
        process, out = fly(host, directory, mission, vehicle)
        with process:
            hold_start = host.hold_started(companion=process)
            started = []
            for at_s, gap_s in gaps:
                time.sleep(max(0.0, hold_start + at_s - time.monotonic()))
                started.append(_drop_mocap(host, gap_s))
            process.flight_over(out, hold_s + LANDED_TIMEOUT_S)
            final = host.landed(timeout_s=5.0)
        record = read_log(out / "flight.mcap")
        offset = clock_offset_s(record, host)
        landings = [(e.t_s + offset, e.detail.get("reason")) for e in failsafe_events(record, Failsafe.LAND)]
        early = [why for t, why in landings if t < started[0]]
        if early:
            raise NotReached(f"a failsafe landing began before the first gap: {early[0]}")
        outcomes = []
        for (_, gap_s), t0 in zip(gaps, started):
            t1 = t0 + gap_s
            during = host.truth_between(t0, t1 + 1.0)
            p0 = during[0].pos_enu_m
            before = [why for t, why in landings if t < t0]
            outcomes.append(GapOutcome(
                gap_s, max(float(np.linalg.norm(s.pos_enu_m - p0)) for s in during),
                went_on=not any(t0 <= t <= t1 + 1.0 for t, _ in landings) and during[-1].armed and not during[-1].on_ground,
                landed=any(t >= t0 for t, _ in landings) and not final.armed and final.on_ground,
                landed_from_loss_m=float(np.linalg.norm(final.pos_enu_m[:2] - p0[:2])),
                descent_m=float(p0[2] - min(s.pos_enu_m[2] for s in during if s.t_s <= t1)),
                not_measured=f"the earlier gap's landing had begun ({before[0]})" if before else None))
    return outcomes


def _judge_gap(o: GapOutcome) -> tuple[bool, str]:
    if o.not_measured is not None:
        return False, f"not measured: {o.not_measured}"
    if o.gap_s < 0.9:
        limit_m = 0.10 if o.gap_s < 0.3 else 0.30
        return o.deviation_m <= limit_m and o.went_on, f"{o.deviation_m:.2f} m, {'went on' if o.went_on else 'did not go on'}"
    if o.gap_s < 5.0:
        return (o.landed and o.landed_from_loss_m <= 1.0,
                f"landed {o.landed_from_loss_m:.2f} m from the loss point" if o.landed else "did not land")
    return o.landed and o.descent_m >= 0.3, f"descended {o.descent_m:.2f} m in the gap, {'landed' if o.landed else 'did not land'}"


GAP_FLIGHTS = (("short", ((1.0, 0.2), (3.5, 0.5)), 6.0), ("1s", ((1.0, 1.0),), 5.0), ("6s", ((1.0, 6.0),), 9.0))


def s4_mocap_gaps(run: Run) -> Result:
    outcomes, unreached = [], []
    for name, gaps, hold_s in GAP_FLIGHTS:
        try:
            flown, missed = until_reached(lambda k: _gap_flight(run, name, gaps, hold_s, k))
            outcomes += flown
            unreached += missed
        except ScorecardError as exc:  # this flight's gaps are not measured; the other flights still are
            outcomes += [GapOutcome(gap_s, math.nan, False, False, math.nan, math.nan, str(exc)) for _, gap_s in gaps]
    verdicts = [_judge_gap(o) for o in outcomes]
    figure = " · ".join(f"{o.gap_s:g} s: {text}{'' if ok else ' (FAIL)'}" for o, (ok, text) in zip(outcomes, verdicts))
    return Result(all(ok for ok, _ in verdicts), figure + " (test host vehicle)",
                  {f"gap_{o.gap_s:g}s": {"deviation_m": round(o.deviation_m, 3), "went_on": o.went_on, "landed": o.landed,
                                         "landed_from_loss_m": round(o.landed_from_loss_m, 2),
                                         "descent_in_gap_m": round(o.descent_m, 2), "not_measured": o.not_measured,
                                         "pass": ok}
                   for o, (ok, _) in zip(outcomes, verdicts)} | ({"unreached_attempts": unreached} if unreached else {}))


# --- S5: invalid mocap frames in hover -------------------------------------------------------------

S5_FRAMES = 10_000
S5_TICK_S = 1.0 / 60.0  # one frame that takes a real frame's number per two real frames
TAKES_A_NUMBER = ("jump", "jump", "wrong body", "stale")  # cycled, one per tick: fresh frame numbers
PER_TICK = ("nan", "inf", "bad quaternion", "repeated") * 4  # rejected before they count as a frame
INVALID_KINDS = ("jump", "wrong body", "stale", "nan", "inf", "bad quaternion", "repeated")
REACHED_PX4_M = 0.10  # half the smallest injected displacement
REACHED_ESTIMATE_M = 0.05  # what one fused 0.2 m jump does to the estimate (issue 11: 2 m → 0.48 m)
STREAM_KEPT = 0.9  # of its frame rate the real stream must keep while the invalid frames go out


def _unit_vector(rng: np.random.Generator) -> np.ndarray:
    v = rng.normal(size=3)
    return v / np.linalg.norm(v)


def invalid_frame(kind: str, hw, version: tuple[int, int], pos_enu_m: np.ndarray, rng: np.random.Generator) -> bytes:
    """One hostile NAT_FRAMEOFDATA about the mocap position ``pos_enu_m``, frame number 0 (patched in
    when it is sent); every kind also carries a displaced position, so that one reaching the
    estimate or PX4 shows."""
    body, latency_s = motive.RigidBodyModel(hw.natnet_rigid_body, VEHICLE_BODY_ID), 0.01
    if kind == "wrong body":
        body = motive.RigidBodyModel("intruder", VEHICLE_BODY_ID + 6)
    elif kind == "stale":
        latency_s = rng.uniform(0.1, 2.0)
    displaced = PoseSample(t_s=0.0, pos_enu_m=pos_enu_m + rng.uniform(0.2, 5.0) * _unit_vector(rng),
                           q_wxyz=np.array([1.0, 0.0, 0.0, 0.0]), latency_s=latency_s)
    # the client reads only differences of the stamps (latency = transmit − mid-exposure)
    content = motive.motive_frame(0, body, displaced, hw.natnet_up_axis, motive.TICK_ORIGIN, MOTIVE_CLOCK_HZ)
    record = content.rigid_bodies[0]
    if kind in ("nan", "inf"):
        pos = list(record.pos_motive_m)
        pos[int(rng.integers(3))] = math.nan if kind == "nan" else float(rng.choice([math.inf, -math.inf]))
        record = dataclasses.replace(record, pos_motive_m=tuple(pos))
    elif kind == "bad quaternion":
        scale = rng.choice([rng.uniform(0.0, 0.9), rng.uniform(1.1, 3.0)])
        record = dataclasses.replace(record, q_motive_xyzw=tuple(scale * np.asarray(record.q_motive_xyzw)))
    content = dataclasses.replace(content, rigid_bodies=(record,))
    return motive.encode_message(motive.NAT_FRAMEOFDATA, motive.encode_frame_of_data(version, content))


FRAME_NUMBER_AT = 4  # after the 4-byte message header, a frame's payload begins with its int32 number
POOL_PER_KIND = 64  # distinct frames of each kind, cycled: built beforehand, the sending stays cheap


def invalid_frame_pool(host: EmulatorHost, rng: np.random.Generator) -> dict[str, list[bytes]]:
    """Frames of every kind about where the vehicle hovers now, in the stream's version."""
    pos, version = host.state().mocap_enu_m, host.natnet.stream_version
    return {kind: [invalid_frame(kind, host.cfg.hardware, version, pos, rng) for _ in range(POOL_PER_KIND)]
            for kind in INVALID_KINDS}


async def _inject_invalid(host: EmulatorHost, pool: dict[str, list[bytes]], total: int,
                          sent: dict) -> tuple[float, float]:
    """``total`` frames from ``pool`` between the real ones, on the emulators' loop, where the
    stream's frame numbers are counted: fresh numbers take the next real frame's, repeated ones
    the last one sent."""
    natnet, t0, k = host.natnet, time.monotonic(), 0
    while sum(sent.values()) < total:
        next_number = FIRST_FRAME_NUMBER + natnet.counters.frames_sent + natnet.counters.frames_skipped
        for kind in (TAKES_A_NUMBER[k % len(TAKES_A_NUMBER)],) + PER_TICK:
            if sum(sent.values()) < total:
                frame = bytearray(pool[kind][sent[kind] % POOL_PER_KIND])
                number = next_number - 1 if kind == "repeated" else next_number
                frame[FRAME_NUMBER_AT:FRAME_NUMBER_AT + 4] = number.to_bytes(4, "little", signed=True)
                natnet.send_raw(bytes(frame))
                sent[kind] += 1
        k += 1
        await asyncio.sleep(max(0.0, t0 + k * S5_TICK_S - time.monotonic()))
    return t0, time.monotonic()


def s5_invalid_frames(run: Run) -> Result:
    return retried(lambda k: _invalid_frames(run, k))


def _invalid_frames(run: Run, attempt: int) -> Result:
    directory = run.scratch(f"S5-{attempt}")
    inject_s = S5_FRAMES / (1 + len(PER_TICK)) * S5_TICK_S
    vehicle, cfg, mission = hover_flight(directory, inject_s + 2 * SETTLE_S + 2.0)
    sent = {kind: 0 for kind in INVALID_KINDS}
    with EmulatorHost.for_mission(cfg, mission, run.seed) as host:
        process, out = fly(host, directory, mission, vehicle)
        with process:
            host.hold_started(companion=process)
            pool = invalid_frame_pool(host, run.rng("S5"))
            odometry_before, streamed = len(host.px4.odometry), host.natnet.counters.frames_sent
            t0, t1 = host.run_coroutine(_inject_invalid(host, pool, S5_FRAMES, sent)).result(inject_s + 30.0)
            stream_hz = (host.natnet.counters.frames_sent - streamed) / (t1 - t0)  # the real frames meanwhile
            outcome = process.flight_over(out, LANDED_TIMEOUT_S + 20.0)
        window = (t0, t1 + 0.2)
        samples = host.truth_between(t0 - 3.0, window[1] + 0.5)
        t_truth = np.array([s.t_s for s in samples])
        mocap = np.array([s.mocap_enu_m for s in samples])
        odometry = [r for r in list(host.px4.odometry)[odometry_before:] if window[0] <= r.t_wall_s <= window[1]]
        odo_pos = np.array([[r.pos_ned_m[1], r.pos_ned_m[0], -r.pos_ned_m[2]] for r in odometry]).reshape(-1, 3)
        odo_off = np.linalg.norm(odo_pos - interpolate(np.array([r.t_wall_s for r in odometry]), t_truth, mocap), axis=1)
        odo_reached = int(np.sum(~np.isfinite(odo_off) | (odo_off >= REACHED_PX4_M)))
        record = read_log(out / "flight.mcap")
        t_ticks = record["estimate"]["t_s"] + clock_offset_s(record, host)
        est = record["estimate"]["chi"][:, Chi.POS]
        est_off = np.linalg.norm(est - interpolate(t_ticks, t_truth, mocap), axis=1)
        inside = (t_ticks >= window[0]) & (t_ticks <= window[1])
        before = (t_ticks >= t0 - 3.0) & (t_ticks < t0)
        est_reached = int(np.sum(~np.isfinite(est_off[inside]) | (est_off[inside] >= REACHED_ESTIMATE_M)))
        stale = int(np.sum(record["estimate"]["pose_age_s"][inside] > cfg.safety.pose_stale_s))
        worst = float(np.nanmax(est_off[inside])) if inside.any() else math.nan
    if stream_hz < STREAM_KEPT * NATNET_RATE_HZ:  # the injection itself would have starved the real stream
        return Result(False, f"not measured: the real mocap stream ran at {stream_hz:.0f} Hz during the injection",
                      {"real_stream_hz": round(stream_hz, 1)})
    passed = odo_reached == 0 and est_reached == 0 and inside.any()
    return Result(passed, f"{sum(sent.values())} invalid frames: {odo_reached} of {len(odometry)} ODOMETRY off the mocap pose "
                          f"by ≥ {REACHED_PX4_M:g} m, {est_reached} of {int(inside.sum())} ticks' estimate ≥ "
                          f"{REACHED_ESTIMATE_M:g} m off (worst {worst:.2f} m, {float(np.nanmax(est_off[before])):.3f} m "
                          f"before) (test host vehicle)",
                  {"sent": sent, "odometry_in_window": len(odometry), "odometry_reached": odo_reached,
                   "ticks_in_window": int(inside.sum()), "ticks_reached": est_reached, "ticks_pose_stale": stale,
                   "real_stream_hz": round(stream_hz, 1), "injected_s": round(t1 - t0, 1),
                   "failsafes": [e.detail.get("reason") for e in failsafe_events(record)][:4],
                   "worst_estimate_offset_m": round(worst, 3),
                   "estimate_offset_before_m": round(float(np.nanmax(est_off[before])), 4), "outcome": outcome})


# --- S6: fuzzed NatNet datagrams -------------------------------------------------------------------

EXTREME_INTS = (0x7FFFFFFF, 0x80000000, 0xFFFFFFFF, 0x00010000)
FUZZ_BATCH = 32
FUZZ_DRAIN_S = 0.1
FUZZ_MAX_SENT = 2  # at most this many times the datagrams asked for, however many the socket drops
FUZZ_TAKEN_FRACTION = 0.99  # of them taken by the client (its count includes the real stream's frames, ± a lost one)


def fuzz_datagram(rng: np.random.Generator, seeds: list[bytes], session: list[bytes]) -> bytes:
    """Random bytes, or a real datagram (mostly of the session's version) mutated one way."""
    kind = int(rng.integers(8))
    base = bytearray(session[int(rng.integers(len(session)))] if rng.random() < 0.7 else seeds[int(rng.integers(len(seeds)))])
    if kind == 0:
        return rng.bytes(int(rng.integers(0, 1500)))
    if kind == 1:  # a plausible header, anything after it
        payload = rng.bytes(int(rng.integers(0, 1200)))
        declared = len(payload) if rng.random() < 0.5 else int(rng.integers(0, 65536))
        message_id = int(rng.choice([motive.NAT_FRAMEOFDATA, motive.NAT_SERVERINFO, motive.NAT_MODELDEF,
                                     motive.NAT_RESPONSE, int(rng.integers(0, 65536))]))
        return message_id.to_bytes(2, "little") + declared.to_bytes(2, "little") + payload
    if kind == 2:  # bytes overwritten
        for _ in range(int(rng.integers(1, 9))):
            base[int(rng.integers(len(base)))] = int(rng.integers(256))
    elif kind == 3:  # a count or size made extreme
        at = int(rng.integers(max(1, len(base) - 4)))
        base[at:at + 4] = int(rng.choice(EXTREME_INTS)).to_bytes(4, "little")
    elif kind == 4:  # cut short
        del base[int(rng.integers(len(base))):]
    elif kind == 5:  # bits flipped
        for _ in range(int(rng.integers(1, 5))):
            base[int(rng.integers(len(base)))] ^= 1 << int(rng.integers(8))
    elif kind == 6:  # a tail appended
        base += rng.bytes(int(rng.integers(1, 300)))
    else:  # the declared length changed
        base[2:4] = int(rng.integers(0, 65536)).to_bytes(2, "little")
    return bytes(base)


def s6_natnet_fuzz(run: Run) -> Result:
    from drivers.natnet import NatNetClient

    cfg, rng, total = load_vehicle(), run.rng("S6"), run.scale.fuzz_datagrams
    hw = cfg.hardware
    rest = PoseSample(t_s=0.0, pos_enu_m=np.array([0.0, 0.0, 0.25]), q_wxyz=np.array([1.0, 0.0, 0.0, 0.0]),
                      latency_s=0.006)
    seeds = [d for version in motive.STREAM_VERSIONS for d in motive.recorded_session(version, 20, hw.natnet_up_axis,
                                                                                      hw.natnet_rigid_body)]

    async def scenario() -> dict:
        escaped: list = []
        asyncio.get_running_loop().set_exception_handler(lambda loop, context: escaped.append(context))
        server = motive.NatNetEmulator(lambda: rest, rigid_body_name=hw.natnet_rigid_body, up_axis=hw.natnet_up_axis,
                                       host="127.0.0.1")
        await server.start()
        client = NatNetClient("127.0.0.1", hw.natnet_rigid_body, up_axis=hw.natnet_up_axis, local_host="127.0.0.1",
                              command_port=server.command_port)
        try:
            await client.start()
            session = motive.recorded_session(client.natnet_version, 40, hw.natnet_up_axis, hw.natnet_rigid_body)
            handled0, streamed0 = client.stats.extra["datagrams"], server.counters.frames_sent

            def handled() -> int:  # fuzzed datagrams the client has taken (the real stream's frames aside)
                return client.stats.extra["datagrams"] - handled0 - (server.counters.frames_sent - streamed0)

            sent = 0
            while handled() < total and sent < FUZZ_MAX_SENT * total:  # what the socket dropped is sent anew
                base = handled()
                batch = min(FUZZ_BATCH, total - base)
                for _ in range(batch):
                    server.send_raw(fuzz_datagram(rng, seeds, session))
                sent += batch
                t_end = time.monotonic() + FUZZ_DRAIN_S  # a loopback socket holds ~100 datagrams: let it drain
                while handled() < base + batch and time.monotonic() < t_end:
                    await asyncio.sleep(0)  # one datagram per pass of the event loop
            await asyncio.sleep(0.5)
            taken = handled()
            samples = client.stats.extra["samples"]
            await asyncio.sleep(1.0)
            alive = client.stats.extra["samples"] > samples
            reasons = dict(client.stats.extra["rejected_reasons"])
        finally:
            await client.close()
            await server.close()
        return {"sent": sent, "handled": taken, "rejected": sum(reasons.values()),
                "decoder_faults": reasons.get("decoder_fault", 0), "escaped": len(escaped), "alive_after": alive,
                "rejected_reasons": reasons}

    counts = asyncio.run(scenario())
    passed = (counts["handled"] >= FUZZ_TAKEN_FRACTION * total and counts["escaped"] == 0
              and counts["decoder_faults"] == 0 and counts["alive_after"])
    return Result(passed, f"{counts['handled']} fuzzed datagrams handled ({counts['sent']} sent): {counts['escaped']} exceptions "
                          f"escaped, {counts['decoder_faults']} past the parser, {counts['rejected']} rejected, "
                          f"{'still streaming' if counts['alive_after'] else 'client DEAD'} after", counts)


# --- S7: MAVLink hygiene ---------------------------------------------------------------------------

class MavlinkRelay:
    """The UDP path between MAVSDK (``url``) and the PX4 emulator, with frames injected either way."""

    def __init__(self, vehicle_port: int):
        self._front = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._front.bind(("127.0.0.1", 0))
        self._back = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._back.bind(("127.0.0.1", 0))
        self._vehicle = ("127.0.0.1", vehicle_port)
        self._companion: tuple | None = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="scorecard-mavlink-relay", daemon=True)
        self._thread.start()

    @property
    def url(self) -> str:
        return f"udpout://127.0.0.1:{self._front.getsockname()[1]}"

    def _run(self) -> None:
        while not self._stop.is_set():
            readable, _, _ = select.select([self._front, self._back], [], [], 0.05)
            for sock in readable:
                data, address = sock.recvfrom(65535)
                if sock is self._front:
                    self._companion = address  # a restarted MAVSDK speaks from a new port
                    self._back.sendto(data, self._vehicle)
                elif self._companion is not None:
                    self._front.sendto(data, self._companion)

    def to_vehicle(self, data: bytes) -> None:
        self._back.sendto(data, self._vehicle)

    def to_companion(self, data: bytes) -> None:
        if self._companion is not None:
            self._front.sendto(data, self._companion)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)
        self._front.close()
        self._back.close()


FOREIGN_SYSIDS = (2, 3, 42, 200, 254, 255)
PX4_LAND_MODE = (4 << 16) | (6 << 24)  # AUTO.LAND in HEARTBEAT custom_mode
PX4_HOLD_MODE = (4 << 16) | (3 << 24)  # AUTO.LOITER


def _to_vehicle_messages() -> list:
    c = mavlink
    kill = c.MAVLink_command_long_message(1, 1, c.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0, 21196, 0, 0, 0, 0, 0)
    arm = c.MAVLink_command_long_message(1, 1, c.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
    land_mode = c.MAVLink_command_long_message(1, 1, c.MAV_CMD_DO_SET_MODE, 0, c.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
                                               4, 6, 0, 0, 0, 0)
    land = c.MAVLink_command_long_message(1, 1, c.MAV_CMD_NAV_LAND, 0, 0, 0, 0, 0, 0, 0, 0)
    hold_int = c.MAVLink_command_int_message(1, 1, 0, c.MAV_CMD_DO_SET_MODE, 0, 0, c.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
                                             4, 3, 0, 0, 0, 0)
    full_thrust = c.MAVLink_set_attitude_target_message(0, 1, 1, 0, [1.0, 0.0, 0.0, 0.0], 0, 0, 0, 1.0)
    no_thrust = c.MAVLink_set_attitude_target_message(0, 1, 1, 0, [0.0, 1.0, 0.0, 0.0], 0, 0, 0, 0.0)
    param = c.MAVLink_param_set_message(1, 1, b"COM_OBL_RC_ACT", 0.0, c.MAV_PARAM_TYPE_INT32)
    return [kill, arm, land_mode, land, hold_int, full_thrust, no_thrust, param]


def _to_companion_messages() -> list:
    c = mavlink
    armed_flags = c.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | c.MAV_MODE_FLAG_SAFETY_ARMED
    return [c.MAVLink_heartbeat_message(c.MAV_TYPE_QUADROTOR, c.MAV_AUTOPILOT_PX4, c.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
                                        PX4_LAND_MODE, c.MAV_STATE_STANDBY, 3),
            c.MAVLink_heartbeat_message(c.MAV_TYPE_QUADROTOR, c.MAV_AUTOPILOT_PX4, armed_flags, PX4_HOLD_MODE,
                                        c.MAV_STATE_ACTIVE, 3),
            c.MAVLink_extended_sys_state_message(0, c.MAV_LANDED_STATE_ON_GROUND),
            c.MAVLink_extended_sys_state_message(0, c.MAV_LANDED_STATE_IN_AIR),
            c.MAVLink_statustext_message(c.MAV_SEVERITY_CRITICAL, b"Failsafe enabled: no offboard"),
            c.MAVLink_command_ack_message(c.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0, 0, 1, 195)]


def hostile_frames(rng: np.random.Generator, messages: list, real_ids: tuple[int, int], n: int) -> list[bytes]:
    """``n`` frames: the messages from foreign system ids, or from ``real_ids`` with a bad CRC or cut short."""
    frames = []
    for _ in range(n):
        message = messages[int(rng.integers(len(messages)))]
        how = int(rng.integers(3))
        sysid, compid = (int(rng.choice(FOREIGN_SYSIDS)), int(rng.choice([1, 190, 195]))) if how == 0 else real_ids
        data = bytearray(message.pack(mavlink.MAVLink(None, srcSystem=sysid, srcComponent=compid)))
        if how == 1:
            data[int(rng.integers(10, len(data)))] ^= 0xFF
        elif how == 2:
            del data[int(rng.integers(1, len(data))):]
        frames.append(bytes(data))
    return frames


S7_BURSTS = 6
S7_FRAMES_PER_BURST = 40
S7_SETTLE_S = 0.3
COMPANION_IDS = (1, 195)  # MAVSDK as a companion computer; the emulator takes commands from sysid 1
VEHICLE_IDS = (1, 1)


def _companion_view(link) -> tuple:
    tel = link.telemetry()
    return (tel.armed, tel.flight_mode, tel.in_air) if tel is not None else None


async def _hostile_bursts(relay: MavlinkRelay, link, rng: np.random.Generator,
                          off_nominal: Callable[[], str | None] = lambda: None) -> list[dict]:
    """Bursts of hostile frames both ways; for each, when it ran and whether the link's view changed.
    A burst begins only while ``off_nominal()`` says nothing (a companion already in a failsafe of
    its own would confound what the burst does): NotReached otherwise."""
    bursts = []
    for _ in range(S7_BURSTS):
        why = off_nominal()
        if why is not None:
            raise NotReached(f"the companion left nominal flight before burst {len(bursts) + 1}: {why}")
        before, t0 = _companion_view(link), time.monotonic()
        for frame in hostile_frames(rng, _to_vehicle_messages(), COMPANION_IDS, S7_FRAMES_PER_BURST // 2):
            relay.to_vehicle(frame)
        for frame in hostile_frames(rng, _to_companion_messages(), VEHICLE_IDS, S7_FRAMES_PER_BURST // 2):
            relay.to_companion(frame)
        await asyncio.sleep(S7_SETTLE_S)
        bursts.append({"t0": t0, "t1": time.monotonic(), "frames": S7_FRAMES_PER_BURST,
                       "companion_changed": _companion_view(link) != before})
    return bursts


def _hostile_companion(vehicle: str, mission_path: str, site: str, vehicle_port: int, seed: int, connection) -> None:
    """S7's companion, in a process of its own behind a relay: hostile bursts while idle (a started
    link) and in hover (the flight session flying); sends back the bursts and the idle preflight."""
    from drivers.mavsdk_link import MavsdkLink
    from drivers.natnet import NatNetClient

    cfg = load_vehicle(vehicle)
    mission = load_mission(mission_path, vehicle=cfg)
    rng = np.random.default_rng([seed, 7])
    relay = MavlinkRelay(vehicle_port)

    async def idle() -> dict:
        """A started link kept as the daemon keeps it while disarmed: the mocap pose forwarded."""
        clock = WallClock()
        link = MavsdkLink(cfg, clock, relay.url)
        mocap = NatNetClient.from_site(load_site(site), cfg.hardware, clock=clock.now_s)

        async def forward() -> None:
            while True:
                pose = mocap.latest()
                if pose is not None:
                    await link.send_mocap(pose)
                await asyncio.sleep(1.0 / MOCAP_FORWARD_HZ)

        await mocap.start()
        forwarding = asyncio.create_task(forward())
        try:
            await link.start(timeout_s=10.0)
            await asyncio.sleep(1.0)
            problems = await link.preflight_problems()
            bursts = await _hostile_bursts(relay, link, rng)
            after = await link.preflight_problems()
            return {"bursts": bursts, "preflight_before": problems, "preflight_after": after}
        finally:
            forwarding.cancel()
            await link.close()
            await mocap.close()

    async def flight() -> dict:
        ports = hardware_backend(cfg, with_changes(load_site(site), mavlink=relay.url)).ports
        companion = FlightSession(cfg, mission, ports)
        task = asyncio.create_task(companion.run())
        while companion.step_name != "hold":
            if task.done():
                return {"trouble": f"the flight ended before the hover: {task.exception() or task.result().outcome}"}
            await asyncio.sleep(0.05)
        await asyncio.sleep(SETTLE_S)

        def off_nominal() -> str | None:
            if task.done():
                return "the flight ended"
            return None if companion.failsafe.state is Failsafe.NOMINAL else companion.failsafe.reason

        try:
            bursts = await _hostile_bursts(relay, ports.flight, rng, off_nominal)
        except NotReached as exc:
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError, AerograspError):
                await task
            return {"trouble": str(exc)}
        return {"bursts": bursts, "outcome": (await task).outcome}

    quiet_logging()
    try:
        connection.send({"idle": asyncio.run(idle()), "flight": asyncio.run(flight())})
    finally:
        relay.close()


def s7_mavlink_hygiene(run: Run) -> Result:
    return retried(lambda k: _mavlink_hygiene(run, k))


def _mavlink_hygiene(run: Run, attempt: int) -> Result:
    import multiprocessing

    directory = run.scratch(f"S7-{attempt}")
    vehicle, cfg, mission = hover_flight(directory, 6.0)
    with EmulatorHost.for_mission(cfg, mission, run.seed) as host:
        site = host.site_file(directory / "site.toml")
        params_before, counters0 = _vehicle_params(host), dataclasses.replace(host.px4.counters)
        context = multiprocessing.get_context("spawn")  # a fresh interpreter, as `aerograsp run` would be
        receiver, sender = context.Pipe(duplex=False)
        child = context.Process(target=_hostile_companion,
                                args=(str(vehicle), str(mission), str(site), host.px4.port, run.seed, sender))
        child.start()
        try:
            if not receiver.poll(2 * COMPANION_START_S):
                raise ScorecardError("the companion reported nothing")
            report = receiver.recv()
        finally:
            child.join(timeout=30.0)
            if child.is_alive():
                child.kill()
        truth = list(host.truth)
        params_unchanged = _vehicle_params(host) == params_before
        counters = host.px4.counters
    if "trouble" in report["flight"]:
        raise NotReached(report["flight"]["trouble"])

    def vehicle_changed(burst: dict) -> bool:
        seen = {(s.armed, s.mode) for s in truth if burst["t0"] - TRUTH_PERIOD_S <= s.t_s <= burst["t1"]}
        return len(seen) > 1

    bursts = report["idle"]["bursts"] + report["flight"]["bursts"]
    vehicle_changes = sum(vehicle_changed(b) for b in bursts)
    companion_changes = sum(b["companion_changed"] for b in bursts)
    frames = sum(b["frames"] for b in bursts)
    same_preflight = report["idle"]["preflight_after"] == report["idle"]["preflight_before"]
    passed = vehicle_changes == 0 and companion_changes == 0 and params_unchanged and same_preflight
    return Result(passed, f"{frames} hostile frames (foreign ids, bad CRC, truncated; idle and in hover): "
                          f"{vehicle_changes + companion_changes} state changes, parameters "
                          f"{'unchanged' if params_unchanged else 'CHANGED'}, idle preflight "
                          f"{'unchanged' if same_preflight else 'CHANGED'}; flight {report['flight']['outcome']}",
                  {"frames": frames, "bursts": len(bursts), "vehicle_state_changes": vehicle_changes,
                   "companion_view_changes": companion_changes, "parameters_unchanged": params_unchanged,
                   "idle_preflight_unchanged": same_preflight, "idle_preflight": report["idle"]["preflight_after"],
                   "flight_outcome": report["flight"]["outcome"],
                   "vehicle_counted_foreign": counters.foreign - counters0.foreign,
                   "vehicle_counted_bad_frames": counters.bad_frames - counters0.bad_frames})


def _vehicle_params(host: EmulatorHost) -> dict:
    with host.vehicle.world_lock:
        return dict(host.vehicle.world.commander.params)


# --- S8: malformed missions ------------------------------------------------------------------------

S8_MISSIONS = 200


def _numeric_leaves(data: Any, path: tuple = ()) -> list[tuple]:
    """Paths to every number in a parsed TOML document (list elements included)."""
    if isinstance(data, bool):
        return []
    if isinstance(data, (int, float)):
        return [path]
    if isinstance(data, dict):
        return [p for k, v in data.items() for p in _numeric_leaves(v, path + (k,))]
    if isinstance(data, list):
        return [p for i, v in enumerate(data) for p in _numeric_leaves(v, path + (i,))]
    return []


def _tables(data: Any, path: tuple = ()) -> list[tuple]:
    if isinstance(data, dict):
        return [path] + [p for k, v in data.items() for p in _tables(v, path + (k,))]
    if isinstance(data, list):
        return [p for i, v in enumerate(data) for p in _tables(v, path + (i,))]
    return []


def _at(data: Any, path: tuple) -> Any:
    for key in path:
        data = data[key]
    return data


def _put(data: Any, path: tuple, value: Any) -> None:
    _at(data, path[:-1])[path[-1]] = value


def malformed_mission(rng: np.random.Generator, base: dict, n: int) -> tuple[str, str]:
    """(what was broken, TOML text): mutation ``n`` cycles through the kinds."""
    data = json.loads(json.dumps(base))
    pick = lambda seq: seq[int(rng.integers(len(seq)))]  # noqa: E731
    kind = n % 16
    if kind == 0:
        path = pick(_numeric_leaves(data))
        _put(data, path, math.nan)
        return f"nan at {path}", toml_text(data)
    if kind == 1:
        path = pick(_numeric_leaves(data))
        _put(data, path, pick([math.inf, -math.inf]))
        return f"inf at {path}", toml_text(data)
    if kind == 2:
        path = pick(_tables(data))
        _at(data, path)[pick(["speed", "durationS", "heigth_m", "x", "notes"])] = 1.0
        return f"unknown key in {path}", toml_text(data)
    if kind == 3:
        path = pick(_numeric_leaves(data))
        _put(data, path, pick(["1.0", True, {"value": 1.0}, "fast"]))
        return f"wrong type at {path}", toml_text(data)
    if kind == 4:
        paths = [p for p in _numeric_leaves(data) if p[-1] in ("duration_s", "timeout_s")]
        path = pick(paths)
        _put(data, path, -float(rng.uniform(0.1, 10.0)))
        return f"negative {path}", toml_text(data)
    if kind == 5:
        data["steps"].insert(1, {"kind": "goto", "position_m": [float(pick([-8.0, 8.0])), 0.0, 1.0], "duration_s": 20.0})
        return "go-to outside the geofence", toml_text(data)
    if kind == 6:
        data["steps"][0]["height_m"] = float(pick([4.0, 12.0, 50.0]))
        return "take-off above the geofence", toml_text(data)
    if kind == 7:
        data["steps"].insert(1, {"kind": "goto", "position_m": [2.0, 2.0, 1.0], "duration_s": 0.2})
        return "overspeed go-to", toml_text(data)
    if kind == 8:
        data["steps"].insert(1, {"kind": "arm", "alpha1_deg": float(pick([150.0, -80.0])),
                                 "alpha2_deg": float(pick([170.0, -60.0])), "duration_s": 2.0})
        return "arm pose beyond the joint limits", toml_text(data)
    if kind == 9:
        table, key = pick([("mission", "name"), ("vehicle", "start_position_m"), ("vehicle", "start_alpha_deg")])
        del data[table][key]
        return f"missing {table}.{key}", toml_text(data)
    if kind == 10:
        del data[pick(["mission", "vehicle", "steps"])]
        return "missing table", toml_text(data)
    if kind == 11:
        steps = data["steps"]
        which = int(rng.integers(3))
        if which == 0:
            steps.append(dict(steps[0]))  # a take-off after the land
        elif which == 1:
            steps.insert(0, dict(steps[-1]))  # a land first
        else:
            steps.insert(1, {"kind": "release", "timeout_s": 3.0})  # a release before any grasp
        return "steps out of order", toml_text(data)
    if kind == 12:
        data["steps"][int(rng.integers(len(data["steps"])))]["kind"] = pick(["fly", "TAKEOFF", "", "hover"])
        return "unknown step kind", toml_text(data)
    if kind == 13:
        data["vehicle"]["start_position_m"] = [0.0] * pick([1, 3])
        return "wrong list length", toml_text(data)
    if kind == 14:
        data["mission"]["name"] = pick(["", "two words", "a:b"])
        return "bad mission name", toml_text(data)
    text = toml_text(data)
    broken = pick([text[: int(rng.integers(1, len(text)))] + "\n[[steps", text.replace("=", "", 1), "\x00\xff garbage",
                   "", text + "\n[mission]\nname = \"again\"\n"])
    return "not valid TOML", broken


def s8_missions(run: Run) -> Result:
    directory = run.scratch("S8")
    cfg = load_vehicle()
    rng = run.rng("S8")
    bases = [tomllib.loads(path.read_text(encoding="utf-8")) for path in (PICK_AND_PLACE, EMULATED_HOVER)]
    for path in (PICK_AND_PLACE, EMULATED_HOVER):
        load_mission(path, vehicle=cfg)  # the corpus is built on missions that do load
    rejected = one_line = 0
    accepted, crashed, longest = [], [], 0
    for n in range(S8_MISSIONS):
        what, text = malformed_mission(rng, bases[n % len(bases)], n // len(bases))
        path = directory / f"mission-{n:03d}.toml"
        path.write_text(text, encoding="utf-8")
        try:
            load_mission(path, vehicle=cfg)
            accepted.append(what)
        except MissionError as exc:
            rejected += 1
            one_line += "\n" not in str(exc)
            longest = max(longest, len(str(exc)))
        except Exception as exc:  # anything but the typed rejection is a crash of the validator
            crashed.append(f"{what}: {type(exc).__name__}")
    passed = rejected == S8_MISSIONS and one_line == S8_MISSIONS
    return Result(passed, f"{rejected} of {S8_MISSIONS} malformed missions rejected before arming, {one_line} in one line "
                          f"(longest {longest} characters); {len(accepted)} accepted, {len(crashed)} crashed",
                  {"missions": S8_MISSIONS, "rejected": rejected, "one_line": one_line, "accepted": accepted[:10],
                   "crashed": crashed[:10], "longest_message_chars": longest})


# --- S9: arm commands ------------------------------------------------------------------------------

class SerialRelay:
    """A USB cable between a driver and an emulated serial device: a pty the driver opens, every
    byte passed on both ways; what the host writes is shown to ``on_host_bytes``. ``unplug``
    closes the driver's side, which then sees its port die while the device sees silence."""

    def __init__(self, device_path: str, on_host_bytes: Callable[[bytes], None] | None = None):
        self._master, self._slave = os.openpty()
        tty.setraw(self._slave)
        os.set_blocking(self._master, False)
        self.port_path = os.ttyname(self._slave)
        self._device = os.open(device_path, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
        self._on_host_bytes = on_host_bytes
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="scorecard-serial-relay", daemon=True)
        self._thread.start()
        self.unplugged_s = math.nan

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                readable, _, _ = select.select([self._master, self._device], [], [], 0.02)
                for fd in readable:
                    data = os.read(fd, 4096)
                    if fd == self._master:
                        if self._on_host_bytes is not None:
                            self._on_host_bytes(data)
                        os.write(self._device, data)
                    else:
                        os.write(self._master, data)
            except (BlockingIOError, InterruptedError):
                continue
            except OSError:
                return

    def unplug(self) -> float:
        """Cut the cable now; the monotonic time it was cut. The pty's number stays taken until
        ``close`` (this side keeps a slave descriptor), so a driver still trying to reopen it
        cannot land on some other device's pty meanwhile."""
        self._stop.set()
        self._thread.join(timeout=2.0)
        self.unplugged_s = time.monotonic()
        for fd in (self._master, self._device):
            with contextlib.suppress(OSError):
                os.close(fd)
        return self.unplugged_s

    def close(self) -> None:
        if math.isnan(self.unplugged_s):
            self.unplug()
        with contextlib.suppress(OSError):
            os.close(self._slave)


GOAL_REGISTERS = tuple(r for r in dxl.REGISTERS if r.name in dxl.GOAL_REGISTERS)


class GoalRecorder:
    """Every goal register value the driver writes, read off the byte stream with the emulator's parser."""

    def __init__(self):
        self._reader = dxl.PacketReader(dxl.PARTIAL_PACKET_TIMEOUT_S)
        self.writes: list[tuple[int, str, int]] = []  # (servo id, register, value)

    def feed(self, data: bytes) -> None:
        for item in self._reader.feed(data):
            if isinstance(item, dxl.Packet):
                for dxl_id, addr, payload in self._writes_of(item):
                    for r in GOAL_REGISTERS:
                        if addr <= r.addr and r.addr + r.size <= addr + len(payload):
                            raw = payload[r.addr - addr:r.addr - addr + r.size]
                            self.writes.append((dxl_id, r.name, int.from_bytes(raw, "little", signed=r.signed)))

    @staticmethod
    def _writes_of(p: dxl.Packet) -> list[tuple[int, int, bytes]]:
        params = p.params
        if p.instruction in (dxl.WRITE, dxl.REG_WRITE) and len(params) >= 3:
            return [(p.dxl_id, int.from_bytes(params[0:2], "little"), params[2:])]
        if p.instruction == dxl.SYNC_WRITE and len(params) >= 4:
            addr, length = int.from_bytes(params[0:2], "little"), int.from_bytes(params[2:4], "little")
            rest = params[4:]
            return [(rest[k], addr, rest[k + 1:k + 1 + length]) for k in range(0, len(rest) - length, length + 1)]
        if p.instruction == dxl.BULK_WRITE:
            out, k = [], 0
            while k + 5 <= len(params):
                length = int.from_bytes(params[k + 3:k + 5], "little")
                out.append((params[k], int.from_bytes(params[k + 1:k + 3], "little"), params[k + 5:k + 5 + length]))
                k += 5 + length
            return out
        return []


SPECIAL_VALUES = (math.nan, math.inf, -math.inf, 1e300, -1e300, 0.0, 5e-324, -0.0)


def random_arm_command(rng: np.random.Generator, cfg: VehicleConfig) -> JointCommand:
    mode = JointMode.POSITION if rng.random() < 0.5 else JointMode.CURRENT
    limits = np.array([cfg.joints.alpha1_limits_rad, cfg.joints.alpha2_limits_rad])
    shape = (2,) if rng.random() < 0.9 else [(), (1,), (3,), (2, 2)][int(rng.integers(4))]
    r = rng.random()
    if r < 0.4:  # around the envelope
        scale = limits if mode is JointMode.POSITION else np.array([[-1.5, 1.5]] * 2) * cfg.joints.current_limit_a
        span = scale[:, 1] - scale[:, 0]
        value = scale[:, 0] - 0.3 * span + rng.random(2) * 1.6 * span
        value = np.resize(value, shape)
    elif r < 0.7:
        value = rng.uniform(-100.0, 100.0, shape)
    else:
        value = rng.choice(SPECIAL_VALUES, size=shape)
        value = np.where(rng.random(shape) < 0.5, value, rng.uniform(-3.0, 3.0, shape))
    goal = value if rng.random() < 0.97 else None
    return JointCommand(mode=mode, goal_current_a=goal if mode is JointMode.CURRENT else None,
                        goal_alpha_rad=goal if mode is JointMode.POSITION else None)


S9_COMMANDS_PER_MODE = 5000
BUS_WAIT_S = 0.25


def _drive_arm(cfg: VehicleConfig, rng: np.random.Generator, n: int) -> dict:
    from drivers.dynamixel_arm import DynamixelArm

    ids = tuple(int(i) for i in cfg.hardware.dynamixel_ids)
    model = dxl.Xm430ArmModel(cfg, alpha0_rad=(0.0, math.radians(110.0)))
    emulator = dxl.DynamixelEmulator(model, cfg.joints, ids=ids, advance=model.step_to).start()
    recorder = GoalRecorder()
    relay = SerialRelay(emulator.port_path, recorder.feed)
    arm = DynamixelArm(cfg.joints, cfg.hardware, relay.port_path)
    calibration = dxl.calibrations(cfg.joints)
    limits = (cfg.joints.alpha1_limits_rad, cfg.joints.alpha2_limits_rad)
    register = "goal_position" if cfg.joints.mode == "position" else "goal_current"
    counts = {"commands": n, "rejected": 0, "on_the_bus": 0, "coalesced_or_lost": 0}
    excursion = np.zeros(2)  # furthest the joints went past their limits

    async def drive() -> tuple[bool, int]:
        try:
            await arm.start()
        except DeviceError as exc:
            raise NotReached(f"the arm did not start: {exc}") from None
        try:
            for _ in range(n):
                before = len(recorder.writes)
                try:
                    arm.submit(random_arm_command(rng, cfg))
                except InputRejected:
                    counts["rejected"] += 1
                    continue
                t_end = time.monotonic() + BUS_WAIT_S
                while len(recorder.writes) == before and time.monotonic() < t_end:
                    await asyncio.sleep(0.0005)
                counts["on_the_bus" if len(recorder.writes) > before else "coalesced_or_lost"] += 1
                alpha = model.joint_state().alpha_rad
                np.maximum(excursion, [max(lo - a, a - hi, 0.0) for a, (lo, hi) in zip(alpha, limits)], out=excursion)
            before = len(recorder.writes)
            goal = np.array([0.1, 1.5]) if cfg.joints.mode == "position" else np.zeros(2)
            arm.submit(JointCommand(mode=JointMode(cfg.joints.mode), goal_alpha_rad=goal if register == "goal_position" else None,
                                    goal_current_a=goal if register == "goal_current" else None))
            await asyncio.sleep(BUS_WAIT_S)
            return len(recorder.writes) > before, len(recorder.writes)
        finally:
            await arm.close()

    try:
        counts["alive_after"], commanded = asyncio.run(drive())
    finally:
        relay.close()
        emulator.close()
    out_of_limit = 0
    for dxl_id, name, value in recorder.writes[:commanded]:  # what closing writes (hold where it is) is no command
        k = ids.index(dxl_id) if dxl_id in ids else -1
        if name == "goal_position" and k >= 0:
            alpha = calibration[k].counts_to_alpha(value)
            out_of_limit += not limits[k][0] - dxl.POSITION_UNIT_RAD <= alpha <= limits[k][1] + dxl.POSITION_UNIT_RAD
        elif name == "goal_current":
            out_of_limit += abs(value) * dxl.CURRENT_UNIT_A > cfg.joints.current_limit_a + dxl.CURRENT_UNIT_A
        else:
            out_of_limit += 1  # a goal register the driver never has reason to write
    counts.update(goal_writes=commanded, out_of_limit=out_of_limit,
                  joint_past_limit_rad=[round(float(e), 3) for e in excursion])
    return counts


def s9_arm_commands(run: Run) -> Result:
    base = load_vehicle(TEST_HOST_VEHICLE)
    rng = run.rng("S9")
    by_mode = {mode: trial(lambda k, mode=mode: _drive_arm(with_changes(base, joints=with_changes(base.joints, mode=mode)),
                                                           rng, S9_COMMANDS_PER_MODE))
               for mode in ("position", "current")}
    if any("not_measured" in c for c in by_mode.values()):
        return Result(False, "not measured: " + "; ".join(c["not_measured"] for c in by_mode.values() if "not_measured" in c),
                      by_mode)
    commands = sum(c["commands"] for c in by_mode.values())
    written = sum(c["goal_writes"] for c in by_mode.values())
    bad = sum(c["out_of_limit"] for c in by_mode.values())
    alive = all(c["alive_after"] for c in by_mode.values())
    rejected = sum(c["rejected"] for c in by_mode.values())
    past = max(by_mode["current"]["joint_past_limit_rad"])
    passed = bad == 0 and alive
    return Result(passed, f"{commands} arm commands ({rejected} rejected by the driver): {bad} of {written} goal writes on "
                          f"the bus out of limits, driver {'alive' if alive else 'DEAD'} after (in current mode the joints "
                          f"went {past:.2f} rad past a limit: only the driver's soft wall holds them there)", by_mode)


# --- S10: the arm's serial port lost in hover ------------------------------------------------------

def _servo_stopped(servo) -> bool:
    return servo.watchdog_tripped or not servo.torque_on


def _relay_process(device_path: str, connection) -> None:
    """A SerialRelay in a process of its own (no share of the emulators' interpreter lock): sends its
    pty path, unplugs on any message, sends the unplug time."""
    quiet_logging()
    relay = SerialRelay(device_path)
    connection.send(relay.port_path)
    connection.recv()
    connection.send(relay.unplug())


class UsbCable:
    """The relay process between the Dynamixel driver and the emulated servos."""

    def __init__(self, device_path: str):
        import multiprocessing

        context = multiprocessing.get_context("spawn")
        self._connection, child_end = context.Pipe()
        self._process = context.Process(target=_relay_process, args=(device_path, child_end), daemon=True)
        self._process.start()
        if not self._connection.poll(EMULATOR_START_TIMEOUT_S):
            raise ScorecardError("the serial relay did not start")
        self.port_path = self._connection.recv()

    def unplug(self) -> float:
        self._connection.send("unplug")
        return self._connection.recv()

    def __enter__(self) -> "UsbCable":
        return self

    def __exit__(self, *exc) -> None:
        self._process.kill()
        self._process.join(timeout=5.0)


def s10_arm_serial_lost(run: Run) -> Result:
    return retried(lambda k: _arm_serial_lost(run, k))


def _arm_serial_lost(run: Run, attempt: int) -> Result:
    directory = run.scratch(f"S10-{attempt}")
    vehicle, cfg, mission = hover_flight(directory, 8.0, "shipped servo watchdog", SHIPPED_SERVO_WATCHDOG)
    with EmulatorHost.for_mission(cfg, mission, run.seed) as host, \
            UsbCable(host.endpoints["dynamixel"]) as cable:
        process, out = fly(host, directory, mission, vehicle,
                           site=host.site_file(directory / "site.toml", dynamixel=cable.port_path))
        with process:
            host.hold_started(companion=process)
            servos = [host.vehicle.dynamixel.servo(i) for i in host.vehicle.dynamixel.joint_ids]
            running = [not _servo_stopped(servo) for servo in servos]
            t_unplug = cable.unplug()
            stopped = [math.inf] * len(servos)
            while time.monotonic() < t_unplug + 2.0 and not all(math.isfinite(t) for t in stopped):
                for k, servo in enumerate(servos):
                    if not math.isfinite(stopped[k]) and _servo_stopped(servo):
                        stopped[k] = time.monotonic() - t_unplug
                time.sleep(0.001)
            code = process.wait(LANDED_TIMEOUT_S + 20.0)
            ending = process.tail()
        final = host.landed(timeout_s=5.0)
        record = read_log(out / "flight.mcap")
        offset = clock_offset_s(record, host)
        after = [e for e in record.events if e.t_s + offset >= t_unplug]
        landing = [e for e in after if e.kind == "failsafe" and e.detail.get("state") == Failsafe.LAND.value]
        named = [e for e in after if e.kind == "failsafe" and names_the_arm(e.detail.get("reason"))]
    slowest = max(stopped)
    on_ground = not final.armed and final.on_ground
    fails_safe = bool(landing) and on_ground and code == MISSION_NOT_COMPLETED
    passed = slowest < 0.25 and fails_safe and bool(named)
    return Result(passed, f"servos stopped {ms(slowest)} after the unplug (shipped watchdog "
                          f"{cfg.hardware.dynamixel_watchdog_s:g} s); {'failsafe landing' if landing else 'NO failsafe landing'}, "
                          f"{'disarmed on the ground' if on_ground else 'NOT disarmed on the ground'}, exit code {code} "
                          f"(expected {MISSION_NOT_COMPLETED}); {'the log names the arm' if named else 'NO event names the arm'}",
                  {"servo_stop_ms": [round(1000 * t, 1) if math.isfinite(t) else None for t in stopped],
                   "stopped_before_unplug": [not r for r in running], "failsafe_land": bool(landing), "exit_code": code,
                   "ending": ending,
                   "disarmed_on_ground": on_ground, "events_naming_the_arm": len(named),
                   "events_after": [e.kind for e in after][:12],
                   "failsafe_reasons": [e.detail.get("reason") for e in after if e.kind == "failsafe"][:4]})


# --- S11: mis-set PX4 parameters -------------------------------------------------------------------

PARAMETER_CASES = (
    ({"COM_OF_LOSS_T": 0.1}, "COM_OF_LOSS_T"), ({"COM_OF_LOSS_T": 5.0}, "COM_OF_LOSS_T"),
    ({"COM_OBL_RC_ACT": 0.0}, "COM_OBL_RC_ACT"), ({"EKF2_EV_CTRL": 0.0}, "EKF2_EV_CTRL"),
    ({"EKF2_HGT_REF": 1.0}, "EKF2_HGT_REF"), ({"MPC_THR_HOVER": 0.6}, "MPC_THR_HOVER"),
    ({"COM_RC_IN_MODE": 0.0, "COM_RCL_EXCEPT": 0.0}, "COM_RCL_EXCEPT"), ({"SYS_FAILURE_EN": 1.0}, "SYS_FAILURE_EN"),
)


def _parameter_case(cfg: VehicleConfig, mission, directory: Path, seed: int, params: dict, name: str,
                    attempt: int) -> dict:
    with EmulatorHost(cfg, mission, seed, px4_params=params) as host:
        ports = hardware_backend(cfg, load_site(host.site_file(directory / f"site-{attempt}.toml"))).ports
        try:
            asyncio.run(FlightSession(cfg, mission, ports).run())
            refused, problems = False, []
        except PreflightError as exc:
            refused, problems = True, exc.problems
        except DeviceError as exc:  # a device did not come up: preflight was never reached
            raise NotReached(f"the devices did not start: {exc}") from None
        armed = host.arm_commands_after(-math.inf) > 0 or any(s.armed for s in list(host.truth))
    named = [p for p in problems if name in p]
    return {"refused": refused, "armed": armed, "problem": named[0] if named else None,
            "pass": refused and not armed and len(named) == 1 and "\n" not in named[0]}


def s11_parameters(run: Run) -> Result:
    directory = run.scratch("S11")
    cfg = load_vehicle(TEST_HOST_VEHICLE)
    mission = load_mission(hover_mission(directory, 1.0), vehicle=cfg)
    cases = {", ".join(f"{k}={v:g}" for k, v in params.items()):
             trial(lambda k, params=params, name=name: _parameter_case(cfg, mission, directory, run.seed, params, name, k))
             for params, name in PARAMETER_CASES}
    caught = sum(c["pass"] for c in cases.values())
    return Result(caught == len(PARAMETER_CASES), f"{caught} of {len(PARAMETER_CASES)} mis-set parameters caught: arming "
                                                  f"refused, the problem naming the parameter with its fix"
                                                  + unmeasured(list(cases.values())), cases)


# --- S12: restart in the air -----------------------------------------------------------------------

def _climb_m(states: list[VehicleState]) -> float:
    """The most the height rose above its lowest point so far."""
    lowest, climb = math.inf, 0.0
    for s in states:
        lowest = min(lowest, s.pos_enu_m[2])
        climb = max(climb, s.pos_enu_m[2] - lowest)
    return climb


def _restart_trial(run: Run, name: str, stop_first_s: float, attempt: int) -> dict:
    directory = run.scratch(f"S12-{name}-{attempt}")
    vehicle, cfg, mission = hover_flight(directory, 30.0)
    with EmulatorHost.for_mission(cfg, mission, run.seed, px4_params={"COM_OBL_RC_ACT": 5.0}) as host:
        first = Daemon(host, directory / "first", vehicle)
        with first.process:
            first.ready()
            first.start(mission)
            host.hold_started(companion=first)
            if stop_first_s:
                first.process.signal(signal.SIGSTOP)
                time.sleep(stop_first_s)
            first.process.signal(signal.SIGKILL)
            first.process.wait(10.0)
        t_restart = time.monotonic()
        second = Daemon(host, directory / "second", vehicle)
        with second.process:
            second.wait(lambda s: s["daemon"]["state"] in ("idle", "flying"), COMPANION_START_S, "devices up")
            t_up = time.monotonic()
            final = host.landed(timeout_s=LANDED_TIMEOUT_S, companion=second.process)
            status = second.wait(lambda s: s["daemon"]["state"] == "idle" and s.get("last_run"), 30.0, "the takeover's end")
            record = read_log(Path(status["last_run"]["run_dir"]) / "flight.mcap")
            second.process.signal(signal.SIGTERM)
            second.process.wait(30.0)
        climb = _climb_m(host.truth_between(t_up, final.t_s))
        climb_since_kill = _climb_m(host.truth_between(t_restart, final.t_s))
        offboard_after = [c for c in list(host.px4.mode_history) if c.t_wall_s > t_restart and c.mode is FlightMode.OFFBOARD]
        arms_after = host.arm_commands_after(t_restart)
        modes = [c.mode.value for c in list(host.px4.mode_history) if c.t_wall_s > t_restart - stop_first_s - 2.0]
    takeover = record.run.get("takeover") is True
    ok = takeover and not offboard_after and arms_after == 0 and climb <= 0.02
    return {"takeover": takeover, "climb_m": round(climb, 3), "climb_since_the_kill_m": round(climb_since_kill, 3),
            "daemon_up_after_restart_s": round(t_up - t_restart, 1), "arming_after_restart": arms_after,
            "offboard_after_restart": len(offboard_after), "modes_from_the_kill": modes,
            "landed_after_restart_s": round(final.t_s - t_restart, 1), "pass": ok}


def s12_restart(run: Run) -> Result:
    trials = {label: trial(lambda k, name=name, stop_s=stop_s: _restart_trial(run, name, stop_s, k))
              for label, name, stop_s in (("sigkill", "sigkill", 0.0), ("sigstop_3s_then_sigkill", "sigstop", 3.0))}
    text = " · ".join(f"{label}: " + (f"not measured ({t['not_measured']})" if "not_measured" in t else
                                      f"{'takeover landed' if t['takeover'] else 'NO takeover'}, climbed {t['climb_m']:.3f} m")
                      + ("" if t["pass"] else " (FAIL)") for label, t in trials.items())
    return Result(all(t["pass"] for t in trials.values()), text + " once the new daemon was up (PX4 holds on offboard loss)",
                  trials)


# --- S13: SIGTERM in flight ------------------------------------------------------------------------

def _sigterm_trial(run: Run, k: int, attempt: int) -> dict:
    directory = run.scratch(f"S13-{k}-{attempt}")
    vehicle, cfg, mission = hover_flight(directory, 20.0)
    with EmulatorHost.for_mission(cfg, mission, run.seed + k) as host:
        daemon = Daemon(host, directory / "daemon", vehicle)
        with daemon.process:
            daemon.ready()
            run_dir = daemon.start(mission)
            host.hold_started(companion=daemon)
            t_term = daemon.process.signal(signal.SIGTERM)
            code = daemon.process.wait(40.0)
        final = host.landed(timeout_s=10.0)
    record = read_log(run_dir / "flight.mcap")
    last = record.events[-1].kind if record.events else None
    ok = code == 0 and not final.armed and final.on_ground and not record.truncated and last == "disarmed"
    return {"exit_code": code, "landed_after_s": round(final.t_s - t_term, 1), "log_complete": not record.truncated,
            "last_event": last, "pass": ok}


def s13_sigterm(run: Run) -> Result:
    trials = [trial(lambda attempt, k=k: _sigterm_trial(run, k, attempt)) for k in range(run.scale.sigterm_trials)]
    good = sum(t["pass"] for t in trials)
    landings = [t["landed_after_s"] for t in trials if "landed_after_s" in t]
    return Result(good == len(trials), f"{good} of {len(trials)} SIGTERMs in hover: landed, exit 0, log complete"
                                       + (f" (longest landing {max(landings):.1f} s)" if landings else "") + unmeasured(trials),
                  {"trials": trials})


# --- S14: SIGKILL at random instants ---------------------------------------------------------------

S14_HOLD_S = 3.0


def _sigkill_log_trial(run: Run, k: int, delay_s: float, attempt: int) -> dict:
    directory = run.scratch(f"S14-{k}-{attempt}")
    vehicle, cfg, mission = hover_flight(directory, S14_HOLD_S)
    with EmulatorHost.for_mission(cfg, mission, run.seed + k) as host:
        process, out = fly(host, directory, mission, vehicle)
        with process:
            host.wait_for(lambda s: s.armed, COMPANION_START_S, "arming", process, NotReached)
            time.sleep(max(0.0, host.arm_time() + delay_s - time.monotonic()))
            if process.returncode() is not None or not host.state().armed:
                raise NotReached(f"the flight was over before the kill: {process.tail()}")
            t_kill = process.signal(signal.SIGKILL)
            process.wait(10.0)
        try:
            record = read_log(out / "flight.mcap")
            lost = t_kill - (record["estimate"]["t_s"][-1] + clock_offset_s(record, host))
            readable = True
        except (LogError, KeyError, IndexError):  # no file, or no tick in it
            readable, lost = False, math.inf
    return {"kill_after_arming_s": round(delay_s, 2), "readable": readable, "lost_s": round(lost, 3),
            "pass": readable and lost <= 1.0}


def s14_sigkill_logs(run: Run) -> Result:
    rng = run.rng("S14")
    delays = [float(rng.uniform(0.5, TAKEOFF_S + S14_HOLD_S + 2.0)) for _ in range(run.scale.sigkill_trials)]
    trials = [trial(lambda attempt, k=k, d=d: _sigkill_log_trial(run, k, d, attempt)) for k, d in enumerate(delays)]
    good = sum(t["pass"] for t in trials)
    lost = [t["lost_s"] for t in trials if "lost_s" in t]
    return Result(good == len(trials), f"{good} of {len(trials)} SIGKILLs at random instants left a readable log missing "
                                       f"≤ 1 s" + (f" (worst {max(lost):.2f} s)" if lost else "") + unmeasured(trials),
                  {"trials": trials})


# --- running the items ---------------------------------------------------------------------------

RUNNERS: dict[str, Callable[[Run], Result]] = {
    "S1": s1_setpoint_stream, "S2": s2_blocked_loop, "S3": s3_sigkill, "S4": s4_mocap_gaps, "S5": s5_invalid_frames,
    "S6": s6_natnet_fuzz, "S7": s7_mavlink_hygiene, "S8": s8_missions, "S9": s9_arm_commands,
    "S10": s10_arm_serial_lost, "S11": s11_parameters, "S12": s12_restart, "S13": s13_sigterm,
    "S14": s14_sigkill_logs, "S15": s15_loop_timing,
}
# Rough quick-scale wall times, to spread the items over the --jobs processes evenly.
ESTIMATED_S = {"S2": 17, "S3": 15, "S4": 55, "S5": 30, "S6": 11, "S7": 22, "S8": 1, "S9": 12, "S10": 20, "S11": 8,
               "S12": 45, "S13": 27, "S14": 18}


def run_item(item: str, run: Run) -> Result:
    t0 = time.monotonic()
    try:
        result = RUNNERS[item](run)
    except Exception as exc:  # an item that cannot be carried out fails; the others still run
        detail = traceback.format_exception_only(type(exc), exc)[-1].strip()
        result = Result(False, f"not measured: {detail}", {"error": detail})
    result.wall_s = time.monotonic() - t0
    print(f"{item:4s} {'PASS' if result.passed else 'FAIL'} in {result.wall_s:5.1f} s: {result.figure}",
          file=sys.stderr, flush=True)
    return result


def in_lanes(items: list[str], jobs: int) -> list[list[str]]:
    """The items that need no vehicle in one lane, the flights over the other ``jobs - 1``, longest
    first onto the least loaded. One flight takes about a core here (plant, emulators, companion):
    two at once on two cores made the servos' start-up replies late enough to fail."""
    bench = [item for item in items if item in BENCH]
    flights: list[list[str]] = [[] for _ in range(jobs - 1)]
    for item in sorted((i for i in items if i not in BENCH), key=lambda i: -ESTIMATED_S.get(i, 30)):
        min(flights, key=lambda lane: sum(ESTIMATED_S.get(i, 30) for i in lane)).append(item)
    return [lane for lane in [bench, *flights] if lane]


def run_lanes(lanes: list[list[str]], args: argparse.Namespace, tmp: Path) -> dict[str, Result]:
    """Each lane in a copy of this script; their JSON merged."""
    children = []
    for k, lane in enumerate(lanes):
        out = tmp / f"lane-{k}.json"
        argv = [sys.executable, str(Path(__file__).resolve()), "--only", ",".join(lane), "--jobs", "1",
                "--seed", str(args.seed), "--json", str(out), "--keep", str(tmp / f"lane-{k}")]
        argv += ["--quick"] if args.quick else []
        children.append((lane, out, subprocess.Popen(argv, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, cwd=ROOT)))
    results = {}
    for lane, out, child in children:
        code = child.wait()
        items = json.loads(out.read_text(encoding="utf-8"))["items"] if out.exists() else {}
        for item in lane:
            data = items.get(item)
            results[item] = (Result(data["verdict"] == "pass", data["figure"], data["counts"], data["wall_s"]) if data
                             else Result(False, f"not measured: its process exited with code {code}", {}))
    return results


def machine() -> dict:
    def version(package: str) -> str | None:
        with contextlib.suppress(importlib.metadata.PackageNotFoundError):
            return importlib.metadata.version(package)
        return None

    from sim.emulators.px4 import DEFAULT_PX4_VERSION

    return {"cpus": os.cpu_count(), "platform": platform.platform(), "python": platform.python_version(),
            "load_1min_at_start": round(os.getloadavg()[0], 2), "mavsdk": version("mavsdk"),
            "pymavlink": version("pymavlink"), "dynamixel_sdk": version("dynamixel-sdk"),
            "emulated_px4": ".".join(map(str, DEFAULT_PX4_VERSION))}


def plain(value: Any) -> Any:
    """The counts as JSON's own types: numpy scalars unwrapped, NaN and ±inf as null."""
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {str(k): plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [plain(v) for v in value]
    return value


def table(results: dict[str, Result]) -> str:
    lines = [f"{'item':5s} {'verdict':8s} figure"]
    lines += [f"{item:5s} {'PASS' if r.passed else 'FAIL':8s} {r.figure}" for item, r in results.items()]
    return "\n".join(lines) + "\n"


def parse_items(text: str | None) -> list[str]:
    if text is None:
        return list(ITEMS)
    chosen = [part.strip().upper() for part in text.split(",") if part.strip()]
    unknown = [item for item in chosen if item not in ITEMS]
    if unknown or not chosen:
        raise ValueError(f"--only = {text!r}: each must be one of {', '.join(ITEMS)}")
    return [item for item in ITEMS if item in chosen]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="the CI scale (the whole scorecard within 5 minutes)")
    parser.add_argument("--json", type=Path, help="write the results as JSON to this file")
    parser.add_argument("--only", help="comma-separated items, e.g. S6,S7,S8")
    parser.add_argument("--jobs", type=int, default=2, help="processes for the items that are not timings (default 2)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the random corpora and kill instants")
    parser.add_argument("--keep", type=Path, help="keep every flight's files (logs, output, missions) in this directory")
    args = parser.parse_args(argv)
    try:
        items = parse_items(args.only)
        if args.jobs < 1:
            raise ValueError(f"--jobs = {args.jobs}: must be at least 1")
    except ValueError as exc:
        print(f"scorecard: {exc}", file=sys.stderr)
        return 2
    quiet_logging()
    scale = QUICK if args.quick else FULL
    info = machine()
    t0 = time.monotonic()
    with contextlib.ExitStack() as stack:
        tmp = args.keep or Path(stack.enter_context(tempfile.TemporaryDirectory(prefix="aerograsp-scorecard-")))
        tmp.mkdir(parents=True, exist_ok=True)
        run = Run(scale, args.seed, tmp, tuple(items))
        results = {item: run_item(item, run) for item in items if item in ALONE}
        rest = [item for item in items if item not in ALONE]
        if args.jobs > 1 and any(item in BENCH for item in rest) and any(item not in BENCH for item in rest):
            results.update(run_lanes(in_lanes(rest, args.jobs), args, tmp))
        else:
            results.update({item: run_item(item, run) for item in rest})
    results = {item: results[item] for item in items}
    wall_s = time.monotonic() - t0
    print(table(results), end="")
    passed = sum(r.passed for r in results.values())
    print(f"{passed} of {len(results)} pass · {'quick' if args.quick else 'full'} scale · {wall_s:.0f} s wall · "
          f"{info['cpus']} CPUs, load {info['load_1min_at_start']} at the start")
    if args.json is not None:
        document = {"items": {item: r.as_json() for item, r in results.items()}, "machine": info, "quick": args.quick,
                    "seed": args.seed, "wall_s": round(wall_s, 1)}
        args.json.write_text(json.dumps(plain(document), indent=2, allow_nan=False), encoding="utf-8")
    return 0 if passed == len(results) else 1


if __name__ == "__main__":
    raise SystemExit(main())
