"""Play a :class:`~hw_sim.sim.Run` (simulated or logged) onto the sinks with pacing.

The run's merged schedule fixes the order; the pacer fixes when. CAN frames go out as
packed in the run; laser words become LMS 0xB0 telegrams
(:func:`protocol.lms.encode_measured_values`), each sent its sink's ``delay_ns`` after its
sweep (the scanner's output delay and, on a serial line, its bytes at the baud); GPS
fixes become :class:`~protocol.messages.GroundTruth` messages stamped
``stamp_base_ns + t_sim``.

**Device time.** Every sink is given the simulated time of what it sends (``t_ns``): the
slcan adapter serves it as its Lawicel timestamps, the UDP laser sink in its stamped
carriage. A sender that falls behind (``stall``, or a busy machine) then delays the bytes
but not their device time. The CAN device's zero is the run's first CAN sample, and the
ground truth is stamped on that clock (``stamp_base_ns`` + the wall time the first CAN
sample is due after the first event + simulated time since it): a gateway that counts
samples (socketcan carries no device time) numbers from there, so its time base is the
truth's also when a fix or a scan came first, at any pace. The laser's device time is
from the run's first event (its own clock: never negative in the carriage).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Protocol

from hw_sim.clock import Pacer
from hw_sim.schedule import Stream, merge
from hw_sim.sim import Run
from hw_sim.transports.base import ByteSink, CanSink
from protocol.lms import encode_measured_values
from protocol.messages import GroundTruth, Header


class TruthSink(Protocol):
    """Where ground-truth messages go."""

    def send(self, msg: GroundTruth) -> bool:
        """Publish one message."""
        ...


@dataclass
class PlayStats:
    """What :func:`play` did.

    Attributes:
        events: events handled (all streams). can_frames, scans, fixes: per stream.
        wall_s: wall time from first to last event, s. sim_s: simulated span, s.
        max_late_s: largest lateness of an event against its due time, s.
        stopped: True when a stop request ended the run early.
    """

    events: int = 0
    can_frames: int = 0
    scans: int = 0
    fixes: int = 0
    wall_s: float = 0.0
    sim_s: float = 0.0
    max_late_s: float = 0.0
    stopped: bool = False
    by_stream: dict[str, int] = field(default_factory=dict)


def truth_message(run: Run, k: int, seq: int, stamp_ns: int) -> GroundTruth:
    """The ground-truth message of fix ``k`` of ``run``."""
    phi = float(run.gps_phi_rad[k])
    return GroundTruth(
        Header(stamp_ns=stamp_ns, seq=seq % (1 << 32), source="hw_sim"),
        x_m=float(run.gps_xy_m[k, 0]),
        y_m=float(run.gps_xy_m[k, 1]),
        phi_rad=phi if math.isfinite(phi) else math.nan,
        sigma_m=float(run.gps_sigma_m[k]),
    )


@dataclass(frozen=True)
class Stall:
    """A sender that stops ``stall_s`` of wall time every ``every_s`` of simulated time
    (``natnav sim --stall 0.3/5``): what fell due meanwhile goes out late, at once."""

    stall_s: float
    every_s: float

    @classmethod
    def parse(cls, text: str) -> Stall:
        """``"S/EVERY"`` seconds, e.g. ``"0.3/5"``; raises ValueError."""
        try:
            a, b = (float(x) for x in text.split("/"))
        except ValueError:
            raise ValueError(f"stall {text!r}: expected S/EVERY in seconds, e.g. 0.3/5") from None
        if not (a > 0 and b > a and math.isfinite(b)):
            raise ValueError(f"stall {text!r}: need 0 < S < EVERY")
        return cls(a, b)


def play(
    run: Run,
    pacer: Pacer,
    *,
    can: CanSink | None = None,
    laser: ByteSink | None = None,
    truth: TruthSink | None = None,
    stamp_base_ns: int | None = None,
    stall: Stall | None = None,
) -> PlayStats:
    """Send every event of ``run`` in schedule order, paced by ``pacer``.

    Args:
        run: the streams.
        pacer: when each event is due; its ``stop`` event ends the run early.
        can, laser, truth: sinks; None skips that stream.
        stamp_base_ns: the wall time of the first event (``time.time_ns()`` clock),
            default now; the ground truth is stamped from it on the CAN device's clock
            (module doc): in ``realtime`` mode its stamps track real time.
        stall: make the sender stop now and then (a late sender, for tests).
    """
    laser_delay = 0
    if laser is not None and len(run.scan_t_s):
        laser_delay = int(laser.delay_ns(len(encode_measured_values(run.range_words[0]))))
    sched = merge(run.can_t_ns, run.scan_t_ns + laser_delay, run.gps_t_ns)
    stats = PlayStats()
    if not len(sched):
        return stats
    base = time.time_ns() if stamp_base_ns is None else stamp_base_ns
    t_first = int(sched.t_ns[0])
    # the CAN device's zero (see the module doc), on the truth's clock
    t_zero = int(run.can_t_ns[0]) if len(run.can_t_ns) else t_first
    truth_zero = base + (0 if math.isinf(pacer.mode.scale)
                         else int(round((t_zero - t_first) / pacer.mode.scale)))
    pacer.start(t_first)
    wall0 = time.monotonic()
    can_ids = run.can_id.tolist()
    next_stall = t_first + int(stall.every_s * 1e9) if stall else None
    for t_ns, stream, idx in zip(sched.t_ns.tolist(), sched.stream.tolist(), sched.index.tolist(),
                                 strict=True):
        if stall is not None and next_stall is not None and t_ns >= next_stall:
            next_stall += int(stall.every_s * 1e9)
            if not pacer.wait_until(t_ns) or not pacer.pause(stall.stall_s):
                stats.stopped = True
                break
        # the bytes are made before the event is due, so that making them (a telegram
        # of 361 values) does not make the send late
        payload = (run.can_data[idx].tobytes() if stream == Stream.CAN and can is not None
                   else encode_measured_values(run.range_words[idx])
                   if stream == Stream.SCAN and laser is not None else b"")
        if not pacer.wait_until(t_ns):
            stats.stopped = True
            break
        if stream == Stream.CAN:
            if can is not None:
                can.send(can_ids[idx], payload, t_ns=t_ns - t_zero)
            stats.can_frames += 1
        elif stream == Stream.SCAN:
            if laser is not None:
                laser.send(payload, t_ns=t_ns - t_first)
            stats.scans += 1
        else:
            if truth is not None:
                truth.send(truth_message(run, idx, stats.fixes, truth_zero + t_ns - t_zero))
            stats.fixes += 1
        stats.events += 1
        stats.sim_s = (t_ns - t_first) / 1e9
    stats.wall_s = time.monotonic() - wall0
    stats.max_late_s = pacer.max_late_ns / 1e9
    stats.by_stream = {"can": stats.can_frames, "scan": stats.scans, "ground_truth": stats.fixes}
    return stats
