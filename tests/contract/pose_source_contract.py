"""The PoseSource contract: what every implementation (sim devices, NatNet client + emulator) does.

Use it by subclassing :class:`PoseSourceContract` in a ``Test…`` class that provides a
``rig_factory`` fixture returning a :data:`RigFactory`::

    class TestSimPoseSource(PoseSourceContract):
        @pytest.fixture
        def rig_factory(self):
            return make_sim_rig

The factory builds the source (not started) and whatever feeds it, with the body *not yet
tracked*: ``begin_tracking()`` makes the feeding side produce tracked frames from then on, and
``advance(duration_s)`` lets that much source time pass (a wall-clock sleep for a network source,
stepping the world for a lockstep one).
"""

from __future__ import annotations

import asyncio
from dataclasses import dataclass
from typing import Awaitable, Callable

import numpy as np

from companion.ports import LinkStats, PoseSource
from companion.types import PoseSample

FRAME_PERIOD_S = 1.0 / 120.0  # SRC: the paper's 120 fps
SCENARIO_TIMEOUT_S = 4.0
FIRST_SAMPLE_WITHIN_FRAMES = 240  # 2 s of frames for connection set-up and the first tracked frame


@dataclass
class PoseSourceRig:
    source: PoseSource
    begin_tracking: Callable[[], None]
    advance: Callable[[float], Awaitable[None]]
    close: Callable[[], Awaitable[None]]  # tears down everything but the source


RigFactory = Callable[[], Awaitable[PoseSourceRig]]


def run_with_rig(factory: RigFactory, scenario: Callable[[PoseSourceRig], Awaitable[None]]) -> None:
    """Build a rig, run ``scenario`` against it within the timeout, and always tear both down."""

    async def main() -> None:
        rig = await factory()
        try:
            await asyncio.wait_for(scenario(rig), SCENARIO_TIMEOUT_S)
        finally:
            await rig.source.close()
            await rig.close()

    asyncio.run(main())


async def wait_for_sample(rig: PoseSourceRig) -> PoseSample:
    for _ in range(FIRST_SAMPLE_WITHIN_FRAMES):
        sample = rig.source.latest()
        if sample is not None:
            return sample
        await rig.advance(FRAME_PERIOD_S)
    raise AssertionError(f"no PoseSample within {FIRST_SAMPLE_WITHIN_FRAMES} frame periods of tracking")


async def distinct_samples(rig: PoseSourceRig, n_periods: int) -> list[PoseSample]:
    """The distinct samples seen while polling ``latest()`` at twice the frame rate."""
    seen: list[PoseSample] = []
    for _ in range(2 * n_periods):
        sample = rig.source.latest()
        if sample is not None and (not seen or sample is not seen[-1]):
            seen.append(sample)
        await rig.advance(FRAME_PERIOD_S / 2)
    return seen


def counters(stats: LinkStats) -> tuple[int, int, int]:
    return stats.received, stats.dropped, stats.rejected


class PoseSourceContract:
    """The tests; a subclass supplies the ``rig_factory`` fixture."""

    def test_satisfies_the_protocol(self, rig_factory: RigFactory):
        async def scenario(rig: PoseSourceRig) -> None:
            assert isinstance(rig.source, PoseSource)
            assert isinstance(rig.source.stats, LinkStats)
            assert counters(rig.source.stats) == (0, 0, 0)
            assert rig.source.latest() is None

        run_with_rig(rig_factory, scenario)

    def test_latest_is_none_until_the_first_tracked_frame(self, rig_factory: RigFactory):
        async def scenario(rig: PoseSourceRig) -> None:
            await rig.source.start()
            for _ in range(12):
                await rig.advance(FRAME_PERIOD_S)
                assert rig.source.latest() is None
            rig.begin_tracking()
            sample = await wait_for_sample(rig)
            assert isinstance(sample, PoseSample) and sample.tracking_valid

        run_with_rig(rig_factory, scenario)

    def test_samples_are_finite_unit_and_in_time_order(self, rig_factory: RigFactory):
        async def scenario(rig: PoseSourceRig) -> None:
            await rig.source.start()
            rig.begin_tracking()
            await wait_for_sample(rig)
            samples = await distinct_samples(rig, 30)
            assert len(samples) >= 5
            for sample in samples:
                assert sample.pos_enu_m.shape == (3,) and np.all(np.isfinite(sample.pos_enu_m))
                assert sample.q_wxyz.shape == (4,) and np.all(np.isfinite(sample.q_wxyz))
                assert abs(np.linalg.norm(sample.q_wxyz) - 1.0) < 1e-6
                assert sample.tracking_valid and np.isfinite(sample.latency_s) and sample.latency_s >= 0.0
            times = [s.t_s for s in samples]
            numbers = [s.frame_number for s in samples]
            assert all(b > a for a, b in zip(times, times[1:])), times
            assert all(b > a for a, b in zip(numbers, numbers[1:])), numbers

        run_with_rig(rig_factory, scenario)

    def test_stats_count_what_arrives(self, rig_factory: RigFactory):
        async def scenario(rig: PoseSourceRig) -> None:
            await rig.source.start()
            rig.begin_tracking()
            await wait_for_sample(rig)
            first = counters(rig.source.stats)
            samples = await distinct_samples(rig, 24)
            second = counters(rig.source.stats)
            assert all(isinstance(c, int) and c >= 0 for c in first + second)
            assert all(b >= a for a, b in zip(first, second))  # counters never go down
            assert second[0] - first[0] >= len(samples) - 1 >= 1  # every new sample was received
            assert second[2] == 0  # a clean stream has nothing to reject

        run_with_rig(rig_factory, scenario)

    def test_close_is_idempotent_and_reads_stay_safe(self, rig_factory: RigFactory):
        async def scenario(rig: PoseSourceRig) -> None:
            await rig.source.start()
            rig.begin_tracking()
            await wait_for_sample(rig)
            before = rig.source.latest()
            await rig.source.close()
            await rig.source.close()
            after = rig.source.latest()
            # after close a read returns None or the newest sample taken while open (frames may still have
            # arrived during close), never anything else
            assert after is None or (isinstance(after, PoseSample) and after.tracking_valid
                                     and after.t_s >= before.t_s and after.frame_number >= before.frame_number)
            counts = counters(rig.source.stats)
            await rig.advance(12 * FRAME_PERIOD_S)  # the feed goes on streaming tracked frames
            assert rig.source.latest() is after  # ... which a closed source no longer takes
            assert isinstance(rig.source.stats, LinkStats) and counters(rig.source.stats) == counts

        run_with_rig(rig_factory, scenario)

    def test_close_without_start_is_safe(self, rig_factory: RigFactory):
        async def scenario(rig: PoseSourceRig) -> None:
            await rig.source.close()
            await rig.source.close()
            assert rig.source.latest() is None

        run_with_rig(rig_factory, scenario)
