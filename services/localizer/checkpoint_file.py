"""The localizer node's checkpoint file: atomic writes at a bounded rate, checked reads.

The codec and the restart bridge are pure (:mod:`services.localizer.checkpoint`); this
module is the node's small piece of I/O:

- :func:`write_atomic`: the bytes go to ``PATH.tmp`` in the same folder, are flushed and
  fsync'ed, then renamed over ``PATH`` (``os.replace``, atomic on POSIX) and the folder
  is fsync'ed: a crash leaves the old file or the new one, never half of one (and a
  torn file is still caught by the codec's length and CRC).
- :class:`CheckpointWriter`: at most one write per ``period_s`` (the caller passes the
  clock), skipped when nothing changed; a failed write is counted, not raised.
- :func:`load`: what the node starts from (a :class:`Loaded`: the checkpoint, or why
  there is none to resume from).
"""

from __future__ import annotations

import contextlib
import os
from dataclasses import dataclass
from pathlib import Path

from services.localizer.checkpoint import Checkpoint, CheckpointError, decode, encode

NS_PER_S = 1_000_000_000


def write_atomic(path: Path, data: bytes) -> None:
    """Replace ``path`` by ``data`` atomically (see the module docstring); raises OSError."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
    try:
        view = memoryview(data)
        while view:
            n = os.write(fd, view)
            view = view[n:]
        os.fsync(fd)
    finally:
        os.close(fd)
    os.replace(tmp, path)
    with contextlib.suppress(OSError):  # not every file system lets a folder be fsync'ed
        dfd = os.open(path.parent, os.O_RDONLY)
        try:
            os.fsync(dfd)
        finally:
            os.close(dfd)


@dataclass(frozen=True)
class Loaded:
    """What a start finds at the checkpoint path.

    Attributes:
        checkpoint: the checkpoint (None when missing or unreadable).
        state: ``missing`` | ``fresh`` | ``too_old`` | ``bad`` | ``other_vehicle``.
        detail: one line for the log (empty for ``missing``).
        age_s: wall-clock age of a readable checkpoint (NaN otherwise).
    """

    checkpoint: Checkpoint | None
    state: str
    detail: str = ""
    age_s: float = float("nan")


def load(path: Path, now_ns: int, max_age_s: float, vehicle_id: str = "") -> Loaded:
    """Read the checkpoint at ``path`` and judge it at wall-clock ``now_ns``."""
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        return Loaded(None, "missing")
    except OSError as e:
        return Loaded(None, "bad", f"cannot read checkpoint {path}: {e.strerror or e}")
    try:
        ckpt = decode(data)
    except CheckpointError as e:
        return Loaded(None, "bad", f"{path}: {e}")
    age_s = (now_ns - ckpt.written_ns) / NS_PER_S if ckpt.written_ns else float("inf")
    if vehicle_id and ckpt.vehicle_id and ckpt.vehicle_id != vehicle_id:
        return Loaded(ckpt, "other_vehicle",
                      f"{path} belongs to vehicle {ckpt.vehicle_id!r}, not {vehicle_id!r}", age_s)
    if not (0.0 <= age_s <= max_age_s):
        return Loaded(ckpt, "too_old", f"{path} is {age_s:.0f} s old (> {max_age_s:g} s)", age_s)
    return Loaded(ckpt, "fresh", f"{path}, {age_s:.1f} s old, status {ckpt.status}", age_s)


class CheckpointWriter:
    """Writes checkpoints to ``path`` at most once per ``period_s`` (caller's clock)."""

    def __init__(self, path: Path, period_s: float) -> None:
        self.path = path
        self.period_s = period_s
        self.written = 0
        self.failures = 0
        self.last_error = ""
        self._last_ns: int | None = None
        self._last_stamp: int | None = None

    def due(self, now_ns: int) -> bool:
        """True when a write is allowed at ``now_ns``."""
        return self._last_ns is None or now_ns - self._last_ns >= self.period_s * NS_PER_S

    def maybe_write(self, ckpt: Checkpoint | None, now_ns: int) -> bool:
        """Write ``ckpt`` when due and new; True when written. Errors are counted."""
        if ckpt is None or not self.due(now_ns) or ckpt.stamp_ns == self._last_stamp:
            return False
        self._last_ns = now_ns
        try:
            write_atomic(self.path, encode(ckpt))
        except OSError as e:
            self.failures += 1
            self.last_error = f"cannot write checkpoint {self.path}: {e.strerror or e}"
            return False
        self._last_stamp = ckpt.stamp_ns
        self.written += 1
        return True
