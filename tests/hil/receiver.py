"""The suite's gateway-side receive loop: filtered, parsed, counted, reconnecting.

:class:`Receiver` is the minimum a gateway must do with a CAN link, and what the
contract tests hold every transport to: open a bus with kernel-style filters on the
vehicle's ids, parse each frame with :class:`protocol.can.CanParser`, count good frames
and every kind of rejection, and, when the interface goes away (``OSError`` or
``can.CanError`` from python-can), close the bus, count an outage and reopen with
backoff until it works again, without a restart.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import can

from protocol.can import CanParser, ParsedFrame
from protocol.errors import ChecksumError, CounterError, DlcError, UnknownFrameError

#: recv() timeout of one loop turn, seconds (bounds the stop latency).
RECV_TIMEOUT_S = 0.05
#: Reconnect backoff: first wait, growth factor and cap, seconds.
BACKOFF_FIRST_S = 0.02
BACKOFF_FACTOR = 2.0
BACKOFF_MAX_S = 0.5


@dataclass
class ReceiverCounts:
    """What the receive loop saw. Rejections by kind; ``unexpected_id`` counts frames
    that got past the filters although their id is not the vehicle's."""

    decoded: int = 0
    checksum: int = 0
    counter: int = 0
    dlc: int = 0
    unexpected_id: int = 0
    outages: int = 0
    reconnects: int = 0
    open_failures: int = 0
    frames: list[ParsedFrame] = field(default_factory=list)

    @property
    def rejected(self) -> int:
        """Frames received and dropped by the parser (checksum, counter, DLC)."""
        return self.checksum + self.counter + self.dlc


class Receiver:
    """A background receive loop on a link's gateway side.

    Args:
        open_bus: opens a new python-can bus with the given filters (called again
            after each outage).
        parser: the frame parser (its ids become the filters).
    """

    def __init__(
        self,
        open_bus: Callable[[list[can.typechecking.CanFilter] | None], can.BusABC],
        parser: CanParser,
    ) -> None:
        self._open_bus = open_bus
        self._parser = parser
        self._ids = parser.frame_ids()
        self._filters: list[can.typechecking.CanFilter] = [
            {"can_id": i, "can_mask": 0x7FF, "extended": False} for i in sorted(self._ids)
        ]
        self.counts = ReceiverCounts()
        self._lock = threading.Lock()
        self._connected = threading.Event()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="hil-receiver", daemon=True)
        self.error: BaseException | None = None

    def __enter__(self) -> Receiver:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def stop(self) -> None:
        """Stop the loop and close the bus."""
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=10.0)

    @property
    def connected(self) -> bool:
        """True while a bus is open and its last receive did not fail."""
        return self._connected.is_set()

    def wait_connected(self, timeout_s: float) -> bool:
        """Block until a bus is open; False on timeout."""
        return self._connected.wait(timeout_s)

    def wait_for(self, predicate: Callable[[ReceiverCounts], bool], timeout_s: float) -> bool:
        """Poll until ``predicate(counts)`` holds; False on timeout."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            with self._lock:
                if predicate(self.counts):
                    return True
            if self.error is not None:
                return False
            time.sleep(0.01)
        with self._lock:
            return predicate(self.counts)

    def _handle(self, msg: can.Message) -> None:
        if msg.arbitration_id not in self._ids:
            with self._lock:
                self.counts.unexpected_id += 1
            return
        try:
            frame = self._parser.parse(msg.arbitration_id, bytes(msg.data))
        except ChecksumError:
            kind = "checksum"
        except CounterError:
            kind = "counter"
        except DlcError:
            kind = "dlc"
        except UnknownFrameError:
            kind = "unexpected_id"
        else:
            with self._lock:
                self.counts.decoded += 1
                self.counts.frames.append(frame)
            return
        with self._lock:
            setattr(self.counts, kind, getattr(self.counts, kind) + 1)

    def _run(self) -> None:
        bus: can.BusABC | None = None
        backoff_s = BACKOFF_FIRST_S
        in_outage = False
        try:
            while not self._stop.is_set():
                if bus is None:
                    try:
                        bus = self._open_bus(self._filters)
                    except (OSError, can.CanError):
                        with self._lock:
                            self.counts.open_failures += 1
                        self._stop.wait(backoff_s)
                        backoff_s = min(backoff_s * BACKOFF_FACTOR, BACKOFF_MAX_S)
                        continue
                try:
                    msg = bus.recv(timeout=RECV_TIMEOUT_S)
                except (OSError, can.CanError):
                    # One outage per loss of a working bus, however many retries it takes.
                    if self._connected.is_set():
                        self._connected.clear()
                        in_outage = True
                        with self._lock:
                            self.counts.outages += 1
                    _shutdown(bus)
                    bus = None
                    self._stop.wait(backoff_s)
                    backoff_s = min(backoff_s * BACKOFF_FACTOR, BACKOFF_MAX_S)
                    continue
                if not self._connected.is_set():
                    # The bus survived a receive: it works (again).
                    backoff_s = BACKOFF_FIRST_S
                    if in_outage:
                        in_outage = False
                        with self._lock:
                            self.counts.reconnects += 1
                    self._connected.set()
                if msg is not None:
                    self._handle(msg)
        except BaseException as e:  # surfaced to the test through wait_for / error
            self.error = e
            raise
        finally:
            self._connected.clear()
            if bus is not None:
                _shutdown(bus)


def _shutdown(bus: can.BusABC) -> None:
    try:
        bus.shutdown()
    except (OSError, can.CanError):
        # The interface is already gone. python-can's slcan bus raises while telling the
        # dead adapter "C" and then skips closing its serial port: close it here.
        port = getattr(bus, "serialPortOrig", None)
        if port is not None:
            port.close()
