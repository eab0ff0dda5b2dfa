"""A minimal Lawicel (slcan) USB-CAN adapter served on a pseudo-terminal.

The HIL suite's stand-in for an slcan adapter when hw_sim's own is not used: python-can's
``slcan`` interface opens :attr:`LawicelAdapter.path` (a stable symlink to the current pty
slave, like ``/dev/serial/by-id/...``) and sees frames that the test "puts on the bus"
with :meth:`LawicelAdapter.inject`. :meth:`unplug` and :meth:`replug` model pulling the
USB cable: the pty goes away (the reader gets an I/O error) and a new one appears behind
the same symlink.

Protocol subset (CR-terminated ASCII): ``O``/``L`` open, ``C`` close, ``S0``-``S8`` bit
rate, ``V``/``v``/``N`` version and serial, ``F`` status, ``Z`` timestamps; ``tIIIL..``
and ``TIIIIIIIIL..`` transmit (counted in :attr:`transmitted`, answered ``z``/``Z``).
Anything else is answered with BEL (error).
"""

from __future__ import annotations

import contextlib
import os
import select
import threading
import tty
from pathlib import Path

OK = b"\r"
ERROR = b"\a"
#: How long :meth:`LawicelAdapter.inject` waits for the host to drain the pty, seconds.
INJECT_TIMEOUT_S = 2.0


def encode_frame(arbitration_id: int, data: bytes, extended: bool = False) -> bytes:
    """Return the Lawicel line for one data frame (``t12380011223344556677\\r``)."""
    if extended:
        head = f"T{arbitration_id:08X}{len(data):d}"
    else:
        head = f"t{arbitration_id:03X}{len(data):d}"
    return (head + data.hex().upper()).encode("ascii") + OK


class LawicelAdapter:
    """A simulated slcan adapter on a pty; thread-safe :meth:`inject`.

    Args:
        path: where the symlink to the pty slave is created (must not exist or be a
            symlink this adapter may replace).

    Attributes:
        injected: frames written to the host while the channel was open.
        dropped: frames injected while unplugged or while the channel was closed.
        transmitted: ``(arbitration_id, data)`` frames the host asked to transmit.
    """

    def __init__(self, path: Path) -> None:
        self.path = path
        self.injected = 0
        self.dropped = 0
        self.transmitted: list[tuple[int, bytes]] = []
        self._lock = threading.Lock()
        self._open_channel = False
        self._master: int | None = None
        self._slave: int | None = None
        self._stop = threading.Event()
        self._wake_r, self._wake_w = os.pipe()
        self._thread: threading.Thread | None = None
        self.replug()

    # -- the cable ---------------------------------------------------------------
    def replug(self) -> None:
        """Create a fresh pty and point :attr:`path` at its slave; start serving it."""
        self.unplug()
        master, slave = os.openpty()
        tty.setraw(slave)
        os.set_blocking(master, False)
        tmp = self.path.with_name(self.path.name + ".new")
        tmp.unlink(missing_ok=True)
        tmp.symlink_to(os.ttyname(slave))
        tmp.replace(self.path)
        with self._lock:
            self._master, self._slave = master, slave
            self._open_channel = False
        self._stop.clear()
        self._thread = threading.Thread(target=self._serve, name="lawicel", daemon=True)
        self._thread.start()

    def unplug(self) -> None:
        """Remove the pty (the host side sees an I/O error) and the symlink."""
        thread = self._thread
        if thread is not None:
            self._stop.set()
            os.write(self._wake_w, b"x")
            thread.join(timeout=5.0)
            self._thread = None
            os.read(self._wake_r, 64)
        with self._lock:
            for fd in (self._master, self._slave):
                if fd is not None:
                    os.close(fd)
            self._master = self._slave = None
            self._open_channel = False
        if self.path.is_symlink():
            self.path.unlink()

    def close(self) -> None:
        """Unplug and free every file descriptor."""
        self.unplug()
        os.close(self._wake_r)
        os.close(self._wake_w)

    # -- the bus side ------------------------------------------------------------
    def inject(self, arbitration_id: int, data: bytes) -> bool:
        """Deliver one frame from the bus to the host; return False if it was dropped."""
        line = encode_frame(arbitration_id, data)
        with self._lock:
            if self._master is None or not self._open_channel:
                self.dropped += 1
                return False
            view = memoryview(line)
            while view:
                # Like a USB adapter whose host stops reading: wait, then give up.
                _, writable, _ = select.select([], [self._master], [], INJECT_TIMEOUT_S)
                if not writable:
                    self.dropped += 1
                    return False
                view = view[os.write(self._master, view) :]
            self.injected += 1
            return True

    @property
    def channel_open(self) -> bool:
        """True after the host sent ``O`` (or ``L``) and before ``C`` or an unplug."""
        with self._lock:
            return self._open_channel

    # -- the host side -----------------------------------------------------------
    def _reply(self, data: bytes) -> None:
        with self._lock:
            if self._master is not None:
                # A host that is not reading loses the reply, as with a real adapter.
                with contextlib.suppress(BlockingIOError):
                    os.write(self._master, data)

    def _command(self, line: bytes) -> None:
        if not line:
            return
        head = line[:1]
        if head in (b"O", b"L"):
            with self._lock:
                self._open_channel = True
            self._reply(OK)
        elif head == b"C":
            with self._lock:
                self._open_channel = False
            self._reply(OK)
        elif head in (b"S", b"s", b"Z", b"X", b"W", b"M", b"m", b"Y"):
            self._reply(OK)
        elif head in (b"V", b"v"):
            self._reply(head + b"1013" + OK)
        elif head == b"N":
            self._reply(b"NNAT1" + OK)
        elif head == b"F":
            self._reply(b"F00" + OK)
        elif head in (b"t", b"T"):
            self._transmit(line)
        else:
            self._reply(ERROR)

    def _transmit(self, line: bytes) -> None:
        extended = line[:1] == b"T"
        id_len = 8 if extended else 3
        try:
            arbitration_id = int(line[1 : 1 + id_len], 16)
            dlc = int(line[1 + id_len : 2 + id_len])
            data = bytes.fromhex(line[2 + id_len : 2 + id_len + 2 * dlc].decode("ascii"))
        except ValueError:
            self._reply(ERROR)
            return
        if len(data) != dlc:
            self._reply(ERROR)
            return
        self.transmitted.append((arbitration_id, data))
        self._reply(b"Z\r" if extended else b"z\r")

    def _serve(self) -> None:
        master = self._master
        assert master is not None
        buffer = bytearray()
        while not self._stop.is_set():
            ready, _, _ = select.select([master, self._wake_r], [], [], 1.0)
            if master not in ready:
                continue
            try:
                chunk = os.read(master, 4096)
            except OSError:
                return
            buffer.extend(chunk)
            while True:
                end = buffer.find(OK)
                if end < 0:
                    break
                line = bytes(buffer[:end])
                del buffer[: end + 1]
                self._command(line)
