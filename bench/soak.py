"""Soak benchmark: run the stack at 37.5 Hz scans and watch memory, latency and backlog.

    .venv/bin/python bench/soak.py --minutes 10          # the issue's soak (not CI)
    .venv/bin/python bench/soak.py --minutes 1 --sample-s 10   # a quick look

What runs (all on loopback, ports picked free):
- ``natnav router`` (the hub), and as client processes the services of the stack
  that exist in this build: ``natnav extractor``, ``natnav localizer``, ``natnav
  mapper`` (each skipped, and said so, when its module is missing), plus ``natnav
  record`` (to a temporary MCAP file) and ``natnav view`` (Foxglove bridge, port 0).
- This script is the sensor source: synthetic LMS scans of a car park
  (services.extractor.synth) at ``--scan-hz`` (37.5) while driving 6 m back and forth
  along its lane, odometry at 40 Hz and ground truth at 5 Hz, each stamped with the
  wall clock at publication (``rx_stamp_ns``). The map service gets a map of the
  world's car corners and poles.

Every ``--sample-s`` seconds (60) it samples, per process, the resident memory
(VmRSS) and CPU share, and, per stream, the rate and latency seen by a subscriber in
this script: scan (router round trip), landmarks (scan published -> landmarks
received, via ``scan_rx_stamp_ns``) and pose (input published -> pose received, via
``input_rx_stamp_ns``); and the recorder's queue (its backlog) and every service's
drops from their health. At the end it prints the tables and the growth from the
first sample to the last: no growth and no backlog is the pass condition.
"""

from __future__ import annotations

import _boot  # bench/_boot.py: one BLAS thread, the checkout first on sys.path

import argparse
import importlib.util
import math
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from protocol import messages as pm
from protocol.streams import key_for
from services.extractor.synth import car_park, lms_angles, raycast
from services.runtime.session import open_session

REPO = _boot.REPO_ROOT
VID = "ute1"
PAGE_KIB = os.sysconf("SC_PAGE_SIZE") // 1024
CLK_TCK = os.sysconf("SC_CLK_TCK")
#: Stack services tried, with the module that must exist for each.
STACK = {"extractor": "services.extractor.node", "localizer": "services.localizer.node",
         "mapper": "services.mapper.node"}


def free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def rss_mib(pid: int) -> float:
    try:
        with open(f"/proc/{pid}/statm") as f:
            return int(f.read().split()[1]) * PAGE_KIB / 1024.0
    except OSError:
        return float("nan")


def cpu_ticks(pid: int) -> int:
    try:
        with open(f"/proc/{pid}/stat") as f:
            rest = f.read().rsplit(")", 1)[1].split()
        return int(rest[11]) + int(rest[12])  # utime + stime
    except OSError:
        return 0


@dataclass
class StreamStats:
    """Latencies (ms) and count of one stream over the current sample period."""

    latency_ms: list[float] = field(default_factory=list)
    count: int = 0


class Observer:
    """Subscribes to scan, landmarks, pose and health; measures latency per period."""

    def __init__(self, session: object) -> None:
        self._lock = threading.Lock()
        self.streams = {n: StreamStats() for n in ("scan", "landmarks", "pose")}
        self.health: dict[str, pm.Health] = {}
        s = session
        s.declare_subscriber(key_for("scan", VID), self._make("scan", "rx_stamp_ns"))  # type: ignore[attr-defined]
        s.declare_subscriber(key_for("landmarks", VID),  # type: ignore[attr-defined]
                             self._make("landmarks", "scan_rx_stamp_ns"))
        s.declare_subscriber(key_for("pose", VID), self._make("pose", "input_rx_stamp_ns"))  # type: ignore[attr-defined]
        s.declare_subscriber(key_for("health", VID), self._on_health)  # type: ignore[attr-defined]

    def _make(self, name: str, field_name: str):  # type: ignore[no-untyped-def]
        def on(sample: object) -> None:
            now = time.time_ns()
            try:
                msg = pm.decode(sample.payload.to_bytes())  # type: ignore[attr-defined]
            except pm.DecodeError:
                return
            rx = int(getattr(msg, field_name, 0) or 0)
            with self._lock:
                st = self.streams[name]
                st.count += 1
                if rx > 0:
                    st.latency_ms.append((now - rx) / 1e6)
        return on

    def _on_health(self, sample: object) -> None:
        try:
            h = pm.decode(sample.payload.to_bytes(), pm.Health)  # type: ignore[attr-defined]
        except pm.DecodeError:
            return
        with self._lock:
            self.health[h.service] = h

    def take(self) -> tuple[dict[str, StreamStats], dict[str, pm.Health]]:
        with self._lock:
            out = self.streams
            self.streams = {n: StreamStats() for n in out}
            return out, dict(self.health)


#: The simulated drive: back and forth along the lane, x = A (1 - cos(2 pi t / T)).
DRIVE_AMPLITUDE_M = 3.0
DRIVE_PERIOD_S = 12.0


def pose_at(t_s: float) -> tuple[float, float, float]:
    """Laser pose (x_m, y_m, phi_rad) of the simulated drive at ``t_s``."""
    return (DRIVE_AMPLITUDE_M * (1.0 - math.cos(2 * math.pi * t_s / DRIVE_PERIOD_S)), 0.0, 0.0)


def speed_at(t_s: float) -> float:
    """Signed speed of the drive at ``t_s``, m/s (negative = reversing); steer is 0."""
    w = 2 * math.pi / DRIVE_PERIOD_S
    return DRIVE_AMPLITUDE_M * w * math.sin(w * t_s)


def soak_world():  # type: ignore[no-untyped-def]
    """The car park the source scans (services.extractor.synth)."""
    return car_park(8, seed=1)


def write_map(path: Path) -> int:
    """A map file of the soak world: every car corner and pole centre; returns the count."""
    from services.mapper.store import Landmarks, MapStore

    world = soak_world()
    xy = np.vstack([world.walls[:, :2], world.circles[:, :2]])
    with MapStore(path) as store:
        store.upsert(Landmarks.make(xy))
    return len(xy)


class Source:
    """Publishes synthetic scans, odometry and ground truth of the drive at their rates."""

    def __init__(self, session: object, scan_hz: float) -> None:
        self.session = session
        self.scan_hz = scan_hz
        self.sent = {"scan": 0, "odometry": 0, "ground_truth": 0}
        self.late = 0
        self._stop = threading.Event()
        world = soak_world()
        angles = lms_angles()
        self.angle_min = float(angles[0])
        self.angle_inc = float(angles[1] - angles[0])
        rng = np.random.default_rng(0)
        n = int(round(DRIVE_PERIOD_S * scan_hz))  # one period of scans, precomputed
        self.ranges = [raycast(world, pose_at(i / scan_hz), angles, range_noise_m=0.01,
                               rng=rng).astype(np.float32) for i in range(n)]
        self._thread = threading.Thread(target=self._run, daemon=True)

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(5.0)

    def _run(self) -> None:
        s = self.session
        k_scan, k_odo, k_gt = (key_for(n, VID) for n in ("scan", "odometry", "ground_truth"))
        t0 = time.monotonic()
        next_scan = next_odo = next_gt = t0
        i_scan = 0
        while not self._stop.is_set():
            now = time.monotonic()
            stamp = time.time_ns()
            if now >= next_scan:
                r = self.ranges[i_scan % len(self.ranges)]
                s.put(k_scan, pm.encode(pm.LaserScan(  # type: ignore[attr-defined]
                    pm.Header(stamp, i_scan & 0xFFFFFFFF, "soak"), self.angle_min, self.angle_inc,
                    80.0, r, np.zeros(len(r), np.uint8), scan_rate_hz=self.scan_hz,
                    rx_stamp_ns=stamp)))
                i_scan += 1
                self.sent["scan"] += 1
                next_scan = t0 + i_scan / self.scan_hz
                if now - next_scan > 1.0 / self.scan_hz:
                    self.late += 1
            if now >= next_odo:
                n = self.sent["odometry"]
                s.put(k_odo, pm.encode(pm.Odometry(  # type: ignore[attr-defined]
                    pm.Header(stamp, n & 0xFFFFFFFF, "soak"), speed_at(now - t0), 0.0,
                    n & 0xFFFF, rx_stamp_ns=stamp)))
                self.sent["odometry"] += 1
                next_odo = t0 + self.sent["odometry"] / 40.0
            if now >= next_gt:
                n = self.sent["ground_truth"]
                x, y, phi = pose_at(now - t0)
                s.put(k_gt, pm.encode(pm.GroundTruth(  # type: ignore[attr-defined]
                    pm.Header(stamp, n & 0xFFFFFFFF, "soak"), x, y, phi, 0.02)))
                self.sent["ground_truth"] += 1
                next_gt = t0 + self.sent["ground_truth"] / 5.0
            wake = min(next_scan, next_odo, next_gt) - time.monotonic()
            if wake > 0:
                self._stop.wait(wake)


def natnav(args: list[str], log: Path) -> subprocess.Popen[bytes]:
    env = {**os.environ, "PYTHONPATH": str(REPO), "PYTHONUNBUFFERED": "1"}
    f = open(log, "wb")  # noqa: SIM115 - the child owns it until it exits
    return subprocess.Popen([sys.executable, "-m", "services.cli", *args], cwd=REPO, env=env,
                            stdout=f, stderr=subprocess.STDOUT)


def pct(v: list[float], q: float) -> float:
    return float(np.percentile(v, q)) if v else float("nan")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--minutes", type=float, default=10.0)
    ap.add_argument("--sample-s", type=float, default=60.0, help="sampling period, s")
    ap.add_argument("--scan-hz", type=float, default=37.5)
    ap.add_argument("--keep", action="store_true",
                    help="keep the temporary folder (logs, map, recording)")
    ns = ap.parse_args()

    tmp = Path(tempfile.mkdtemp(prefix="natnav-soak-"))
    port = free_port()
    hub = f"tcp/127.0.0.1:{port}"
    procs: dict[str, subprocess.Popen[bytes]] = {}
    procs["router"] = natnav(["router", "--listen", hub], tmp / "router.log")
    time.sleep(1.5)
    common = ["--connect", hub, "--zenoh-config", "client"]
    skipped = []
    n_map = write_map(tmp / "soak-map.sqlite") if importlib.util.find_spec(
        "services.mapper.store") else 0
    extra = {"mapper": ["--set", f"map_path={tmp / 'soak-map.sqlite'}"],
             "localizer": ["--set", "initial_pose=[0.0, 0.0, 0.0]"]}
    for name, module in STACK.items():
        if importlib.util.find_spec(module) is None:
            skipped.append(name)
            continue
        procs[name] = natnav([name, *common, *extra.get(name, [])], tmp / f"{name}.log")
    procs["recorder"] = natnav(["record", "-o", str(tmp / "soak.mcap"), *common],
                               tmp / "recorder.log")
    procs["view"] = natnav(["view", "--port", "0", *common], tmp / "view.log")
    print(f"soak: {ns.minutes:g} min at {ns.scan_hz:g} Hz scans, hub {hub}, logs in {tmp}, "
          f"map of {n_map} landmarks")
    if skipped:
        print(f"soak: not in this build (skipped): {', '.join(skipped)}")

    session = open_session("client", connect=[hub])
    observer = Observer(session)
    time.sleep(2.0)
    source = Source(session, ns.scan_hz)
    source.start()
    me = os.getpid()
    names = [*procs, "soak(source)"]
    pids = {n: p.pid for n, p in procs.items()} | {"soak(source)": me}
    rows: list[dict[str, object]] = []
    last_ticks = {n: cpu_ticks(pid) for n, pid in pids.items()}
    last_t = time.monotonic()
    end = time.monotonic() + ns.minutes * 60.0
    stopping = threading.Event()
    last_drops: dict[str, int] = {}
    signal.signal(signal.SIGINT, lambda *_: stopping.set())
    try:
        while not stopping.is_set() and time.monotonic() < end:
            stopping.wait(min(ns.sample_s, max(0.0, end - time.monotonic())))
            now = time.monotonic()
            dt = now - last_t
            last_t = now
            streams, health = observer.take()
            row: dict[str, object] = {"t_min": (ns.minutes * 60 - (end - now)) / 60.0}
            for n, pid in pids.items():
                ticks = cpu_ticks(pid)
                row[f"rss:{n}"] = rss_mib(pid)
                row[f"cpu:{n}"] = 100.0 * (ticks - last_ticks[n]) / CLK_TCK / dt
                last_ticks[n] = ticks
                if n in procs and procs[n].poll() is not None:
                    row[f"exit:{n}"] = procs[n].returncode
            for s, st in streams.items():
                row[f"hz:{s}"] = st.count / dt
                row[f"p50:{s}"] = pct(st.latency_ms, 50)
                row[f"p95:{s}"] = pct(st.latency_ms, 95)
                row[f"max:{s}"] = max(st.latency_ms) if st.latency_ms else float("nan")
            rec = health.get("recorder")
            row["recorder_queue"] = rec.metrics.get("queue_len", float("nan")) if rec else float("nan")
            row["drops"] = sum(sum(h.drops.values()) for h in health.values())
            last_drops.clear()
            last_drops.update({f"{h.service}:{r}": n for h in health.values()
                               for r, n in h.drops.items() if n})
            rows.append(row)
            print(f"  sample {len(rows)} at {row['t_min']:.2f} min: scan {row['hz:scan']:.1f} Hz, "
                  f"rss recorder {row.get('rss:recorder', float('nan')):.1f} MiB")
    finally:
        source.stop()
        session.close()
        for p in reversed(list(procs.values())):
            if p.poll() is None:
                p.send_signal(signal.SIGINT)
        for p in procs.values():
            try:
                p.wait(15)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()

    # ------------------------------------------------------------------ tables
    print()
    print("Memory (RSS, MiB) and CPU (% of one core) per process, per sample:")
    head = "| t [min] | " + " | ".join(f"{n} MiB / %" for n in names) + " |"
    print(head)
    print("|" + " --- |" * (len(names) + 1))
    for r in rows:
        cells = []
        for n in names:
            cell = f"{r[f'rss:{n}']:.1f} / {r[f'cpu:{n}']:.0f}"
            if f"exit:{n}" in r:
                cell += f" (exited {r[f'exit:{n}']})"
            cells.append(cell)
        print(f"| {r['t_min']:.2f} | " + " | ".join(cells) + " |")
    print()
    print("Rate (Hz) and latency (ms, p50 / p95 / max) seen by a subscriber, recorder queue, drops:")
    print("| t [min] | scan Hz | scan ms | landmarks Hz | landmarks ms | pose Hz | pose ms "
          "| recorder queue | drops |")
    print("|" + " --- |" * 9)

    def lat(r: dict[str, object], s: str) -> str:
        return f"{r[f'p50:{s}']:.1f} / {r[f'p95:{s}']:.1f} / {r[f'max:{s}']:.1f}"

    for r in rows:
        print(f"| {r['t_min']:.2f} | {r['hz:scan']:.1f} | {lat(r, 'scan')} | "
              f"{r['hz:landmarks']:.1f} | {lat(r, 'landmarks')} | {r['hz:pose']:.1f} | "
              f"{lat(r, 'pose')} | {r['recorder_queue']} | {r['drops']} |")
    if len(rows) >= 2:
        print()
        print("Growth, first sample -> last:")
        for n in names:
            a, b = float(rows[0][f"rss:{n}"]), float(rows[-1][f"rss:{n}"])  # type: ignore[arg-type]
            print(f"  {n:14s} RSS {a:7.1f} -> {b:7.1f} MiB ({b - a:+.1f} MiB)")
        for s in ("scan", "landmarks", "pose"):
            a, b = float(rows[0][f"p95:{s}"]), float(rows[-1][f"p95:{s}"])  # type: ignore[arg-type]
            print(f"  {s:14s} p95 latency {a:.1f} -> {b:.1f} ms")
    print(f"\nsource: sent {source.sent}, late scans {source.late}; "
          f"skipped: {', '.join(skipped) or 'none'}")
    print(f"drops (cumulative, by service:reason): {last_drops or 'none'}")
    mcap_path = tmp / "soak.mcap"
    if mcap_path.is_file():
        from services.recorder.mcapio import read_recording
        from services.recorder.report import extract
        from services.scoring.metrics import score

        v = score(extract(read_recording(mcap_path).messages)).to_json("report")
        print(f"localization over the soak (from its recording): {int(v['poses'])} poses, "
              f"rms position error {v['rms_pos_m']:.3f} m, max {v['max_pos_m']:.3f} m, "
              f"within 2 sigma x/y {v['within_2sigma_x']:.2f}/{v['within_2sigma_y']:.2f}, "
              f"tracking {v.get('tracking_s', 0.0):.0f} s, lost {v.get('lost_s', 0.0):.0f} s")
    if mcap_path.is_file():
        print(f"recording: {mcap_path.stat().st_size / 1e6:.1f} MB")
    if ns.keep:
        print(f"kept {tmp} (logs, map, recording)")
    else:
        shutil.rmtree(tmp, ignore_errors=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
