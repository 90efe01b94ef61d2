"""The fixed-rate loop keeps absolute deadlines and counts overruns."""

import asyncio

import pytest

from companion.runtime.loop import FixedRateLoop


class StepClock:
    """A virtual clock whose ticks can take virtual time, to provoke overruns."""

    def __init__(self):
        self.t = 0.0
        self.sleeps = []

    def now_s(self):
        return self.t

    async def sleep_until(self, deadline_s):
        self.sleeps.append(deadline_s)
        self.t = max(self.t, deadline_s)


def run(loop):
    return asyncio.run(loop.run())


def test_deadlines_are_absolute_multiples_of_the_period():
    clock = StepClock()
    seen = []

    async def tick(t, k):
        seen.append((t, k))
        clock.t += 0.001  # work shorter than the period never shifts later deadlines
        return k < 9

    stats = run(FixedRateLoop(clock, 200.0, tick))
    assert stats.ticks == 10 and stats.overruns == 0
    assert clock.sleeps == pytest.approx([0.005 * k for k in range(1, 10)])
    assert [k for _, k in seen] == list(range(10))


def test_overrun_runs_the_newest_passed_deadline_at_once_and_skips_the_older_ones():
    clock = StepClock()
    ticks = []

    async def tick(t, k):
        ticks.append((round(t, 6), k))
        if k == 3:
            clock.t += 0.012  # this tick takes 2.4 periods: deadlines 4 (0.020) and 5 (0.025) pass
        return k < 8

    stats = run(FixedRateLoop(clock, 200.0, tick))
    assert stats.overruns == 1 and stats.skipped_deadlines == 1
    assert [k for _, k in ticks] == [0, 1, 2, 3, 5, 6, 7, 8]  # 4 is never replayed
    assert ticks[4] == (0.027, 5)  # 5 runs late, at once, on fresh inputs
    assert ticks[5] == (0.030, 6)  # then the loop is back on the original grid


def test_a_tick_ending_just_past_the_next_deadline_costs_no_tick():
    clock = StepClock()
    ticks = []

    async def tick(t, k):
        ticks.append(k)
        if k == 2:
            clock.t += 0.0051  # a hair longer than the period
        return k < 6

    stats = run(FixedRateLoop(clock, 200.0, tick))
    assert stats.overruns == 1 and stats.skipped_deadlines == 0
    assert ticks == list(range(7))


def test_stop_ends_the_loop():
    clock = StepClock()

    async def tick(t, k):
        if k == 4:
            loop.stop()
        return True

    loop = FixedRateLoop(clock, 100.0, tick)
    assert run(loop).ticks == 5


def test_rate_must_be_positive_and_finite():
    with pytest.raises(ValueError, match="rate_hz"):
        FixedRateLoop(StepClock(), float("nan"), None)


def test_a_tick_ending_a_rounding_error_past_the_next_deadline_is_never_replayed():
    # found by search: (after - t0) / period rounds down to 3332 although after > t0 + 3333 period
    t0, after = 15.100975378386005, 31.765975378386006
    clock = StepClock()
    clock.t = t0
    ticks = []

    async def tick(t, k):
        ticks.append(k)
        if k == 3332:
            clock.t = after
        return k < 3334

    stats = run(FixedRateLoop(clock, 200.0, tick))
    assert ticks[-3:] == [3332, 3333, 3334] and stats.skipped_deadlines == 0
