"""What the router refuses: TLS handshakes and access-control denials, from Zenoh's log.

Zenoh (Rust) decides both inside the router and tells only its log (``tracing``): a
refused handshake is a WARN of ``zenoh_link_tls::unicast`` (``invalid peer certificate:
UnknownIssuer``, ``peer sent no certificates``, ``received corrupt message ...``) or a
DEBUG ``Can not accept TLS connection: ...``; an access-control decision is a TRACE of
``zenoh::net::routing::interceptor::access_control`` (``ZID on SUBJECT is unauthorized
to Put (ingress) on KEY`` or ``Using cached result: ZID is unauthorized to ...``).

:class:`RefusalParser` (pure: lines in, events out) reads those lines and yields one
:class:`Refusal` per refused handshake and per denied ingress operation. It does not
count:

- the permission table Zenoh fills when a key is declared (``ACL (ingress): caching
  permissions for `KEY` ...`` then one decision per message type: not an operation);
- egress decisions (a message not forwarded to a client that may not receive it is
  the rule working, not a client trying something);
- a decision denied for one subject of a transport and allowed for another (only the
  transport's final decision counts).

:class:`LogTap` (the I/O: the router process only) points Zenoh's log at a pipe (Zenoh
1.x writes its log to the process's stdout), feeds every line to a parser, and passes
every line it does not consume (WARN and ERROR of other targets, and the process's own
stdout) through to the original stdout.
"""

from __future__ import annotations

import contextlib
import os
import re
import threading
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import IO

#: Zenoh log directive of the router: warnings, plus the two sources of refusals.
DIRECTIVE = ("warn,zenoh_link_tls=debug,"
             "zenoh::net::routing::interceptor::access_control=trace")
#: Same without the access-control trace (when the config has no access control).
DIRECTIVE_NO_ACL = "warn,zenoh_link_tls=debug"

_ANSI = re.compile(r"\x1b\[[0-9;]*m")
#: ``2026-...Z  WARN acc-0 ThreadId(05) zenoh_link_tls::unicast: message``
_LINE = re.compile(r"^\S+\s+(?P<level>TRACE|DEBUG|INFO|WARN|ERROR)\s+(?:(?P<name>\S+)\s+)?"
                   r"ThreadId\((?P<thread>\d+)\)\s+(?P<target>[\w:]+):\s(?P<msg>.*)$")
_CACHING = re.compile(r"^ACL \((?:ingress|egress)\): caching permissions for `(?P<key>.*)` \.\.\.$")
_CACHED = re.compile(r"^Using cached result: (?P<zid>\w+) is (?P<un>un)?authorized to "
                     r"(?P<op>.+?) \((?P<flow>ingress|egress)\) on (?P<key>\S+)$")
_DECISION = re.compile(r"^(?P<zid>\w+) on (?P<subject>\S+) is (?P<un>un)?authorized to "
                       r"(?P<op>.+?) \((?P<flow>ingress|egress)\) on (?P<key>\S+)$")
_TLS_HINT = ". Hint: increase the system open file limit."  # Zenoh's (misleading) suffix
_TLS_ACCEPT = "Can not accept TLS connection: "

ACL_TARGET = "zenoh::net::routing::interceptor::access_control"
TLS_TARGET = "zenoh_link_tls"


def operation_name(op: str) -> str:
    """``Declare/Undeclare Subscriber`` -> ``declare_subscriber`` (a health drop name)."""
    words = op.replace("Declare/Undeclare", "Declare").lower().split()
    return "_".join(words)


@dataclass(frozen=True)
class Refusal:
    """One refusal: ``kind`` ``tls`` (a handshake) or ``acl`` (an operation).

    Attributes:
        kind: ``tls`` or ``acl``.
        reason: the handshake's failure (``invalid peer certificate: UnknownIssuer``)
            or the denied operation (``put``, ``query``, ``declare_subscriber``, ...).
        key: the key expression of a denied operation ("" for a handshake).
        zid: the Zenoh id of the client of a denied operation ("" for a handshake).
    """

    kind: str
    reason: str
    key: str = ""
    zid: str = ""

    @property
    def drop(self) -> str:
        """Its health drop name: ``refused_tls`` or ``denied_<operation>``."""
        return "refused_tls" if self.kind == "tls" else f"denied_{self.reason}"

    def describe(self) -> str:
        if self.kind == "tls":
            return f"refused a TLS handshake: {self.reason}"
        return f"denied {self.reason} on {self.key} to client {self.zid[:8]}"


@dataclass
class _Pending:
    """Decisions of one thread on one (client, operation, key) not yet final."""

    zid: str
    op: str
    key: str
    subjects: set[str] = field(default_factory=set)
    allowed: bool = False


class RefusalParser:
    """Zenoh log lines -> refusals (pure; one parser per log stream, not thread-safe)."""

    def __init__(self) -> None:
        self._caching: dict[str, str] = {}  # thread -> key whose table is being filled
        self._pending: dict[str, _Pending] = {}  # thread -> open per-subject decisions

    def feed(self, raw: str) -> tuple[list[Refusal], bool]:
        """One log line -> (refusals it completes, whether it was a Zenoh log line)."""
        m = _LINE.match(_ANSI.sub("", raw).rstrip("\n"))
        if m is None:
            return [], False
        target, msg, thread = m.group("target"), m.group("msg"), m.group("thread")
        out: list[Refusal] = []
        if target.startswith(TLS_TARGET):
            if msg.endswith(_TLS_HINT):
                out.append(Refusal("tls", msg[: -len(_TLS_HINT)]))
            elif msg.startswith(_TLS_ACCEPT):
                out.append(Refusal("tls", msg[len(_TLS_ACCEPT):]))
            return out, True
        if target != ACL_TARGET:
            return out, True
        c = _CACHING.match(msg)
        if c is not None:
            out += self._close(thread)
            self._caching[thread] = c.group("key")
            return out, True
        c = _CACHED.match(msg)
        if c is not None:
            out += self._close(thread)
            self._caching.pop(thread, None)
            if c.group("un") and c.group("flow") == "ingress":
                out.append(Refusal("acl", operation_name(c.group("op")), c.group("key"),
                                   c.group("zid")))
            return out, True
        d = _DECISION.match(msg)
        if d is None:
            return out, True
        key, op, zid = d.group("key"), operation_name(d.group("op")), d.group("zid")
        if self._caching.get(thread) == key:
            return out, True  # the permission table of a declared key
        self._caching.pop(thread, None)
        if d.group("flow") != "ingress":
            return out + self._close(thread), True
        p = self._pending.get(thread)
        if p is not None and (p.zid, p.op, p.key) == (zid, op, key) and \
                d.group("subject") not in p.subjects:
            pass  # another subject of the same transport, same message
        else:
            out += self._close(thread)
            p = self._pending[thread] = _Pending(zid, op, key)
        p.subjects.add(d.group("subject"))
        p.allowed = p.allowed or not d.group("un")
        return out, True

    def _close(self, thread: str) -> list[Refusal]:
        p = self._pending.pop(thread, None)
        if p is None or p.allowed:
            return []
        return [Refusal("acl", p.op, p.key, p.zid)]

    def flush(self) -> list[Refusal]:
        """Close every open decision (at a pause in the log, or at the end)."""
        out: list[Refusal] = []
        for thread in list(self._pending):
            out += self._close(thread)
        self._caching.clear()
        return out


def parse_lines(lines: Iterator[str] | list[str]) -> list[Refusal]:
    """Every refusal of a whole log (tests, offline)."""
    parser = RefusalParser()
    out: list[Refusal] = []
    for line in lines:
        out += parser.feed(line)[0]
    return out + parser.flush()


class LogTap:
    """Zenoh's log of this process into a :class:`RefusalParser` (start once, before the
    first session opens; a process has one Zenoh log).

    Args:
        on_refusal: called (on the tap's thread) with each refusal.
        directive: Zenoh log filter (``RUST_LOG`` in the environment wins, as in Zenoh).
        passthrough: where lines not consumed go (default: the original stdout).
        flush_s: a pause in the log this long closes the open decisions, s.
        on_tick: called every ``flush_s`` on the tap's flush thread (e.g. a rate-limited
            log's ``tick``).
    """

    def __init__(self, on_refusal: Callable[[Refusal], None], directive: str = DIRECTIVE,
                 passthrough: IO[bytes] | None = None, flush_s: float = 0.2,
                 on_tick: Callable[[], None] | None = None) -> None:
        self.on_refusal = on_refusal
        self.on_tick = on_tick
        self.directive = directive
        self.flush_s = flush_s
        self._passthrough = passthrough
        self._thread: threading.Thread | None = None
        self._parser = RefusalParser()
        self._lock = threading.Lock()

    def start(self) -> None:
        """Point fd 1 at a pipe read by the tap's thread and start Zenoh's log there."""
        import zenoh

        read_fd, write_fd = os.pipe()
        original = os.dup(1)
        if self._passthrough is None:
            self._passthrough = os.fdopen(original, "wb", buffering=0)
        with contextlib.suppress(Exception):
            import sys
            sys.stdout.flush()
        os.dup2(write_fd, 1)
        os.close(write_fd)
        zenoh.init_log_from_env_or(self.directive)
        reader = os.fdopen(read_fd, "rb", buffering=0)
        self._thread = threading.Thread(target=self._pump, args=(reader,), daemon=True,
                                        name="zenoh-log-tap")
        self._thread.start()
        self._flusher = threading.Thread(target=self._flush_loop, daemon=True,
                                         name="zenoh-log-flush")
        self._flusher.start()

    def _emit(self, refusals: list[Refusal]) -> None:
        for r in refusals:
            with contextlib.suppress(Exception):  # a bad callback must not stop the tap
                self.on_refusal(r)

    def _pump(self, reader: IO[bytes]) -> None:
        buf = b""
        while True:
            chunk = reader.read(65536)
            if not chunk:
                break
            buf += chunk
            *lines, buf = buf.split(b"\n")
            for raw in lines:
                line = raw.decode("utf-8", "replace")
                with self._lock:
                    refusals, is_log = self._parser.feed(line)
                self._emit(refusals)
                if (not is_log or " WARN " in line or " ERROR " in line) and not refusals:
                    self._pass(raw + b"\n")

    def _pass(self, data: bytes) -> None:
        if self._passthrough is not None:
            with contextlib.suppress(OSError, ValueError):
                self._passthrough.write(data)
                self._passthrough.flush()

    def _flush_loop(self) -> None:
        import time

        while True:
            time.sleep(self.flush_s)
            with self._lock:
                refusals = self._parser.flush()
            self._emit(refusals)
            if self.on_tick is not None:
                with contextlib.suppress(Exception):
                    self.on_tick()


class RateLimitedLog:
    """Write one line per kind of refusal at most every ``period_s``, with the count since
    the last line: ``refused 3 TLS handshakes in 10 s (last: ...)``.

    Args:
        write: where lines go (e.g. ``sys.stderr.write`` with the command's prefix).
        period_s: least time between two lines of one kind, s.
        clock: monotonic clock, s (passed in).
    """

    def __init__(self, write: Callable[[str], None], period_s: float,
                 clock: Callable[[], float]) -> None:
        self.write = write
        self.period_s = period_s
        self.clock = clock
        self._last: dict[str, float] = {}
        self._held: dict[str, tuple[int, Refusal]] = {}
        self._lock = threading.Lock()

    def add(self, r: Refusal) -> None:
        """Note one refusal; its line now, or with the next one after the period."""
        with self._lock:
            n, _ = self._held.get(r.kind, (0, r))
            self._held[r.kind] = (n + 1, r)
        self.tick()

    def tick(self) -> None:
        """Write what the period allows (call it now and then, e.g. with the health)."""
        now = self.clock()
        lines = []
        with self._lock:
            for kind, (n, last) in list(self._held.items()):
                if now - self._last.get(kind, -1e18) >= self.period_s:
                    self._last[kind] = now
                    del self._held[kind]
                    lines.append(_summary(n, last, self.period_s if n > 1 else 0.0))
        for line in lines:
            self.write(line)


def _summary(n: int, last: Refusal, period_s: float) -> str:
    within = f" in the last {period_s:g} s" if period_s else ""
    if last.kind == "tls":
        what = "a TLS handshake" if n == 1 else f"{n} TLS handshakes"
        return f"refused {what}{within} (last: {last.reason})"
    what = "an operation" if n == 1 else f"{n} operations"
    return (f"denied {what}{within} by access control (last: {last.reason} on {last.key} "
            f"from client {last.zid[:8]})")
