"""The emulated backend: ``aerograsp emulate`` in its own process.

``aerograsp emulate --endpoints-json F`` writes the endpoints, each of which answers as the device
would: a PX4 HEARTBEAT on the MAVLink URL, NAT_SERVERINFO to a NatNet connect, both XM430s to a
ping on the U2D2 pty, the Jrk's variables on its pty; SIGTERM stops it cleanly. The probes are
``drivers/probe.py``'s, so ``aerograsp doctor`` is exercised on the way.
"""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from companion.config import SiteConfig, load_vehicle
from drivers import probe

pytestmark = pytest.mark.timeout(60)

CLI = [sys.executable, "-m", "companion.app.cli"]


def wait_for_file(path: Path, process: subprocess.Popen, within_s: float = 20.0) -> None:
    deadline = time.monotonic() + within_s
    while not path.exists():
        assert process.poll() is None, process.stderr.read().decode(errors="replace")
        assert time.monotonic() < deadline, f"no {path.name} within {within_s} s"
        time.sleep(0.05)


def test_emulate_writes_endpoints_that_answer_and_stops_on_sigterm(tmp_path):
    endpoints_path = tmp_path / "endpoints.json"
    process = subprocess.Popen(CLI + ["emulate", "--endpoints-json", str(endpoints_path), "--mission", "pick-and-place"],
                               stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        wait_for_file(endpoints_path, process)
        endpoints = json.loads(endpoints_path.read_text())
        assert set(endpoints) >= {"mavlink", "natnet", "dynamixel", "jrk", "encoder"}
        assert endpoints["mavlink"].startswith("udpout://127.0.0.1:")
        assert endpoints["natnet"]["host"] == "127.0.0.1" and endpoints["natnet"]["data_port"] == 1511
        assert Path(endpoints["encoder"]).exists()

        natnet = endpoints["natnet"]
        site = SiteConfig(mavlink=endpoints["mavlink"], natnet=f"127.0.0.1:{natnet['command_port']}",
                          natnet_local="127.0.0.1", dynamixel=endpoints["dynamixel"], jrk=endpoints["jrk"])
        reports = probe.probe_all(load_vehicle(), site, detailed=True, timeout_s=3.0)
        autopilot, mocap, arm, spool = (reports[k] for k in ("autopilot", "natnet", "dynamixel", "jrk"))

        assert autopilot.found and autopilot.details["autopilot"] == probe.MAV_AUTOPILOT_PX4
        assert autopilot.details["firmware"] == "1.15.4"  # AUTOPILOT_VERSION of the emulated PX4
        assert autopilot.details["rates_hz"]["HEARTBEAT"] >= 0.5
        assert autopilot.details["parameters"]["EKF2_HGT_REF"] == 3.0  # an INT32 decoded bytewise

        assert mocap.found and mocap.details["app"] == "Motive" and mocap.details["rigid_bodies"] == {"uam": 1}
        assert 100.0 <= mocap.details["frame_rate_hz"] <= 130.0  # 120 fps stream

        assert arm.found  # no USB here, but both servos answer on the pty
        assert [p.what for p in arm.problems] == ["no U2D2 (USB 0403:6014) in sysfs"]
        for dxl_id in (1, 2):
            servo = arm.details[f"servo_{dxl_id}"]
            assert servo["model_number"] == probe.XM430_W210_MODEL and servo["firmware"] >= probe.MIN_WATCHDOG_FIRMWARE
            assert servo["operating_mode"] == 3 and servo["temperature_c"] > 0  # holding the start pose

        assert spool.found and spool.details["input_mode"] == 0 and spool.details["feedback_mode"] == 0
        assert spool.details["vin_v"] == pytest.approx(7.4, abs=0.5)  # a 2S pack
        assert len(spool.problems) == 1 and "in sysfs" in spool.problems[0].what  # only: no USB
    finally:
        process.send_signal(signal.SIGTERM)
        assert process.wait(timeout=10) == 0
    assert not Path(endpoints["encoder"]).exists()  # the FIFOs are removed on the way out
