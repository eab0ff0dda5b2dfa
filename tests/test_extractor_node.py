"""The extractor node on loopback Zenoh: scans and odometry in, landmarks out.

In-process (a Node on a free port, the test's session connected to it) and as a
``natnav extractor`` subprocess stopped with SIGINT.
"""

from __future__ import annotations

import math
import os
import subprocess
import sys
import threading
import time
from collections.abc import Callable

import numpy as np

from protocol.messages import (
    LANDMARK_CORNER,
    Header,
    Landmarks,
    LaserScan,
    Odometry,
    decode,
    encode,
)
from protocol.paths import INSTALL_ROOT
from protocol.streams import key_for
from services.extractor.node import attach, cli, defaults, params_from_config
from services.extractor.service import ExtractorService
from services.extractor.synth import World, lms_angles, raycast
from services.runtime.config import load_config
from services.runtime.node import Node
from services.runtime.session import open_session
from tests.conftest import StopProcess

L_WORLD = World(np.array([[4.5, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.8]]))
POSE = (-8.0, -6.0, math.atan2(6.0, 8.0))


def scan_msg(seq: int, stamp_ns: int) -> LaserScan:
    a = lms_angles(0.5)
    r = raycast(L_WORLD, POSE, a).astype(np.float32)
    return LaserScan(
        header=Header(stamp_ns=stamp_ns, seq=seq, source="test"),
        angle_min_rad=float(a[0]),
        angle_increment_rad=float(a[1] - a[0]),
        range_max_m=80.0,
        ranges_m=r,
        intensity=np.zeros(r.size, dtype=np.uint8),
    )


def odo_msg(seq: int, stamp_ns: int) -> Odometry:
    return Odometry(header=Header(stamp_ns=stamp_ns, seq=seq, source="test"), wheel_speed_mps=0.0, steer_rad=0.0)


class Collector:
    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.got: list[Landmarks] = []

    def __call__(self, sample) -> None:  # type: ignore[no-untyped-def]
        msg = decode(sample.payload.to_bytes(), Landmarks)
        with self.lock:
            self.got.append(msg)

    def wait(self, n: int, timeout_s: float) -> list[Landmarks]:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            with self.lock:
                if len(self.got) >= n:
                    return list(self.got)
            time.sleep(0.02)
        with self.lock:
            return list(self.got)


def drive(session, vid: str, collector: Collector, timeout_s: float) -> list[Landmarks]:  # type: ignore[no-untyped-def]
    """Publish odometry at 40 Hz and a scan every 0.2 s (stamps from 1 s) until a
    landmarks message with a persistent corner arrives."""
    t0 = 1_000_000_000
    seq = 0
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        stamp = t0 + seq * 200_000_000
        for i in range(8):
            session.put(key_for("odometry", vid), encode(odo_msg(8 * seq + i, stamp - 200_000_000 + i * 25_000_000 + 25_000_000)))
        session.put(key_for("scan", vid), encode(scan_msg(seq, stamp)))
        seq += 1
        got = collector.wait(1, 0.1)
        if any(len(m) and m.kind[0] == LANDMARK_CORNER for m in got):
            return got
    return collector.wait(1, 0.0)


def test_node_in_process_publishes_landmarks(free_port: Callable[[], int]) -> None:
    port = free_port()
    vid = "extest"
    config = load_config(
        "extractor", defaults(), ["--listen", f"tcp/127.0.0.1:{port}", "--vehicle-id", vid], environ={}
    )
    service = ExtractorService(params_from_config(config))
    collector = Collector()
    with Node("extractor", config) as node:
        attach(node, service)
        with open_session(connect=[f"tcp/127.0.0.1:{port}"]) as session:
            sub = session.declare_subscriber(key_for("landmarks", vid), collector)
            got = drive(session, vid, collector, timeout_s=15.0)
            sub.undeclare()
        counts = node.health.counts()
    with_corner = [m for m in got if len(m) and m.kind[0] == LANDMARK_CORNER]
    assert with_corner, f"no landmarks; service counters {service.counters}"
    m = with_corner[0]
    assert m.scan_seq == m.header.seq >= 1  # persistence: not on the first scan
    assert m.header.stamp_ns == 1_000_000_000 + m.header.seq * 200_000_000
    assert m.persistence[0] >= 2
    # the L's corner in the laser frame
    c, s = math.cos(POSE[2]), math.sin(POSE[2])
    tx, ty = c * (0 - POSE[0]) + s * (0 - POSE[1]), -s * (0 - POSE[0]) + c * (0 - POSE[1])
    assert math.hypot(float(m.x_m[0]) - tx, float(m.y_m[0]) - ty) < 0.03
    assert counts.get("scans_in", 0) >= 2
    assert counts.get("landmarks_out", 0) >= 1


def test_node_subprocess_sigint(free_port: Callable[[], int], stop_process: StopProcess) -> None:
    port = free_port()
    vid = "exsub"
    collector = Collector()
    env = {k: v for k, v in os.environ.items() if not k.startswith("NATNAV_")}
    env["PYTHONPATH"] = str(INSTALL_ROOT)
    with open_session(listen=[f"tcp/127.0.0.1:{port}"]) as session:
        sub = session.declare_subscriber(key_for("landmarks", vid), collector)
        proc = subprocess.Popen(
            [sys.executable, "-m", "services.cli", "extractor", "--connect", f"tcp/127.0.0.1:{port}",
             "--vehicle-id", vid, "--set", "persist_k=1"],
            cwd=INSTALL_ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
        )
        try:
            got = drive(session, vid, collector, timeout_s=30.0)
        finally:
            stopped = stop_process(proc)
            sub.undeclare()
    err = stopped.stderr.decode()[-2000:]
    assert any(len(m) and m.kind[0] == LANDMARK_CORNER for m in got), err
    assert stopped.returncode == 0, err


def test_cli_help_and_bad_config() -> None:
    assert cli(["--help"]) == 0
    assert cli(["--set", "sigma_min=-1.0"]) == 2
    assert cli(["--set", "no_such_key=1"]) == 2


def test_service_counts_drops_and_encodes_scale_space() -> None:
    from protocol.messages import ScaleSpace
    from services.extractor.params import CssParams

    svc = ExtractorService(CssParams(persist_k=1))
    lms, ss = svc.on_scan(scan_msg(0, 1_000_000_000), want_scale_space=True)
    assert lms is not None and ss is not None
    assert svc.counters.drops == {"no_odometry": 1}
    assert len(lms) == 1 and lms.kind[0] == LANDMARK_CORNER and lms.header.seq == 0
    back = decode(encode(ss), ScaleSpace)
    assert back.scan_seq == 0 and back.s.size == back.sigma.size > 0
    assert np.all((back.s >= 0) & (back.s <= 1))
    decode(encode(lms), Landmarks)
    assert svc.on_scan(scan_msg(1, 900_000_000)) == (None, None)  # older than the last
    assert svc.counters.drops["scan_out_of_order"] == 1
    for i in range(10):
        svc.on_odometry(odo_msg(i, 1_000_000_000 + i * 25_000_000))
    svc.on_odometry(odo_msg(99, 1_000_000_000))  # out of order
    assert svc.counters.drops["odometry_out_of_order"] == 1
    lms2, _ = svc.on_scan(scan_msg(2, 1_200_000_000))
    assert lms2 is not None and lms2.header.stamp_ns == 1_200_000_000 and svc.counters.scans_in == 3
