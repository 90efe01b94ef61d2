"""The hardware probe: USB ids from a faked sysfs tree, the site and its overrides, and the auto choice.

Network probes here only reach 127.0.0.1: a UDP socket that never answers stands in for the
autopilot and for Motive.
"""

from __future__ import annotations

import contextlib
import socket
from pathlib import Path

import pytest

from companion.config import SITE_ENV, SiteConfig, load_site, load_vehicle
from companion.errors import ConfigError, HardwareMixError
from drivers import probe
from drivers.probe import DeviceReport, choose_backend, find_jrk, find_u2d2, probe_all, usb_devices

pytestmark = pytest.mark.timeout(20)

CFG = load_vehicle()


def fake_usb_device(root: Path, name: str, vendor: str, product: str, *, tty: str | None = None, acm: bool = False,
                    product_name: str = "", bcd: str = "0100") -> None:
    """One USB device as the kernel lays it out under /sys/bus/usb/devices."""
    dev = root / "bus" / "usb" / "devices" / name
    dev.mkdir(parents=True)
    for field, value in (("idVendor", vendor), ("idProduct", product), ("product", product_name),
                         ("serial", "SN" + name), ("bcdDevice", bcd)):
        (dev / field).write_text(value + "\n")
    interface = dev.parent / f"{name}:1.0"  # the interface entry sysfs lists beside the device
    interface.mkdir()
    (dev / f"{name}:1.0").mkdir()
    if tty:
        (dev / f"{name}:1.0" / ("tty" if acm else tty)).mkdir()
        if acm:
            (dev / f"{name}:1.0" / "tty" / tty).mkdir()


@pytest.fixture
def sysfs(tmp_path) -> Path:
    fake_usb_device(tmp_path, "usb1", "1d6b", "0002", product_name="xHCI Host Controller")  # a root hub
    fake_usb_device(tmp_path, "1-1.4", "046d", "c52b", product_name="Unifying Receiver")  # unrelated
    return tmp_path


@contextlib.contextmanager
def silent_udp_port():
    """A bound UDP port on 127.0.0.1 that reads nothing and answers nothing."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        sock.bind(("127.0.0.1", 0))
        yield sock.getsockname()[1]


def nothing_attached(port: int, tmp_path: Path) -> SiteConfig:
    return SiteConfig(**{
        "mavlink": f"udpout://127.0.0.1:{port}", "natnet": f"127.0.0.1:{port}",
        "dynamixel": str(tmp_path / "no-u2d2"), "jrk": str(tmp_path / "no-jrk")})


def test_usb_ids_identify_the_u2d2_and_the_jrk_model_and_firmware(sysfs):
    fake_usb_device(sysfs, "1-1.2", "0403", "6014", tty="ttyUSB0", product_name="USB <-> Serial Converter")
    fake_usb_device(sysfs, "1-1.3", "1ffb", "00c5", tty="ttyACM0", acm=True, product_name="Jrk G2 21v3", bcd="0105")
    devices = usb_devices(sysfs)
    assert {d.sysfs_name for d in devices} == {"usb1", "1-1.4", "1-1.2", "1-1.3"}  # interfaces are not devices
    u2d2, jrk = find_u2d2(devices), find_jrk(devices)
    assert (u2d2.sysfs_name, u2d2.ttys) == ("1-1.2", ("ttyUSB0",))
    assert (jrk.sysfs_name, jrk.ttys) == ("1-1.3", ("ttyACM0",))

    report = probe.probe_jrk(CFG.hardware, SiteConfig().jrk, jrk, detailed=False)
    assert report.found  # plugged in, even though /dev/aerograsp-jrk is missing here
    assert report.details["model"] == "21v3" and report.details["firmware"] == "1.05"
    assert report.details["usb"] == "1ffb:00c5"
    assert any("/dev/aerograsp-jrk" in p.what and "99-aerograsp.rules" in p.fix for p in report.problems)


@pytest.mark.parametrize("vendor, product, is_jrk", [
    ("1ffb", "00b7", True), ("1ffb", "00b9", True), ("1ffb", "00bf", True), ("1ffb", "00c1", True),
    ("1ffb", "00c5", True),
    ("1ffb", "00c4", False),  # the 21v3's bootloader: not a running Jrk
    ("1ffb", "0089", False),  # another Pololu product
])
def test_only_running_jrk_g2_product_ids_count(tmp_path, vendor, product, is_jrk):
    fake_usb_device(tmp_path, "1-1", vendor, product)
    assert (find_jrk(usb_devices(tmp_path)) is not None) is is_jrk


def test_a_ft232_of_another_product_is_not_a_u2d2(tmp_path):
    fake_usb_device(tmp_path, "1-1", "0403", "6001")  # FT232R
    assert find_u2d2(usb_devices(tmp_path)) is None
    assert usb_devices(tmp_path / "absent") == []  # no sysfs at all (not Linux, a container)


@pytest.fixture
def no_site_file(monkeypatch, tmp_path):
    """No site file in force, whatever the test host has in /etc."""
    monkeypatch.setattr("companion.config.DEFAULT_SITE_PATH", tmp_path / "absent-site.toml")
    monkeypatch.delenv(SITE_ENV, raising=False)


def test_the_shipped_defaults_name_no_network_host(no_site_file):
    site = load_site()
    assert not site.natnet_configured and site.natnet == ""
    assert site.mavlink.startswith("serial://")  # the local UART
    assert site.dynamixel.startswith("/dev/") and site.jrk.startswith("/dev/")


def test_the_site_file_comes_from_the_environment_and_the_flags_override_it(no_site_file, tmp_path, monkeypatch):
    site_file = tmp_path / "site.toml"
    site_file.write_text('natnet = "motive.lab:1600"\njrk = "/dev/ttyACM7"\n', encoding="utf-8")
    monkeypatch.setenv(SITE_ENV, str(site_file))
    site = load_site()
    assert site.natnet_server() == ("motive.lab", 1600, None) and site.jrk == "/dev/ttyACM7"
    site = load_site(None, {"natnet": "motive.lab:1600:1601", "jrk": "/dev/ttyACM3", "mavlink": None})
    assert site.natnet_server() == ("motive.lab", 1600, 1601)
    assert site.jrk == "/dev/ttyACM3" and site.dynamixel == SiteConfig().dynamixel


def test_bad_endpoints_are_refused_naming_the_flag_or_the_site_field(no_site_file, tmp_path):
    for bad in ("motive.lab:port", "motive.lab:0", ":1510", "a:1:2:3"):
        with pytest.raises(ConfigError, match="--natnet"):
            load_site(None, {"natnet": bad})
    with pytest.raises(ConfigError, match="--mavlink"):
        load_site(None, {"mavlink": "udp://127.0.0.1:14540"})
    with pytest.raises(ConfigError, match="unknown"):
        load_site(None, {"encoder": "/dev/input/event0"})
    site_file = tmp_path / "site.toml"
    site_file.write_text('natnet = "motive.lab:99999"\n', encoding="utf-8")
    with pytest.raises(ConfigError, match=r"site file .*site.toml: natnet = 'motive.lab:99999'"):
        load_site(site_file)
    site_file.write_text('natnet_host = "motive.lab"\n', encoding="utf-8")
    with pytest.raises(ConfigError, match="natnet_host: unknown key"):
        load_site(site_file)


def test_a_vehicle_file_naming_an_endpoint_is_sent_to_the_site_file(tmp_path):
    vehicle = tmp_path / "vehicle.toml"
    vehicle.write_text('[hardware]\nnatnet_host = "motive.lab"\n', encoding="utf-8")
    with pytest.raises(ConfigError, match=r"hardware.natnet_host: .*site file.*natnet = "):
        load_vehicle(vehicle)


def test_an_unconfigured_natnet_is_reported_with_its_fix_and_never_contacted(sysfs, tmp_path, no_site_file, monkeypatch):
    def no_client(*args, **kwargs):
        raise AssertionError("the NatNet client was built although no server is configured")

    monkeypatch.setattr("drivers.natnet.NatNetClient.__init__", no_client)
    reports = probe_all(CFG, load_site(None, {"dynamixel": str(tmp_path / "x"), "jrk": str(tmp_path / "y")}),
                        sysfs_root=sysfs, timeout_s=0.3)
    natnet = reports["natnet"]
    assert not natnet.found and natnet.where == "not configured"
    assert any("site file" in p.fix and "--natnet" in p.fix for p in natnet.problems)
    assert choose_backend(reports) == "sim"


def test_nothing_attached_chooses_the_simulator(sysfs, tmp_path):
    with silent_udp_port() as port:
        reports = probe_all(CFG, nothing_attached(port, tmp_path), sysfs_root=sysfs, timeout_s=0.3)
    assert [r.found for r in reports.values()] == [False] * 4
    assert choose_backend(reports) == "sim"
    assert any("HEARTBEAT" in p.what for p in reports["autopilot"].problems)
    assert any("NAT_CONNECT" in p.what and "Motive" in p.fix for p in reports["natnet"].problems)
    for name in ("dynamixel", "jrk"):
        assert any("does not exist" in p.what for p in reports[name].problems)
        assert all(p.fix for p in reports[name].problems)  # every problem comes with its fix


def test_mixed_hardware_names_what_was_and_was_not_found(sysfs, tmp_path):
    fake_usb_device(sysfs, "1-1.2", "0403", "6014", tty="ttyUSB0")
    fake_usb_device(sysfs, "1-1.3", "1ffb", "00c5", tty="ttyACM0", acm=True)
    with silent_udp_port() as port:
        endpoints = nothing_attached(port, tmp_path)
        reports = probe_all(CFG, endpoints, sysfs_root=sysfs, timeout_s=0.3)
    assert [name for name, r in reports.items() if r.found] == ["dynamixel", "jrk"]
    with pytest.raises(HardwareMixError) as err:
        choose_backend(reports)
    message = str(err.value)
    found, _, missing = message.partition("not found")
    assert "dynamixel" in found and "jrk" in found and "autopilot" not in found and "natnet" not in found
    assert "autopilot" in missing and "natnet" in missing and endpoints.mavlink in missing
    assert "doctor" in message
    assert err.value.exit_code == 5


def test_all_four_found_chooses_the_hardware():
    reports = {name: DeviceReport(name, "x", found=True) for name in probe.DEVICES}
    assert choose_backend(reports) == "hardware"
    reports["natnet"].found = False
    with pytest.raises(HardwareMixError, match=r"not found natnet"):
        choose_backend(reports)


def test_integer_parameters_are_decoded_as_the_autopilot_declares():
    import struct
    from types import SimpleNamespace

    bytewise_value = struct.unpack("<f", struct.pack("<i", 3))[0]  # PX4: the int's bytes in the float
    as_sent = SimpleNamespace(param_type=6, param_value=bytewise_value)  # MAV_PARAM_TYPE_INT32
    cast = SimpleNamespace(param_type=6, param_value=3.0)  # an autopilot that casts
    bytewise, problem = probe.param_encoding(probe.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE)
    assert bytewise and problem is None and probe._param_value(as_sent, bytewise) == 3.0
    bytewise, problem = probe.param_encoding(probe.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST)
    assert not bytewise and problem is None and probe._param_value(cast, bytewise) == 3.0
    assert probe.param_encoding(0)[1] is not None  # neither declared: said, not guessed silently
