"""The simulated world: plant, PX4-like autopilot and commander, sensors — one object.

Both the in-process ``sim`` backend (``sim/devices.py``) and the wire-protocol emulators
(``sim/emulators/``) drive a :class:`SimWorld`, so arming rules, mode switches, failsafes and the
physics are written once. Time advances only through :meth:`SimWorld.step_to`, in fixed physics
steps; a lockstep clock calls it with each control deadline, the emulators with wall-clock time.

The :class:`Commander` reproduces the PX4 behaviour the companion depends on [SRC: PX4 docs and
commander sources, as condensed in reference/mavlink-px4.md and reliability-targets.md]:

* arming only on the ground, with a fresh external-vision pose (EKF2 needs one) and no failed
  preflight check; auto-disarm ``COM_DISARM_PRFLT`` s after arming without take-off;
* OFFBOARD only while a setpoint stream is fresh (last setpoint < 0.5 s old); reported in the
  mode once switched;
* offboard loss: no setpoint for ``COM_OF_LOSS_T`` → the ``COM_OBL_RC_ACT`` action (Land, Hold;
  the RC-dependent Position/Altitude fall back to Land, there being no RC);
* HOLD keeps the position at entry, LAND descends at ``MPC_LAND_SPEED`` and disarms
  ``COM_DISARM_LAND`` s after touchdown; disarm in the air is refused unless forced (kill).

The autopilot (``sim/autopilot.py``, PX4's control written from PX4) runs every
``AUTOPILOT_DIVIDER`` physics steps (250 Hz at the default 1 kHz physics) [ASM: PX4's attitude loop
rate on common boards; it keeps the simulation fast] on its own estimate (``sim/px4_estimator.py``,
EKF2's role), which is fed every IMU sample and the vision poses the companion forwards — never the
plant's state. Its motor outputs (0..1) go to the plant, which turns them into thrust with the true
rotors. Setpoints and vision poses reach it ``MAVLINK_DELAY_S`` after they are sent; the commander
dates a setpoint's freshness and a pose's measurement by that arrival. The plant's ``on_ground``
stands in for PX4's land detector (in air, touchdown).
"""

from __future__ import annotations

import enum
import math
from collections import deque
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from companion import frames
from companion.config import VehicleConfig, with_changes
from companion.errors import ConfigError, InputRejected
from companion.types import (
    ActuatorSetpoint,
    AttitudeSetpoint,
    Chi,
    FlightMode,
    ImuSample,
    JointMode,
    JointState,
    PoseSample,
    Setpoint,
    SpoolState,
    VehicleTelemetry,
)
from companion.validation import require_finite_array

from ._ops import one_per_trial
from .autopilot import Demand, DemandKind, Px4StandIn
from .plant import Plant, Scene
from .px4_estimator import Px4Estimator
from .sensors import ImuSensor, JointEncoder, MocapSensor
from .truth import TruthVehicle, nominal_truth

AUTOPILOT_DIVIDER = 4
OFFBOARD_FRESH_S = 0.5  # PX4 accepts OFFBOARD only with a setpoint younger than this
EV_FRESH_S = 0.5  # arming needs an external-vision pose younger than this (EV_MAX_INTERVAL × 2.5)
IDLE_THRUST_NORM = 0.05  # armed on the ground, motors spinning at idle [ASM]
BATTERY_V = 16.2  # 4S pack under load [ASM]
# ASM: a SET_ATTITUDE_TARGET (63 bytes framed) takes 0.7 ms on the 921600-baud TELEM2 UART, an
# ODOMETRY (244 bytes) 2.6 ms; PX4's MAVLink receive thread reads the UART in chunks and publishes
# at once, and the consumer picks the topic up on its next cycle: ≈ 3 ms in all
MAVLINK_DELAY_S = 0.003


class CommandResult(enum.IntEnum):
    """MAV_RESULT values."""

    ACCEPTED = 0
    TEMPORARILY_REJECTED = 1
    DENIED = 2
    UNSUPPORTED = 3
    FAILED = 4


# A vehicle set up for indoor mocap flight as README's Pi section describes [ASM]; stock PX4
# defaults differ (PX4_STOCK_PARAMS) and the flight link's preflight check says how.
CONFIGURED_PARAMS: dict[str, float] = {
    "COM_OF_LOSS_T": 1.0,
    "COM_OBL_RC_ACT": 4.0,  # Land
    "COM_RC_IN_MODE": 4.0,  # no RC required
    "COM_RCL_EXCEPT": 4.0,  # ignore RC loss in offboard
    "NAV_DLL_ACT": 0.0,
    "COM_DISARM_LAND": 2.0,
    "COM_DISARM_PRFLT": 10.0,
    "EKF2_EV_CTRL": 15.0,  # horizontal + vertical position, velocity, yaw
    "EKF2_HGT_REF": 3.0,  # vision height
    "EKF2_EV_DELAY": 10.0,
    "MPC_THR_HOVER": 0.37,
    "MPC_LAND_SPEED": 0.7,
    "SYS_FAILURE_EN": 0.0,
}

PX4_STOCK_PARAMS: dict[str, float] = {
    **CONFIGURED_PARAMS,
    "COM_OBL_RC_ACT": 0.0,  # Position: needs RC
    "COM_RC_IN_MODE": 0.0,
    "COM_RCL_EXCEPT": 0.0,
    "EKF2_EV_CTRL": 0.0,
    "EKF2_HGT_REF": 1.0,  # GPS
    "MPC_THR_HOVER": 0.5,
}


@dataclass
class _Hold:
    pos_enu_m: np.ndarray
    yaw_rad: float


class Commander:
    """PX4's arming, mode and failsafe rules (see the module docstring), and what the companion's
    messages do on arrival: setpoints to the autopilot, vision poses to its estimator. One trial's:
    it sees the world through that trial's :class:`Lane`."""

    def __init__(self, world: "Lane", params: dict[str, float] | None = None):
        self._world = world
        self.params: dict[str, float] = dict(CONFIGURED_PARAMS)
        self.params["MPC_THR_HOVER"] = world.cfg.control.hover_thrust_norm
        self.params.update(params or {})
        self.armed = False
        self.mode = FlightMode.POSITION
        self.setpoint: Setpoint | None = None
        self.setpoint_t_s = -math.inf
        self.ev_pose_t_s = -math.inf
        self.armed_t_s = -math.inf
        self.touchdown_t_s = math.nan
        self.took_off = False
        self.events: list[tuple[float, str]] = []
        self._hold: _Hold | None = None
        self._inbox: deque[tuple[float, Setpoint | PoseSample]] = deque()  # (arrival time, message)
        self._estimator_resets = 0  # the estimator's resets the hold target has followed
        self._position_control_active = False

    # --- commands (each returns the MAV_RESULT the real PX4 would) ----------------------------

    def arm(self) -> CommandResult:
        w = self._world
        self._receive_all_sent()
        if self.armed:
            return CommandResult.ACCEPTED
        if not w.on_ground:  # the plant's ground contact stands in for PX4's land detector
            return CommandResult.DENIED
        if self.params["EKF2_EV_CTRL"] and w.t_s - self.ev_pose_t_s > EV_FRESH_S:
            self._event("arming denied: no external-vision position")
            return CommandResult.DENIED
        self.armed, self.armed_t_s, self.took_off = True, w.t_s, False
        w.arming_dropouts_begin()
        self._event("armed")
        return CommandResult.ACCEPTED

    def disarm(self, force: bool = False) -> CommandResult:
        self._receive_all_sent()
        if not self.armed:
            return CommandResult.ACCEPTED
        if not force and not self._world.on_ground:
            self._event("disarm denied: in air")
            return CommandResult.DENIED
        self._disarm("disarmed" if not force else "killed")
        return CommandResult.ACCEPTED

    def kill(self) -> CommandResult:
        return self.disarm(force=True)

    def set_mode(self, mode: FlightMode) -> CommandResult:
        self._receive_all_sent()
        return self._switch_mode(mode)

    def _switch_mode(self, mode: FlightMode) -> CommandResult:
        w = self._world
        if mode is FlightMode.OFFBOARD:
            if w.t_s - self.setpoint_t_s > OFFBOARD_FRESH_S:
                self._event("offboard denied: no setpoint stream")
                return CommandResult.TEMPORARILY_REJECTED
        elif mode in (FlightMode.HOLD, FlightMode.POSITION, FlightMode.LAND):
            self._hold = _Hold(w.estimator.pos_enu_m, w.estimator.yaw_rad)  # where PX4 believes it is
        elif mode is not FlightMode.OFFBOARD:
            return CommandResult.UNSUPPORTED
        if mode is not self.mode:
            self._event(f"mode {self.mode.value} -> {mode.value}")
        self.mode = mode
        return CommandResult.ACCEPTED

    def land(self) -> CommandResult:
        return self.set_mode(FlightMode.LAND)

    def offboard_setpoint(self, setpoint: Setpoint) -> None:
        """A setpoint sent now: it takes effect ``MAVLINK_DELAY_S`` later (:meth:`receive`)."""
        self._queue(setpoint)

    def external_pose(self, pose: PoseSample) -> None:
        """A vision pose sent now: EKF2 gets it ``MAVLINK_DELAY_S`` later (:meth:`receive`); one
        without tracking or with a non-finite position is dropped, as PX4 drops it."""
        if pose.tracking_valid and np.all(np.isfinite(pose.pos_enu_m)):
            self._queue(pose)

    def _queue(self, message: Setpoint | PoseSample) -> None:
        arrival = self._world.t_s + MAVLINK_DELAY_S
        self._inbox.append((arrival, message))
        self._world.queued(arrival)

    @property
    def next_arrival_s(self) -> float:
        """When the oldest message on the link reaches the autopilot (inf: none under way)."""
        return self._inbox[0][0] if self._inbox else math.inf

    # --- per physics step -------------------------------------------------------------------

    def receive(self, t_s: float) -> None:
        """Deliver the messages that have arrived by ``t_s``, in the order they were sent."""
        inbox = self._inbox
        while inbox and inbox[0][0] <= t_s + 1e-9:
            self._deliver(*inbox.popleft())

    def _receive_all_sent(self) -> None:
        """A command travels the link behind what was sent before it: that arrives first, now (the
        command's own transit is not modelled; it takes effect at once, as its ACK says)."""
        while self._inbox:
            self._deliver(self._world.t_s, self._inbox.popleft()[1])

    def _deliver(self, arrival_s: float, message: Setpoint | PoseSample) -> None:
        if isinstance(message, PoseSample):
            self.ev_pose_t_s = arrival_s
            self._world.estimator.vision(message, arrival_s, 1e-3 * self.params["EKF2_EV_DELAY"])
        else:
            self.setpoint, self.setpoint_t_s = message, arrival_s

    def demand(self) -> Demand:
        """What the autopilot is to do for the next control period, on its own estimate."""
        w = self._world
        est = w.estimator
        self._follow_estimator_resets()
        if not self.armed:
            self._position_control_active = False
            return Demand(DemandKind.OFF)
        t = w.t_s
        # the plant's ground contact stands in for PX4's land detector (in air, touchdown)
        landed = w.on_ground
        if not landed:
            self.took_off = True
            self.touchdown_t_s = math.nan
        elif self.took_off and math.isnan(self.touchdown_t_s):
            self.touchdown_t_s = t
        if self.mode is FlightMode.OFFBOARD and t - self.setpoint_t_s > self.params["COM_OF_LOSS_T"]:
            action = int(self.params["COM_OBL_RC_ACT"])
            self._event(f"offboard lost for {self.params['COM_OF_LOSS_T']:g} s: failsafe action {action}")
            self._switch_mode(FlightMode.HOLD if action == 5 else FlightMode.LAND)
        if not self.took_off and t - self.armed_t_s > self.params["COM_DISARM_PRFLT"] and self.mode is not FlightMode.OFFBOARD:
            self._disarm("auto-disarm: no take-off")
            return Demand(DemandKind.OFF)
        if self.mode is FlightMode.LAND and self.took_off and not math.isnan(self.touchdown_t_s) \
                and t - self.touchdown_t_s >= self.params["COM_DISARM_LAND"]:
            self._disarm("auto-disarm: landed")
            return Demand(DemandKind.OFF)
        flying_position = self.mode is not FlightMode.OFFBOARD and self._hold is not None \
            and not (landed and not self.took_off)
        entering = flying_position and not self._position_control_active
        self._position_control_active = flying_position
        if self.mode is FlightMode.OFFBOARD and self.setpoint is not None:
            if isinstance(self.setpoint, ActuatorSetpoint):
                return Demand(DemandKind.ACTUATORS, actuators=self.setpoint)
            return Demand(DemandKind.ATTITUDE, attitude=self.setpoint)
        if not flying_position:  # armed on the ground: idle, level at the present heading
            level = frames.euler_zyx_to_quat(np.array([0.0, 0.0, est.yaw_rad]))
            return Demand(DemandKind.ATTITUDE, attitude=AttitudeSetpoint(level, IDLE_THRUST_NORM))
        target = self._hold.pos_enu_m.copy()
        vel_sp = np.zeros(3)
        if self.mode is FlightMode.LAND:
            vel_sp[2] = -self.params["MPC_LAND_SPEED"]
            target[2] = est.pos_enu_m[2]
        return Demand(DemandKind.POSITION, pos_sp_enu_m=target, vel_sp_enu_m_s=vel_sp, yaw_sp_rad=self._hold.yaw_rad,
                      reset_position=entering)

    def _follow_estimator_resets(self) -> None:
        """Move the hold target with the estimate when EKF2 resets it (a first vision pose, vision
        back after a long gap), as PX4's position controller does with the reset deltas."""
        est = self._world.estimator
        if est.reset_count == self._estimator_resets:
            return
        self._estimator_resets = est.reset_count
        if self._hold is not None:
            self._hold = _Hold(self._hold.pos_enu_m + est.last_reset_pos_enu_m,
                               float(frames.wrap_angle(self._hold.yaw_rad + est.last_reset_yaw_rad)))

    def _disarm(self, why: str) -> None:
        self.armed = False
        self.mode = FlightMode.POSITION if self.mode is FlightMode.OFFBOARD else self.mode
        self._event(why)

    def _event(self, what: str) -> None:
        self.events.append((self._world.t_s, what))


class SimWorld:
    """Plant + commanders + sensors, advanced in fixed physics steps by :meth:`step_to`.

    A batch (``batch_shape``, one axis) flies that many trials in one world, each with its own
    commander: ``cfg`` (the simulator's settings per trial may differ where the plant's and the
    mocap's may), ``scene`` and ``truth`` are one for all or one per trial, ``seed`` one integer
    per trial (an integer ``s``: trial k's is ``s + k``). Trial k's world, as its devices and
    commander see it, is :meth:`lane`; that of a world without a batch is the world itself, whose
    readings (``telemetry`` …) are its lane's. Every trial of a batch draws its random streams from
    its seed as a world of that seed alone does, and flies as that world flies.
    """

    def __init__(self, cfg: VehicleConfig | Sequence[VehicleConfig], scene: Scene | Sequence[Scene], seed=0,
                 px4_params: dict[str, float] | None = None, truth: TruthVehicle | Sequence[TruthVehicle] | None = None,
                 batch_shape: tuple[int, ...] = ()):
        self.batch_shape = shape = tuple(int(n) for n in batch_shape)
        if len(shape) > 1:
            raise ConfigError(f"batch_shape = {shape}: a world's batch has one axis")
        count = shape[0] if shape else 1
        cfgs, scenes, truths = (one_per_trial(name, value, shape, kind) for name, value, kind in
                                (("cfg", cfg, VehicleConfig), ("scene", scene, Scene), ("truth", truth, TruthVehicle)))
        cfgs, scenes, truths = (items * count if len(items) == 1 else items for items in (cfgs, scenes, truths))
        truths = [t if t is not None else nominal_truth(c) for t, c in zip(truths, cfgs)]
        seeds = [int(seed) + k for k in range(count)] if np.ndim(seed) == 0 else one_per_trial("seed", list(seed), shape)
        self.cfg = cfg = cfgs[0]  # the nominal vehicle: what the autopilot stand-in is configured for
        for k, other in enumerate(cfgs):
            if other is not cfg and with_changes(other, sim=with_changes(other.sim, wind=cfg.sim.wind,
                                                                          mocap=cfg.sim.mocap)) != cfg:
                raise ConfigError(f"cfg[{k}] differs from cfg[0] outside sim.wind and sim.mocap: the trials of a "
                                  "batch share the vehicle file, the autopilot and every other sensor")
        self.truths = tuple(truths)
        rngs = [np.random.default_rng(int(s)) for s in seeds]
        plant_seeds = [int(rng.integers(2 ** 31)) for rng in rngs]

        def each(items: list):
            return items if shape else items[0]

        self.plant = Plant(each(cfgs), each(scenes), seed=np.array(plant_seeds) if shape else plant_seeds[0],
                           batch_shape=shape, truth=each(truths))
        self._lanes = [Lane(self, k) for k in range(count)] if shape else [Lane(self, None)]
        self.commanders = [Commander(lane, px4_params) for lane in self._lanes]
        self.autopilot = Px4StandIn(cfg, batch_shape=shape, params=self.commanders[0].params)
        self.estimator = Px4Estimator(cfg.sim.imu.rate_hz, batch_shape=shape)
        sensors_on = cfg.sim.sensors_enabled
        self.mocap_sensor = MocapSensor(each([c.sim.mocap for c in cfgs]),
                                        each([np.random.default_rng(rng.integers(2 ** 31)) for rng in rngs]),
                                        enabled=sensors_on, batch_shape=shape)
        self.imu_sensor = ImuSensor(cfg.sim.imu, each([np.random.default_rng(rng.integers(2 ** 31)) for rng in rngs]),
                                    enabled=sensors_on, batch_shape=shape,
                                    misalignment_rad=np.array(each([t.imu_misalignment_rad for t in truths])))
        self.encoder = JointEncoder(cfg.sim.encoder)
        self.physics_dt_s = 1.0 / cfg.sim.physics_rate_hz
        self._imu_period_s = 1.0 / cfg.sim.imu.rate_hz
        self._next_imu_s = 0.0
        self._imu: ImuSample | None = None
        self._step_index = 0
        # what the joints were last told (the plant starts holding its initial angles)
        # (a batch's: each trial's mode value, and its goal)
        start_alpha = np.array(scenes[0].start_alpha_rad, dtype=float)
        self.joint_goal: tuple = (JointMode.POSITION if not shape else np.full(shape, JointMode.POSITION.value),
                                  np.broadcast_to(start_alpha, shape + (2,)).copy())
        self._spool_duty = np.zeros(shape)
        self.commands_changed = False  # a batch's joint goals or spool duties, given since the plant last took them
        self.mocap_sensor.record(0.0, self.plant.frame_centre_enu_m, self.plant.q_wxyz)
        # (start, end) after the first arming, per trial of a batch
        self.dropouts_after_arming_s: tuple[tuple[float, float], ...] | list = () if not shape else [()] * count
        self._next_arrival_s = math.inf  # a batch's: the soonest a message on any trial's link arrives
        self._pending_vision: list[tuple[int, PoseSample, float, float]] = []

    @property
    def commander(self) -> Commander:
        """The commander of a world without a batch."""
        if self.batch_shape:
            raise ConfigError(f"a world of {self.batch_shape[0]} trials has one commander per trial: use commanders[k]")
        return self.commanders[0]

    @property
    def truth(self) -> TruthVehicle:
        """The true vehicle of a world without a batch."""
        if self.batch_shape:
            raise ConfigError(f"a world of {self.batch_shape[0]} trials has one truth per trial: use truths[k]")
        return self.truths[0]

    def lane(self, trial: int | None = None) -> "Lane":
        """Trial ``trial``'s world (None: that of a world without a batch)."""
        if (trial is None) != (not self.batch_shape):
            raise ConfigError(f"lane({trial!r}): a world of batch {self.batch_shape} has "
                              + ("lanes 0…n−1" if self.batch_shape else "one lane, lane()"))
        return self._lanes[0 if trial is None else trial]

    def arming_dropouts_begin(self, trial: int | None = None) -> None:
        """The vehicle armed: the mocap dropouts timed from arming are placed now (a sweep trial's,
        whose mission starts at its arming), once."""
        if trial is None:
            for start, end in self.dropouts_after_arming_s:
                self.mocap_sensor.force_dropout(self.t_s + start, self.t_s + end)
            self.dropouts_after_arming_s = ()
            return
        for start, end in self.dropouts_after_arming_s[trial]:
            t0, t1 = np.full(self.batch_shape, np.nan), np.full(self.batch_shape, np.nan)
            t0[trial], t1[trial] = self.t_s + start, self.t_s + end
            self.mocap_sensor.force_dropout(t0, t1)
        self.dropouts_after_arming_s[trial] = ()

    @property
    def t_s(self) -> float:
        return self.plant.t_s

    def step_to(self, t_s: float) -> None:
        """Advance in whole physics steps until the world time reaches ``t_s`` (never past it by a step)."""
        plant = self.plant
        batch = bool(self.batch_shape)
        if batch:  # what the trials were told since the last step reaches the plant before it moves on
            self.flush_vision()
            if self.commands_changed:
                plant.set_joint_goal(*self.joint_goal)
                plant.set_spool_duty(self._spool_duty)
                self.commands_changed = False
        while plant.t_s + 0.5 * self.physics_dt_s < t_s:
            if self._step_index % AUTOPILOT_DIVIDER == 0:
                plant.set_motor_outputs(self._motor_outputs(AUTOPILOT_DIVIDER * self.physics_dt_s))
            crossing = plant.t_s + 1.5 * self.physics_dt_s >= self.mocap_sensor.next_capture_s
            if crossing:  # the sensor interpolates between the records around each capture instant
                self.mocap_sensor.record(plant.t_s, plant.frame_centre_enu_m, plant.q_wxyz)
            plant.step()
            self._step_index += 1
            if crossing:
                self.mocap_sensor.record(plant.t_s, plant.frame_centre_enu_m, plant.q_wxyz)
            if not batch:
                self.commanders[0].receive(plant.t_s)
            elif plant.t_s + 1e-9 >= self._next_arrival_s:
                self._receive(plant.t_s)
            if plant.t_s + 1e-12 >= self._next_imu_s:
                self._imu = self.imu_sensor.sample(plant.t_s, plant.omega_flu_rad_s, plant.specific_force_flu_m_s2,
                                                   plant.rotor_thrust_n)
                self.estimator.imu(self._imu)
                self._next_imu_s += self._imu_period_s

    def _motor_outputs(self, dt_s: float) -> np.ndarray:
        """The autopilot's motor outputs (0..1) for every commander's demand, on its estimator's state."""
        est = self.estimator
        if not self.batch_shape:
            demand = self.commanders[0].demand()
            if demand.kind is DemandKind.OFF:
                return np.zeros(4)
        else:
            demands = [c.demand() for c in self.commanders]
            if all(d.kind is DemandKind.OFF for d in demands):
                return np.zeros(self.batch_shape + (4,))
            demand = Demand.stack(demands, self.batch_shape)
            self.flush_vision()
        return self.autopilot.drive(dt_s, demand, est.q_wxyz, est.rates_flu_rad_s, est.angular_accel_flu_rad_s2,
                                    self.plant.on_ground, est.pos_enu_m, est.vel_enu_m_s)

    # --- a batch's links ------------------------------------------------------------------------

    def queued(self, trial: int | None, arrival_s: float) -> None:
        """A message set off on a trial's link, arriving at ``arrival_s``."""
        if trial is not None:
            self._next_arrival_s = min(self._next_arrival_s, arrival_s)

    def _receive(self, t_s: float) -> None:
        soonest = math.inf
        for commander in self.commanders:
            if commander.next_arrival_s <= t_s + 1e-9:
                commander.receive(t_s)
            soonest = min(soonest, commander.next_arrival_s)
        self._next_arrival_s = soonest
        self.flush_vision()

    def vision(self, trial: int, pose: PoseSample, arrival_s: float, delay_s: float) -> None:
        """A vision pose reached trial ``trial``'s estimator: fused with the others of the moment."""
        self._pending_vision.append((trial, pose, arrival_s, delay_s))

    def flush_vision(self) -> None:
        """Fuse the poses that reached the batch's trials since the last flush: each trial's in
        the order they came, the trials' together where they came at one instant."""
        pending, self._pending_vision = self._pending_vision, []
        while pending:
            seen: set[int] = set()
            now, later = [], []
            arrival, delay = pending[0][2], pending[0][3]
            for item in pending:  # a trial's poses keep their order: its second waits for the next round
                (later if item[0] in seen or item[2:] != (arrival, delay) else now).append(item)
                seen.add(item[0])
            reached = np.zeros(self.batch_shape, dtype=bool)
            pos = np.zeros(self.batch_shape + (3,))
            q = np.broadcast_to(np.array([1.0, 0.0, 0.0, 0.0]), self.batch_shape + (4,)).copy()
            for trial, pose, _, _ in now:
                reached[trial], pos[trial], q[trial] = True, pose.pos_enu_m, pose.q_wxyz
            self.estimator.vision(PoseSample(t_s=arrival, pos_enu_m=pos, q_wxyz=q), arrival, delay, trials=reached)
            pending = later

    # --- readings (a world without a batch: its lane's) ----------------------------------------

    def telemetry(self) -> VehicleTelemetry:
        return self.lane().telemetry()

    def imu(self) -> ImuSample | None:
        return self.lane().imu()

    def mocap(self) -> PoseSample | None:
        return self.lane().mocap()

    def true_pose(self) -> tuple[np.ndarray, np.ndarray]:
        return self.lane().true_pose()

    def set_joint_goal(self, mode: JointMode, value: np.ndarray) -> None:
        self.lane().set_joint_goal(mode, value)

    @property
    def servo_angle_rad(self) -> np.ndarray:
        return self.lane().servo_angle_rad

    def joint_state(self) -> JointState:
        return self.lane().joint_state()

    def set_spool_duty(self, duty: float) -> None:
        self.lane().set_spool_duty(duty)

    def spool_state(self) -> SpoolState:
        return self.lane().spool_state()

    def grasp_truth(self) -> dict:
        return self.lane().grasp_truth()


class _LaneEstimator:
    """One trial's view of a batch's PX4 estimator: what that trial's commander reads and sends."""

    def __init__(self, world: SimWorld, trial: int):
        self._world, self._trial = world, trial

    def _est(self) -> Px4Estimator:
        self._world.flush_vision()  # a pose that reached the trial is fused before its estimate is read
        return self._world.estimator

    @property
    def pos_enu_m(self) -> np.ndarray:
        return self._est().pos_enu_m[self._trial]

    @property
    def yaw_rad(self) -> float:
        return float(frames.quat_to_euler_zyx(self._est().q_wxyz[self._trial])[2])

    @property
    def reset_count(self) -> int:
        return int(self._est().reset_count[self._trial])

    @property
    def last_reset_pos_enu_m(self) -> np.ndarray:
        return self._est().last_reset_pos_enu_m[self._trial]

    @property
    def last_reset_yaw_rad(self) -> float:
        return float(self._est().last_reset_yaw_rad[self._trial])

    def vision(self, pose: PoseSample, arrival_t_s: float, delay_s: float) -> None:
        self._world.vision(self._trial, pose, arrival_t_s, delay_s)


class Lane:
    """One trial's world: what its commander reads and what its devices (``sim/devices.py``) read
    and drive — a batch's row ``trial``, or a world without a batch (``trial`` None)."""

    def __init__(self, world: SimWorld, trial: int | None):
        self.world, self.trial = world, trial
        self.cfg = world.cfg
        self._estimator = None  # the world builds its estimator after its lanes: taken on first use
        self._last_frame: PoseSample | None = None

    def _row(self, value):
        return value if self.trial is None else value[self.trial]

    @property
    def commander(self) -> Commander:
        return self.world.commanders[0 if self.trial is None else self.trial]

    @property
    def t_s(self) -> float:
        return self.world.plant.t_s

    @property
    def on_ground(self) -> bool:
        return self.world.plant.on_ground if self.trial is None else bool(self.world.plant.on_ground[self.trial])

    @property
    def estimator(self):
        if self._estimator is None:
            self._estimator = self.world.estimator if self.trial is None else _LaneEstimator(self.world, self.trial)
        return self._estimator

    def arming_dropouts_begin(self) -> None:
        self.world.arming_dropouts_begin(self.trial)

    def queued(self, arrival_s: float) -> None:
        self.world.queued(self.trial, arrival_s)

    def step_to(self, t_s: float) -> None:
        if self.trial is not None:
            raise ConfigError("a batch's trials move on together: through sim.devices.BatchLockstep, not one lane")
        self.world.step_to(t_s)

    # --- readings -----------------------------------------------------------------------------

    def telemetry(self) -> VehicleTelemetry:
        """What PX4 reports: its estimated attitude and rates; in air from the land detector's
        stand-in, the plant's ground contact."""
        w, c = self.world, self.commander
        w.flush_vision()
        est = w.estimator
        return VehicleTelemetry(
            t_s=w.plant.t_s, armed=c.armed, flight_mode=c.mode, in_air=not self.on_ground,
            q_wxyz=self._row(est.q_wxyz), rates_flu_rad_s=self._row(est.rates_flu_rad_s), imu=self.imu(),
            battery_v=BATTERY_V, health_ok=True)

    def imu(self) -> ImuSample | None:
        sample = self.world._imu
        if sample is None or self.trial is None:
            return sample
        return ImuSample(sample.t_s, sample.gyro_flu_rad_s[self.trial], sample.accel_flu_m_s2[self.trial])

    def mocap(self) -> PoseSample | None:
        frame = self.world.mocap_sensor.latest(self.world.plant.t_s)
        if self.trial is None:
            return frame
        k = self.trial
        if not frame.tracking_valid[k]:
            return None
        last = self._last_frame
        if last is None or last.frame_number != frame.frame_number[k]:  # one object per frame, as one trial's sensor keeps
            last = PoseSample(t_s=float(frame.t_s[k]), pos_enu_m=frame.pos_enu_m[k].copy(), q_wxyz=frame.q_wxyz[k].copy(),
                              tracking_valid=True, latency_s=float(frame.latency_s[k]), frame_number=int(frame.frame_number[k]))
            self._last_frame = last
        return last

    def true_pose(self) -> tuple[np.ndarray, np.ndarray]:
        plant = self.world.plant
        return self._row(plant.pos_enu_m).copy(), self._row(plant.q_wxyz).copy()

    def set_joint_goal(self, mode: JointMode, value: np.ndarray) -> None:
        w = self.world
        goal = np.array(value, dtype=float)
        mode = JointMode(mode)
        if self.trial is None:
            w.plant.set_joint_goal(mode, goal)
            w.joint_goal = (mode, goal)
            return
        if goal.shape != (2,):
            raise InputRejected(f"joint goal has shape {goal.shape}: one trial's is (2,)")
        require_finite_array("joint goal", goal)
        modes, goals = w.joint_goal
        modes[self.trial], goals[self.trial] = mode.value, goal
        w.commands_changed = True  # the plant takes every trial's at once, before the world's next step

    @property
    def servo_angle_rad(self) -> np.ndarray:
        """Where the servos' output shafts are (their encoders, before counts)."""
        return self._row(self.world.plant.servo_angle_rad).copy()

    def joint_state(self) -> JointState:
        p = self.world.plant
        return JointState(t_s=p.t_s, alpha_rad=self.world.encoder.measure(self._row(p.servo_angle_rad)),
                          dalpha_rad_s=self._row(p.dchi)[Chi.ALPHA].copy(),
                          current_a=np.asarray(self._row(p.joint_current_a), dtype=float).copy())

    def set_spool_duty(self, duty: float) -> None:
        w = self.world
        if self.trial is None:
            w.plant.set_spool_duty(float(duty))
            return
        w._spool_duty[self.trial] = float(np.clip(require_finite_array("spool duty", duty), -1.0, 1.0))
        w.commands_changed = True

    def grasp_truth(self) -> dict:
        """What the simulator knows of the grasp and the band switch cannot tell: whether the
        object was really held, where along the band it triggered, where it landed once released."""
        plant = self.world.plant
        mine = None if self.trial is None else (self.trial,)
        kinds = {kind for _, kind, detail in plant.events if mine is None or detail.get("trial") == mine}
        offset = float(self._row(np.asarray(plant.gripper.trigger_offset_m)))
        landed = np.asarray(self._row(plant.landed_enu_m), dtype=float)
        return {"held": "closed_holding" in kinds, "broke_away": "broke_away" in kinds,
                "offset_mm": round(1000.0 * offset, 1) if np.isfinite(offset) else None,
                "object_landed_enu_m": landed.round(3).tolist() if np.all(np.isfinite(landed)) else None}

    def spool_state(self) -> SpoolState:
        s = self.world.plant.spool
        g = self.world.plant.gripper
        return SpoolState(t_s=self.world.plant.t_s, spool_angle_rad=float(self._row(np.asarray(s.angle_rad))),
                          current_a=float(self._row(np.asarray(s.current_a))), supply_v=float(self._row(np.asarray(s.supply_v))),
                          duty=float(self._row(np.asarray(s.duty))), error_flags=0,
                          band_closed=bool(self._row(np.asarray(g.closed))))
