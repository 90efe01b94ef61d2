"""Nothing leaves the machine unasked: the README's first command and ``doctor`` run inside a
network namespace that has only loopback, under strace, and every socket destination any
thread of any process asks for (Python's or MAVSDK's C++ alike: strace sees the system calls)
must be on loopback.

A positive control proves the tracer sees destinations: ``doctor`` pointed at two loopback
endpoints must show both in the trace.
"""

from __future__ import annotations

import ipaddress
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = [pytest.mark.slow, pytest.mark.timeout(600)]

TRACED_CALLS = "connect,sendto,sendmsg,sendmmsg"
_CALL = re.compile(r"^(?:\[pid\s+\d+\]\s+|\d+\s+)?(connect|sendto|sendmsg|sendmmsg)\(")
_IPV4 = re.compile(r'inet_addr\("([^"]+)"\)')
_IPV6 = re.compile(r'inet_pton\(AF_INET6,\s*"([^"]+)"')


def socket_destinations(trace: str) -> list[tuple[str, str]]:
    """(call, address) of every IPv4/IPv6 destination in an strace log."""
    found = []
    for line in trace.splitlines():
        call = _CALL.match(line)
        if call is None:
            continue
        for address in _IPV4.findall(line) + _IPV6.findall(line):
            found.append((call.group(1), address))
    return found


def off_loopback(destinations: list[tuple[str, str]]) -> list[tuple[str, str]]:
    bad = []
    for call, text in destinations:
        address = ipaddress.ip_address(text)
        if isinstance(address, ipaddress.IPv6Address) and address.ipv4_mapped is not None:
            address = address.ipv4_mapped
        if not address.is_loopback:
            bad.append((call, text))
    return bad


def run_isolated(args: list[str], cwd: Path, trace_file: Path, env: dict[str, str]) -> subprocess.CompletedProcess:
    """``aerograsp ARGS`` in a fresh network namespace (loopback up, nothing else), traced."""
    unshare = ["unshare", "--net"] if os.geteuid() == 0 else ["unshare", "--map-root-user", "--net"]
    command = " ".join([
        "ip link set lo up &&", "exec", shutil.which("strace") or "strace", "-f", "-qq", "--seccomp-bpf",
        "-e", f"trace={TRACED_CALLS}", "-o", str(trace_file), sys.executable, "-m", "companion.app.cli", *args])
    return subprocess.run([*unshare, "sh", "-c", command], cwd=cwd, env=env, capture_output=True, text=True,
                          timeout=540, stdin=subprocess.DEVNULL)


@pytest.fixture
def clean_env(tmp_path) -> dict[str, str]:
    """An empty site file: a fresh machine's defaults (the test host's /etc is not consulted)."""
    site = tmp_path / "site.toml"
    site.write_text("", encoding="utf-8")
    env = dict(os.environ, AEROGRASP_SITE=str(site))
    env["PYTHONPATH"] = str(Path(__file__).resolve().parents[2])
    return env


def test_the_parser_reads_every_destination_form():
    trace = "\n".join([
        '123 connect(5, {sa_family=AF_INET, sin_port=htons(1510), sin_addr=inet_addr("203.0.113.7")}, 16) = -1',
        '[pid 9] sendto(6, "x", 1, 0, {sa_family=AF_INET6, sin6_port=htons(1), sin6_flowinfo=htonl(0), '
        'inet_pton(AF_INET6, "::1", &sin6_addr), sin6_scope_id=0}, 28) = 1',
        'sendmsg(7, {msg_name={sa_family=AF_INET, sin_port=htons(14540), sin_addr=inet_addr("127.0.0.1")}, '
        'msg_namelen=16}, 0) = 10',
        'connect(8, {sa_family=AF_UNIX, sun_path="/run/aerograsp/control.sock"}, 110) = 0',
        'sendto(9, "y", 1, 0, {sa_family=AF_INET6, inet_pton(AF_INET6, "::ffff:198.51.100.3", &sin6_addr)}, 28) = 1',
    ])
    destinations = socket_destinations(trace)
    assert destinations == [("connect", "203.0.113.7"), ("sendto", "::1"), ("sendmsg", "127.0.0.1"),
                            ("sendto", "::ffff:198.51.100.3")]
    assert off_loopback(destinations) == [("connect", "203.0.113.7"), ("sendto", "::ffff:198.51.100.3")]


def test_the_readme_command_and_doctor_contact_nothing_off_loopback(tmp_path, clean_env):
    run_trace = tmp_path / "run.trace"
    run = run_isolated(["run", "pick-and-place", "--out", str(tmp_path / "run")], tmp_path, run_trace, clean_env)
    assert run.returncode == 0, run.stderr[-2000:]
    assert "running the simulator" in run.stdout.splitlines()[0]
    assert off_loopback(socket_destinations(run_trace.read_text())) == []

    doctor_trace = tmp_path / "doctor.trace"
    doctor = run_isolated(["doctor"], tmp_path, doctor_trace, clean_env)
    assert doctor.returncode == 3, doctor.stderr[-2000:]  # nothing attached: problems found
    assert "not configured" in doctor.stdout and "--natnet" in doctor.stdout
    assert "Traceback" not in doctor.stderr
    assert off_loopback(socket_destinations(doctor_trace.read_text())) == []


def test_the_tracer_sees_what_doctor_is_pointed_at(tmp_path, clean_env):
    """The positive control: explicit loopback endpoints appear in the trace, so an empty trace
    above means nothing was contacted, not that nothing was seen."""
    trace = tmp_path / "doctor.trace"
    doctor = run_isolated(["doctor", "--mavlink", "udpout://127.0.0.3:14550", "--natnet", "127.0.0.4"],
                          tmp_path, trace, clean_env)
    assert doctor.returncode == 3, doctor.stderr[-2000:]
    addresses = {address for _, address in socket_destinations(trace.read_text())}
    assert {"127.0.0.3", "127.0.0.4"} <= addresses
