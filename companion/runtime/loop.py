"""The fixed-rate loop: absolute deadlines on an injected clock, overruns counted.

Tick k is due at ``t0 + k / rate_hz``. After a tick the loop sleeps until the next deadline; if
that deadline has already passed, the tick overran: it is counted, and the loop runs at once the
tick of the newest deadline passed, skipping (and counting) any older ones instead of running
late ticks back to back (a late controller must not try to catch up with stale inputs). A tick
that ends just past the next deadline so costs one late tick, not a whole period of silence.
With the simulator's lockstep clock the deadlines are virtual and the world advances to each
one, so a mission runs as fast as the CPU allows and is the same for the same seed.
"""

from __future__ import annotations

import asyncio
import math
import time
from dataclasses import dataclass
from typing import Awaitable, Callable

from companion.ports import Clock


class WallClock:
    """Monotonic wall-clock time; the clock of the emulated and hardware backends."""

    def __init__(self) -> None:
        self._origin = time.monotonic()

    def now_s(self) -> float:
        return time.monotonic() - self._origin

    async def sleep_until(self, deadline_s: float) -> None:
        delay = deadline_s - self.now_s()
        if delay > 0:
            await asyncio.sleep(delay)
        else:
            await asyncio.sleep(0)


@dataclass
class LoopStats:
    rate_hz: float
    ticks: int = 0
    overruns: int = 0
    skipped_deadlines: int = 0
    max_lateness_s: float = 0.0
    last_tick_s: float = math.nan

    def as_dict(self) -> dict:
        return {"rate_hz": self.rate_hz, "ticks": self.ticks, "overruns": self.overruns,
                "skipped_deadlines": self.skipped_deadlines, "max_lateness_s": self.max_lateness_s}


Tick = Callable[[float, int], Awaitable[bool]]


class FixedRateLoop:
    """Runs ``tick(t_s, k)`` at ``rate_hz`` until it returns False or :meth:`stop` is called."""

    def __init__(self, clock: Clock, rate_hz: float, tick: Tick):
        if not (math.isfinite(rate_hz) and rate_hz > 0):
            raise ValueError(f"loop rate_hz = {rate_hz!r}: must be a positive finite number")
        self.clock = clock
        self.period_s = 1.0 / rate_hz
        self.tick = tick
        self.stats = LoopStats(rate_hz=rate_hz)
        self._stopping = False

    def stop(self) -> None:
        self._stopping = True

    async def run(self) -> LoopStats:
        t0 = self.clock.now_s()
        k = 0
        while not self._stopping:
            deadline = t0 + k * self.period_s
            now = self.clock.now_s()
            self.stats.max_lateness_s = max(self.stats.max_lateness_s, now - deadline)
            self.stats.last_tick_s = now
            keep_going = await self.tick(now, k)
            self.stats.ticks += 1
            if not keep_going:
                break
            k += 1
            after = self.clock.now_s()
            next_deadline = t0 + k * self.period_s
            if after > next_deadline:
                self.stats.overruns += 1
                # never behind k: rounding can put a time just past deadline k back before it
                newest_passed = max(k, math.floor((after - t0) / self.period_s))
                self.stats.skipped_deadlines += newest_passed - k
                k = newest_passed
            await self.clock.sleep_until(t0 + k * self.period_s)
        return self.stats
