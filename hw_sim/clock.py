"""Pacing of simulated time against the wall clock: real time, scaled (xN) or fast.

:class:`ClockMode` is pure (parsing); :class:`Pacer` reads the monotonic clock and
sleeps, and is the only place in hw_sim that does so. The clock functions are
arguments so the pacer can be tested with a fake clock.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

#: Longest single sleep, s (keeps a stop request responsive).
MAX_SLEEP_S = 0.05


@dataclass(frozen=True)
class ClockMode:
    """How simulated time maps to wall time.

    Attributes:
        kind: ``"realtime"``, ``"scaled"`` or ``"fast"``.
        scale: simulated seconds per wall second (1 for real time, inf for fast).
    """

    kind: str
    scale: float

    @classmethod
    def parse(cls, text: str) -> ClockMode:
        """``"realtime"``, ``"scaled:N"`` (N > 0, e.g. ``scaled:4`` = 4x) or ``"fast"``.

        Raises:
            ValueError: anything else.
        """
        if text == "realtime":
            return cls("realtime", 1.0)
        if text == "fast":
            return cls("fast", float("inf"))
        if text.startswith("scaled:"):
            try:
                n = float(text.split(":", 1)[1])
            except ValueError:
                n = -1.0
            if n > 0 and n != float("inf"):
                return cls("scaled", n)
        raise ValueError(f"clock {text!r}: expected realtime, scaled:N (N > 0) or fast")


class Pacer:
    """Waits until the wall clock reaches each simulated stamp.

    Args:
        mode: the clock mode.
        stop: optional event; a wait returns early (False) once it is set.
        now_ns: monotonic clock, ns.
        sleep: sleep function, s.
    """

    def __init__(
        self,
        mode: ClockMode,
        stop: threading.Event | None = None,
        now_ns: Callable[[], int] = time.monotonic_ns,
        sleep: Callable[[float], None] = time.sleep,
    ) -> None:
        self.mode = mode
        self.stop = stop or threading.Event()
        self._now = now_ns
        self._sleep = sleep
        self._wall0: int | None = None
        self._sim0 = 0
        #: Largest lateness seen, ns (how far behind schedule an event went out).
        self.max_late_ns = 0

    def start(self, sim_t0_ns: int = 0) -> None:
        """Anchor simulated ``sim_t0_ns`` to now."""
        self._wall0 = self._now()
        self._sim0 = sim_t0_ns

    def wall_target_ns(self, sim_t_ns: int) -> int:
        """Monotonic wall time at which ``sim_t_ns`` is due."""
        if self._wall0 is None:
            self.start(sim_t_ns)
        assert self._wall0 is not None
        return self._wall0 + int(round((sim_t_ns - self._sim0) / self.mode.scale))

    def pause(self, wall_s: float) -> bool:
        """Sleep ``wall_s`` seconds of wall time (a stalled sender); False if stopped."""
        end = self._now() + int(wall_s * 1e9)
        while True:
            left = end - self._now()
            if self.stop.is_set():
                return False
            if left <= 0:
                return True
            self._sleep(min(left / 1e9, MAX_SLEEP_S))

    def wait_until(self, sim_t_ns: int) -> bool:
        """Sleep until ``sim_t_ns`` is due (no wait in fast mode); False if stopped."""
        if self.stop.is_set():
            return False
        if self.mode.kind == "fast":
            return True
        target = self.wall_target_ns(sim_t_ns)
        while True:
            left = target - self._now()
            if left <= 0:
                self.max_late_ns = max(self.max_late_ns, -left)
                return not self.stop.is_set()
            if self.stop.is_set():
                return False
            self._sleep(min(left / 1e9, MAX_SLEEP_S))
