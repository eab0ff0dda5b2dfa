"""Recorder: channel mapping, Foxglove views, MCAP round trip, crash safety (SIGKILL)."""

from __future__ import annotations

import math
import signal
import struct
import threading
import time
from collections.abc import Callable
from io import BytesIO
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from protocol.messages import Pose, decode, encode
from protocol.streams import key_for, recorded_streams
from services.recorder import channels as ch
from services.recorder.foxglove_map import ellipse_points, schema_for, to_foxglove
from services.recorder.mcapio import RecordingWriter, complete_prefix, read_recording
from services.runtime.session import open_session
from tests.conftest import StopProcess
from tests.test_record_helpers import (
    decode_protobuf,
    ground_truth,
    health,
    landmarks,
    map_reply,
    natnav,
    odometry,
    pose,
    scan,
    wait_line,
    yaw_of,
)

VID = "ute1"


# --------------------------------------------------------------------------- pure mapping


def test_match_key_resolves_registry_templates() -> None:
    m = ch.match_key("natnav/ute7/health/extractor")
    assert m is not None and m.stream.name == "health" and m.vehicle_id == "ute7"
    assert m.parts == {"service": "extractor"}
    assert ch.rekey(m, "bench") == "natnav/bench/health/extractor"
    p = ch.match_key(key_for("pose", VID))
    assert p is not None and p.stream.name == "pose"
    assert ch.match_key("natnav/ute1/unknown") is None
    assert ch.match_key("other/ute1/pose") is None
    assert ch.match_key("natnav/*/pose") is None  # wildcards are not concrete keys


def test_subscription_keys_cover_recorded_streams() -> None:
    keys = ch.subscription_keys(VID)
    assert len(keys) == len(recorded_streams())
    assert "natnav/ute1/health/*" in keys and key_for("scan", VID) in keys
    with pytest.raises(ValueError, match="query"):
        ch.subscription_keys(VID, ["set_pose"])


def test_pose_view_decodes_with_its_own_schema() -> None:
    msg = pose(7)
    outs = {o.topic: o.data for o in to_foxglove(msg)}
    assert set(outs) == {"/pose", "/pose/covariance", "/pose/uncertainty", "/tf"}
    s = schema_for("/pose")
    assert s.name == "foxglove.PoseInFrame" and s.encoding == "protobuf"
    p = decode_protobuf(s.name, s.data, outs["/pose"])
    assert p.frame_id == "world"
    assert p.pose.position.x == pytest.approx(msg.x_m)
    assert p.pose.position.y == pytest.approx(msg.y_m)
    assert yaw_of(p.pose.orientation) == pytest.approx(msg.phi_rad)
    assert p.timestamp.seconds * 10**9 + p.timestamp.nanos == msg.header.stamp_ns
    c = schema_for("/pose/covariance")
    odom = decode_protobuf(c.name, c.data, outs["/pose/covariance"])
    cov6 = np.array(odom.pose_covariance).reshape(6, 6)
    assert cov6[0, 0] == pytest.approx(0.04) and cov6[1, 1] == pytest.approx(0.09)
    assert cov6[5, 5] == pytest.approx(0.0025) and cov6[2, 2] == 0.0
    tf_s = schema_for("/tf")
    tf = decode_protobuf(tf_s.name, tf_s.data, outs["/tf"])
    assert tf.transforms[0].parent_frame_id == "world"
    assert tf.transforms[0].child_frame_id == "laser"


def test_scan_landmarks_map_views() -> None:
    s = schema_for("/scan")
    msg = scan(1)
    out = decode_protobuf(s.name, s.data, to_foxglove(msg)[0].data)
    assert len(out.ranges) == 361 and math.isnan(out.ranges[5])
    assert out.start_angle == pytest.approx(-math.pi / 2)
    assert out.end_angle == pytest.approx(math.pi / 2)
    lm_s = schema_for("/landmarks")
    lm = decode_protobuf(lm_s.name, lm_s.data, to_foxglove(landmarks(2))[0].data)
    assert lm.entities[0].frame_id == "laser" and len(lm.entities[0].spheres) == 3
    assert lm.entities[0].spheres[1].pose.position.x == pytest.approx(2.0)
    mp = decode_protobuf(lm_s.name, lm_s.data, to_foxglove(map_reply())[0].data)
    assert mp.entities[0].frame_id == "world" and len(mp.entities[0].cylinders) == 4
    h = to_foxglove(health("mapper"))
    assert [o.topic for o in h] == ["/health/mapper"]
    assert schema_for("/health/mapper").message_encoding == "json"
    assert b'"processing_ms":null' in h[0].data  # NaN is not valid JSON
    assert to_foxglove(odometry(3))[0].topic == "/odometry"
    with pytest.raises(KeyError):
        schema_for("/nope")


def test_ellipse_points_are_k_sigma() -> None:
    cov = np.array([[4.0, 0.0], [0.0, 1.0]])
    pts = ellipse_points(np.array([1.0, 2.0]), cov, k_sigma=2.0, n=64)
    d = pts - np.array([1.0, 2.0])
    assert np.allclose(d[0], d[-1])  # closed
    # Every point lies on the 2-sigma contour: Mahalanobis distance 2.
    maha = np.sqrt(np.einsum("ni,ij,nj->n", d, np.linalg.inv(cov), d))
    assert np.allclose(maha, 2.0)
    assert np.max(np.abs(d[:, 0])) == pytest.approx(4.0, rel=1e-3)


# --------------------------------------------------------------------------- file I/O


def _sample_stream(n: int) -> list[tuple[str, bytes]]:
    out = []
    for i in range(n):
        out.append((key_for("odometry", VID), encode(odometry(i))))
        out.append((key_for("pose", VID), encode(pose(i))))
        if i % 8 == 0:
            out.append((key_for("scan", VID), encode(scan(i))))
            out.append((key_for("landmarks", VID), encode(landmarks(i))))
            out.append((key_for("ground_truth", VID), encode(ground_truth(i))))
    out.append((key_for("map_update", VID), encode(map_reply())))
    out.append((key_for("health", VID, service="extractor"), encode(health())))
    return out


def test_round_trip_keeps_every_raw_payload_in_order(tmp_path: Path) -> None:
    path = tmp_path / "run.mcap"
    samples = _sample_stream(60)
    w = RecordingWriter(path, chunk_size_bytes=4096, metadata={"vehicle_id": VID})
    for i, (key, data) in enumerate(samples):
        assert w.write(key, data, 5_000_000_000 + i)
    assert not w.write("natnav/ute1/unknown", b"x", 1)
    assert not w.write("elsewhere", b"x", 1)
    w.write(key_for("pose", VID), b"\x00garbage", 9_000_000_000)  # kept raw, no view
    w.close()
    assert w.stats.unknown_key == 2 and w.stats.undecodable == 1

    rec = read_recording(path)
    assert rec.finished and not rec.damaged and rec.metadata["vehicle_id"] == VID
    raw = rec.raw()
    assert [(m.topic, m.data) for m in raw] == [*samples, (key_for("pose", VID), b"\x00garbage")]
    assert [m.log_time_ns for m in raw[:3]] == [5_000_000_000, 5_000_000_001, 5_000_000_002]
    first_pose = next(m for m in raw if m.metadata[ch.META_STREAM] == "pose")
    assert first_pose.publish_time_ns == pose(0).header.stamp_ns
    assert first_pose.metadata[ch.META_VEHICLE] == VID
    topics = {m.topic for m in rec.messages if not m.is_raw}
    assert {"/scan", "/pose", "/landmarks", "/map", "/ground_truth", "/tf",
            "/health/extractor", "/odometry"} <= topics

    # The official reader (summary, index) agrees and decodes the views from the file.
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None
        assert summary.statistics.message_count == len(rec.messages)
        poses = [(s, m) for s, c, m in reader.iter_messages(topics=["/pose"])]
    assert len(poses) == 60
    sch, msg = poses[-1]
    assert sch is not None
    got = decode_protobuf(sch.name, sch.data, msg.data)
    assert got.pose.position.x == pytest.approx(pose(59).x_m)


def test_cut_file_reads_up_to_its_last_complete_chunk(tmp_path: Path) -> None:
    buf = BytesIO()
    samples = _sample_stream(200)
    w = RecordingWriter(buf, chunk_size_bytes=2048)
    flushed_at: list[tuple[int, int]] = []  # (file size, messages written so far)
    for i, (key, data) in enumerate(samples):
        w.write(key, data, i)
        if i % 25 == 24:
            w.flush()
            flushed_at.append((len(buf.getvalue()), i + 1))
    data = buf.getvalue()  # never finished: what a killed recorder leaves
    rng = np.random.default_rng(1)
    cuts = sorted({*rng.integers(9, len(data), 40).tolist(), len(data)})
    prev = -1
    for cut in cuts:
        p = tmp_path / f"cut{cut}.mcap"
        p.write_bytes(data[:cut])
        rec = read_recording(p)
        assert not rec.finished and not rec.damaged
        raw = rec.raw()
        # A prefix of what was written, in order, never less than the last flush.
        assert [(m.topic, m.data) for m in raw] == samples[: len(raw)]
        at_least = max([n for size, n in flushed_at if size <= cut], default=0)
        assert len(raw) >= at_least
        assert len(raw) >= prev
        prev = len(raw)
    assert complete_prefix(data)[1] is False


def test_damaged_chunk_stops_reading_there(tmp_path: Path) -> None:
    buf = BytesIO()
    w = RecordingWriter(buf, chunk_size_bytes=1024, compression="none")
    samples = _sample_stream(40)
    for i, (key, data) in enumerate(samples):
        w.write(key, data, i)
    w.close()
    blob = bytearray(buf.getvalue())
    # Flip a byte in the payload of the third chunk record (opcode 0x06).
    chunks = []
    pos = 8
    while pos + 9 <= len(blob):
        opcode, length = struct.unpack_from("<BQ", blob, pos)
        if opcode == 0x06:
            chunks.append((pos + 9, length))
        pos += 9 + length
    start, length = chunks[2]
    blob[start + length - 10] ^= 0xFF
    p = tmp_path / "bad.mcap"
    p.write_bytes(bytes(blob))
    rec = read_recording(p)
    assert rec.damaged
    raw = rec.raw()
    assert 0 < len(raw) < len(samples)
    assert [(m.topic, m.data) for m in raw] == samples[: len(raw)]


# --------------------------------------------------------------------------- the process


class Publisher:
    """Publishes poses (and a scan every 8th) at ``rate_hz`` on a listening peer session."""

    def __init__(self, port: int, rate_hz: float = 100.0) -> None:
        self.session = open_session(listen=[f"tcp/127.0.0.1:{port}"], mode="peer")
        self.rate_hz = rate_hz
        self.sent = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        pose_key, scan_key = key_for("pose", VID), key_for("scan", VID)
        period = 1.0 / self.rate_hz
        nxt = time.monotonic()
        while not self._stop.is_set():
            self.session.put(pose_key, encode(pose(self.sent)))
            if self.sent % 8 == 0:
                self.session.put(scan_key, encode(scan(self.sent)))
            self.sent += 1
            nxt += period
            time.sleep(max(0.0, nxt - time.monotonic()))

    def __enter__(self) -> Publisher:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join(5.0)
        self.session.close()


def _pose_seqs(path: Path) -> list[int]:
    return [decode(m.data, Pose).header.seq for m in read_recording(path).raw()
            if m.metadata[ch.META_STREAM] == "pose"]


def test_recorder_killed_with_sigkill_leaves_a_readable_file(
    tmp_path: Path, free_port: Callable[[], int], stop_process: StopProcess
) -> None:
    port = free_port()
    out = tmp_path / "killed.mcap"
    with Publisher(port):
        proc = natnav(["record", "-o", str(out), "--connect", f"tcp/127.0.0.1:{port}",
                       "--set", "flush_period_s=0.25", "--set", "chunk_kib=8"])
        try:
            wait_line(proc, "recording")
            deadline = time.monotonic() + 20.0
            while time.monotonic() < deadline and len(_pose_seqs(out)) < 150:
                time.sleep(0.25)
            proc.send_signal(signal.SIGKILL)
            proc.wait(10)
        finally:
            stop_process(proc)
    assert proc.returncode == -signal.SIGKILL
    rec = read_recording(out)
    assert not rec.finished
    seqs = _pose_seqs(out)
    assert len(seqs) >= 150
    assert seqs == list(range(seqs[0], seqs[0] + len(seqs)))  # in order, none missing
    assert any(m.topic == "/pose" for m in rec.messages)  # the Foxglove views too


def test_recorder_stopped_with_sigint_finishes_the_file(
    tmp_path: Path, free_port: Callable[[], int], stop_process: StopProcess
) -> None:
    port = free_port()
    out = tmp_path / "run.mcap"
    with Publisher(port, rate_hz=50.0):
        proc = natnav(["record", "-o", str(out), "--connect", f"tcp/127.0.0.1:{port}",
                       "--streams", "pose,scan"])
        try:
            wait_line(proc, "recording")
            time.sleep(1.5)
        finally:
            stopped = stop_process(proc)
    assert stopped.returncode == 0, stopped.stderr
    assert "raw messages" in stopped.stdout
    rec = read_recording(out)
    assert rec.finished and not rec.damaged
    seqs = _pose_seqs(out)
    assert len(seqs) > 20 and seqs == list(range(seqs[0], seqs[0] + len(seqs)))
    streams = {m.metadata[ch.META_STREAM] for m in rec.raw()}
    assert streams == {"pose", "scan"}  # health of the recorder itself is not asked for


def test_recorder_splits_into_finished_files(
    tmp_path: Path, free_port: Callable[[], int], stop_process: StopProcess
) -> None:
    port = free_port()
    out = tmp_path / "long.mcap"
    with Publisher(port):
        proc = natnav(["record", "-o", str(out), "--connect", f"tcp/127.0.0.1:{port}",
                       "--streams", "pose", "--set", "split_minutes=0.02"])  # 1.2 s parts
        try:
            wait_line(proc, "recording")
            deadline = time.monotonic() + 20.0
            while time.monotonic() < deadline and not (tmp_path / "long-002.mcap").exists():
                time.sleep(0.1)
        finally:
            stopped = stop_process(proc)
    assert stopped.returncode == 0, stopped.stderr
    parts = [out, *sorted(tmp_path.glob("long-*.mcap"))]
    assert len(parts) >= 3
    assert "long-001.mcap" in stopped.stdout
    seqs: list[int] = []
    for i, p in enumerate(parts):
        rec = read_recording(p)
        assert rec.finished and rec.metadata["part"] == str(i)
        seqs += _pose_seqs(p)
    assert seqs == list(range(seqs[0], seqs[0] + len(seqs)))  # nothing lost between parts
