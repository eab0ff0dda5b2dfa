"""``natnav echo STREAM``: print any stream of the registry.

Examples::

    natnav echo pose --connect tcp/192.168.1.10:7447          # live table
    natnav echo pose --json --count 10                         # JSON lines
    natnav echo health --duration 5
    natnav echo liveliness                                     # services coming and going

It opens a client session (``deploy/zenoh/client.json5``; ``--connect`` to reach a
router elsewhere), subscribes to the stream's key for the vehicle, decodes each sample
with :mod:`protocol.messages`, and prints either a table (one row per key: count, rate
over the last :data:`RATE_WINDOW_S` s, age = now - header stamp, seq, key fields;
redrawn in place on a terminal, one line per message otherwise) or JSON lines (arrays
as lists, NaN as null). Exit code 0 when something was received, 1 when nothing was,
2 on a usage or connection error.
"""

from __future__ import annotations

import json
import queue
import sys
import time
from collections import deque
from dataclasses import dataclass, field
from typing import IO, Any

import zenoh

from protocol.errors import ProtocolError
from protocol.messages import MESSAGE_TYPES, Message, decode
from protocol.streams import DEFAULT_VEHICLE_ID, STREAMS, StreamKind, key_for, stream
from services.runtime.command import entry_point
from services.runtime.config import ArgumentParser, ConfigError
from services.runtime.render import message_dict, summary
from services.runtime.session import SessionError, open_session
from services.runtime.shutdown import shutdown_signals

#: Window of the rate estimate, s.
RATE_WINDOW_S = 2.0
#: Redraw period of the terminal table, s.
REDRAW_S = 0.25


@dataclass
class KeyStats:
    """Arrival statistics of one key expression."""

    count: int = 0
    arrivals: deque[float] = field(default_factory=deque)
    last: Message | None = None
    last_rx_ns: int = 0

    def add(self, msg: Message, now_s: float, rx_ns: int) -> None:
        """Record one message received at monotonic ``now_s`` / wall ``rx_ns``."""
        self.count += 1
        self.last = msg
        self.last_rx_ns = rx_ns
        self.arrivals.append(now_s)
        while self.arrivals and now_s - self.arrivals[0] > RATE_WINDOW_S:
            self.arrivals.popleft()

    def rate_hz(self) -> float:
        """Messages per second over the window (0 with fewer than two)."""
        if len(self.arrivals) < 2:
            return 0.0
        span = self.arrivals[-1] - self.arrivals[0]
        return (len(self.arrivals) - 1) / span if span > 0 else 0.0


def age_ms(msg: Message, now_ns: int) -> float:
    """Age of ``msg``: wall-clock ``now_ns`` minus its header stamp, ms."""
    return (now_ns - msg.header.stamp_ns) * 1e-6


class Echo:
    """The printing side of echo (no Zenoh): feed it samples, it writes lines."""

    def __init__(self, stream_name: str, out: IO[str], *, as_json: bool, live: bool) -> None:
        self.stream_name = stream_name
        self.out = out
        self.as_json = as_json
        self.live = live
        self.stats: dict[str, KeyStats] = {}
        self.received = 0
        self.bad = 0
        self._last_draw = 0.0

    def on_message(self, key: str, msg: Message, rx_ns: int) -> None:
        """Account for and (unless in live-table mode) print one message."""
        st = self.stats.setdefault(key, KeyStats())
        st.add(msg, time.monotonic(), rx_ns)
        self.received += 1
        if self.as_json:
            line = {"key": key, "rx_ns": rx_ns, "rate_hz": round(st.rate_hz(), 3),
                    "age_ms": round(age_ms(msg, rx_ns), 3), **message_dict(msg)}
            self.out.write(json.dumps(line, allow_nan=False) + "\n")
            self.out.flush()
        elif not self.live:
            self.out.write(self._row(key, st, rx_ns) + "\n")
            self.out.flush()

    def on_bad(self, key: str, error: str) -> None:
        """Count (and report on stderr) a payload that did not decode."""
        self.bad += 1
        sys.stderr.write(f"natnav echo: {key}: undecodable payload: {error}\n")

    def on_text(self, text: str) -> None:
        """Print a free-form event line (liveliness)."""
        self.received += 1
        self.out.write(text + "\n")
        self.out.flush()

    def _row(self, key: str, st: KeyStats, now_ns: int) -> str:
        msg = st.last
        if msg is None:
            return key
        h = msg.header
        return (f"{key}  n={st.count} rate={st.rate_hz():.1f}Hz age={age_ms(msg, now_ns):.1f}ms "
                f"seq={h.seq} src={h.source}{'' if h.valid else ' INVALID'}  {summary(msg)}")

    def redraw(self, force: bool = False) -> None:
        """Redraw the live table (terminal mode) at most every REDRAW_S."""
        if not self.live or self.as_json:
            return
        now = time.monotonic()
        if not force and now - self._last_draw < REDRAW_S:
            return
        self._last_draw = now
        now_ns = time.time_ns()
        lines = [f"natnav echo {self.stream_name}: {self.received} messages, {self.bad} undecodable"]
        lines += [self._row(k, st, now_ns) for k, st in sorted(self.stats.items())]
        self.out.write("\x1b[H\x1b[J" + "\n".join(lines) + "\n")
        self.out.flush()


def run(
    session: zenoh.Session,
    stream_name: str,
    vehicle_id: str,
    printer: Echo,
    *,
    count: int | None = None,
    duration_s: float | None = None,
    service: str = "*",
) -> int:
    """Subscribe and print until ``count`` messages, ``duration_s``, or Ctrl-C.

    Returns the number of messages (or liveliness events) received.
    """
    row = stream(stream_name)
    events: queue.Queue[tuple[str, Any, int]] = queue.Queue()
    stop: list[int] = []
    if row.kind is StreamKind.LIVELINESS:
        key = key_for(stream_name, vehicle_id, service=service)

        def on_token(sample: zenoh.Sample) -> None:
            state = "alive" if sample.kind == zenoh.SampleKind.PUT else "gone"
            events.put((str(sample.key_expr), state, time.time_ns()))

        sub = session.liveliness().declare_subscriber(key, on_token, history=True)
    else:
        key = key_for(stream_name, vehicle_id, service=service) if "{service}" in row.key \
            else key_for(stream_name, vehicle_id)
        cls = MESSAGE_TYPES[row.payload]

        def on_sample(sample: zenoh.Sample) -> None:
            if sample.kind != zenoh.SampleKind.PUT:
                return
            rx_ns = time.time_ns()
            try:
                events.put((str(sample.key_expr), decode(sample.payload.to_bytes(), cls), rx_ns))
            except ProtocolError as exc:
                events.put((str(sample.key_expr), exc, rx_ns))

        sub = session.declare_subscriber(key, on_sample)
    deadline = None if duration_s is None else time.monotonic() + duration_s
    try:
        with shutdown_signals(lambda s: stop.append(s)):
            while not stop:
                if count is not None and printer.received >= count:
                    break
                if deadline is not None and time.monotonic() >= deadline:
                    break
                try:
                    k, item, rx_ns = events.get(timeout=0.05)
                except queue.Empty:
                    printer.redraw()
                    continue
                if isinstance(item, str):
                    printer.on_text(json.dumps({"key": k, "state": item, "rx_ns": rx_ns})
                                    if printer.as_json else f"{item:5}  {k}")
                elif isinstance(item, ProtocolError):
                    printer.on_bad(k, str(item))
                else:
                    printer.on_message(k, item, rx_ns)
                printer.redraw()
    finally:
        sub.undeclare()
    printer.redraw(force=True)
    return printer.received


@entry_point("echo")
def cli(argv: list[str]) -> int:
    """Entry point of ``natnav echo``."""
    names = [n for n, s in STREAMS.items() if s.kind is not StreamKind.QUERYABLE]
    parser = ArgumentParser(prog="natnav echo", description=__doc__.splitlines()[0])
    parser.add_argument("stream", help=f"registry stream: {', '.join(names)}")
    parser.add_argument("--connect", action="append", metavar="ENDPOINT",
                        help="router (or peer) endpoint, default tcp/127.0.0.1:7447")
    parser.add_argument("--zenoh-config", default="client", metavar="FILE",
                        help="Zenoh session config (default deploy/zenoh/client.json5)")
    parser.add_argument("--vehicle-id", default=DEFAULT_VEHICLE_ID, metavar="ID")
    parser.add_argument("--service", default="*", help="service name for health/liveliness keys")
    parser.add_argument("--json", action="store_true", help="JSON lines (arrays as lists)")
    parser.add_argument("--count", type=int, metavar="N", help="stop after N messages")
    parser.add_argument("--duration", "--for-seconds", dest="duration_s", type=float,
                        metavar="S", help="stop after S seconds")
    args = parser.parse_args(argv)
    try:
        row = stream(args.stream)
    except KeyError as exc:
        sys.stderr.write(f"natnav echo: {exc.args[0]}\n")
        return 2
    if row.kind is StreamKind.QUERYABLE:
        sys.stderr.write(f"natnav echo: {args.stream!r} is a queryable (request/reply), "
                         f"not a publication; try one of {', '.join(names)}\n")
        return 2
    live = sys.stdout.isatty() and not args.json
    printer = Echo(args.stream, sys.stdout, as_json=args.json, live=live)
    try:
        with open_session(args.zenoh_config, connect=args.connect or ()) as session:
            received = run(session, args.stream, args.vehicle_id, printer, count=args.count,
                           duration_s=args.duration_s, service=args.service)
    except (SessionError, ConfigError, ValueError) as exc:
        sys.stderr.write(f"natnav echo: {exc}\n")
        return 2
    return 0 if received else 1
