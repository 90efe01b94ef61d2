"""The composition root: a backend name becomes concrete port objects.

The only module of ``companion`` that names ``sim`` or ``drivers``; the imports are lazy so that
the simulator is never imported on the vehicle and the drivers' libraries never in a dry run.
"""

from __future__ import annotations

import contextlib
import functools
import json
import logging
import os
import sys
from dataclasses import dataclass
from typing import Any, Callable, Sequence

import numpy as np

from companion.config import SiteConfig, VehicleConfig
from companion.errors import ConfigError
from companion.validation import finite_float
from companion.runtime.session import Ports


@dataclass
class Backend:
    name: str
    ports: Ports
    truth: Callable[[], tuple[np.ndarray, np.ndarray]] | None = None
    world: Any = None  # the simulated world, when there is one
    vehicle_truth: Any = None  # the simulator's true vehicle (sim.truth.TruthVehicle), when there is one
    rig_status: Callable[[], dict | None] | None = None  # the emulators' own report, on the emulated backend

    def truth_summary(self, cfg: VehicleConfig) -> dict | None:
        """The summary's ``truth``: kind, seed, the true figures and their deviation from ``cfg``."""
        return self.vehicle_truth.summary(cfg) if self.vehicle_truth is not None else None

    def rig_report(self) -> dict | None:
        """How well the emulators kept the wall clock (``sim.emulated.rig_status``, as of their
        last report) and ``behind_wall_clock``: whether the world fell more than
        EMULATOR_LAG_LIMIT_S behind; None off the emulated backend or without a report."""
        report = self.rig_status() if self.rig_status is not None else None
        if report is not None:
            report = dict(report, behind_wall_clock=report["max_lag_s"] > EMULATOR_LAG_LIMIT_S)
        return report

    def object_truth(self) -> tuple | None:
        """Where the scene's objects really are (``companion.types.ObjectPose`` each), for the
        log's 3D view; None off the simulator."""
        return self.world.plant.object_poses() if self.world is not None else None

    def grasp_truth(self) -> dict:
        """What the simulator knows of the grasp and the band switch cannot tell: whether the
        object was really held, where along the band it triggered, where it landed once
        released. Empty off the simulator."""
        return self.world.grasp_truth() if self.world is not None else {}


def scene_for(mission) -> Any:
    """The simulator's scene from a mission's ``[vehicle]`` and ``[[objects]]``."""
    from sim.gripper import SceneObject
    from sim.plant import Scene

    x, y = mission.vehicle.position_xy_m
    return Scene(start_pos_enu_m=(x, y, 0.0), start_yaw_rad=mission.yaw_rad,
                 start_alpha_rad=tuple(mission.vehicle.alpha_rad),
                 objects=tuple(SceneObject(**obj.scene_fields()) for obj in mission.objects))


def sim_backend(cfg: VehicleConfig, mission, seed: int, realtime: bool = False, world=None, truth=None) -> Backend:
    """The in-process simulator: lockstep virtual time (or paced to the wall clock), flying the
    true vehicle ``truth`` (a ``sim.truth.TruthVehicle``; None: the nominal one)."""
    from sim.devices import LockstepClock, PacedClock, SimArm, SimFlightLink, SimPoseSource, SimSpool
    from sim.world import SimWorld

    world = world or SimWorld(cfg, scene_for(mission), seed=seed, truth=truth)
    clock = PacedClock(world) if realtime else LockstepClock(world)
    ports = Ports(clock=clock, pose=SimPoseSource(world), flight=SimFlightLink(world), arm=SimArm(world),
                  spool=SimSpool(world))
    return Backend("sim", ports, truth=lambda: (world.plant.chi.copy(), world.plant.dchi.copy()), world=world,
                   vehicle_truth=world.truth)


def mission_window_s(mission, cfg: VehicleConfig) -> tuple[float, float]:
    """When a randomized trial's mocap dropouts may start, in seconds after arming: from take-off
    to the start of the landing on the mission's nominal timeline (waits ending at once)."""
    from missions.sequencer import validate_timeline

    return 0.0, float(validate_timeline(mission, vehicle=cfg)[mission.land_index].start_s)


def trial_conditions(cfg: VehicleConfig, mission, seed: int, truth: str = "randomized"):
    """Randomized trial ``seed`` of ``mission`` (``sim.trials.TrialConditions``)."""
    from sim.trials import draw_trial

    return draw_trial(cfg, scene_for(mission), seed, truth=truth, window_s=mission_window_s(mission, cfg))


def trial_backend(cfg: VehicleConfig, mission, conditions, realtime: bool = False) -> Backend:
    """The in-process simulator flying one randomized trial (:func:`trial_conditions`)."""
    from sim.trials import trial_world

    world = trial_world(cfg, scene_for(mission), conditions)
    return sim_backend(cfg, mission, conditions.seed, realtime, world=world)


@dataclass
class TrialBatch:
    """Randomized trials flown side by side in one world of a batch: one backend per trial (its
    ``world`` that trial's lane), all on one ``lockstep``, whose sessions share one event loop."""

    backends: list[Backend]
    lockstep: Any


def trial_batch(cfg: VehicleConfig, mission, conditions: Sequence) -> TrialBatch:
    """The in-process simulator flying several randomized trials (:func:`trial_conditions`) at once."""
    from sim.devices import BatchLockstep, SimArm, SimFlightLink, SimPoseSource, SimSpool
    from sim.trials import trials_world

    world = trials_world(cfg, scene_for(mission), conditions)
    lockstep = BatchLockstep(world)
    backends = []
    for k, cond in enumerate(conditions):
        lane = world.lane(k)
        ports = Ports(clock=lockstep.clock(k), pose=SimPoseSource(lane), flight=SimFlightLink(lane), arm=SimArm(lane),
                      spool=SimSpool(lane))
        backends.append(Backend("sim", ports, truth=functools.partial(_true_state, world, k), world=lane,
                                vehicle_truth=cond.truth))
    return TrialBatch(backends, lockstep)


def _true_state(world, trial: int) -> tuple[np.ndarray, np.ndarray]:
    return world.plant.chi[trial], world.plant.dchi[trial]


CONTROL_SWITCH_INTERVAL_S = 0.0005  # ASM: a tenth of the 200 Hz period


def _driver_ports(cfg: VehicleConfig, site: SiteConfig) -> Ports:
    """Every real driver over the devices ``site`` names, on the wall clock."""
    from drivers.dynamixel_arm import DynamixelArm
    from drivers.jrk_spool import JrkSpool
    from drivers.mavsdk_link import MavsdkLink
    from drivers.natnet import NatNetClient

    from companion.runtime.loop import WallClock

    if not site.natnet_configured:
        raise ConfigError("natnet = '': no NatNet server configured for the hardware backend (set natnet in the "
                          "site file or pass --natnet HOST)")
    # The control loop shares the interpreter with four device threads: at CPython's default 5 ms
    # switch interval one of them can hold the GIL for a whole control period.
    sys.setswitchinterval(CONTROL_SWITCH_INTERVAL_S)
    clock = WallClock()
    hw = cfg.hardware
    return Ports(clock=clock, pose=NatNetClient.from_site(site, hw, clock=clock.now_s),
                 flight=MavsdkLink(cfg, clock, site.mavlink),
                 arm=_StartRetried(DynamixelArm(cfg.joints, hw, site.dynamixel, clock=clock.now_s)),
                 spool=_StartRetried(JrkSpool(hw, site.jrk, encoder=site.encoder, band_switch=site.band_switch,
                                              clock=clock.now_s)))


def autopilot_link(cfg: VehicleConfig, site: SiteConfig, clock):
    """The real flight link alone, where ``site`` says the autopilot is (``aerograsp land``)."""
    from drivers.mavsdk_link import MavsdkLink

    return MavsdkLink(cfg, clock, site.mavlink)


SERIAL_START_ATTEMPTS = 3  # ASM: a busy host can miss a status packet while a servo is configured


class _StartRetried:
    """A serial device whose ``start`` is tried again after a DeviceError (a reply missed at
    start-up on a loaded host; the driver closes its port after each failed attempt)."""

    def __init__(self, device, attempts: int = SERIAL_START_ATTEMPTS):
        self._device = device
        self._attempts = attempts

    async def start(self) -> None:
        from companion.errors import DeviceError

        for attempt in range(1, self._attempts + 1):
            try:
                await self._device.start()
                return
            except DeviceError as exc:
                if attempt == self._attempts:
                    raise
                logging.getLogger(__name__).warning("start attempt %d of %d failed: %s", attempt, self._attempts, exc)

    def __getattr__(self, name: str):
        return getattr(self._device, name)


EMULATOR_START_TIMEOUT_S = 20.0  # ASM: the emulator process imports the simulator and builds its world
EMULATOR_STOP_TIMEOUT_S = 5.0  # ASM
# A world this far behind the wall clock feeds the companion states five of its ticks old: the
# run's timing (and what depends on it: a grasp, a timeout) is then the test host's, not the vehicle's.
EMULATOR_LAG_LIMIT_S = 0.025  # ASM


def _last_line(path) -> str:
    lines = path.read_text(errors="replace").strip().splitlines()
    return f": {lines[-1]}" if lines else ""


@contextlib.contextmanager
def emulated_backend(cfg: VehicleConfig, mission, seed: int, truth=None):
    """The real drivers against the device emulators, which run the plant in a separate process."""
    import subprocess
    import tempfile
    import time
    from pathlib import Path

    from sim.emulated import spec_json

    from companion.errors import DeviceError

    with tempfile.TemporaryDirectory(prefix="aerograsp-emulated-") as tmp:
        spec_path, endpoints_path, stderr_path = Path(tmp, "spec.json"), Path(tmp, "endpoints.json"), Path(tmp, "stderr")
        status_path = Path(tmp, "status.json")
        spec_path.write_text(spec_json(cfg, scene_for(mission), seed, truth), encoding="utf-8")
        with open(stderr_path, "wb") as stderr:
            process = subprocess.Popen([sys.executable, "-m", "sim.emulated", "--spec-json", str(spec_path),
                                        "--endpoints-json", str(endpoints_path), "--status-json", str(status_path)],
                                       stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=stderr)
        try:
            deadline = time.monotonic() + EMULATOR_START_TIMEOUT_S
            while not endpoints_path.exists():
                if process.poll() is not None:
                    raise DeviceError(f"the emulator process exited with code {process.returncode}"
                                      f"{_last_line(stderr_path)}")
                if time.monotonic() > deadline:
                    raise DeviceError(f"the emulator process wrote no endpoints within {EMULATOR_START_TIMEOUT_S:g} s"
                                      f"{_last_line(stderr_path)}")
                time.sleep(0.05)
            endpoints = json.loads(endpoints_path.read_text(encoding="utf-8"))
            yield Backend("emulated", _driver_ports(cfg, emulator_site(endpoints)), truth=None, world=None,
                          vehicle_truth=truth, rig_status=functools.partial(_read_status, status_path))
        finally:
            process.terminate()
            try:
                process.wait(timeout=EMULATOR_STOP_TIMEOUT_S)
            except subprocess.TimeoutExpired:
                process.kill()
                process.wait()


def _read_status(path) -> dict | None:
    """The emulators' last report, or None: not written yet, or not one (it is a diagnostic: a
    flight's summary never fails on it)."""
    try:
        report = json.loads(path.read_text(encoding="utf-8"))
        if not isinstance(report, dict):
            return None
        finite_float("max_lag_s", report.get("max_lag_s"))
        if report.get("max_lag_world_t_s") is not None:
            finite_float("max_lag_world_t_s", report["max_lag_world_t_s"])
    except (OSError, ValueError):  # a ConfigError from finite_float is a ValueError too
        return None
    return report


def emulator_site(endpoints: dict) -> SiteConfig:
    """The site of the emulators, from the endpoints JSON that ``aerograsp emulate`` writes."""
    natnet = endpoints["natnet"]
    return SiteConfig(mavlink=endpoints["mavlink"], natnet=f"{natnet['host']}:{natnet['command_port']}:{natnet['data_port']}",
                      natnet_local=natnet["host"], dynamixel=endpoints["dynamixel"], jrk=endpoints["jrk"],
                      encoder=endpoints["encoder"], band_switch=endpoints.get("band_switch", ""))


def hardware_backend(cfg: VehicleConfig, site: SiteConfig) -> Backend:
    """The real drivers on the devices where ``site`` says they are."""
    return Backend("hardware", _driver_ports(cfg, site), truth=None, world=None)


def probe_backend(cfg: VehicleConfig, site: SiteConfig) -> str:
    """``auto``: "hardware" when every device answers, "sim" when none does; HardwareMixError otherwise."""
    from drivers.probe import choose_backend, probe_all

    return choose_backend(probe_all(cfg, site))


def doctor(cfg: VehicleConfig, site: SiteConfig) -> dict:
    """What is attached, what each device reports, and every problem found with its fix."""
    from drivers.probe import probe_all, report_dict

    return report_dict(probe_all(cfg, site, detailed=True))


def emulate(cfg: VehicleConfig, mission, seed: int, endpoints_json, px4_params: dict[str, float] | None = None,
            truth: str = "randomized") -> None:
    """Serve the emulated vehicle in this process until SIGTERM or SIGINT (``aerograsp emulate``)."""
    import asyncio

    from sim.emulated import serve
    from sim.plant import Scene
    from sim.truth import make_truth

    scene = scene_for(mission) if mission is not None else Scene()
    asyncio.run(serve(cfg, scene, seed, endpoints_json, announce=lambda text: print(text, flush=True),
                      px4_params=px4_params, truth=make_truth(truth, cfg, seed)))


def simulated_truth(backend: str, truth, cfg: VehicleConfig, seed: int):
    """The true vehicle a simulated backend flies (``--truth``: nominal, randomized, a truth
    file's path, or one already made); None for the hardware, which is its own."""
    if backend not in ("sim", "emulated"):
        return None
    if not isinstance(truth, (str, os.PathLike)):
        return truth
    from sim.truth import make_truth

    return make_truth(truth, cfg, seed)


@contextlib.contextmanager
def open_backend(name: str, cfg: VehicleConfig, mission, seed: int = 0, realtime: bool = False,
                 site: SiteConfig | None = None, truth="randomized"):
    """Yield the Backend for ``name``; its devices are closed by the flight session that uses them.
    ``truth`` is the simulated vehicle's (see :func:`simulated_truth`)."""
    vehicle_truth = simulated_truth(name, truth, cfg, seed)
    if name == "sim":
        yield sim_backend(cfg, mission, seed, realtime, truth=vehicle_truth)
        return
    if name == "emulated":
        with emulated_backend(cfg, mission, seed, vehicle_truth) as backend:
            yield backend
        return
    if name == "hardware":
        yield hardware_backend(cfg, site if site is not None else SiteConfig())
        return
    raise ConfigError(f"backend = {name!r}: not available in this build")
