"""hw_sim as a USB-CAN adapter: the Lawicel (slcan) protocol served on a pty.

The client (python-can ``can.Bus(interface="slcan", channel=<slave path>)``, the
gateway) opens the pty, sends ``C``/``Sn``/``O``; hw_sim answers and, while the
channel is open, writes each frame as a ``tIIILDD..`` CR line. Frames sent while the
channel is closed are dropped and counted (like a real adapter with its channel shut).
"""

from __future__ import annotations

import threading
import time

from hw_sim.transports.base import SinkStats
from hw_sim.transports.lawicel import LawicelDevice, encode_frame
from hw_sim.transports.pty_port import PtyPort


class SlcanAdapter:
    """A simulated slcan adapter on a fresh pty; ``channel`` is the path to give the client.

    Args:
        write_timeout_s: longest wait for room in the pty before a frame is dropped.
    """

    def __init__(self, write_timeout_s: float = 0.5) -> None:
        self._port = PtyPort(write_timeout_s)
        self.device = LawicelDevice()
        self.stats = SinkStats()
        self._state_lock = threading.Lock()
        self._opened = threading.Condition(self._state_lock)
        self._stop = threading.Event()
        self._t0 = time.monotonic()
        self._thread = threading.Thread(target=self._serve, name="slcan-pty", daemon=True)
        self._thread.start()

    @property
    def channel(self) -> str:
        """The pty slave path (``/dev/pts/N``) for ``can.Bus(interface="slcan", channel=...)``."""
        return self._port.slave_path

    @property
    def is_open(self) -> bool:
        """True while the host has the CAN channel open (``O`` or ``L`` given)."""
        with self._state_lock:
            return self.device.is_open

    def wait_open(self, timeout_s: float) -> bool:
        """Block until the host opened the channel; False on timeout."""
        with self._opened:
            return self._opened.wait_for(lambda: self.device.is_open, timeout_s)

    def _serve(self) -> None:
        buf = b""
        while not self._stop.is_set():
            chunk = self._port.read(0.05)
            if not chunk:
                continue
            buf += chunk
            while b"\r" in buf:
                line, buf = buf.split(b"\r", 1)
                with self._opened:
                    reply = self.device.handle(line.strip(b"\n"))
                    self._opened.notify_all()
                self._port.write(reply)

    def describe(self) -> str:
        """Banner text: where a client connects."""
        return f"slcan {self.channel}"

    def send(self, arbitration_id: int, data: bytes, t_ns: int | None = None,
             extended: bool = False) -> bool:
        """Deliver one frame to the host; False (and counted) when closed or the pty is full.

        With timestamps on (the host sent ``Z1``), the line carries the adapter's clock:
        ``t_ns`` (the frame's simulated time) when given, else the time since the adapter
        was made, in whole milliseconds (a real adapter's counter truncates too).
        """
        with self._state_lock:
            open_ = self.device.is_open
            stamp = None
            if self.device.timestamps:
                stamp = (t_ns // 1_000_000 if t_ns is not None
                         else int((time.monotonic() - self._t0) * 1000))
        if not open_:
            self.stats.dropped += 1
            return False
        line = encode_frame(arbitration_id, data, extended=extended, timestamp_ms=stamp)
        if not self._port.write(line):
            self.stats.dropped += 1
            return False
        self.stats.sent += 1
        self.stats.bytes_sent += len(line)
        return True

    def close(self) -> None:
        """Stop serving and close the pty."""
        self._stop.set()
        self._thread.join(timeout=1.0)
        self._port.close()
