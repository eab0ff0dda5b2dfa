"""Gateway links: slcan on a pty, serial pty, UDP, python-can virtual; reconnection."""

from __future__ import annotations

import socket
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import can
import numpy as np
import pytest

from protocol.can import CanPacker
from protocol.lms import encode_measured_values
from services.gateway.backoff import Backoff
from services.gateway.links import CanFrame, CanLink, SerialLink, UdpLink
from tests.test_gateway_helpers import PtyPort, slcan_line, wait_until

FILTERS = [{"can_id": 0x110, "can_mask": 0x7FF, "extended": False},
           {"can_id": 0x120, "can_mask": 0x7FF, "extended": False}]


def _fast() -> Backoff:
    return Backoff(initial_s=0.02, max_s=0.2)


class _Sink:
    """Collects the first argument of each call (a frame, a chunk, a datagram)."""

    def __init__(self) -> None:
        self.items: list[Any] = []
        self.lock = threading.Lock()

    def __call__(self, item: Any, *_: Any) -> None:
        with self.lock:
            self.items.append(item)

    def nbytes(self) -> int:
        with self.lock:
            return sum(len(c) for c in self.items)

    def __len__(self) -> int:
        with self.lock:
            return len(self.items)


def test_backoff_grows_caps_and_resets() -> None:
    b = Backoff(initial_s=0.1, max_s=1.0, factor=2.0)
    assert [b.next_delay_s() for _ in range(6)] == [0.1, 0.2, 0.4, 0.8, 1.0, 1.0]
    for _ in range(5000):  # no overflow however long the outage
        assert b.next_delay_s() == 1.0
    b.reset()
    assert b.next_delay_s() == 0.1 and b.failures == 1
    with pytest.raises(ValueError):
        Backoff(initial_s=1.0, max_s=0.5)


def test_slcan_pty_frames_filters_and_reconnect(tmp_path: Path) -> None:
    port = PtyPort(tmp_path / "slcan0")
    sink = _Sink()
    link = CanLink(interface="slcan", channel=str(port.path), bitrate=500000,
                   can_filters=FILTERS, on_frame=sink, backoff=_fast(), timestamps="host",
                   bus_kwargs={"sleep_after_open": 0.0})
    packer = CanPacker()
    try:
        link.start()
        assert wait_until(lambda: link.status.up)
        i, d = packer.encode_steering(2022)
        port.write(slcan_line(i, d) + slcan_line(0x321, b"\x01\x02") + b"tXYZ\r")
        assert wait_until(lambda: len(sink) >= 1)
        assert wait_until(lambda: link.bad_lines == 1)
        frame = sink.items[0]
        assert isinstance(frame, CanFrame)
        assert (frame.arbitration_id, frame.data, frame.hw_stamp_ns) == (i, d, None)
        assert frame.rx_stamp_ns > 0
        # The device disappears: the link goes down and keeps retrying ...
        port.vanish()
        assert wait_until(lambda: not link.status.up)
        assert wait_until(lambda: link.status.failures >= 3)
        assert link.status.down_since_ns > 0 and link.status.last_error
        # ... and comes back: the link reopens it and frames flow again.
        port.reappear()
        assert wait_until(lambda: link.status.up and link.status.reconnects == 1)
        port.write(slcan_line(*packer.encode_steering(2023)))
        assert wait_until(lambda: len(sink) == 2)
        assert len(sink) == 2  # the 0x321 frame never passed the filter
    finally:
        link.stop()
        port.close()
    assert not link.status.up


def test_virtual_bus_in_process() -> None:
    sink = _Sink()
    link = CanLink(interface="virtual", channel="gw-test-virtual", bitrate=500000,
                   can_filters=FILTERS, on_frame=sink, backoff=_fast(), timestamps="host")
    link.start()
    try:
        assert wait_until(lambda: link.status.up)
        with can.Bus(interface="virtual", channel="gw-test-virtual") as tx:
            i, d = CanPacker().encode_wheel_encoder(5, 5)
            tx.send(can.Message(arbitration_id=i, data=d, is_extended_id=False))
            tx.send(can.Message(arbitration_id=0x7FF, data=d, is_extended_id=False))
            tx.send(can.Message(arbitration_id=0x110, data=d, is_extended_id=True))
            assert wait_until(lambda: len(sink) >= 1)
    finally:
        link.stop()
    assert [f.arbitration_id for f in sink.items] == [0x110]


def test_callback_errors_are_counted_not_fatal() -> None:
    calls: list[int] = []

    def bad(frame: CanFrame) -> None:
        calls.append(1)
        raise RuntimeError("boom")

    link = CanLink(interface="virtual", channel="gw-test-cb", bitrate=500000,
                   can_filters=FILTERS, on_frame=bad, backoff=_fast(), timestamps="host")
    link.start()
    try:
        assert wait_until(lambda: link.status.up)
        with can.Bus(interface="virtual", channel="gw-test-cb") as tx:
            for _ in range(3):
                tx.send(can.Message(arbitration_id=0x120, data=bytes(8), is_extended_id=False))
            assert wait_until(lambda: link.status.callback_errors == 3)
        assert link.status.up and "boom" in link.status.last_error
    finally:
        link.stop()


def test_serial_pty_chunks_and_truncation_on_vanish(tmp_path: Path) -> None:
    port = PtyPort(tmp_path / "lms0")
    sink = _Sink()
    downs: list[int] = []
    link = SerialLink(port=str(port.path), baud=38400, on_chunk=sink,
                      on_down=lambda: downs.append(1), backoff=_fast())
    tel = encode_measured_values(np.arange(361, dtype=np.uint16))
    try:
        link.start()
        assert wait_until(lambda: link.status.up)
        port.write(tel)
        assert wait_until(lambda: sink.nbytes() == len(tel))
        got = b"".join(sink.items)
        assert got == tel
        port.vanish()
        assert wait_until(lambda: downs == [1])
        port.reappear()
        assert wait_until(lambda: link.status.up and link.status.reconnects == 1)
        port.write(tel)
        assert wait_until(lambda: sink.nbytes() == 2 * len(tel))
    finally:
        link.stop()
        port.close()


def test_udp_datagrams_and_bind_failure_retry(free_port: Callable[[], int]) -> None:
    port = free_port()
    blocker = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    blocker.bind(("127.0.0.1", port))  # the port is taken: the link must retry
    sink = _Sink()
    link = UdpLink(host="127.0.0.1", port=port, on_datagram=sink, backoff=_fast())
    try:
        link.start()
        assert wait_until(lambda: link.status.failures >= 2)
        assert not link.status.up and "Errno" in link.status.last_error
        blocker.close()
        assert wait_until(lambda: link.status.up)
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as tx:
            for k in range(3):
                tx.sendto(bytes([k]) * 10, ("127.0.0.1", port))
            assert wait_until(lambda: len(sink) == 3)
        assert [c[0] for c in sink.items] == [0, 1, 2]
        assert link.status.reconnects == 0  # first successful open
    finally:
        link.stop()
        blocker.close()


def test_bus_off_error_frame_reopens_the_bus() -> None:
    # No filters here: on virtual/slcan python-can filters in software and would hide
    # error frames; on socketcan the kernel delivers them beside the id filters.
    sink = _Sink()
    link = CanLink(interface="virtual", channel="gw-test-busoff", bitrate=500000,
                   can_filters=[], on_frame=sink, backoff=_fast(), timestamps="host")
    link.start()
    try:
        assert wait_until(lambda: link.status.up)
        with can.Bus(interface="virtual", channel="gw-test-busoff") as tx:
            tx.send(can.Message(arbitration_id=0x004, is_error_frame=True, data=bytes(8)))
            assert wait_until(lambda: link.error_frames == 1)
            assert link.status.reconnects == 0  # controller problem: counted only
            tx.send(can.Message(arbitration_id=0x040, is_error_frame=True, data=bytes(8)))
            assert wait_until(lambda: link.status.reconnects == 1 and link.status.up)
        assert link.bus_off == 1 and "bus-off" in link.status.last_error
        assert len(sink) == 0
    finally:
        link.stop()


def test_slcan_garbage_never_kills_the_link(tmp_path: Path) -> None:
    port = PtyPort(tmp_path / "slcan0")
    sink = _Sink()
    link = CanLink(interface="slcan", channel=str(port.path), bitrate=500000,
                   can_filters=FILTERS, on_frame=sink, backoff=_fast(), timestamps="host",
                   bus_kwargs={"sleep_after_open": 0.0})
    rng = np.random.default_rng(11)
    try:
        link.start()
        assert wait_until(lambda: link.status.up)
        junk = rng.integers(0, 256, 4000).astype(np.uint8)
        junk[::40] = ord("\r")
        junk[1::40] = ord("t")  # many lines that start like a frame
        junk[5::80] = ord("T")
        port.write(junk.tobytes() + b"\r")
        i, d = CanPacker().encode_steering(2022)
        port.write(slcan_line(i, d))
        assert wait_until(lambda: any(getattr(f, "data", None) == d for f in sink.items))
        assert link.status.up and link.status.reconnects == 0
        assert link.bad_lines > 10
    finally:
        link.stop()
        port.close()


def test_slcan_adapter_timestamps_are_turned_on_and_read() -> None:
    """The gateway's slcan bus sends Z1 with the channel closed (as the Lawicel protocol
    wants) and reads the adapter's millisecond stamps; hw_sim's adapter serves the
    simulated time of each frame."""
    from hw_sim.transports.slcan import SlcanAdapter

    adapter = SlcanAdapter()
    sink = _Sink()
    link = CanLink(interface="slcan", channel=adapter.channel, bitrate=500000,
                   can_filters=FILTERS, on_frame=sink, backoff=_fast(), timestamps="adapter",
                   bus_kwargs={"sleep_after_open": 0.0})
    packer = CanPacker()
    try:
        link.start()
        assert adapter.wait_open(5.0) and wait_until(lambda: adapter.device.timestamps)
        assert adapter.is_open  # reopened after Z1
        for k, t_ns in enumerate((1_234_567_890, 59_999_999_999, 61_000_400_000)):
            assert adapter.send(*packer.encode_wheel_encoder(k, 1), t_ns=t_ns)
        assert wait_until(lambda: len(sink) == 3)
        got = [f.device_ns for f in sink.items]
        assert got == [1_234_000_000, 59_999_000_000, 1_000_000_000]  # ms, modulo 60 s
        assert all(f.hw_stamp_ns is None and f.rx_stamp_ns > 0 for f in sink.items)
    finally:
        link.stop()
        adapter.close()


def test_an_overlong_slcan_line_is_cut_without_stalling(tmp_path: Path) -> None:
    """20 kB without a CR (noise, another device on the tty) is cut at the Lawicel
    maximum, counted once, and the frames behind it come at once ([5/8] item 5)."""
    port = PtyPort(tmp_path / "slcan0")
    sink = _Sink()
    link = CanLink(interface="slcan", channel=str(port.path), bitrate=500000,
                   can_filters=[], on_frame=sink, backoff=_fast(), timestamps="host",
                   bus_kwargs={"sleep_after_open": 0.0})
    packer = CanPacker()
    try:
        link.start()
        assert wait_until(lambda: link.status.up)
        i, d = packer.encode_steering(2022)
        port.write(b"t1" + b"7" * 20_000)  # a line that never ends ...
        port.write(b"\r" + slcan_line(i, d))  # ... until here
        assert wait_until(lambda: len(sink) >= 1, 5.0)
        assert link.overlong_lines == 1 and link.status.up and link.status.reconnects == 0
        assert sink.items[0].data == d
        # the bus reads the tty in chunks through the bounded splitter (python-can's own
        # reader takes one byte per call: 250 ms for such a line; bench/faults.py times it)
        assert link._bus.splitter.pending == 0
    finally:
        link.stop()
        port.close()


def test_slcan_line_splitter_bounds_its_buffer() -> None:
    from protocol.can.slcan import MAX_LINE_CHARS, LineSplitter

    s = LineSplitter()
    good = slcan_line(0x123, bytes(range(8)))
    assert s.feed(good) == [good.decode()]
    # a long run is cut as soon as it passes the maximum, and stays cut to its end
    for _ in range(100):
        assert s.feed(b"x" * 997) == []
        assert s.pending <= MAX_LINE_CHARS
    assert s.overlong == 1
    assert s.feed(b"x\r" + good + b"\a") == [good.decode(), "\a"]
    assert s.overlong == 1 and s.skipped_bytes == 99_700 + 2
    # a long line that ends within one read: one cut as well
    assert s.feed(b"t" * 40 + b"\r" + good) == [good.decode()]
    assert s.overlong == 2
    # the longest Lawicel line passes
    longest = b"T" + b"1" * 8 + b"8" + b"A" * 16 + b"FFFF" + b"\r"
    assert len(longest) - 1 == MAX_LINE_CHARS and s.feed(longest) == [longest.decode()]


def test_udp_receive_time_is_the_kernels_not_the_readers(free_port: Callable[[], int]) -> None:
    """A datagram read 300 ms after it came keeps the time it came (SO_TIMESTAMPNS), so
    a reader thread that wakes up late does not make the laser late.

    Linux turns receive timestamps on for the whole stack lazily (a deferred static key,
    on the first socket asking): until then a datagram is stamped when it is read. So
    datagrams are first sent until one read 20 ms late keeps its arrival time (within
    2 s; a suite at load 15 once caught the first datagram before the key was on)."""
    port = free_port()
    got: list[tuple[bytes, int]] = []
    link = UdpLink(host="127.0.0.1", port=port, on_datagram=lambda d, t: got.append((d, t)),
                   backoff=_fast())
    link._open()  # no reader thread: read by hand, late
    try:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as tx:
            deadline = time.monotonic() + 2.0
            on = False
            while not on and time.monotonic() < deadline:
                tx.sendto(b"w", ("127.0.0.1", port))
                sent_after_ns = time.time_ns()
                time.sleep(0.02)
                link._read()
                on = got.pop()[1] <= sent_after_ns
            assert on, "the kernel never stamped a datagram at its arrival"
            sent_ns = time.time_ns()
            tx.sendto(b"x" * 10, ("127.0.0.1", port))
            after_send_ns = time.time_ns()  # on loopback the datagram is in by now
            time.sleep(0.3)
            read_from_ns = time.time_ns()
            link._read()
        assert [d for d, _ in got] == [b"x" * 10]
        rx_ns = got[0][1]
        assert sent_ns <= rx_ns <= after_send_ns < read_from_ns, (rx_ns - sent_ns) / 1e6
    finally:
        link._close()
