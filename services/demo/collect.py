"""The demo's own Zenoh client: it records what the stack publishes during a run.

Subscribes (through the hub router) to pose, ground truth, landmarks, scans, health
and the liveliness tokens of every process. Callbacks run on Zenoh's threads and only
append under a lock; :meth:`Collector.snapshot` copies the run out as ``natnav
report`` reads a recording (:class:`services.recorder.report.Decoded`, then
:func:`services.recorder.report.record_of`), and keeps the raw payloads of the
recorded streams, which the demo writes as an MCAP recording (``natnav report`` reads
it again). The receive
time of each pose (``time.time_ns()``, the host clock the gateway stamps scans with)
gives the end-to-end latency: receipt of an update pose minus the gateway's receive
time of its scan (``Landmarks.scan_rx_stamp_ns`` of the landmark message with the
pose's stamp; ``Pose.input_rx_stamp_ns`` names the input that released the pose from
the localizer's reorder window, which may be a later odometry message).
"""

from __future__ import annotations

import contextlib
import threading
import time
from collections import defaultdict
from dataclasses import dataclass, field

import numpy as np
import zenoh

from protocol.errors import ProtocolError
from protocol.messages import GroundTruth, Health, Landmarks, LaserScan, Odometry, Pose, decode
from protocol.streams import key_for
from services.recorder.report import Decoded, record_of
from services.scoring.metrics import RunRecord, Track, Truth

#: Keep one scan out of this many for Fig. 4 (the middle one of those kept is drawn).
SCAN_KEEP_EVERY = 10


@dataclass
class LiveRun:
    """What one run produced (a copy; safe to use while the collector goes on).

    Attributes:
        decoded: the pose, truth and landmark messages, as ``natnav report`` decodes a
            recording (the pose receive times are the recorder's log times).
        raw: ``(key, payload, receive time ns)`` of every pose, truth and landmark
            message, in arrival order: the run's recording.
        scans: a few scans of the run (for Fig. 4).
        statuses: (time_s since the run began, status) each time the pose status changed.
        scan_latency_ns: (S,) receive time of each scan minus the gateway's receive
            time of its telegram, ns (the gateway's and the router's share).
        landmarks_rx_ns: (L,) receive time of each landmark message, ns.
        odometry_stamp_ns, scan_stamp_ns: the gateway's stamp of every odometry message
            and scan, in arrival order (the stamp error against the simulator).
    """

    decoded: Decoded
    raw: list[tuple[str, bytes, int]] = field(default_factory=list)
    scans: list[LaserScan] = field(default_factory=list)
    statuses: list[tuple[float, str]] = field(default_factory=list)
    scan_latency_ns: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    landmarks_rx_ns: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    odometry_stamp_ns: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    scan_stamp_ns: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))

    def __post_init__(self) -> None:
        self.record: RunRecord = record_of(self.decoded)

    @property
    def track(self) -> Track:
        return self.record.track

    @property
    def truth(self) -> Truth:
        return self.record.truth

    @property
    def landmarks(self) -> list[Landmarks]:
        return self.decoded.landmarks

    @property
    def truth_seq(self) -> np.ndarray:
        """(N,) header sequence numbers of the truth messages in stamp order (hw_sim
        numbers its fixes from 0)."""
        fixes = sorted(self.decoded.truth, key=lambda m: m.header.stamp_ns)
        return np.array([m.header.seq for m in fixes], dtype=np.int64)

    @property
    def latency_ns(self) -> np.ndarray:
        """(U,) receive time of each pose published right after an update minus the
        gateway's receive time of its scan, ns.

        An update pose has the stamp of its scan: its latency is counted from the
        gateway's receipt of that scan (``Landmarks.scan_rx_stamp_ns``), whatever input
        released it from the localizer's reorder window (a late scan is compensated to
        the newest odometry stamp and released by its own message: then
        ``input_rx_stamp_ns`` is the scan's)."""
        d = self.decoded
        scan_rx = {m.header.stamp_ns: m.scan_rx_stamp_ns for m in d.landmarks
                   if m.scan_rx_stamp_ns > 0}
        out = [int(rx) - scan_rx.get(p.header.stamp_ns, p.input_rx_stamp_ns or -1)
               for p, rx in zip(d.poses, d.pose_log_ns, strict=True)
               if p.updated and scan_rx.get(p.header.stamp_ns, p.input_rx_stamp_ns or -1) > 0]
        return np.array(out, dtype=np.int64)

    @property
    def landmarks_latency_ns(self) -> np.ndarray:
        """(L,) receive time of each landmark message minus the gateway's receive time
        of its scan, ns (the extractor's share of the latency; -1 when unknown)."""
        lm_in = np.array([m.scan_rx_stamp_ns for m in self.decoded.landmarks], dtype=np.int64)
        return np.where(lm_in > 0, self.landmarks_rx_ns - lm_in, -1)


class Collector:
    """Records the streams of vehicle ``vehicle_id`` on ``session``; use as a context manager."""

    def __init__(self, session: zenoh.Session, vehicle_id: str) -> None:
        self._lock = threading.Lock()
        self._t0_ns = time.time_ns()
        self.bad = 0
        #: service name -> every instance id seen alive (cumulative over runs).
        self.instances: dict[str, set[str]] = defaultdict(set)
        #: liveliness keys alive now.
        self.alive: set[str] = set()
        #: service -> latest health.
        self.health: dict[str, Health] = {}
        self._reset()
        self._subs = [
            session.declare_subscriber(key_for("pose", vehicle_id), self._on_pose),
            session.declare_subscriber(key_for("ground_truth", vehicle_id), self._on_truth),
            session.declare_subscriber(key_for("landmarks", vehicle_id), self._on_landmarks),
            session.declare_subscriber(key_for("scan", vehicle_id), self._on_scan),
            session.declare_subscriber(key_for("odometry", vehicle_id), self._on_odometry),
            session.declare_subscriber(key_for("health", vehicle_id), self._on_health),
            session.liveliness().declare_subscriber(key_for("liveliness", vehicle_id),
                                                    self._on_token, history=True),
        ]

    # ------------------------------------------------------------------ lifecycle
    def __enter__(self) -> Collector:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        """Undeclare the subscribers."""
        for s in self._subs:
            with contextlib.suppress(Exception):  # the session may already be closing
                s.undeclare()
        self._subs = []

    def _reset(self) -> None:
        self._raw: list[tuple[str, bytes, int]] = []
        self._poses: list[Pose] = []
        self._pose_rx: list[int] = []
        self._truth: list[GroundTruth] = []
        self._landmarks: list[Landmarks] = []
        self._landmarks_rx: list[int] = []
        self._scans: list[LaserScan] = []
        self._scan_count = 0
        self._scan_latency: list[int] = []
        self._scan_stamps: list[int] = []
        self._odometry_stamps: list[int] = []
        self._statuses: list[tuple[float, str]] = []

    def begin(self) -> None:
        """Start a new run: forget the streams recorded so far (not the instances)."""
        with self._lock:
            self._reset()
            self._t0_ns = time.time_ns()

    # ------------------------------------------------------------------ callbacks
    def _decode(self, sample: zenoh.Sample, cls: type, rx_ns: int = 0,
                keep: bool = False) -> object | None:
        """Decode a sample (counting bad ones); with ``keep``, record its payload."""
        if sample.kind != zenoh.SampleKind.PUT:
            return None
        data = sample.payload.to_bytes()
        try:
            msg: object = decode(data, cls)
        except ProtocolError:
            with self._lock:
                self.bad += 1
            return None
        if keep:
            with self._lock:
                self._raw.append((str(sample.key_expr), data, rx_ns or time.time_ns()))
        return msg

    def _on_pose(self, sample: zenoh.Sample) -> None:
        rx = time.time_ns()
        msg = self._decode(sample, Pose, rx, keep=True)
        if isinstance(msg, Pose):
            with self._lock:
                if not self._poses or self._poses[-1].status != msg.status:
                    self._statuses.append(((rx - self._t0_ns) / 1e9, msg.status))
                self._poses.append(msg)
                self._pose_rx.append(rx)

    def _on_truth(self, sample: zenoh.Sample) -> None:
        msg = self._decode(sample, GroundTruth, keep=True)
        if isinstance(msg, GroundTruth):
            with self._lock:
                self._truth.append(msg)

    def _on_landmarks(self, sample: zenoh.Sample) -> None:
        rx = time.time_ns()
        msg = self._decode(sample, Landmarks, rx, keep=True)
        if isinstance(msg, Landmarks):
            with self._lock:
                self._landmarks.append(msg)
                self._landmarks_rx.append(rx)

    def _on_scan(self, sample: zenoh.Sample) -> None:
        rx = time.time_ns()
        msg = self._decode(sample, LaserScan)
        if isinstance(msg, LaserScan):
            with self._lock:
                self._scan_count += 1
                self._scan_stamps.append(msg.header.stamp_ns)
                if msg.rx_stamp_ns > 0:
                    self._scan_latency.append(rx - msg.rx_stamp_ns)
                if self._scan_count % SCAN_KEEP_EVERY == 0:
                    self._scans.append(msg)

    def _on_odometry(self, sample: zenoh.Sample) -> None:
        msg = self._decode(sample, Odometry)
        if isinstance(msg, Odometry):
            with self._lock:
                self._odometry_stamps.append(msg.header.stamp_ns)

    def _on_health(self, sample: zenoh.Sample) -> None:
        msg = self._decode(sample, Health)
        if isinstance(msg, Health):
            with self._lock:
                self.health[msg.service] = msg

    def _on_token(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        parts = key.split("/")
        with self._lock:
            if sample.kind == zenoh.SampleKind.PUT:
                self.alive.add(key)
                if len(parts) >= 5:
                    self.instances[parts[-2]].add(parts[-1])
            else:
                self.alive.discard(key)

    # ------------------------------------------------------------------ reading
    def alive_services(self) -> set[str]:
        """Names of the services holding a liveliness token now."""
        with self._lock:
            return {k.split("/")[-2] for k in self.alive if len(k.split("/")) >= 5}

    def counts(self) -> dict[str, int]:
        """Messages recorded so far in this run, per stream."""
        with self._lock:
            return {"pose": len(self._poses), "ground_truth": len(self._truth),
                    "landmarks": len(self._landmarks), "scan": self._scan_count}

    def last_pose(self) -> Pose | None:
        """The latest pose of this run."""
        with self._lock:
            return self._poses[-1] if self._poses else None

    def snapshot(self) -> LiveRun:
        """A copy of this run's data."""
        with self._lock:
            poses = list(self._poses)
            rx = np.array(self._pose_rx, dtype=np.int64)
            truth = list(self._truth)
            landmarks = list(self._landmarks)
            lm_rx = np.array(self._landmarks_rx, dtype=np.int64)
            scan_lat = np.array(self._scan_latency, dtype=np.int64)
            scans = list(self._scans)
            statuses = list(self._statuses)
            raw = list(self._raw)
            odo_st = np.array(self._odometry_stamps, dtype=np.int64)
            scan_st = np.array(self._scan_stamps, dtype=np.int64)
        decoded = Decoded(poses, rx, truth, landmarks, None, 0)
        return LiveRun(decoded, raw, scans, statuses, scan_lat, lm_rx, odo_st, scan_st)
