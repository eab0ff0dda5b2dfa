"""``natnav router``: a Zenoh router (Zenoh's own router mode) until Ctrl-C.

The router is the hub of a stack: services connect to it in client mode, and
off-vehicle clients (``natnav echo pose --connect tcp/HOST:7447``) connect to it too.
It also runs a small node of its own (liveliness token ``alive/router/...`` and health
on ``health/router``), so ``natnav status`` lists it.

What the router refuses is counted and told (:mod:`services.runtime.zenohlog`): each
refused TLS handshake is a health drop ``refused_tls``, each operation denied by access
control a drop ``denied_<operation>`` (``denied_put``, ``denied_query``,
``denied_declare_subscriber``, ...), with the last one as the health's last error;
``natnav status`` shows them. On stderr, one line per kind at most every
``--refusal-log-period`` seconds: ``natnav router: refused 3 TLS handshakes in the last
10 s (last: invalid peer certificate: UnknownIssuer)``.
"""

from __future__ import annotations

import json
import sys
import threading
import time

from services.runtime.certs import config_warnings
from services.runtime.command import entry_point
from services.runtime.config import ArgumentParser, load_config
from services.runtime.node import Node
from services.runtime.session import make_zenoh_config, open_session
from services.runtime.zenohlog import (
    DIRECTIVE,
    DIRECTIVE_NO_ACL,
    LogTap,
    RateLimitedLog,
    Refusal,
)

#: Default router config.
DEFAULT_ROUTER_CONFIG = "deploy/zenoh/router.json5"
#: Least time between two stderr lines of one kind of refusal, s.
REFUSAL_LOG_PERIOD_S = 10.0


class Refusals:
    """Refusals into the router node's health (those before it starts are held) and a
    rate-limited log on stderr."""

    def __init__(self, period_s: float) -> None:
        self._lock = threading.Lock()
        self._node: Node | None = None
        self._early: list[Refusal] = []
        self.log = RateLimitedLog(self._write, period_s, time.monotonic)

    @staticmethod
    def _write(text: str) -> None:
        sys.stderr.write(f"natnav router: {text}\n")
        sys.stderr.flush()

    def attach(self, node: Node) -> None:
        with self._lock:
            self._node = node
            early, self._early = self._early, []
        for r in early:
            node.health.drop(r.drop, detail=r.describe())

    def __call__(self, r: Refusal) -> None:
        with self._lock:
            node = self._node
            if node is None:
                self._early.append(r)
        if node is not None:
            node.health.drop(r.drop, detail=r.describe())
        self.log.add(r)


def _has_access_control(config_path: str) -> bool:
    try:
        conf = make_zenoh_config(config_path)
        return bool(json.loads(conf.get_json("access_control/enabled")))
    except Exception:  # noqa: BLE001 - the session open reports a bad file
        return False


def main(
    config_path: str = DEFAULT_ROUTER_CONFIG,
    *,
    listen: list[str] | None = None,
    connect: list[str] | None = None,
    vehicle_id: str | None = None,
    duration_s: float | None = None,
    refusal_log_period_s: float = REFUSAL_LOG_PERIOD_S,
) -> int:
    """Run the router until SIGINT/SIGTERM (or ``duration_s``); returns the exit code.

    It taps this process's Zenoh log (fd 1): call it in a process of its own.
    """
    argv = ["--vehicle-id", vehicle_id] if vehicle_id else []
    config = load_config("router", {}, argv)
    make_zenoh_config(config_path)  # a bad file is one line before the log is tapped
    refusals = Refusals(refusal_log_period_s)
    LogTap(refusals, DIRECTIVE if _has_access_control(config_path) else DIRECTIVE_NO_ACL,
           on_tick=refusals.log.tick).start()
    with open_session(config_path, listen=listen or (), connect=connect or (), mode="router") as s:
        where = ", ".join(listen) if listen else f"the endpoints of {config_path}"
        sys.stderr.write(f"natnav router: listening on {where}\n")
        for warning in config_warnings(config_path, listen or ()):
            sys.stderr.write(f"natnav router: WARNING: {warning}\n")
        sys.stderr.flush()
        node = Node("router", config, session=s)
        node.start()
        refusals.attach(node)
        return node.spin(duration_s)


@entry_point("router")
def cli(argv: list[str]) -> int:
    """Entry point of ``natnav router``."""
    parser = ArgumentParser(prog="natnav router", description=__doc__.splitlines()[0],
                            epilog="--config names the router's Zenoh JSON5 config (unlike the "
                                   "services' TOML --config); its own health keys come from "
                                   "[common] of $NATNAV_CONFIG.")
    parser.add_argument("--config", default=DEFAULT_ROUTER_CONFIG, metavar="FILE",
                        help=f"Zenoh router JSON5 config (default {DEFAULT_ROUTER_CONFIG})")
    parser.add_argument("--listen", action="append", metavar="ENDPOINT",
                        help="endpoint to listen on, e.g. tcp/127.0.0.1:7447 (replaces the config's)")
    parser.add_argument("--connect", action="append", metavar="ENDPOINT",
                        help="other router to link with (replaces the config's)")
    parser.add_argument("--vehicle-id", metavar="ID", help="vehicle id of the router's own health")
    parser.add_argument("--for-seconds", "--duration", dest="duration_s", type=float, metavar="S",
                        help="stop after S seconds")
    parser.add_argument("--refusal-log-period", dest="refusal_log_period_s", type=float,
                        default=REFUSAL_LOG_PERIOD_S, metavar="S",
                        help="at most one stderr line per kind of refusal (TLS handshake, "
                             f"access control) every S seconds (default {REFUSAL_LOG_PERIOD_S:g})")
    args = parser.parse_args(argv)
    # Its session comes from these flags only (not NATNAV_CONNECT / NATNAV_ZENOH_CONFIG,
    # which name the hub for the services); a bad config or session is one line, status 2.
    return main(args.config, listen=args.listen, connect=args.connect,
                vehicle_id=args.vehicle_id, duration_s=args.duration_s,
                refusal_log_period_s=args.refusal_log_period_s)
