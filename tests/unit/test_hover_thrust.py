"""Departure 4: the hover thrust estimated in flight from the IMU's vertical specific force."""

import numpy as np
import pytest

from companion.core.control.hover_thrust import GATE_SD, MAX_RELATIVE_ERROR, HoverThrustEstimator
from companion.frames import GRAVITY_M_S2

CONFIGURED = 0.354
DT = 0.005


def fly(est, true_hover, seconds, thrust_z=None, noise=1.0, seed=0, in_air=True):
    """A vehicle whose collective ``thrust_z`` (default: what the estimate says hovers) gives the
    specific force g·T/h_true, read with vibration-like noise."""
    rng = np.random.default_rng(seed)
    for _ in range(int(seconds / DT)):
        thrust = est.hover_thrust_norm if thrust_z is None else thrust_z
        measured = GRAVITY_M_S2 * thrust / true_hover + rng.normal(0.0, noise)
        est.update(DT, thrust, measured, in_air)
    return float(est.hover_thrust_norm)


@pytest.mark.parametrize("true_hover", [0.32, 0.354, 0.40])
def test_converges_to_the_vehicles_hover_thrust_in_seconds(true_hover):
    est = HoverThrustEstimator(CONFIGURED)
    assert fly(est, true_hover, 5.0) == pytest.approx(true_hover, rel=0.03)  # ±3σ of its own spread


def test_follows_a_grasped_payload_and_climbs_do_not_bias_it():
    est = HoverThrustEstimator(CONFIGURED)
    fly(est, 0.36, 5.0)
    # climbing at full collective: the specific force is larger, the model says why
    fly(est, 0.36, 1.0, thrust_z=0.6)
    assert float(est.hover_thrust_norm) == pytest.approx(0.36, rel=0.03)
    heavier = 0.36 * 3.09 / 2.89
    assert fly(est, heavier, 10.0) == pytest.approx(heavier, rel=0.03)


def test_nothing_is_learned_on_the_ground_or_from_an_outlier():
    est = HoverThrustEstimator(CONFIGURED)
    fly(est, 0.30, 3.0, in_air=False)
    assert float(est.hover_thrust_norm) == CONFIGURED
    fly(est, 0.354, 3.0)
    before = float(est.hover_thrust_norm)
    innovation_sd = np.sqrt((GRAVITY_M_S2 / before) ** 2 * float(est.variance) + 1.5 ** 2)
    est.update(DT, before, GRAVITY_M_S2 + 2 * GATE_SD * innovation_sd, True)  # a bump on the floor
    assert float(est.hover_thrust_norm) == pytest.approx(before, abs=1e-6)
    assert int(est.rejected) == 1


def test_the_estimate_stays_within_its_bound_of_the_configured_value():
    est = HoverThrustEstimator(CONFIGURED)
    assert fly(est, 0.9, 20.0) == pytest.approx(CONFIGURED * (1 + MAX_RELATIVE_ERROR))


def test_a_batch_of_vehicles_each_gets_its_own():
    est = HoverThrustEstimator(CONFIGURED, batch_shape=(3,))
    truth = np.array([0.33, 0.36, 0.39])
    rng = np.random.default_rng(1)
    for _ in range(1000):
        thrust = est.hover_thrust_norm
        est.update(DT, thrust, GRAVITY_M_S2 * thrust / truth + rng.normal(0.0, 1.0, 3), np.array([True, True, False]))
    np.testing.assert_allclose(est.hover_thrust_norm[:2], truth[:2], rtol=0.03)
    assert est.hover_thrust_norm[2] == CONFIGURED
