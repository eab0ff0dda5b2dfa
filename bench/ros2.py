"""Added cost of the ROS 2 presentation (docs/ros2.md): CPU at the 37.5 Hz laser rate,
and the latency of the pose on its ROS 2 key against its natnav key.

    .venv/bin/python bench/ros2.py [--json] [--seconds S] [--landmarks N]

Workload, one node publishing what the stack publishes with the LMS at 37.5 Hz: scans
37.5 Hz (361 beams), landmarks 37.5 Hz (N per scan), odometry 40 Hz, poses 77.5 Hz (one
per odometry sample and one per landmark update), health 1 Hz. A subscriber in another
process takes every natnav key (and every ROS 2 key when presented) over loopback.

- cpu: CPU time of the publishing process (every thread, Zenoh's included) over S
  seconds, with ``ros2=false`` then ``ros2=true``; ``added_pct_of_one_core`` is the
  difference. ``per_message_us``: CPU of the publishing thread in ``Node.present``
  (conversion, CDR, attachment, put) per message of each stream.
- latency: publication stamp (host clock, taken just before the natnav put) to the
  subscriber's receipt, for each pose on both keys: p50 / p95 / max in ms, and the
  per-pose difference ROS 2 - natnav (the ROS 2 put follows the natnav put in
  ``Publisher.put``).

The machine is shared: run it twice, the numbers move by tens of percent.
"""

from __future__ import annotations

import _boot  # noqa: F401  (bench/_boot.py: one BLAS thread, the checkout first on sys.path)

import argparse
import json
import os
import socket
import subprocess
import sys
import time
from typing import Any

import numpy as np

from protocol.messages import Header, Landmarks, LaserScan, Message, Odometry, Pose
from protocol.ros2 import cdr
from protocol.ros2.rmw_zenoh import fully_qualified_name, topic_key
from protocol.ros2.topics import TOPICS
from protocol.streams import key_for
from services.runtime.config import load_config
from services.runtime.node import Node
from services.runtime.session import open_session

VID = "bench"
RATES_HZ = {"scan": 37.5, "landmarks": 37.5, "odometry": 40.0, "pose": 77.5}
POSE_T = "geometry_msgs/msg/PoseWithCovarianceStamped"


def free_endpoint() -> str:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{s.getsockname()[1]}"


def messages(landmarks: int) -> dict[str, Any]:
    """One message factory per stream: ``f(stamp_ns) -> Message``."""
    f4 = np.float32
    rng = np.random.default_rng(1)
    ranges = rng.uniform(1.0, 60.0, 361).astype(f4)
    inten = np.zeros(361, np.uint8)
    m = landmarks
    a = rng.normal(size=(m, 2, 2)) * 0.1
    cov = (a @ a.transpose(0, 2, 1) + np.eye(2) * 1e-3).astype(f4)
    xy = rng.uniform(-20, 20, (2, m)).astype(f4)
    pcov = np.diag([0.01, 0.02, 0.001])

    def h(t: int) -> Header:
        return Header(t, 0, "")

    return {
        "scan": lambda t: LaserScan(h(t), -1.5708, 0.008727, 81.9, ranges, inten,
                                    scan_rate_hz=37.5),
        "landmarks": lambda t: Landmarks(h(t), 0, xy[0], xy[1], np.hypot(*xy).astype(f4),
                                         np.arctan2(xy[1], xy[0]).astype(f4), cov,
                                         np.ones(m, f4), np.ones(m, f4), np.arange(m, dtype=np.int32),
                                         np.full(m, 3, np.int32), np.zeros(m, np.uint8)),
        "odometry": lambda t: Odometry(h(t), 4.0, 0.05),
        "pose": lambda t: Pose(h(t), 10.0, 20.0, 0.3, pcov, updated=False),
    }


def subscriber_keys(ros2: bool) -> list[str]:
    keys = [key_for(s, VID) for s in RATES_HZ] + [key_for("health", VID, service="*")]
    if ros2:
        for t in TOPICS:
            if t.direction.value == "out":
                keys.append(topic_key(0, fully_qualified_name(t.name, "/natnav"),
                                      cdr.dds_type_name(t.msgtype), cdr.type_hash(t.msgtype)))
    return keys


def run_subscriber(endpoint: str, keys: list[str], seconds: float) -> None:
    """Child process: take every key; print the poses' receipts as JSON lines."""
    from protocol.messages import decode

    out: list[tuple[str, int, int]] = []
    ros_pose = [k for k in keys if "PoseWithCovarianceStamped" in k]
    natnav_pose = key_for("pose", VID)
    store = cdr.store()

    def on_sample(sample: Any) -> None:
        rx = time.time_ns()
        key = str(sample.key_expr)
        if key == natnav_pose:
            out.append(("natnav", rx, decode(sample.payload.to_bytes(), Pose).header.stamp_ns))
        elif ros_pose and key == ros_pose[0]:
            m = store.deserialize_cdr(sample.payload.to_bytes(), POSE_T)
            out.append(("ros2", rx, m.header.stamp.sec * 1_000_000_000 + m.header.stamp.nanosec))

    with open_session(connect=[endpoint]) as s:
        subs = [s.declare_subscriber(k, on_sample) for k in keys]
        sys.stdout.write("ready\n")
        sys.stdout.flush()
        time.sleep(seconds)
        for sub in subs:
            sub.undeclare()
    sys.stdout.write(json.dumps(out) + "\n")


def run(ros2: bool, seconds: float, landmarks: int) -> dict[str, Any]:
    ep = free_endpoint()
    cfg = load_config("bench", {"vehicle_profile": "acfr_ute"}, ["--listen", ep, "--vehicle-id", VID, "--set",
                                    f"ros2={'true' if ros2 else 'false'}"], environ={})
    make = messages(landmarks)
    present_ns: dict[str, list[int]] = {s: [] for s in RATES_HZ}
    with Node("bench", cfg) as node:
        pubs = {s: node.publisher(s) for s in RATES_HZ}
        child = subprocess.Popen(
            [sys.executable, __file__, "--subscriber", ep, "--keys",
             ",".join(subscriber_keys(ros2)), "--seconds", str(seconds + 4.0)],
            stdout=subprocess.PIPE, text=True)
        assert child.stdout is not None
        child.stdout.readline()  # ready
        time.sleep(1.0)
        original = node.present

        def timed(stream: str, msg: Message) -> None:
            t0 = time.thread_time_ns()
            original(stream, msg)
            present_ns[stream].append(time.thread_time_ns() - t0)

        node.present = timed  # type: ignore[method-assign]
        next_t = {s: 0.0 for s in RATES_HZ}
        start = time.monotonic()
        cpu0 = time.process_time()
        while (now := time.monotonic() - start) < seconds:
            for s, rate in RATES_HZ.items():
                if now >= next_t[s]:
                    pubs[s].put(make[s](time.time_ns()))
                    next_t[s] += 1.0 / rate
            time.sleep(max(0.0, min(next_t.values()) - (time.monotonic() - start)))
        cpu = time.process_time() - cpu0
        wall = time.monotonic() - start
        out_line = child.communicate(timeout=seconds + 60)[0].strip().splitlines()[-1]
    rx = json.loads(out_line)
    return {"cpu_pct_of_one_core": 100.0 * cpu / wall, "rx": rx,
            "per_message_us": {s: (float(np.median(v)) / 1e3 if v else 0.0)
                               for s, v in present_ns.items()}}


def pct(v: list[float]) -> dict[str, float]:
    a = np.asarray(v)
    return {"p50": float(np.percentile(a, 50)), "p95": float(np.percentile(a, 95)),
            "max": float(a.max()), "n": int(a.size)} if a.size else {"n": 0}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true", help="one JSON object on stdout")
    ap.add_argument("--seconds", type=float, default=20.0, help="length of each run, s")
    ap.add_argument("--landmarks", type=int, default=12, help="landmarks per scan")
    ap.add_argument("--subscriber", help=argparse.SUPPRESS)
    ap.add_argument("--keys", help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a.subscriber:
        run_subscriber(a.subscriber, a.keys.split(","), a.seconds)
        return 0
    off = run(False, a.seconds, a.landmarks)
    on = run(True, a.seconds, a.landmarks)
    natnav = {stamp: rx for kind, rx, stamp in on["rx"] if kind == "natnav"}
    ros = {stamp: rx for kind, rx, stamp in on["rx"] if kind == "ros2"}
    both = sorted(set(natnav) & set(ros))
    result = {
        "workload_hz": RATES_HZ, "landmarks_per_scan": a.landmarks, "seconds": a.seconds,
        "cpus": os.cpu_count(),
        "cpu": {"ros2_off_pct_of_one_core": off["cpu_pct_of_one_core"],
                "ros2_on_pct_of_one_core": on["cpu_pct_of_one_core"],
                "added_pct_of_one_core": on["cpu_pct_of_one_core"] - off["cpu_pct_of_one_core"],
                "per_message_us": on["per_message_us"],
                "present_pct_of_one_core": sum(
                    on["per_message_us"][s] * r for s, r in RATES_HZ.items()) / 1e4},
        "pose_latency_ms": {
            "natnav_key": pct([(natnav[s] - s) / 1e6 for s in both]),
            "ros2_key": pct([(ros[s] - s) / 1e6 for s in both]),
            "ros2_minus_natnav": pct([(ros[s] - natnav[s]) / 1e6 for s in both]),
            "poses_sent_s": RATES_HZ["pose"], "natnav_received": len(natnav),
            "ros2_received": len(ros)},
    }
    if a.json:
        sys.stdout.write(json.dumps(result) + "\n")
        return 0
    c, lat = result["cpu"], result["pose_latency_ms"]
    print(f"ROS 2 presentation at the 37.5 Hz laser rate ({a.landmarks} landmarks/scan), "
          f"{a.seconds:.0f} s runs, {os.cpu_count()} cores")
    print(f"  process CPU: {c['ros2_off_pct_of_one_core']:.1f} % of a core without, "
          f"{c['ros2_on_pct_of_one_core']:.1f} % with: +{c['added_pct_of_one_core']:.1f} %")
    print("  Node.present CPU per message (us): " + ", ".join(
        f"{s} {v:.0f}" for s, v in c["per_message_us"].items())
        + f"  -> {c['present_pct_of_one_core']:.1f} % of a core")
    for k in ("natnav_key", "ros2_key", "ros2_minus_natnav"):
        v = lat[k]
        print(f"  pose latency {k}: p50 {v.get('p50', float('nan')):.2f} ms, p95 "
              f"{v.get('p95', float('nan')):.2f} ms, max {v.get('max', float('nan')):.2f} ms "
              f"(n={v['n']})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
