"""One Protocol per hardware role.

The brain talks to the world only through these. Each role has an in-process implementation over
the simulated plant (``sim/devices.py``) and a real driver (``drivers/``); one contract suite in
``tests/contract/`` runs against every implementation.

Shape, chosen so the real devices fit:

* Reads are non-blocking ``latest()`` calls returning the newest sample (or None before the
  first). Real drivers fill them from their own receive tasks or bus threads (NatNet frames,
  MAVSDK telemetry subscriptions, the Dynamixel bus thread, Jrk polling); the loop never waits
  on a device inside a tick.
* Commands are cheap: ``submit()`` hands a goal to the device's own writer; the flight link's
  ``send_setpoint`` is async because MAVSDK's calls are.
* Lifecycle is ``async start()`` / ``async close()``; ``close`` is idempotent and always leaves
  the device safe (motor stopped, torque as configured, stream stopped).
* A serial device whose thread loses its port says so in ``fault`` (a typed
  :class:`~companion.types.DeviceFault`, None while healthy) until its driver has reopened and
  re-configured it; the application turns a fault into a failsafe reason.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

from companion.types import (
    DeviceFault,
    JointCommand,
    JointState,
    PoseSample,
    Setpoint,
    SpoolState,
    VehicleTelemetry,
)


@runtime_checkable
class Clock(Protocol):
    """Monotonic seconds. The loop schedules on absolute deadlines of this clock."""

    def now_s(self) -> float: ...

    async def sleep_until(self, deadline_s: float) -> None:
        """Return at (or after) ``deadline_s``. A lockstep sim clock advances the world to it."""
        ...


@dataclass
class LinkStats:
    """Counters every receiving port keeps, reported by ``status`` and the flight log."""

    received: int = 0
    dropped: int = 0  # missed frames / sequence gaps
    rejected: int = 0  # malformed, non-finite or hostile input, never passed on
    extra: dict = field(default_factory=dict)


@runtime_checkable
class PoseSource(Protocol):
    """Motion capture: the vehicle rigid body's pose (NatNet on hardware)."""

    async def start(self) -> None: ...

    async def close(self) -> None: ...

    def latest(self) -> PoseSample | None: ...

    @property
    def stats(self) -> LinkStats: ...


@runtime_checkable
class FlightLink(Protocol):
    """The autopilot (PX4 over MAVLink via MAVSDK on hardware)."""

    async def start(self, timeout_s: float) -> None:
        """Connect and wait for the autopilot; DeviceError on timeout."""
        ...

    async def close(self) -> None: ...

    async def preflight_problems(self) -> list[str]:
        """Everything that forbids arming (parameters, health), each with its fix; [] if none."""
        ...

    async def arm(self) -> None: ...

    async def disarm(self) -> None: ...

    async def kill(self) -> None:
        """Motors off now, in the air or not."""
        ...

    async def start_offboard(self) -> None:
        """Switch to offboard; a setpoint must have been sent first (DeviceError otherwise)."""
        ...

    async def hold(self) -> None:
        """Leave offboard for the autopilot's own position hold."""
        ...

    async def land(self) -> None: ...

    async def send_setpoint(self, setpoint: Setpoint) -> None: ...

    async def send_mocap(self, pose: PoseSample) -> None:
        """Forward the mocap pose to the autopilot's estimator."""
        ...

    def telemetry(self) -> VehicleTelemetry | None: ...

    @property
    def stats(self) -> LinkStats: ...


@runtime_checkable
class ArmActuator(Protocol):
    """The two arm joints (Dynamixel XM430 ×2 over Protocol 2.0 on hardware)."""

    async def start(self) -> None: ...

    async def close(self) -> None: ...

    def submit(self, command: JointCommand) -> None:
        """Hand the next goal to the bus; limits are enforced in software too."""
        ...

    def latest(self) -> JointState | None: ...

    @property
    def fault(self) -> DeviceFault | None:
        """Set while the bus is lost and being reconnected; None while healthy."""
        ...

    @property
    def stats(self) -> LinkStats: ...


@runtime_checkable
class SpoolMotor(Protocol):
    """The gripper's opening motor (Pololu Jrk G2 + encoder on hardware) and band switch."""

    async def start(self) -> None: ...

    async def close(self) -> None:
        """Stops the motor, always."""
        ...

    def set_duty(self, duty: float) -> None:
        """Drive the spool at a duty cycle in [−1, 1]; positive winds the cables in."""
        ...

    def stop_motor(self) -> None: ...

    def latest(self) -> SpoolState | None: ...

    @property
    def fault(self) -> DeviceFault | None:
        """Set while the serial port is lost and being reconnected; None while healthy."""
        ...

    @property
    def stats(self) -> LinkStats: ...
