"""The SpoolMotor contract: every implementation passes the same checks.

Register an implementation with a zero-argument *rig factory* returning an async context
manager that yields a :class:`SpoolRig` (the port, started, plus the truth it drives), and run
each check with ``run_check`` from ``tests.contract.runner``::

    @pytest.mark.parametrize("check", SPOOL_CHECKS, ids=lambda c: c.__name__)
    def test_spool_contract(check):
        run_check(check, my_rig_factory)

What the contract fixes (ports.SpoolMotor says why):
* ``latest()`` is a SpoolState: finite current and supply, duty within [−1, 1], angle finite
  with an encoder and NaN without, ``t_s`` non-decreasing;
* ``set_duty(d)`` drives the motor at d (to the controller's duty resolution, 1/600 on a Jrk):
  positive winds the line in; ``stop_motor()`` stops it promptly;
* a NaN, ±inf or |d| > 1 raises ValueError (InputRejected), counts in ``stats.rejected`` and
  leaves the motor as it was;
* ``close()`` stops the motor, always, and is idempotent.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Awaitable, Callable

from companion.ports import SpoolMotor
from companion.types import SpoolState

DUTY_RESOLUTION = 1.0 / 600.0  # Jrk G2 [SRC]
RESPONSE_S = 0.2  # a command reaches the motor, and the state shows it, within this (wall clock, loaded CI)


@dataclass
class SpoolRig:
    spool: SpoolMotor
    truth: Callable[[], SpoolState]  # the motor and spool as they are
    applied_duty: Callable[[], float]  # what the motor is driven at
    has_encoder: bool
    advance: Callable[[float], Awaitable[None]]


async def _drive(rig: SpoolRig, duty: float, duration_s: float, period_s: float = 0.005) -> None:
    for _ in range(max(1, int(duration_s / period_s))):
        rig.spool.set_duty(duty)
        await rig.advance(period_s)


async def _within(rig: SpoolRig, condition: Callable[[], bool], limit_s: float = RESPONSE_S, step_s: float = 0.005) -> None:
    for _ in range(int(limit_s / step_s)):
        if condition():
            return
        await rig.advance(step_s)
    assert condition(), f"not within {limit_s} s"


async def check_state_is_sane(rig: SpoolRig) -> None:
    await rig.advance(0.05)
    stamps = []
    for _ in range(10):
        s = rig.spool.latest()
        assert isinstance(s, SpoolState)
        assert math.isfinite(s.current_a) and math.isfinite(s.supply_v) and s.supply_v > 0.0
        assert -1.0 <= s.duty <= 1.0
        assert math.isfinite(s.spool_angle_rad) == rig.has_encoder
        stamps.append(s.t_s)
        await rig.advance(0.01)
    assert all(b >= a for a, b in zip(stamps, stamps[1:]))
    assert rig.applied_duty() == 0.0


async def check_duty_winds_in(rig: SpoolRig) -> None:
    before = rig.truth().spool_angle_rad
    await _drive(rig, 0.5, 0.25)
    assert abs(rig.applied_duty() - 0.5) <= DUTY_RESOLUTION
    assert abs(rig.spool.latest().duty - 0.5) <= DUTY_RESOLUTION
    assert rig.truth().spool_angle_rad > before + 0.05
    if rig.has_encoder:
        assert rig.spool.latest().spool_angle_rad > 0.05
    await _drive(rig, -0.5, 0.1)
    assert abs(rig.applied_duty() + 0.5) <= DUTY_RESOLUTION


async def check_stop_motor(rig: SpoolRig) -> None:
    await _drive(rig, 0.4, 0.1)
    rig.spool.stop_motor()
    await _within(rig, lambda: rig.applied_duty() == 0.0 and rig.spool.latest().duty == 0.0)


async def check_rejects_bad_duty(rig: SpoolRig) -> None:
    await _drive(rig, 0.3, 0.05)
    rejected = rig.spool.stats.rejected
    for duty in (math.nan, math.inf, -math.inf, 1.5, -1.01):
        try:
            rig.spool.set_duty(duty)
        except ValueError:
            pass
        else:
            raise AssertionError(f"accepted duty {duty}")
    await rig.advance(0.05)
    assert rig.spool.stats.rejected >= rejected + 5
    assert abs(rig.applied_duty() - 0.3) <= DUTY_RESOLUTION


async def check_close_stops(rig: SpoolRig) -> None:
    await _drive(rig, 0.5, 0.05)
    await rig.spool.close()
    await rig.spool.close()
    await _within(rig, lambda: rig.applied_duty() == 0.0)


SPOOL_CHECKS = (check_state_is_sane, check_duty_winds_in, check_stop_motor, check_rejects_bad_duty, check_close_stops)
