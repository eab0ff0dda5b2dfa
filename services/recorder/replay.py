"""``natnav replay run.mcap [--rate R] [--loop] [--start T]``: publish a recording back.

Publishes the raw natnav channels of a recording (the msgpack payloads, byte for
byte) on their Zenoh keys, spaced as they were received (MCAP log time), so the
extractor and localizer run on recorded data exactly as live. ``--streams`` picks
registry streams (e.g. ``--streams odometry,scan,ground_truth`` to re-run the
extractor and localizer on the sensor inputs only); ``--vehicle-id`` republishes
under another vehicle. Publishers block rather than drop under congestion, so no
message is lost on the way out.

The schedule is computed by the pure :func:`plan`; :func:`cli` does the I/O.
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

import zenoh

from protocol.errors import DataError, UsageError
from services.recorder import channels as ch
from services.recorder.mcapio import RecordedMessage, read_recording
from services.runtime.command import entry_point, service_args
from services.runtime.config import ArgumentParser
from services.runtime.node import Node
from services.runtime.params import defaults, param
from services.runtime.shutdown import shutdown_signals

SERVICE = "replay"


@dataclass(frozen=True)
class ReplayParams:
    """Keys of ``natnav replay`` (config table ``[replay]``)."""

    wait_subscribers_s: float = param(5.0, "s", "at start, wait up to this long for a "
                                      "subscriber of each key", ge=0.0)
    loop_gap_s: float = param(0.5, "s", "pause between two passes with --loop (at rate 1)",
                              ge=0.0)


DEFAULTS = defaults(ReplayParams)


@dataclass(frozen=True)
class ReplayItem:
    """One message to publish.

    Attributes:
        key: Zenoh key to publish on.
        data: the raw payload.
        offset_s: when to publish it, s after the start of the pass (already divided
            by the rate).
        stream: registry stream name.
    """

    key: str
    data: bytes
    offset_s: float
    stream: str


def plan(
    messages: Iterable[RecordedMessage],
    *,
    rate: float = 1.0,
    start_s: float = 0.0,
    streams: Sequence[str] | None = None,
    vehicle_id: str | None = None,
) -> list[ReplayItem]:
    """The publication schedule of the raw messages of a recording.

    Args:
        messages: recorded messages (non-raw ones are ignored), any order.
        rate: speed factor (2 = twice as fast); > 0.
        start_s: skip the first ``start_s`` seconds of the recording (log time).
        streams: registry streams to keep (None: all).
        vehicle_id: republish under this vehicle id (None: the recorded keys).

    Returns:
        Items in log-time order (ties keep file order), first offset 0 when
        ``start_s`` is 0.
    """
    if not rate > 0:
        raise ValueError(f"rate must be > 0, got {rate}")
    if start_s < 0:
        raise ValueError(f"start must be >= 0, got {start_s}")
    keep = set(streams) if streams is not None else None
    raw = [m for m in messages if m.is_raw]
    raw.sort(key=lambda m: m.log_time_ns)  # stable: file order among equal times
    if not raw:
        return []
    t0 = raw[0].log_time_ns + int(round(start_s * 1e9))
    out: list[ReplayItem] = []
    for m in raw:
        if m.log_time_ns < t0:
            continue
        match = ch.match_key(m.topic)
        if match is None:
            continue
        if keep is not None and match.stream.name not in keep:
            continue
        key = ch.rekey(match, vehicle_id) if vehicle_id else m.topic
        out.append(ReplayItem(key, m.data, (m.log_time_ns - t0) / 1e9 / rate, match.stream.name))
    return out


def _parser() -> argparse.ArgumentParser:
    p = ArgumentParser(prog="natnav replay", description=__doc__.split("\n\n")[0])
    p.add_argument("recording", type=Path, help="MCAP file written by natnav record")
    p.add_argument("--rate", type=float, default=1.0, help="speed factor (default 1 = real time)")
    p.add_argument("--loop", action="store_true", help="start again at the end, until stopped")
    p.add_argument("--start", type=float, default=0.0, metavar="T",
                   help="skip the first T seconds of the recording")
    p.add_argument("--streams", default=None,
                   help="comma-separated registry streams to publish (default: all recorded)")
    p.add_argument("--as-vehicle", default=None, metavar="ID",
                   help="publish under this vehicle id instead of the recorded one")
    return p


def _wait_matching(pubs: dict[str, zenoh.Publisher], timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        # The stub says bool; zenoh 1.x returns a MatchingStatus with ``.matching``.
        if all(bool(getattr(p.matching_status, "matching", p.matching_status))
               for p in pubs.values()):
            return True
        time.sleep(0.02)
    return False


@entry_point("replay")
def cli(argv: list[str]) -> int:
    """Entry point of ``natnav replay``; returns the exit code."""
    config, ns = service_args(SERVICE, ReplayParams, argv, parser=_parser())
    if not ns.recording.is_file():
        raise DataError(f"no such file {ns.recording}")
    rec = read_recording(ns.recording)
    names = [s.strip() for s in ns.streams.split(",") if s.strip()] if ns.streams else None
    try:
        items = plan(rec.messages, rate=ns.rate, start_s=ns.start, streams=names,
                     vehicle_id=ns.as_vehicle)
    except ValueError as exc:
        raise UsageError(str(exc), where="command line") from exc
    if not rec.finished:
        sys.stderr.write(f"natnav replay: {ns.recording} was not closed (recorder killed?); "
                         f"replaying its {len(rec.raw())} readable raw messages\n")
    if not items:
        chosen = f" of the streams {', '.join(names)}" if names else ""
        raise DataError(f"nothing to publish: no raw message{chosen} in the recording",
                        where=str(ns.recording))
    sent = 0
    passes = 0
    with Node(SERVICE, config) as node:
        pubs = {key: node.session.declare_publisher(
                    key, congestion_control=zenoh.CongestionControl.BLOCK)
                for key in dict.fromkeys(i.key for i in items)}
        try:
            matched = _wait_matching(pubs, config.get_float("wait_subscribers_s"))
            sys.stdout.write(f"natnav replay: publishing {len(items)} messages on {len(pubs)} "
                             f"keys at rate {ns.rate:g}"
                             f"{'' if matched else ' (some keys have no subscriber yet)'}\n")
            sys.stdout.flush()
            with shutdown_signals(node.stop):
                while not node.stopping:
                    start = time.monotonic()
                    for item in items:
                        delay = start + item.offset_s - time.monotonic()
                        if delay > 0 and node.wait(delay):
                            break
                        pubs[item.key].put(item.data)
                        node.health.message_out(item.stream)
                        sent += 1
                    else:
                        passes += 1
                    if not ns.loop or node.wait(config.get_float("loop_gap_s") / ns.rate):
                        break
        finally:
            for p in pubs.values():
                p.undeclare()
    sys.stdout.write(f"natnav replay: published {sent} messages in {passes} pass(es)\n")
    return 0
