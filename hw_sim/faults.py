"""Link faults of the simulated vehicle, on a schedule of simulated time (``natnav sim
--faults``): for fault campaigns (``bench/faults.py``).

A plan is a comma-separated list of ``KIND@START+DURATION[:RATE]`` (seconds of
simulated time from the run's first event)::

    laser-cut@18+2,can-cut@23+2,can-foreign@28+5:2000,laser-garbage@34+2:5000

- ``laser-cut``, ``can-cut``: the link carries nothing (a cable pulled): telegrams or
  frames due meanwhile are not sent (counted ``cut``);
- ``can-foreign``: frames that are not the vehicle's (ids of another ECU, extended and
  remote ids... here standard and extended data frames of ids outside the DBC) at RATE
  frames/s (default 2000) besides the vehicle's;
- ``laser-garbage``: RATE random bytes/s (default 5000) on the laser line between the
  telegrams (the gateway must find every telegram among them).

The sinks wrap the real ones (:class:`FaultyCanSink`, :class:`FaultyByteSink`); the
player's device time (``t_ns``) decides what is due (the CAN device's from the first CAN
sample, the laser's from the first event: the same on a simulated run, where every
stream starts at 0). Pure apart from the wrapped sink.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from hw_sim.transports.base import ByteSink, CanSink, SinkStats

KINDS = ("laser-cut", "can-cut", "can-foreign", "laser-garbage")
#: Default rates: foreign frames/s, garbage bytes/s.
DEFAULT_RATE = {"can-foreign": 2000.0, "laser-garbage": 5000.0}
#: Ids the foreign frames use (none in the vehicle DBC): standard, then extended.
FOREIGN_STANDARD_IDS = (0x321, 0x7DF, 0x1A0, 0x400)
FOREIGN_EXTENDED_IDS = (0x18FEF100, 0x0CF00400)


@dataclass(frozen=True)
class Fault:
    """One fault: ``kind`` from ``start_s`` for ``duration_s`` (simulated time), at
    ``rate`` (frames/s or bytes/s; 0 for cuts)."""

    kind: str
    start_s: float
    duration_s: float
    rate: float = 0.0

    @property
    def end_s(self) -> float:
        return self.start_s + self.duration_s

    def active(self, t_s: float) -> bool:
        return self.start_s <= t_s < self.end_s

    def text(self) -> str:
        rate = f":{self.rate:g}" if self.rate else ""
        return f"{self.kind}@{self.start_s:g}+{self.duration_s:g}{rate}"


@dataclass(frozen=True)
class FaultPlan:
    """The faults of one run, parsed from ``natnav sim --faults``."""

    faults: tuple[Fault, ...] = ()

    @classmethod
    def parse(cls, text: str) -> FaultPlan:
        """``"laser-cut@18+2,can-foreign@28+5:2000"``; raises ValueError."""
        out = []
        for item in (p.strip() for p in text.split(",")):
            if not item:
                continue
            kind, at, rest = item.partition("@")
            span, _, rate_text = rest.partition(":")
            start, plus, dur = span.partition("+")
            try:
                if kind not in KINDS or not at or not plus:
                    raise ValueError
                f = Fault(kind, float(start), float(dur),
                          float(rate_text) if rate_text else DEFAULT_RATE.get(kind, 0.0))
            except ValueError:
                raise ValueError(f"fault {item!r}: expected KIND@START+DURATION[:RATE] with KIND "
                                 f"one of {', '.join(KINDS)}") from None
            if not (f.start_s >= 0 and f.duration_s > 0 and math.isfinite(f.end_s)
                    and f.rate >= 0):
                raise ValueError(f"fault {item!r}: need START >= 0, DURATION > 0, RATE >= 0")
            out.append(f)
        return cls(tuple(out))

    def of(self, *kinds: str) -> list[Fault]:
        return [f for f in self.faults if f.kind in kinds]

    def text(self) -> str:
        return ",".join(f.text() for f in self.faults)


@dataclass
class FaultStats:
    """What the faults did: sends cut, foreign frames, garbage bytes."""

    cut: int = 0
    foreign_frames: int = 0
    garbage_bytes: int = 0
    by_kind: dict[str, int] = field(default_factory=dict)


class FaultyCanSink:
    """A CAN sink with the plan's ``can-cut`` and ``can-foreign`` faults."""

    def __init__(self, sink: CanSink, plan: FaultPlan, seed: int = 0) -> None:
        self.sink = sink
        self.cuts = plan.of("can-cut")
        self.floods = plan.of("can-foreign")
        self.faults = FaultStats()
        self._owed: dict[Fault, float] = {}
        self._last_t: int | None = None
        self._rng = np.random.default_rng(seed)
        import inspect  # the slcan adapter sends extended ids too; a SocketCAN sink not

        self._extended = "extended" in inspect.signature(sink.send).parameters

    @property
    def stats(self) -> SinkStats:
        return self.sink.stats

    def send(self, arbitration_id: int, data: bytes, t_ns: int | None = None) -> bool:
        t_s = (t_ns or 0) / 1e9
        self._flood(t_ns)
        if any(f.active(t_s) for f in self.cuts):
            self.faults.cut += 1
            return False
        return self.sink.send(arbitration_id, data, t_ns=t_ns)

    def _flood(self, t_ns: int | None) -> None:
        """Send the foreign frames due since the last call (at the flood's rate)."""
        if t_ns is None:
            return
        last, self._last_t = self._last_t, t_ns
        if last is None or t_ns <= last:
            return
        for f in self.floods:
            lo, hi = max(last / 1e9, f.start_s), min(t_ns / 1e9, f.end_s)
            if hi <= lo:
                continue
            owed = self._owed.get(f, 0.0) + (hi - lo) * f.rate
            n = int(owed)
            self._owed[f] = owed - n
            for k in range(n):
                i = self.faults.foreign_frames + k
                data = self._rng.bytes(8)
                if i % 5 == 4 and self._extended:  # one in five an extended id
                    self.sink.send(FOREIGN_EXTENDED_IDS[i % len(FOREIGN_EXTENDED_IDS)], data,
                                   t_ns=t_ns, extended=True)  # type: ignore[call-arg]
                    continue
                self.sink.send(FOREIGN_STANDARD_IDS[i % len(FOREIGN_STANDARD_IDS)], data,
                               t_ns=t_ns)
            self.faults.foreign_frames += n

    def describe(self) -> str:
        return self.sink.describe()

    def close(self) -> None:
        self.sink.close()

    def __getattr__(self, name: str) -> object:  # wait_open, ... of the real sink
        return getattr(self.sink, name)


class FaultyByteSink:
    """A laser sink with the plan's ``laser-cut`` and ``laser-garbage`` faults."""

    def __init__(self, sink: ByteSink, plan: FaultPlan, seed: int = 0) -> None:
        self.sink = sink
        self.cuts = plan.of("laser-cut")
        self.garbage = plan.of("laser-garbage")
        self.faults = FaultStats()
        self._last_t: int | None = None
        self._rng = np.random.default_rng(seed + 1)

    @property
    def stats(self) -> SinkStats:
        return self.sink.stats

    def delay_ns(self, n_bytes: int) -> int:
        return self.sink.delay_ns(n_bytes)

    def send(self, data: bytes, t_ns: int | None = None) -> bool:
        t_s = (t_ns or 0) / 1e9
        last, self._last_t = self._last_t, t_ns
        if any(f.active(t_s) for f in self.cuts):
            self.faults.cut += 1
            return False
        junk = b""
        if t_ns is not None and last is not None and t_ns > last:
            for f in self.garbage:
                lo, hi = max(last / 1e9, f.start_s), min(t_ns / 1e9, f.end_s)
                if hi > lo:
                    junk += self._rng.bytes(int((hi - lo) * f.rate))
        if junk:
            self.faults.garbage_bytes += len(junk)
            self.sink.send(junk, t_ns=t_ns)
        return self.sink.send(data, t_ns=t_ns)

    def describe(self) -> str:
        return self.sink.describe()

    def close(self) -> None:
        self.sink.close()

    def __getattr__(self, name: str) -> object:
        return getattr(self.sink, name)
