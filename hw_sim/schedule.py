"""Deterministic event schedule: CAN frames, laser scans and GPS fixes merged by time.

Pure. Every stream keeps its own simulated clock (integer nanoseconds from the run
start); the merge orders by stamp, then by stream (CAN before laser before GPS at the
same instant), then by index, so one run always yields the same sequence.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum

import numpy as np


class Stream(IntEnum):
    """Event kinds, in tie-break order."""

    CAN = 0
    SCAN = 1
    GPS = 2


@dataclass(frozen=True)
class Schedule:
    """Merged events.

    Attributes:
        t_ns: (E,) int64 simulated stamp of each event, ns, non-decreasing.
        stream: (E,) int8 :class:`Stream` of each event.
        index: (E,) int64 index of the event within its stream's arrays.
    """

    t_ns: np.ndarray
    stream: np.ndarray
    index: np.ndarray

    def __len__(self) -> int:
        return len(self.t_ns)

    def count(self, stream: Stream) -> int:
        """Number of events of one stream."""
        return int(np.count_nonzero(self.stream == stream))


def sample_times_ns(rate_hz: float, duration_s: float) -> np.ndarray:
    """(K,) int64 stamps ``round(k * 1e9 / rate)`` for all k with stamp <= duration."""
    n = int(np.floor(duration_s * rate_hz + 1e-9)) + 1
    return np.round(np.arange(n) * (1e9 / rate_hz)).astype(np.int64)


def merge(can_t_ns: np.ndarray, scan_t_ns: np.ndarray, gps_t_ns: np.ndarray) -> Schedule:
    """Merge three streams' stamps (each non-decreasing) into one :class:`Schedule`."""
    parts = [(Stream.CAN, can_t_ns), (Stream.SCAN, scan_t_ns), (Stream.GPS, gps_t_ns)]
    t = np.concatenate([np.asarray(p, dtype=np.int64) for _, p in parts])
    s = np.concatenate([np.full(len(p), k, dtype=np.int8) for k, p in parts])
    i = np.concatenate([np.arange(len(p), dtype=np.int64) for _, p in parts])
    order = np.lexsort((i, s, t))
    return Schedule(t[order], s[order], i[order])
