"""What is attached: the U2D2 and the Jrk by USB id, the autopilot by its heartbeat, Motive by a connect.

Four probes run in parallel, each with a short timeout, and only against the endpoints of the
site (:class:`~companion.config.SiteConfig`: the site file, then the command line's flags); an
endpoint the site leaves empty is reported as not configured and never contacted:

* ``dynamixel``: the U2D2 (FTDI FT232H, 0403:6014 [SRC]) in sysfs, then a ping of each servo
  on the configured port, which gives model number and firmware;
* ``jrk``: a Pololu Jrk G2 (vendor 1ffb, product by model [SRC: Pololu's USB ids, the +1 of
  each bootloader id]) in sysfs, then a read of its settings and variables on the configured port;
* ``autopilot``: a MAVLink HEARTBEAT on the site's ``mavlink`` (for ``udpout://`` the probe
  speaks first, as MAVSDK does, so that the vehicle learns where to answer);
* ``natnet``: NAT_CONNECT answered by NAT_SERVERINFO on the configured host and command port.

A device is *found* when it answers (a serial device also when its USB id is present: it is
plugged in even if the configured port is wrong). The detailed probe (``aerograsp doctor``) also
reads what each device reports — model, firmware, rates, parameters — and lists every problem
with its fix. :func:`choose_backend` turns the four results into ``"hardware"``, ``"sim"`` or a
:class:`HardwareMixError`.
"""

from __future__ import annotations

import asyncio
import os
import struct
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping

from companion.config import DEFAULT_SITE_PATH, SITE_ENV, HardwareConfig, SiteConfig, VehicleConfig
from companion.errors import AerograspError, ConfigError, HardwareMixError

DEVICES = ("dynamixel", "jrk", "autopilot", "natnet")
SYSFS_ROOT = Path("/sys")

U2D2_USB_ID = ("0403", "6014")  # SRC: FTDI FT232H, the U2D2's USB-serial chip
POLOLU_VENDOR_ID = "1ffb"  # SRC
JRK_G2_PRODUCTS = {"00b7": "18v27", "00b9": "24v21", "00bf": "18v19", "00c1": "24v13", "00c5": "21v3"}  # SRC

QUICK_TIMEOUT_S = 1.2  # ASM: PX4 heartbeats at 1 Hz [SRC] and answers a first contact at once
DETAILED_WINDOW_S = 2.0  # ASM: how long the doctor counts messages and frames for the rates
MIN_WATCHDOG_FIRMWARE = 38  # SRC: the XM430's Bus Watchdog needs firmware 38 or later
XM430_W210_MODEL = 1030  # SRC
MAV_AUTOPILOT_PX4 = 12  # SRC: MAVLink MAV_AUTOPILOT
MAV_PARAM_TYPE_REAL32 = 9  # SRC: MAVLink MAV_PARAM_TYPE
COMPANION_SYSID, COMPANION_COMPID = 1, 191  # SRC: MAV_COMP_ID_ONBOARD_COMPUTER


@dataclass(frozen=True)
class Problem:
    what: str
    fix: str


@dataclass
class DeviceReport:
    device: str  # one of DEVICES
    where: str  # the endpoint probed
    found: bool = False
    details: dict[str, Any] = field(default_factory=dict)
    problems: list[Problem] = field(default_factory=list)

    def problem(self, what: str, fix: str) -> None:
        self.problems.append(Problem(what, fix))

    def as_dict(self) -> dict[str, Any]:
        return {"device": self.device, "where": self.where, "found": self.found, "details": self.details,
                "problems": [{"problem": p.what, "fix": p.fix} for p in self.problems]}


# --- USB, from sysfs ----------------------------------------------------------------------------

@dataclass(frozen=True)
class UsbDevice:
    sysfs_name: str  # e.g. "1-1.3"
    vendor_id: str
    product_id: str
    product: str
    serial: str
    bcd_device: str
    ttys: tuple[str, ...]  # tty names of its interfaces, e.g. ("ttyUSB0",)


def _read_text(path: Path) -> str:
    try:
        return path.read_text(encoding="utf-8", errors="replace").strip()
    except OSError:
        return ""


def usb_devices(sysfs_root: Path = SYSFS_ROOT) -> list[UsbDevice]:
    """Every USB device sysfs lists, with the ttys its interfaces created."""
    found = []
    for dev in sorted(Path(sysfs_root, "bus", "usb", "devices").glob("*")):
        vendor = _read_text(dev / "idVendor").lower()
        if not vendor:
            continue  # an interface, not a device
        ttys = sorted({p.name for p in dev.glob("*:*/tty*") if p.name != "tty"}
                      | {p.name for p in dev.glob("*:*/tty/tty*")})
        found.append(UsbDevice(dev.name, vendor, _read_text(dev / "idProduct").lower(), _read_text(dev / "product"),
                               _read_text(dev / "serial"), _read_text(dev / "bcdDevice"), tuple(ttys)))
    return found


def find_u2d2(devices: list[UsbDevice]) -> UsbDevice | None:
    return next((d for d in devices if (d.vendor_id, d.product_id) == U2D2_USB_ID), None)


def find_jrk(devices: list[UsbDevice]) -> UsbDevice | None:
    return next((d for d in devices if d.vendor_id == POLOLU_VENDOR_ID and d.product_id in JRK_G2_PRODUCTS), None)


def _usb_details(dev: UsbDevice) -> dict[str, Any]:
    return {"usb": f"{dev.vendor_id}:{dev.product_id}", "usb_port": dev.sysfs_name, "product": dev.product,
            "serial_number": dev.serial, "ttys": list(dev.ttys)}


def _firmware_from_bcd(bcd: str) -> str:
    """USB bcdDevice "0105" → "1.05" (Pololu reports its firmware version there)."""
    return f"{int(bcd[:2], 16)}.{bcd[2:]}" if len(bcd) == 4 else bcd


READ_ATTEMPTS = 3  # ASM: a reply missed on a busy host is asked again before it counts as silence


def _retried(read: Callable[[], Any]) -> Any:
    for attempt in range(1, READ_ATTEMPTS + 1):
        try:
            return read()
        except AerograspError:
            if attempt == READ_ATTEMPTS:
                raise


# --- the Dynamixel bus ---------------------------------------------------------------------------

def probe_dynamixel(hw: HardwareConfig, port: str, usb: UsbDevice | None, detailed: bool) -> DeviceReport:
    from .dynamixel_arm import (ADDR_BUS_WATCHDOG, ADDR_CURRENT_LIMIT, ADDR_FIRMWARE, ADDR_INPUT_VOLTAGE, ADDR_OPERATING_MODE,
                                ADDR_RETURN_DELAY, ADDR_TEMPERATURE, Xm430Bus, parse_ids, usb_latency_timer_ms)

    report = DeviceReport("dynamixel", port, found=usb is not None)
    if usb is not None:
        report.details.update(_usb_details(usb))
    else:
        report.problem(f"no U2D2 (USB {':'.join(U2D2_USB_ID)}) in sysfs",
                       "plug the U2D2 in; `lsusb` must list 0403:6014")
    if not os.path.exists(port):
        report.problem(f"dynamixel = {port!r} does not exist",
                       "install systemd/99-aerograsp.rules (the /dev/aerograsp-u2d2 link), or set dynamixel in the "
                       "site file or pass --dynamixel")
        return report
    ids = parse_ids(hw)
    bus = Xm430Bus(port, hw.dynamixel_baud, ids)
    try:
        bus.open()
    except AerograspError as exc:
        report.problem(f"cannot open {port}: {exc}", "add the user to the dialout group; close other programs on the port")
        return report
    try:
        for dxl_id in ids:
            servo: dict[str, Any] = {}
            report.details[f"servo_{dxl_id}"] = servo
            t0 = time.monotonic()
            try:
                model = _retried(lambda: bus.ping(dxl_id))
            except AerograspError as exc:
                report.problem(f"servo {dxl_id} does not answer a ping at {hw.dynamixel_baud} baud ({exc})",
                               "check its power (12 V) and cable, its ID and baud rate in Dynamixel Wizard "
                               "(hardware.dynamixel_ids, hardware.dynamixel_baud)")
                continue
            report.found = True
            servo.update(model_number=model, ping_round_trip_ms=round(1000.0 * (time.monotonic() - t0), 2))
            if model != XM430_W210_MODEL:
                report.problem(f"servo {dxl_id} is model {model}, not an XM430-W210 ({XM430_W210_MODEL})",
                               "fit XM430-W210-T servos, or calibrate and configure for this model")
            if not detailed:
                continue
            try:
                def read(addr: int, size: int) -> int:
                    return _retried(lambda: bus.read(dxl_id, addr, size))

                servo.update(firmware=read(ADDR_FIRMWARE, 1), operating_mode=read(ADDR_OPERATING_MODE, 1),
                             return_delay_units=read(ADDR_RETURN_DELAY, 1), bus_watchdog_units=read(ADDR_BUS_WATCHDOG, 1),
                             current_limit_units=read(ADDR_CURRENT_LIMIT, 2),
                             input_voltage_v=read(ADDR_INPUT_VOLTAGE, 2) / 10.0, temperature_c=read(ADDR_TEMPERATURE, 1))
            except AerograspError as exc:
                report.problem(f"servo {dxl_id}: reading its control table failed ({exc})", "check the cable and retry")
                continue
            if servo["firmware"] < MIN_WATCHDOG_FIRMWARE:
                report.problem(f"servo {dxl_id} firmware {servo['firmware']} has no Bus Watchdog "
                               f"(needs ≥ {MIN_WATCHDOG_FIRMWARE})", "update the firmware with Dynamixel Wizard 2.0")
        latency_ms = usb_latency_timer_ms(port)
        report.details["usb_latency_timer_ms"] = latency_ms
        if latency_ms is not None and latency_ms > 1:
            report.problem(f"FTDI latency timer = {latency_ms} ms (each bus cycle waits that long)",
                           "install systemd/99-aerograsp.rules (sets it to 1 ms) and re-plug the U2D2")
    finally:
        bus.close()
    return report


# --- the Jrk G2 ---------------------------------------------------------------------------------

def probe_jrk(hw: HardwareConfig, port: str, usb: UsbDevice | None, detailed: bool) -> DeviceReport:
    from . import jrk_spool as jrk

    report = DeviceReport("jrk", port, found=usb is not None)
    if usb is not None:
        report.details.update(_usb_details(usb), model=JRK_G2_PRODUCTS[usb.product_id],
                              firmware=_firmware_from_bcd(usb.bcd_device))
        if JRK_G2_PRODUCTS[usb.product_id] != "21v3":
            report.problem(f"a Jrk G2 {JRK_G2_PRODUCTS[usb.product_id]}, not the 21v3 the gripper was sized for",
                           "check hardware.jrk_soft_current_limit_a and the motor's voltage against this model")
    else:
        report.problem(f"no Pololu Jrk G2 (USB {POLOLU_VENDOR_ID}:{'/'.join(JRK_G2_PRODUCTS)}) in sysfs",
                       "plug the Jrk in; `lsusb` must list a 1ffb device")
    if not os.path.exists(port):
        report.problem(f"jrk = {port!r} does not exist",
                       "install systemd/99-aerograsp.rules (the /dev/aerograsp-jrk link), or set jrk in the site file "
                       "or pass --jrk")
        return report
    link = jrk.JrkLink(port, hw.jrk_baud, hw.jrk_crc)
    try:
        link.open()
    except AerograspError as exc:
        report.problem(f"cannot open {port}: {exc}", "add the user to the dialout group; close the Jrk utility")
        return report
    try:
        t0 = time.monotonic()
        def segment(command: int, offset: int, length: int) -> bytes:
            return _retried(lambda: link.read_segment(command, offset, length))

        status = jrk.decode_status_block(segment(jrk.CMD_GET_VARIABLES, jrk.STATUS_BLOCK_OFFSET, jrk.STATUS_BLOCK_LENGTH))
        report.found = True
        report.details.update(query_round_trip_ms=round(1000.0 * (time.monotonic() - t0), 2),
                              vin_v=status.vin_mv / 1000.0,
                              error_flags_halting=jrk.error_text(status.error_flags_halting))
        if not detailed:
            return report
        options, _, input_mode = segment(jrk.CMD_GET_EEPROM_SETTINGS, jrk.SETTING_OPTIONS_BYTE1, 3)
        feedback = segment(jrk.CMD_GET_EEPROM_SETTINGS, jrk.SETTING_FEEDBACK_MODE, 1)[0]
        raw = segment(jrk.CMD_GET_EEPROM_SETTINGS, jrk.SETTING_SERIAL_TIMEOUT, 2)
        timeout_s = (raw[0] | raw[1] << 8) * jrk.SERIAL_TIMEOUT_UNIT_S
        crc = bool(options & jrk.OPTIONS_BYTE1_CRC)
        report.details.update(crc=crc, input_mode=input_mode, feedback_mode=feedback, serial_timeout_s=timeout_s)
    except AerograspError as exc:
        report.problem(f"the Jrk on {port} did not answer ({exc})",
                       f"set its serial mode to UART at {hw.jrk_baud} baud (hardware.jrk_baud) in the Jrk G2 "
                       "Configuration Utility, and check hardware.jrk_crc")
        return report
    finally:
        link.close()
    if crc != hw.jrk_crc:
        report.problem(f"the Jrk's 'Enable CRC' is {crc}, hardware.jrk_crc is {hw.jrk_crc}", "make them agree")
    if input_mode != jrk.INPUT_MODE_SERIAL:
        report.problem(f"input mode = {input_mode}, not serial", "set Input mode: Serial in the Jrk G2 Configuration Utility")
    if feedback != jrk.FEEDBACK_MODE_NONE:
        report.problem(f"feedback mode = {feedback}, not none", "set Feedback mode: None (open-loop duty)")
    if not 0.0 < timeout_s <= hw.jrk_serial_timeout_max_s + 1e-9:
        report.problem(f"serial timeout = {timeout_s * 1000:.0f} ms",
                       f"set it within (0, {hw.jrk_serial_timeout_max_s * 1000:.0f}] ms so the motor stops when "
                       "the companion falls silent")
    return report


# --- the autopilot ------------------------------------------------------------------------------

def _mavutil_device(url: str) -> tuple[str, int]:
    from .mavsdk_link import check_url

    check_url(url)
    scheme, _, rest = url.partition("://")
    if scheme == "serial":
        device, _, baud = rest.rpartition(":")
        return device, int(baud)
    return f"{scheme}:{rest}", 0


MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE = 16  # SRC: MAVLink MAV_PROTOCOL_CAPABILITY
MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST = 131072  # SRC


def _param_value(msg, bytewise: bool) -> float:
    """A PARAM_VALUE's value: an integer parameter's bytes sit in the float field when the
    autopilot declares PARAM_ENCODE_BYTEWISE (PX4 does), else the float is the value cast."""
    if msg.param_type == MAV_PARAM_TYPE_REAL32 or not bytewise:
        return float(msg.param_value)
    return float(struct.unpack("<i", struct.pack("<f", msg.param_value))[0])


def param_encoding(capabilities: int | None) -> tuple[bool, str | None]:
    """(bytewise?, a problem text or None) from AUTOPILOT_VERSION's capabilities."""
    if capabilities is None:
        return True, "no AUTOPILOT_VERSION: integer parameters decoded bytewise, as PX4 sends them"
    if capabilities & MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE:
        return True, None
    if capabilities & MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST:
        return False, None
    return True, "the autopilot declares neither PARAM_ENCODE_BYTEWISE nor PARAM_ENCODE_C_CAST: integer parameters decoded bytewise"


def probe_autopilot(cfg: VehicleConfig, url: str, detailed: bool, timeout_s: float) -> DeviceReport:
    from pymavlink import mavutil
    from pymavlink.dialects.v20 import common as mavlink

    from companion.preflight import REQUIRED_PARAMS, parameter_problems

    report = DeviceReport("autopilot", url)
    try:
        device, baud = _mavutil_device(url)
    except ConfigError as exc:
        report.problem(str(exc), "fix mavlink in the site file or --mavlink")
        return report
    if baud and not os.path.exists(device):
        report.problem(f"serial port {device} does not exist",
                       "enable the UART (README: Raspberry Pi) and wire TELEM2, or set mavlink in the site file / --mavlink")
        return report
    try:
        conn = mavutil.mavlink_connection(device, baud=baud or 115200, source_system=COMPANION_SYSID,
                                          source_component=COMPANION_COMPID, dialect="common", autoreconnect=False)
    except (OSError, ValueError) as exc:
        report.problem(f"cannot open {url}: {exc}", "check the URL and that no other program holds the port")
        return report
    try:
        def say_hello() -> None:
            conn.mav.heartbeat_send(mavlink.MAV_TYPE_ONBOARD_CONTROLLER, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)

        say_hello()
        deadline = time.monotonic() + timeout_s
        heartbeat = None
        while heartbeat is None and (remaining := deadline - time.monotonic()) > 0:
            msg = conn.recv_match(type="HEARTBEAT", blocking=True, timeout=min(0.25, remaining))
            if msg is not None and msg.get_srcComponent() == 1 and msg.type != mavlink.MAV_TYPE_GCS:
                heartbeat = msg
            elif msg is None:
                say_hello()
        if heartbeat is None:
            report.problem(f"no autopilot HEARTBEAT on {url} within {timeout_s:g} s",
                           "power the flight controller; check the wiring, baud rate and MAV_x_CONFIG of TELEM2")
            return report
        report.found = True
        report.details.update(sysid=heartbeat.get_srcSystem(), autopilot=heartbeat.autopilot,
                              mavlink_version=heartbeat.mavlink_version)
        if heartbeat.autopilot != MAV_AUTOPILOT_PX4:
            report.problem(f"the autopilot is type {heartbeat.autopilot}, not PX4 ({MAV_AUTOPILOT_PX4})",
                           "flash PX4 (1.13 or later) on the flight controller")
        if not detailed:
            return report
        _autopilot_details(conn, mavlink, report, cfg, REQUIRED_PARAMS + ("COM_RCL_EXCEPT",), parameter_problems)
    finally:
        conn.close()
    return report


def _autopilot_details(conn, mavlink, report: DeviceReport, cfg: VehicleConfig, names: tuple[str, ...],
                       parameter_problems: Callable) -> None:
    target = report.details["sysid"]
    conn.mav.command_long_send(target, 1, mavlink.MAV_CMD_REQUEST_MESSAGE, 0,
                               mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION, 0, 0, 0, 0, 0, 0)
    for name in names:
        conn.mav.param_request_read_send(target, 1, name.encode("ascii"), -1)
    param_messages = {}
    capabilities = None
    counts: dict[str, int] = {}
    t0 = time.monotonic()
    while (remaining := t0 + DETAILED_WINDOW_S - time.monotonic()) > 0:
        msg = conn.recv_match(blocking=True, timeout=min(0.25, remaining))
        if msg is None or msg.get_srcSystem() != target:
            continue
        kind = msg.get_type()
        counts[kind] = counts.get(kind, 0) + 1
        if kind == "AUTOPILOT_VERSION":
            v = msg.flight_sw_version
            report.details["firmware"] = f"{v >> 24 & 0xFF}.{v >> 16 & 0xFF}.{v >> 8 & 0xFF}"
            capabilities = int(msg.capabilities)
        elif kind == "PARAM_VALUE":
            param_messages[msg.param_id.rstrip("\0") if isinstance(msg.param_id, str) else msg.param_id] = msg
    # decoded once the window is over: AUTOPILOT_VERSION may arrive after the parameters
    bytewise, encoding_problem = param_encoding(capabilities)
    params = {name: _param_value(msg, bytewise) for name, msg in param_messages.items()}
    report.details["param_encoding"] = "bytewise" if bytewise else "c_cast"
    if encoding_problem and capabilities is not None:
        report.problem(encoding_problem, "check the autopilot's firmware; PX4 declares PARAM_ENCODE_BYTEWISE")
    report.details["rates_hz"] = {k: round(n / DETAILED_WINDOW_S, 1) for k, n in sorted(counts.items())}
    report.details["parameters"] = params
    if "firmware" not in report.details:
        report.problem("no AUTOPILOT_VERSION in answer to MAV_CMD_REQUEST_MESSAGE", "update PX4 to 1.13 or later")
    for text in parameter_problems(params, cfg):
        what, _, fix = text.partition(": ")
        report.problem(what, fix or "set it in QGroundControl")


# --- Motive -------------------------------------------------------------------------------------

NOT_CONFIGURED = "not configured"


async def probe_natnet(hw: HardwareConfig, site: SiteConfig, detailed: bool, timeout_s: float) -> DeviceReport:
    from .natnet import NatNetClient

    if not site.natnet_configured:
        report = DeviceReport("natnet", NOT_CONFIGURED)
        report.problem("no NatNet server configured: the mocap is not contacted",
                       f"name the Motive PC as natnet = \"HOST\" in the site file ({DEFAULT_SITE_PATH}, or the file "
                       f"${SITE_ENV} names), or pass --natnet HOST[:COMMAND_PORT[:DATA_PORT]]")
        return report
    host, command_port, _ = site.natnet_server()
    report = DeviceReport("natnet", f"{host}:{command_port}")
    client = NatNetClient.from_site(site, hw, connect_timeout_s=timeout_s)
    try:
        await client.start()
    except (AerograspError, OSError) as exc:
        info = client.server_info
        if info is None:
            report.problem(str(exc), "start Motive with streaming on (Edit → Settings → Streaming), and check "
                                     "natnet in the site file / --natnet and the firewall (UDP 1510, 1511)")
            return report
        report.found = True
        _server_details(report, info)
        report.problem(str(exc), "name the vehicle's rigid body in Motive's Assets pane as hardware.natnet_rigid_body")
        return report
    try:
        report.found = True
        _server_details(report, client.server_info)
        report.details["natnet_version"] = client.natnet_version and ".".join(map(str, client.natnet_version))
        report.details["rigid_bodies"] = client.model_definitions.rigid_body_ids() if client.model_definitions else {}
        if detailed:
            received0 = client.stats.received
            await asyncio.sleep(DETAILED_WINDOW_S)
            rate_hz = (client.stats.received - received0) / DETAILED_WINDOW_S
            report.details["frame_rate_hz"] = round(rate_hz, 1)
            report.details["latency_s"] = client.stats.extra.get("last_latency_s")
            if client.latest() is None:
                report.problem(f"no tracked pose of rigid body {hw.natnet_rigid_body!r} in {DETAILED_WINDOW_S:g} s",
                               "make the markers visible to the cameras; check the rigid body is enabled in Motive")
            elif rate_hz < 100.0:
                report.problem(f"frame rate {rate_hz:.0f} Hz", "set the camera frame rate to 120 Hz (or more) in Motive")
    finally:
        await client.close()
    return report


def _server_details(report: DeviceReport, info) -> None:
    report.details.update(app=info.app_name, app_version=".".join(map(str, info.app_version)),
                          server_natnet_version=".".join(map(str, info.natnet_version)), multicast=info.is_multicast)


# --- all four ------------------------------------------------------------------------------------

def probe_all(cfg: VehicleConfig, site: SiteConfig, *, detailed: bool = False,
              sysfs_root: Path = SYSFS_ROOT, timeout_s: float = QUICK_TIMEOUT_S) -> dict[str, DeviceReport]:
    """Probe the four devices where ``site`` says they are, in parallel; keyed by :data:`DEVICES`."""
    hw = cfg.hardware
    usb = usb_devices(sysfs_root)

    async def everything() -> list[DeviceReport]:
        return await asyncio.gather(
            asyncio.to_thread(_guarded, "dynamixel", site.dynamixel, probe_dynamixel, hw, site.dynamixel, find_u2d2(usb), detailed),
            asyncio.to_thread(_guarded, "jrk", site.jrk, probe_jrk, hw, site.jrk, find_jrk(usb), detailed),
            asyncio.to_thread(_guarded, "autopilot", site.mavlink, probe_autopilot, cfg, site.mavlink, detailed, timeout_s),
            probe_natnet(hw, site, detailed, timeout_s))

    return {r.device: r for r in _run(everything())}


def _guarded(device: str, where: str, probe: Callable[..., DeviceReport], *args) -> DeviceReport:
    """A probe that fails unexpectedly reports that failure instead of hiding the other three."""
    try:
        return probe(*args)
    except (AerograspError, OSError) as exc:
        report = DeviceReport(device, where)
        report.problem(f"probe failed: {exc}", "check the device and its configured endpoint")
        return report


def _run(coro):
    """Run ``coro`` to completion, also when the caller is itself inside an event loop."""
    try:
        asyncio.get_running_loop()
    except RuntimeError:
        return asyncio.run(coro)
    result: list = []
    thread = threading.Thread(target=lambda: result.append(asyncio.run(coro)))
    thread.start()
    thread.join()
    return result[0]


def choose_backend(reports: Mapping[str, DeviceReport]) -> str:
    """All four found → "hardware"; none → "sim"; some → HardwareMixError naming both groups."""
    found = [name for name in DEVICES if reports[name].found]
    if len(found) == len(DEVICES):
        return "hardware"
    if not found:
        return "sim"
    missing = [name for name in DEVICES if not reports[name].found]
    raise HardwareMixError("hardware partly attached: found " + ", ".join(f"{n} ({reports[n].where})" for n in found)
                           + "; not found " + ", ".join(f"{n} ({reports[n].where})" for n in missing)
                           + ". Attach the rest (see `aerograsp doctor`), or run --backend sim")


def report_dict(reports: Mapping[str, DeviceReport]) -> dict[str, Any]:
    return {name: reports[name].as_dict() for name in DEVICES}
