"""What the application does when a device's driver loses its port in flight.

The drivers' own side (event, typed fault, reconnect, re-configuration) is tested against the
emulators in test_dynamixel.py and test_jrk.py. Here the arm's port is lost while the vehicle
hovers, on the simulator, where a whole flight takes a few seconds: the fault, not the text of
any message, makes the failsafe hold; a bus back within ``safety.hold_s`` lets the mission go
on, one that stays lost lands the vehicle.
"""

from __future__ import annotations

from pathlib import Path

from companion.config import load_vehicle
from companion.core.safety import Failsafe
from companion.types import DeviceFault, DeviceFaultKind, JointCommand, JointState
from missions import load_mission
from tests.integration.test_fly_missions import _fly_when_airborne

CFG = load_vehicle()
HOVER = Path(__file__).resolve().parents[1] / "data" / "hover.toml"
DETAIL = "SerialException: device reports readiness to read but returned no data"


class LostArmBus:
    """The simulated arm behind a bus lost from now until world time ``back_s``: its driver
    reports the fault, its last reading ages and goals go nowhere, as the Dynamixel driver's do."""

    def __init__(self, arm, world, back_s: float):
        self._arm, self._world, self._back_s = arm, world, back_s
        self._since_s = world.t_s
        self._last = arm.latest()

    def _lost(self) -> bool:
        return self._world.t_s < self._back_s

    @property
    def fault(self) -> DeviceFault | None:
        if not self._lost():
            return None
        return DeviceFault(device="arm", kind=DeviceFaultKind.PORT_ERROR, since_s=self._since_s,
                           reconnect_attempts=1, detail=DETAIL)

    def latest(self) -> JointState | None:
        return self._last if self._lost() else self._arm.latest()

    def submit(self, command: JointCommand) -> None:
        if not self._lost():
            self._arm.submit(command)

    @property
    def stats(self):
        return self._arm.stats

    async def start(self) -> None:
        await self._arm.start()

    async def close(self) -> None:
        await self._arm.close()


def lose_the_arm_bus_for(duration_s: float):
    def act(world, companion):
        companion.ports.arm = LostArmBus(companion.ports.arm, world, world.t_s + duration_s)
    return act


def test_an_arm_bus_lost_in_flight_holds_then_lands_while_it_stays_lost():
    result, world, lost_s = _fly_when_airborne(load_mission(str(HOVER), vehicle=CFG), lose_the_arm_bus_for(60.0))
    history = [(t, state, reason) for t, state, reason in result.failsafe_history]
    t_hold, state, reason = history[0]
    assert state is Failsafe.HOLD and reason.startswith("arm port error, reconnecting") and DETAIL in reason
    assert t_hold - lost_s < 0.05  # at the next tick, not once the joints have gone stale
    t_land, state, reason = history[1]
    assert state is Failsafe.LAND and reason.startswith("arm port error") and reason.endswith(f"for {CFG.safety.hold_s:g} s")
    assert t_land - t_hold >= CFG.safety.hold_s
    assert result.outcome.startswith("failsafe land: arm port error")
    assert not world.commander.armed and world.plant.on_ground


def test_an_arm_bus_back_within_the_hold_lets_the_mission_go_on():
    result, world, _ = _fly_when_airborne(load_mission(str(HOVER), vehicle=CFG), lose_the_arm_bus_for(0.3))
    states = [state for _, state, _ in result.failsafe_history]
    assert states[:2] == [Failsafe.HOLD, Failsafe.NOMINAL] and Failsafe.LAND not in states
    assert result.failsafe_history[0][2].startswith("arm port error")
    assert result.outcome == "completed"
    assert not world.commander.armed and world.plant.on_ground
