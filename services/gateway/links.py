"""Sensor links of the gateway: a CAN bus, a serial port, a UDP socket. Thin I/O adapters.

Each link runs its own thread. It opens the device, reads until the device fails, then
closes it and opens it again after a delay from :class:`~services.gateway.backoff.Backoff`
(the delay resets once data flows again). What it reads goes to a callback together
with the host receive time (``time.time_ns()``, the clock every natnav service uses).
:class:`LinkStatus` tells the node whether the link is up, how often it reconnected and
what failed last; the node turns that into health.

A link never dies of bad data: the callback's exceptions are counted
(``LinkStatus.callback_errors``) and the link goes on.
"""

from __future__ import annotations

import contextlib
import socket
import struct
import sys
import threading
import time
from abc import ABC, abstractmethod
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

from protocol.errors import NatnavError
from services.gateway.backoff import Backoff

#: CAN error-frame class bit (``linux/can/error.h``): the controller went bus-off.
CAN_ERR_BUSOFF = 0x040
#: Error-frame class bits that mean the bus is unusable until the link is reopened.
CAN_ERR_FATAL = CAN_ERR_BUSOFF
#: Interfaces whose ``Message.timestamp`` is taken by the kernel or the adapter (the
#: others stamp in Python with ``time.time()`` at read, i.e. host time).
HW_TIMESTAMP_INTERFACES = frozenset({"socketcan", "kvaser", "pcan", "vector", "ixxat",
                                     "neovi", "gs_usb", "nican", "nixnet", "etas"})
#: What ``Message.timestamp`` of a CAN interface is (``CanLink.timestamps``):
#: ``interface`` a kernel or hardware receive time on the host clock, ``adapter`` the
#: adapter's own clock (slcan with the Lawicel timestamp option, ms modulo one minute),
#: ``host`` nothing usable (python-can stamps it with ``time.time()``).
TIMESTAMP_KINDS = ("interface", "adapter", "host")
#: Read timeout of every link, s (how quickly a stop request is seen).
POLL_S = 0.05


class LinkDown(NatnavError):
    """The device failed (closed, unplugged, bus-off): reopen it."""


@dataclass
class LinkStatus:
    """State of one link, written by its thread and read by the node.

    Attributes:
        name: ``can`` or ``laser``.
        up: the device is open.
        opened: times the device was opened successfully.
        reconnects: times it was reopened after a failure (``opened - 1`` at most).
        failures: open or read failures so far.
        last_error: text of the last failure, "" if none.
        last_data_ns: host time of the last data read, ns (0 = none yet).
        callback_errors: exceptions raised by the data callback (counted, not fatal).
        down_since_ns: host time the link last went down, ns (0 while up).
    """

    name: str
    up: bool = False
    opened: int = 0
    reconnects: int = 0
    failures: int = 0
    last_error: str = ""
    last_data_ns: int = 0
    callback_errors: int = 0
    down_since_ns: int = 0

    def silent_for_s(self, now_ns: int) -> float:
        """Seconds since the last data (or since the link was opened), at ``now_ns``."""
        return max(0.0, (now_ns - self.last_data_ns) * 1e-9) if self.last_data_ns else float("inf")


class Link(ABC):
    """A device read by a thread, reopened with backoff when it fails.

    Subclasses implement :meth:`_open`, :meth:`_read` and :meth:`_close`; ``_open`` and
    ``_read`` raise :class:`LinkDown` (or ``OSError``) when the device fails.
    """

    def __init__(self, name: str, backoff: Backoff) -> None:
        self.status = LinkStatus(name)
        self.backoff = backoff
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._lock = threading.Lock()

    # ------------------------------------------------------------ lifecycle

    def start(self) -> None:
        """Start the link's thread (idempotent)."""
        if self._thread is None:
            self._thread = threading.Thread(target=self._run, name=f"gateway-{self.status.name}",
                                            daemon=True)
            self._thread.start()

    def stop(self, timeout_s: float = 2.0) -> None:
        """Ask the thread to stop, wait for it, and close the device."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout_s)
            self._thread = None

    @property
    def stopping(self) -> bool:
        """True once :meth:`stop` was called."""
        return self._stop.is_set()

    # ------------------------------------------------------------ subclass API

    @abstractmethod
    def _open(self) -> None:
        """Open the device; raise on failure."""

    @abstractmethod
    def _read(self) -> None:
        """Read once (at most about :data:`POLL_S`), deliver data; raise LinkDown on failure."""

    @abstractmethod
    def _close(self) -> None:
        """Close the device; must not raise."""

    def _on_down(self) -> None:  # noqa: B027 - optional hook
        """Called after the device was closed because it failed (e.g. reset a parser)."""

    # ------------------------------------------------------------ helpers

    def _deliver(self, call: Callable[[], None]) -> None:
        """Run a data callback; count its exceptions instead of raising."""
        self.status.last_data_ns = time.time_ns()
        if self.backoff.failures:
            self.backoff.reset()  # data flows again: the next outage starts from scratch
        try:
            call()
        except Exception as e:  # noqa: BLE001 - a bad input must never stop the link
            self.status.callback_errors += 1
            self.status.last_error = f"callback: {type(e).__name__}: {e}"

    def _fail(self, e: BaseException) -> None:
        st = self.status
        st.failures += 1
        st.last_error = f"{type(e).__name__}: {e}"
        if st.up or not st.down_since_ns:
            st.down_since_ns = time.time_ns()
        st.up = False

    def _run(self) -> None:
        st = self.status
        while not self._stop.is_set():
            try:
                self._open()
            except Exception as e:  # noqa: BLE001 - any open failure is retried
                self._close()
                self._fail(e)
                self._stop.wait(self.backoff.next_delay_s())
                continue
            if st.opened:
                st.reconnects += 1
            st.opened += 1
            st.up = True
            st.down_since_ns = 0
            st.last_data_ns = time.time_ns()
            try:
                while not self._stop.is_set():
                    self._read()
            except Exception as e:  # noqa: BLE001 - LinkDown, OSError, driver errors
                self._fail(e)
            finally:
                self._close()
            if self._stop.is_set():
                break
            self._on_down()
            self._stop.wait(self.backoff.next_delay_s())
        st.up = False


# --------------------------------------------------------------------------- CAN


@dataclass(frozen=True)
class CanFrame:
    """One received CAN frame as the gateway core takes it.

    Attributes:
        arbitration_id: CAN id (11 or 29 bit).
        data: payload bytes.
        hw_stamp_ns: kernel or hardware receive time on the host clock, ns, or None.
        rx_stamp_ns: host receive time, ns.
        device_ns: the adapter's own time of the frame (modulo its wrap), ns, or None.
        is_extended_id: 29-bit id.
        is_remote_frame: remote frame.
    """

    arbitration_id: int
    data: bytes
    hw_stamp_ns: int | None
    rx_stamp_ns: int
    is_extended_id: bool = False
    is_remote_frame: bool = False
    device_ns: int | None = None


class CanLink(Link):
    """A python-can bus (socketcan, slcan, virtual, ...) with kernel-style filters.

    Args:
        interface: python-can interface name.
        channel: channel (``can0``, ``vcan0``, a tty path for slcan, a name for virtual).
        bitrate: bit rate, bit/s (slcan sets it; socketcan takes it from ``ip link``).
        can_filters: python-can filters (on socketcan they are kernel filters).
        on_frame: called with each data frame.
        backoff: reconnection policy.
        timestamps: what ``Message.timestamp`` is, one of :data:`TIMESTAMP_KINDS`
            (``adapter`` on slcan turns the adapter's timestamps on with ``Z1``).
        bus_kwargs: extra arguments for ``can.Bus`` (e.g. slcan ``tty_baudrate``).

    Error frames (socketcan) are counted in :attr:`error_frames`; a bus-off error frame
    closes and reopens the bus. A garbage line from an slcan adapter is counted in
    :attr:`bad_lines` and skipped.
    """

    def __init__(
        self,
        *,
        interface: str,
        channel: str,
        bitrate: int,
        can_filters: Sequence[dict[str, Any]],
        on_frame: Callable[[CanFrame], None],
        backoff: Backoff,
        timestamps: str,
        bus_kwargs: dict[str, Any] | None = None,
    ) -> None:
        if timestamps not in TIMESTAMP_KINDS:
            raise ValueError(f"timestamps {timestamps!r}: expected one of {TIMESTAMP_KINDS}")
        super().__init__("can", backoff)
        self.interface = interface
        self.channel = channel
        self.bitrate = bitrate
        self.can_filters = [dict(f) for f in can_filters]
        self.on_frame = on_frame
        self.timestamps = timestamps
        self.bus_kwargs = dict(bus_kwargs or {})
        self.error_frames = 0
        self.bus_off = 0
        self.bad_lines = 0
        self._overlong_closed = 0
        self._bus: Any = None

    def _open(self) -> None:
        import can  # the only module of natnav's services that imports python-can

        if self.interface == "slcan":
            self._bus = _slcan_bus(timestamped=self.timestamps == "adapter",
                                   channel=self.channel, bitrate=self.bitrate,
                                   can_filters=self.can_filters or None, **self.bus_kwargs)
            return
        self._bus = can.Bus(
            interface=self.interface,
            channel=self.channel,
            bitrate=self.bitrate,
            can_filters=self.can_filters or None,
            **self.bus_kwargs,
        )

    def _read(self) -> None:
        try:
            msg = self._bus.recv(timeout=POLL_S)
        except (ValueError, IndexError) as e:
            # slcan parses each text line itself: a garbled line is a bad frame, not a
            # dead link (the adapter's buffer is already past it).
            self._bad_line(e)
            return
        except Exception as e:
            # python-can wraps errors inside a read as CanOperationError; one caused by
            # undecodable bytes (noise, wrong baud) is a bad line, the rest a dead link.
            cause = e.__cause__
            if isinstance(cause, ValueError | IndexError) and self._clear_line_buffer():
                self._bad_line(cause)
                return
            raise
        rx_ns = time.time_ns()
        if msg is None:
            return
        if msg.is_error_frame:
            self.error_frames += 1
            if msg.arbitration_id & CAN_ERR_FATAL:
                self.bus_off += 1
                raise LinkDown(f"bus-off on {self.channel} (error class 0x{msg.arbitration_id:X})")
            return
        ts = msg.timestamp
        hw_ns = int(round(ts * 1e9)) if self.timestamps == "interface" and ts else None
        device_ns = (int(round(ts * 1e9)) if self.timestamps == "adapter" and ts is not None
                     and ts >= 0 else None)
        frame = CanFrame(
            arbitration_id=int(msg.arbitration_id),
            data=bytes(msg.data),
            hw_stamp_ns=hw_ns,
            rx_stamp_ns=rx_ns,
            is_extended_id=bool(msg.is_extended_id),
            is_remote_frame=bool(msg.is_remote_frame),
            device_ns=device_ns,
        )
        self._deliver(lambda: self.on_frame(frame))

    def _bad_line(self, e: BaseException) -> None:
        self.bad_lines += 1
        self.status.last_error = f"bad line: {type(e).__name__}: {e}"

    def _clear_line_buffer(self) -> bool:
        """Drop the partial text line an slcan bus holds (python-can keeps the bytes of
        a line it failed to decode and would fail on them again). False if unknown."""
        splitter = getattr(self._bus, "splitter", None)
        if splitter is not None:
            splitter.clear()
            return True
        buf = getattr(self._bus, "_buffer", None)
        if isinstance(buf, bytearray):
            buf.clear()
            return True
        return False

    @property
    def overlong_lines(self) -> int:
        """slcan: runs of bytes longer than a Lawicel line, cut (0 on other interfaces)."""
        splitter = getattr(self._bus, "splitter", None)
        return self._overlong_closed + (splitter.overlong if splitter is not None else 0)

    def _close(self) -> None:
        bus, self._bus = self._bus, None
        splitter = getattr(bus, "splitter", None)
        if splitter is not None:  # the count survives a reopen
            self._overlong_closed += splitter.overlong
        if bus is not None:
            with contextlib.suppress(Exception):  # the device may already be gone
                bus.shutdown()


def _slcan_bus(*, timestamped: bool, **kwargs: Any) -> Any:
    """A python-can slcan bus that reads its tty in chunks through
    :class:`protocol.can.slcan.LineSplitter` (python-can's own reads one byte per call
    and keeps any run of bytes without CR: a 20 kB noise line stalled odometry for
    250 ms); an overlong run is cut at the Lawicel maximum, counted in
    ``bus.splitter.overlong``.

    ``timestamped``: the Lawicel timestamp option on (``Z1``, sent while the channel is
    closed, as the protocol requires); ``Message.timestamp`` is then the adapter's time
    in seconds (modulo 60 s), or -1 for a line without one (python-can's own slcan bus
    ignores the 4 timestamp digits and stamps each frame with ``time.time()``; these
    lines are decoded by :mod:`protocol.can.slcan`).
    """
    import can
    import serial
    from can.exceptions import error_check
    from can.interfaces.slcan import slcanBus

    from protocol.can.slcan import LineSplitter, decode_frame

    class NatnavSlcanBus(slcanBus):
        def __init__(self, **kw: Any) -> None:
            self.splitter = LineSplitter()
            self._lines: deque[str] = deque()
            super().__init__(**kw)
            if timestamped:
                self.close()
                self._write("Z1")
                self.open()

        def _read(self, timeout: float | None) -> str | None:
            if self._lines:
                return self._lines.popleft()
            expiry = serial.Timeout(timeout)
            with error_check("Could not read from serial device"):
                while True:
                    port = self.serialPortOrig
                    chunk = port.read(max(1, port.in_waiting))
                    if chunk:
                        self._lines.extend(self.splitter.feed(chunk))
                        if self._lines:
                            return self._lines.popleft()
                    if expiry.expired():
                        return None

        def _recv_internal(self, timeout: float | None) -> tuple[Any, bool]:
            if not timestamped:
                return super()._recv_internal(timeout)
            line = self._queue.get_nowait() if self._queue.qsize() else self._read(timeout)
            if not line or line[0] not in "tTrR":
                return None, False  # a reply (CR, BEL, z) or nothing
            f = decode_frame(line)  # ValueError: a garbled line (CanLink counts it)
            ts = -1.0 if f.timestamp_ms is None else f.timestamp_ms / 1000.0
            return can.Message(arbitration_id=f.arbitration_id, is_extended_id=f.extended,
                               is_remote_frame=f.remote, dlc=len(f.data), data=f.data,
                               timestamp=ts), False

    return NatnavSlcanBus(**kwargs)


# --------------------------------------------------------------------------- laser


class SerialLink(Link):
    """A serial port (pyserial URL or device path) read in chunks.

    Args:
        port: device path (``/dev/ttyUSB0``, a pty path) or pyserial URL.
        baud: baud rate, bit/s.
        on_chunk: called with ``(bytes, rx_stamp_ns)`` for each chunk read.
        on_down: called after the port was closed because it failed.
        backoff: reconnection policy.
    """

    def __init__(
        self,
        *,
        port: str,
        baud: int,
        on_chunk: Callable[[bytes, int], None],
        on_down: Callable[[], None],
        backoff: Backoff,
    ) -> None:
        super().__init__("laser", backoff)
        self.port = port
        self.baud = baud
        self.on_chunk = on_chunk
        self.on_down_cb = on_down
        self._ser: Any = None

    def _open(self) -> None:
        import serial

        self._ser = serial.serial_for_url(self.port, baudrate=self.baud, timeout=POLL_S)

    def _read(self) -> None:
        ser = self._ser
        waiting = ser.in_waiting
        chunk = ser.read(max(1, min(waiting, 65536)))
        if chunk:
            rx_ns = time.time_ns()
            data = bytes(chunk)
            self._deliver(lambda: self.on_chunk(data, rx_ns))

    def _close(self) -> None:
        ser, self._ser = self._ser, None
        if ser is not None:
            with contextlib.suppress(Exception):  # the device may already be gone
                ser.close()

    def _on_down(self) -> None:
        self.on_down_cb()


#: Linux's SO_TIMESTAMPNS (= SCM_TIMESTAMPNS): the kernel's receive time of each datagram
#: as a ``struct timespec`` in the ancillary data (Python's socket module lacks the name).
SO_TIMESTAMPNS = getattr(socket, "SO_TIMESTAMPNS", 35)
#: Ancillary buffer of one timespec (two 64-bit fields).
_TIMESPEC = struct.Struct("@qq")
_ANCILLARY_BYTES = socket.CMSG_SPACE(_TIMESPEC.size)


def kernel_stamp_ns(ancillary: Sequence[tuple[int, int, bytes]]) -> int | None:
    """The kernel receive time in the ancillary data of ``recvmsg``, ns, or None."""
    for level, kind, data in ancillary:
        if level == socket.SOL_SOCKET and kind == SO_TIMESTAMPNS and len(data) >= _TIMESPEC.size:
            sec, nsec = _TIMESPEC.unpack_from(data)
            return sec * 1_000_000_000 + nsec
    return None


class UdpLink(Link):
    """A UDP socket bound to ``host:port``, one LMS telegram per datagram.

    On Linux each datagram's receive time is the kernel's (``SO_TIMESTAMPNS``), so a
    reader thread that wakes up late does not make the datagram late (Linux turns the
    stamps on lazily, so the first datagrams after the first such socket opens may carry
    their read time); elsewhere it is the time ``recv`` returned.

    Args:
        host: address to bind (``127.0.0.1``; never a public address in tests).
        port: UDP port.
        on_datagram: called with ``(bytes, rx_stamp_ns)`` per datagram.
        backoff: reconnection policy.
    """

    def __init__(
        self,
        *,
        host: str,
        port: int,
        on_datagram: Callable[[bytes, int], None],
        backoff: Backoff,
    ) -> None:
        super().__init__("laser", backoff)
        self.host = host
        self.port = port
        self.on_datagram = on_datagram
        self._sock: socket.socket | None = None
        self._kernel_stamps = False

    def _open(self) -> None:
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
            self._kernel_stamps = sys.platform.startswith("linux")
            if self._kernel_stamps:
                sock.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS, 1)
            sock.bind((self.host, self.port))
            sock.settimeout(POLL_S)
        except OSError:
            sock.close()
            raise
        self._sock = sock

    def _read(self) -> None:
        assert self._sock is not None
        try:
            if self._kernel_stamps:
                data, ancillary, _, _ = self._sock.recvmsg(65535, _ANCILLARY_BYTES)
            else:
                data, ancillary = self._sock.recv(65535), []
        except TimeoutError:
            return
        now_ns = time.time_ns()
        kernel_ns = kernel_stamp_ns(ancillary)
        rx_ns = now_ns if kernel_ns is None else min(kernel_ns, now_ns)
        self._deliver(lambda: self.on_datagram(data, rx_ns))

    def _close(self) -> None:
        sock, self._sock = self._sock, None
        if sock is not None:
            sock.close()
