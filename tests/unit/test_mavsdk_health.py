"""MAVSDK hands out an all-false Health before the autopilot's first SYS_STATUS: that is no
report, and preflight must wait for a real one instead of listing every sensor as failed."""

from mavsdk.plugins.telemetry import Health

from companion.config import load_vehicle
from companion.runtime.loop import WallClock
from drivers.mavsdk_link import MavsdkLink


def test_an_all_false_health_is_not_taken_as_a_report():
    link = MavsdkLink(load_vehicle(), WallClock(), "udpin://127.0.0.1:14540")
    link._on_health(Health(False, False, False, False, False, False, False), None)
    assert link._health is None
    reported = Health(True, True, False, True, False, False, True)  # indoors: no magnetometer, no GNSS
    link._on_health(reported, None)
    assert link._health is reported
