"""The daemon in-process on the sim backend: a fault ends it with a non-zero exit code (systemd's
``Restart=on-failure`` restarts only those), and its status tells a dead autopilot link by age."""

import asyncio
import contextlib
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np

from companion.app import daemon as daemon_module
from companion.config import load_vehicle
from companion.app.daemon import Daemon
from companion.errors import DeviceError
from companion.ports import LinkStats
from companion.types import FlightMode, VehicleTelemetry
from companion.app.wiring import sim_backend
from missions import load_mission
from sim.devices import SimFlightLink

CFG = load_vehicle()
HOVER = Path(__file__).resolve().parents[1] / "data" / "hover.toml"


class QuietNotifier:
    watchdog_period_s = None

    def ready(self, status: str = "") -> bool:
        return False

    def status(self, text: str) -> bool:
        return False

    def watchdog(self) -> bool:
        return False

    def stopping(self, status: str = "") -> bool:
        return False

    def close(self) -> None:
        pass


def test_a_daemon_that_cannot_reopen_its_devices_after_a_flight_exits_with_the_device_error_code(tmp_path, monkeypatch):
    """The autopilot link dies while the daemon is idle: the flight it then starts cannot connect,
    nor can the idle monitor afterwards, and the daemon stops. It must not stop with 0."""
    mission = load_mission(HOVER, vehicle=CFG)
    opened = []

    @contextlib.contextmanager
    def open_backend(name, cfg, scene_mission, seed=0, realtime=False, site=None):
        backend = sim_backend(cfg, scene_mission, seed, realtime)
        if opened:  # every opening after the first finds no autopilot answering
            backend.ports.flight = SimFlightLink(backend.world, autopilot_present=False)
        opened.append(backend)
        yield backend

    monkeypatch.setattr(daemon_module, "open_backend", open_backend)
    daemon = Daemon(CFG, backend="sim", socket_path=tmp_path / "d.sock", runs_dir=tmp_path / "runs",
                    scene_mission=mission, notifier=QuietNotifier())

    async def scenario() -> int:
        run = asyncio.create_task(daemon.run())
        deadline = time.monotonic() + 30.0
        while daemon.idle is None or daemon.idle.problems:
            assert not run.done() and time.monotonic() < deadline, "no clean idle preflight within 30 s"
            await asyncio.sleep(0.05)
        reply = await daemon._handle({"cmd": "start", "mission": str(HOVER)})
        assert reply["ok"], reply
        return await asyncio.wait_for(run, 60.0)

    exit_code = asyncio.run(scenario())
    assert exit_code == DeviceError.exit_code != 0
    assert len(opened) == 3  # idle, the flight, the idle monitor again
    assert "no autopilot answered" in daemon.last_run["outcome"]
    assert any("devices lost after the flight" in line for line in daemon.lines)


def test_a_daemon_stopped_by_a_signal_exits_0(tmp_path):
    daemon = Daemon(CFG, backend="sim", socket_path=tmp_path / "d.sock", runs_dir=tmp_path / "runs",
                    scene_mission=load_mission(HOVER, vehicle=CFG), notifier=QuietNotifier())

    async def scenario() -> int:
        run = asyncio.create_task(daemon.run())
        deadline = time.monotonic() + 30.0
        while daemon.idle is None:
            assert not run.done() and time.monotonic() < deadline, "the devices never came up"
            await asyncio.sleep(0.05)
        daemon._on_signal("SIGTERM")
        return await asyncio.wait_for(run, 30.0)

    assert asyncio.run(scenario()) == 0


def telemetry_received_at(t_s: float) -> VehicleTelemetry:
    return VehicleTelemetry(t_s=t_s, armed=False, flight_mode=FlightMode.POSITION, in_air=False,
                            q_wxyz=np.array([1.0, 0.0, 0.0, 0.0]), rates_flu_rad_s=np.zeros(3), health_ok=True,
                            heartbeat_t_s=t_s)


def idle_ports(now_s: float, tel: VehicleTelemetry) -> SimpleNamespace:
    quiet = SimpleNamespace(latest=lambda: None, stats=LinkStats())
    return SimpleNamespace(clock=SimpleNamespace(now_s=lambda: now_s), pose=quiet, arm=quiet, spool=quiet,
                           flight=SimpleNamespace(telemetry=lambda: tel, stats=LinkStats()))


def test_status_shows_a_dead_link_by_its_age_though_its_last_sample_looks_healthy():
    limit_s = CFG.safety.link_lost_s
    dead = daemon_module._devices(idle_ports(100.0, telemetry_received_at(100.0 - 4.0 * limit_s)), CFG)["autopilot"]
    assert dead["connected"] is False and dead["age_s"] == 4.0 * limit_s and dead["health_ok"]
    alive = daemon_module._devices(idle_ports(100.0, telemetry_received_at(100.0 - 0.5)), CFG)["autopilot"]
    assert alive["connected"] is True and alive["age_s"] == 0.5


def test_only_a_preflight_refusal_is_called_a_refusal():
    from companion.app.daemon import flight_failure
    from companion.errors import PreflightError

    assert flight_failure(PreflightError(["COM_OF_LOSS_T = 0"]), flew=False).startswith("refused: preflight failed")
    assert flight_failure(DeviceError("arm bus lost"), flew=True) == "failed in flight: arm bus lost"
    assert flight_failure(DeviceError("no autopilot"), flew=False) == "failed before take-off: no autopilot"
