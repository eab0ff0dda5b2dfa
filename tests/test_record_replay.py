"""Replay: the schedule (pure) and ``natnav replay`` into a live subscriber."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from pathlib import Path

import pytest

from protocol.messages import encode
from protocol.streams import key_for
from services.recorder.mcapio import RecordingWriter, read_recording
from services.recorder.replay import plan
from services.runtime.session import open_session
from tests.conftest import StopProcess
from tests.test_record_helpers import (
    health,
    natnav,
    odometry,
    pose,
    run_to_end,
    scan,
    wait_line,
)

VID = "ute1"
T0_NS = 1_700_000_000_000_000_000
#: Spacing of the synthetic recording, ns (100 Hz).
STEP_NS = 10_000_000


def _write(path: Path, n: int = 120) -> list[tuple[str, bytes, int]]:
    """A recording of n odometry+pose pairs and a scan every 10th, 10 ms apart."""
    samples = []
    for i in range(n):
        t = T0_NS + i * STEP_NS
        samples.append((key_for("odometry", VID), encode(odometry(i)), t))
        samples.append((key_for("pose", VID), encode(pose(i)), t + 1))
        if i % 10 == 0:
            samples.append((key_for("scan", VID), encode(scan(i)), t + 2))
    samples.append((key_for("health", VID, service="extractor"), encode(health()), T0_NS + 5))
    w = RecordingWriter(path)
    for key, data, t in samples:
        w.write(key, data, t)
    w.close()
    return sorted(samples, key=lambda s: s[2])


def test_plan_orders_scales_skips_and_filters(tmp_path: Path) -> None:
    path = tmp_path / "r.mcap"
    samples = _write(path, 50)
    msgs = read_recording(path).messages
    items = plan(msgs)
    assert [(i.key, i.data) for i in items] == [(k, d) for k, d, _ in samples]
    assert items[0].offset_s == 0.0
    assert items[-1].offset_s == pytest.approx((samples[-1][2] - T0_NS) / 1e9)
    fast = plan(msgs, rate=4.0)
    assert fast[-1].offset_s == pytest.approx(items[-1].offset_s / 4.0)
    late = plan(msgs, start_s=0.2)
    assert all(i.offset_s >= 0 for i in late)
    assert len(late) == len([s for s in samples if s[2] >= T0_NS + 200_000_000])
    only = plan(msgs, streams=["scan", "odometry"])
    assert {i.stream for i in only} == {"scan", "odometry"}
    moved = plan(msgs, vehicle_id="bench2")
    assert {i.key for i in moved} >= {"natnav/bench2/pose", "natnav/bench2/health/extractor"}
    with pytest.raises(ValueError):
        plan(msgs, rate=0.0)
    with pytest.raises(ValueError):
        plan(msgs, start_s=-1.0)


class Sink:
    """A listening peer session subscribed to natnav/<vid>/** recording arrivals."""

    def __init__(self, port: int, vid: str = VID) -> None:
        self.session = open_session(listen=[f"tcp/127.0.0.1:{port}"], mode="peer")
        self._lock = threading.Lock()
        self.got: list[tuple[str, bytes, float]] = []
        for name in ("odometry", "pose", "scan"):
            self.session.declare_subscriber(key_for(name, vid), self._on)
        self.session.declare_subscriber(key_for("health", vid, service="extractor"), self._on)

    def _on(self, sample: object) -> None:
        with self._lock:
            self.got.append((str(sample.key_expr), sample.payload.to_bytes(),  # type: ignore[attr-defined]
                             time.monotonic()))

    def snapshot(self) -> list[tuple[str, bytes, float]]:
        with self._lock:
            return list(self.got)

    def close(self) -> None:
        self.session.close()


def test_replay_delivers_every_message_in_order_with_timing(
    tmp_path: Path, free_port: Callable[[], int]
) -> None:
    path = tmp_path / "r.mcap"
    samples = _write(path, 120)  # 1.19 s of data
    port = free_port()
    sink = Sink(port)
    try:
        proc = natnav(["replay", str(path), "--rate", "2", "--connect", f"tcp/127.0.0.1:{port}"])
        rc, out, err = run_to_end(proc)
        time.sleep(0.3)
        got = sink.snapshot()
    finally:
        sink.close()
    assert rc == 0, err
    assert f"published {len(samples)} messages" in out
    # Per key, every payload arrives once and in order (Zenoh orders per key).
    for key in {k for k, _, _ in samples}:
        assert [d for k, d, _ in got if k == key] == [d for k, d, _ in samples if k == key]
    # Paced at rate 2 (not dumped at once): the span is about half the recorded one.
    span = got[-1][2] - got[0][2]
    recorded = (samples[-1][2] - samples[0][2]) / 1e9
    assert span > 0.5 * recorded / 2


def test_replay_start_and_streams_and_loop(
    tmp_path: Path, free_port: Callable[[], int], stop_process: StopProcess
) -> None:
    path = tmp_path / "r.mcap"
    samples = _write(path, 100)
    port = free_port()
    sink = Sink(port)
    try:
        proc = natnav(["replay", str(path), "--rate", "5", "--start", "0.5", "--loop",
                       "--streams", "pose", "--set", "loop_gap_s=0.1",
                       "--connect", f"tcp/127.0.0.1:{port}"])
        try:
            wait_line(proc, "publishing")
            expected = [d for k, d, t in samples
                        if k == key_for("pose", VID) and t >= T0_NS + 500_000_000]
            deadline = time.monotonic() + 20.0
            while time.monotonic() < deadline and len(sink.snapshot()) < 2 * len(expected) + 3:
                time.sleep(0.05)
        finally:
            stopped = stop_process(proc)
        got = sink.snapshot()
    finally:
        sink.close()
    assert stopped.returncode == 0, stopped.stderr
    assert {k for k, _, _ in got} == {key_for("pose", VID)}
    data = [d for _, d, _ in got]
    assert data[: len(expected)] == expected  # first pass: from 0.5 s on
    assert data[len(expected): 2 * len(expected)] == expected  # second pass, same again
    assert "pass(es)" in stopped.stdout


def test_replay_rejects_missing_file_and_bad_rate(tmp_path: Path) -> None:
    rc, _, err = run_to_end(natnav(["replay", str(tmp_path / "none.mcap")]))
    assert rc == 2 and "no such file" in err
    path = tmp_path / "r.mcap"
    _write(path, 5)
    rc, _, err = run_to_end(natnav(["replay", str(path), "--rate", "0"]))
    assert rc == 2 and "rate" in err
