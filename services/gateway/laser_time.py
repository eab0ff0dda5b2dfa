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

The nominal period is checked on the first :data:`PERIOD_CHECK_SAMPLES` telegrams (and
:data:`PERIOD_CHECK_SPAN_NS`) of a regular stream: their period is measured as the slope of their lower support line (the
tracker's estimator, robust to late arrivals, not the median interval: with 20 ms of
jitter at 5 Hz that is off by 1-3 %). When it differs from the nominal by more than
:data:`KEEP_NOMINAL` (a profile rate that is not the scanner's mode, or not its rate), the
measured period, as a whole number of 75 Hz sweeps when it is one, replaces it
(``period_changes``) and the sweep line is refitted at once on those telegrams. Either
way what is left is within the sweep line's skew bound (:data:`MAX_PERIOD_ERROR`), which
the line fits.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np

from services.gateway.clock import MAX_SLOWDOWN, ClockParams, ClockTracker, support_slope

#: Bits on the serial line per byte (start + 8 data + stop).
BITS_PER_BYTE = 10
#: Consecutive telegrams at the regular period but later than the line by more than
#: half a period (sweeps skipped silently) that restart it.
BEHIND_SAMPLES = 3
#: Telegrams, and their span (ns), on which the nominal period is checked at the start.
PERIOD_CHECK_SAMPLES = 16
PERIOD_CHECK_SPAN_NS = 1_000_000_000
#: Before the check, from this many telegrams on, the stamps are on the likeliest period
#: (the nominal or a whole number of sweeps, :meth:`SweepClock._sweep_guess_stamp`).
SWEEP_GUESS_SAMPLES = 4
#: ... when its envelope leaves less than this fraction of the nominal's delay above it
#: (a scanner between two whole numbers of sweeps, not an LMS mode, keeps the nominal).
SWEEP_GUESS_GAIN = 0.5
#: The sweep line's skew is the nominal period's error (the scanner's own clock, 0.14 %
#: on the ACFR ute), fitted after this span of sweeps, ns, within this fraction (wider
#: would take a sender that falls behind for a slower scanner).
SKEW_SPAN_NS = 2_000_000_000
MAX_PERIOD_ERROR = 0.01
#: A measured period within this fraction of the nominal (or of a whole number of
#: sweeps) keeps it: half the skew bound, the other half for the measurement's own error
#: (within 0.5 % with 20 ms of jitter at 5 Hz, 5 ms at 37.5 Hz).
KEEP_NOMINAL = MAX_PERIOD_ERROR / 2
#: Largest nominal-to-measured period ratio the check can see (a 75 Hz scanner on a
#: profile of 0.75 Hz).
MAX_PERIOD_RATIO = 100.0
#: The check's telegrams must be regular: this fraction of their intervals within
#: :data:`REGULAR_FRACTION` of the median (a reader's burst or a gap is not).
REGULAR_SHARE = 0.75
REGULAR_FRACTION = 0.25
#: ... and none longer than this many median intervals.
SILENCE_INTERVALS = 1.5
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
        self._recent: deque[int] = deque()  # raw ends of the telegrams in a row to check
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
        if gap:
            self._recent.clear()
        if not self._period_checked:
            rc = self._recent
            rc.append(raw)
            while len(rc) > PERIOD_CHECK_SAMPLES and rc[-1] - rc[1] >= PERIOD_CHECK_SPAN_NS:
                rc.popleft()
        renumbered_from = self._check_period()
        if renumbered_from is not None:
            k = renumbered_from  # the line was refitted on the ones before
        k = self._renumber_if_early(k, raw)
        stamp = self.tracker.update(k * self.period_ns, raw)
        if not self._period_checked and len(self._recent) >= SWEEP_GUESS_SAMPLES:
            stamp = self._sweep_guess_stamp(stamp)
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

    def _sweep_guess_stamp(self, line_stamp: int) -> int:
        """Before the period check: the stamp of the newest telegram on the lower envelope
        of the telegrams so far at a whole number of sweeps near their median interval
        when that envelope leaves clearly less delay above it than the nominal period's
        (:data:`SWEEP_GUESS_GAIN`; an LMS period is a whole number of sweeps, so a few
        telegrams tell a profile rate that is not the scanner's mode: the nominal line
        would date each of them a period error late). ``line_stamp``: the nominal
        line's stamp, kept otherwise."""
        raw = np.array(self._recent, dtype=np.int64)
        rel = (raw - raw[0]).astype(np.float64)
        i = np.arange(len(raw), dtype=np.float64)
        sweeps = round(float(np.median(np.diff(raw))) / LMS_SWEEP_NS)
        def cost(period: float) -> float:
            d = rel - i * period
            return float(np.mean(d - d.min()))

        nominal = cost(float(self.period_ns))
        best, best_cost = min(((float(n * LMS_SWEEP_NS), cost(n * LMS_SWEEP_NS))
                               for n in range(max(1, sweeps - 1), sweeps + 2)),
                              key=lambda pc: pc[1])
        if not best_cost < SWEEP_GUESS_GAIN * nominal:
            return line_stamp  # no whole number of sweeps fits clearly better
        d = rel - i * best
        return int(raw[0]) + int(round(float(d.min()) + i[-1] * best))

    def _check_period(self) -> int | None:
        """Check the nominal period on the first :data:`PERIOD_CHECK_SAMPLES` telegrams in
        a row (and :data:`PERIOD_CHECK_SPAN_NS`) of a regular stream. When it is
        replaced, the line is refitted on those telegrams but the last, numbered from 0,
        and the last one's number is returned (None: not replaced)."""
        rc = self._recent
        if (self._period_checked or len(rc) < PERIOD_CHECK_SAMPLES
                or rc[-1] - rc[0] < PERIOD_CHECK_SPAN_NS):
            return None
        raw = np.array(self._recent, dtype=np.int64)
        iv = np.diff(raw)
        med = float(np.median(iv))
        if (med <= 0 or np.mean(np.abs(iv - med) <= REGULAR_FRACTION * med) < REGULAR_SHARE
                or iv.max() > SILENCE_INTERVALS * med):
            # bursts, or a silence (a sweep skipped, numbered as the next): not a regular
            # stream yet, keep looking
            return None
        self._period_checked = True
        t = np.arange(len(raw), dtype=np.float64) * self.period_ns
        rel = (raw - raw[0]).astype(np.float64) - t
        measured = self.period_ns * (1.0 + support_slope(t, rel, -MAX_SLOWDOWN, MAX_PERIOD_RATIO))
        if abs(measured - self.period_ns) <= KEEP_NOMINAL * self.period_ns:
            rc.clear()
            return None
        whole = max(1, round(measured / LMS_SWEEP_NS)) * LMS_SWEEP_NS
        self.period_ns = whole if abs(whole - measured) <= KEEP_NOMINAL * measured \
            else int(round(measured))
        self.period_changes += 1
        self.tracker.reset()
        self._restart()
        for i, r in enumerate(raw[:-1]):
            self.tracker.update(i * self.period_ns, int(r))
        self.tracker.stats.samples -= len(raw) - 1  # counted once, before
        rc.clear()
        return len(raw) - 1

    def _restart(self) -> None:
        self._behind.clear()
