"""Layer 1 of the safety model: what must hold before arming.

``parameter_problems`` checks the autopilot parameters that decide what PX4 does when the
companion, the mocap or the link fails (reference/reliability-targets.md §2). ``link_problems``
refuses a link whose telemetry has gone stale: the last sample of a dead link still says
"disarmed, healthy", so only its age tells. Each problem says what is wrong and how to fix it;
an empty list means the autopilot is fit for indoor offboard flight.
"""

from __future__ import annotations

import math
from typing import Mapping

from companion.config import VehicleConfig
from companion.types import VehicleTelemetry

# COM_OBL_RC_ACT values PX4 documents; only Land and Hold work indoors without RC and GPS.
_OBL_ACTIONS = {0: "Position", 1: "Altitude", 2: "Stabilized", 3: "Return", 4: "Land", 5: "Hold", 6: "Terminate", 7: "Disarm"}
HOVER_TOLERANCE = 0.08  # |MPC_THR_HOVER − hover_thrust_norm| above this is reported [ASM]

REQUIRED_PARAMS = ("COM_OF_LOSS_T", "COM_OBL_RC_ACT", "EKF2_EV_CTRL", "EKF2_HGT_REF", "MPC_THR_HOVER",
                   "COM_RC_IN_MODE", "SYS_FAILURE_EN")


def parameter_problems(params: Mapping[str, float], cfg: VehicleConfig) -> list[str]:
    problems = [f"{name}: not reported by the autopilot (is it PX4?)" for name in REQUIRED_PARAMS if name not in params]
    if problems:
        return problems
    loss = params["COM_OF_LOSS_T"]
    if not 0.2 <= loss <= 2.0:
        problems.append(f"COM_OF_LOSS_T = {loss:g} s: set 0.2–2.0 s so a lost companion is noticed quickly")
    action = int(params["COM_OBL_RC_ACT"])
    if action not in (4, 5):
        problems.append(f"COM_OBL_RC_ACT = {action} ({_OBL_ACTIONS.get(action, '?')}): set 4 (Land) or 5 (Hold); "
                        "the others need RC or GPS indoors")
    ev = int(params["EKF2_EV_CTRL"])
    if ev & 0b0011 != 0b0011:
        problems.append(f"EKF2_EV_CTRL = {ev}: set bits 0 and 1 (horizontal and vertical position; 15 for all) "
                        "so EKF2 fuses the forwarded mocap")
    if int(params["EKF2_HGT_REF"]) != 3:
        problems.append(f"EKF2_HGT_REF = {int(params['EKF2_HGT_REF'])}: set 3 (Vision) for mocap height")
    hover = params["MPC_THR_HOVER"]
    if not math.isfinite(hover) or abs(hover - cfg.control.hover_thrust_norm) > HOVER_TOLERANCE:
        problems.append(f"MPC_THR_HOVER = {hover:g} differs from control.hover_thrust_norm = "
                        f"{cfg.control.hover_thrust_norm:g} by more than {HOVER_TOLERANCE:g}: calibrate one and copy it to the other")
    if int(params["COM_RC_IN_MODE"]) != 4 and int(params.get("COM_RCL_EXCEPT", 0)) & 0b100 == 0:
        problems.append("COM_RCL_EXCEPT bit 2 unset with RC required (COM_RC_IN_MODE ≠ 4): an RC loss would "
                        "take the vehicle out of offboard; set COM_RCL_EXCEPT = 4 or COM_RC_IN_MODE = 4")
    if int(params["SYS_FAILURE_EN"]) != 0:
        problems.append("SYS_FAILURE_EN = 1: failure injection is enabled; set 0 for flight")
    return problems


def link_age_s(tel: VehicleTelemetry, now_s: float) -> float:
    """How long ago the older of the newest attitude sample and the newest HEARTBEAT arrived."""
    oldest_s = tel.t_s if math.isnan(tel.heartbeat_t_s) else min(tel.t_s, tel.heartbeat_t_s)
    return now_s - oldest_s


def link_problems(tel: VehicleTelemetry | None, now_s: float, cfg: VehicleConfig) -> list[str]:
    """The link itself: telemetry received, and none of it older than ``safety.link_lost_s``."""
    limit_s = cfg.safety.link_lost_s
    if tel is None:
        return ["autopilot link: no telemetry received; check the cable or port and that PX4 runs MAVLink on it"]
    age_s = link_age_s(tel, now_s)
    if not age_s <= limit_s:
        return [f"autopilot link: stale, nothing from the autopilot for {age_s:.1f} s (limit safety.link_lost_s = "
                f"{limit_s:g} s); check the cable or port and that PX4 runs"]
    return []
