"""The shortened paper trial through the HIL path: pose accuracy within the paper's bounds,
also with a late sender.

hw_sim plays the paper's trial, cut to its first seconds (:mod:`tests.hil.trial`), at
real time: its CAN frames through the transport under test (python-can socketcan on
vcan0, or slcan on a pty) and its LMS telegrams as UDP datagrams to loopback, both
from hw_sim's own sinks and player. The real gateway (in a forked process, so that its
reader threads and the sender do not share an interpreter lock) decodes them. Its odometry and scans then feed the extractor service and the
localizer core in-process, in stamp order, with a map built from an offline mapping
run of the same scenario (another noise seed). The QEMU guest cannot run the stack's
separate Zenoh services in real time (docs/hil.md), so the cores run after the live
run, on exactly the messages the gateway published with its own stamps.

The gateway stamps on device time (docs/gateway.md "Time stamps": the slcan adapter's
Lawicel timestamps or the CAN sample counter, the UDP carriage's send stamp), so a late
sender or a stalled reader does not move the stamps. The trial is played twice: as it
is, and with hw_sim's sender stopping 300 ms every 5 s (``natnav sim --stall 0.3/5``,
what fell due meanwhile goes out late, at once).

Asserted: every CAN frame and every telegram sent was decoded (zero loss), and the
localizer's peak position error < 25 cm and peak heading error < 2 degrees against
hw_sim's truth of the live run (the paper's figures, as the [5/7] end-to-end test), on
both runs; the late sender's odometry stamps stay on the samples' times and its peak
position error equals the clean run's within the run-to-run noise.
"""

from __future__ import annotations

import math
import multiprocessing
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from multiprocessing.connection import Connection

import numpy as np
import pytest

from hw_sim.clock import ClockMode, Pacer
from hw_sim.player import Stall, play
from hw_sim.sim import Run, simulate
from hw_sim.transports.base import SinkStats
from hw_sim.transports.laser_link import UdpLaserSink
from protocol.messages import LaserScan, Odometry
from services.gateway.app import Gateway
from services.localizer.mapview import MapView
from services.runtime.health import HealthState
from tests.hil import trial
from tests.hil.ledger import Ledger, LedgerEntry
from tests.hil.links import CanLink
from tests.hil.profile import Profile
from tests.hil.receiver import gateway_config

pytestmark = pytest.mark.hil

#: How long the gateway may take to open its links, seconds.
CONNECT_TIMEOUT_S = 30.0
#: The late sender of issue [3/8]: hw_sim stops 300 ms every 5 s of simulated time.
LATE_SENDER = Stall(stall_s=0.3, every_s=5.0)
#: p99 of |odometry stamp - the sample's time on the sender's real-time line| with the
#: late sender, s: twice the largest measured, 9.5 ms in the QEMU guest (whose sender is
#: itself late at the start, and a causal tracker stamps those frames on the first
#: arrivals; 1.0 ms with slcan adapter timestamps on the host). With host receive stamps
#: the 300 ms stalls put it at about 250 ms.
LATE_SENDER_STAMP_P99_S = 0.019


class _CountingSink:
    """hw_sim's CAN sink interface over a HIL link, counting accepted (``stats.sent``)
    and refused (``stats.dropped``) sends, with the host time of each accepted send
    (``sent_ns``, ns, ``time.time_ns``: the clock of the gateway's stamps); the link
    is closed by its fixture."""

    def __init__(self, link: CanLink) -> None:
        self.link = link
        self.stats = SinkStats()
        self.sent_ns: list[int] = []

    def send(self, arbitration_id: int, data: bytes, t_ns: int | None = None) -> bool:
        now_ns = time.time_ns()
        ok = self.link.send(arbitration_id, data, t_ns)
        if ok:
            self.stats.sent += 1
            self.sent_ns.append(now_ns)
        else:
            self.stats.dropped += 1
        return ok

    def describe(self) -> str:
        return f"hil {self.link.name}"

    def close(self) -> None:
        """Nothing to release (the link fixture closes the link)."""


class _TimedLaser:
    """A hw_sim laser sink that records the host time of each telegram it sends, ns."""

    def __init__(self, sink: UdpLaserSink) -> None:
        self.sink = sink
        self.stats = sink.stats
        self.sent_ns: list[int] = []

    def send(self, data: bytes, t_ns: int | None = None) -> bool:
        now_ns = time.time_ns()
        ok = self.sink.send(data, t_ns)
        if ok:
            self.sent_ns.append(now_ns)
        return ok

    def delay_ns(self, n_bytes: int) -> int:
        return self.sink.delay_ns(n_bytes)

    def describe(self) -> str:
        return self.sink.describe()

    def close(self) -> None:
        self.sink.close()


class _Collected:
    """The gateway's published messages (appended from its link threads)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self.odometry: list[Odometry] = []
        self.scans: list[LaserScan] = []

    def add_odometry(self, msg: Odometry) -> None:
        with self._lock:
            self.odometry.append(msg)

    def add_scan(self, msg: LaserScan) -> None:
        with self._lock:
            self.scans.append(msg)

    def counts(self) -> tuple[int, int]:
        with self._lock:
            return len(self.odometry), len(self.scans)


def _wait(predicate: Callable[[], bool], timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.01)
    return predicate()


@dataclass
class _Live:
    """One live run: what was sent (with host send times) and what the gateway published."""

    can: _CountingSink
    laser: _TimedLaser
    got: _Collected
    decoded: int
    drops: dict[str, int]
    wall_s: float

    def base_ns(self, run: Run) -> int:
        """Host time of simulated t = 0: the sender's real-time origin (a frame is never
        sent before it is due, so the smallest send time minus simulated time), ns."""
        sent = np.array(self.can.sent_ns, dtype=np.int64)
        return int(np.min(sent - run.can_t_ns[: len(sent)]))

    def send_gap_s(self) -> float:
        """The longest silence between two CAN frames sent, seconds."""
        sent = np.array(self.can.sent_ns, dtype=np.int64)
        return float(np.diff(sent).max()) / 1e9 if len(sent) > 1 else float("inf")

    def stamp_delay_s(self) -> tuple[float, float]:
        """The gateway's odometry stamps minus the send instants of their encoder
        frames, p99 and max, seconds (its receive delay; none on socketcan, whose
        kernel stamps the frame as it is sent)."""
        enc_sent = np.array(self.can.sent_ns[0::2], dtype=np.int64)
        odo = np.array([m.header.stamp_ns for m in self.got.odometry], dtype=np.int64)
        if len(odo) != len(enc_sent) or not len(odo):
            return math.inf, math.inf
        d = (odo - enc_sent) / 1e9
        return float(np.percentile(d, 99)), float(d.max())


def _gateway_child(cfg: dict[str, object], conn: Connection, settle_timeout_s: float) -> None:
    """The gateway in a forked process (its own interpreter lock, so its reader threads
    and hw_sim's sender do not delay each other): open the links, say ``ready``, take
    the counts sent, wait for them, and send back what it published and counted."""
    got = _Collected()
    health = HealthState("gateway", "hil-trial", time.monotonic_ns())
    gw = Gateway(cfg, publish_odometry=got.add_odometry, publish_scan=got.add_scan,
                 health=health)
    assert gw.can is not None and gw.can_link is not None and gw.laser_link is not None
    can_ingest, can_link, laser_link = gw.can, gw.can_link, gw.laser_link
    gw.start()
    try:
        up = _wait(lambda: can_link.status.up and laser_link.status.up, CONNECT_TIMEOUT_S)
        conn.send("ready" if up else "links never opened")
        n_can, n_scans = conn.recv()
        _wait(lambda: can_ingest.frames_ok >= n_can and got.counts()[1] >= n_scans,
              settle_timeout_s)
        for msg in can_ingest.flush().messages:
            got.add_odometry(msg)
    finally:
        gw.stop()
    conn.send((got.odometry, got.scans, can_ingest.frames_ok, dict(health.drops())))
    conn.close()


def _live_run(link: CanLink, run: Run, port: int, settle_timeout_s: float,
              stall: Stall | None = None) -> _Live:
    """Play ``run`` at real time through ``link`` (CAN) and UDP ``port`` (laser) into a
    fresh gateway (a forked process), and collect what it publishes; with ``stall``,
    hw_sim's sender stops that long every so often (a late sender)."""
    cfg = gateway_config(*link.gateway_side())
    cfg.update({"laser.enabled": True, "laser.transport": "udp", "laser.udp_port": port})
    ctx = multiprocessing.get_context("fork")
    conn, child_conn = ctx.Pipe()
    proc = ctx.Process(target=_gateway_child, args=(cfg, child_conn, settle_timeout_s),
                       name="hil-trial-gateway", daemon=True)
    proc.start()
    laser = _TimedLaser(UdpLaserSink(port))
    can = _CountingSink(link)
    try:
        assert conn.poll(CONNECT_TIMEOUT_S * 2), "the gateway process never reported"
        assert conn.recv() == "ready", "gateway never opened its links"
        assert _wait(link.ready, CONNECT_TIMEOUT_S), "link never ready"
        stats = play(run, Pacer(ClockMode.parse("realtime")), can=can, laser=laser,
                     stall=stall)
        conn.send((can.stats.sent, laser.stats.sent))
        assert conn.poll(settle_timeout_s + CONNECT_TIMEOUT_S), "the gateway never finished"
        odometry, scans, decoded, drops = conn.recv()
    finally:
        laser.close()
        proc.join(CONNECT_TIMEOUT_S)
        if proc.is_alive():
            proc.kill()
            proc.join()
        conn.close()
    got = _Collected()
    got.odometry, got.scans = list(odometry), list(scans)
    return _Live(can, laser, got, int(decoded), dict(drops), stats.wall_s)


def _trial(live: _Live, run: Run, view: MapView, n_frames: int, n_scans: int,
           ) -> tuple[trial.TrialScore, dict[str, float]]:
    """Zero loss, then the localizer's score of one live run and what the ledger keeps
    of it (errors, longest send gap, odometry stamp error)."""
    assert (live.can.stats.sent, live.can.stats.dropped) == (n_frames, 0)
    assert live.decoded == live.can.stats.sent
    assert sum(live.drops.values()) == 0, live.drops
    assert (live.laser.stats.sent, live.laser.stats.dropped) == (n_scans, 0)
    assert len(live.got.odometry) == n_frames // 2
    assert len(live.got.scans) == n_scans
    # The truth of CAN sample k: the simulator's pose at its simulated time t_k, at
    # host time base + t_k (the sender's real-time line).
    truth_ns = live.base_ns(run) + run.can_t_ns[0::2]
    assert len(truth_ns) == len(run.odom_pose)
    odo_ns = np.array([m.header.stamp_ns for m in live.got.odometry], dtype=np.int64)
    err_s = np.abs(odo_ns - truth_ns) / 1e9
    scan_ns = np.array([m.header.stamp_ns for m in live.got.scans], dtype=np.int64)
    scan_err_s = np.abs(scan_ns - (live.base_ns(run) + run.scan_t_ns)) / 1e9
    x0 = (float(run.odom_pose[0, 0]), float(run.odom_pose[0, 1]), float(run.odom_pose[0, 2]))
    poses = trial.localize(live.got.odometry, live.got.scans, view, x0)
    result = trial.score(poses, truth_ns, run.odom_pose)
    delay_p99_s, delay_max_s = live.stamp_delay_s()
    kept = {
        "send_gap_s": round(live.send_gap_s(), 4),
        "odometry_delay_p99_s": round(delay_p99_s, 4),
        "odometry_delay_max_s": round(delay_max_s, 4),
        "stamp_error_p99_s": round(float(np.percentile(err_s, 99)), 5),
        "stamp_error_max_s": round(float(err_s.max()), 5),
        "scan_stamp_error_p99_s": round(float(np.percentile(scan_err_s, 99)), 5),
        "scan_stamp_error_max_s": round(float(scan_err_s.max()), 5),
        "peak_pos_m": round(result.peak_pos_m, 4),
        "rms_pos_m": round(result.rms_pos_m, 4),
        "peak_heading_deg": round(result.peak_heading_deg, 3),
        "rms_heading_deg": round(result.rms_heading_deg, 3),
        "matched_per_update": round(result.matched_per_update, 2),
    }  # fmt: skip
    assert result.samples >= 0.9 * len(truth_ns)
    assert result.updates >= 0.9 * n_scans
    return result, kept


def test_shortened_trial_pose_accuracy(
    transport: str, link: CanLink, profile: Profile, ledger: Ledger,
    free_port: Callable[[], int],
) -> None:  # fmt: skip
    """The paper's trial, shortened, live through the gateway: zero loss, and the
    localizer's peak errors within the paper's 25 cm and 2 degrees; again with a sender
    that stops 300 ms every 5 s: its stamps stay on the samples' times and the peak
    position error is the clean run's within noise."""
    scenario = trial.trial_scenario()
    view = trial.mapping_view(scenario)
    run = simulate(scenario)
    assert len(view.xy_m) >= 5, "the mapping run gave too few landmarks"
    n_frames, n_scans = len(run.can_id), len(run.scan_t_s)

    live = _live_run(link, run, free_port(), profile.settle_timeout_s)
    entry = LedgerEntry("trial", transport, live.can.stats.sent, live.decoded,
                        rate_hz=live.can.stats.sent / live.wall_s if live.wall_s > 0 else None)
    ledger.record(entry)
    clean, entry.trial = _trial(live, run, view, n_frames, n_scans)
    assert clean.peak_pos_m < trial.PEAK_POS_LIMIT_M, entry.trial
    assert clean.peak_heading_deg < trial.PEAK_HEADING_LIMIT_DEG, entry.trial

    late_live = _live_run(link, run, free_port(), profile.settle_timeout_s, stall=LATE_SENDER)
    late, kept = _trial(late_live, run, view, n_frames, n_scans)
    entry.trial.update({f"late_sender_{k}": v for k, v in kept.items()})
    assert kept["send_gap_s"] >= LATE_SENDER.stall_s, entry.trial  # it did stall
    assert kept["stamp_error_p99_s"] <= LATE_SENDER_STAMP_P99_S, entry.trial
    assert late.peak_pos_m < trial.PEAK_POS_LIMIT_M, entry.trial
    assert late.peak_heading_deg < trial.PEAK_HEADING_LIMIT_DEG, entry.trial
    if profile.trial_noise_m is not None:  # unchanged within twice the measured noise
        assert abs(late.peak_pos_m - clean.peak_pos_m) <= 2 * profile.trial_noise_m, entry.trial
