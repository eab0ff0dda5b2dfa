"""``natnav router``: a Zenoh router (Zenoh's own router mode) until Ctrl-C.

The router is the hub of a stack: services connect to it in client mode, and
off-vehicle clients (``natnav echo pose --connect tcp/HOST:7447``) connect to it too.
It also runs a small node of its own (liveliness token ``alive/router/...`` and health
on ``health/router``), so ``natnav status`` lists it.
"""

from __future__ import annotations

import sys

from services.runtime.certs import config_warnings
from services.runtime.command import entry_point
from services.runtime.config import ArgumentParser, load_config
from services.runtime.node import Node
from services.runtime.session import open_session

#: Default router config.
DEFAULT_ROUTER_CONFIG = "deploy/zenoh/router.json5"


def main(
    config_path: str = DEFAULT_ROUTER_CONFIG,
    *,
    listen: list[str] | None = None,
    connect: list[str] | None = None,
    vehicle_id: str | None = None,
    duration_s: float | None = None,
) -> int:
    """Run the router until SIGINT/SIGTERM (or ``duration_s``); returns the exit code."""
    argv = ["--vehicle-id", vehicle_id] if vehicle_id else []
    config = load_config("router", {}, argv)
    with open_session(config_path, listen=listen or (), connect=connect or (), mode="router") as s:
        where = ", ".join(listen) if listen else f"the endpoints of {config_path}"
        sys.stderr.write(f"natnav router: listening on {where}\n")
        for warning in config_warnings(config_path, listen or ()):
            sys.stderr.write(f"natnav router: WARNING: {warning}\n")
        sys.stderr.flush()
        node = Node("router", config, session=s)
        node.start()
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
    args = parser.parse_args(argv)
    # Its session comes from these flags only (not NATNAV_CONNECT / NATNAV_ZENOH_CONFIG,
    # which name the hub for the services); a bad config or session is one line, status 2.
    return main(args.config, listen=args.listen, connect=args.connect,
                vehicle_id=args.vehicle_id, duration_s=args.duration_s)
