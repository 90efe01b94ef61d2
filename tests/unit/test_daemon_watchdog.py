"""The systemd watchdog is kicked from the control loop's progress: a stalled loop stops the kicks."""

from companion.app.daemon import TRANSITION_GRACE_S, WatchdogGate

CHECK_S = 0.05  # WatchdogSec = 0.2 s: the daemon checks every 0.05 s


def test_kicks_stop_while_the_loop_is_stalled_and_resume_when_it_ticks():
    gate = WatchdogGate()
    t, ticks, kicks = 0.0, 0, []
    for phase, checks, ticks_per_check in (("ticking", 10, 10), ("stalled", 10, 0), ("resumed", 4, 10)):
        for _ in range(checks):
            ticks += ticks_per_check
            kicks.append((phase, gate.kick(t, ticks, busy_since_s=None)))
            t += CHECK_S
    by_phase = {phase: [k for p, k in kicks if p == phase] for phase in ("ticking", "stalled", "resumed")}
    assert all(by_phase["ticking"]) and all(by_phase["resumed"])
    assert not any(by_phase["stalled"])


def test_a_device_hand_over_is_kept_alive_for_the_grace_period_only():
    gate = WatchdogGate()
    assert gate.kick(0.0, 5, busy_since_s=None)  # first check: the loop ticked
    busy_since = 1.0
    assert gate.kick(busy_since + 0.1, 5, busy_since)  # no tick, but handing over
    assert gate.kick(busy_since + TRANSITION_GRACE_S - 0.01, 5, busy_since)
    assert not gate.kick(busy_since + TRANSITION_GRACE_S, 5, busy_since)  # a hand-over that hangs is a stall


def test_the_heartbeat_counts_the_ticks_of_every_loop_the_daemon_has_run(tmp_path):
    """Ticks of loops that have ended, of the idle monitor and of the flight under way all count."""
    from types import SimpleNamespace

    from companion.app.daemon import Daemon
    from companion.config import load_vehicle

    daemon = Daemon(load_vehicle(), backend="sim", socket_path=tmp_path / "s.sock", runs_dir=tmp_path, scene_mission=None)
    daemon._ticks_before = 100  # loops that ran before
    daemon.idle = SimpleNamespace(loop=SimpleNamespace(stats=SimpleNamespace(ticks=7)))
    assert daemon._ticks() == 107
    session = SimpleNamespace(loop=SimpleNamespace(stats=SimpleNamespace(ticks=30)))
    daemon.idle, daemon.flight = None, SimpleNamespace(session=session)
    assert daemon._ticks() == 130
    daemon.flight = SimpleNamespace(session=None)  # a flight still opening its devices: no loop yet
    assert daemon._ticks() == 100
