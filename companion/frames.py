"""Every frame and rotation conversion of the project, in one place.

Conventions (see DESIGN.md):

* World frame **ENU** (x east, y north, z up). Body frame **FLU** (x forward, y left, z up).
* PX4 speaks **NED** world and **FRD** body; only ``drivers/mavsdk_link.py``,
  ``sim/emulators/px4.py`` and the PX4 stand-in's rate loop and mixer (``sim/autopilot.py``,
  written in PX4's FRD as PX4 is) use those, through the functions here.
* Motive streams a right-handed **Y-up** frame by default (optionally Z-up). Its X axis is taken
  as north and its Z axis as east, so that NED = (X, Z, −Y), the mapping PX4's external-vision
  guide uses; a rigid body defined with its nose on +X and its top on +Y is then FRD/FLU.
* Quaternions are ``q_wxyz`` (w first) inside the project; ``xyzw`` exists only at the NatNet edge.
  ``q_a_b`` rotates vectors from frame b into frame a (``v_a = R(q_a_b) v_b``).
* Euler angles are Z-Y-X (ψ yaw, θ pitch, φ roll) with R = Rz(ψ) Ry(θ) Rx(φ), the paper's eq. (2)
  (whose entry (3,1) is printed "−s_η"; it is −sin θ).

Every function works on a leading batch dimension: vectors are ``(..., 3)``, quaternions
``(..., 4)``, matrices ``(..., 3, 3)``.
"""

from __future__ import annotations

import math

import numpy as np

# A proper rotation that swaps x/y and flips z: ENU <-> NED (it is its own inverse).
_ENU_NED = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
# FLU <-> FRD: 180° about x (its own inverse).
_FLU_FRD = np.diag([1.0, -1.0, -1.0])
# Motive Y-up (X north, Y up, Z east) -> ENU.
_ENU_FROM_MOTIVE_YUP = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
# Motive Z-up (X north, Y west, Z up): NED is (x, -y, -z).
_ENU_FROM_MOTIVE_ZUP = _ENU_NED @ np.diag([1.0, -1.0, -1.0])
# A Motive rigid body with nose +X, top +Y (Y-up streaming): its local axes are F, U, R.
_LOCAL_YUP_FROM_FLU = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])
# Under Z-up streaming the same body's local axes are F, L, U: FLU already.
_LOCAL_ZUP_FROM_FLU = np.eye(3)

GRAVITY_M_S2 = 9.80665


# --- quaternions -------------------------------------------------------------------------------

def quat_normalize(q_wxyz: np.ndarray) -> np.ndarray:
    q = np.asarray(q_wxyz, dtype=float)
    if q.ndim == 1:  # single quaternion: scalar arithmetic is several times faster than numpy's
        w, x, y, z = q.tolist()
        return q / math.sqrt(w * w + x * x + y * y + z * z)
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def quat_multiply(a_wxyz: np.ndarray, b_wxyz: np.ndarray) -> np.ndarray:
    """Hamilton product a ⊗ b (apply b, then a)."""
    a = np.asarray(a_wxyz, dtype=float)
    b = np.asarray(b_wxyz, dtype=float)
    if a.ndim == 1 and b.ndim == 1:
        (aw, ax, ay, az), (bw, bx, by, bz) = a.tolist(), b.tolist()
        return np.array([aw * bw - ax * bx - ay * by - az * bz, aw * bx + ax * bw + ay * bz - az * by,
                         aw * by - ax * bz + ay * bw + az * bx, aw * bz + ax * by - ay * bx + az * bw])
    aw, ax, ay, az = np.moveaxis(a, -1, 0)
    bw, bx, by, bz = np.moveaxis(b, -1, 0)
    return np.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        axis=-1,
    )


def quat_conjugate(q_wxyz: np.ndarray) -> np.ndarray:
    q = np.asarray(q_wxyz, dtype=float)
    return q * np.array([1.0, -1.0, -1.0, -1.0])


def quat_to_rotmat(q_wxyz: np.ndarray) -> np.ndarray:
    q = quat_normalize(q_wxyz)
    if q.ndim == 1:
        w, x, y, z = q.tolist()
        return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                         [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                         [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])
    w, x, y, z = np.moveaxis(q, -1, 0)
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        axis=-2,
    )


def rotmat_to_quat(rot: np.ndarray) -> np.ndarray:
    """Rotation matrix to a unit quaternion with w ≥ 0 (Shepperd's method, batch-safe)."""
    r = np.asarray(rot, dtype=float)
    if r.ndim == 2:  # one matrix: scalar arithmetic is several times faster than numpy's
        return _rotmat_to_quat_one(r)
    m00, m11, m22 = r[..., 0, 0], r[..., 1, 1], r[..., 2, 2]
    trace = m00 + m11 + m22
    candidates = np.stack(
        [
            np.stack([1 + trace, r[..., 2, 1] - r[..., 1, 2], r[..., 0, 2] - r[..., 2, 0], r[..., 1, 0] - r[..., 0, 1]], -1),
            np.stack([r[..., 2, 1] - r[..., 1, 2], 1 + m00 - m11 - m22, r[..., 0, 1] + r[..., 1, 0], r[..., 0, 2] + r[..., 2, 0]], -1),
            np.stack([r[..., 0, 2] - r[..., 2, 0], r[..., 0, 1] + r[..., 1, 0], 1 - m00 + m11 - m22, r[..., 1, 2] + r[..., 2, 1]], -1),
            np.stack([r[..., 1, 0] - r[..., 0, 1], r[..., 0, 2] + r[..., 2, 0], r[..., 1, 2] + r[..., 2, 1], 1 - m00 - m11 + m22], -1),
        ],
        axis=-2,
    )
    pick = np.argmax(np.stack([trace, m00, m11, m22], -1), axis=-1)
    q = np.take_along_axis(candidates, pick[..., None, None], axis=-2)[..., 0, :]
    q = quat_normalize(q)
    return np.where(q[..., :1] < 0, -q, q)


def _rotmat_to_quat_one(r: np.ndarray) -> np.ndarray:
    (m00, m01, m02), (m10, m11, m12), (m20, m21, m22) = r.tolist()
    trace = m00 + m11 + m22
    pick = max(range(4), key=(trace, m00, m11, m22).__getitem__)  # the first of equal ones, as argmax
    if pick == 0:
        q = (1 + trace, m21 - m12, m02 - m20, m10 - m01)
    elif pick == 1:
        q = (m21 - m12, 1 + m00 - m11 - m22, m01 + m10, m02 + m20)
    elif pick == 2:
        q = (m02 - m20, m01 + m10, 1 - m00 + m11 - m22, m12 + m21)
    else:
        q = (m10 - m01, m02 + m20, m12 + m21, 1 - m00 - m11 + m22)
    scale = (-1.0 if q[0] < 0 else 1.0) / math.sqrt(sum(c * c for c in q))
    return np.array([c * scale for c in q])


def quat_from_small_rotation(rotvec_rad: np.ndarray) -> np.ndarray:
    """Quaternion of a small rotation vector (first order, normalised)."""
    v = np.asarray(rotvec_rad, dtype=float)
    if v.ndim == 1:
        x, y, z = (0.5 * v).tolist()
        return quat_normalize(np.array([1.0, x, y, z]))
    half = 0.5 * v
    return quat_normalize(np.concatenate([np.ones(half.shape[:-1] + (1,)), half], axis=-1))


def quat_from_rotation_vector(rotvec_rad) -> np.ndarray:
    """The unit quaternion of a rotation vector (axis × angle), exactly; the inverse of :func:`rotation_vector`."""
    v = np.asarray(rotvec_rad, dtype=float)
    angle = np.linalg.norm(v, axis=-1, keepdims=True)
    half = 0.5 * angle
    scale = np.where(angle > 1e-12, np.sin(half) / np.where(angle > 1e-12, angle, 1.0), 0.5)
    return np.concatenate([np.cos(half), v * scale], axis=-1)


def rotation_vector(q_wxyz: np.ndarray) -> np.ndarray:
    """The rotation vector (axis × angle, angle ≤ π) of a unit quaternion."""
    q = np.asarray(q_wxyz, dtype=float)
    if q.ndim == 1:
        w, x, y, z = q.tolist() if q[0] >= 0.0 else (-q).tolist()  # q and −q are the same rotation
        sin_half = math.sqrt(x * x + y * y + z * z)
        scale = 2.0 * math.atan2(sin_half, w) / sin_half if sin_half > 1e-12 else 2.0
        return np.array([x * scale, y * scale, z * scale])
    q = np.where(q[..., :1] < 0.0, -q, q)
    vec = q[..., 1:]
    sin_half = np.linalg.norm(vec, axis=-1, keepdims=True)
    angle = 2.0 * np.arctan2(sin_half, q[..., :1])
    return vec * np.where(sin_half > 1e-12, angle / np.maximum(sin_half, 1e-12), 2.0)


# --- Euler Z-Y-X ------------------------------------------------------------------------------

def euler_zyx_to_rotmat(rpy_rad: np.ndarray) -> np.ndarray:
    """R_BW of the paper's eq. (2) from (φ, θ, ψ): body-to-world."""
    rpy = np.asarray(rpy_rad, dtype=float)
    if rpy.shape == (3,) and np.isfinite(rpy).all():  # one attitude (math refuses ±inf, numpy gives NaN)
        f, t, p = rpy.tolist()
        cf, sf, ct, st, cp, sp = math.cos(f), math.sin(f), math.cos(t), math.sin(t), math.cos(p), math.sin(p)
        return np.array([[cp * ct, cp * st * sf - sp * cf, cp * st * cf + sp * sf],
                         [sp * ct, sp * st * sf + cp * cf, sp * st * cf - cp * sf],
                         [-st, ct * sf, ct * cf]])
    cf, sf = np.cos(rpy[..., 0]), np.sin(rpy[..., 0])
    ct, st = np.cos(rpy[..., 1]), np.sin(rpy[..., 1])
    cp, sp = np.cos(rpy[..., 2]), np.sin(rpy[..., 2])
    return np.stack(
        [
            np.stack([cp * ct, cp * st * sf - sp * cf, cp * st * cf + sp * sf], -1),
            np.stack([sp * ct, sp * st * sf + cp * cf, sp * st * cf - cp * sf], -1),
            np.stack([-st, ct * sf, ct * cf], -1),
        ],
        axis=-2,
    )


def euler_zyx_to_quat(rpy_rad: np.ndarray) -> np.ndarray:
    rpy = np.asarray(rpy_rad, dtype=float)
    if rpy.ndim == 1:
        hf, ht, hp = (0.5 * v for v in rpy.tolist())
        cf, sf, ct, st = math.cos(hf), math.sin(hf), math.cos(ht), math.sin(ht)
        cp, sp = math.cos(hp), math.sin(hp)
        return np.array([cp * ct * cf + sp * st * sf, cp * ct * sf - sp * st * cf,
                         cp * st * cf + sp * ct * sf, sp * ct * cf - cp * st * sf])
    hf, ht, hp = rpy[..., 0] / 2, rpy[..., 1] / 2, rpy[..., 2] / 2
    cf, sf, ct, st, cp, sp = np.cos(hf), np.sin(hf), np.cos(ht), np.sin(ht), np.cos(hp), np.sin(hp)
    return np.stack(
        [
            cp * ct * cf + sp * st * sf,
            cp * ct * sf - sp * st * cf,
            cp * st * cf + sp * ct * sf,
            sp * ct * cf - cp * st * sf,
        ],
        axis=-1,
    )


def quat_to_euler_zyx(q_wxyz: np.ndarray) -> np.ndarray:
    """(φ, θ, ψ) of a body-to-world quaternion; θ is clipped at ±90° (the Euler singularity)."""
    q = quat_normalize(q_wxyz)
    if q.ndim == 1:
        w, x, y, z = q.tolist()
        return np.array([math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y)),
                         math.asin(min(max(2 * (w * y - z * x), -1.0), 1.0)),
                         math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))])
    w, x, y, z = np.moveaxis(q, -1, 0)
    roll = np.arctan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = np.arcsin(np.clip(2 * (w * y - z * x), -1.0, 1.0))
    yaw = np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return np.stack([roll, pitch, yaw], axis=-1)


def euler_rate_matrix(rpy_rad: np.ndarray) -> np.ndarray:
    """W(φ, θ) with ω_body = W · [φ̇, θ̇, ψ̇] (Z-Y-X Euler angles, body rates in FLU)."""
    rpy = np.asarray(rpy_rad, dtype=float)
    cf, sf = np.cos(rpy[..., 0]), np.sin(rpy[..., 0])
    ct, st = np.cos(rpy[..., 1]), np.sin(rpy[..., 1])
    one, zero = np.ones_like(cf), np.zeros_like(cf)
    return np.stack(
        [
            np.stack([one, zero, -st], -1),
            np.stack([zero, cf, sf * ct], -1),
            np.stack([zero, -sf, cf * ct], -1),
        ],
        axis=-2,
    )


def body_rates_to_euler_rates(rpy_rad: np.ndarray, omega_flu_rad_s: np.ndarray) -> np.ndarray:
    rpy, omega = np.asarray(rpy_rad, dtype=float), np.asarray(omega_flu_rad_s, dtype=float)
    if rpy.ndim == 1 and omega.ndim == 1:  # W⁻¹ in closed form
        roll, pitch = rpy[0], rpy[1]
        cf, sf, ct, tt = math.cos(roll), math.sin(roll), math.cos(pitch), math.tan(pitch)
        p, q, r = omega.tolist()
        return np.array([p + sf * tt * q + cf * tt * r, cf * q - sf * r, (sf * q + cf * r) / ct])
    return np.linalg.solve(euler_rate_matrix(rpy), omega[..., None])[..., 0]


def stack_components(shape: tuple[int, ...], *components) -> np.ndarray:
    """Components of one batch shape → an array (..., n); cheaper than np.stack in a control loop."""
    out = np.empty(shape + (len(components),))
    for k, c in enumerate(components):
        out[..., k] = c
    return out


def body_z_axis_from_euler(rpy_rad: np.ndarray) -> np.ndarray:
    """R e3, the body z (thrust) axis in the world: third column of the paper's eq. (2)."""
    rpy = np.asarray(rpy_rad, dtype=float)
    c, s = np.cos(rpy), np.sin(rpy)
    cf, ct, cp = c[..., 0], c[..., 1], c[..., 2]
    sf, st, sp = s[..., 0], s[..., 1], s[..., 2]
    stcf = st * cf
    return stack_components(rpy.shape[:-1], cp * stcf + sp * sf, sp * stcf - cp * sf, ct * cf)


def euler_torque_to_body_torque(rpy_rad: np.ndarray, tau_euler_nm: np.ndarray) -> np.ndarray:
    """τ_body = W⁻ᵀ τq: generalised Euler-angle torques (τq = Wᵀ τ_body) as body FLU torques.

    Closed form of W⁻¹ = [[1, sφ tθ, cφ tθ], [0, cφ, −sφ], [0, sφ/cθ, cφ/cθ]]; singular at θ = ±90°.
    """
    rpy = np.asarray(rpy_rad, dtype=float)
    tau = np.asarray(tau_euler_nm, dtype=float)
    c, s = np.cos(rpy[..., 0:2]), np.sin(rpy[..., 0:2])
    cf, sf, ct = c[..., 0], s[..., 0], c[..., 1]
    t0, t1, t2 = tau[..., 0], tau[..., 1], tau[..., 2]
    tail = (s[..., 1] * t0 + t2) / ct  # tθ τq0 + τq2/cθ
    return stack_components(np.broadcast_shapes(rpy.shape[:-1], tau.shape[:-1]), t0, sf * tail + cf * t1, cf * tail - sf * t1)


def body_torque_to_euler_torque(rpy_rad: np.ndarray, torque_body_flu_nm: np.ndarray) -> np.ndarray:
    """τq = Wᵀ τ_body, the inverse of :func:`euler_torque_to_body_torque`."""
    return np.einsum("...ji,...j->...i", euler_rate_matrix(rpy_rad), np.asarray(torque_body_flu_nm, dtype=float))


def wrap_angle(angle_rad: np.ndarray) -> np.ndarray:
    """Wrap to [−π, π)."""
    return (np.asarray(angle_rad, dtype=float) + np.pi) % (2 * np.pi) - np.pi


# --- ENU/NED, FLU/FRD ----------------------------------------------------------------------------

def enu_to_ned(v_enu: np.ndarray) -> np.ndarray:
    out = np.asarray(v_enu, dtype=float)[..., [1, 0, 2]]  # a copy, cheaper than stacking columns
    np.negative(out[..., 2], out=out[..., 2])
    return out


ned_to_enu = enu_to_ned  # the swap is an involution


def flu_to_frd(v_flu: np.ndarray) -> np.ndarray:
    out = np.asarray(v_flu, dtype=float)[..., [0, 1, 2]]
    np.negative(out[..., 1:], out=out[..., 1:])
    return out


frd_to_flu = flu_to_frd


def quat_enu_flu_to_ned_frd(q_enu_flu: np.ndarray) -> np.ndarray:
    """Attitude of an FLU body in ENU → attitude of the same body as FRD in NED."""
    return rotmat_to_quat(_ENU_NED @ quat_to_rotmat(q_enu_flu) @ _FLU_FRD)


def quat_ned_frd_to_enu_flu(q_ned_frd: np.ndarray) -> np.ndarray:
    return rotmat_to_quat(_ENU_NED @ quat_to_rotmat(q_ned_frd) @ _FLU_FRD)


def yaw_enu_to_ned(yaw_enu_rad: np.ndarray) -> np.ndarray:
    """Heading in NED (from north, clockwise) of a body whose ENU yaw is from east, anticlockwise."""
    return wrap_angle(np.pi / 2 - np.asarray(yaw_enu_rad, dtype=float))


yaw_ned_to_enu = yaw_enu_to_ned  # also an involution


# --- Motive ------------------------------------------------------------------------------------

def _motive_maps(up_axis: str) -> tuple[np.ndarray, np.ndarray]:
    if up_axis == "y":
        return _ENU_FROM_MOTIVE_YUP, _LOCAL_YUP_FROM_FLU
    if up_axis == "z":
        return _ENU_FROM_MOTIVE_ZUP, _LOCAL_ZUP_FROM_FLU
    raise ValueError(f"motive up axis = {up_axis!r}: must be 'y' or 'z'")


def motive_to_enu(pos_motive_m: np.ndarray, q_motive_xyzw: np.ndarray, up_axis: str = "y") -> tuple[np.ndarray, np.ndarray]:
    """A Motive rigid-body pose (position, quaternion x-y-z-w) → (pos_enu_m, q_enu_flu wxyz)."""
    world, local = _motive_maps(up_axis)
    q = np.asarray(q_motive_xyzw, dtype=float)
    q_wxyz = np.concatenate([q[..., 3:4], q[..., 0:3]], axis=-1)
    rot = world @ quat_to_rotmat(q_wxyz) @ local
    return np.asarray(pos_motive_m, dtype=float) @ world.T, rotmat_to_quat(rot)


def enu_to_motive(pos_enu_m: np.ndarray, q_enu_flu: np.ndarray, up_axis: str = "y") -> tuple[np.ndarray, np.ndarray]:
    """Inverse of :func:`motive_to_enu`: what Motive would stream for this pose (x-y-z-w quaternion)."""
    world, local = _motive_maps(up_axis)
    rot = world.T @ quat_to_rotmat(q_enu_flu) @ local.T
    q = rotmat_to_quat(rot)
    return np.asarray(pos_enu_m, dtype=float) @ world, np.concatenate([q[..., 1:4], q[..., 0:1]], axis=-1)
