"""A pseudo-terminal acting as a serial device: hw_sim holds the master side.

The slave path (``/dev/pts/N``) is what a client opens with pyserial (or python-can's
``slcan`` interface). The slave is put in raw mode and kept open by hw_sim, so a
client may open and close it many times. Writes wait up to ``write_timeout_s`` for
room in the pty buffer, then drop (a real UART does not block either). After a
timed-out write the port counts as stalled (no reader): later writes do not wait at
all until one goes through again, so a missing client never slows the other streams.
"""

from __future__ import annotations

import errno
import os
import select
import threading
import time
import tty


class PtyPort:
    """The device side of a pty pair.

    Args:
        write_timeout_s: how long :meth:`write` waits for buffer room before dropping.
    """

    def __init__(self, write_timeout_s: float = 0.5) -> None:
        self._master, self._slave = os.openpty()
        tty.setraw(self._slave)
        os.set_blocking(self._master, False)
        self.slave_path = os.ttyname(self._slave)
        self.write_timeout_s = write_timeout_s
        self._lock = threading.Lock()
        self._closed = False
        #: True after a write timed out, until a write completes again.
        self.stalled = False

    def fileno(self) -> int:
        """The master fd (readable when the client wrote something)."""
        return self._master

    def write(self, data: bytes) -> bool:
        """Write all of ``data`` to the client; False when it timed out (partial or none)."""
        view = memoryview(data)
        with self._lock:
            deadline = time.monotonic() + (0.0 if self.stalled else self.write_timeout_s)
            while view:
                if self._closed:
                    return False
                try:
                    n = os.write(self._master, view)
                    view = view[n:]
                    continue
                except BlockingIOError:
                    pass
                except OSError as e:  # EIO when no client holds the slave: cannot happen
                    if e.errno in (errno.EIO, errno.EBADF):  # while we keep it open
                        return False
                    raise
                left = deadline - time.monotonic()
                if left <= 0:
                    self.stalled = True
                    return False
                select.select([], [self._master], [], min(left, 0.05))
            self.stalled = False
        return True

    def read(self, timeout_s: float) -> bytes:
        """Bytes the client wrote, waiting up to ``timeout_s``; b"" if none."""
        if self._closed:
            return b""
        r, _, _ = select.select([self._master], [], [], timeout_s)
        if not r:
            return b""
        try:
            return os.read(self._master, 4096)
        except (BlockingIOError, OSError):
            return b""

    def close(self) -> None:
        """Close both sides (a client still holding the slave sees EOF/EIO)."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            os.close(self._master)
            os.close(self._slave)
