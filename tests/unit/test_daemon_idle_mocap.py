"""While idle the daemon keeps PX4's estimator warm with mocap: through the same gate as in flight,
so a glitch frame never reaches the autopilot, and the gate's counts show in `status`."""

import asyncio
from types import SimpleNamespace

import numpy as np

from companion.config import load_vehicle
from companion.app.daemon import Daemon, _estimator, format_status
from companion.core.flight_core import FlightCore
from companion.types import PoseSample

FRAME_S = 0.02  # one frame per idle tick (50 Hz)
ON_THE_FLOOR_M = np.array([0.0, 0.0, 0.05])
LEVEL = np.array([1.0, 0.0, 0.0, 0.0])


class RecordingLink:
    def __init__(self):
        self.sent: list[PoseSample] = []

    def telemetry(self):
        return None

    async def send_mocap(self, pose):
        self.sent.append(pose)


class Stream:
    def __init__(self):
        self.pose: PoseSample | None = None

    def latest(self):
        return self.pose


def test_idle_forwards_only_frames_the_gate_accepts_and_status_counts_the_rest(tmp_path):
    cfg = load_vehicle()
    daemon = Daemon(cfg, backend="sim", socket_path=tmp_path / "s.sock", runs_dir=tmp_path, scene_mission=None)
    link, stream = RecordingLink(), Stream()
    no_device = SimpleNamespace(latest=lambda: None, fault=None)
    ports = SimpleNamespace(pose=stream, flight=link, arm=no_device, spool=no_device)
    daemon.idle = SimpleNamespace(ports=ports, core=FlightCore(cfg, None))
    glitch_frame = 30

    # on absolute deadlines a wake-up is never early, but up to a millisecond late: a late tick then
    # an on-time one come less than a period apart
    jitter_s = np.random.default_rng(5).uniform(0.0, 0.0009, 60)

    async def scenario():
        for n in range(60):
            t_s = n * FRAME_S + jitter_s[n]
            pos = ON_THE_FLOOR_M + (np.array([2.0, 0.0, 0.0]) if n == glitch_frame else 0.0)
            stream.pose = PoseSample(t_s=t_s, pos_enu_m=pos, q_wxyz=LEVEL, frame_number=n)
            await daemon._idle_tick(t_s, 0)  # k + 1 = 1: never a preflight tick

    asyncio.run(scenario())
    sent_frames = [p.frame_number for p in link.sent]
    assert glitch_frame not in sent_frames
    assert sent_frames == [n for n in range(60) if n != glitch_frame]  # every other frame: 50 Hz to PX4
    assert max(abs(p.pos_enu_m[0]) for p in link.sent) == 0.0
    status = _estimator(daemon.idle.core)
    assert status["mocap_gate"]["rejected"] == 1 and status["mocap_gate"]["accepted"] == 59
    assert abs(status["pos_enu_m"][0]) < 0.01
    line = format_status({"daemon": {"pid": 1, "backend": "sim", "state": "idle", "uptime_s": 1.0}, "mission": None,
                          "takeover": False, "step": "idle", "failsafe": None, "loop": None, "devices": None,
                          "estimator": status, "preflight": None, "last_run": None})
    assert "mocap gate 59 accepted · 1 rejected · 0 tracks lost" in line
