"""Device time to the vehicle clock: a robust offset + skew tracker. Pure (time is passed in).

Every stream the gateway reads has a **local** clock: an slcan adapter's millisecond
counter, a UDP sender's stamp, a CAN sample counter or an LMS sweep index times its
nominal period. Each input is **observed** on the host (or vehicle) clock no earlier
than it happened::

    obs = local + a + s (local - t_ref) + delay,    delay >= 0

with an unknown offset ``a``, a skew ``s`` (the local clock's rate error) and a delay
that is mostly small and sometimes large (a late sender, a stalled reader, scheduling).
:class:`ClockTracker` estimates the line ``a + s (local - t_ref)`` as the lower
support line of the points ``(local, obs - local)`` over a sliding window: the linear
programme of Moon, Skelly & Towsley (1999, "Estimation and removal of clock skew from
network delay measurements"), minimise the sum of the delays subject to every delay
being >= 0. Its solution is the edge of the points' lower convex hull that spans their
mean local time (found by bisection on the slope). Late arrivals lie above the line and
do not move it; the line's offset is the smallest delay of the window, not the mean one.

The points are kept as the minimum of each ``bucket_ns`` of local time (the lower
envelope is unchanged, the hull stays small). A point far *below* the line (earlier
than possible: the device clock stepped, an index was wrong) is not used and counted
``early`` and stamped at its observation (no later than it was seen, whatever the
line says); :data:`EARLY_RESET` of them in a row restart the tracker on the new line.

:class:`VehicleClock` turns one tracked stream (the CAN bus, the vehicle's own sensor
clock) into the gateway's output time base and maps host times into it, so that every
stream ends up on one clock, also when the simulator runs faster than real time.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np

#: Consecutive early points (below the line by more than ``early_ns``) that restart it.
EARLY_RESET = 3
#: The most negative skew: the local clock advancing at 1 % of the observation clock.
MAX_SLOWDOWN = 0.99
#: Below this many buckets the line is refitted at every input.
REFIT_ALWAYS_BUCKETS = 32
#: Otherwise it is refitted when an input falls below it, and every this much local time.
REFIT_PERIOD_NS = 1_000_000_000
#: Bisection stops when the slope is known to this (1e-10: 0.1 ppb).
SLOPE_TOLERANCE = 1e-10
#: Residuals kept for the latency / jitter statistics.
STATS_SAMPLES = 512


@dataclass(frozen=True)
class ClockParams:
    """Parameters of a :class:`ClockTracker` (ns unless named otherwise).

    Attributes:
        window_ns: local time span of the points the line is fitted to.
        bucket_ns: the minimum of each bucket of local time is kept.
        min_span_ns: the skew is fitted once the points span this much; before, it is
            ``prior_skew`` (a skew from a few seconds of arrivals is mostly their lateness:
            100 ppm is 1 ms in 10 s).
        max_skew: largest |skew| accepted (clamped beyond; never below -0.99, the local
            clock must advance); 1e-3 = 1,000 ppm: a device's crystal is within 100-200
            ppm, and a sender that falls behind more and more (a loaded simulator) must
            show as late arrivals, not be taken for a slow clock. A nominal period that
            is not the device's (an LMS sweep, 0.14 % on the ACFR ute) needs more, and
            a simulator paced N times faster than real time has skew 1/N - 1.
        prior_skew: skew before enough span (0: the local clock runs at host rate).
        late_ns: an arrival later than the line by more than this is counted late.
        early_ns: a point earlier than the line by more than this is not used (see
            the module doc), once the points span ``early_after_ns`` (before, an early
            point lowers the line: a late first arrival is not an error).
    """

    window_ns: int = 60_000_000_000
    bucket_ns: int = 100_000_000
    min_span_ns: int = 10_000_000_000
    max_skew: float = 1e-3
    prior_skew: float = 0.0
    late_ns: int = 20_000_000
    early_ns: int = 20_000_000
    early_after_ns: int = 2_000_000_000

    def __post_init__(self) -> None:
        if not (self.window_ns > 0 and 0 < self.bucket_ns <= self.window_ns):
            raise ValueError("need 0 < bucket_ns <= window_ns")
        if not 0 <= self.min_span_ns <= self.window_ns:
            raise ValueError("need 0 <= min_span_ns <= window_ns")
        if not (0.0 <= self.max_skew and abs(self.prior_skew) <= self.max_skew
                and self.prior_skew > -1.0):
            raise ValueError("need 0 <= |prior_skew| <= max_skew and prior_skew > -1")
        if self.late_ns <= 0 or self.early_ns <= 0 or self.early_after_ns < 0:
            raise ValueError("late_ns and early_ns must be > 0, early_after_ns >= 0")


@dataclass(frozen=True)
class Fit:
    """The current line: ``obs = local + base_ns + offset_ns + skew * (local - ref_ns)``.

    ``base_ns`` (int) carries the large part of the offset so the float part stays
    small (epoch nanoseconds do not fit a double to the nanosecond).
    """

    base_ns: int
    offset_ns: float
    skew: float
    ref_ns: int

    def at(self, local_ns: int) -> int:
        """Observation-clock time of local time ``local_ns``, ns."""
        return local_ns + self.base_ns + int(round(self.offset_ns
                                                   + self.skew * (local_ns - self.ref_ns)))

    def local_of(self, obs_ns: int) -> int:
        """Local time observed at ``obs_ns`` on the line (the inverse of :meth:`at`)."""
        rel = obs_ns - self.base_ns - self.ref_ns  # = (1 + skew) (local - ref) + offset
        return self.ref_ns + int(round((rel - self.offset_ns) / (1.0 + self.skew)))


@dataclass
class ClockStats:
    """What a tracker saw (for health).

    Attributes:
        samples: points given. late: arrivals later than the line by ``late_ns``.
        early: points rejected as earlier than possible. resets: restarts.
    """

    samples: int = 0
    late: int = 0
    early: int = 0
    resets: int = 0


class ClockTracker:
    """Lower-envelope offset + skew of one local clock against an observation clock.

    Use :meth:`update` with each input's local time and observation time; it returns
    the input's stamp on the observation clock (the line at its local time).
    """

    def __init__(self, params: ClockParams | None = None) -> None:
        self.params = params or ClockParams()
        self.stats = ClockStats()
        self._buckets: deque[tuple[int, int, int]] = deque()  # (bucket, local, d - base)
        self._base = 0  # the first point's obs - local after a reset, ns
        self._fit: Fit | None = None
        self._next_refit_ns = 0
        self._early_run = 0
        self._residuals: deque[int] = deque(maxlen=STATS_SAMPLES)

    # ------------------------------------------------------------------ queries
    @property
    def fit(self) -> Fit | None:
        """The current line (None before the first point).

        It is refitted in :meth:`update` only (so other threads may read it): at every
        input while there are few points, then when an input falls below it (the only
        way the support line can move down) and every :data:`REFIT_PERIOD_NS` of local
        time (the window slides): the line is not refitted at every input of a 1 kHz
        stream.
        """
        return self._fit

    def stamp(self, local_ns: int) -> int:
        """Observation-clock time of ``local_ns`` on the current line (needs a point)."""
        f = self.fit
        if f is None:
            raise RuntimeError("ClockTracker.stamp before the first update")
        return f.at(local_ns)

    def latency_ns(self) -> tuple[float, float]:
        """(median, p90 - p10) of the recent arrivals' delays above the line, ns
        (the stream's latency beyond its fastest arrival, and its jitter)."""
        if not self._residuals:
            return math.nan, math.nan
        r = sorted(self._residuals)
        n = len(r)

        def q(p: float) -> float:
            return float(r[min(n - 1, int(p * (n - 1) + 0.5))])

        return q(0.5), q(0.9) - q(0.1)

    @property
    def skew(self) -> float:
        """Current skew (0 before the first point)."""
        f = self.fit
        return 0.0 if f is None else f.skew

    # ------------------------------------------------------------------ input
    def update(self, local_ns: int, obs_ns: int) -> int:
        """Add one input; return its stamp on the observation clock, ns.

        Once the points span ``early_after_ns``, an input earlier than the line by more
        than ``early_ns`` is not used for the fit (counted ``early``); after
        :data:`EARLY_RESET` in a row the tracker restarts. (Before, an early point simply
        lowers the line: a late first arrival is not an error.)
        A local time that went backwards, or jumped past the window, restarts it too.
        """
        p = self.params
        self.stats.samples += 1
        newest = self._buckets[-1][1] if self._buckets else None
        if newest is not None and (local_ns < newest - p.bucket_ns
                                   or local_ns > newest + p.window_ns):
            self.reset()
        f = self.fit
        if f is not None:
            resid = obs_ns - f.at(local_ns)
            if resid < -p.early_ns and self.span_ns() >= p.early_after_ns:
                self.stats.early += 1
                self._early_run += 1
                if self._early_run < EARLY_RESET:
                    # not on the line, but never stamped later than it was observed:
                    # the line is wrong for it (a period that is not the device's, a
                    # stepped clock), its arrival is not
                    return min(f.at(local_ns), obs_ns)
                self.reset()
                f = None
            else:
                self._early_run = 0
                if resid > p.late_ns:
                    self.stats.late += 1
        if not self._buckets:
            self._base = obs_ns - local_ns
        self._add(local_ns, obs_ns - local_ns - self._base)
        if (f is None or obs_ns < f.at(local_ns) or len(self._buckets) < REFIT_ALWAYS_BUCKETS
                or local_ns >= self._next_refit_ns):
            self._refit()
        f = self._fit
        assert f is not None
        stamp = f.at(local_ns)
        self._residuals.append(max(0, obs_ns - stamp))
        return stamp

    def reset(self) -> None:
        """Forget every point (a new line starts with the next input)."""
        if self._buckets:
            self.stats.resets += 1
        self._buckets.clear()
        self._fit = None
        self._early_run = 0

    # ------------------------------------------------------------------ internals
    def span_ns(self) -> int:
        """Local time spanned by the points, ns."""
        bk = self._buckets
        return bk[-1][1] - bk[0][1] if bk else 0

    def _add(self, local_ns: int, d: int) -> None:
        p = self.params
        b = local_ns // p.bucket_ns
        bk = self._buckets
        if bk and bk[-1][0] == b:
            if d < bk[-1][2]:
                bk[-1] = (b, local_ns, d)
        elif not bk or b > bk[-1][0]:
            bk.append((b, local_ns, d))
        else:  # an older bucket (local time slightly back): keep its minimum
            for i in range(len(bk) - 1, -1, -1):
                if bk[i][0] == b:
                    if d < bk[i][2]:
                        bk[i] = (b, local_ns, d)
                    break
        horizon = local_ns - p.window_ns
        while len(bk) > 1 and bk[0][1] < horizon:
            bk.popleft()

    def _refit(self) -> None:
        bk = self._buckets
        if not bk:
            self._fit = None
            return
        p = self.params
        ref = bk[-1][1]
        self._next_refit_ns = ref + REFIT_PERIOD_NS
        t = np.array([b[1] - ref for b in bk], dtype=np.float64)  # relative: exact floats
        d = np.array([b[2] for b in bk], dtype=np.float64)
        span = t[-1] - t[0]
        if len(t) < 2 or span < p.min_span_ns:
            skew = p.prior_skew
        else:
            skew = support_slope(t, d, -min(p.max_skew, MAX_SLOWDOWN), p.max_skew)
        self._fit = Fit(self._base, float(np.min(d - skew * t)), skew, ref)


def support_slope(t: np.ndarray, d: np.ndarray, lo: float, hi: float) -> float:
    """Slope in ``[lo, hi]`` of the support line under the points ``(t, d)`` that is
    highest at their mean ``t`` (the Moon et al. LP).

    ``f(s) = min_i (d_i - s (t_i - mean t))`` is concave; its slope at ``s`` is
    ``-(t_i* - mean t)`` for the point ``i*`` the line rests on, so the maximum is where
    that point crosses the mean: found by bisection, each step one vectorised min.
    """
    tc = t - t.mean()

    def rising(s: float) -> bool:
        return bool(tc[int(np.argmin(d - s * tc))] < 0.0)

    if not rising(lo):
        return lo
    if rising(hi):
        return hi
    while hi - lo > SLOPE_TOLERANCE:
        mid = 0.5 * (lo + hi)
        if rising(mid):
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)


#: Output time bases of the gateway (``clock.time_base``).
TIME_BASES = ("host", "device")


class Timebase:
    """The gateway's output clock, fed by one reference stream (the CAN bus).

    - ``host`` (a vehicle): every stamp is an estimate of the host (``time.time_ns``)
      time at which the sample was taken: device times go through their stream's
      tracker, so a late arrival is not a late stamp and a skewed device clock is
      corrected.
    - ``device`` (a simulator running N times faster or slower than real time): stamps
      are on the reference device's own clock, shifted so that its zero (the
      simulation's start) is at its host time on the tracked line (the fastest
      arrivals; fixed once the line spans ``min_span_ns``), as the simulator stamps its
      ground truth; host receive times of the other streams are mapped onto it through
      the reference's tracker (``local = (host - offset) / (1 + skew)``).

    Without a reference input yet (or none at all), both bases are the host clock.
    :meth:`from_reference` is called by one thread (the CAN link's); :meth:`from_host`
    may be called by others (it reads one snapshot of the line).

    Args:
        mode: one of :data:`TIME_BASES`.
        params: the reference tracker's parameters (``device`` needs a skew range that
            holds the simulator's speed-up: ``max_skew`` up to 0.99).
    """

    #: Reference tracker of ``device`` mode: any speed-up, skew fitted after 0.2 s.
    DEVICE_PARAMS = ClockParams(window_ns=20_000_000_000, bucket_ns=20_000_000,
                                min_span_ns=200_000_000, early_after_ns=200_000_000,
                                max_skew=100.0)

    def __init__(self, mode: str = "host", params: ClockParams | None = None) -> None:
        if mode not in TIME_BASES:
            raise ValueError(f"time base {mode!r}: expected one of {TIME_BASES}")
        self.mode = mode
        if params is None and mode == "device":
            params = self.DEVICE_PARAMS
        self.reference = ClockTracker(params)
        self._shift_ns: int | None = None  # device mode: output = local + shift
        self._anchor_ns: int | None = None  # local time the shift is taken at, until frozen
        self._resets = 0
        self._last: tuple[int, int] | None = None  # (output, host) of the last reference input
        self._fit: Fit | None = None

    def from_reference(self, local_ns: int, obs_ns: int) -> int:
        """Stamp of a reference-stream input (device time ``local_ns``, observed on the
        host at ``obs_ns``); updates the reference tracker."""
        host = self.reference.update(local_ns, obs_ns)
        self._fit = self.reference.fit  # one atomic read for the other threads
        if self.mode == "host":
            return host
        f = self._fit
        assert f is not None
        if self.reference.stats.resets != self._resets and self._last is not None:
            # the device clock restarted: continue the output from where it was
            out0, host0 = self._last
            self._shift_ns = out0 + max(0, host - host0) - local_ns
            self._anchor_ns = None
        elif self._anchor_ns is None and self._shift_ns is None:
            self._anchor_ns = 0
        if self._anchor_ns is not None:
            # the device clock's zero (a simulator's start: what its ground truth is
            # stamped from) sits at its host time on the tracked line (the fastest
            # arrivals), not at the first frame's arrival; before the line has its span
            # (and its skew), the first arrival stands in
            if self.reference.span_ns() >= self.reference.params.min_span_ns:
                self._shift_ns = f.at(self._anchor_ns) - self._anchor_ns
                self._anchor_ns = None
            elif self._shift_ns is None:
                self._shift_ns = host - local_ns
        self._resets = self.reference.stats.resets
        assert self._shift_ns is not None
        out = local_ns + self._shift_ns
        self._last = (out, host)
        return out

    def from_host(self, host_ns: int) -> int:
        """The output-clock time of host time ``host_ns``."""
        f, shift = self._fit, self._shift_ns
        if self.mode == "host" or f is None or shift is None:
            return host_ns
        return f.local_of(host_ns) + shift

    def scale(self) -> float:
        """Output-clock seconds per host second (1 in ``host`` mode)."""
        return 1.0 if self.mode == "host" else 1.0 / (1.0 + self.reference.skew)


class WrappingClock:
    """Unwraps a device clock that counts modulo ``modulo_ns`` (an slcan adapter's
    milliseconds wrap every minute) into a continuous local time, ns.

    Each reading is placed within half a period of the previous one, so readings more
    than half a period apart (a long outage) are ambiguous; the tracker then sees a
    jump and restarts.
    """

    def __init__(self, modulo_ns: int) -> None:
        if modulo_ns <= 0:
            raise ValueError(f"modulo_ns must be > 0, got {modulo_ns}")
        self.modulo_ns = modulo_ns
        self._last: int | None = None  # last unwrapped value

    def unwrap(self, raw_ns: int) -> int:
        """Continuous local time of a reading in ``[0, modulo_ns)``."""
        m = self.modulo_ns
        if self._last is None:
            self._last = raw_ns % m
            return self._last
        delta = (raw_ns - self._last) % m
        if delta > m // 2:
            delta -= m
        self._last += delta
        return self._last
