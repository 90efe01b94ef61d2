"""Every test runs against a fresh machine's site: an empty site file, whatever the test host
has in /etc/aerograsp, so that no test reaches a device or a host a lab configured."""

from __future__ import annotations

import pytest

from companion.config import SITE_ENV


@pytest.fixture(autouse=True, scope="session")
def empty_site_file(tmp_path_factory):
    site = tmp_path_factory.mktemp("site") / "site.toml"
    site.write_text("", encoding="utf-8")
    with pytest.MonkeyPatch.context() as patch:
        patch.setenv(SITE_ENV, str(site))  # inherited by every process a test starts
        yield site


# Tests that run on the wall clock (emulators, daemons, real-time loops, the scorecard) or time a
# process from outside: the test command runs them after the others, alone on the machine, since
# another test's load beside them is what makes a servo answer late or a tick miss its period.
# The rest fly in lockstep or compute, and run on every core (pytest-xdist) first.
WALL_CLOCK_FILES = frozenset({
    "contract/test_sim_devices.py",
    "integration/test_daemon.py", "integration/test_live_view.py", "integration/test_scorecard.py",
    "unit/test_control_socket.py", "unit/test_daemon_exit.py", "unit/test_daemon_idle_mocap.py",
    "unit/test_daemon_watchdog.py", "unit/test_loop.py", "unit/test_mavsdk_health.py", "unit/test_px4_emulator.py",
    "unit/test_sdnotify.py",
})


def pytest_collection_modifyitems(config, items):
    tests = config.rootpath / "tests"
    for item in items:
        relative = item.path.relative_to(tests).as_posix()
        if relative.startswith("emulated/") or relative in WALL_CLOCK_FILES:
            item.add_marker(pytest.mark.wall_clock)
