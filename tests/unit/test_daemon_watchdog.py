"""The systemd watchdog is kicked from the control loop's progress: a stalled loop stops the kicks."""

import asyncio
from types import SimpleNamespace

from companion.config import load_vehicle
from companion.app.daemon import Daemon


class CountingNotifier:
    watchdog_period_s = 0.2  # WatchdogSec = 0.2 s: the daemon checks every 0.05 s

    def __init__(self):
        self.kicks = 0

    def watchdog(self):
        self.kicks += 1
        return True


def test_kicks_stop_while_the_loop_is_stalled_and_resume_when_it_ticks(tmp_path):
    notifier = CountingNotifier()
    daemon = Daemon(load_vehicle(), backend="sim", socket_path=tmp_path / "s.sock", runs_dir=tmp_path,
                    scene_mission=None, notifier=notifier)
    stats = SimpleNamespace(ticks=0)
    daemon.idle = SimpleNamespace(loop=SimpleNamespace(stats=stats))  # the idle loop's counters

    async def scenario():
        heartbeat = asyncio.create_task(daemon._heartbeat())
        for _ in range(10):  # ticking: one kick per check
            stats.ticks += 10
            await asyncio.sleep(0.05)
        ticking = notifier.kicks
        await asyncio.sleep(0.5)  # stalled: ticks frozen (the event loop itself keeps running)
        stalled = notifier.kicks - ticking
        for _ in range(4):
            stats.ticks += 10
            await asyncio.sleep(0.05)
        heartbeat.cancel()
        return ticking, stalled, notifier.kicks - ticking - stalled

    ticking, stalled, resumed = asyncio.run(scenario())
    assert ticking >= 7
    assert stalled <= 1  # at most the check that still saw the last ticks
    assert resumed >= 2
