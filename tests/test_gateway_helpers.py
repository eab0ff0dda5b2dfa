"""Helpers of the gateway tests (no tests here): a pseudo-terminal behind a stable symlink path.

The gateway opens ``path`` (a symlink to the pty's slave side); the test writes to the
master side. :meth:`PtyPort.vanish` closes the pty and removes the link (the device is
unplugged); :meth:`PtyPort.reappear` makes a new pty behind the same path.
"""

from __future__ import annotations

import os
import pty
import select
import time
import tty
from collections.abc import Callable
from pathlib import Path


class PtyPort:
    """A pty whose slave is reachable at ``path`` (a symlink that survives re-creation)."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.master: int | None = None
        self._slave: int | None = None
        self.reappear()

    def reappear(self) -> None:
        """Create a fresh pty and point ``path`` at its slave side."""
        master, slave = pty.openpty()
        tty.setraw(slave)
        tmp = self.path.with_name(self.path.name + ".tmp")
        if tmp.is_symlink():
            tmp.unlink()
        tmp.symlink_to(os.ttyname(slave))
        tmp.replace(self.path)
        self.master, self._slave = master, slave

    def vanish(self) -> None:
        """Close both sides of the pty and remove ``path``."""
        if self.path.is_symlink():
            self.path.unlink()
        for fd in (self.master, self._slave):
            if fd is not None:
                os.close(fd)
        self.master = self._slave = None

    def write(self, data: bytes) -> None:
        """Write all of ``data`` to the master side (what the device sends)."""
        assert self.master is not None
        view = memoryview(data)
        while view:
            n = os.write(self.master, view)
            view = view[n:]

    def drain(self) -> bytes:
        """Read and return whatever the gateway wrote to the device (non-blocking)."""
        out = b""
        while self.master is not None and select.select([self.master], [], [], 0)[0]:
            try:
                chunk = os.read(self.master, 4096)
            except OSError:
                break
            if not chunk:
                break
            out += chunk
        return out

    def close(self) -> None:
        """Vanish for good."""
        self.vanish()


def slcan_line(arbitration_id: int, data: bytes) -> bytes:
    """Return the slcan text line of a standard-id data frame (``tIIILDD..\\r``)."""
    return f"t{arbitration_id:03X}{len(data):d}{data.hex().upper()}\r".encode()


def wait_until(pred: Callable[[], object], timeout_s: float = 10.0, step_s: float = 0.02) -> bool:
    """Poll ``pred()`` until it is true or ``timeout_s`` passes; return its last value."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(step_s)
    return bool(pred())
