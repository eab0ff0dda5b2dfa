"""Play a :class:`~hw_sim.sim.Run` (simulated or logged) onto the sinks with pacing.

The run's merged schedule (:meth:`Run.schedule`) fixes the order; the pacer fixes
when. CAN frames go out as packed in the run; laser words become LMS 0xB0 telegrams
(:func:`protocol.lms.encode_measured_values`); GPS fixes become
:class:`~protocol.messages.GroundTruth` messages stamped ``stamp_base_ns + t_sim``.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Protocol

from hw_sim.clock import Pacer
from hw_sim.schedule import Stream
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


def play(
    run: Run,
    pacer: Pacer,
    *,
    can: CanSink | None = None,
    laser: ByteSink | None = None,
    truth: TruthSink | None = None,
    stamp_base_ns: int | None = None,
) -> PlayStats:
    """Send every event of ``run`` in schedule order, paced by ``pacer``.

    Args:
        run: the streams.
        pacer: when each event is due; its ``stop`` event ends the run early.
        can, laser, truth: sinks; None skips that stream.
        stamp_base_ns: added to simulated time for ground-truth stamps; default the
            wall clock (``time.time_ns()``) at the first event, so stamps track real
            time in ``realtime`` mode.
    """
    sched = run.schedule()
    stats = PlayStats()
    if not len(sched):
        return stats
    base = time.time_ns() if stamp_base_ns is None else stamp_base_ns
    t_first = int(sched.t_ns[0])
    pacer.start(t_first)
    wall0 = time.monotonic()
    can_ids = run.can_id.tolist()
    for t_ns, stream, idx in zip(sched.t_ns.tolist(), sched.stream.tolist(), sched.index.tolist(),
                                 strict=True):
        if not pacer.wait_until(t_ns):
            stats.stopped = True
            break
        if stream == Stream.CAN:
            if can is not None:
                can.send(can_ids[idx], run.can_data[idx].tobytes())
            stats.can_frames += 1
        elif stream == Stream.SCAN:
            if laser is not None:
                laser.send(encode_measured_values(run.range_words[idx]))
            stats.scans += 1
        else:
            if truth is not None:
                truth.send(truth_message(run, idx, stats.fixes, base + t_ns - t_first))
            stats.fixes += 1
        stats.events += 1
        stats.sim_s = (t_ns - t_first) / 1e9
    stats.wall_s = time.monotonic() - wall0
    stats.max_late_s = pacer.max_late_ns / 1e9
    stats.by_stream = {"can": stats.can_frames, "scan": stats.scans, "ground_truth": stats.fixes}
    return stats
