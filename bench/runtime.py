"""Runtime numbers: session open time, pose latency (peer-to-peer and through a router),
and the time for `natnav launch test` to bring every service up.

    .venv/bin/python bench/runtime.py [--json] [--seconds S]

Latency is put-to-callback of an encoded Pose message (encode + Zenoh + decode) between
two sessions of this process on loopback, at 75 Hz.
"""

from __future__ import annotations

import _boot  # noqa: F401  (bench/_boot.py: one BLAS thread, the checkout first on sys.path)

import argparse
import io
import json
import socket
import subprocess
import sys
import threading
import time

import numpy as np
import zenoh

from protocol.messages import Header, Pose, decode, encode
from services.runtime.launch import Launcher, wait_tcp_ready
from services.runtime.profile import load_profile
from services.runtime.session import open_session

NATNAV = [sys.executable, "-m", "services.cli"]


def free_endpoint() -> str:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{s.getsockname()[1]}"


def latency_ms(pub_session: zenoh.Session, sub_session: zenoh.Session, seconds: float, rate_hz: float) -> list[float]:
    """Put Pose messages at ``rate_hz`` for ``seconds``; return put->decoded latencies, ms."""
    key = "natnav/bench/pose"
    out: list[float] = []
    got = threading.Event()

    def on_sample(sample: zenoh.Sample) -> None:
        msg = decode(sample.payload.to_bytes(), Pose)
        out.append((time.perf_counter_ns() - msg.header.stamp_ns) * 1e-6)
        got.set()

    sub = sub_session.declare_subscriber(key, on_sample)
    cov = np.eye(3) * 0.01
    try:
        for _ in range(200):  # until the subscription is known on the other side
            pub_session.put(key, encode(Pose(Header(time.perf_counter_ns(), 0, "b", True), 0.0, 0.0, 0.0, cov)))
            if got.wait(0.05):
                break
        out.clear()
        period = 1.0 / rate_hz
        n = int(seconds * rate_hz)
        t_next = time.perf_counter()
        for i in range(n):
            msg = Pose(Header(time.perf_counter_ns(), i, "b", True), float(i), 0.0, 0.0, cov)
            pub_session.put(key, encode(msg))
            t_next += period
            time.sleep(max(0.0, t_next - time.perf_counter()))
        time.sleep(0.2)
    finally:
        sub.undeclare()
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--seconds", type=float, default=4.0, help="latency run length per setup, s")
    args = ap.parse_args()
    res: dict[str, float] = {}

    ep = free_endpoint()
    t0 = time.perf_counter()
    a = open_session(listen=[ep])
    res["peer_open_ms"] = (time.perf_counter() - t0) * 1e3
    b = open_session(connect=[ep])
    lat = latency_ms(a, b, args.seconds, 75.0)
    b.close()
    a.close()
    res["p2p_latency_p50_ms"] = float(np.percentile(lat, 50))
    res["p2p_latency_p99_ms"] = float(np.percentile(lat, 99))

    ep = free_endpoint()
    router = subprocess.Popen([*NATNAV, "router", "--listen", ep], stdout=subprocess.DEVNULL,
                              stderr=subprocess.DEVNULL)
    try:
        wait_tcp_ready(ep, 20.0)
        t0 = time.perf_counter()
        a = open_session("client", connect=[ep])
        res["client_open_ms"] = (time.perf_counter() - t0) * 1e3
        b = open_session("client", connect=[ep])
        lat = latency_ms(a, b, args.seconds, 75.0)
        b.close()
        a.close()
    finally:
        router.terminate()
        router.wait(10)
    res["router_latency_p50_ms"] = float(np.percentile(lat, 50))
    res["router_latency_p99_ms"] = float(np.percentile(lat, 99))

    ep = free_endpoint()
    lau = Launcher(load_profile("test"), endpoint=ep, out=io.StringIO())
    t0 = time.perf_counter()
    try:
        lau.start()
        ok = lau.wait_alive(timeout_s=60.0)
        res["launch_test_all_alive_s"] = time.perf_counter() - t0 if ok else float("nan")
        t0 = time.perf_counter()
    finally:
        lau.stop()
    res["launch_test_stop_s"] = time.perf_counter() - t0

    if args.json:
        print(json.dumps({k: round(v, 3) for k, v in res.items()}))
    else:
        for k, v in res.items():
            print(f"{k:28s} {v:10.3f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
