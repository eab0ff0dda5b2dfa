"""Health bookkeeping of one service process (pure: time is an argument).

:class:`HealthState` collects cumulative counts, drops by reason, metrics, the last
error and per-stream message counts; :meth:`HealthState.snapshot` turns them into a
:class:`protocol.messages.Health` with the rates measured over the period since the
previous snapshot. It is thread-safe (Zenoh callbacks run on Zenoh's threads).

Status rules (evaluated at each snapshot):

- ``error``: an error was recorded (:meth:`HealthState.error`) within the last
  :data:`ERROR_HOLD_PERIODS` periods, or a status of ``error`` was forced.
- ``degraded``: an input was dropped in the last period, or a watched input stream ran
  below its minimum rate over the last period (after the first period), or
  ``degraded`` was forced.
- ``ok`` otherwise.
"""

from __future__ import annotations

import math
import threading
from dataclasses import dataclass

from protocol.messages import HEALTH_STATUSES, Header, Health

#: An error keeps the status at ``error`` for this many health periods.
ERROR_HOLD_PERIODS = 3
#: Longest last-error text carried in a health message, characters.
MAX_ERROR_CHARS = 400
#: Largest cumulative count on the wire (u64).
_MAX_COUNT = 2**64 - 1


@dataclass
class _Watch:
    """Minimum rate of an input stream, Hz (0 = not checked)."""

    min_rate_hz: float


class HealthState:
    """Counters and status of one node.

    Args:
        service: node name carried in the health message.
        instance: process instance id.
        start_ns: process start time, ns (the uptime origin; any monotonic clock).
    """

    def __init__(self, service: str, instance: str, start_ns: int) -> None:
        self.service = service
        self.instance = instance
        self._start_ns = start_ns
        self._lock = threading.Lock()
        self._counts: dict[str, int] = {}
        self._drops: dict[str, int] = {}
        self._metrics: dict[str, float] = {}
        self._last_error = ""
        self._error_periods_left = 0
        self._drops_in_period = 0
        self._forced: str | None = None
        self._in: dict[str, int] = {}
        self._out: dict[str, int] = {}
        self._watch: dict[str, _Watch] = {}
        self._period_start_ns = start_ns
        self._periods = 0
        self._seq = 0

    # ---------------------------------------------------------------- recording
    def count(self, name: str, n: int = 1) -> None:
        """Add ``n`` to the cumulative count ``name`` (e.g. ``scans_in``)."""
        with self._lock:
            self._counts[name] = min(self._counts.get(name, 0) + n, _MAX_COUNT)

    def drop(self, reason: str, n: int = 1, detail: str = "") -> None:
        """Count ``n`` dropped inputs for ``reason``; ``detail`` becomes the last error text."""
        with self._lock:
            self._drops[reason] = min(self._drops.get(reason, 0) + n, _MAX_COUNT)
            self._drops_in_period += n
            if detail:
                self._last_error = f"{reason}: {detail}"[:MAX_ERROR_CHARS]

    def error(self, text: str) -> None:
        """Record an error: it becomes the last error and the status is ``error`` a while."""
        with self._lock:
            self._last_error = text[:MAX_ERROR_CHARS]
            self._error_periods_left = ERROR_HOLD_PERIODS

    def note(self, text: str) -> None:
        """Make ``text`` the last error without changing the status (the caller sets it:
        e.g. a link outage that already made the node ``degraded``)."""
        with self._lock:
            self._last_error = text[:MAX_ERROR_CHARS]

    def metric(self, name: str, value: float) -> None:
        """Set the latest value of metric ``name`` (NaN allowed, inf is not sent)."""
        with self._lock:
            self._metrics[name] = float(value)

    def set_status(self, status: str | None) -> None:
        """Force the status (``ok``/``degraded``/``error``) or ``None`` for the rules."""
        if status is not None and status not in HEALTH_STATUSES:
            raise ValueError(f"status {status!r} is not one of {HEALTH_STATUSES}")
        with self._lock:
            self._forced = status

    def watch_input(self, stream: str, min_rate_hz: float) -> None:
        """Mark ``stream`` as an input expected at >= ``min_rate_hz`` (0 = not checked)."""
        with self._lock:
            self._watch[stream] = _Watch(min_rate_hz)
            self._in.setdefault(stream, 0)

    def message_in(self, stream: str, n: int = 1) -> None:
        """Count ``n`` messages received on ``stream`` (for the in-rate)."""
        with self._lock:
            self._in[stream] = self._in.get(stream, 0) + n

    def message_out(self, stream: str, n: int = 1) -> None:
        """Count ``n`` messages sent on ``stream`` (for the out-rate)."""
        with self._lock:
            self._out[stream] = self._out.get(stream, 0) + n

    # ---------------------------------------------------------------- reading
    @property
    def last_error(self) -> str:
        """Text of the most recent error or drop detail, "" if none."""
        with self._lock:
            return self._last_error

    def counts(self) -> dict[str, int]:
        """Copy of the cumulative counts."""
        with self._lock:
            return dict(self._counts)

    def drops(self) -> dict[str, int]:
        """Copy of the cumulative drops by reason."""
        with self._lock:
            return dict(self._drops)

    def snapshot(self, now_ns: int, stamp_ns: int) -> Health:
        """Close the current period at ``now_ns`` and return the health message.

        Args:
            now_ns: current time on the clock of ``start_ns``, ns.
            stamp_ns: header stamp (wall-clock time of the snapshot), ns.
        """
        with self._lock:
            return self._build(now_ns, stamp_ns, close=True)

    def latest(self, now_ns: int, stamp_ns: int) -> Health:
        """Health as of now without closing the period (rates over the open period)."""
        with self._lock:
            return self._build(now_ns, stamp_ns, close=False)

    def _build(self, now_ns: int, stamp_ns: int, *, close: bool) -> Health:
        elapsed_s = max((now_ns - self._period_start_ns) * 1e-9, 1e-9)
        rates_in = {k: v / elapsed_s for k, v in self._in.items()}
        rates_out = {k: v / elapsed_s for k, v in self._out.items()}
        slow = self._periods > 0 and any(
            w.min_rate_hz > 0 and rates_in.get(s, 0.0) < w.min_rate_hz
            for s, w in self._watch.items()
        )
        if self._forced is not None:
            status = self._forced
        elif self._error_periods_left > 0:
            status = "error"
        elif self._drops_in_period > 0 or slow:
            status = "degraded"
        else:
            status = "ok"
        msg = Health(
            Header(stamp_ns, self._seq, self.service, True),
            service=self.service,
            instance=self.instance,
            status=status,
            uptime_s=max(0.0, (now_ns - self._start_ns) * 1e-9),
            rates_in=rates_in,
            rates_out=rates_out,
            counts=dict(self._counts),
            drops=dict(self._drops),
            metrics={k: v for k, v in self._metrics.items() if not math.isinf(v)},
            last_error=self._last_error,
        )
        if close:
            self._seq = (self._seq + 1) % 2**32
            self._in = dict.fromkeys(self._in, 0)
            self._out = dict.fromkeys(self._out, 0)
            self._drops_in_period = 0
            self._error_periods_left = max(0, self._error_periods_left - 1)
            self._period_start_ns = now_ns
            self._periods += 1
        return msg
