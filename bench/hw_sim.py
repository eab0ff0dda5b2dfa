"""hw_sim benchmark: ray casting, full laser model, CAN frames and laser telegrams per second.

    python bench/hw_sim.py [--json] [--seconds S]

Prints one JSON object (``--json``) or a table. Keys:
- ``raycast_scans_per_s``: 361 beams against 100 objects (80 parked cars = 320 edges,
  20 poles), back faces culled as in the simulator; floor 500 (75 Hz live needs 75).
- ``laser_scans_per_s``: the whole laser model (ray casting, mixed pixels, noise,
  quantisation, dropouts, words) on the same world.
- ``can_frames_per_s``: sustained, per transport, counting frames received on the far
  side (python-can ``virtual`` bus; ``slcan`` pty with python-can's slcan client;
  ``socketcan`` on vcan0 when it exists).
- ``laser_telegrams_per_s``: encoded 361-beam LMS telegrams delivered (``pty`` read by
  pyserial, ``udp`` to loopback).
- ``simulate_paper_trial_s``: wall time of ``simulate(paper_trial)`` (50 s, 251 scans).
"""

from __future__ import annotations

import _boot  # noqa: F401  (bench/_boot.py: one BLAS thread, the checkout first on sys.path)

import argparse
import json
import os
import socket
import threading
import time
import uuid
from typing import Any

import numpy as np


def _world() -> Any:
    from hw_sim.world import World, car_row

    rng = np.random.default_rng(0)
    cars = np.vstack([car_row((-26.0, -20.0 + 12.0 * i), 0.0, 20, 2.6, 4.5, 1.8, rng=rng,
                              jitter_m=0.1, jitter_rad=0.05) for i in range(4)])
    poles = np.column_stack([rng.uniform(-20, 20, 20), rng.uniform(-25, 25, 20), np.full(20, 0.1)])
    return World(cars=cars, poles=poles, pole_reflective=np.ones(20, bool))


def bench_raycast(seconds: float) -> dict[str, float]:
    from hw_sim.raycast import cast_rays
    from hw_sim.scenario import LaserSpec
    from hw_sim.sensors import laser_scan

    g = _world().static_geometry
    spec = LaserSpec(mixed_pixel_prob=0.3)
    ang = spec.bearings_rad()
    rng = np.random.default_rng(1)
    out: dict[str, float] = {}
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        cast_rays(np.array([0.5, 1.0]), ang + 0.01 * n, g.segments, g.circles, 50.0, g.one_sided)
        n += 1
    out["raycast_scans_per_s"] = n / (time.perf_counter() - t0)
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        laser_scan(g, np.array([0.5, 1.0, 0.01 * n]), spec, rng)
        n += 1
    out["laser_scans_per_s"] = n / (time.perf_counter() - t0)
    return out


def _can_rate(sink: Any, rx: Any, n: int) -> float:
    from protocol.can import CanPacker

    packer = CanPacker()
    frames = [packer.encode_wheel_encoder(k, k % 200) for k in range(n)]
    got = [0]

    def read() -> None:
        deadline = time.monotonic() + 60.0
        while got[0] < n and time.monotonic() < deadline:
            if rx.recv(0.2) is not None:
                got[0] += 1

    reader = threading.Thread(target=read)
    t0 = time.perf_counter()
    reader.start()
    for fid, data in frames:
        sink.send(fid, data)
    reader.join()
    dt = time.perf_counter() - t0
    if got[0] != n:
        raise RuntimeError(f"received {got[0]} of {n} frames")
    return n / dt


def bench_can(n: int) -> dict[str, Any]:
    import can

    from hw_sim.transports.can_bus import PythonCanSink
    from hw_sim.transports.slcan import SlcanAdapter

    rates: dict[str, Any] = {}
    ch = f"bench_{uuid.uuid4().hex}"
    rx = can.Bus(interface="virtual", channel=ch)
    sink = PythonCanSink("virtual", ch)
    try:
        rates["virtual"] = _can_rate(sink, rx, n)
    finally:
        sink.close()
        rx.shutdown()
    adapter = SlcanAdapter(write_timeout_s=5.0)
    rx = can.Bus(interface="slcan", channel=adapter.channel, bitrate=500_000, sleep_after_open=0)
    try:
        adapter.wait_open(2.0)
        rates["slcan_pty"] = _can_rate(adapter, rx, n)
    finally:
        rx.shutdown()
        adapter.close()
    if os.path.exists("/sys/class/net/vcan0"):
        rx = can.Bus(interface="socketcan", channel="vcan0")
        sink = PythonCanSink("socketcan", "vcan0")
        try:
            rates["socketcan_vcan0"] = _can_rate(sink, rx, n)
        finally:
            sink.close()
            rx.shutdown()
    else:
        rates["socketcan_vcan0"] = None  # no vcan0 on this machine
    return rates


def bench_laser(n: int) -> dict[str, float]:
    import serial

    from hw_sim.transports.laser_link import PtyLaserSink, UdpLaserSink
    from protocol.lms import LmsStreamParser, encode_measured_values

    words = np.random.default_rng(2).integers(0, 8191, (64, 361)).astype(np.uint16)
    rates: dict[str, float] = {}
    sink = PtyLaserSink(write_timeout_s=5.0)
    port = serial.Serial(sink.path, timeout=0.2)
    parser = LmsStreamParser()
    got = [0]

    def read() -> None:
        deadline = time.monotonic() + 60.0
        while got[0] < n and time.monotonic() < deadline:
            got[0] += len(parser.feed(port.read(65536)))

    reader = threading.Thread(target=read)
    t0 = time.perf_counter()
    reader.start()
    for k in range(n):
        sink.send(encode_measured_values(words[k % 64]))
    reader.join()
    rates["pty"] = got[0] / (time.perf_counter() - t0)
    port.close()
    sink.close()

    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 22)
    rx.bind(("127.0.0.1", 0))
    rx.settimeout(1.0)
    usink = UdpLaserSink(rx.getsockname()[1])
    count = 0
    t0 = time.perf_counter()
    for k in range(n):  # the 4 MiB receive buffer holds them all
        usink.send(encode_measured_values(words[k % 64]))
    while count < n:
        try:
            rx.recv(4096)
            count += 1
        except TimeoutError:
            break
    rates["udp"] = count / (time.perf_counter() - t0)
    usink.close()
    rx.close()
    return rates


def bench_simulate() -> float:
    from hw_sim.scenario import load_scenario
    from hw_sim.sim import simulate

    sc = load_scenario("paper_trial")
    t0 = time.perf_counter()
    simulate(sc)
    return time.perf_counter() - t0


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--seconds", type=float, default=2.0, help="time per ray-casting figure")
    p.add_argument("--frames", type=int, default=20000, help="CAN frames per transport")
    p.add_argument("--telegrams", type=int, default=2000, help="laser telegrams per transport")
    args = p.parse_args()
    result: dict[str, Any] = {}
    result.update(bench_raycast(args.seconds))
    result["raycast_floor_scans_per_s"] = 500
    result["can_frames_per_s"] = bench_can(args.frames)
    result["laser_telegrams_per_s"] = bench_laser(args.telegrams)
    result["simulate_paper_trial_s"] = bench_simulate()
    rounded = json.loads(json.dumps(result), parse_float=lambda s: round(float(s), 1))
    if args.json:
        print(json.dumps(rounded))
    else:
        for k, v in rounded.items():
            print(f"{k:28s} {v}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
