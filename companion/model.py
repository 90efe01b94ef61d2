"""The UAM's Euler–Lagrange model: M(χ) χ̈ + C(χ, χ̇) χ̇ + g(χ) = τ (the paper's eq. 1).

Used with nominal parameters by the controllers and with the true ones by the simulated plant.

Coordinates and frames
----------------------
χ = [x, y, z, φ, θ, ψ, α1, α2]:

* (x, y, z): the base's centre of mass in the world frame ENU (z up), metres.
* (φ, θ, ψ): Z-Y-X Euler angles of the body frame FLU, R = Rz(ψ) Ry(θ) Rx(φ) (body → world, the
  paper's eq. 2); the body rates are ω = W(φ, θ) η̇ (``companion.frames.euler_rate_matrix``).
  The coordinates are singular at θ = ±90°.
* α1: shoulder angle of link 1 relative to the body; α2: elbow angle of link 2 relative to
  link 1. Both joints turn about the body y axis; the arm moves in the body x–z plane.
  A link at angle a points along u(a) = Ry(a)·(0, 0, −1) = (−sin a, 0, −cos a) in the body
  frame: **a = 0 is straight down, positive a swings the link toward the body's −x (backwards)**,
  a = 90° is horizontal pointing backwards. Link 1 points along u(α1), link 2 along u(α1 + α2).
  The take-off pose α = (0°, 110°) folds link 2 back and up.

Bodies and their frames (``point_jacobian``/``point_position`` take points in these):

* ``"base"``: origin at the base COM, axes FLU.
* ``"link1"``: origin at the shoulder (``shoulder_offset_m`` in the body frame), axes the body's
  turned by Ry(α1); the link runs along its −z axis, the elbow is at (0, 0, −l1).
* ``"link2"``: origin at the elbow, axes turned by Ry(α1 + α2); the tip (band centre) is at
  (0, 0, −l2). The gripper is lumped into link 2; an optional payload held at the tip sits at
  (0, 0, −(l2 + payload_offset_m)).
* Band frame (``tip_pose``): x = the band's long axis (link 2's y, = body y), z = the outward
  normal of the band face (link 2's +x: the face the tip moves toward as α1 + α2 decreases;
  straight down at α = (0°, 90°)), y = z × x (back along link 2, toward the elbow).

Inputs τ = [τp, τq, τα]: τp is a world-frame force, τq = Wᵀ τ_body the Euler torque, τα the joint
torques (N·m, positive in the direction of positive α).

Implementation: ``tools/generate_model.py`` derives the model with sympy and writes
``companion/_uam_dynamics.py`` (straight-line arithmetic; the same code runs on floats and on
numpy arrays). Every public function accepts leading batch dimensions: ``chi`` (..., 8).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import Sequence

import numpy as np

from companion import _uam_dynamics as gen
from companion.config import VehicleConfig
from companion.errors import field_error
from companion.frames import GRAVITY_M_S2, euler_rate_matrix, euler_zyx_to_quat, euler_zyx_to_rotmat, rotmat_to_quat
from companion.types import N_DOF, Chi
from companion.validation import finite_float

BODIES = ("base", "link1", "link2")
ANGLE_DOFS = (Chi.ROLL, Chi.PITCH, Chi.YAW, Chi.ALPHA1, Chi.ALPHA2)  # χ entries M(χ) depends on

# Index of each full 8×8 entry in the 36-entry row-major upper triangle.
_UPPER = {(i, j): k for k, (i, j) in enumerate((i, j) for i in range(8) for j in range(i, 8))}
_FULL_FROM_UPPER = [_UPPER[(min(i, j), max(i, j))] for i in range(8) for j in range(8)]
# Band axes in link-2 axes: band x = link y, band y = link z, band z = link x.
_LINK2_FROM_BAND = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
_Q_LINK2_FROM_BAND = rotmat_to_quat(_LINK2_FROM_BAND)


@dataclass(frozen=True)
class ModelParams:
    """Every mass (kg), inertia (kg·m², diagonal, about the body's COM in its own axes) and length (m)."""

    base_mass_kg: float
    base_inertia_kgm2: tuple[float, float, float]
    shoulder_offset_m: tuple[float, float, float]  # body FLU; y must be 0 (planar arm)
    link1_mass_kg: float
    link1_length_m: float
    link1_com_m: float  # from the shoulder along the link
    link1_inertia_kgm2: tuple[float, float, float]
    link2_mass_kg: float  # link + servo + gripper
    link2_length_m: float  # elbow to tip (band centre)
    link2_com_m: float
    link2_inertia_kgm2: tuple[float, float, float]
    payload_mass_kg: float = 0.0
    payload_inertia_kgm2: tuple[float, float, float] = (0.0, 0.0, 0.0)
    payload_offset_m: float = 0.0  # payload COM beyond the tip, along link 2
    g_m_s2: float = GRAVITY_M_S2

    def __post_init__(self) -> None:
        # a figure is a float, or an array over a batch whose trials differ (``across``)
        for f in fields(self):
            name = f"model.{f.name}"
            value = getattr(self, f.name)
            if isinstance(value, (tuple, list)) or (isinstance(value, np.ndarray) and f.type != "float"):
                if len(value) != 3:
                    raise field_error(name, value, "must have exactly 3 elements")
                lo = -10.0 if f.name == "shoulder_offset_m" else 0.0
                checked = tuple(_figure(f"{name}[{i}]", v, lo, 10.0) for i, v in enumerate(value))
            else:
                lo = -1.0 if f.name == "payload_offset_m" else 0.0
                checked = _figure(name, value, lo, 1e3)
            object.__setattr__(self, f.name, checked)
        if np.any(np.asarray(self.shoulder_offset_m[1]) != 0.0):
            raise field_error("model.shoulder_offset_m[1]", self.shoulder_offset_m[1],
                              "must be 0: the arm moves in the body x–z plane")
        for name in ("base_mass_kg", "link1_length_m", "link2_length_m"):
            if np.any(np.asarray(getattr(self, name)) <= 0.0):
                raise field_error(f"model.{name}", getattr(self, name), "must be > 0")

    @classmethod
    def across(cls, trials: Sequence["ModelParams"], shape: tuple[int, ...]) -> "ModelParams":
        """The parameters of a batch whose trials differ (one entry per trial of the flattened
        batch): each figure stays a float where all trials share it (see ``per_trial``)."""
        return cls(**{f.name: per_trial([getattr(p, f.name) for p in trials], shape) for f in fields(cls)})

    @classmethod
    def from_vehicle(cls, cfg: VehicleConfig, with_payload: bool) -> "ModelParams":
        """The vehicle's parameters; the payload (``cfg.payload``) only when ``with_payload``."""
        p = cfg.payload
        return cls(
            base_mass_kg=cfg.body.mass_kg, base_inertia_kgm2=cfg.body.inertia_kgm2,
            shoulder_offset_m=cfg.body.shoulder_offset_m,
            link1_mass_kg=cfg.link1.mass_kg, link1_length_m=cfg.link1.length_m,
            link1_com_m=cfg.link1.com_m, link1_inertia_kgm2=cfg.link1.inertia_kgm2,
            link2_mass_kg=cfg.link2.mass_kg, link2_length_m=cfg.link2.length_m,
            link2_com_m=cfg.link2.com_m, link2_inertia_kgm2=cfg.link2.inertia_kgm2,
            payload_mass_kg=p.mass_kg if with_payload else 0.0,
            payload_inertia_kgm2=p.inertia_kgm2 if with_payload else (0.0, 0.0, 0.0),
            payload_offset_m=p.offset_m,
        )

    @property
    def total_mass_kg(self) -> float:
        return self.base_mass_kg + self.link1_mass_kg + self.link2_mass_kg + self.payload_mass_kg


def _figure(name: str, value, lo: float, hi: float):
    """A checked figure: a float, or an array over a batch with every entry finite within [lo, hi]."""
    if isinstance(value, np.ndarray) and value.ndim:
        bad = ~(np.isfinite(value) & (value >= lo) & (value <= hi))
        if bad.any():
            k = int(np.flatnonzero(bad)[0])
            finite_float(f"{name} (trial {k})", float(value.flat[k]), lo, hi)
        return value
    return finite_float(name, value, lo, hi)


def per_trial(values: Sequence, shape: tuple[int, ...]):
    """One figure of every trial of a batch (floats, or tuples of them, one per trial of the
    flattened ``shape``) as one value: the float itself when all trials share it, so that a batch
    of one vehicle computes exactly as before, else an array of the batch shape; tuples entrywise."""
    first = values[0]
    if isinstance(first, tuple):
        return tuple(per_trial([v[k] for v in values], shape) for k in range(len(first)))
    if all(v == first for v in values):
        return first
    return np.asarray(values, dtype=float).reshape(shape)


def _primitive_args(p: ModelParams, payload_mass_kg, payload_inertia_kgm2) -> tuple:
    """The generator's primitive parameters; the payload entries may be arrays of a batch shape."""
    ipx, ipy, ipz = payload_inertia_kgm2
    return (p.base_mass_kg, *p.base_inertia_kgm2, p.shoulder_offset_m[0], p.shoulder_offset_m[2],
            p.link1_mass_kg, p.link1_length_m, p.link1_com_m, *p.link1_inertia_kgm2,
            p.link2_mass_kg, p.link2_length_m, p.link2_com_m, *p.link2_inertia_kgm2,
            payload_mass_kg, ipx, ipy, ipz, p.payload_offset_m, p.g_m_s2)


def _payload_override(name: str, value, width: int | None):
    """A finite payload figure: floats when it is one value, arrays (last axis = components) otherwise."""
    arr = np.asarray(value, dtype=float)
    if not np.all(np.isfinite(arr)) or np.any(arr < 0.0):
        raise field_error(name, value, "must be finite and ≥ 0")
    if width is None:
        return float(arr) if arr.ndim == 0 else arr
    if arr.shape[-1:] != (width,):
        raise field_error(name, value, f"must have {width} components on its last axis")
    return tuple(float(v) for v in arr) if arr.ndim == 1 else tuple(arr[..., k] for k in range(width))


def _trig_scalar(chi) -> tuple[float, ...]:
    _, _, _, phi, theta, psi, a1, a2 = chi
    a12 = a1 + a2
    sin, cos = math.sin, math.cos
    return (sin(phi), cos(phi), sin(theta), cos(theta), sin(psi), cos(psi), sin(a1), cos(a1), sin(a12), cos(a12))


def _trig_array(chi: np.ndarray) -> tuple[np.ndarray, ...]:
    angles = np.stack([chi[..., Chi.ROLL], chi[..., Chi.PITCH], chi[..., Chi.YAW], chi[..., Chi.ALPHA1],
                       chi[..., Chi.ALPHA1] + chi[..., Chi.ALPHA2]], axis=0)
    s, c = np.sin(angles), np.cos(angles)
    return (s[0], c[0], s[1], c[1], s[2], c[2], s[3], c[3], s[4], c[4])


def _stack(values, shape: tuple[int, ...]) -> np.ndarray:
    """Entries (floats or arrays broadcastable to ``shape``) → array (*shape, n)."""
    if not shape:
        return np.array(values, dtype=float)
    out = np.empty(shape + (len(values),))
    for k, v in enumerate(values):
        out[..., k] = v
    return out


class UamModel:
    """M, C, g, the bias C χ̇ + g, forward dynamics, energies and kinematics of the UAM.

    ``payload_mass_kg`` / ``payload_inertia_kgm2`` override the parameters' payload, possibly per
    trial (arrays of a batch shape, e.g. 0 where a trial holds nothing): the plant uses that to
    attach and detach the grasped object.
    """

    def __init__(self, params: ModelParams, *, payload_mass_kg=None, payload_inertia_kgm2=None):
        self.params = params
        mass = _payload_override("payload_mass_kg", params.payload_mass_kg if payload_mass_kg is None else payload_mass_kg, None)
        inertia = _payload_override("payload_inertia_kgm2",
                                    params.payload_inertia_kgm2 if payload_inertia_kgm2 is None else payload_inertia_kgm2, 3)
        self.payload_mass_kg = mass
        self.constants: tuple = gen.model_constants(_primitive_args(params, mass, inertia))
        self.constant_shape: tuple[int, ...] = np.broadcast_shapes(*(np.shape(v) for v in self.constants))
        if self.constant_shape:
            self.constants = tuple(np.asarray(v, dtype=float) for v in self.constants)

    @property
    def total_mass_kg(self):
        return self.constants[0]

    # --- helpers -------------------------------------------------------------------------------

    def _prepare(self, chi):
        chi = np.asarray(chi, dtype=float)
        if chi.shape[-1:] != (N_DOF,):
            raise ValueError(f"chi has shape {chi.shape}: the last axis must have {N_DOF} entries")
        shape = np.broadcast_shapes(chi.shape[:-1], self.constant_shape)
        if chi.ndim == 1 and not self.constant_shape:
            return _trig_scalar(chi.tolist()), shape
        return _trig_array(chi), shape

    @staticmethod
    def _columns(x, shape):
        x = np.asarray(x, dtype=float)
        if not shape and x.ndim == 1:
            return x.tolist()
        return [x[..., k] for k in range(x.shape[-1])]

    # --- dynamics ------------------------------------------------------------------------------

    def mass_matrix(self, chi) -> np.ndarray:
        trig, shape = self._prepare(chi)
        upper = _stack(gen.mass_matrix_upper(trig, self.constants), shape)
        return upper[..., _FULL_FROM_UPPER].reshape(shape + (8, 8))

    def mass_matrix_partials(self, chi) -> np.ndarray:
        """∂M/∂χ_k for k = φ, θ, ψ, α1, α2 (M does not depend on x, y, z): (..., 5, 8, 8)."""
        trig, shape = self._prepare(chi)
        upper = _stack(gen.mass_matrix_partials_upper(trig, self.constants), shape).reshape(shape + (5, 36))
        return upper[..., _FULL_FROM_UPPER].reshape(shape + (5, 8, 8))

    def coriolis(self, chi, dchi) -> np.ndarray:
        """C(χ, χ̇) in the Christoffel form, which makes Ṁ − 2C skew-symmetric."""
        dm = self.mass_matrix_partials(chi)  # (..., k, i, j)
        rates = np.asarray(dchi, dtype=float)[..., ANGLE_DOFS]
        m_dot = np.einsum("...kij,...k->...ij", dm, rates)
        # d_ij = Σ_k ∂M_ik/∂χ_j χ̇_k, nonzero only for the angle columns j
        d = np.zeros_like(m_dot)
        d[..., :, ANGLE_DOFS] = np.einsum("...jik,...k->...ij", dm, np.asarray(dchi, dtype=float))
        return 0.5 * (m_dot + d - np.swapaxes(d, -1, -2))

    def gravity(self, chi) -> np.ndarray:
        trig, shape = self._prepare(chi)
        return _stack(gen.gravity(trig, self.constants), shape)

    def bias(self, chi, dchi) -> np.ndarray:
        """C(χ, χ̇) χ̇ + g(χ) without forming C."""
        trig, shape = self._prepare(chi)
        shape = np.broadcast_shapes(shape, np.shape(dchi)[:-1])
        return _stack(gen.bias(trig, self._columns(dchi, shape), self.constants), shape)

    def forward_dynamics(self, chi, dchi, tau) -> np.ndarray:
        """χ̈ = M⁻¹ (τ − C χ̇ − g)."""
        trig, shape = self._prepare(chi)
        shape = np.broadcast_shapes(shape, np.shape(dchi)[:-1], np.shape(tau)[:-1])
        t = self._columns(tau, shape)
        wrench = gen.body_wrench_from_generalized(trig, t[0:6]) + (t[6], t[7])
        dd = gen.forward_dynamics_body_wrench(trig, self._columns(dchi, shape), wrench, self.constants)
        return _stack(dd, shape)

    def forward_dynamics_body(self, chi, dchi, force_body_n, torque_body_nm, joint_torque_nm) -> np.ndarray:
        """χ̈ from the wrench on the base in body axes (force at the base COM) and the joint torques."""
        trig, shape = self._prepare(chi)
        shape = np.broadcast_shapes(shape, np.shape(dchi)[:-1], np.shape(force_body_n)[:-1],
                                    np.shape(torque_body_nm)[:-1], np.shape(joint_torque_nm)[:-1])
        cols = self._columns
        wrench = [*cols(force_body_n, shape), *cols(torque_body_nm, shape), *cols(joint_torque_nm, shape)]
        dd = gen.forward_dynamics_body_wrench(trig, cols(dchi, shape), wrench, self.constants)
        return _stack(dd, shape)

    def energy(self, chi, dchi) -> tuple[np.ndarray, np.ndarray]:
        """(kinetic, potential) in J; the potential is zero with the base COM at z = 0 and the arm's COM level with it."""
        dchi = np.asarray(dchi, dtype=float)
        kinetic = 0.5 * np.einsum("...i,...ij,...j->...", dchi, self.mass_matrix(chi), dchi)
        trig, shape = self._prepare(chi)
        z = np.asarray(chi, dtype=float)[..., Chi.Z]
        potential = gen.potential(trig, (float(z) if not shape else z,), self.constants)[0]
        return kinetic, np.asarray(potential, dtype=float)

    # --- kinematics ----------------------------------------------------------------------------

    def _link_geometry(self, chi):
        """R (…,3,3), body-frame positions of shoulder and elbow, and the link rotations Ry(α1), Ry(α12)."""
        chi = np.asarray(chi, dtype=float)
        rot = euler_zyx_to_rotmat(chi[..., Chi.RPY])
        q1 = _rot_y(chi[..., Chi.ALPHA1])
        q12 = _rot_y(chi[..., Chi.ALPHA1] + chi[..., Chi.ALPHA2])
        p = self.params
        shoulder = _shoulder_in_base(p)
        elbow = shoulder + np.asarray(p.link1_length_m)[..., None] * q1[..., :, 2] * -1.0
        return chi, rot, shoulder, elbow, q1, q12

    def _point_in_base(self, chi, body: str, point_body_m):
        """Position r of the point in the base frame and ∂r/∂α1, ∂r/∂α2 (all (..., 3))."""
        chi, rot, shoulder, elbow, q1, q12 = self._link_geometry(chi)
        point = np.asarray(point_body_m, dtype=float)
        ey = np.array([0.0, 1.0, 0.0])
        zero = np.zeros(np.broadcast_shapes(chi.shape[:-1], point.shape[:-1]) + (3,))
        if body == "base":
            r = point + zero
            return chi, rot, r, zero, zero
        if body == "link1":
            rel = np.einsum("...ij,...j->...i", q1, point)
            return chi, rot, shoulder + rel + zero, np.cross(ey, rel) + zero, zero
        if body == "link2":
            rel = np.einsum("...ij,...j->...i", q12, point)
            d2 = np.cross(ey, rel)
            return chi, rot, elbow + rel + zero, np.cross(ey, elbow - shoulder) + d2 + zero, d2 + zero
        raise ValueError(f"body = {body!r}: must be one of {', '.join(BODIES)}")

    def point_position(self, chi, body: str, point_body_m) -> np.ndarray:
        """World (ENU) position of a point fixed in ``body`` (given in that body's frame)."""
        chi, rot, r, _, _ = self._point_in_base(chi, body, point_body_m)
        return chi[..., Chi.POS] + np.einsum("...ij,...j->...i", rot, r)

    def point_jacobian(self, chi, body: str, point_body_m) -> np.ndarray:
        """J (..., 3, 8) with the point's world velocity = J χ̇; a world force F on it acts as Jᵀ F."""
        chi, rot, r, dr1, dr2 = self._point_in_base(chi, body, point_body_m)
        w = euler_rate_matrix(chi[..., Chi.RPY])
        shape = r.shape[:-1]
        jac = np.zeros(shape + (3, 8))
        jac[..., :, Chi.POS] = np.eye(3)
        jac[..., :, Chi.RPY] = -rot @ _skew(r) @ w
        jac[..., :, Chi.ALPHA1] = np.einsum("...ij,...j->...i", rot, dr1)
        jac[..., :, Chi.ALPHA2] = np.einsum("...ij,...j->...i", rot, dr2)
        return jac

    def tip_pose(self, chi) -> tuple[np.ndarray, np.ndarray]:
        """(tip_enu_m (..., 3), R_enu_band (..., 3, 3)): the band centre at the tip of link 2 and the band frame."""
        chi, rot, _, elbow, _, q12 = self._link_geometry(chi)
        tip_body = elbow - np.asarray(self.params.link2_length_m)[..., None] * q12[..., :, 2]
        tip = chi[..., Chi.POS] + np.einsum("...ij,...j->...i", rot, tip_body)
        return tip, rot @ q12 @ _LINK2_FROM_BAND


    def frame_chain(self, chi) -> tuple[tuple[str, str, np.ndarray, np.ndarray], ...]:
        """The kinematic chain world → base → link1 → link2 → band as (parent, child, translation
        (..., 3), rotation q_wxyz (..., 4)) of each child in its parent, for a viewer's transforms."""
        chi = np.asarray(chi, dtype=float)
        p = self.params
        shape = chi.shape[:-1]
        down = np.array([0.0, 0.0, -1.0])  # each link points down its own −z

        def fixed(v: np.ndarray) -> np.ndarray:
            return np.broadcast_to(v, shape + v.shape[-1:]) if shape else v

        return (("world", "base", chi[..., Chi.POS], euler_zyx_to_quat(chi[..., Chi.RPY])),
                ("base", "link1", fixed(_shoulder_in_base(p)), _quat_y(chi[..., Chi.ALPHA1])),
                ("link1", "link2", fixed(np.asarray(p.link1_length_m)[..., None] * down), _quat_y(chi[..., Chi.ALPHA2])),
                ("link2", "band", fixed(np.asarray(p.link2_length_m)[..., None] * down), fixed(_Q_LINK2_FROM_BAND)))

    @property
    def payload_in_link2_m(self) -> tuple[float, float, float]:
        """A held payload's centre in link 2's frame."""
        return (0.0, 0.0, -(self.params.link2_length_m + self.params.payload_offset_m))


def _shoulder_in_base(p: ModelParams) -> np.ndarray:
    """The shoulder in the base frame, (3,) or (..., 3) when the trials of a batch differ."""
    sx, sz = p.shoulder_offset_m[0], p.shoulder_offset_m[2]
    return _stack((sx, 0.0, sz), np.broadcast_shapes(np.shape(sx), np.shape(sz)))


def _quat_y(angle: np.ndarray) -> np.ndarray:
    if np.ndim(angle) == 0:
        half = 0.5 * float(angle)
        return np.array([math.cos(half), 0.0, math.sin(half), 0.0])
    half = 0.5 * np.asarray(angle, dtype=float)
    zero = np.zeros_like(half)
    return np.stack([np.cos(half), zero, np.sin(half), zero], -1)


def _rot_y(angle: np.ndarray) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    one, zero = np.ones_like(c), np.zeros_like(c)
    return np.stack([np.stack([c, zero, s], -1), np.stack([zero, one, zero], -1), np.stack([-s, zero, c], -1)], -2)


def _skew(v: np.ndarray) -> np.ndarray:
    x, y, z = v[..., 0], v[..., 1], v[..., 2]
    zero = np.zeros_like(x)
    return np.stack([np.stack([zero, -z, y], -1), np.stack([z, zero, -x], -1), np.stack([-y, x, zero], -1)], -2)
