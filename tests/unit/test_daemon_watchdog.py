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
