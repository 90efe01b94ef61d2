"""The ArmActuator contract: every implementation passes the same checks.

An implementation registers itself with a *rig factory*: a zero-argument callable returning an
async context manager that yields an :class:`ArmRig` (the port, started, plus a view of the
truth it drives) and tears everything down afterwards. A test module then runs, with
``run_check`` from ``tests.contract.runner``::

    @pytest.mark.parametrize("check", ARM_CHECKS, ids=lambda c: c.__name__)
    def test_arm_contract(check):
        run_check(check, my_rig_factory)

What the contract fixes (ports.ArmActuator says why):
* ``latest()`` is a JointState with finite (2,) arrays, non-decreasing ``t_s``, equal to the true
  joint angles of a recent moment (within ``4 × SAMPLE_AGE_S``) to the encoder's resolution;
* a goal in the configured mode moves the joints its way; goals are clamped in software to
  ``joints.current_limit_a`` and to the joint limits before they reach the servos;
* a goal in the other mode, a NaN or ±inf, or a wrong shape raises ValueError (InputRejected),
  counts in ``stats.rejected`` and does not reach the servos;
* ``close()`` leaves the joints in position mode holding their present angle (a limp arm would
  drop) — also once the bus has been silent for longer than any watchdog — is idempotent, and
  after it ``submit()`` does not reach the servos (and does not raise).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Awaitable, Callable

import numpy as np

from companion.config import JointsConfig
from companion.ports import ArmActuator
from companion.types import JointCommand, JointMode, JointState

COUNT_RAD = 2.0 * math.pi / 4096.0  # XM430 resolution [SRC]
SAMPLE_AGE_S = 0.05  # the newest state may be this old when it is compared with the truth
POSITION_TOLERANCE_RAD = 0.1  # a held goal under the arm's own weight [ASM]


@dataclass
class ArmRig:
    arm: ArmActuator
    joints: JointsConfig
    truth: Callable[[], JointState]  # the true joint state
    applied_goal: Callable[[], tuple[JointMode, np.ndarray] | None]  # what the servos were last told
    advance: Callable[[float], Awaitable[None]]  # let this much device time pass


def _mode(rig: ArmRig) -> JointMode:
    return JointMode.CURRENT if rig.joints.mode == "current" else JointMode.POSITION


def _command(mode: JointMode, value) -> JointCommand:
    v = np.asarray(value, dtype=float)
    return JointCommand(mode, goal_current_a=v) if mode is JointMode.CURRENT else JointCommand(mode, goal_alpha_rad=v)


async def _hold_goal(rig: ArmRig, value, duration_s: float, period_s: float = 0.005) -> None:
    """Submit the same goal every ``period_s`` for ``duration_s`` (the application's loop)."""
    mode = _mode(rig)
    for _ in range(max(1, int(duration_s / period_s))):
        rig.arm.submit(_command(mode, value))
        await rig.advance(period_s)


def _limits(rig: ArmRig) -> np.ndarray:
    return np.array([rig.joints.alpha1_limits_rad, rig.joints.alpha2_limits_rad])


def _between(alpha_rad: np.ndarray, a: JointState, b: JointState) -> bool:
    lo = np.minimum(a.alpha_rad, b.alpha_rad) - 2.0 * COUNT_RAD
    hi = np.maximum(a.alpha_rad, b.alpha_rad) + 2.0 * COUNT_RAD
    return bool(np.all((lo <= alpha_rad) & (alpha_rad <= hi)))


async def check_state_tracks_truth(rig: ArmRig) -> None:
    """Each reported state is the true state of a recent moment: it lies between two consecutive
    samples of the truth (taken every ``step_s`` or so) of the last ``4 × SAMPLE_AGE_S``."""
    step_s = 0.005
    history = [rig.truth()]
    stamps = []
    await rig.advance(0.05)
    for _ in range(40):
        history = (history + [rig.truth()])[-int(4 * SAMPLE_AGE_S / step_s):]
        s = rig.arm.latest()
        assert isinstance(s, JointState)
        for name in ("alpha_rad", "dalpha_rad_s", "current_a"):
            value = getattr(s, name)
            assert np.shape(value) == (2,) and np.all(np.isfinite(value)), name
        assert any(_between(s.alpha_rad, a, b) for a, b in zip(history, history[1:])), (
            s.alpha_rad, [h.alpha_rad for h in history[-3:]])
        stamps.append(s.t_s)
        await rig.advance(step_s)
    assert all(b >= a for a, b in zip(stamps, stamps[1:]))


async def check_goal_moves_joints(rig: ArmRig) -> None:
    start = rig.truth().alpha_rad.copy()
    if _mode(rig) is JointMode.CURRENT:
        await _hold_goal(rig, [0.6, -0.3], 0.3)
        passive = rig.truth().alpha_rad
        assert passive[0] > start[0] + 0.02, (start, passive)
    else:
        lo, hi = _limits(rig).T
        goal = np.clip(start + np.array([0.3, -0.2]), lo + 0.05, hi - 0.05)
        await _hold_goal(rig, goal, 1.0)
        # there, up to the gravity droop of a proportional servo (≈ 0.05 rad at the default gain)
        assert np.all(np.abs(rig.truth().alpha_rad - goal) < POSITION_TOLERANCE_RAD), (rig.truth().alpha_rad, goal)


async def check_goals_clamped(rig: ArmRig) -> None:
    mode = _mode(rig)
    if mode is JointMode.CURRENT:
        await _hold_goal(rig, [50.0, -50.0], 0.03)
        applied_mode, value = rig.applied_goal()
        assert applied_mode is JointMode.CURRENT
        assert np.all(np.abs(value) <= rig.joints.current_limit_a + 0.003), value
    else:
        lo, hi = _limits(rig).T
        await _hold_goal(rig, hi + 1.0, 0.03)
        applied_mode, value = rig.applied_goal()
        assert applied_mode is JointMode.POSITION
        assert np.all(value <= hi + COUNT_RAD), (value, hi)


async def check_rejects_bad_goals(rig: ArmRig) -> None:
    await _hold_goal(rig, [0.0, 0.0] if _mode(rig) is JointMode.CURRENT else rig.truth().alpha_rad, 0.03)
    before = rig.applied_goal()
    rejected = rig.arm.stats.rejected
    other = JointMode.POSITION if _mode(rig) is JointMode.CURRENT else JointMode.CURRENT
    bad = [_command(_mode(rig), [math.nan, 0.0]), _command(_mode(rig), [math.inf, 0.0]),
           _command(_mode(rig), [0.1, 0.2, 0.3]), _command(other, [0.1, 0.1])]
    for command in bad:
        try:
            rig.arm.submit(command)
        except ValueError:
            pass
        else:
            raise AssertionError(f"accepted {command}")
    await rig.advance(0.05)
    assert rig.arm.stats.rejected >= rejected + len(bad)
    after = rig.applied_goal()
    assert after[0] is before[0] and np.allclose(after[1], before[1], atol=0.01)


async def check_close_holds_position(rig: ArmRig) -> None:
    if _mode(rig) is JointMode.CURRENT:
        await _hold_goal(rig, [0.3, 0.0], 0.1)
    await rig.arm.close()
    await rig.arm.close()
    await rig.advance(SAMPLE_AGE_S)  # the last packets may still be on their way
    mode, value = rig.applied_goal()
    assert mode is JointMode.POSITION
    held = rig.truth().alpha_rad.copy()
    assert np.all(np.abs(value - held) < POSITION_TOLERANCE_RAD), (value, held)
    rig.arm.submit(_command(_mode(rig), [0.5, 0.5]))  # after close: must not reach the servos
    await rig.advance(0.3)  # past any bus watchdog: the joints still hold
    assert np.all(np.abs(rig.truth().alpha_rad - held) < POSITION_TOLERANCE_RAD), (rig.truth().alpha_rad, held)


ARM_CHECKS = (check_state_tracks_truth, check_goal_moves_joints, check_goals_clamped, check_rejects_bad_goals,
              check_close_holds_position)
