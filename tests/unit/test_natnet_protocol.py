"""NatNet bytes: reference packets built here by struct.pack from the layout in
reference/natnet-optitrack.md, the emulator's encoder against them, the client's decoder and gates,
and fuzzing of the client's datagram handler."""

from __future__ import annotations

import importlib.util
import itertools
import math
import socket
import struct
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from companion import frames
from companion.errors import ConfigError
from companion.types import PoseSample
from drivers import natnet
from drivers.natnet import NatNetClient, PacketRejected, decode_frame, decode_header
from sim.emulators import natnet as emulator

VERSIONS = [(3, 0), (3, 1), (4, 0), (4, 1), (4, 2)]
SERVER = ("127.0.0.1", 1510)
FREQ_HZ = 10_000_000
BIG_TICKS = 2 ** 40 + 55_600  # above 2**32: a 4-byte read of the u64 would lose the top
LINK_RATES = Path(__file__).resolve().parents[2] / "benchmarks" / "link_rates.py"


# --- the reference layout, written out field by field ------------------------------------------

def cstr(text: str) -> bytes:
    return text.encode() + b"\0"


def message(message_id: int, payload: bytes) -> bytes:
    return struct.pack("<H", message_id) + struct.pack("<H", len(payload)) + payload


def section(version, count: int, body: bytes) -> bytes:
    """int32 count, then (4.1+) int32 byte size, then the items."""
    size = struct.pack("<i", len(body)) if version >= (4, 1) else b""
    return struct.pack("<i", count) + size + body


def ref_rigid_body(body_id, pos, q_xyzw, error, params) -> bytes:
    out = struct.pack("<i", body_id) + struct.pack("<fff", *pos) + struct.pack("<ffff", *q_xyzw)
    out += struct.pack("<f", error) + struct.pack("<h", params)
    assert len(out) == 38
    return out


def ref_labeled_marker(marker_id, pos, size, params, residual) -> bytes:
    out = struct.pack("<i", marker_id) + struct.pack("<fff", *pos) + struct.pack("<f", size)
    out += struct.pack("<h", params) + struct.pack("<f", residual)
    assert len(out) == 26
    return out


def ref_suffix(version, timecode, subframe, timestamp_s, mid, received, transmit, precision, params,
               end_tag=True) -> bytes:
    out = struct.pack("<I", timecode) + struct.pack("<I", subframe) + struct.pack("<d", timestamp_s)
    out += struct.pack("<Q", mid) + struct.pack("<Q", received) + struct.pack("<Q", transmit)
    if precision is not None:
        out += struct.pack("<I", precision[0]) + struct.pack("<I", precision[1])
    out += struct.pack("<h", params)
    if end_tag:
        out += struct.pack("<i", 0)
    return out


def ref_frame(version, *, frame_number, marker_sets=(), legacy=(), bodies=(), skeletons=(), assets=(),
              labeled=(), force_plates=(), devices=(), suffix: bytes) -> bytes:
    out = struct.pack("<i", frame_number)
    out += section(version, len(marker_sets), b"".join(
        cstr(name) + struct.pack("<i", len(pts)) + b"".join(struct.pack("<fff", *p) for p in pts)
        for name, pts in marker_sets))
    out += section(version, len(legacy), b"".join(struct.pack("<fff", *p) for p in legacy))
    out += section(version, len(bodies), b"".join(ref_rigid_body(*b) for b in bodies))
    out += section(version, len(skeletons), b"".join(
        struct.pack("<i", sk_id) + struct.pack("<i", len(bones)) + b"".join(ref_rigid_body(*b) for b in bones)
        for sk_id, bones in skeletons))
    if version >= (4, 1):
        out += section(version, len(assets), b"".join(
            struct.pack("<i", a_id) + struct.pack("<i", len(a_bodies)) + b"".join(ref_rigid_body(*b) for b in a_bodies)
            + struct.pack("<i", len(a_markers)) + b"".join(ref_labeled_marker(*m) for m in a_markers)
            for a_id, a_bodies, a_markers in assets))
    out += section(version, len(labeled), b"".join(ref_labeled_marker(*m) for m in labeled))
    for group in (force_plates, devices):
        out += section(version, len(group), b"".join(
            struct.pack("<i", dev_id) + struct.pack("<i", len(channels))
            + b"".join(struct.pack("<i", len(vals)) + struct.pack(f"<{len(vals)}f", *vals) for vals in channels)
            for dev_id, channels in group))
    return out + suffix


def ref_server_info(version, *, name="Motive", app=(3, 1, 2, 0), freq=FREQ_HZ, data_port=1511, multicast=False,
                    group="239.255.42.99") -> bytes:
    out = name.encode().ljust(256, b"\0") + bytes(app) + bytes((version[0], version[1], 0, 0))
    out += struct.pack("<Q", freq) + struct.pack("<H", data_port) + struct.pack("<B", int(multicast))
    out += socket.inet_aton(group)
    assert len(out) == 279
    return out


def ref_rigid_body_description(version, name, body_id, offset=(0.0, 0.0, 0.0), markers=(), q_xyzw=(0, 0, 0, 1)):
    out = cstr(name) + struct.pack("<i", body_id) + struct.pack("<i", -1) + struct.pack("<fff", *offset)
    if version >= (4, 2):
        out += struct.pack("<ffff", *q_xyzw)
    out += struct.pack("<i", len(markers)) + b"".join(struct.pack("<fff", *m) for m in markers)
    out += b"".join(struct.pack("<i", i + 1) for i in range(len(markers)))
    if version >= (4, 0):
        out += b"".join(cstr(f"M{i}") for i in range(len(markers)))
    return out


def ref_model_definitions(version, items) -> bytes:
    out = struct.pack("<i", len(items))
    for kind, blob in items:
        out += struct.pack("<i", kind) + (struct.pack("<i", len(blob)) if version >= (4, 1) else b"") + blob
    return out


def ref_all_description_types(version):
    """Every description type, the vehicle last so that a decoder must pass over all the others."""
    marker_set = cstr("uam") + struct.pack("<i", 2) + cstr("a") + cstr("b")
    other_body = ref_rigid_body_description(version, "wand", 3, (0.0, 0.1, 0.0), [(0.01, 0.0, 0.0)])
    skeleton = cstr("actor") + struct.pack("<i", 9) + struct.pack("<i", 2) + b"".join(
        ref_rigid_body_description(version, f"bone{i}", 100 + i, markers=[(0.0, 0.0, 0.0)] * i) for i in range(2))
    force_plate = (struct.pack("<i", 1) + cstr("FP-123") + struct.pack("<ff", 0.6, 0.4) + struct.pack("<fff", 0, 0, 0)
                   + struct.pack("<144f", *range(144)) + struct.pack("<12f", *range(12)) + struct.pack("<ii", 2, 1)
                   + struct.pack("<i", 2) + cstr("Fx") + cstr("Fy"))
    device = (struct.pack("<i", 4) + cstr("daq") + cstr("SN9") + struct.pack("<ii", 1, 1) + struct.pack("<i", 1)
              + cstr("ch0"))
    camera = cstr("cam1") + struct.pack("<fff", 1, 2, 3) + struct.pack("<ffff", 0, 0, 0, 1)
    vehicle = ref_rigid_body_description(version, "uam", 7, (0.01, 0.02, 0.03),
                                         [(0.1, 0.0, 0.0), (0.0, 0.1, 0.0), (0.0, 0.0, 0.1)], (0.0, 0.0, 0.6, 0.8))
    items = [(0, marker_set), (1, other_body), (2, skeleton), (3, force_plate), (4, device), (5, camera)]
    if version >= (4, 1):
        asset = (cstr("prop") + struct.pack("<ii", 1, 55) + struct.pack("<i", 1)
                 + ref_rigid_body_description(version, "prop_rb", 56)
                 + struct.pack("<i", 1) + cstr("pm") + struct.pack("<i", 1) + struct.pack("<fff", 0, 0, 0)
                 + struct.pack("<f", 0.01) + struct.pack("<h", 0))
        items.append((6, asset))
    return items + [(1, vehicle)]


POS_M = (0.5, 1.25, -2.0)
Q_XYZW = (0.0, 0.6, 0.0, 0.8)  # a unit quaternion exactly representable in float32


def rich_frame(version, *, frame_number=4242, bodies=None, mid=BIG_TICKS, received=None, transmit=None,
               precision=(1000, 1), params=1, end_tag=True, timestamp_s=12.5) -> bytes:
    """A frame with something in every section, the known body (id 7) in the middle."""
    received = mid + 50_000 if received is None else received
    transmit = mid + 53_000 if transmit is None else transmit
    if bodies is None:
        bodies = [(3, (9.0, 9.0, 9.0), (0.0, 0.0, 0.0, 1.0), 0.001, 0),
                  (7, POS_M, Q_XYZW, 0.0005, 1)]
    return ref_frame(
        version, frame_number=frame_number,
        marker_sets=[("uam", [(0.1, 0.2, 0.3), (0.4, 0.5, 0.6)]), ("all", [(1.0, 1.0, 1.0)])],
        legacy=[(7.0, 8.0, 9.0)], bodies=bodies,
        skeletons=[(9, [(100, (0, 0, 0), (0, 0, 0, 1), 0.0, 1), (101, (0, 1, 0), (0, 0, 0, 1), 0.0, 1)])],
        assets=[(55, [(56, (0, 0, 1), (0, 0, 0, 1), 0.0, 1)], [(1, (0, 0, 0), 0.01, 0, 0.0), (2, (0, 0, 0), 0.01, 0, 0.0)])],
        labeled=[((7 << 16) | 1, (0.1, 0.2, 0.3), 0.014, 2, 0.0001), ((7 << 16) | 2, (0.4, 0.5, 0.6), 0.014, 0, 0.0002)],
        force_plates=[(1, [[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]])], devices=[(4, [[0.5, 0.25]])],
        suffix=ref_suffix(version, 0x1234, 2, timestamp_s, mid, received, transmit,
                          precision if version >= (4, 1) else None, params, end_tag))


def counter_clock(start=100.0, step=0.01):
    ticks = itertools.count()
    return lambda: start + step * next(ticks)


def primed_client(version, rigid_body="uam", clock=None, **kwargs) -> NatNetClient:
    """A client that has been through server info and model definitions, without sockets."""
    client = NatNetClient("127.0.0.1", rigid_body, clock=clock or counter_clock(), **kwargs)
    client.handle_datagram(message(1, ref_server_info(version)), SERVER)
    client.handle_datagram(message(5, ref_model_definitions(version, ref_all_description_types(version))), SERVER)
    return client


def accounted(client: NatNetClient) -> bool:
    s = client.stats
    return s.extra["datagrams"] == s.received + s.rejected + s.extra["other_messages"]


def reasons(client: NatNetClient) -> dict:
    return client.stats.extra["rejected_reasons"]


# --- field by field -----------------------------------------------------------------------------

@pytest.mark.parametrize("version", VERSIONS)
def test_reference_frame_decodes_field_by_field(version):
    datagram = message(7, rich_frame(version))
    message_id, start, end = decode_header(datagram)
    frame = decode_frame(datagram, start, end, version)
    assert message_id == 7 and end == len(datagram)
    assert frame.frame_number == 4242
    assert [b.id for b in frame.rigid_bodies] == [3, 7]
    body = frame.rigid_body(7)
    assert body.pos_motive_m == POS_M and body.q_motive_xyzw == pytest.approx(Q_XYZW, abs=1e-7)
    assert body.mean_error_m == pytest.approx(0.0005) and body.tracking_valid
    assert not frame.rigid_body(3).tracking_valid
    assert (frame.timecode, frame.timecode_subframe, frame.timestamp_s) == (0x1234, 2, 12.5)
    assert frame.camera_mid_exposure_ticks == BIG_TICKS
    assert frame.camera_data_received_ticks == BIG_TICKS + 50_000
    assert frame.transmit_ticks == BIG_TICKS + 53_000
    assert frame.precision_timestamp == ((1000, 1) if version >= (4, 1) else None)
    # params = 1 (recording). A decoder that skips the 4.1 precision stamps reads 1001 here.
    assert frame.params == 1 and frame.recording and not frame.models_changed


@pytest.mark.parametrize("end_tag", [True, False])
@pytest.mark.parametrize("version", [(4, 1), (4, 2)])
def test_precision_stamps_absent_on_4_1_are_recognised_by_the_suffix_length(version, end_tag):
    payload = rich_frame(version, precision=None, params=2, end_tag=end_tag)
    frame = decode_frame(payload, 0, len(payload), version)
    assert frame.precision_timestamp is None and frame.params == 2 and frame.models_changed


@pytest.mark.parametrize("version", VERSIONS)
def test_a_suffix_of_the_wrong_length_is_a_version_mismatch(version):
    payload = rich_frame(version) + bytes(62)
    with pytest.raises(PacketRejected) as err:
        decode_frame(payload, 0, len(payload), version)
    tail = (14 if version >= (4, 1) else 6) + 62
    assert err.value.reason == "bad_suffix" and f"TransmitTimestamp = {tail}:" in str(err.value)


def test_a_4_0_decoder_rejects_a_4_1_frame_rather_than_misreading_it():
    payload = rich_frame((4, 1))
    with pytest.raises(PacketRejected):
        decode_frame(payload, 0, len(payload), (4, 0))


def test_server_info_reference_and_emulator_bytes():
    payload = ref_server_info((4, 1), name="Motive", app=(3, 1, 2, 0), freq=FREQ_HZ, data_port=1511,
                              multicast=True, group="239.255.42.99")
    info = natnet.decode_server_info(payload, 0, len(payload))
    assert info.app_name == "Motive" and info.app_version == (3, 1, 2, 0) and info.natnet_version == (4, 1, 0, 0)
    assert info.clock_frequency_hz == FREQ_HZ and info.data_port == 1511
    assert info.is_multicast and info.multicast_group == "239.255.42.99"
    assert emulator.encode_server_info((4, 1), app_name="Motive", app_version=(3, 1, 2, 0), clock_frequency_hz=FREQ_HZ,
                                       data_port=1511, is_multicast=True, multicast_group="239.255.42.99") == payload


def test_connect_request_layout():
    datagram = natnet.encode_connect((4, 1))
    message_id, declared = struct.unpack_from("<HH", datagram)
    assert message_id == 0 and declared == 271 == len(datagram) - 4
    payload = datagram[4:]
    assert payload[:4] == b"Ping" and payload[265:269] == bytes((4, 1, 0, 0))
    assert payload[4:265] == bytes(261) and payload[269:] == b"\0\0"
    assert natnet.encode_message(natnet.NAT_KEEPALIVE) == b"\x0a\x00\x00\x00"
    assert natnet.encode_request("Bitstream,4.1") == b"\x02\x00\x0e\x00Bitstream,4.1\x00"


@pytest.mark.parametrize("version", VERSIONS)
def test_model_definitions_pass_over_every_other_type(version):
    payload = ref_model_definitions(version, ref_all_description_types(version))
    defs = natnet.decode_model_definitions(payload, 0, len(payload), version)
    assert defs.complete and defs.marker_set_names == ("uam",)
    assert defs.rigid_body_ids() == {"wand": 3, "uam": 7}
    vehicle = defs.rigid_bodies[-1]
    assert vehicle.offset_motive_m == pytest.approx((0.01, 0.02, 0.03))
    np.testing.assert_allclose(vehicle.marker_offsets_motive_m, np.eye(3) * 0.1, rtol=1e-6)
    assert vehicle.q_motive_xyzw == (pytest.approx((0.0, 0.0, 0.6, 0.8)) if version >= (4, 2) else None)


def test_unknown_description_type_before_4_1_keeps_what_came_before():
    version = (3, 0)
    items = [(1, ref_rigid_body_description(version, "uam", 7)), (42, b"??"),
             (1, ref_rigid_body_description(version, "late", 8))]
    payload = ref_model_definitions(version, items)
    defs = natnet.decode_model_definitions(payload, 0, len(payload), version)
    assert not defs.complete and defs.rigid_body_ids() == {"uam": 7}


@pytest.mark.parametrize("version", VERSIONS)
def test_emulator_model_definitions_decode(version):
    body = emulator.RigidBodyModel("uam", 12, q_xyzw=(0.0, 0.6, 0.0, 0.8))
    payload = emulator.encode_model_definitions(version, [body], [("uam", ["Marker1"])])
    defs = natnet.decode_model_definitions(payload, 0, len(payload), version)
    assert defs.rigid_body_ids() == {"uam": 12} and defs.marker_set_names == ("uam",)
    np.testing.assert_allclose(defs.rigid_bodies[0].marker_offsets_motive_m, emulator.MARKER_OFFSETS_M, rtol=1e-6)
    assert defs.rigid_bodies[0].q_motive_xyzw == (pytest.approx((0, 0.6, 0, 0.8)) if version >= (4, 2) else None)


# --- the emulator's encoder is the reference layout ---------------------------------------------

@pytest.mark.parametrize("version", VERSIONS)
def test_emulator_frame_bytes_equal_the_reference_packet(version):
    markers = ((0.1, 0.2, 0.3), (0.4, 0.5, 0.6))
    content = emulator.FrameContent(
        frame_number=77, marker_sets=(("uam", markers), ("all", markers)),
        rigid_bodies=(emulator.MotiveRigidBody(7, POS_M, Q_XYZW, 0.0005, True),
                      emulator.MotiveRigidBody(8, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0), 0.0, False)),
        labeled_markers=(emulator.LabeledMarker(5, (1.0, 2.0, 3.0), 0.014, 1, 0.0001),),
        timecode=3, timecode_subframe=1, timestamp_s=1.5, camera_mid_exposure_ticks=BIG_TICKS,
        camera_data_received_ticks=BIG_TICKS + 10, transmit_ticks=BIG_TICKS + 20, precision_timestamp=(5, 6),
        params=2)
    reference = ref_frame(
        version, frame_number=77, marker_sets=[("uam", markers), ("all", markers)],
        bodies=[(7, POS_M, Q_XYZW, 0.0005, 1), (8, (0, 0, 0), (0, 0, 0, 1), 0.0, 0)],
        labeled=[(5, (1.0, 2.0, 3.0), 0.014, 1, 0.0001)],
        suffix=ref_suffix(version, 3, 1, 1.5, BIG_TICKS, BIG_TICKS + 10, BIG_TICKS + 20,
                          (5, 6) if version >= (4, 1) else None, 2))
    assert emulator.encode_frame_of_data(version, content) == reference


def random_pose(rng) -> PoseSample:
    q = rng.normal(size=4)
    return PoseSample(t_s=0.0, pos_enu_m=rng.uniform(-3, 3, size=3), q_wxyz=q / np.linalg.norm(q), latency_s=0.0083)


def same_rotation(q1_wxyz, q2_wxyz, tol=1e-6) -> bool:
    return abs(abs(float(np.dot(q1_wxyz, q2_wxyz))) - 1.0) < tol


@pytest.mark.parametrize("up_axis", ["y", "z"])
@pytest.mark.parametrize("version", VERSIONS)
def test_emulator_frame_decodes_to_the_same_pose(version, up_axis):
    rng = np.random.default_rng(7)
    client = NatNetClient("127.0.0.1", 1, up_axis=up_axis, clock=counter_clock())
    client.handle_datagram(message(1, ref_server_info(version)), SERVER)
    body = emulator.RigidBodyModel("uam", 1)
    for k in range(20):
        pose = random_pose(rng)
        transmit = BIG_TICKS + 10_000_000 * k
        content = emulator.motive_frame(k + 1, body, pose, up_axis, transmit, FREQ_HZ)
        client.handle_datagram(message(7, emulator.encode_frame_of_data(version, content)), SERVER)
        sample = client.latest()
        assert sample.frame_number == k + 1
        np.testing.assert_allclose(sample.pos_enu_m, pose.pos_enu_m, atol=1e-6)
        assert same_rotation(sample.q_wxyz, pose.q_wxyz)
        assert sample.latency_s == pytest.approx(0.0083, abs=1e-7)
    assert client.stats.received == 20 and client.stats.rejected == 0 and client.stats.dropped == 0


def test_y_up_axes_map_to_enu_as_the_reference_table_says():
    """Y-up (x, y, z) is NED (x, z, −y): a body 1.2 m up, 2 m along +X (north) is ENU (0, 2, 1.2)."""
    client = primed_client((4, 1), rigid_body=7)
    client.handle_datagram(message(7, rich_frame((4, 1), bodies=[(7, (2.0, 1.2, 0.0), (0, 0, 0, 1), 0.0, 1)])), SERVER)
    np.testing.assert_allclose(client.latest().pos_enu_m, [0.0, 2.0, 1.2], atol=1e-6)
    # nose on +X, top on +Y under Y-up is a level body facing north: ENU yaw +90°
    np.testing.assert_allclose(frames.quat_to_euler_zyx(client.latest().q_wxyz), [0, 0, math.pi / 2], atol=1e-6)


# --- the client's behaviour on good frames --------------------------------------------------------

def test_rigid_body_name_maps_to_its_id_and_follows_redefinitions():
    client = primed_client((4, 2))
    assert client.rigid_body_id == 7
    client.handle_datagram(message(7, rich_frame((4, 2), frame_number=1)), SERVER)
    assert client.latest().frame_number == 1
    renumbered = ref_model_definitions((4, 2), [(1, ref_rigid_body_description((4, 2), "uam", 3))])
    client.handle_datagram(message(5, renumbered), SERVER)
    assert client.rigid_body_id == 3
    client.handle_datagram(message(7, rich_frame((4, 2), frame_number=2)), SERVER)  # body 3 is untracked here
    assert client.latest().frame_number == 1 and client.stats.extra["untracked"] == 1


def test_latency_and_capture_time_from_the_stamps():
    clock_s = 250.0
    client = primed_client((4, 1), clock=lambda: clock_s, network_latency_s=0.0015)
    client.handle_datagram(message(7, rich_frame((4, 1), mid=BIG_TICKS, received=BIG_TICKS + 50_000,
                                                 transmit=BIG_TICKS + 53_000)), SERVER)
    sample = client.latest()
    assert sample.latency_s == pytest.approx(53_000 / FREQ_HZ + 0.0015)  # 5.3 ms to transmit + network
    assert sample.t_s == pytest.approx(clock_s - sample.latency_s)
    assert client.stats.extra["last_software_latency_s"] == pytest.approx(3_000 / FREQ_HZ)


def test_frames_without_stamps_use_the_fixed_allowance():
    client = primed_client((3, 0), clock=lambda: 10.0, latency_without_stamps_s=0.007)
    client.handle_datagram(message(7, rich_frame((3, 0), mid=0, received=0, transmit=0)), SERVER)
    assert client.latest().latency_s == pytest.approx(0.007) and client.latest().t_s == pytest.approx(9.993)


def test_tracking_lost_publishes_nothing_and_keeps_the_last_pose():
    client = primed_client((4, 0))
    client.handle_datagram(message(7, rich_frame((4, 0), frame_number=10)), SERVER)
    before = client.latest()
    lost = [(7, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 0.0), 0.0, 0)]  # Motive may zero everything, even q
    for n in (11, 12):
        client.handle_datagram(message(7, rich_frame((4, 0), frame_number=n, bodies=lost)), SERVER)
    assert client.latest() is before and client.stats.extra["untracked"] == 2
    assert client.stats.received == 3 and client.stats.rejected == 0
    client.handle_datagram(message(7, rich_frame((4, 0), frame_number=13)), SERVER)
    assert client.latest().frame_number == 13 and client.latest().t_s > before.t_s


def test_missing_body_and_poor_quality_are_counted_not_published():
    client = primed_client((3, 1), max_mean_error_m=0.002)
    client.handle_datagram(message(7, rich_frame((3, 1), frame_number=1, bodies=[(3, POS_M, Q_XYZW, 0.0, 1)])), SERVER)
    client.handle_datagram(message(7, rich_frame((3, 1), frame_number=2, bodies=[(7, POS_M, Q_XYZW, 0.005, 1)])), SERVER)
    assert client.latest() is None
    assert client.stats.extra["body_missing"] == 1 and client.stats.extra["poor_quality"] == 1


def test_frame_number_gaps_duplicates_and_restarts():
    client = primed_client((4, 2))
    for n in (5000, 5001, 5004, 5005, 5010):
        client.handle_datagram(message(7, rich_frame((4, 2), frame_number=n)), SERVER)
    assert client.stats.dropped == 2 + 4 and client.stats.received == 5
    client.handle_datagram(message(7, rich_frame((4, 2), frame_number=5010)), SERVER)  # duplicate
    client.handle_datagram(message(7, rich_frame((4, 2), frame_number=4990)), SERVER)  # late
    assert reasons(client) == {"out_of_order": 2} and client.latest().frame_number == 5010
    for n in (3, 4, 5):  # Motive restarted: believed on the third consecutive frame
        client.handle_datagram(message(7, rich_frame((4, 2), frame_number=n)), SERVER)
    assert reasons(client) == {"out_of_order": 2, "restart_unconfirmed": 2}
    assert client.latest().frame_number == 5 and client.stats.extra["sequence_restarts"] == 1
    assert client.stats.dropped == 6 and accounted(client)


def test_an_old_frame_replayed_into_the_live_stream_is_never_a_restart():
    client = primed_client((4, 2))
    for n in range(5000, 5012):
        client.handle_datagram(message(7, rich_frame((4, 2), frame_number=n)), SERVER)
        # the same old packet again and again, and a second one counting up beside it
        client.handle_datagram(message(7, rich_frame((4, 2), frame_number=7 + n % 2)), SERVER)
    assert client.latest().frame_number == 5011 and client.stats.extra["sequence_restarts"] == 0
    assert reasons(client) == {"restart_unconfirmed": 12} and accounted(client)
    for n in (7, 8):  # two consecutive old frames back to back: still short of a restart, and the
        client.handle_datagram(message(7, rich_frame((4, 2), frame_number=n)), SERVER)  # live stream resets them
    client.handle_datagram(message(7, rich_frame((4, 2), frame_number=5012)), SERVER)
    client.handle_datagram(message(7, rich_frame((4, 2), frame_number=9)), SERVER)
    assert client.latest().frame_number == 5012 and client.stats.extra["sequence_restarts"] == 0
    client.handle_datagram(message(7, rich_frame((4, 2), frame_number=90_000)), SERVER)  # a stray far ahead
    client.handle_datagram(message(7, rich_frame((4, 2), frame_number=5013)), SERVER)
    assert client.latest().frame_number == 5013 and client.stats.extra["sequence_restarts"] == 0


def test_capture_times_never_go_backwards():
    readings = iter([0.0, 0.0, 5.0, 5.01, 4.0])  # priming, then a receive clock that steps back
    client = primed_client((4, 1), clock=lambda: next(readings))
    for n in (1, 2, 3):
        client.handle_datagram(message(7, rich_frame((4, 1), frame_number=n)), SERVER)
    assert client.latest().frame_number == 2 and client.stats.extra["time_not_increasing"] == 1


# --- hostile input ------------------------------------------------------------------------------

def with_body(version, **overrides):
    body = dict(body_id=7, pos=POS_M, q=Q_XYZW, error=0.0005, params=1) | overrides
    return rich_frame(version, bodies=[tuple(body.values())])


NAN, INF = float("nan"), float("inf")
HOSTILE = {
    "nan_position": (lambda v: message(7, with_body(v, pos=(NAN, 0.0, 0.0))), "non_finite"),
    "inf_quaternion": (lambda v: message(7, with_body(v, q=(0.0, INF, 0.0, 1.0))), "non_finite"),
    "nan_mean_error": (lambda v: message(7, with_body(v, error=NAN)), "non_finite"),
    "nan_timestamp": (lambda v: message(7, rich_frame(v, timestamp_s=NAN)), "non_finite"),
    "zero_quaternion": (lambda v: message(7, with_body(v, q=(0.0, 0.0, 0.0, 0.0))), "bad_quaternion"),
    "long_quaternion": (lambda v: message(7, with_body(v, q=(0.0, 0.0, 0.0, 1.1))), "bad_quaternion"),
    "far_position": (lambda v: message(7, with_body(v, pos=(5000.0, 0.0, 0.0))), "out_of_range"),
    "negative_error": (lambda v: message(7, with_body(v, error=-0.1)), "out_of_range"),
    "body_twice": (lambda v: message(7, rich_frame(v, bodies=[(7, POS_M, Q_XYZW, 0.0005, 1),
                                                           (7, (9.0, 9.0, 9.0), Q_XYZW, 0.0005, 1)])), "ambiguous_body"),
    "stamps_reversed": (lambda v: message(7, rich_frame(v, mid=BIG_TICKS, received=BIG_TICKS - 2,
                                                         transmit=BIG_TICKS - 1)), "bad_timestamps"),
    "latency_2_s": (lambda v: message(7, rich_frame(v, mid=BIG_TICKS, received=BIG_TICKS + 1,
                                                     transmit=BIG_TICKS + 2 * FREQ_HZ)), "bad_timestamps"),
    "huge_body_count": (lambda v: message(7, struct.pack("<i", 1) + section(v, 0, b"") + section(v, 0, b"")
                                          + struct.pack("<i", 100_000) + bytes(40)), "bad_count"),
    "negative_marker_sets": (lambda v: message(7, struct.pack("<i", 1) + struct.pack("<i", -5) + bytes(80)), "bad_count"),
    "declared_too_long": (lambda v: message(7, rich_frame(v))[:-1], "length_mismatch"),
    "runt": (lambda v: b"\x07\x00\x00", "truncated"),
}


@pytest.mark.parametrize("version", [(3, 0), (4, 1)])
@pytest.mark.parametrize("case", sorted(HOSTILE))
def test_hostile_datagrams_are_rejected_with_their_reason(case, version):
    build, reason = HOSTILE[case]
    client = primed_client(version)
    client.handle_datagram(build(version), SERVER)
    assert client.latest() is None and reasons(client) == {reason: 1}
    assert client.stats.received == 0 and accounted(client)
    client.handle_datagram(message(7, rich_frame(version, frame_number=9999)), SERVER)
    assert client.latest().frame_number == 9999  # and the receiver carries on


def test_rigid_body_section_size_must_match_its_count_on_4_1():
    good = rich_frame((4, 1))
    offset = good.index(ref_rigid_body(3, (9.0, 9.0, 9.0), (0, 0, 0, 1), 0.001, 0)) - 4
    assert struct.unpack_from("<ii", good, offset - 4) == (2, 76)
    bad = good[:offset] + struct.pack("<i", 75) + good[offset + 4:]
    client = primed_client((4, 1))
    client.handle_datagram(message(7, bad), SERVER)
    assert reasons(client) == {"bad_size": 1}


def test_foreign_sources_and_sessionless_frames_are_rejected():
    client = primed_client((4, 1))
    client.handle_datagram(message(7, rich_frame((4, 1))), ("198.51.100.3", 1510))
    assert reasons(client) == {"foreign_source": 1} and client.latest() is None
    fresh = NatNetClient("127.0.0.1", 7)
    fresh.handle_datagram(message(7, rich_frame((4, 1))), SERVER)
    assert reasons(fresh) == {"no_session": 1}


# --- fuzzing --------------------------------------------------------------------------------------

def check_survived(client: NatNetClient) -> None:
    """The handler returned, every datagram is accounted for, and whatever it published is sane."""
    assert accounted(client)
    assert "decoder_fault" not in reasons(client)
    sample = client.latest()
    if sample is not None:
        assert np.all(np.isfinite(sample.pos_enu_m)) and np.all(np.isfinite(sample.q_wxyz))
        assert abs(np.linalg.norm(sample.q_wxyz) - 1.0) < 1e-9 and math.isfinite(sample.t_s)


@settings(max_examples=1500, derandomize=True, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(data=st.binary(min_size=0, max_size=600), message_id=st.sampled_from([1, 3, 5, 7, 8, 100, 999]),
       declare_length=st.booleans())
def test_fuzz_random_payloads(data, message_id, declare_length):
    client = primed_client((4, 1))
    before = client.stats.extra["other_messages"]
    datagram = message(message_id, data) if declare_length else struct.pack("<H", message_id) + data
    client.handle_datagram(datagram, SERVER)
    check_survived(client)
    if message_id == 7:
        assert client.stats.extra["other_messages"] == before


@settings(max_examples=1500, derandomize=True, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(version=st.sampled_from(VERSIONS), edits=st.lists(st.tuples(st.integers(0, 10_000), st.binary(min_size=1, max_size=8)),
                                                         min_size=1, max_size=4))
def test_fuzz_overwritten_valid_frames(version, edits):
    payload = bytearray(rich_frame(version))
    for position, blob in edits:
        position %= len(payload)
        payload[position:position + len(blob)] = blob
    client = primed_client(version)
    client.handle_datagram(message(7, bytes(payload)), SERVER)
    check_survived(client)


@pytest.mark.parametrize("version", VERSIONS)
def test_every_truncation_is_rejected_or_decodes_the_true_pose(version):
    payload = rich_frame(version)
    truth = primed_client(version)
    truth.handle_datagram(message(7, payload), SERVER)
    true_pose = truth.latest()
    harmless = 0
    for cut in range(len(payload)):
        client = primed_client(version)
        client.handle_datagram(message(7, payload)[:4 + cut], SERVER)  # the header still claims it all
        assert reasons(client) == {"length_mismatch": 1}
        client.handle_datagram(message(7, payload[:cut]), SERVER)  # the header agrees with the cut
        check_survived(client)
        if client.latest() is not None:  # only the suffix tail was cut: the pose itself is whole
            np.testing.assert_array_equal(client.latest().pos_enu_m, true_pose.pos_enu_m)
            harmless += 1
    # Only cutting the end tag (and, on 4.1+, the precision stamps: 8 or 12 bytes) leaves a valid frame.
    assert harmless == (3 if version >= (4, 1) else 1)


@pytest.mark.parametrize("version", [(3, 0), (4, 1)])
def test_every_single_bit_flip_is_survived(version):
    payload = rich_frame(version)
    published = 0
    for bit in range(8 * len(payload)):
        flipped = bytearray(payload)
        flipped[bit // 8] ^= 1 << (bit % 8)
        client = primed_client(version)
        client.handle_datagram(message(7, bytes(flipped)), SERVER)
        check_survived(client)
        published += client.latest() is not None
    assert 0 < published < 8 * len(payload)  # flips in the other sections' floats go unnoticed, as they should


@pytest.mark.parametrize("version", [(3, 1), (4, 2)])
def test_huge_and_negative_counts_anywhere_are_survived(version):
    payload = rich_frame(version)
    n_cases = 0
    for offset in range(len(payload) - 3):
        for value in (0x7FFFFFFF, -1, -0x80000000, 65_536, 1_000_000):
            client = primed_client(version)
            client.handle_datagram(message(7, payload[:offset] + struct.pack("<i", value) + payload[offset + 4:]), SERVER)
            check_survived(client)
            n_cases += 1
    assert n_cases > 1000


# --- sockets --------------------------------------------------------------------------------------

def test_multicast_socket_joins_the_group_on_the_interface():
    sock = natnet.open_multicast_socket("239.255.42.99", 0, "127.0.0.1")
    sender = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        assert sock.getsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR) == 1 and sock.getblocking() is False
        port = sock.getsockname()[1]
        sender.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, socket.inet_aton("127.0.0.1"))
        sender.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL, 0)
        sender.sendto(b"frame", ("239.255.42.99", port))
        sock.settimeout(2.0)
        assert sock.recvfrom(64)[0] == b"frame"
    finally:
        sock.close()
        sender.close()


def test_multicast_group_must_be_multicast():
    with pytest.raises(ConfigError, match="natnet_multicast = '198.51.100.5'"):
        natnet.open_multicast_socket("198.51.100.5", 0, "127.0.0.1")


def test_client_settings_are_validated():
    with pytest.raises(ConfigError, match="natnet_up_axis"):
        NatNetClient("127.0.0.1", 1, up_axis="x")
    with pytest.raises(ConfigError, match="keepalive_period_s = nan"):
        NatNetClient("127.0.0.1", 1, keepalive_period_s=float("nan"))
    assert natnet.parse_rigid_body_selector("12") == 12 and natnet.parse_rigid_body_selector("uam") == "uam"


def test_decode_benchmark_reports_every_version():
    # the benchmark is a script, not a package module: load it from its file
    spec = importlib.util.spec_from_file_location("link_rates", LINK_RATES)
    link_rates = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(link_rates)
    sessions = {f"{v[0]}.{v[1]}": emulator.recorded_session(v, 30) for v in VERSIONS}
    rows = link_rates.decode_benchmark(sessions)
    assert [r["version"] for r in rows] == list(sessions)
    assert all(r["samples"] == r["frames"] == 30 and r["rejected"] == 0 and r["decode_us"] > 0 for r in rows)
