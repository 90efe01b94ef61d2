"""The simulated UAM: the true vehicle, integrated at a fixed step.

Rigid-body dynamics are the Euler–Lagrange model of ``companion/model.py`` with the *true*
parameters: those of the ``TruthVehicle`` (sim/truth.py; the nominal vehicle file when none is
given), and the grasped object's mass at the tip while the band holds it. The controllers never
see either. Integration is semi-implicit Euler at ``cfg.sim.physics_rate_hz``
(1 kHz by default): χ̇ ← χ̇ + dt·χ̈(χ, χ̇, forces), then χ ← χ + dt·χ̇.

Forces, all evaluated at the start of each step:

* **Rotors**, PX4 quad X (body FLU, ``a = L/√2``)::

      rotor  position   spin (from above)   yaw torque on the body
      1      ( a, −a)   CCW                 −k·f1
      2      (−a,  a)   CCW                 −k·f2
      3      ( a,  a)   CW                  +k·f3
      4      (−a, −a)   CW                  +k·f4

  positions taken from the true COM (the truth's ``com_offset_m``); an autopilot's normalised
  motor commands (``set_motor_outputs``) become thrust targets through each rotor's true thrust
  per unit command (``thrust_max_n`` × the truth's ``rotor_thrust_scale``), clipped to that
  maximum; first-order lag with each rotor's true time constant (exact discretisation); thrust
  along body +z at the rotor, ``k = torque_ratio_m``. The rotor wrench is applied in body axes,
  the same generalised forces as τp = R·[0, 0, Σf], τq = Wᵀ τ_body.
* **Aerodynamics** (``cfg.sim.aero``, with the disturbances): each rotor's thrust gains by
  Cheeseman–Bennett's ground effect over the floor and over a lying object's stand; bluff-body
  and rotor (induced) drag grow with speed; the rotors' wake presses on the arm and on a held
  payload in proportion to thrust and to the span that lies under the discs, so it grows with the
  arm's angle (``_aero``). A held payload does not swing: the band wraps the cylinder around its
  own axis, so the object's COM sits at the band centre and a rotation of it inside the band
  moves no mass (DER); a grasp that slips is the break-away below.
* **Ground**: a penalty spring-damper with friction at the four landing-gear feet
  (``FOOT_POSITIONS_BODY_M``). ``cfg.sim.ground_stiffness_n_m`` / ``ground_damping_n_s_m`` are
  the whole vehicle's, shared equally by the four feet (ASM: per-foot damping of the full value
  would make the roll mode unstable at 1 kHz). Friction is a stick-slip spring ("bristle") at
  each foot (stiffness as the normal, damping ``FRICTION_DAMPING_FRACTION`` of it), capped at
  μ·F_n, so a vehicle at rest does not creep. The floor is z = 0. The arm does not touch the
  floor. These are stable at the default 1 kHz; a much lower physics rate needs softer ground.
* **Wind** (off unless ``cfg.sim.disturbances_enabled``): a steady world force plus a
  first-order (Ornstein–Uhlenbeck) gust per axis with the configured std and time constant,
  at the base COM, from each trial's own seeded stream.
* **Joint servos** (XM430-W210-T), viscous friction ``viscous_friction_nm_s`` and end stops at
  ``alphaN_limits_rad`` (stiff springs, ASM) in every mode:

  - current mode: τ = K_t · clip(goal current, ±current_limit_a), limited by the speed–torque
    line of the motor, τ ∈ [−τ_stall(1 + ω/ω0), τ_stall(1 − ω/ω0)] (stall torque and no-load
    speed SRC, the straight line ASM);
  - position mode: the servo's own position controller with its factory gains: Position P Gain
    800 → K_PP = 800/128 PWM units per pulse, I and D gains 0 (SRC: e-Manual, control table
    and gain conversion), PWM limit 885 = 100 % (SRC), 4096 pulses per turn (SRC); the PWM
    duty d drives the motor as τ = τ_stall (d − ω/ω0) (ASM: a DC motor at its supply voltage).
    Current Limit applies only in the current-based modes (SRC), so not here. The servo closes
    its loop on its encoder at the output shaft; the link sits off it by the truth's horn and
    bracket flex (compliance × motor torque) and half its gear backlash taken up in the
    torque's direction, and the encoder (``servo_angle_rad``) is what the arm's driver reads.

* **Object and gripper**: the scene's objects sit still on their supports. When the band centre
  (the tip of link 2) is near one, ``sim.gripper.band_contact`` gives the compressive contact;
  the force the band bears (``GripperModel.reaction``) acts on the vehicle as J_tipᵀ F. The
  gripper event model and its spool are stepped in the order sim/gripper.py gives. On
  CLOSED_HOLDING the object's mass and inertia (a solid cylinder, its axis along link 2 — ASM)
  join link 2 at ``cfg.payload.offset_m`` beyond the tip; the capture conserves the generalised
  momentum; the object leaves the world. When the band opens (or the payload breaks away) it is
  let go with the tip's velocity and falls to the floor; the landing point is recorded
  (``payload_landed`` event, ``landed_enu_m``; the cylinder lands lying, ASM). A standing object
  pushed sideways harder than ``SceneObject.tipping_force_n`` is reported (``object_toppled``);
  it is not moved. The gripper model is stepped only when something can happen (an object near
  the band, the band curling or opening, the spool driven, a held payload loaded near its
  break-away force); the time of the skipped steps is passed on with the next call.

Events (``events``: (t_s, kind, detail), detail["trial"] = the index in a batch): the gripper's
(``triggered`` with offset, force and activation time, ``closed_holding``, ``closed_empty``,
``broke_away``, ``released``, ``rearmed``), ``payload_attached``, ``payload_released``,
``payload_landed``, ``object_toppled``, ``liftoff``, ``touchdown``.

Batches: ``batch_shape`` steps that many independent trials at once, each with its own state and
random stream; they share the config and the scene, or each has its own true vehicle, draught,
gusts and objects' places and masses (``Plant``). ``seed`` is one integer (trial k of the
flattened batch uses ``seed + k``) or an integer array of the batch shape. A single trial
(``batch_shape=()``) runs on Python floats and ``math`` for speed; a batch on numpy arrays —
one code path written for both.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Sequence

import numpy as np

from companion import _uam_dynamics as gen
from companion.config import VehicleConfig, with_changes
from companion.errors import ConfigError, InputRejected, field_error
from companion.frames import euler_zyx_to_quat, euler_zyx_to_rotmat
from companion.model import ModelParams, UamModel, per_trial
from companion.types import Chi, JointMode, ObjectPose
from companion.validation import finite_float, finite_vector, require_finite_array

from ._ops import ArrayOps, FloatOps, one_per_trial
from .gripper import BandContact, BandState, GripperModel, SceneObject, SpoolModel, band_contact
from .truth import TruthVehicle, nominal_truth

# Landing gear: four feet, body FLU, m (ASM). 28 cm below the base COM, so that the folded arm at
# α = (0°, 110°) (lowest point: the elbow, 0.23 m below) clears the floor by 5 cm; also at (0°, 90°).
FOOT_POSITIONS_BODY_M = ((0.16, 0.16, -0.28), (0.16, -0.16, -0.28), (-0.16, 0.16, -0.28), (-0.16, -0.16, -0.28))
ROTOR_X_UNITS = (1.0, -1.0, 1.0, -1.0)
ROTOR_Y_UNITS = (-1.0, 1.0, 1.0, -1.0)
ROTOR_YAW_SIGN = (-1.0, -1.0, 1.0, 1.0)
XM430_POSITION_P_GAIN = 800  # SRC: control-table default of Position P Gain (84)
XM430_PWM_LIMIT = 885  # SRC: PWM Limit (36) default, 100 %
XM430_PULSES_PER_REV = 4096  # SRC
POSITION_DUTY_PER_RAD = (XM430_POSITION_P_GAIN / 128.0) * XM430_PULSES_PER_REV / (2.0 * math.pi) / XM430_PWM_LIMIT  # DER ≈ 4.6
JOINT_STOP_STIFFNESS_NM_RAD = 50.0  # ASM
JOINT_STOP_DAMPING_NM_S = 0.5  # ASM
SPOOL_SUPPLY_V = 7.4  # ASM: the Jrk's supply, a 2S pack (the opening routine's reference condition)
FRICTION_EPS_N = 1e-12
# ASM: the friction spring's damping relative to the normal damping; with the full value the
# pitch–arm mode of the vehicle resting on the floor oscillates at the step rate (1 kHz).
FRICTION_DAMPING_FRACTION = 0.5
BACKLASH_TORQUE_NM = 0.02  # ASM: the torque over which the gear play is taken up
NEAR_MARGIN_M = 0.02  # band contact is evaluated only this close to an object's bounding sphere
RANDOM_BLOCK = 1024  # gust noise drawn per trial in blocks of this many steps


@dataclass(frozen=True)
class Scene:
    """Where the vehicle starts and what is in the room.

    ``start_pos_enu_m`` is the base COM; a z below the resting height (e.g. 0) means *resting on
    the floor* at that x, y (the plant sets z so that the landing gear carries the weight, rotors
    idle). A z above it starts in the air, hovering: the rotors start at the thrust that carries
    the vehicle (their commands likewise), the arm held in position mode at ``start_alpha_rad``.
    """

    start_pos_enu_m: tuple[float, ...] = (0.0, 0.0, 0.0)
    start_yaw_rad: float = 0.0
    start_alpha_rad: tuple[float, ...] = (0.0, math.radians(110.0))  # SRC: scenario 1 take-off pose
    objects: tuple[SceneObject, ...] = field(default_factory=tuple)

    def __post_init__(self) -> None:
        object.__setattr__(self, "start_pos_enu_m", finite_vector("scene.start_pos_enu_m", self.start_pos_enu_m, 3))
        object.__setattr__(self, "start_yaw_rad", finite_float("scene.start_yaw_rad", self.start_yaw_rad, -7.0, 7.0))
        object.__setattr__(self, "start_alpha_rad", finite_vector("scene.start_alpha_rad", self.start_alpha_rad, 2, -3.2, 3.2))
        objects = tuple(self.objects)
        for i, obj in enumerate(objects):
            if not isinstance(obj, SceneObject):
                raise field_error(f"scene.objects[{i}]", obj, "must be a SceneObject")
        object.__setattr__(self, "objects", objects)


def cylinder_inertia_link2_kgm2(obj: SceneObject) -> tuple[float, float, float]:
    """A solid cylinder about its centre, its axis along link 2 (link-2 z): (Ixx, Iyy, Izz) (DER)."""
    m, r, length = obj.mass_kg, obj.radius_m, obj.length_m
    across = m * (3.0 * r * r + length * length) / 12.0
    return across, across, 0.5 * m * r * r


def _finite(name: str, value, shape: tuple[int, ...], width: int):
    """Validated command columns: ``width`` floats (one trial) or arrays of the batch shape."""
    arr = require_finite_array(name, value)
    if not shape and arr.shape == (width,):  # one trial's command, already one row
        return arr.tolist()
    try:
        arr = np.broadcast_to(arr, shape + (width,))
    except ValueError:
        raise InputRejected(f"{name} has shape {arr.shape}: must broadcast to {shape + (width,)}") from None
    return arr.tolist() if not shape else [arr[..., k].copy() for k in range(width)]


class Plant:
    """The true vehicle (see the module docstring); ``step`` advances every trial by dt.

    ``cfg``, ``scene`` and ``truth`` are each one for every trial, or, for a batch, a sequence of
    one per trial of the flattened batch: trials may differ in their true vehicle, in the draught
    and gusts (``sim.wind``'s ``steady_n`` and ``gust_std_n``) and in where each object lies and
    what it weighs; everything else they share (``ConfigError`` otherwise).
    """

    def __init__(self, cfg: VehicleConfig | Sequence[VehicleConfig], scene: Scene | Sequence[Scene], seed=0,
                 batch_shape: tuple[int, ...] = (), truth: TruthVehicle | Sequence[TruthVehicle] | None = None):
        self.batch_shape = tuple(int(n) for n in batch_shape)
        shape = self.batch_shape
        cfgs, scenes, truths = _trial_inputs(cfg, scene, truth, shape)
        self.truths = tuple(truths)
        true = truths[0].vehicle
        # the true physical figures; every other section (simulator, gripper, joints) is ``cfg``'s
        cfg = with_changes(cfgs[0], body=true.body, link1=true.link1, link2=true.link2)
        self.cfg = cfg
        self.scene = scene
        self._ops = ArrayOps if shape else FloatOps
        ops = self._ops
        self.dt_s = 1.0 / cfg.sim.physics_rate_hz
        self._step_count = 0
        self.events: list[tuple[float, str, dict]] = []
        self._cache: dict[str, object] = {}

        trials = [_trial_figures(c, t, s, self.dt_s) for c, t, s in zip(cfgs, truths, scenes)]
        fig = {key: per_trial([f[key] for f in trials], shape) for key in trials[0] if key != "params"}
        params = [f["params"] for f in trials]
        self._params = params[0] if len(params) == 1 else ModelParams.across(params, shape)
        self._held_mass_kg = np.zeros(shape)
        self._held_inertia_kgm2 = np.zeros(shape + (3,))
        self._held_object = np.full(shape, -1)
        self._held_diameter_m = np.zeros(shape)
        self._held_length_m = np.zeros(shape)
        self._set_model()

        # rotors, placed from the true COM; each figure a float, or an array where trials differ
        self._rotor_xy_m = fig["rotor_xy_m"]
        self._lag_gains = fig["lag_gains"]
        self.rotor_thrust_max_n = fig["rotor_thrust_max_n"]
        self._feet_m = fig["feet_m"]
        self._com_offset_m = fig["com_offset_m"]
        aero = cfg.sim.aero
        self._aero_on = aero.enabled and cfg.sim.disturbances_enabled
        self._ground_effect = self._aero_on and aero.ground_effect
        self._rotor_plane_z_m = fig["rotor_plane_z_m"]
        self._rotor_reach_m = fig["rotor_reach_m"]
        self._wake_bands_m = fig["wake_bands_m"]
        disc_area_m2 = math.pi * aero.prop_radius_m ** 2
        # κ·Cd·q per square metre facing the wake, per newton of total thrust (q = f/A of each rotor, f = Σf/4)
        self._downwash_pa_per_n = aero.downwash_exposure * aero.drag_coefficient / (4.0 * disc_area_m2)
        self._stand_tops = fig["stand_tops"]
        self._servo_compliance_rad_per_nm = fig["servo_compliance_rad_per_nm"]
        self._servo_half_backlash_rad = fig["servo_half_backlash_rad"]
        self._servo_flex = bool(np.any(self._servo_compliance_rad_per_nm) or np.any(self._servo_half_backlash_rad))

        # ground: the vehicle's totals shared by the feet
        n_feet = len(self._feet_m)
        self._foot_k = cfg.sim.ground_stiffness_n_m / n_feet
        self._foot_c = cfg.sim.ground_damping_n_s_m / n_feet
        self._foot_ct = FRICTION_DAMPING_FRACTION * self._foot_c
        self._anchors = None  # (x, y) per foot while any foot touches

        # state
        start = scenes[0]  # trials share where the vehicle starts
        x0, y0, z0 = start.start_pos_enu_m
        a1, a2 = start.start_alpha_rad
        weight_n = self._params.total_mass_kg * self._params.g_m_s2
        foot_z = self._feet_m[0][2]
        rest_z = -foot_z - weight_n / cfg.sim.ground_stiffness_n_m
        airborne = z0 > -foot_z
        chi0 = (x0, y0, ops.where(airborne, z0, rest_z), 0.0, 0.0, start.start_yaw_rad, a1, a2)
        self._q = [ops.full(v, shape) for v in chi0]
        self._dq = [ops.full(0.0, shape) for _ in range(8)]
        self._dd = [ops.full(0.0, shape) for _ in range(8)]
        hover = [ops.where(airborne, ops.minimum(weight_n / 4.0, f_max), 0.0) for f_max in self.rotor_thrust_max_n]
        self._thrust = [ops.full(f, shape) for f in hover]
        self._thrust_cmd = [ops.full(f, shape) for f in hover]
        self._joint_mode = JointMode.POSITION
        self._joint_goal = [ops.full(a1, shape), ops.full(a2, shape)]
        self._joint_current = [ops.full(0.0, shape), ops.full(0.0, shape)]
        self._joint_motor_nm = [ops.full(0.0, shape), ops.full(0.0, shape)]
        self._on_ground = np.full(shape, np.logical_not(airborne)) if shape else not airborne

        # wind, per trial
        wind = cfg.sim.wind
        self._wind_on = cfg.sim.disturbances_enabled
        seeds = np.broadcast_to(np.asarray(seed, dtype=np.int64), shape) if np.ndim(seed) else \
            (int(seed) + np.arange(int(np.prod(shape)), dtype=np.int64)).reshape(shape)
        self.seeds = seeds
        self._rngs = [np.random.default_rng(int(s)) for s in np.ravel(seeds)]
        self._noise_block = None
        self._noise_index = RANDOM_BLOCK
        self._steady_wind_n = fig["steady_wind_n"]
        gust_std_n = fig["gust_std_n"]
        self._gust_a = math.exp(-self.dt_s / wind.gust_time_constant_s)
        self._gust_b = gust_std_n * math.sqrt(1.0 - self._gust_a ** 2)
        self._gust = [ops.full(0.0, shape) for _ in range(3)]
        if self._wind_on:
            first = self._noise()
            self._gust = [gust_std_n * n for n in first]

        # objects, gripper, spool
        self._objects = scenes[0].objects  # their kinds and sizes; centres and masses per trial:
        self._object_centres_enu_m = fig["object_centres_enu_m"]
        self._object_centre_arrays = [self._vector(c) for c in self._object_centres_enu_m]
        self._object_masses_kg = fig["object_masses_kg"]
        self._object_inertias_kgm2 = [self._vector(i) for i in fig["object_inertias_kgm2"]]
        self._trial_objects = [objs[0] if len(objs) == 1 else np.array(objs, dtype=object).reshape(shape)
                               for objs in zip(*(s.objects for s in scenes))]
        self._present = [np.ones(shape, dtype=bool) for _ in self._objects]
        self._falling: list[dict] = []
        self.landed_enu_m = np.full(shape + (3,), np.nan)
        self.gripper = GripperModel(cfg.gripper, batch_shape=shape)
        self.spool = SpoolModel(cfg.gripper, SPOOL_SUPPLY_V, batch_shape=shape)
        self._spool_duty = np.zeros(shape)
        self._spool_active = False
        self._gripper_pending_dt_s = 0.0
        self._contact_object = np.full(shape, -1)
        self._trigger_object = np.full(shape, -1)
        self._toppled = [np.zeros(shape, dtype=bool) for _ in self._objects]
        self.contact: BandContact | None = None
        self._gripper_busy = False
        self._spool_driven = False

    # --- commands ------------------------------------------------------------------------------

    def set_rotor_thrust_cmd(self, thrust_n) -> None:
        """Per-rotor thrust targets (..., 4), N, PX4 quad-X order; each clipped to its rotor's true maximum."""
        clip = self._ops.clip
        self._thrust_cmd = [clip(v, 0.0, f_max) for v, f_max in
                            zip(_finite("thrust_n", thrust_n, self.batch_shape, 4), self.rotor_thrust_max_n)]

    def set_motor_outputs(self, outputs) -> None:
        """Normalised motor commands (..., 4), 0..1, PX4 quad-X order, as an autopilot's mixer
        sends them: each rotor's true thrust per unit command (the truth's) turns them into thrust."""
        clip = self._ops.clip
        self._thrust_cmd = [clip(v, 0.0, 1.0) * f_max for v, f_max in
                            zip(_finite("motor outputs", outputs, self.batch_shape, 4), self.rotor_thrust_max_n)]

    def set_joint_goal(self, mode, value) -> None:
        """Current mode: goal currents (..., 2), A; position mode: goal angles (..., 2), rad.
        ``mode`` is one ``JointMode``, or for a batch one per trial (an array of their values)."""
        if np.ndim(mode) and self.batch_shape:
            modes = np.broadcast_to(np.asarray([JointMode(m).value for m in np.ravel(mode)]).reshape(np.shape(mode)),
                                    self.batch_shape)
            current = modes == JointMode.CURRENT.value
            mode = JointMode.CURRENT if current.all() else JointMode.POSITION if not current.any() else current
        else:
            mode = JointMode(mode)
        self._joint_goal = _finite("joint goal", value, self.batch_shape, 2)
        self._joint_mode = mode

    def set_spool_duty(self, duty) -> None:
        """The opening motor's duty cycle, −1..1 (+ winds the line in)."""
        arr = require_finite_array("spool duty", duty)
        self._spool_duty = np.broadcast_to(np.clip(arr, -1.0, 1.0), self.batch_shape).copy()
        self._spool_driven = bool(np.any(self._spool_duty != 0.0))

    # --- stepping ------------------------------------------------------------------------------

    def step(self, n_steps: int = 1) -> None:
        for _ in range(n_steps):
            self._step_once()

    @property
    def t_s(self) -> float:
        return self._step_count * self.dt_s

    def _noise(self):
        """Three standard normals per trial from each trial's own stream."""
        if self._noise_index >= RANDOM_BLOCK:
            draws = [rng.standard_normal((RANDOM_BLOCK, 3)) for rng in self._rngs]
            if self.batch_shape:
                block = np.stack(draws, axis=1).reshape((RANDOM_BLOCK,) + self.batch_shape + (3,))
                self._noise_block = [[block[i, ..., k] for k in range(3)] for i in range(RANDOM_BLOCK)]
            else:
                self._noise_block = draws[0].tolist()
            self._noise_index = 0
        sample = self._noise_block[self._noise_index]
        self._noise_index += 1
        return sample

    def _step_once(self) -> None:
        ops = self._ops
        dt = self.dt_s
        cfg = self.cfg
        q, dq = self._q, self._dq
        x, y, z, _, _, _, a1, a2 = q
        dx, dy, dz, _, _, _, da1, da2 = dq
        trig, rot, (wx, wy, wz) = self._pose_terms()
        r00, r01, r02, r10, r11, r12, r20, r21, r22 = rot

        # rotors: lag toward the (already clipped) commands, wrench in body axes
        t1, t2, t3, t4 = (t + lag * (c - t) for t, c, lag in zip(self._thrust, self._thrust_cmd, self._lag_gains))
        self._thrust = [t1, t2, t3, t4]
        (x1, y1), (x2, y2), (x3, y3), (x4, y4) = self._rotor_xy_m
        k_yaw = cfg.rotors.torque_ratio_m
        tbz = k_yaw * (t3 + t4 - t1 - t2)
        if self._ground_effect:
            g1, g2, g3, g4 = self._ground_effect_gains(ops, z, rot)
            t1, t2, t3, t4 = g1 * t1, g2 * t2, g3 * t3, g4 * t4
        fbz = t1 + t2 + t3 + t4
        tbx = y1 * t1 + y2 * t2 + y3 * t3 + y4 * t4  # r × (0, 0, f) = (y f, −x f, 0)
        tby = -(x1 * t1 + x2 * t2 + x3 * t3 + x4 * t4)

        # world force at the COM and world torque about it
        fwx = fwy = fwz = 0.0
        twx = twy = twz = 0.0
        if self._wind_on:
            ga, gb = self._gust_a, self._gust_b
            n = self._noise()
            gx, gy, gz = self._gust
            self._gust = [ga * gx + gb * n[0], ga * gy + gb * n[1], ga * gz + gb * n[2]]
            steady = self._steady_wind_n
            fwx, fwy, fwz = steady[0] + gx, steady[1] + gy, steady[2] + gz

        # ground contact at the feet
        lowest = None
        for fx_b, fy_b, fz_b in self._feet_m:
            zf = z + r20 * fx_b + r21 * fy_b + r22 * fz_b
            lowest = zf if lowest is None else ops.minimum(lowest, zf)
        touching = ops.any(lowest < 0.0)
        if touching:
            gfx, gfy, gfz, gtx, gty, gtz, on_ground = self._ground(ops, x, y, z, dx, dy, dz, wx, wy, wz, rot)
            fwx, fwy, fwz = fwx + gfx, fwy + gfy, fwz + gfz
            twx, twy, twz = twx + gtx, twy + gty, twz + gtz
        else:
            self._anchors = None
            on_ground = lowest < 0.0
        self._note_ground(on_ground)

        # joints
        tau1, tau2 = self._joint_torques(ops, a1, a2, da1, da2)

        # object contact, gripper and spool; the band force as J_tipᵀ F
        band = self._gripper_stage(trig, rot, (wx, wy, wz))
        dq = self._dq  # a capture changes the rates (momentum kept) and the model

        if self._aero_on:
            (afx, afy, afz), (dfx, dfy, dfz, dtx, dty, dtz, dt1, dt2) = self._aero(ops, trig, rot, fbz)
            fwx, fwy, fwz = fwx + afx, fwy + afy, fwz + afz
            tbx, tby, tbz, tau1, tau2 = tbx + dtx, tby + dty, tbz + dtz, tau1 + dt1, tau2 + dt2
        else:
            dfx = dfy = dfz = 0.0

        # body wrench: rotors (+ the aerodynamic body forces) + Rᵀ (world force, world torque)
        fbx = dfx + r00 * fwx + r10 * fwy + r20 * fwz
        fby = dfy + r01 * fwx + r11 * fwy + r21 * fwz
        fbz = fbz + dfz + r02 * fwx + r12 * fwy + r22 * fwz
        tbx = tbx + r00 * twx + r10 * twy + r20 * twz
        tby = tby + r01 * twx + r11 * twy + r21 * twz
        tbz = tbz + r02 * twx + r12 * twy + r22 * twz
        if band is not None:
            fbx, fby, fbz, tbx, tby, tbz = fbx + band[0], fby + band[1], fbz + band[2], tbx + band[3], tby + band[4], tbz + band[5]
            tau1, tau2 = tau1 + band[6], tau2 + band[7]

        dd = gen.forward_dynamics_body_wrench(trig, dq, (fbx, fby, fbz, tbx, tby, tbz, tau1, tau2), self.model.constants)
        self._dd = dd
        dq_new = [v + dt * acc for v, acc in zip(dq, dd)]
        self._dq = dq_new
        self._q = [p + dt * v for p, v in zip(q, dq_new)]
        self._step_count += 1
        self._cache.clear()
        if self._falling:
            self._land_fallen_objects()

    def _pose_terms(self):
        """Sines and cosines (the generated code's ``tr``), R = Rz(ψ)Ry(θ)Rx(φ) row-major, ω_body = W η̇."""
        sin, cos = self._ops.sin, self._ops.cos
        phi, th, psi = self._q[Chi.RPY]
        a1, a2 = self._q[Chi.ALPHA]
        dphi, dth, dpsi = self._dq[Chi.RPY]
        sphi, cphi, sth, cth, spsi, cpsi = sin(phi), cos(phi), sin(th), cos(th), sin(psi), cos(psi)
        trig = (sphi, cphi, sth, cth, spsi, cpsi, sin(a1), cos(a1), sin(a1 + a2), cos(a1 + a2))
        rot = (cpsi * cth, cpsi * sth * sphi - spsi * cphi, cpsi * sth * cphi + spsi * sphi,
               spsi * cth, spsi * sth * sphi + cpsi * cphi, spsi * sth * cphi - cpsi * sphi,
               -sth, cth * sphi, cth * cphi)
        omega = (dphi - sth * dpsi, cphi * dth + sphi * cth * dpsi, cphi * cth * dpsi - sphi * dth)
        return trig, rot, omega

    # --- forces --------------------------------------------------------------------------------

    def _ground_effect_gains(self, ops, z, rot):
        """Each rotor's thrust gain over the surface below it (Cheeseman & Bennett 1955, SRC):
        1 / (1 − (R / 4d)²), d the rotor's height above the floor, held at ≥ R/2 (gain ≤ 4/3),
        below which the formula is not meant to hold. A stand's top, smaller than a disc, adds
        its own gain over the share of the disc's width it lies under (ASM: linear in the overlap
        of the disc's and the top's spans, so the thrust changes smoothly across its edge)."""
        aero = self.cfg.sim.aero
        radius = aero.prop_radius_m
        r00, r01, r02, r10, r11, r12, r20, r21, r22 = rot
        hz = self._rotor_plane_z_m
        gains = []
        x, y = self._q[Chi.X], self._q[Chi.Y]
        reach = self._rotor_reach_m + radius + aero.stand_top_radius_m
        stands = [stand for stand in self._stand_tops
                  if ops.any((x - stand[1]) ** 2 + (y - stand[2]) ** 2 < reach * reach)]
        for rx, ry in self._rotor_xy_m:
            height = z + r20 * rx + r21 * ry + r22 * hz
            gain = _cheeseman_bennett(ops, radius, height)
            for top_z, cx, cy in stands:
                px, py = x + r00 * rx + r01 * ry + r02 * hz, y + r10 * rx + r11 * ry + r12 * hz
                distance = ops.sqrt((px - cx) ** 2 + (py - cy) ** 2)
                overlap = ops.clip((radius + aero.stand_top_radius_m - distance) / (2.0 * radius), 0.0, 1.0)
                if ops.any(overlap > 0.0):
                    gain = gain + overlap * ops.pos(_cheeseman_bennett(ops, radius, height - top_z) - gain)
            gains.append(gain)
        return gains

    def _aero(self, ops, trig, rot, rotor_thrust_n):
        """Drag and the rotors' downwash (see ``AeroConfig``): the world force at the COM and the
        body wrench + joint torques of the wake on the arm and on a held payload.

        * bluff-body drag −½ρ·CdA·|v|·v (world) and the rotors' induced drag −c·(Σf/g)·v in
          the rotor plane (body x, y) — both grow with speed;
        * downwash: the fully developed wake of a rotor carries the dynamic pressure q = f/A
          (momentum theory, SRC: v_wake = 2v_i, v_i² = f/(2ρA)). The arm hangs in the body's
          x–z plane, between the discs (they span |y| from a − R), where the four wakes' edges
          meet: a link takes κ·q·Cd·w (κ the exposure, ASM) per metre of its horizontal span that
          lies within the rotors' x-span (a ± R, front and rear), downward in the body, at that
          span's middle, and a held cylinder (its axis along link 2) κ·q·Cd·D per metre of its
          own. It grows with the arm's angle (none when the arm hangs straight down, most when it
          is level) and with thrust.
        """
        aero = self.cfg.sim.aero
        dq = self._dq
        vx, vy, vz = dq[Chi.X], dq[Chi.Y], dq[Chi.Z]
        speed = ops.sqrt(vx * vx + vy * vy + vz * vz)
        k_bluff = 0.5 * aero.air_density_kg_m3 * aero.body_drag_area_m2 * speed
        r00, r01, r02, r10, r11, r12, r20, r21, r22 = rot
        bvx = r00 * vx + r10 * vy + r20 * vz
        bvy = r01 * vx + r11 * vy + r21 * vz
        k_induced = aero.rotor_drag_per_s * rotor_thrust_n / self._params.g_m_s2
        world = (-k_bluff * vx, -k_bluff * vy, -k_bluff * vz)

        p = self._params
        s1, c1, s12, c12 = trig[6:10]
        sx, sz = p.shoulder_offset_m[0], p.shoulder_offset_m[2]
        elbow = (sx - p.link1_length_m * s1, sz - p.link1_length_m * c1)
        tip = (elbow[0] - p.link2_length_m * s12, elbow[1] - p.link2_length_m * c12)
        pressure_pa = self._downwash_pa_per_n * rotor_thrust_n  # κ·Cd·q
        f1, m1 = self._exposed_span(ops, (sx, sz), elbow)
        f2, m2 = self._exposed_span(ops, elbow, tip)
        down1, down2 = pressure_pa * aero.arm_width_m * f1, pressure_pa * aero.arm_width_m * f2
        down_p = 0.0
        if self._any_held:
            # the held cylinder along link 2, centred on the band: its length spans body x
            half_x, half_z = 0.5 * self._held_length_m * s12, 0.5 * self._held_length_m * c12
            exposed, _ = self._exposed_span(ops, (tip[0] + half_x, tip[1] + half_z), (tip[0] - half_x, tip[1] - half_z))
            down_p = pressure_pa * self._held_diameter_m * exposed
        # a downward body force F at (px, 0, pz): body torque y = px·F; joint torques from the
        # joint to the point (d_x, d_z): τ = d_x·F (the _tip_wrench formula with f = (0, 0, −F))
        p1x = sx + m1 * (elbow[0] - sx)
        p2x = elbow[0] + m2 * (tip[0] - elbow[0])
        down = down1 + down2 + down_p
        tby = down1 * p1x + down2 * p2x + down_p * tip[0]
        tau1 = down1 * (p1x - sx) + down2 * (p2x - sx) + down_p * (tip[0] - sx)
        tau2 = down2 * (p2x - elbow[0]) + down_p * (tip[0] - elbow[0])
        body = (-k_induced * bvx, -k_induced * bvy, -down, 0.0, tby, 0.0, tau1, tau2)
        return world, body

    def _exposed_span(self, ops, start, end):
        """The horizontal span (m) of the segment start → end (body x, z) within the rotors'
        x-span (front and rear), and where its middle lies along the segment (0..1)."""
        (lo, hi), (rear_lo, rear_hi) = self._wake_bands_m
        x0, x1 = start[0], end[0]
        left, right = ops.minimum(x0, x1), ops.maximum(x0, x1)
        front_lo, front_hi = ops.maximum(left, lo), ops.minimum(right, hi)
        back_lo, back_hi = ops.maximum(left, rear_lo), ops.minimum(right, rear_hi)
        front, back = ops.pos(front_hi - front_lo), ops.pos(back_hi - back_lo)
        span = front + back
        middle_x = (front * (front_lo + front_hi) + back * (back_lo + back_hi)) / (2.0 * ops.maximum(span, 1e-9))
        run = x1 - x0
        run = ops.where(run * run > 1e-18, run, 1e-9)
        return span, ops.clip((middle_x - x0) / run, 0.0, 1.0)

    def _ground(self, ops, x, y, z, dx, dy, dz, wx, wy, wz, rot):
        """Total world force and torque (about the COM) of the feet on the floor, and on_ground."""
        r00, r01, r02, r10, r11, r12, r20, r21, r22 = rot
        k, c, ct = self._foot_k, self._foot_c, self._foot_ct
        mu = self.cfg.sim.ground_friction
        # angular velocity in the world
        owx = r00 * wx + r01 * wy + r02 * wz
        owy = r10 * wx + r11 * wy + r12 * wz
        owz = r20 * wx + r21 * wy + r22 * wz
        feet = []
        for fx_b, fy_b, fz_b in self._feet_m:
            ox = r00 * fx_b + r01 * fy_b + r02 * fz_b
            oy = r10 * fx_b + r11 * fy_b + r12 * fz_b
            oz = r20 * fx_b + r21 * fy_b + r22 * fz_b
            feet.append((ox, oy, oz, x + ox, y + oy, z + oz))
        if self._anchors is None:
            self._anchors = [(px, py) for _, _, _, px, py, _ in feet]
        elif self.batch_shape and not np.all(self._on_ground):
            # a trial none of whose feet touched last step starts its springs here, as a lone trial does
            fresh = ~self._on_ground
            self._anchors = [(np.where(fresh, px, ax), np.where(fresh, py, ay))
                             for (_, _, _, px, py, _), (ax, ay) in zip(feet, self._anchors)]
        sfx = sfy = sfz = stx = sty = stz = 0.0
        on_ground = None
        anchors = []
        for (ox, oy, oz, px, py, pz), (ax, ay) in zip(feet, self._anchors):
            vx = dx + owy * oz - owz * oy
            vy = dy + owz * ox - owx * oz
            vz = dz + owx * oy - owy * ox
            depth = -pz
            contact = depth > 0.0
            fn = ops.pos(k * depth - c * vz) * contact
            # stick-slip friction: a spring to the anchor, capped at μ·F_n (the anchor slides along)
            ex, ey = px - ax, py - ay
            sx_, sy_ = -k * ex, -k * ey
            tx_, ty_ = sx_ - ct * vx, sy_ - ct * vy
            limit = mu * fn
            scale = limit / ops.max3(ops.sqrt(tx_ * tx_ + ty_ * ty_), limit, FRICTION_EPS_N)
            fx, fy = scale * tx_, scale * ty_
            anchors.append((px - scale * ex, py - scale * ey))
            sfx, sfy, sfz = sfx + fx, sfy + fy, sfz + fn
            stx, sty, stz = stx + oy * fn - oz * fy, sty + oz * fx - ox * fn, stz + ox * fy - oy * fx
            on_ground = contact if on_ground is None else (on_ground | contact)
        self._anchors = anchors
        return sfx, sfy, sfz, stx, sty, stz, on_ground

    def _joint_torques(self, ops, a1, a2, da1, da2):
        j = self.cfg.joints
        stall, w0, kt = j.stall_torque_nm, j.max_speed_rad_s, j.torque_constant_nm_per_a
        out, currents = [], []
        servo_angles = self._servo_angles(ops, (a1, a2))
        for alpha, servo, rate, goal, (lo, hi) in ((a1, servo_angles[0], da1, self._joint_goal[0], j.alpha1_limits_rad),
                                                   (a2, servo_angles[1], da2, self._joint_goal[1], j.alpha2_limits_rad)):
            mode = self._joint_mode  # one for all trials, or a batch's mask of those in current mode
            if mode is not JointMode.POSITION:
                demand = kt * ops.clip(goal, -j.current_limit_a, j.current_limit_a)
                current_motor = ops.clip(demand, -stall * (1.0 + rate / w0), stall * (1.0 - rate / w0))
            if mode is not JointMode.CURRENT:  # the servo closes its loop on its own encoder, at the output shaft
                duty = ops.clip(POSITION_DUTY_PER_RAD * (goal - servo), -1.0, 1.0)
                position_motor = stall * (duty - rate / w0)
            motor = current_motor if mode is JointMode.CURRENT else position_motor if mode is JointMode.POSITION \
                else np.where(mode, current_motor, position_motor)
            torque = motor - j.viscous_friction_nm_s * rate
            if ops.any((alpha > hi) | (alpha < lo)):  # an end stop
                over, under = ops.pos(alpha - hi), ops.pos(lo - alpha)
                torque = torque + JOINT_STOP_STIFFNESS_NM_RAD * (under - over) \
                    - JOINT_STOP_DAMPING_NM_S * rate * ((over + under) > 0.0)
            currents.append(motor / kt)
            out.append(torque)
        self._joint_current = currents
        self._joint_motor_nm = [currents[0] * kt, currents[1] * kt]
        return out[0], out[1]

    def _servo_angles(self, ops, link_angles):
        """Where each servo's output shaft (its encoder) is: the link plus the flex of the horn and
        bracket under the last step's motor torque, plus half the backlash taken up in the torque's
        direction (a smooth sign, ``BACKLASH_TORQUE_NM`` wide). Both lie outside the servo's loop."""
        if not self._servo_flex:
            return link_angles
        return tuple(alpha + self._servo_compliance_rad_per_nm * motor
                     + self._servo_half_backlash_rad * ops.tanh(motor / BACKLASH_TORQUE_NM)
                     for alpha, motor in zip(link_angles, self._joint_motor_nm))

    def _note_ground(self, on_ground) -> None:
        before = self._on_ground
        self._on_ground = on_ground
        if self._step_count == 0:
            return
        if self.batch_shape:
            for kind, mask in (("liftoff", before & ~on_ground), ("touchdown", on_ground & ~before)):
                if mask.any():
                    self._record(kind, mask, {})
        elif before != on_ground:
            self._record("touchdown" if on_ground else "liftoff", True, {})

    def _record(self, kind: str, mask, detail: dict) -> None:
        t = self.t_s
        if not self.batch_shape:
            self.events.append((t, kind, dict(detail)))
            return
        for idx in zip(*np.nonzero(np.asarray(mask))):
            d = {key: (value[idx] if isinstance(value, np.ndarray) and value.shape[:len(self.batch_shape)] == self.batch_shape else value)
                 for key, value in detail.items()}
            d["trial"] = tuple(int(i) for i in idx)
            self.events.append((t, kind, d))

    # --- object, gripper, spool ----------------------------------------------------------------

    def _arrays(self):
        shape = self.batch_shape
        if not shape:
            return np.array(self._q), np.array(self._dq)
        chi, dchi = np.empty(shape + (8,)), np.empty(shape + (8,))
        for k in range(8):
            chi[..., k], dchi[..., k] = self._q[k], self._dq[k]
        return chi, dchi

    def _tip_body(self, trig):
        """The band centre in the base frame (x, z), and its offsets from the shoulder and the elbow."""
        p = self._params
        s1, c1, s12, c12 = trig[6:10]
        from_elbow = (-p.link2_length_m * s12, -p.link2_length_m * c12)
        from_shoulder = (from_elbow[0] - p.link1_length_m * s1, from_elbow[1] - p.link1_length_m * c1)
        return (p.shoulder_offset_m[0] + from_shoulder[0], p.shoulder_offset_m[2] + from_shoulder[1]), from_shoulder, from_elbow

    def _near_objects(self, tip) -> list[tuple[int, object]]:
        """Objects whose bounding sphere the band centre is near, in some trial: (index, in which
        trials it is near and still there)."""
        reach = 0.5 * self.cfg.gripper.band_length_m + NEAR_MARGIN_M
        near = []
        for i, obj in enumerate(self._objects):
            d2 = sum((t - c) ** 2 for t, c in zip(tip, self._object_centres_enu_m[i]))
            r = math.hypot(0.5 * obj.length_m, obj.radius_m) + reach
            inside = d2 < r * r
            if self.batch_shape:
                here = inside & self._present[i]
                if np.any(here):
                    near.append((i, here))
            elif inside and bool(self._present[i]):
                near.append((i, True))
        return near

    def _gripper_stage(self, trig, rot, omega):
        """Spool, band contact and gripper, in sim/gripper.py's order. Returns the band force as a
        body wrench on the base plus joint torques (J_tipᵀF in the body-wrench form), or None."""
        dt = self.dt_s
        gripper, spool = self.gripper, self.spool
        driven = self._spool_driven
        if driven or self._spool_active:
            tension = gripper.line_tension_n(spool.line_at_band_m)
            spool.step(dt, self._spool_duty, tension)
            self._spool_active = driven
        near = []
        if self._objects:
            r00, r01, r02, r10, r11, r12, r20, r21, r22 = rot
            (bx, bz), from_shoulder, from_elbow = self._tip_body(trig)
            q = self._q
            tip = (q[Chi.X] + r00 * bx + r02 * bz, q[Chi.Y] + r10 * bx + r12 * bz, q[Chi.Z] + r20 * bx + r22 * bz)
            near = self._near_objects(tip)
        busy = self._gripper_busy
        load = None
        if self._any_held:
            dd = self._dd
            acc = self._ops.sqrt(dd[Chi.X] ** 2 + dd[Chi.Y] ** 2 + (dd[Chi.Z] + self._params.g_m_s2) ** 2)
            load = self._held_mass_kg * acc  # ASM: the tip accelerates with the base
            busy = busy or self._ops.any(load > self.cfg.gripper.hold_force_n)
        if not (near or busy or driven):
            self._gripper_pending_dt_s += dt
            self.contact = None
            return None

        contact = None
        if near:
            vel, axes = self._band_kinematics(trig, rot, omega, (bx, bz), from_shoulder, from_elbow)
            contact = self._contact(near, self._columns(tip), self._matrix(axes), self._columns(vel))
        step_dt = self._gripper_pending_dt_s + dt
        self._gripper_pending_dt_s = 0.0
        happened = gripper.step(step_dt, contact, spool.line_at_band_m, load)
        events = gripper.last_events
        for name in happened:
            detail = {"trigger_offset_m": gripper.trigger_offset_m, "trigger_force_n": gripper.trigger_force_n,
                      "activation_time_s": gripper.activation_time_s} if name == "triggered" else {}
            self._record(name, events[name], detail)
        state = np.asarray(gripper.state)
        self._gripper_busy = bool(np.any((state == BandState.TRIGGERING) | (state == BandState.OPENING)))
        wrench = None
        if contact is not None:
            borne = gripper.reaction(contact)
            self.contact = borne
            self._check_toppling(borne)
            force = np.asarray(borne.force_on_band_enu_n)
            fw = force.tolist() if not self.batch_shape else [force[..., k] for k in range(3)]
            wrench = self._tip_wrench(rot, fw, (bx, bz), from_shoulder, from_elbow)
        else:
            self.contact = None
        if any(events[name].any() for name in ("triggered", "closed_holding", "released", "broke_away")):
            self._handle_gripper_events(events)
        return wrench

    def _band_kinematics(self, trig, rot, omega, tip_body, from_shoulder, from_elbow):
        """World velocity of the band centre and the band's axes x, y, z in the world (what
        ``model.tip_pose`` and the tip Jacobian give, on the plant's columns)."""
        r00, r01, r02, r10, r11, r12, r20, r21, r22 = rot
        wx, wy, wz = omega
        dq = self._dq
        bx, bz = tip_body
        # body frame: ω × r + α̇1 e_y × (r − shoulder) + α̇2 e_y × (r − elbow), with e_y × d = (d_z, 0, −d_x)
        ux = wy * bz + dq[Chi.ALPHA1] * from_shoulder[1] + dq[Chi.ALPHA2] * from_elbow[1]
        uy = wz * bx - wx * bz
        uz = -wy * bx - dq[Chi.ALPHA1] * from_shoulder[0] - dq[Chi.ALPHA2] * from_elbow[0]
        vel = (dq[Chi.X] + r00 * ux + r01 * uy + r02 * uz, dq[Chi.Y] + r10 * ux + r11 * uy + r12 * uz,
               dq[Chi.Z] + r20 * ux + r21 * uy + r22 * uz)
        s12, c12 = trig[8], trig[9]
        axes = ((r01, r11, r21),  # band x = body y
                (r00 * s12 + r02 * c12, r10 * s12 + r12 * c12, r20 * s12 + r22 * c12),  # link-2 z
                (r00 * c12 - r02 * s12, r10 * c12 - r12 * s12, r20 * c12 - r22 * s12))  # link-2 x: the face
        return vel, axes

    def _tip_wrench(self, rot, force_world, tip_body, from_shoulder, from_elbow):
        """A world force at the band centre as [body force, body torque about the COM, joint torques]."""
        r00, r01, r02, r10, r11, r12, r20, r21, r22 = rot
        fx, fy, fz = force_world
        bfx = r00 * fx + r10 * fy + r20 * fz
        bfy = r01 * fx + r11 * fy + r21 * fz
        bfz = r02 * fx + r12 * fy + r22 * fz
        bx, bz = tip_body
        return (bfx, bfy, bfz, -bz * bfy, bz * bfx - bx * bfz, bx * bfy,
                from_shoulder[1] * bfx - from_shoulder[0] * bfz, from_elbow[1] * bfx - from_elbow[0] * bfz)

    def _contact(self, near, tip, r_band, tip_vel) -> BandContact:
        """The band's contact with the near objects still present (per trial, the one pressing hardest)."""
        best, best_index, best_near = None, None, None
        for i, here in near:
            c = band_contact(tip, r_band, tip_vel, self._objects[i], self.cfg.gripper, self._object_centre_arrays[i])
            c = _masked(c, here)  # an object not near a trial is none of that trial's, as when it flies alone
            if best is None:
                best, best_index, best_near = c, np.where(np.asarray(c.in_contact), i, -1), here
            else:
                # the first object near a trial stands until one presses harder, as alone
                better = (np.asarray(c.normal_force_n) > np.asarray(best.normal_force_n)) | (here & ~np.asarray(best_near))
                best = _select(better, c, best)
                best_index = np.where(better, i, best_index)
                best_near = best_near | here
        self._contact_object = np.asarray(best_index)
        return best

    def _check_toppling(self, contact: BandContact) -> None:
        in_contact = np.asarray(contact.in_contact)
        if not np.any(in_contact):
            return
        push = -np.asarray(contact.force_on_band_enu_n)
        horizontal = np.hypot(push[..., 0], push[..., 1])
        height = np.asarray(contact.point_enu_m)[..., 2]
        for i, obj in enumerate(self._objects):
            if obj.kind != "standing":
                continue
            mine = in_contact & (self._contact_object == i)
            if not np.any(mine):
                continue
            heights = np.where(mine, height, obj.centre_enu_m[2])
            limit = np.vectorize(SceneObject.tipping_force_n, otypes=[float])(self._trial_objects[i], heights)
            toppled = mine & (horizontal > limit) & ~self._toppled[i]
            if np.any(toppled):
                self._toppled[i] = self._toppled[i] | toppled
                self._record("object_toppled", toppled, {"object": i, "push_n": horizontal})

    def _handle_gripper_events(self, events: dict) -> None:
        chi, dchi = self._arrays()
        triggered = np.asarray(events["triggered"])
        if np.any(triggered):
            self._trigger_object = np.where(triggered, self._contact_object, self._trigger_object)
        attach = np.asarray(events["closed_holding"]) & (self._trigger_object >= 0)
        if np.any(attach):
            self._attach(attach, chi, dchi)
        let_go = (np.asarray(events["released"]) | np.asarray(events["broke_away"])) & (self._held_object >= 0)
        if np.any(let_go):
            self._let_go(let_go, chi, dchi)

    def _attach(self, mask, chi, dchi) -> None:
        """The band holds the object: its mass joins link 2; the generalised momentum is kept."""
        m_before = self.model.mass_matrix(chi)
        obj_index = np.where(mask, self._trigger_object, -1)
        for i, obj in enumerate(self._objects):
            mine = mask & (obj_index == i)
            if not np.any(mine):
                continue
            self._present[i] = self._present[i] & ~mine
            self._held_object = np.where(mine, i, self._held_object)
            self._held_mass_kg = np.where(mine, self._object_masses_kg[i], self._held_mass_kg)
            self._held_inertia_kgm2 = np.where(mine[..., None], self._object_inertias_kgm2[i], self._held_inertia_kgm2)
            self._held_diameter_m = np.where(mine, 2.0 * obj.radius_m, self._held_diameter_m)
            self._held_length_m = np.where(mine, obj.length_m, self._held_length_m)
            self._record("payload_attached", mine, {"object": i, "mass_kg": self._object_masses_kg[i]})
        self._set_model()
        momentum = np.einsum("...ij,...j->...i", m_before, dchi)
        captured = np.linalg.solve(self.model.mass_matrix(chi), momentum[..., None])[..., 0]
        self._set_rates(np.where(np.asarray(mask)[..., None], captured, dchi))

    def _let_go(self, mask, chi, dchi) -> None:
        """The payload leaves the tip with the tip's velocity and falls to the floor."""
        point = self._vector((0.0, 0.0, -(self._params.link2_length_m + self._params.payload_offset_m)))
        pos = self.model.point_position(chi, "link2", point)
        vel = np.einsum("...ij,...j->...i", self.model.point_jacobian(chi, "link2", point), dchi)
        for i, obj in enumerate(self._objects):
            mine = mask & (self._held_object == i)
            if not np.any(mine):
                continue
            g = self._params.g_m_s2
            drop = np.maximum(pos[..., 2] - obj.radius_m, 0.0)
            t_fall = (vel[..., 2] + np.sqrt(vel[..., 2] ** 2 + 2.0 * g * drop)) / g
            landing = pos + vel * t_fall[..., None]
            landing[..., 2] = obj.radius_m
            self._falling.append({"mask": mine.copy(), "t_land_s": self.t_s + t_fall, "landing_enu_m": landing,
                                  "object": i})
            self._record("payload_released", mine, {"object": i, "pos_enu_m": pos, "vel_enu_m_s": vel})
        self._held_object = np.where(mask, -1, self._held_object)
        self._held_mass_kg = np.where(mask, 0.0, self._held_mass_kg)
        self._held_inertia_kgm2 = np.where(np.asarray(mask)[..., None], 0.0, self._held_inertia_kgm2)
        # nothing left in the rotors' wake either, though another trial of the batch still holds its object
        self._held_diameter_m = np.where(mask, 0.0, self._held_diameter_m)
        self._held_length_m = np.where(mask, 0.0, self._held_length_m)
        self._set_model()

    def _land_fallen_objects(self) -> None:
        still = []
        for fall in self._falling:
            landed = fall["mask"] & (fall["t_land_s"] <= self.t_s + 1e-12)
            if np.any(landed):
                self.landed_enu_m = np.where(np.asarray(landed)[..., None], fall["landing_enu_m"], self.landed_enu_m)
                self._record("payload_landed", landed, {"object": fall["object"], "pos_enu_m": fall["landing_enu_m"]})
                fall["mask"] = fall["mask"] & ~landed
            if np.any(fall["mask"]):
                still.append(fall)
        self._falling = still

    def _set_model(self) -> None:
        shape = self.batch_shape
        if shape:
            self.model = UamModel(self._params, payload_mass_kg=self._held_mass_kg, payload_inertia_kgm2=self._held_inertia_kgm2)
        else:
            self.model = UamModel(self._params, payload_mass_kg=float(self._held_mass_kg),
                                  payload_inertia_kgm2=tuple(float(v) for v in self._held_inertia_kgm2))
        self._any_held = bool(np.any(self._held_object >= 0))
        self._cache.clear()

    def _set_rates(self, dchi: np.ndarray) -> None:
        self._dq = dchi.tolist() if not self.batch_shape else [dchi[..., k].copy() for k in range(8)]
        self._cache.clear()

    # --- truth -----------------------------------------------------------------------------------

    def _cached(self, key: str, build):
        value = self._cache.get(key)
        if value is None:
            value = build()
            self._cache[key] = value
        return value

    def _columns(self, cols) -> np.ndarray:
        if not self.batch_shape:
            return np.array(cols, dtype=float)
        out = np.empty(self.batch_shape + (len(cols),))
        for k, c in enumerate(cols):
            out[..., k] = c
        return out

    def _vector(self, components) -> np.ndarray:
        """A vector of per-trial figures (floats, or arrays where trials differ): (n,) when every
        trial shares it, else (..., n)."""
        if all(np.ndim(c) == 0 for c in components):
            return np.array(components, dtype=float)
        return self._columns(components)

    def _matrix(self, axes) -> np.ndarray:
        """(..., 3, 3) with the three axes as columns."""
        if not self.batch_shape:
            return np.array(axes, dtype=float).T
        out = np.empty(self.batch_shape + (3, 3))
        for j, axis in enumerate(axes):
            for i, v in enumerate(axis):
                out[..., i, j] = v
        return out

    @property
    def chi(self) -> np.ndarray:
        return self._cached("chi", lambda: self._columns(self._q)).copy()

    @property
    def dchi(self) -> np.ndarray:
        return self._cached("dchi", lambda: self._columns(self._dq)).copy()

    @property
    def ddchi(self) -> np.ndarray:
        """χ̈ of the last step."""
        return self._columns(self._dd)

    @property
    def pos_enu_m(self) -> np.ndarray:
        return self._cached("pos", lambda: self._columns(self._q[Chi.POS]))

    @property
    def vel_enu_m_s(self) -> np.ndarray:
        return self._cached("vel", lambda: self._columns(self._dq[Chi.POS]))

    @property
    def q_wxyz(self) -> np.ndarray:
        return self._cached("q", lambda: euler_zyx_to_quat(self._columns(self._q[Chi.RPY])))

    @property
    def omega_flu_rad_s(self) -> np.ndarray:
        return self._cached("omega", lambda: self._columns(self._pose_terms()[2]))

    @property
    def specific_force_flu_m_s2(self) -> np.ndarray:
        """What an accelerometer at the base COM reads: Rᵀ (p̈ + g e3), p̈ from the last step."""
        def build():
            rot = euler_zyx_to_rotmat(self._columns(self._q[Chi.RPY]))
            acc = self._columns(self._dd[Chi.POS]) + np.array([0.0, 0.0, self._params.g_m_s2])
            return np.einsum("...ji,...j->...i", rot, acc)
        return self._cached("specific_force", build)

    @property
    def rotor_thrust_n(self) -> np.ndarray:
        return self._columns(self._thrust)

    @property
    def frame_centre_enu_m(self) -> np.ndarray:
        """Where the airframe's centre (the rotors' centre, where a lab puts the mocap rigid body's
        pivot [ASM]) is: the base COM moved by the truth's COM offset."""
        offset = self._com_offset_m
        if not any(np.any(v) for v in offset):
            return self.pos_enu_m
        rot = euler_zyx_to_rotmat(self._columns(self._q[Chi.RPY]))
        return self.pos_enu_m - np.einsum("...ij,...j->...i", rot, self._vector(offset))

    @property
    def servo_angle_rad(self) -> np.ndarray:
        """(..., 2) where the servos' output shafts are (what their encoders read); the links are ``chi[..., Chi.ALPHA]``."""
        return self._columns(self._servo_angles(self._ops, self._q[Chi.ALPHA]))

    @property
    def joint_current_a(self) -> np.ndarray:
        return self._columns(self._joint_current)

    @property
    def on_ground(self):
        return self._on_ground if not self.batch_shape else np.asarray(self._on_ground).copy()

    @property
    def holding(self):
        """Whether the plant carries a payload at the tip (per trial)."""
        held = self._held_object >= 0
        return bool(held) if not self.batch_shape else held.copy()

    def object_poses(self) -> tuple[ObjectPose, ...]:
        """Where each scene object is (one trial): resting where it stood, held at the band,
        falling, or landed on the floor."""
        held = int(self._held_object)
        falling = {fall["object"] for fall in self._falling if bool(np.any(fall["mask"]))}
        poses = []
        for i, obj in enumerate(self._objects):
            if i == held:
                poses.append(ObjectPose("link2", self.model.payload_in_link2_m))
            elif bool(self._present[i]):
                poses.append(ObjectPose("world", tuple(float(v) for v in obj.centre_enu_m)))
            elif i in falling or not np.all(np.isfinite(self.landed_enu_m)):
                poses.append(ObjectPose("world", None))
            else:
                poses.append(ObjectPose("world", tuple(float(v) for v in self.landed_enu_m)))
        return tuple(poses)

    @property
    def objects_present(self) -> np.ndarray:
        """(n_objects, ...) whether each scene object is still in the world, per trial."""
        return np.array(self._present)


def _trial_inputs(cfg, scene, truth, shape: tuple[int, ...]):
    """``cfg``, ``scene`` and ``truth`` as lists of equal length: one entry shared by every trial,
    or one per trial of the flattened batch; checked to differ only where trials may."""
    cfgs, scenes, truths = (one_per_trial(name, value, shape, kind) for name, value, kind in
                            (("cfg", cfg, VehicleConfig), ("scene", scene, Scene), ("truth", truth, TruthVehicle)))
    length = max(len(cfgs), len(scenes), len(truths))
    cfgs, scenes, truths = (items * length if len(items) == 1 else items for items in (cfgs, scenes, truths))
    truths = [t if t is not None else nominal_truth(c) for t, c in zip(truths, cfgs)]
    first_cfg, first_scene = cfgs[0], scenes[0]
    shared = _shared_settings(first_cfg)
    for i, c in enumerate(cfgs):
        if c is first_cfg:
            continue
        for name, value in _shared_settings(c).items():
            if value != shared[name]:
                raise ConfigError(f"cfg[{i}].{name} differs from cfg[0]'s: the trials of a batch may differ only "
                                  "in sim.wind.steady_n and sim.wind.gust_std_n (and their true vehicles)")
    for i, s in enumerate(scenes):
        if s is first_scene:
            continue
        if len(s.objects) == len(first_scene.objects):
            placed = tuple(dataclasses.replace(o, centre_enu_m=f.centre_enu_m, mass_kg=f.mass_kg)
                           for o, f in zip(s.objects, first_scene.objects))
            if dataclasses.replace(s, objects=placed) == first_scene:
                continue
        raise ConfigError(f"scene[{i}]: differs from scene[0] in more than its objects' centres and masses: "
                          "the trials of a batch share the start and the objects' kinds and sizes")
    return cfgs, scenes, truths


def _shared_settings(cfg: VehicleConfig) -> dict:
    """The settings the plant reads that every trial of a batch must share (the physical sections
    come from the truth, and the sensors' settings are not the plant's)."""
    sim = cfg.sim
    return {"sim.physics_rate_hz": sim.physics_rate_hz, "sim.disturbances_enabled": sim.disturbances_enabled,
            "sim.aero": sim.aero, "sim.ground_stiffness_n_m": sim.ground_stiffness_n_m,
            "sim.ground_damping_n_s_m": sim.ground_damping_n_s_m, "sim.ground_friction": sim.ground_friction,
            "sim.wind.gust_time_constant_s": sim.wind.gust_time_constant_s, "rotors": cfg.rotors,
            "joints": cfg.joints, "gripper": cfg.gripper, "payload.offset_m": cfg.payload.offset_m}


def _trial_figures(cfg: VehicleConfig, truth: TruthVehicle, scene: Scene, dt_s: float) -> dict:
    """The figures of one trial that the plant keeps (floats, and tuples of them)."""
    true = truth.vehicle
    rot, aero = cfg.rotors, cfg.sim.aero
    half_span = rot.arm_length_m / math.sqrt(2.0)
    cx, cy, cz = truth.com_offset_m
    rotor_xy_m = tuple((half_span * ux - cx, half_span * uy - cy) for ux, uy in zip(ROTOR_X_UNITS, ROTOR_Y_UNITS))
    rotor_plane_z_m = aero.rotor_plane_height_m - cz
    return {
        "params": ModelParams.from_vehicle(with_changes(cfg, body=true.body, link1=true.link1, link2=true.link2),
                                           with_payload=False),
        "rotor_xy_m": rotor_xy_m,
        "lag_gains": tuple(1.0 - math.exp(-dt_s / tc) if tc > 0.0 else 1.0 for tc in truth.rotor_time_constant_s),
        "rotor_thrust_max_n": tuple(rot.thrust_max_n * k for k in truth.rotor_thrust_scale),
        "feet_m": tuple((fx - cx, fy - cy, fz - cz) for fx, fy, fz in FOOT_POSITIONS_BODY_M),
        "com_offset_m": truth.com_offset_m,
        "rotor_plane_z_m": rotor_plane_z_m,
        "rotor_reach_m": max(math.hypot(rx, ry) for rx, ry in rotor_xy_m) + abs(rotor_plane_z_m),
        # the rotors' x-span, front and rear, from the true COM (where the arm's geometry is taken)
        "wake_bands_m": ((half_span - cx - aero.prop_radius_m, half_span - cx + aero.prop_radius_m),
                         (-half_span - cx - aero.prop_radius_m, -half_span - cx + aero.prop_radius_m)),
        "stand_tops": tuple((obj.support_height_m, obj.centre_enu_m[0], obj.centre_enu_m[1])
                            for obj in scene.objects if obj.support == "stand"),
        "servo_compliance_rad_per_nm": truth.servo_compliance_rad_per_nm,
        "servo_half_backlash_rad": 0.5 * truth.servo_backlash_rad,
        "steady_wind_n": cfg.sim.wind.steady_n,
        "gust_std_n": cfg.sim.wind.gust_std_n,
        "object_centres_enu_m": tuple(obj.centre_enu_m for obj in scene.objects),
        "object_masses_kg": tuple(obj.mass_kg for obj in scene.objects),
        "object_inertias_kgm2": tuple(cylinder_inertia_link2_kgm2(obj) for obj in scene.objects),
    }


def _cheeseman_bennett(ops, radius_m, height_m):
    ratio = radius_m / (4.0 * ops.maximum(height_m, 0.5 * radius_m))
    return 1.0 / (1.0 - ratio * ratio)


def _masked(contact: BandContact, present) -> BandContact:
    """No contact where the object is not there for a trial (grasped away, or not near it)."""
    present = np.asarray(present)
    if np.all(present):
        return contact
    return dataclasses.replace(
        contact,
        in_contact=np.asarray(contact.in_contact) & present,
        normal_force_n=np.where(present, contact.normal_force_n, 0.0),
        penetration_m=np.where(present, contact.penetration_m, 0.0),
        offset_m=np.where(present, contact.offset_m, np.nan),
        point_enu_m=np.where(present[..., None], contact.point_enu_m, np.nan),
        force_on_band_enu_n=np.where(present[..., None], contact.force_on_band_enu_n, 0.0),
        object_lateral_m=np.where(present, contact.object_lateral_m, np.inf),
        object_gap_m=np.where(present, contact.object_gap_m, np.inf),
    )


def _select(mask, a: BandContact, b: BandContact) -> BandContact:
    """Per trial, contact ``a`` where ``mask`` else ``b``."""
    mask = np.asarray(mask)
    out = {}
    for f in dataclasses.fields(BandContact):
        va, vb = np.asarray(getattr(a, f.name)), np.asarray(getattr(b, f.name))
        m = mask[..., None] if va.ndim > mask.ndim else mask
        out[f.name] = np.where(m, va, vb)
    return BandContact(**out)
