"""hw_sim transports: every sink round-trips what it was given, in order, all counted."""

from __future__ import annotations

import dataclasses
import threading
import time
import uuid
from collections.abc import Callable

import can
import numpy as np
import pytest
import serial
from can.interfaces.slcan import slcanBus

from hw_sim.clock import ClockMode, Pacer
from hw_sim.player import play
from hw_sim.scenario import load_scenario
from hw_sim.schedule import Stream, merge, sample_times_ns
from hw_sim.sim import Run, simulate
from hw_sim.transports.can_bus import PythonCanSink
from hw_sim.transports.factory import open_can_sink, open_laser_sink
from hw_sim.transports.laser_link import PtyLaserSink, UdpLaserSink
from hw_sim.transports.lawicel import LawicelDevice, decode_frame, encode_frame
from hw_sim.transports.slcan import SlcanAdapter
from protocol.lms import LmsStreamParser, decode_datagram, encode_measured_values
from protocol.messages import GroundTruth, decode


@pytest.fixture(scope="module")
def short_run() -> Run:
    """5 s of the paper trial: 402 CAN frames, 26 scans, 26 fixes."""
    return simulate(dataclasses.replace(load_scenario("paper_trial"), duration_s=5.0))


def _frames(run: Run) -> list[tuple[int, bytes]]:
    return [(int(i), d.tobytes()) for i, d in zip(run.can_id, run.can_data, strict=True)]


# --------------------------------------------------------------------------- Lawicel core


def test_lawicel_commands_python_can_sends() -> None:
    dev = LawicelDevice()
    assert dev.handle(b"C") == b"\r"  # python-can closes first
    assert dev.handle(b"S6") == b"\r" and dev.bitrate == 500_000
    assert dev.handle(b"") == b"\r"  # empty data-bitrate command
    assert dev.handle(b"O") == b"\r" and dev.is_open
    assert dev.handle(b"O") == b"\r" and dev.is_open  # opened twice by python-can
    assert dev.handle(b"S4") == b"\a"  # no bitrate change while open
    assert dev.handle(b"V") == b"V1013\r"
    assert dev.handle(b"N").startswith(b"N") and dev.handle(b"F") == b"F00\r"
    assert dev.handle(b"t1232ABCD") == b"z\r"
    assert dev.host_frames == [(0x123, b"\xab\xcd", False)]
    assert dev.handle(b"C") == b"\r" and not dev.is_open
    assert dev.handle(b"t1232ABCD") == b"\a"
    assert dev.handle(b"Q") == b"\a" and dev.errors == 3


def test_lawicel_frame_codec() -> None:
    assert encode_frame(0x110, bytes([1, 2, 0xFF])) == b"t1103" + b"0102FF" + b"\r"
    assert encode_frame(0x1ABCDEF, b"", extended=True) == b"T01ABCDEF0\r"
    assert decode_frame(b"t12020A0B\r") == (0x120, b"\x0a\x0b", False)
    with pytest.raises(ValueError):
        encode_frame(0x800, b"")
    with pytest.raises(ValueError):
        decode_frame(b"t1203AA\r")


# --------------------------------------------------------------------------- CAN round trips


def _collect(bus: can.BusABC, n: int, out: list[can.Message], timeout_s: float = 10.0) -> None:
    deadline = time.monotonic() + timeout_s
    while len(out) < n and time.monotonic() < deadline:
        m = bus.recv(0.2)
        if m is not None:
            out.append(m)


def test_virtual_bus_round_trip(short_run: Run) -> None:
    channel = f"hw_sim_test_{uuid.uuid4().hex}"
    rx = can.Bus(interface="virtual", channel=channel)
    sink = PythonCanSink("virtual", channel)
    try:
        stats = play(short_run, Pacer(ClockMode.parse("fast")), can=sink)
        got: list[can.Message] = []
        _collect(rx, len(short_run.can_id), got, 5.0)
    finally:
        sink.close()
        rx.shutdown()
    assert stats.can_frames == sink.stats.sent == len(short_run.can_id) == 402
    assert [(m.arbitration_id, bytes(m.data)) for m in got] == _frames(short_run)


def test_slcan_pty_round_trip_with_python_can(short_run: Run) -> None:
    adapter = open_can_sink("slcan")
    assert isinstance(adapter, SlcanAdapter)
    rx = can.Bus(interface="slcan", channel=adapter.channel, bitrate=500_000, sleep_after_open=0)
    assert isinstance(rx, slcanBus)
    try:
        assert adapter.wait_open(2.0)
        got: list[can.Message] = []
        reader = threading.Thread(target=_collect, args=(rx, len(short_run.can_id), got))
        reader.start()
        stats = play(short_run, Pacer(ClockMode.parse("fast")), can=adapter)
        reader.join(15.0)
        assert rx.get_version(2.0) == (10, 13)
    finally:
        rx.shutdown()
        adapter.close()
    assert adapter.stats.dropped == 0
    assert stats.can_frames == adapter.stats.sent == len(short_run.can_id)
    assert [(m.arbitration_id, bytes(m.data)) for m in got] == _frames(short_run)


def test_slcan_drops_frames_while_the_channel_is_closed() -> None:
    adapter = SlcanAdapter()
    try:
        assert not adapter.send(0x110, bytes(8))
        assert adapter.stats.dropped == 1 and adapter.stats.sent == 0
    finally:
        adapter.close()


# --------------------------------------------------------------------------- laser round trips


def test_udp_laser_round_trip(short_run: Run, free_port: Callable[[], int]) -> None:
    import socket

    port = free_port()
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", port))
    rx.settimeout(2.0)
    rx.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
    sink = open_laser_sink(f"udp:{port}")
    assert isinstance(sink, UdpLaserSink)
    try:
        stats = play(short_run, Pacer(ClockMode.parse("fast")), laser=sink)
        words = [decode_datagram(rx.recv(4096)).words for _ in range(stats.scans)]
    finally:
        sink.close()
        rx.close()
    assert stats.scans == sink.stats.sent == len(short_run.scan_t_s) == 26
    np.testing.assert_array_equal(np.stack(words), short_run.range_words)


def test_serial_pty_laser_round_trip(short_run: Run) -> None:
    sink = PtyLaserSink()
    port = serial.Serial(sink.path, baudrate=500_000, timeout=0.2)
    parser = LmsStreamParser()
    telegrams: list[np.ndarray] = []

    def read() -> None:
        deadline = time.monotonic() + 10.0
        while len(telegrams) < len(short_run.scan_t_s) and time.monotonic() < deadline:
            telegrams.extend(t.words for t in parser.feed(port.read(4096)))

    reader = threading.Thread(target=read)
    reader.start()
    try:
        stats = play(short_run, Pacer(ClockMode.parse("fast")), laser=sink)
        reader.join(12.0)
    finally:
        port.close()
        sink.close()
    assert stats.scans == sink.stats.sent == len(telegrams) == 26
    assert parser.stats.garbage_bytes == 0 and parser.stats.crc_errors == 0
    np.testing.assert_array_equal(np.stack(telegrams), short_run.range_words)


def test_pty_without_a_reader_drops_without_stalling_then_recovers(short_run: Run) -> None:
    sink = PtyLaserSink(write_timeout_s=0.3)
    telegram = encode_measured_values(short_run.range_words[0])
    try:
        t0 = time.monotonic()
        for _ in range(400):  # far more than a pty buffer holds
            sink.send(telegram)
        elapsed = time.monotonic() - t0
        assert sink.stats.dropped > 0 and sink.stats.sent + sink.stats.dropped == 400
        assert elapsed < 3.0  # one 0.3 s wait, not one per dropped telegram
        port = serial.Serial(sink.path, timeout=0.2)
        try:
            while port.read(65536):
                pass  # drain what the pty held
            parser = LmsStreamParser()
            assert sink.send(telegram)
            got = parser.feed(port.read(4096))
            assert len(got) == 1 and np.array_equal(got[0].words, short_run.range_words[0])
        finally:
            port.close()
    finally:
        sink.close()


# --------------------------------------------------------------------------- ground truth


def test_ground_truth_over_zenoh(short_run: Run, free_port: Callable[[], int]) -> None:
    from hw_sim.transports.zenoh_truth import ZenohTruthSink
    from services.runtime.session import open_session

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    got: list[GroundTruth] = []
    with open_session(listen=[endpoint]) as sub_session:
        sink = ZenohTruthSink("simtest", connect=[endpoint])
        try:
            sub = sub_session.declare_subscriber(
                sink.key, lambda s: got.append(decode(bytes(s.payload), GroundTruth)))
            time.sleep(0.5)  # let the peers meet and the subscription propagate
            stats = play(short_run, Pacer(ClockMode.parse("fast")), truth=sink, stamp_base_ns=10**18)
            deadline = time.monotonic() + 5.0
            while len(got) < stats.fixes and time.monotonic() < deadline:
                time.sleep(0.05)
            sub.undeclare()
        finally:
            sink.close()
    assert stats.fixes == sink.stats.sent == len(got) == 26
    assert [m.header.seq for m in got] == list(range(26))
    np.testing.assert_allclose([[m.x_m, m.y_m] for m in got], short_run.gps_xy_m)
    assert [m.header.stamp_ns for m in got] == (10**18 + short_run.gps_t_ns).tolist()


# --------------------------------------------------------------------------- clocks


def test_schedule_is_merged_by_time_then_stream() -> None:
    can_t = np.repeat(sample_times_ns(40.0, 1.0), 2)
    sched = merge(can_t, sample_times_ns(5.0, 1.0), sample_times_ns(5.0, 1.0))
    assert len(sched) == 82 + 6 + 6
    assert (np.diff(sched.t_ns) >= 0).all()
    assert sched.stream[:4].tolist() == [Stream.CAN, Stream.CAN, Stream.SCAN, Stream.GPS]
    assert sched.count(Stream.CAN) == 82


def test_pacer_with_a_fake_clock() -> None:
    now = [0]

    def sleep(s: float) -> None:
        now[0] += int(s * 1e9)

    p = Pacer(ClockMode.parse("scaled:4"), now_ns=lambda: now[0], sleep=sleep)
    p.start(0)
    assert p.wait_until(2_000_000_000)
    assert now[0] == 500_000_000
    with pytest.raises(ValueError, match="scaled:N"):
        ClockMode.parse("scaled:0")
    with pytest.raises(ValueError):
        ClockMode.parse("slow")


@pytest.mark.parametrize(("clock", "expected_s"), [("realtime", 2.0), ("scaled:4", 0.5)])
def test_pacing_accuracy(clock: str, expected_s: float) -> None:
    run = simulate(dataclasses.replace(load_scenario("paper_trial"), duration_s=2.0))
    stats = play(run, Pacer(ClockMode.parse(clock)))
    assert stats.sim_s == pytest.approx(2.0)
    assert expected_s * 0.95 <= stats.wall_s <= expected_s * 1.10
    assert stats.events == len(run.can_id) + len(run.scan_t_s) + len(run.gps_t_s)


def test_stop_event_ends_play_early(short_run: Run) -> None:
    stop = threading.Event()
    timer = threading.Timer(0.3, stop.set)
    timer.start()
    stats = play(short_run, Pacer(ClockMode.parse("realtime"), stop=stop))
    timer.join()
    assert stats.stopped and 0 < stats.events < 402 + 52
