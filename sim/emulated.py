"""The emulated vehicle: the plant at wall-clock time behind all four device emulators, in one process.

One :class:`SimWorld` is stepped to wall-clock time by the PX4 emulator's thread; the NatNet,
Dynamixel and Jrk emulators read and drive that same world under the PX4 emulator's
``world_lock``. What a client needs to reach them is the *endpoints* mapping:

* ``mavlink``: the URL MAVSDK connects with (``udpout://127.0.0.1:PORT``);
* ``natnet``: ``host``, ``command_port`` and ``data_port`` of the Motive-like server (unicast:
  frames come back to the client's command socket; ``data_port`` is what the server announces);
* ``dynamixel``, ``jrk``: the pty paths of the U2D2 bus and of the Jrk G2;
* ``encoder``, ``band_switch``: the input-event FIFOs of the spool encoder and the band switch.

Run it on its own (``aerograsp emulate`` or ``python -m sim.emulated``): it writes the endpoints
as JSON (atomically: a reader never sees half a file), with ``--status-json`` keeps there how
far its world fell behind the wall clock (:func:`rig_status`), and serves until SIGTERM or
SIGINT, then stops every emulator and removes its ptys and FIFOs. ``--spec-json`` gives the vehicle config, the
scene, the seed and the truth vehicle (what the ``emulated`` backend passes); without it the
vehicle of ``--vehicle`` flies over an empty floor (``aerograsp emulate --mission`` takes a
mission's scene: missions are the composition root's, which ``sim`` never imports).
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import dataclasses
import gc
import json
import math
import os
import signal
import sys
import tempfile
import threading
from pathlib import Path
from typing import Any

from companion.config import VehicleConfig, load_vehicle, parse_vehicle
from companion.types import JointMode, JointState, PoseSample, SpoolState

from .emulators.dynamixel import DynamixelEmulator
from .emulators.jrk import JrkG2Emulator
from .emulators.natnet import NatNetEmulator
from .emulators.px4 import Px4Emulator
from .gripper import SceneObject
from .plant import Scene
from .truth import TruthVehicle, make_truth, truth_from_table
from .world import SimWorld

LOOPBACK = "127.0.0.1"
ENDPOINT_KEYS = ("mavlink", "natnet", "dynamixel", "jrk", "encoder")
SERVO_MODE_POSITION = 3  # SRC: XM430 Operating Mode (11) value for position control
GIL_SWITCH_INTERVAL_S = 0.0005  # ASM: CPython's default is 5 ms
# The emulators keep a record of everything they received. A full collection over those records
# stalled every emulator thread 150–300 ms a few times in a 10-min hover (measured: five "pose
# stale" holds and a 283 ms setpoint gap at the vehicle, while the companion's ticks never spaced
# more than 12.5 ms); freezing what has survived this long keeps each collection to what is new.
GC_FREEZE_PERIOD_S = 5.0  # ASM
NATNET_DATA_PORT = 1511  # SRC: Motive's default data port (announced; frames go unicast)
STATUS_PERIOD_S = 0.5  # ASM: how stale the rig's status may be when a flight ends


class _LockedWorld:
    """The world's joint and spool calls under the shared world lock (the pty emulators' backend)."""

    def __init__(self, world: SimWorld, lock):
        self._world = world
        self._lock = lock

    def set_joint_goal(self, mode: JointMode, value) -> None:
        with self._lock:
            self._world.set_joint_goal(mode, value)

    def joint_state(self) -> JointState:
        with self._lock:
            return self._world.joint_state()

    def set_spool_duty(self, duty: float) -> None:
        with self._lock:
            self._world.set_spool_duty(duty)

    def spool_state(self) -> SpoolState:
        with self._lock:
            return self._world.spool_state()


def _dynamixel_ids(cfg: VehicleConfig) -> tuple[int, int]:
    first, second = (int(text) for text in cfg.hardware.dynamixel_ids)
    return first, second


class EmulatedVehicle:
    """All four emulators over one world; ``async with`` starts them and yields the endpoints."""

    def __init__(self, cfg: VehicleConfig, scene: Scene, seed: int = 0, px4_params: dict[str, float] | None = None,
                 truth: TruthVehicle | None = None):
        self.cfg = cfg
        self.world = SimWorld(cfg, scene, seed=seed, px4_params=px4_params, truth=truth)
        self.px4 = Px4Emulator(self.world, host=LOOPBACK)
        self.world_lock = self.px4.world_lock
        devices = _LockedWorld(self.world, self.world_lock)
        hw = cfg.hardware
        self.dynamixel = DynamixelEmulator(devices, cfg.joints, ids=_dynamixel_ids(cfg))
        self._hold_start_pose(scene)
        self.jrk = JrkG2Emulator(devices, serial_timeout_s=hw.jrk_serial_timeout_max_s, crc=hw.jrk_crc,
                                 encoder_counts_per_rev=hw.spool_encoder_counts_per_rev,
                                 band_switch_code=hw.band_switch_code, seed=seed)
        self.natnet = NatNetEmulator(self._mocap_pose, rigid_body_name=hw.natnet_rigid_body,
                                     up_axis=hw.natnet_up_axis, host=LOOPBACK,
                                     data_port=NATNET_DATA_PORT)
        self._started = False
        self._freezer: asyncio.Task | None = None

    def _hold_start_pose(self, scene: Scene) -> None:
        """The servos as the arm driver's ``close()`` leaves them: position mode, torque on, holding
        the scene's start angles (with torque off the arm would fold under its weight before the
        companion connects)."""
        for dxl_id, cal, alpha_rad in zip(self.dynamixel.joint_ids, self.dynamixel.calibration, scene.start_alpha_rad):
            servo = self.dynamixel.servo(dxl_id)
            servo.poke("operating_mode", SERVO_MODE_POSITION)
            servo.poke("goal_position", cal.alpha_to_counts(alpha_rad))
            servo.poke("torque_enable", 1)

    def _mocap_pose(self) -> PoseSample | None:
        with self.world_lock:
            return self.world.mocap()

    @property
    def endpoints(self) -> dict[str, Any]:
        return {
            "mavlink": self.px4.url,
            "natnet": {"host": LOOPBACK, "command_port": self.natnet.command_port,
                       "data_port": NATNET_DATA_PORT},
            "dynamixel": self.dynamixel.port_path,
            "jrk": self.jrk.port_path,
            "encoder": self.jrk.encoder_path,
            "band_switch": self.jrk.band_switch_path,
        }

    async def start(self) -> dict[str, Any]:
        await self.natnet.start()
        self.px4.start()
        self.dynamixel.start()
        self.jrk.start()
        self._started = True
        self._freezer = asyncio.get_running_loop().create_task(_freeze_survivors())
        return self.endpoints

    async def close(self) -> None:
        """Stop every emulator (also those that never started) and free their ptys and FIFOs."""
        if self._freezer is not None:
            self._freezer.cancel()
        await self.natnet.close()
        self.jrk.close()
        self.dynamixel.close()
        if self._started:
            self.px4.close()

    async def __aenter__(self) -> dict[str, Any]:
        try:
            return await self.start()
        except BaseException:
            await self.close()
            raise

    async def __aexit__(self, *exc) -> None:
        await self.close()


async def _freeze_survivors() -> None:
    while True:
        gc.freeze()
        await asyncio.sleep(GC_FREEZE_PERIOD_S)


# --- what the emulated backend hands over: config, scene, seed -----------------------------------

def spec_json(cfg: VehicleConfig, scene: Scene, seed: int, truth: TruthVehicle | None = None) -> str:
    truth_table = None if truth is None else {"kind": truth.kind, "seed": truth.seed, "params": truth.params()}
    return json.dumps({"vehicle": dataclasses.asdict(cfg), "scene": dataclasses.asdict(scene), "seed": seed,
                       "truth": truth_table})


def parse_spec(text: str) -> tuple[VehicleConfig, Scene, int, TruthVehicle | None]:
    data = json.loads(text)
    scene = dict(data["scene"])
    scene["objects"] = tuple(SceneObject(**{k: tuple(v) if isinstance(v, list) else v for k, v in obj.items()})
                             for obj in scene["objects"])
    scene = Scene(**{k: tuple(v) if isinstance(v, list) else v for k, v in scene.items()})
    cfg = parse_vehicle(data["vehicle"], "emulator spec")
    truth = data.get("truth")
    if truth is not None:
        truth = truth_from_table(cfg, truth["params"], "emulator spec truth", kind=truth["kind"], seed=truth["seed"])
    return cfg, scene, int(data["seed"]), truth


def write_json_atomically(path: Path, data: dict[str, Any]) -> None:
    """Write a JSON file so that a reader sees it complete or not at all."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=path.name, suffix=".tmp", dir=path.parent)
    with os.fdopen(fd, "w", encoding="utf-8") as f:
        json.dump(data, f, indent=2)
    os.replace(tmp, path)


def rig_status(vehicle: "EmulatedVehicle") -> dict[str, Any]:
    """How well the emulated vehicle kept the wall clock while armed: the furthest its world fell
    behind, and the world's time then (None before it ever fell behind). A world behind the wall
    clock hands the companion old states, late (the companion's clock, its timeouts among them,
    runs on), so timing figures of such a run are the rig's."""
    px4 = vehicle.px4
    lag_s, at_s = px4.max_lag  # one tuple, replaced whole by the physics thread: never a torn pair
    return {"world_t_s": px4.world_t_s, "max_lag_s": lag_s, "max_lag_world_t_s": None if math.isnan(at_s) else at_s}


def _write_status(path: Path, vehicle: "EmulatedVehicle") -> bool:
    """Whether the status could be written (a diagnostic: the vehicle flies on without it)."""
    try:
        write_json_atomically(path, rig_status(vehicle))
    except OSError as exc:
        print(f"emulator status {path}: cannot write ({exc.strerror or exc}); no more status", file=sys.stderr, flush=True)
        return False
    return True


async def serve(cfg: VehicleConfig, scene: Scene, seed: int, endpoints_path: Path | None,
                stop: asyncio.Event | None = None, announce=print,
                px4_params: dict[str, float] | None = None, truth: TruthVehicle | None = None,
                status_path: Path | None = None) -> dict[str, Any]:
    """Run the emulated vehicle until ``stop`` is set (by default: SIGTERM or SIGINT); with
    ``status_path``, keep :func:`rig_status` there, written every STATUS_PERIOD_S and at the end."""
    loop = asyncio.get_running_loop()
    stop = stop or asyncio.Event()
    # Five threads share the interpreter (physics, two serial devices, the NatNet stream, this
    # loop); a short switch interval keeps each device's reply latency well below the drivers'
    # timeouts (the SDK waits ≈ 34 ms for a status packet on a pty).
    sys.setswitchinterval(GIL_SWITCH_INTERVAL_S)
    signals = (signal.SIGTERM, signal.SIGINT) if threading.current_thread() is threading.main_thread() else ()
    for sig in signals:
        loop.add_signal_handler(sig, stop.set)
    try:
        vehicle = EmulatedVehicle(cfg, scene, seed, px4_params, truth)
        async with vehicle as endpoints:
            if endpoints_path is not None:
                write_json_atomically(endpoints_path, endpoints)
            announce(json.dumps(endpoints))
            while not stop.is_set():
                if status_path is not None and not _write_status(status_path, vehicle):
                    status_path = None
                with contextlib.suppress(asyncio.TimeoutError):
                    await asyncio.wait_for(stop.wait(), timeout=STATUS_PERIOD_S)
                if vehicle.px4.error is not None:  # the physics thread died: nothing left to serve
                    raise RuntimeError(f"the PX4 emulator stopped: {vehicle.px4.error!r}")
            if status_path is not None:
                _write_status(status_path, vehicle)
        return endpoints
    finally:
        for sig in signals:
            loop.remove_signal_handler(sig)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--endpoints-json", type=Path, help="write the endpoints here")
    parser.add_argument("--spec-json", type=Path, help="vehicle config, scene and seed (from the emulated backend)")
    parser.add_argument("--status-json", type=Path, help="keep the rig's status here (how far the world fell behind the wall clock)")
    parser.add_argument("--vehicle", type=Path, help="vehicle config TOML (default: the shipped S-650)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--truth", default="randomized", help="the simulated vehicle: nominal, randomized or a truth file")
    args = parser.parse_args(argv)
    if args.spec_json is not None:
        cfg, scene, seed, truth = parse_spec(args.spec_json.read_text(encoding="utf-8"))
    else:
        cfg = load_vehicle(args.vehicle)
        scene, seed = Scene(), args.seed  # an empty floor; `aerograsp emulate --mission` takes a mission's scene
        truth = make_truth(args.truth, cfg, seed)
    asyncio.run(serve(cfg, scene, seed, args.endpoints_json,
                      announce=lambda text: print(text, flush=True), truth=truth, status_path=args.status_json))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
