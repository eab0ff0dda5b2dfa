"""``natnav status``: the services alive (liveliness tokens) with their latest health.

It opens a client session (default ``deploy/zenoh/client.json5``, router on
``tcp/127.0.0.1:7447``; ``--connect`` to change), asks for every liveliness token
``natnav/<vid>/alive/**`` and the latest health of every node (each node answers
queries on its health key), listens to the health stream for ``--wait`` seconds, and
prints a table (or one JSON object with ``--json``). Exit code 0 when at least one
service is alive, 1 when none is, 2 on a usage or connection error.
"""

from __future__ import annotations

import json
import sys
import threading
import time
from dataclasses import dataclass
from typing import Any

import zenoh

from protocol.errors import ProtocolError
from protocol.messages import Health, decode
from protocol.streams import DEFAULT_VEHICLE_ID, key_for
from services.runtime.command import entry_point
from services.runtime.config import ArgumentParser, ConfigError
from services.runtime.render import message_dict
from services.runtime.session import SessionError, open_session


@dataclass
class ServiceView:
    """What status knows of one node: alive (token seen) and its latest health."""

    service: str
    instance: str
    alive: bool
    health: Health | None


def _token_parts(key: str) -> tuple[str, str] | None:
    """``(service, instance)`` of ``natnav/<vid>/alive/<service>/<instance>``."""
    parts = key.split("/")
    if len(parts) == 5 and parts[2] == "alive":
        return parts[3], parts[4]
    return None


def collect(session: zenoh.Session, vehicle_id: str, wait_s: float) -> list[ServiceView]:
    """Gather liveliness tokens and health messages of ``vehicle_id`` over ``wait_s`` s."""
    health: dict[tuple[str, str], Health] = {}
    lock = threading.Lock()

    def keep(payload: bytes) -> None:
        try:
            msg = decode(payload, Health)
        except ProtocolError:
            return
        with lock:
            old = health.get((msg.service, msg.instance))
            if old is None or old.header.stamp_ns <= msg.header.stamp_ns:
                health[(msg.service, msg.instance)] = msg

    health_key = key_for("health", vehicle_id)
    sub = session.declare_subscriber(health_key, lambda s: keep(s.payload.to_bytes()))
    try:
        timeout = max(wait_s, 0.2)
        alive: set[tuple[str, str]] = set()
        for reply in session.liveliness().get(key_for("liveliness", vehicle_id), timeout=timeout):
            if reply.ok is not None:
                parts = _token_parts(str(reply.ok.key_expr))
                if parts:
                    alive.add(parts)
        replies = session.get(health_key, timeout=timeout,
                              consolidation=zenoh.ConsolidationMode.NONE)
        for reply in replies:
            if reply.ok is not None:
                keep(reply.ok.payload.to_bytes())
        remaining = wait_s - timeout
        if remaining > 0:
            time.sleep(remaining)
    finally:
        sub.undeclare()
    with lock:
        names = alive | set(health)
        return [ServiceView(s, i, (s, i) in alive, health.get((s, i))) for s, i in sorted(names)]


def _rates(rates: dict[str, float]) -> str:
    return " ".join(f"{k}:{v:.1f}" for k, v in sorted(rates.items())) or "-"


def format_table(views: list[ServiceView]) -> str:
    """Plain-text table of ``views``."""
    header = ("SERVICE", "INSTANCE", "ALIVE", "STATUS", "UP_S", "IN_HZ", "OUT_HZ", "DROPS", "LAST_ERROR")
    rows = [header]
    for v in views:
        h = v.health
        if h is None:
            rows.append((v.service, v.instance, "yes" if v.alive else "no", "?", "-", "-", "-", "-", ""))
            continue
        drops = " ".join(f"{k}:{n}" for k, n in sorted(h.drops.items())) or "0"
        rows.append((v.service, v.instance, "yes" if v.alive else "no", h.status,
                     f"{h.uptime_s:.0f}", _rates(h.rates_in), _rates(h.rates_out), drops,
                     h.last_error[:60]))
    widths = [max(len(r[i]) for r in rows) for i in range(len(header))]
    return "\n".join("  ".join(c.ljust(w) for c, w in zip(r, widths, strict=True)).rstrip()
                     for r in rows)


def refusal_lines(views: list[ServiceView]) -> list[str]:
    """One line per node that refused something (the router: TLS handshakes refused,
    operations denied by access control; its drops ``refused_tls``, ``denied_*``)."""
    out = []
    for v in views:
        if v.health is None:
            continue
        tls = v.health.drops.get("refused_tls", 0)
        denied = {k[len("denied_"):]: n for k, n in v.health.drops.items() if k.startswith("denied_")}
        if not tls and not denied:
            continue
        parts = [f"{tls} TLS handshakes refused"] if tls else []
        if denied:
            parts.append(f"{sum(denied.values())} operations denied ("
                         + ", ".join(f"{op} {n}" for op, n in sorted(denied.items())) + ")")
        last = f"; last: {v.health.last_error}" if v.health.last_error else ""
        out.append(f"{v.service}/{v.instance}: {', '.join(parts)}{last}")
    return out


def to_json(views: list[ServiceView], vehicle_id: str) -> dict[str, Any]:
    """JSON-ready object of ``views``."""
    return {
        "vehicle_id": vehicle_id,
        "alive": sum(v.alive for v in views),
        "services": [
            {"service": v.service, "instance": v.instance, "alive": v.alive,
             "health": message_dict(v.health) if v.health is not None else None}
            for v in views
        ],
    }


@entry_point("status")
def cli(argv: list[str]) -> int:
    """Entry point of ``natnav status``."""
    parser = ArgumentParser(prog="natnav status", description=__doc__.splitlines()[0])
    parser.add_argument("--connect", action="append", metavar="ENDPOINT",
                        help="router (or peer) endpoint, default tcp/127.0.0.1:7447")
    parser.add_argument("--zenoh-config", default="client", metavar="FILE",
                        help="Zenoh session config (default deploy/zenoh/client.json5)")
    parser.add_argument("--vehicle-id", default=DEFAULT_VEHICLE_ID, metavar="ID")
    parser.add_argument("--wait", type=float, default=1.0, metavar="S",
                        help="how long to collect tokens and health, s (default 1)")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    args = parser.parse_args(argv)
    try:
        with open_session(args.zenoh_config, connect=args.connect or ()) as session:
            views = collect(session, args.vehicle_id, args.wait)
    except (SessionError, ConfigError) as exc:
        sys.stderr.write(f"natnav status: {exc}\n")
        return 2
    if args.json:
        sys.stdout.write(json.dumps(to_json(views, args.vehicle_id)) + "\n")
    else:
        alive = sum(v.alive for v in views)
        sys.stdout.write(f"vehicle {args.vehicle_id}: {alive} alive\n{format_table(views)}\n")
        for line in refusal_lines(views):
            sys.stdout.write(f"refusals at {line}\n")
    return 0 if any(v.alive for v in views) else 1
