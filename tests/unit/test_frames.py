"""Frame conversions: round trips, known axes, and the paper's rotation matrix."""

import numpy as np
import pytest

from companion import frames

RNG = np.random.default_rng(7)
RPY = np.column_stack([RNG.uniform(-1.2, 1.2, 50), RNG.uniform(-1.4, 1.4, 50), RNG.uniform(-3.1, 3.1, 50)])


def test_quaternion_and_matrix_agree_with_the_papers_zyx_matrix():
    q = frames.euler_zyx_to_quat(RPY)
    np.testing.assert_allclose(frames.quat_to_rotmat(q), frames.euler_zyx_to_rotmat(RPY), atol=1e-12)
    np.testing.assert_allclose(frames.quat_to_euler_zyx(q), RPY, atol=1e-9)
    # entry (3,1) of eq. (2) is −sin θ (printed "−s_η")
    np.testing.assert_allclose(frames.euler_zyx_to_rotmat(RPY)[:, 2, 0], -np.sin(RPY[:, 1]))


def test_rotmat_to_quat_round_trip_in_batch():
    q = frames.euler_zyx_to_quat(RPY)
    q = np.where(q[:, :1] < 0, -q, q)
    np.testing.assert_allclose(frames.rotmat_to_quat(frames.quat_to_rotmat(q)), q, atol=1e-12)


def test_euler_rate_matrix_maps_euler_rates_to_body_rates():
    rpy = np.array([0.3, -0.2, 1.0])
    drpy = np.array([0.1, 0.2, -0.3])
    dt = 1e-6
    r0, r1 = frames.euler_zyx_to_rotmat(rpy), frames.euler_zyx_to_rotmat(rpy + dt * drpy)
    skew = r0.T @ (r1 - r0) / dt
    omega_numeric = np.array([skew[2, 1], skew[0, 2], skew[1, 0]])
    np.testing.assert_allclose(frames.euler_rate_matrix(rpy) @ drpy, omega_numeric, atol=1e-5)
    np.testing.assert_allclose(frames.body_rates_to_euler_rates(rpy, omega_numeric), drpy, atol=1e-5)


def test_enu_ned_and_flu_frd():
    np.testing.assert_array_equal(frames.enu_to_ned(np.array([1.0, 2.0, 3.0])), [2.0, 1.0, -3.0])
    np.testing.assert_array_equal(frames.flu_to_frd(np.array([1.0, 2.0, 3.0])), [1.0, -2.0, -3.0])
    # nose east (ENU yaw 0) is heading 90° in NED; nose north (ENU yaw 90°) is heading 0; nose south
    # is heading ±180°, one angle written two ways: headings are compared on the circle
    for yaw_enu, heading in ((0.0, 90.0), (90.0, 0.0), (180.0, -90.0), (-90.0, 180.0)):
        q_ned = frames.quat_enu_flu_to_ned_frd(frames.euler_zyx_to_quat(np.radians([0.0, 0.0, yaw_enu])))
        heading_error = frames.wrap_angle(frames.quat_to_euler_zyx(q_ned)[2] - np.radians(heading))
        assert heading_error == pytest.approx(0.0, abs=1e-9), (yaw_enu, heading)
    q = frames.euler_zyx_to_quat(RPY)
    back = frames.quat_ned_frd_to_enu_flu(frames.quat_enu_flu_to_ned_frd(q))
    np.testing.assert_allclose(np.abs(np.sum(back * q, axis=-1)), 1.0, atol=1e-12)


def test_roll_right_in_flu_is_positive_roll_in_frd():
    # a body rolled right-wing-down: FLU roll is negative about +x forward... both frames share x,
    # so the roll angle about the forward axis has the same sign in both conventions
    q_flu = frames.euler_zyx_to_quat(np.array([0.2, 0.0, np.pi / 2]))  # nose north in ENU
    rpy_frd = frames.quat_to_euler_zyx(frames.quat_enu_flu_to_ned_frd(q_flu))
    np.testing.assert_allclose(rpy_frd, [0.2, 0.0, 0.0], atol=1e-12)


@pytest.mark.parametrize("up", ["y", "z"])
def test_motive_round_trip_and_axes(up):
    pos = RNG.normal(size=(20, 3))
    q = frames.euler_zyx_to_quat(RPY[:20])
    pm, qm = frames.enu_to_motive(pos, q, up)
    p2, q2 = frames.motive_to_enu(pm, qm, up)
    np.testing.assert_allclose(p2, pos, atol=1e-12)
    np.testing.assert_allclose(np.abs(np.sum(q2 * q, axis=-1)), 1.0, atol=1e-12)


def test_motive_y_up_matches_the_px4_mapping():
    # reference: Y-up (x, y, z) → NED (x, z, −y); a body 1.2 m up has NED z = −1.2
    pos_enu, q = frames.motive_to_enu(np.array([0.5, 1.2, -0.3]), np.array([0.0, 0.0, 0.0, 1.0]), "y")
    np.testing.assert_allclose(frames.enu_to_ned(pos_enu), [0.5, -0.3, -1.2])
    # identity rigid body (nose +X = north): ENU yaw 90°, level
    np.testing.assert_allclose(frames.quat_to_euler_zyx(q), [0.0, 0.0, np.pi / 2], atol=1e-12)


def test_single_and_batch_paths_agree():
    q = frames.euler_zyx_to_quat(RPY)
    omega = RNG.normal(size=(len(RPY), 3))
    for i in range(0, len(RPY), 7):
        np.testing.assert_allclose(frames.euler_zyx_to_quat(RPY[i]), q[i], atol=1e-15)
        np.testing.assert_allclose(frames.quat_to_euler_zyx(q[i]), frames.quat_to_euler_zyx(q)[i], atol=1e-12)
        np.testing.assert_allclose(frames.quat_to_rotmat(q[i]), frames.quat_to_rotmat(q)[i], atol=1e-15)
        np.testing.assert_allclose(frames.quat_multiply(q[i], q[-1 - i]), frames.quat_multiply(q, q[::-1])[i], atol=1e-15)
        np.testing.assert_allclose(frames.body_rates_to_euler_rates(RPY[i], omega[i]),
                                   frames.body_rates_to_euler_rates(RPY, omega)[i], atol=1e-9)
