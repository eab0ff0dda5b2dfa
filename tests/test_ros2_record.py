"""rosbag2-compatible recordings (``natnav record --ros2``, services/recorder/ros2bag.py):
rosbags opens the file as a rosbag2 and deserializes every message; natnav's own reader
(report, replay) still gets every raw sample; and a recording made during a short
``natnav demo`` has, per ROS 2 topic, as many messages as natnav recorded."""

from __future__ import annotations

import json
import re
import subprocess
import sys
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
from rosbags.highlevel import AnyReader
from rosbags.rosbag2 import Reader
from rosbags.typesys import Stores, get_typestore

from protocol.messages import Header, Health, Landmarks, LaserScan, Odometry, Pose, encode
from protocol.paths import INSTALL_ROOT
from protocol.streams import key_for
from services.recorder.channels import match_key
from services.recorder.mcapio import RecordingWriter, read_recording
from services.recorder.report import extract
from services.ros2.presentation import twist_model_for
from tests.conftest import StopProcess
from tests.test_stack import DEMO_TIMEOUT_S, DemoProcess

NS = 1_000_000_000
VID = "ute1"
#: The ROS 2 topics of each natnav stream in a recording.
TOPICS = {"pose": ("/natnav/pose", "/tf"), "scan": ("/natnav/scan",),
          "odometry": ("/natnav/odometry",), "landmarks": ("/natnav/landmarks",),
          "health": ("/diagnostics",)}


def samples(n: int) -> list[tuple[str, bytes]]:
    f4 = np.float32
    out: list[tuple[str, bytes]] = []
    for k in range(n):
        h = Header((100 + k) * NS // 10, k, "t")
        out.append((key_for("odometry", VID), encode(Odometry(h, 2.0, 0.1))))
        out.append((key_for("pose", VID), encode(Pose(h, float(k), 1.0, 0.2, np.eye(3) * 0.01))))
        if k % 4 == 0:
            out.append((key_for("scan", VID), encode(LaserScan(
                h, -1.57, 0.0087, 80.0, np.full(361, 5.0, f4), np.zeros(361, np.uint8)))))
            m = 3
            out.append((key_for("landmarks", VID), encode(Landmarks(
                h, k, np.ones(m, f4), np.ones(m, f4), np.ones(m, f4), np.ones(m, f4),
                np.tile(np.eye(2, dtype=f4) * 0.01, (m, 1, 1)), np.ones(m, f4), np.ones(m, f4),
                np.zeros(m, np.int32), np.ones(m, np.int32), np.zeros(m, np.uint8)))))
        if k % 10 == 0:
            out.append((key_for("health", VID, service="localizer"),
                        encode(Health(h, "localizer", "i", counts={"poses_out": k}))))
    out.append((key_for("pose", VID), b"not msgpack"))  # undecodable: raw only
    return out


def rosbag_counts(path: Path) -> tuple[Counter[str], int]:
    """Messages per topic as rosbags reads them, every one deserialized; and the
    number of raw natnav samples it unwrapped."""
    counts: Counter[str] = Counter()
    raw = 0
    with AnyReader([path], default_typestore=get_typestore(Stores.ROS2_JAZZY)) as reader:
        for conn, _t, data in reader.messages():
            msg = reader.deserialize(data, conn.msgtype)
            counts[conn.topic] += 1
            if conn.msgtype == "natnav_msgs/msg/RawSample":
                raw += 1
                assert msg.key == conn.topic.removeprefix("/natnav_raw/")
            else:
                assert conn.msgtype.split("/")[0] in (
                    "geometry_msgs", "tf2_msgs", "sensor_msgs", "visualization_msgs",
                    "diagnostic_msgs")
    return counts, raw


def test_ros2_recording_is_a_rosbag2_and_natnavs_reader_still_works(tmp_path: Path) -> None:
    path = tmp_path / "run.mcap"
    data = samples(40)
    w = RecordingWriter(path, foxglove=False, ros2=True, twist_model=twist_model_for("acfr_ute"))
    for i, (key, payload) in enumerate(data):
        w.write(key, payload, 10**18 + i * 1000)
    w.flush()
    w.close()
    # rosbags' rosbag2 reader: profile, schemas, QoS and the rosbag2 metadata record
    with Reader(path) as r:
        conns = {c.topic: c for c in r.connections}
        assert conns["/natnav/pose"].msgtype == "geometry_msgs/msg/PoseWithCovarianceStamped"
        assert conns["/natnav/pose"].ext.serialization_format == "cdr"
        assert conns["/natnav/pose"].ext.offered_qos_profiles[0].depth == 10
        assert r.message_count == sum(c.msgcount for c in r.connections)
    counts, raw = rosbag_counts(path)
    by_stream = Counter(match_key(key).stream.name for key, _ in data)  # type: ignore[union-attr]
    # every natnav sample once as a raw sample, every decodable one on its topics
    assert raw == len(data)
    assert counts["/natnav/pose"] == counts["/tf"] == by_stream["pose"] - 1  # one undecodable
    assert counts["/natnav/scan"] == counts["/natnav/landmarks"] == 10
    assert counts["/natnav/odometry"] == by_stream["odometry"] == 40
    assert counts["/diagnostics"] == 4
    # rosbag2's MCAP storage needs a schema and the type hash on every channel
    from mcap.reader import make_reader
    with path.open("rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    for c in summary.channels.values():
        assert c.schema_id in summary.schemas and c.message_encoding == "cdr"
        assert summary.schemas[c.schema_id].encoding == "ros2msg"
        assert c.metadata["topic_type_hash"].startswith("RIHS01_")
        assert json.loads(c.metadata["offered_qos_profiles"])[0]["reliability"] == "reliable"
    pose_ch = next(c for c in summary.channels.values() if c.topic == "/natnav/pose")
    assert pose_ch.metadata["topic_type_hash"].startswith("RIHS01_26432f98")
    # the file has the serialized rosbag2 metadata (version 9), counts included
    meta = json.loads(next(m for m in _metadata(path) if m[0] == "rosbag2")[1]
                      ["serialized_metadata"])
    assert meta["version"] == 9 and meta["ros_distro"] == "jazzy"
    assert sum(t["message_count"] for t in meta["topics_with_message_count"]) == sum(
        counts.values()) == meta["message_count"]
    # natnav's reader unwraps the raw samples: the same bytes under the same keys
    rec = read_recording(path)
    assert rec.finished and not rec.damaged
    assert [(m.topic, m.data) for m in rec.raw()] == data
    run = extract(rec.raw())
    assert len(run.track.stamp_ns) == 40 and run.undecodable == 1


def _metadata(path: Path) -> list[tuple[str, dict[str, str]]]:
    from mcap.reader import make_reader
    with path.open("rb") as f:
        return [(m.name, dict(m.metadata)) for m in make_reader(f).iter_metadata()]


@pytest.mark.slow
def test_rosbags_reads_a_recording_made_during_a_short_demo(
    tmp_path: Path, stop_process: StopProcess
) -> None:
    demo = DemoProcess(["--duration", "8", "--out", str(tmp_path / "demo"), "--json",
                        "--no-figures"], stop_process)
    rec_path = tmp_path / "live.mcap"
    try:
        demo.wait_line(r"phase localization: services alive", DEMO_TIMEOUT_S)
        assert demo.port is not None
        proc = subprocess.run(
            [sys.executable, "-m", "services.cli", "record", "--ros2", "-o", str(rec_path),
             "--connect", f"tcp/127.0.0.1:{demo.port}", "--zenoh-config", "client",
             "--duration", "8"], cwd=INSTALL_ROOT, capture_output=True, text=True, timeout=120)
        demo.finish()
    finally:
        demo.kill()
    assert proc.returncode == 0, proc.stderr
    # natnav's own count: the recorder's summary line, per stream
    m = re.search(r"(\d+) raw messages \(([^)]*)\)", proc.stdout)
    assert m, proc.stdout
    natnav = {k: int(v) for k, v in (p.rsplit(" ", 1) for p in m.group(2).split(", "))}
    assert natnav["pose"] > 50 and natnav["scan"] > 5 and natnav["landmarks"] > 5
    counts, raw = rosbag_counts(rec_path)
    assert raw == int(m.group(1)) == sum(natnav.values())
    for stream, topics in TOPICS.items():
        for topic in topics:
            assert counts[topic] == natnav[stream], (topic, counts[topic], natnav[stream])
    # and natnav report keeps working on the same file
    out = tmp_path / "report"
    rep = subprocess.run([sys.executable, "-m", "services.cli", "report", str(rec_path), "-o",
                          str(out)], cwd=INSTALL_ROOT, capture_output=True, text=True, timeout=300)
    assert rep.returncode == 0, rep.stderr
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics and (out / "metrics.md").is_file()
