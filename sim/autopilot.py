"""The PX4 stand-in's control: PX4's multicopter modules, written from PX4's sources and its
default parameters, for the simulator and the PX4 emulator.

It shares no code with ``companion.core.control``: a rotor-order, sign or scale error in the
companion's allocation cannot agree with itself here. It flies on the estimate it is given (the
world gives it ``sim/px4_estimator.py``'s, never the plant's), and its output is what PX4's mixer
sends the ESCs: four motor commands in 0..1, PX4's motor order. Every figure is tagged: SRC = a PX4
default read in PX4's parameter files, ASM = assumed, RECALL = from memory, no source read.

The modules, with the PX4 sources they follow [SRC: PX4-Autopilot, as read; which release brought
each detail is RECALL — the mixer is the one PX4 had up to 1.13, the controllers as around 1.13]:

* **Position control** (``mc_pos_control``, ``PositionControl/PositionControl.cpp``,
  ``ControlMath.cpp``) for PX4's own HOLD and LAND: P on position (``MPC_XY_P``, ``MPC_Z_P``) →
  velocity setpoint (limited to ``MPC_XY_VEL_MAX``, ``MPC_Z_VEL_MAX_UP/DN``) → velocity PID in
  acceleration units (``MPC_*_VEL_P/I/D_ACC``, D on the velocity's derivative low-passed at
  ``MPC_VELD_LP``, the vertical integral held within ±g) → ``_accelerationControl``: the thrust
  direction from the horizontal acceleration and gravity (``MPC_ACC_DECOUPLE``), tilted at most
  ``MPC_TILTMAX_AIR``, the collective from the hover thrust (``MPC_THR_HOVER``: thrust =
  hover·(1 + a_z/g)/cos tilt), at least ``MPC_THR_MIN``; vertical priority under ``MPC_THR_MAX``
  with the horizontal margin ``MPC_THR_XY_MARG``; vertical anti-windup at the thrust limits and
  tracking anti-windup horizontally. The thrust vector and the yaw setpoint give the attitude
  setpoint (``bodyzToAttitude``), its length the collective thrust. The hover-thrust estimator
  (``MPC_USE_HTE``) is not modelled: the velocity integrator takes up a miscalibrated hover thrust.
* **Attitude control** (``mc_att_control``, ``AttitudeControl/AttitudeControl.cpp``): quaternion
  P with reduced-attitude priority — the shortest rotation of the thrust axis first, yaw scaled by
  ``MC_YAW_WEIGHT`` (and ``MC_YAW_P`` divided by it, so that a pure yaw error sees ``MC_YAW_P``) —
  error 2·sgn(q_e,w)·q_e,xyz times ``MC_ROLL_P``/``MC_PITCH_P``/``MC_YAW_P``, limited to
  ``MC_*RATE_MAX``. (The reference model newer trees put in front of it is not modelled.)
* **Rate control** (``mc_rate_control``, ``lib/rate_control/rate_control.cpp``): in PX4's FRD
  body frame, torque = P e + ∫ − D ω̇ + FF ω_sp with ``MC_*RATE_P/I/D/FF`` scaled by
  ``MC_*RATE_K``; the integrator grows with I·e·dt reduced by (1 − (e/400°/s)²), is clamped to
  ``MC_RR/PR/YR_INT_LIM``, does not grow while landed, and does not grow further into the
  direction in which the mixer saturated on its previous output. ω and ω̇ are the estimator's
  (``IMU_GYRO_CUTOFF``, ``IMU_DGYRO_CUTOFF`` filters).
* **The mixer** (PX4 ≤ 1.13 ``lib/mixer/MultirotorMixer``, geometry ``geometries/quad_x.toml``,
  normalised table) with air mode disabled (``MC_AIRMODE`` 0, SRC default): motor i = roll·r_i + pitch·p_i + yaw·y_i + thrust,
  FRD controls clipped to ±1, thrust to 0..1; desaturation: the thrust is only ever reduced to
  bring a motor under 1, then roll and then pitch are scaled to fit, then yaw is added and
  scaled (to at most 1.15, the thrust then reduced to fit under 1) — roll and pitch keep priority
  over yaw. An output below 0.005 (PX4's −0.99 of its −1..1 range) is low saturation and sets the
  per-axis saturation flags the rate integrator reads. No slew-rate limit (``MOT_SLEW_MAX`` 0, RECALL).

  ======  =============  =====  ========  ==========  =====  ======
  motor   position       spin   roll r_i  pitch p_i   yaw    thrust
  ======  =============  =====  ========  ==========  =====  ======
  1       front right    CCW    −0.7071   +0.7071     +1     1
  2       rear left      CCW    +0.7071   −0.7071     +1     1
  3       front left     CW     +0.7071   +0.7071     −1     1
  4       rear right     CW     −0.7071   −0.7071     −1     1
  ======  =============  =====  ========  ==========  =====  ======

  On a vehicle whose rotors give ``thrust_max_n`` at command 1 (thrust linear in the command,
  ``THR_MDL_FAC`` = 0, SRC default), a unit control therefore means 4 f_max of collective,
  2 L f_max of roll or pitch torque and 4 k f_max of yaw torque — the full scales the companion's
  torque mode assumes.

Inputs and outputs (:class:`Px4StandIn`): an ``ActuatorSetpoint`` (torque mode, PX4 ≤ 1.13
control group 0) goes straight to the mixer, its FLU torques as FRD controls (x, −y, −z); an
``AttitudeSetpoint`` (attitude mode) goes through attitude and rate control, its ``thrust_norm``
PX4's collective; :meth:`Px4StandIn.position_hold` runs position control first. States are ENU/FLU
(the repository's frames); PX4's FRD exists only in the rate loop and the mixer, through
``companion.frames``. Every trial of ``batch_shape`` has its own state; one trial runs on Python
floats, a batch on numpy arrays, through one code path. The commander says which way in with a
:class:`Demand` (:meth:`Px4StandIn.drive`); a batch's trials may each go their own way, and each
module's state then moves only in the trials that went through it.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass
from typing import Mapping, Sequence

import numpy as np

from companion import frames
from companion.config import VehicleConfig
from companion.frames import GRAVITY_M_S2
from companion.types import ActuatorSetpoint, AttitudeSetpoint

from ._ops import ArrayOps, FloatOps


# --- parameters -----------------------------------------------------------------------------------
# mc_att_control_params.c
MC_ATT_P = (6.5, 6.5, 2.8)  # SRC: MC_ROLL_P, MC_PITCH_P, MC_YAW_P (1/s)
MC_YAW_WEIGHT = 0.4  # SRC
# SRC: MC_ROLLRATE_MAX, MC_PITCHRATE_MAX, MC_YAWRATE_MAX (220, 220, 200 °/s)
MC_RATE_MAX_RAD_S = (math.radians(220.0), math.radians(220.0), math.radians(200.0))
# mc_rate_control_params.c (roll, pitch, yaw)
MC_RATE_P = (0.15, 0.15, 0.2)  # SRC: MC_ROLLRATE_P, MC_PITCHRATE_P, MC_YAWRATE_P
MC_RATE_I = (0.2, 0.2, 0.1)  # SRC: MC_*RATE_I
MC_RATE_D = (0.003, 0.003, 0.0)  # SRC: MC_*RATE_D
MC_RATE_FF = (0.0, 0.0, 0.0)  # SRC: MC_*RATE_FF
MC_RATE_K = (1.0, 1.0, 1.0)  # SRC: MC_*RATE_K
MC_RATE_INT_LIM = (0.3, 0.3, 0.3)  # SRC: MC_RR_INT_LIM, MC_PR_INT_LIM, MC_YR_INT_LIM
RATE_I_REDUCTION_RAD_S = math.radians(400.0)  # SRC: rate_control.cpp, the I term fades with the rate error
# multicopter_position_control_gain_params.c
MPC_XY_P, MPC_Z_P = 0.95, 1.0  # SRC (1/s)
MPC_XY_VEL_P_ACC, MPC_XY_VEL_I_ACC, MPC_XY_VEL_D_ACC = 1.8, 0.4, 0.2  # SRC
MPC_Z_VEL_P_ACC, MPC_Z_VEL_I_ACC, MPC_Z_VEL_D_ACC = 4.0, 2.0, 0.0  # SRC
# multicopter_position_control_limits_params.c, multicopter_position_control_params.c
MPC_XY_VEL_MAX = 12.0  # SRC (m/s)
MPC_Z_VEL_MAX_UP, MPC_Z_VEL_MAX_DN = 3.0, 1.5  # SRC (m/s)
MPC_TILTMAX_AIR_RAD = math.radians(45.0)  # SRC
MPC_THR_MIN, MPC_THR_MAX = 0.12, 1.0  # SRC (normalised)
MPC_THR_XY_MARG = 0.3  # SRC (normalised)
MPC_THR_HOVER = 0.5  # SRC default; a vehicle's own value comes in ``params``
MPC_VELD_LP_HZ = 5.0  # SRC: low-pass of the velocity's numerical derivative
# mixer (MultirotorMixer.cpp, quad_x.toml)
_S = 0.707107
MIX_ROLL = (-_S, _S, _S, -_S)  # SRC: the generated quad_x table
MIX_PITCH = (_S, -_S, _S, -_S)
MIX_YAW = (1.0, 1.0, -1.0, -1.0)
MIX_THRUST = (1.0, 1.0, 1.0, 1.0)
MIX_YAW_HEADROOM = 1.15  # SRC: mix_yaw lets yaw raise a motor to 1.15 before the thrust is reduced
MIX_LOW_CLIP = 0.005  # SRC: an output below −0.99 on PX4's −1..1 scale saturates low
_EPS = 1e-6


# Hamilton products and the body z axis on components (w, x, y, z): the 250 Hz loop runs on floats
# for one trial; frames.quat_multiply is the same product on arrays.
def _qmul(a, b):
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return (aw * bw - ax * bx - ay * by - az * bz, aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx, aw * bz + ax * by - ay * bx + az * bw)


def _qconj(q):
    return (q[0], -q[1], -q[2], -q[3])


def _z_axis(q):
    w, x, y, z = q
    return (2.0 * (x * z + w * y), 2.0 * (y * z - w * x), 1.0 - 2.0 * (x * x + y * y))


class DemandKind(enum.IntEnum):
    """Which of the autopilot's ways in the commander takes for the next control period."""

    OFF = 0  # disarmed, or disarming now: the motors stop
    ACTUATORS = 1  # torque mode: the companion's actuator setpoint straight to the mixer
    ATTITUDE = 2  # an attitude setpoint through attitude and rate control
    POSITION = 3  # PX4's own position control (HOLD, LAND)


_IDENTITY_Q = (1.0, 0.0, 0.0, 0.0)


@dataclass(frozen=True)
class Demand:
    """What the commander asks of the autopilot for one control period: its kind and the figures
    that kind needs. A batch's (:meth:`stack`) holds arrays over the batch: ``kind`` per trial, and
    each figure a placeholder in the trials of the other kinds."""

    kind: DemandKind | np.ndarray
    attitude: AttitudeSetpoint | None = None  # ATTITUDE
    actuators: ActuatorSetpoint | None = None  # ACTUATORS
    pos_sp_enu_m: np.ndarray | None = None  # POSITION: the position held, its velocity feed-forward and heading
    vel_sp_enu_m_s: np.ndarray | None = None
    yaw_sp_rad: float | np.ndarray = 0.0
    reset_position: bool | np.ndarray = False  # POSITION: a position mode entered now, its controller afresh

    @classmethod
    def stack(cls, demands: Sequence["Demand"], shape: tuple[int, ...]) -> "Demand":
        """The demands of every trial of a batch (one per trial of the flattened ``shape``) as one."""
        kinds = [d.kind for d in demands]

        def column(kind: DemandKind, figure, placeholder) -> np.ndarray:
            rows = [figure(d) if k is kind else placeholder for d, k in zip(demands, kinds)]
            return np.asarray(rows, dtype=float).reshape(shape + np.shape(placeholder))

        return cls(
            kind=np.asarray(kinds, dtype=int).reshape(shape),
            attitude=AttitudeSetpoint(column(DemandKind.ATTITUDE, lambda d: d.attitude.q_wxyz, _IDENTITY_Q),
                                      column(DemandKind.ATTITUDE, lambda d: d.attitude.thrust_norm, 0.0)),
            actuators=ActuatorSetpoint(column(DemandKind.ACTUATORS, lambda d: d.actuators.torque_norm_flu, (0.0,) * 3),
                                       column(DemandKind.ACTUATORS, lambda d: d.actuators.thrust_norm, 0.0)),
            pos_sp_enu_m=column(DemandKind.POSITION, lambda d: d.pos_sp_enu_m, (0.0,) * 3),
            vel_sp_enu_m_s=column(DemandKind.POSITION, lambda d: d.vel_sp_enu_m_s, (0.0,) * 3),
            yaw_sp_rad=column(DemandKind.POSITION, lambda d: d.yaw_sp_rad, 0.0),
            reset_position=np.asarray([bool(d.reset_position) for d in demands]).reshape(shape))


class Px4StandIn:
    """PX4's position, attitude and rate control and its mixer (see the module docstring).

    ``params`` is the vehicle's PX4 parameter set, read where PX4 reads it at run time
    (``MPC_THR_HOVER``); without it the vehicle file's hover calibration stands in.
    """

    def __init__(self, cfg: VehicleConfig, batch_shape: tuple[int, ...] = (), params: Mapping[str, float] | None = None):
        self.batch_shape = tuple(batch_shape)
        self._ops = ArrayOps if self.batch_shape else FloatOps
        self._params = params if params is not None else {"MPC_THR_HOVER": cfg.control.hover_thrust_norm}
        self._att_gain = (MC_ATT_P[0], MC_ATT_P[1], MC_ATT_P[2] / MC_YAW_WEIGHT)
        self._rate_p = tuple(k * g for k, g in zip(MC_RATE_K, MC_RATE_P))
        self._rate_i = tuple(k * g for k, g in zip(MC_RATE_K, MC_RATE_I))
        self._rate_d = tuple(k * g for k, g in zip(MC_RATE_K, MC_RATE_D))
        self.reset()

    def reset(self) -> None:
        full, shape = self._ops.full, self.batch_shape
        self.rate_integral = [full(0.0, shape) for _ in range(3)]  # FRD, normalised torque
        no = np.zeros(shape, dtype=bool) if shape else False
        self.saturation_positive = [no, no, no]  # FRD roll, pitch, yaw: the mixer's last low clipping
        self.saturation_negative = [no, no, no]
        self.reset_position_control()

    def reset_position_control(self, trials=None) -> None:
        """PX4 starts its position controller afresh when a position mode is entered (in a batch's
        ``trials``, a mask; all when None)."""
        full, shape = self._ops.full, self.batch_shape
        if trials is not None and shape:
            self.vel_integral = [np.where(trials, 0.0, v) for v in self.vel_integral]
            self._vel_dot = [np.where(trials, 0.0, v) for v in self._vel_dot]
            self._vel_fresh = self._vel_fresh | trials
            return
        self.vel_integral = [full(0.0, shape) for _ in range(3)]  # ENU, m/s²
        self._vel_previous: list | None = None
        self._vel_fresh = np.ones(shape, dtype=bool)  # a batch's trials with no velocity yet to difference
        self._vel_dot = [full(0.0, shape) for _ in range(3)]

    @property
    def mixer_saturated(self):
        """Whether the mixer's last output saturated any axis (per trial)."""
        flags = self.saturation_positive + self.saturation_negative
        out = flags[0]
        for f in flags[1:]:
            out = out | f
        return out

    # --- the three ways in ----------------------------------------------------------------------

    def drive(self, dt_s: float, demand: Demand, q_wxyz, rates_flu_rad_s, angular_accel_flu_rad_s2, landed,
              pos_enu_m, vel_enu_m_s) -> np.ndarray:
        """Motor outputs (..., 4), 0..1, for the commander's demand, on the estimate given."""
        if not self.batch_shape:
            if demand.reset_position:
                self.reset_position_control()
            kind = DemandKind(demand.kind)
            if kind is DemandKind.OFF:
                return np.zeros(4)
            if kind is DemandKind.ACTUATORS:
                return self.actuators(demand.actuators)
            if kind is DemandKind.ATTITUDE:
                return self.attitude(dt_s, demand.attitude, q_wxyz, rates_flu_rad_s, angular_accel_flu_rad_s2, landed)
            return self.position_hold(dt_s, demand.pos_sp_enu_m, demand.vel_sp_enu_m_s, demand.yaw_sp_rad, pos_enu_m,
                                      vel_enu_m_s, q_wxyz, rates_flu_rad_s, angular_accel_flu_rad_s2, landed)
        return self._drive_batch(dt_s, demand, q_wxyz, rates_flu_rad_s, angular_accel_flu_rad_s2, landed,
                                 pos_enu_m, vel_enu_m_s)

    def _drive_batch(self, dt_s, demand, q_wxyz, rates_flu, angular_accel_flu, landed, pos_enu_m, vel_enu_m_s):
        """Each trial through its own way in; every module's state kept where a trial did not pass."""
        ops, shape = self._ops, self.batch_shape
        kind = np.asarray(demand.kind)
        position, actuating = kind == DemandKind.POSITION, kind == DemandKind.ACTUATORS
        controlled = position | (kind == DemandKind.ATTITUDE)
        reset = np.asarray(demand.reset_position) & position
        if np.any(reset):
            self.reset_position_control(reset)
        q = ops.components(q_wxyz, shape, 4)
        qd = ops.components(demand.attitude.q_wxyz, shape, 4)
        thrust = np.asarray(demand.attitude.thrust_norm, dtype=float)
        if np.any(position):
            kept = (self.vel_integral, self._vel_dot, self._vel_previous, self._vel_fresh)
            comps = (ops.components(v, shape, 3) for v in (demand.pos_sp_enu_m, demand.vel_sp_enu_m_s, pos_enu_m, vel_enu_m_s))
            thrust_vector = self._position_control(dt_s, *comps)
            self.vel_integral = [np.where(position, new, old) for new, old in zip(self.vel_integral, kept[0])]
            self._vel_dot = [np.where(position, new, old) for new, old in zip(self._vel_dot, kept[1])]
            if kept[2] is not None:
                self._vel_previous = [np.where(position, new, old) for new, old in zip(self._vel_previous, kept[2])]
            self._vel_fresh = np.where(position, False, kept[3])
            qd = [np.where(position, a, b) for a, b in zip(self._thrust_to_attitude(thrust_vector, demand.yaw_sp_rad), qd)]
            tx, ty, tz = thrust_vector
            thrust = np.where(position, ops.sqrt(tx * tx + ty * ty + tz * tz), thrust)
        saturation = (self.saturation_positive, self.saturation_negative)
        out = np.zeros(shape + (4,))
        if np.any(controlled):
            integral = self.rate_integral
            motors = self._attitude_to_motors(dt_s, q, qd, thrust, rates_flu, angular_accel_flu, landed)
            self.rate_integral = [np.where(controlled, new, old) for new, old in zip(self.rate_integral, integral)]
            out = np.where(controlled[..., None], motors, out)
            saturation = tuple([np.where(controlled, new, old) for new, old in zip(now, before)]
                               for now, before in zip((self.saturation_positive, self.saturation_negative), saturation))
        if np.any(actuating):
            motors = self.actuators(demand.actuators)
            out = np.where(actuating[..., None], motors, out)
            saturation = tuple([np.where(actuating, new, old) for new, old in zip(now, before)]
                               for now, before in zip((self.saturation_positive, self.saturation_negative), saturation))
        self.saturation_positive, self.saturation_negative = saturation
        return out

    def actuators(self, sp: ActuatorSetpoint) -> np.ndarray:
        """Torque mode: normalised FLU torques and thrust → motor outputs (..., 4), 0..1."""
        ops, shape = self._ops, self.batch_shape
        roll, pitch, yaw = ops.components(frames.flu_to_frd(np.asarray(sp.torque_norm_flu, dtype=float)), shape, 3)
        return self._mix(roll, pitch, yaw, sp.thrust_norm)

    def attitude(self, dt_s: float, sp: AttitudeSetpoint, q_wxyz, rates_flu_rad_s, angular_accel_flu_rad_s2,
                 landed=False) -> np.ndarray:
        """Attitude mode: the setpoint, the estimated attitude, body rates and angular
        acceleration → motor outputs (..., 4), 0..1. ``landed`` (the land detector) holds the rate
        integrators."""
        ops, shape = self._ops, self.batch_shape
        q = ops.components(q_wxyz, shape, 4)
        qd = ops.components(sp.q_wxyz, shape, 4)
        return self._attitude_to_motors(dt_s, q, qd, sp.thrust_norm, rates_flu_rad_s, angular_accel_flu_rad_s2, landed)

    def position_hold(self, dt_s: float, pos_sp_enu_m, vel_sp_enu_m_s, yaw_sp_rad, pos_enu_m, vel_enu_m_s, q_wxyz,
                      rates_flu_rad_s, angular_accel_flu_rad_s2, landed=False) -> np.ndarray:
        """PX4's own position control (HOLD, LAND): hold ``pos_sp_enu_m`` with ``vel_sp_enu_m_s``
        as velocity feed-forward (LAND descends by it) at heading ``yaw_sp_rad`` → motor outputs."""
        ops, shape = self._ops, self.batch_shape
        comps = (ops.components(v, shape, 3) for v in (pos_sp_enu_m, vel_sp_enu_m_s, pos_enu_m, vel_enu_m_s))
        thrust = self._position_control(dt_s, *comps)
        qd = self._thrust_to_attitude(thrust, yaw_sp_rad)
        collective = ops.sqrt(thrust[0] * thrust[0] + thrust[1] * thrust[1] + thrust[2] * thrust[2])
        q = ops.components(q_wxyz, shape, 4)
        return self._attitude_to_motors(dt_s, q, qd, collective, rates_flu_rad_s, angular_accel_flu_rad_s2, landed)

    # --- mc_pos_control ------------------------------------------------------------------------------

    def _position_control(self, dt_s, pos_sp, vel_ff, pos, vel) -> tuple:
        """PositionControl: _positionControl, _velocityControl, _accelerationControl, in ENU. Returns
        the normalised thrust vector (ENU)."""
        ops, g = self._ops, GRAVITY_M_S2
        hover = float(self._params.get("MPC_THR_HOVER", MPC_THR_HOVER))
        # P on position → velocity setpoint, limited
        vx = vel_ff[0] + MPC_XY_P * (pos_sp[0] - pos[0])
        vy = vel_ff[1] + MPC_XY_P * (pos_sp[1] - pos[1])
        vz = ops.clip(vel_ff[2] + MPC_Z_P * (pos_sp[2] - pos[2]), -MPC_Z_VEL_MAX_DN, MPC_Z_VEL_MAX_UP)
        speed = ops.sqrt(vx * vx + vy * vy)
        scale = ops.where(speed > MPC_XY_VEL_MAX, MPC_XY_VEL_MAX / ops.maximum(speed, _EPS), 1.0)
        vx, vy = vx * scale, vy * scale

        # velocity PID in acceleration units; D on the low-passed derivative of the velocity
        self._differentiate_velocity(dt_s, vel)
        ix, iy = self.vel_integral[0], self.vel_integral[1]
        iz = ops.clip(self.vel_integral[2], -g, g)
        ex, ey, ez = vx - vel[0], vy - vel[1], vz - vel[2]
        ddx, ddy, ddz = self._vel_dot
        ax = MPC_XY_VEL_P_ACC * ex + ix - MPC_XY_VEL_D_ACC * ddx
        ay = MPC_XY_VEL_P_ACC * ey + iy - MPC_XY_VEL_D_ACC * ddy
        az = MPC_Z_VEL_P_ACC * ez + iz - MPC_Z_VEL_D_ACC * ddz

        # _accelerationControl: thrust direction from the horizontal acceleration and gravity
        # (vertical acceleration decoupled from the tilt), limited, collective from the hover thrust
        norm = ops.sqrt(ax * ax + ay * ay + g * g)
        ux, uy, uz = ax / norm, ay / norm, g / norm
        ux, uy, uz = self._limit_tilt(ux, uy, uz)
        collective = ops.maximum(hover * (1.0 + az / g) / uz, MPC_THR_MIN)
        tx, ty, tz = ux * collective, uy * collective, uz * collective

        # vertical anti-windup at the thrust limits
        hold_z = ((tz <= MPC_THR_MIN) & (ez <= 0.0)) | ((tz >= MPC_THR_MAX) & (ez >= 0.0))
        ez = ops.where(hold_z, 0.0, ez)
        # vertical priority, keeping a horizontal margin
        txy = ops.sqrt(tx * tx + ty * ty)
        allotted = ops.minimum(txy, MPC_THR_XY_MARG)
        tz = ops.minimum(tz, ops.sqrt(MPC_THR_MAX * MPC_THR_MAX - allotted * allotted))
        txy_max = ops.sqrt(ops.maximum(MPC_THR_MAX * MPC_THR_MAX - tz * tz, 0.0))
        shrink = ops.where(txy > txy_max, txy_max / ops.maximum(txy, _EPS), 1.0)
        tx, ty = tx * shrink, ty * shrink
        # horizontal tracking anti-windup: the integrator unwinds what the saturation took
        px, py = tx * (g / hover), ty * (g / hover)
        arw = ops.where(ax * ax + ay * ay > px * px + py * py, 2.0 / MPC_XY_VEL_P_ACC, 0.0)
        ex, ey = ex - arw * (ax - px), ey - arw * (ay - py)
        self.vel_integral = [ix + MPC_XY_VEL_I_ACC * ex * dt_s, iy + MPC_XY_VEL_I_ACC * ey * dt_s,
                             iz + MPC_Z_VEL_I_ACC * ez * dt_s]
        return tx, ty, tz

    def _differentiate_velocity(self, dt_s, vel) -> None:
        """PX4 1.13's BlockDerivative of the velocity estimate, low-passed at MPC_VELD_LP (from a
        batch's trials' second velocity since their reset)."""
        if self._vel_previous is not None and dt_s > 0.0:
            b = 2.0 * math.pi * MPC_VELD_LP_HZ * dt_s
            a = b / (1.0 + b)
            vel_dot = [d + a * ((v - p) / dt_s - d) for d, v, p in zip(self._vel_dot, vel, self._vel_previous)]
            fresh = self._vel_fresh
            self._vel_dot = vel_dot if not self.batch_shape else [np.where(fresh, d, n) for d, n in zip(self._vel_dot, vel_dot)]
        self._vel_previous = vel
        if self.batch_shape:
            self._vel_fresh = np.zeros(self.batch_shape, dtype=bool)

    def _limit_tilt(self, ux, uy, uz):
        """ControlMath::limitTilt: the unit thrust direction at most MPC_TILTMAX_AIR from up."""
        ops = self._ops
        angle = ops.minimum(ops.acos(ops.clip(uz, -1.0, 1.0)), MPC_TILTMAX_AIR_RAD)
        horizontal = ops.sqrt(ux * ux + uy * uy)
        level = horizontal < _EPS  # straight up: any horizontal direction (PX4 takes x)
        rx = ops.where(level, 1.0, ux / ops.maximum(horizontal, _EPS))
        ry = ops.where(level, 0.0, uy / ops.maximum(horizontal, _EPS))
        s = ops.sin(angle)
        return s * rx, s * ry, ops.cos(angle)

    def _thrust_to_attitude(self, thrust, yaw_sp_rad) -> list:
        """ControlMath::bodyzToAttitude in ENU/FLU: body z along the thrust, body x in the plane of
        the yaw setpoint's heading (y_C = heading turned a quarter left; x = y_C × z, y = z × x)."""
        ops, shape = self._ops, self.batch_shape
        tx, ty, tz = thrust
        n = ops.sqrt(tx * tx + ty * ty + tz * tz)
        zx, zy, zz = tx / n, ty / n, tz / n  # the collective is ≥ MPC_THR_MIN: never zero
        yaw = np.asarray(yaw_sp_rad, dtype=float) if shape else float(yaw_sp_rad)
        cx, cy = -ops.sin(yaw), ops.cos(yaw)
        bx, by, bz = cy * zz, -cx * zz, cx * zy - cy * zx  # y_C × z with y_C = (cx, cy, 0)
        nb = ops.sqrt(bx * bx + by * by + bz * bz)
        bx, by, bz = bx / nb, by / nb, bz / nb
        yx, yy, yz = zy * bz - zz * by, zz * bx - zx * bz, zx * by - zy * bx
        rot = ops.stack(shape, bx, yx, zx, by, yy, zy, bz, yz, zz).reshape(shape + (3, 3))
        return ops.components(frames.rotmat_to_quat(rot), shape, 4)

    # --- mc_att_control and mc_rate_control --------------------------------------------------------

    def _attitude_to_motors(self, dt_s, q, qd, thrust_norm, rates_flu, angular_accel_flu, landed) -> np.ndarray:
        shape = self.batch_shape
        rate_sp = self._attitude_control(q, qd)
        # into PX4's FRD body frame, the three vectors in one conversion
        if shape:
            flu = np.stack([frames.stack_components(shape, *rate_sp), np.broadcast_to(rates_flu, shape + (3,)),
                            np.broadcast_to(angular_accel_flu, shape + (3,))], axis=-2)
            frd = frames.flu_to_frd(flu)
            rate_sp_frd, rates_frd, accel_frd = ([frd[..., i, k] for k in range(3)] for i in range(3))
        else:
            flu = np.array([rate_sp, rates_flu, angular_accel_flu])
            rate_sp_frd, rates_frd, accel_frd = frames.flu_to_frd(flu).tolist()
        roll, pitch, yaw = self._rate_control(dt_s, rate_sp_frd, rates_frd, accel_frd, landed)
        return self._mix(roll, pitch, yaw, thrust_norm)

    def _attitude_control(self, q, qd) -> tuple:
        """AttitudeControl::update (ENU/FLU; the rotations are the same physical ones as in
        NED/FRD): body rate setpoint, FLU, rad/s."""
        ops = self._ops
        # the shortest rotation of the thrust axis (world frame), then the current attitude
        ez, ezd = _z_axis(q), _z_axis(qd)
        dot = ez[0] * ezd[0] + ez[1] * ezd[1] + ez[2] * ezd[2]
        cross = (ez[1] * ezd[2] - ez[2] * ezd[1], ez[2] * ezd[0] - ez[0] * ezd[2], ez[0] * ezd[1] - ez[1] * ezd[0])
        w = 1.0 + dot
        n = ops.sqrt(w * w + cross[0] * cross[0] + cross[1] * cross[1] + cross[2] * cross[2])
        opposite = w < _EPS  # thrust axis to be turned over: PX4 takes the full attitude
        tilt = (w / ops.maximum(n, _EPS),) + tuple(c / ops.maximum(n, _EPS) for c in cross)
        reduced = tuple(ops.where(opposite, d, r) for d, r in zip(qd, _qmul(tilt, q)))
        # the yaw left over, scaled by MC_YAW_WEIGHT
        dyaw = _qmul(_qconj(reduced), qd)
        sign = ops.where(dyaw[0] < 0.0, -1.0, 1.0)
        cw, sz = ops.clip(sign * dyaw[0], -1.0, 1.0), ops.clip(sign * dyaw[3], -1.0, 1.0)
        yaw_part = (ops.cos(MC_YAW_WEIGHT * ops.acos(cw)), 0.0, 0.0, ops.sin(MC_YAW_WEIGHT * ops.asin(sz)))
        weighted = _qmul(reduced, yaw_part)
        # quaternion error → rate setpoint
        qe = _qmul(_qconj(q), weighted)
        sign = ops.where(qe[0] < 0.0, -2.0, 2.0)
        return tuple(ops.clip(sign * e * k, -lim, lim)
                     for e, k, lim in zip(qe[1:], self._att_gain, MC_RATE_MAX_RAD_S))

    def _rate_control(self, dt_s, rate_sp, rate, angular_accel, landed) -> list:
        """RateControl::update (FRD): normalised torque controls; the integrator after."""
        ops = self._ops
        torque, integral = [], []
        for k in range(3):
            error = rate_sp[k] - rate[k]
            i_now = self.rate_integral[k]
            torque.append(self._rate_p[k] * error + i_now - self._rate_d[k] * angular_accel[k]
                          + MC_RATE_FF[k] * rate_sp[k])
            error = ops.where(self.saturation_positive[k], ops.minimum(error, 0.0), error)
            error = ops.where(self.saturation_negative[k], ops.maximum(error, 0.0), error)
            fade = error / RATE_I_REDUCTION_RAD_S
            fade = ops.maximum(0.0, 1.0 - fade * fade)
            grown = ops.clip(i_now + fade * self._rate_i[k] * error * dt_s, -MC_RATE_INT_LIM[k], MC_RATE_INT_LIM[k])
            integral.append(ops.where(landed, i_now, grown))
        self.rate_integral = integral
        return torque

    # --- the mixer ---------------------------------------------------------------------------------

    def _mix(self, roll, pitch, yaw, thrust) -> np.ndarray:
        """MultirotorMixer::mix with air mode disabled (module docstring): outputs (..., 4), 0..1."""
        ops, shape = self._ops, self.batch_shape
        roll, pitch, yaw = (ops.clip(c, -1.0, 1.0) for c in (roll, pitch, yaw))
        thrust = ops.clip(np.asarray(thrust, dtype=float) if shape else float(thrust), 0.0, 1.0)
        out = [roll * r + pitch * p + thrust * t for r, p, t in zip(MIX_ROLL, MIX_PITCH, MIX_THRUST)]
        out = self._desaturate(MIX_THRUST, out, 1.0, reduce_only=True)
        out = self._desaturate(MIX_ROLL, out, 1.0)
        out = self._desaturate(MIX_PITCH, out, 1.0)
        out = [o + yaw * y for o, y in zip(out, MIX_YAW)]
        out = self._desaturate(MIX_YAW, out, MIX_YAW_HEADROOM)
        out = self._desaturate(MIX_THRUST, out, 1.0, reduce_only=True)
        out = [ops.clip(o, 0.0, 1.0) for o in out]
        self._note_saturation(out)
        return ops.stack(shape, *out)

    def _desaturate(self, direction, out, high, reduce_only=False) -> list:
        """minimize_saturation: move the outputs along ``direction`` by the gain that removes the
        largest excursion from [0, high], then by half the gain still left (which balances an
        excursion on both sides); with ``reduce_only`` nothing moves if the first gain is positive."""
        ops = self._ops
        if not self.batch_shape and all(0.0 <= o <= high for o in out):
            return out  # nothing to desaturate: both gains are zero
        k1 = self._desaturation_gain(direction, out, high)
        if reduce_only:
            k1 = ops.where(k1 > 0.0, 0.0, k1)
        out = [o + k1 * d for o, d in zip(out, direction)]
        k2 = 0.5 * self._desaturation_gain(direction, out, high)
        if reduce_only:
            k2 = ops.where(k1 == 0.0, 0.0, k2)
        return [o + k2 * d for o, d in zip(out, direction)]

    def _desaturation_gain(self, direction, out, high):
        """compute_desaturation_gain: the smallest and largest gains that bring each saturated
        output back to its limit, summed."""
        ops = self._ops
        k_min = k_max = 0.0
        for o, d in zip(out, direction):
            k = ops.where(o < 0.0, -o / d, ops.where(o > high, (high - o) / d, 0.0))
            k_min, k_max = ops.minimum(k_min, k), ops.maximum(k_max, k)
        return k_min + k_max

    def _note_saturation(self, out) -> None:
        """update_saturation_status, air mode disabled: a motor clipping low saturates each axis
        in the direction that would lower it further."""
        pos, neg = [False] * 3, [False] * 3
        for o, scales in zip(out, zip(MIX_ROLL, MIX_PITCH, MIX_YAW)):
            low = o < MIX_LOW_CLIP
            for axis, scale in enumerate(scales):
                if scale > 0.0:
                    neg[axis] = neg[axis] | low
                else:
                    pos[axis] = pos[axis] | low
        self.saturation_positive, self.saturation_negative = pos, neg
