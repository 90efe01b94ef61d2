"""Link rates and latencies: setpoints through MAVSDK to the PX4 emulator, mocap to setpoint, NatNet decode.

    python benchmarks/link_rates.py [--seconds S] [--rates 100,200,250] [--samples N]

Sections:

1. **Setpoint stream.** ``MavsdkLink.send_setpoint`` runs on absolute deadlines at each target
   rate, armed and in OFFBOARD. The gaps are measured between SET_ATTITUDE_TARGET arrivals at
   the emulator. Aim: ≥ 200 Hz with no gap over 20 ms.
2. **Latency.** A pose is handed to the link, then the loop's two sends follow. For each one,
   the time until the emulator has decoded the message: ODOMETRY (``send_mocap``) and
   SET_ATTITUDE_TARGET (``send_setpoint``). The same setpoint through mavsdk's asyncio
   ``OffboardAsync`` (an executor hop) is shown for comparison. Aim: p99 ≤ 5 ms.
3. **NatNet decode** per frame, per protocol version (:func:`decode_benchmark`).
4. **Output modes × PX4 versions**: what the link's preflight says and what the emulated PX4
   does with each kind of setpoint.

Everything runs in one process on 127.0.0.1. The emulator is a Python thread, so the figures
include its share of the two cores. A Pi talking to a real PX4 over serial is slower: measure
there too.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import math
import statistics
import time
from typing import Callable, Mapping, Sequence

import numpy as np

from companion import frames
from companion.config import load_vehicle, with_changes
from companion.runtime.loop import WallClock
from companion.types import ActuatorSetpoint, AttitudeSetpoint, PoseSample
from drivers.mavsdk_link import MavsdkLink, attitude_message
from drivers.natnet import COMMAND_PORT, NatNetClient, decode_frame, decode_header
from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
from mavsdk.asyncio.plugins.offboard import OffboardAsync
from sim.emulators.natnet import recorded_session
from sim.emulators.px4 import Px4Emulator
from sim.plant import Scene
from sim.world import SimWorld

NATNET_VERSIONS = ((3, 0), (4, 0), (4, 1), (4, 2))
TAG_BASE = 0.2  # setpoints carry thrust TAG_BASE + k·TAG_STEP so each arrival can be matched to its send
TAG_STEP = 1e-4
BENCH_STALL_S = 5.0  # the stall guard stays out of the way: the stream's own gaps are what is measured


def bench_config(output_mode: str = "attitude"):
    base = load_vehicle()
    return with_changes(base, loop=with_changes(base.loop, stall_timeout_s=BENCH_STALL_S),
                        control=with_changes(base.control, output_mode=output_mode))


@contextlib.asynccontextmanager
async def vehicle(cfg, px4_version=(1, 15, 4)):
    """An emulated vehicle and a started MavsdkLink, mocap already flowing."""
    world = SimWorld(cfg, Scene(), seed=0)
    clock = WallClock()
    with Px4Emulator(world, px4_version=px4_version) as emulator:
        link = MavsdkLink(cfg, clock, emulator.url)
        await link.start(timeout_s=5.0)
        try:
            for _ in range(25):
                pos, q = world.true_pose()
                await link.send_mocap(PoseSample(t_s=clock.now_s(), pos_enu_m=pos, q_wxyz=q))
                await asyncio.sleep(0.02)
            yield world, emulator, link, clock
        finally:
            await link.close()


def tagged(k: int) -> float:
    return TAG_BASE + k * TAG_STEP


def percentile_ms(values_s, q: float) -> float:
    return 1e3 * float(np.percentile(values_s, q)) if len(values_s) else math.nan


async def setpoint_stream(rate_hz: float, seconds: float) -> dict:
    cfg = bench_config()
    async with vehicle(cfg) as (world, emulator, link, clock):
        await link.arm()
        level = np.array([1.0, 0.0, 0.0, 0.0])
        await link.send_setpoint(AttitudeSetpoint(q_wxyz=level, thrust_norm=0.0))
        await link.start_offboard()
        period = 1.0 / rate_hz
        first = len(emulator.setpoints)
        t0 = time.monotonic()
        k = 0
        while time.monotonic() < t0 + seconds:
            await link.send_setpoint(AttitudeSetpoint(q_wxyz=level, thrust_norm=0.1))
            k += 1
            await asyncio.sleep(max(0.0, t0 + k * period - time.monotonic()))
        elapsed = time.monotonic() - t0
        await asyncio.sleep(0.05)
        arrivals = np.array([r.t_wall_s for r in emulator.setpoints[first:] if r.t_wall_s <= t0 + elapsed])
        gaps = np.diff(arrivals)
        await link.hold()
    return {"target_hz": rate_hz, "sent_hz": k / elapsed, "received_hz": len(arrivals) / elapsed,
            "gap_p50_ms": percentile_ms(gaps, 50), "gap_p99_ms": percentile_ms(gaps, 99),
            "gap_max_ms": 1e3 * float(gaps.max()), "gaps_over_20ms": int(np.sum(gaps > 0.020))}


async def latencies(samples: int, rate_hz: float = 200.0) -> list[dict]:
    cfg = bench_config()
    period = 1.0 / rate_hz
    q = frames.euler_zyx_to_quat(np.array([0.0, 0.0, 0.3]))
    async with vehicle(cfg) as (world, emulator, link, clock):
        first_setpoint, first_odometry = len(emulator.setpoints), len(emulator.odometry)
        sent, forwarded = [], []
        for k in range(samples):
            before = link.stats.extra["mocap_forwarded"]
            t_frame = time.monotonic()
            await link.send_mocap(PoseSample(t_s=clock.now_s(), pos_enu_m=np.array([0.0, 0.0, 0.3]), q_wxyz=q))
            await link.send_setpoint(AttitudeSetpoint(q_wxyz=q, thrust_norm=tagged(k)))
            sent.append(t_frame)
            if link.stats.extra["mocap_forwarded"] > before:
                forwarded.append(t_frame)
            await asyncio.sleep(period)
        await asyncio.sleep(0.2)
        odometry_arrivals = [r.t_wall_s for r in emulator.odometry[first_odometry:]]
        rows = [_latency_row("ODOMETRY (send_mocap, ≤ 50 Hz)", forwarded, odometry_arrivals),
                _latency_row("SET_ATTITUDE_TARGET (send_setpoint)", sent,
                             _arrivals_by_tag(emulator.setpoints[first_setpoint:], samples))]

    # the same setpoint through mavsdk's asyncio plugin, which runs each call in an executor
    world = SimWorld(cfg, Scene(), seed=0)
    with Px4Emulator(world) as emulator:
        mavsdk = Mavsdk(Configuration.create_with_component_type(ComponentType.COMPANION_COMPUTER))
        await mavsdk.add_any_connection(emulator.url)
        offboard = OffboardAsync(await mavsdk.first_autopilot(5.0))
        sent = []
        for k in range(samples):
            sent.append(time.monotonic())
            await offboard.set_attitude(attitude_message(AttitudeSetpoint(q_wxyz=q, thrust_norm=tagged(k))))
            await asyncio.sleep(period)
        await asyncio.sleep(0.2)
        rows.append(_latency_row("SET_ATTITUDE_TARGET (OffboardAsync)", sent, _arrivals_by_tag(emulator.setpoints, samples)))
        mavsdk.destroy()
    return rows


def _arrivals_by_tag(records, samples: int) -> list[float]:
    """Arrival time of the first setpoint carrying each tag k (MAVSDK's 20 Hz re-sends come later)."""
    first: dict[int, float] = {}
    for r in records:
        k = round((r.thrust - TAG_BASE) / TAG_STEP)
        if 0 <= k < samples and k not in first:
            first[k] = r.t_wall_s
    return [first.get(k, math.nan) for k in range(samples)]


def _latency_row(path: str, sent_s: list[float], arrived_s: list[float]) -> dict:
    latency = np.array([a - s for s, a in zip(sent_s, arrived_s) if math.isfinite(a)])
    return {"path": path, "n": len(latency), "lost": len(sent_s) - len(latency), "p50_ms": percentile_ms(latency, 50),
            "p99_ms": percentile_ms(latency, 99), "max_ms": 1e3 * float(latency.max()) if len(latency) else math.nan}


def decode_benchmark(sessions: Mapping[str, Sequence[bytes]], rigid_body: str | int = "uam",
                     timer: Callable[[], float] = time.perf_counter) -> list[dict[str, object]]:
    """Decode cost per frame, per NatNet version.

    ``sessions`` maps a label to what a client receives from the server: NAT_SERVERINFO,
    NAT_MODELDEF, then frames with increasing numbers (``sim.emulators.natnet.recorded_session``
    makes them). Each row gives the frame size, the median time of ``decode_frame`` alone and
    the mean time of the whole datagram handler (decode, gates, Motive → ENU, publishing), in µs.
    """
    rows = []
    server = ("127.0.0.1", COMMAND_PORT)
    for label, datagrams in sessions.items():
        client = NatNetClient(server[0], rigid_body, clock=timer)
        client.handle_datagram(datagrams[0], server)
        client.handle_datagram(datagrams[1], server)
        frame_datagrams = datagrams[2:]
        decode_s = []
        for datagram in frame_datagrams:
            _, start, end = decode_header(datagram)
            t0 = timer()
            decode_frame(datagram, start, end, client.natnet_version)
            decode_s.append(timer() - t0)
        t0 = timer()
        for datagram in frame_datagrams:
            client.handle_datagram(datagram, server)
        handle_s = (timer() - t0) / len(frame_datagrams)
        rows.append({"version": label, "frame_bytes": len(frame_datagrams[0]), "frames": len(frame_datagrams),
                     "decode_us": 1e6 * statistics.median(decode_s), "handle_us": 1e6 * handle_s,
                     "samples": client.stats.extra["samples"], "rejected": client.stats.rejected})
    return rows


async def output_modes() -> list[dict]:
    rows = []
    for version in ((1, 13, 3), (1, 14, 0), (1, 15, 4)):
        row = {"px4": ".".join(map(str, version))}
        for mode in ("attitude", "torque"):
            cfg = bench_config(mode)
            async with vehicle(cfg, px4_version=version) as (world, emulator, link, clock):
                problems = await link.preflight_problems()
                if mode == "attitude":
                    await link.send_setpoint(AttitudeSetpoint(q_wxyz=np.array([1.0, 0, 0, 0]), thrust_norm=0.3))
                else:
                    await link.send_setpoint(ActuatorSetpoint(torque_norm_flu=np.zeros(3), thrust_norm=0.3))
                await asyncio.sleep(0.1)
                flown = world.commander.setpoint is not None
            row[mode] = ("flown" if flown else "ignored") + (", preflight ok" if not problems else ", preflight refuses")
        rows.append(row)
    return rows


async def main_async(args) -> None:
    print("Setpoint stream through MAVSDK (armed, OFFBOARD), measured at the emulator")
    print(f"{'target Hz':>9} {'sent/s':>8} {'recv/s':>8} {'gap p50':>8} {'gap p99':>8} {'gap max':>8} {'>20 ms':>7}")
    for rate in args.rates:
        r = await setpoint_stream(rate, args.seconds)
        print(f"{r['target_hz']:>9.0f} {r['sent_hz']:>8.1f} {r['received_hz']:>8.1f} {r['gap_p50_ms']:>6.2f}ms "
              f"{r['gap_p99_ms']:>6.2f}ms {r['gap_max_ms']:>6.2f}ms {r['gaps_over_20ms']:>7d}")
    print()
    print(f"Latency, pose handed to the link → decoded at the vehicle (200 Hz loop, {args.samples} samples)")
    print(f"{'path':<38} {'n':>5} {'lost':>5} {'p50':>8} {'p99':>8} {'max':>8}")
    for r in await latencies(args.samples):
        print(f"{r['path']:<38} {r['n']:>5d} {r['lost']:>5d} {r['p50_ms']:>6.2f}ms {r['p99_ms']:>6.2f}ms {r['max_ms']:>6.2f}ms")
    print()
    print("NatNet decode per frame")
    sessions = {f"{major}.{minor}": recorded_session((major, minor), 2000) for major, minor in NATNET_VERSIONS}
    print(f"{'NatNet':>7} {'bytes':>6} {'decode':>9} {'handler':>9}")
    for r in decode_benchmark(sessions):
        print(f"{r['version']:>7} {r['frame_bytes']:>6d} {r['decode_us']:>6.1f} µs {r['handle_us']:>6.1f} µs")
    print()
    print("Output modes × PX4 versions (emulated PX4; the link's preflight verdict)")
    print(f"{'PX4':>7}  {'attitude':<28} {'torque':<28}")
    for r in await output_modes():
        print(f"{r['px4']:>7}  {r['attitude']:<28} {r['torque']:<28}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=5.0, help="length of each setpoint-stream run")
    parser.add_argument("--rates", type=lambda s: [float(v) for v in s.split(",")], default=[100.0, 200.0, 250.0])
    parser.add_argument("--samples", type=int, default=1000, help="latency samples per path (at most 7000)")
    asyncio.run(main_async(parser.parse_args()))


if __name__ == "__main__":
    main()
