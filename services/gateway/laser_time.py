"""When an LMS2xx scan was taken: end-of-sweep stamps of telegrams without time. Pure.

A measured-values telegram carries no time. Its sweep ended before its first byte left
the scanner, so (all on the gateway's output clock, :class:`~services.gateway.clock.Timebase`)::

    end of sweep ~= receive time of the last byte - bytes * 10 / baud - sweep_to_send

(10 bits per byte: start, 8 data, stop). That raw estimate still carries the host's
read and scheduling jitter, and a late reader makes it late. The LMS sweeps at a fixed
period, so :class:`SweepClock` numbers the sweeps (``k``, from the telegram count: over a
serial line every sweep the scanner sends arrives, in order) and tracks the line
``end_k = a + (1 + s) k T`` with a :class:`~services.gateway.clock.ClockTracker`
(offset, and skew: the scanner's period is the nominal one only to its clock's
accuracy, 0.14 % on the ACFR ute). The stamp is that line at ``k``: late arrivals do
not move it.

Numbering: each telegram is the next sweep; after a gap in the data the parser saw
(a bad CRC, a truncated telegram, a reopened port) the number of sweeps missed is taken
from the time since the last one; when, after a silence of more than a sweep, the next
:data:`BEHIND_SAMPLES` telegrams came at the regular period but more than half a period
after the line (sweeps the scanner skipped silently; a stalled reader instead delivers a
burst, then catches up, and a sender that falls behind does so without a silence), the
numbering moves on by the sweeps missed, and a telegram more than half a period before
the line (a sweep counted twice) is numbered back (``renumbered``).

The nominal period is checked against the first :data:`PERIOD_CHECK_SAMPLES` arrival
intervals: when their median differs by more than :data:`PERIOD_TOLERANCE` (a profile
rate that is not the scanner's mode), the measured one, as a whole number of 75 Hz
sweeps, replaces it (``period_changes``).
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

from services.gateway.clock import ClockParams, ClockTracker

#: Bits on the serial line per byte (start + 8 data + stop).
BITS_PER_BYTE = 10
#: Consecutive telegrams at the regular period but later than the line by more than
#: half a period (sweeps skipped silently) that restart it.
BEHIND_SAMPLES = 3
#: Telegrams whose arrival intervals check the nominal period at the start.
PERIOD_CHECK_SAMPLES = 16
#: Relative difference between the measured and the nominal period that replaces it.
PERIOD_TOLERANCE = 0.05
#: The sweep line's skew is the nominal period's error (the scanner's own clock, 0.14 %
#: on the ACFR ute), fitted after this span of sweeps, ns, within this fraction.
SKEW_SPAN_NS = 2_000_000_000
MAX_PERIOD_ERROR = 0.01
#: The LMS2xx mirror turns at 75 Hz: every telegram period is a multiple of its sweep.
LMS_SWEEP_NS = 13_333_333


@dataclass(frozen=True)
class SweepStamp:
    """The times of one telegram (output clock, ns).

    Attributes:
        stamp_ns: end of its sweep on the tracked line (the stamp used).
        raw_ns: end of its sweep from its own receive time (before the line).
        sweep: its sweep number.
    """

    stamp_ns: int
    raw_ns: int
    sweep: int


class SweepClock:
    """End-of-sweep stamps of a serial LMS stream.

    Args:
        period_ns: nominal scan period (telegram to telegram), ns.
        baud: serial line rate, bit/s (0: bytes take no time, e.g. UDP).
        sweep_to_send_ns: time from the end of a sweep to its first byte, ns.
        params: tracker parameters (default: lateness thresholds of half a period).
    """

    def __init__(self, period_ns: int, baud: int, sweep_to_send_ns: int = 0,
                 params: ClockParams | None = None) -> None:
        if period_ns <= 0:
            raise ValueError(f"period_ns must be > 0, got {period_ns}")
        if baud < 0 or sweep_to_send_ns < 0:
            raise ValueError("baud and sweep_to_send_ns must be >= 0")
        self.period_ns = period_ns
        self.baud = baud
        self.sweep_to_send_ns = sweep_to_send_ns
        half = max(1, period_ns // 2)
        self.tracker = ClockTracker(params or ClockParams(
            late_ns=half, early_ns=half, min_span_ns=SKEW_SPAN_NS, max_skew=MAX_PERIOD_ERROR))
        self._k: int | None = None
        self._last_raw = 0
        self._behind: deque[bool] = deque(maxlen=BEHIND_SAMPLES)
        self._gap_next = False
        self._silence = False  # a silence of more than a sweep since the line was met
        self._intervals: list[int] = []
        self._period_checked = False
        self.renumbered = 0
        self.period_changes = 0

    def transmit_ns(self, n_bytes: int) -> int:
        """Time ``n_bytes`` take on the line, ns."""
        return 0 if self.baud <= 0 else n_bytes * BITS_PER_BYTE * 1_000_000_000 // self.baud

    def stamp(self, rx_end_ns: int, n_bytes: int, *, gap: bool = False) -> SweepStamp:
        """Stamp one telegram.

        Args:
            rx_end_ns: output-clock time its last byte was received, ns.
            n_bytes: its size, bytes.
            gap: the parser lost data since the previous telegram (number the sweeps
                missed from the time since then).
        """
        raw = rx_end_ns - self.transmit_ns(n_bytes) - self.sweep_to_send_ns
        gap = gap or self._gap_next
        self._gap_next = False
        if self._k is None:
            k = 0
        elif gap:
            k = self._k + max(1, self._sweeps_since(raw))
        else:
            k = self._k + 1
        if self._k is not None and not gap and self._check_period(raw - self._last_raw):
            k = 0
        k = self._renumber_if_early(k, raw)
        stamp = self.tracker.update(k * self.period_ns, raw)
        interval = raw - self._last_raw if self._k is not None else self.period_ns
        regular = abs(interval - self.period_ns) < self.period_ns // 4
        late = raw - stamp
        if interval > 1.5 * self.period_ns:
            self._silence = True  # nothing came for more than a sweep: skipped ones?
            self._behind.clear()
        elif self._silence and regular and late > self.period_ns // 2:
            self._behind.append(True)
        elif regular or interval < 0.75 * self.period_ns:
            # on the line again, or a burst (a late reader or sender catching up): no
            # sweep was skipped; a sender that falls behind without a silence is late,
            # not skipping sweeps
            self._silence = False
            self._behind.clear()
        if len(self._behind) == BEHIND_SAMPLES and all(self._behind):
            self._silence = False
            # the scanner skipped sweeps we counted as consecutive: number on from here
            k += round(late / self.period_ns)
            self.renumbered += 1
            self._behind.clear()
            stamp = self.tracker.update(k * self.period_ns, raw)
        self._k = k
        self._last_raw = raw
        return SweepStamp(stamp, raw, k)

    def _renumber_if_early(self, k: int, raw: int) -> int:
        """A telegram more than half a period before the line was numbered too high (a
        sweep counted twice): number it back onto the line."""
        f = self.tracker.fit
        if f is None or self._k is None or self.tracker.stats.samples < PERIOD_CHECK_SAMPLES:
            return k
        early = f.at(k * self.period_ns) - raw
        if early <= self.period_ns // 2:
            return k
        back = round(early / self.period_ns)
        if k - back <= self._k:
            return k  # the ones before were numbered too high too: the tracker restarts
        self.renumbered += 1
        return k - back

    def reset(self) -> None:
        """The link went down: the next telegram is numbered from the time since the last."""
        self._behind.clear()
        self._gap_next = True

    def _sweeps_since(self, raw_ns: int) -> int:
        f = self.tracker.fit
        assert self._k is not None
        if f is None:
            return round((raw_ns - self._last_raw) / self.period_ns)
        expected = f.at(self._k * self.period_ns)
        return round((raw_ns - expected) / (self.period_ns * (1.0 + f.skew)))

    def _check_period(self, interval_ns: int) -> bool:
        """Check the nominal period on the first regular intervals; True when it was
        replaced (the caller restarts the numbering)."""
        if self._period_checked:
            return False
        iv = self._intervals
        iv.append(interval_ns)
        if len(iv) > PERIOD_CHECK_SAMPLES:
            iv.pop(0)
        if len(iv) < PERIOD_CHECK_SAMPLES:
            return False
        measured = sorted(iv)[PERIOD_CHECK_SAMPLES // 2]
        if measured <= 0 or sum(abs(x - measured) <= 0.1 * measured for x in iv) \
                < 0.75 * PERIOD_CHECK_SAMPLES:
            return False  # bursts or gaps: not a regular stream yet, keep looking
        self._period_checked = True
        if abs(measured - self.period_ns) <= PERIOD_TOLERANCE * self.period_ns:
            return False
        sweeps = max(1, round(measured / LMS_SWEEP_NS))
        whole = sweeps * LMS_SWEEP_NS
        self.period_ns = whole if abs(whole - measured) <= PERIOD_TOLERANCE * measured \
            else measured
        self.period_changes += 1
        self.tracker.reset()
        self._restart()
        return True

    def _restart(self) -> None:
        self._behind.clear()
