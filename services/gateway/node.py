"""``natnav gateway``: CAN odometry and LMS scans from the vehicle onto Zenoh.

Publishes ``odometry`` (at the CAN encoder frame rate) and ``scan`` (one per telegram)
for the configured vehicle, health at 1 Hz (from the runtime node) with the counts of
both links. Config: ``[gateway]`` table (see ``deploy/gateway.example.toml``), layered
defaults < file < environment < ``--set`` (docs/runtime.md).
"""

from __future__ import annotations

import argparse
import logging
import sys
from collections.abc import Callable, Sequence

from protocol.errors import ProtocolError
from protocol.messages import LaserScan, Message, Odometry
from protocol.vehicle import VehicleProfileError
from services.gateway.app import DEFAULTS, Gateway, GatewayConfigError, check_config
from services.runtime.config import Config, ConfigError, parse_args
from services.runtime.node import Node
from services.runtime.shutdown import shutdown_signals

log = logging.getLogger("natnav.gateway")

#: Service name (config table, health, liveliness).
SERVICE = "gateway"
#: How often link state is copied into health, s.
MONITOR_PERIOD_S = 0.2


def main(config: Config) -> int:
    """Run the gateway until SIGINT/SIGTERM; return the exit code (0 on a clean stop,
    2 for a bad config)."""
    try:
        check_config(config)
    except (GatewayConfigError, VehicleProfileError) as e:
        sys.stderr.write(f"natnav gateway: {e}\n")
        return 2
    with Node(SERVICE, config) as node:
        odom_pub = node.publisher("odometry")
        scan_pub = node.publisher("scan")

        def put_odometry(msg: Odometry) -> None:
            _put(node, odom_pub.put, msg)

        def put_scan(msg: LaserScan) -> None:
            _put(node, scan_pub.put, msg)

        try:
            gateway = Gateway(config, publish_odometry=put_odometry, publish_scan=put_scan,
                              health=node.health, source=node.name)
        except (GatewayConfigError, VehicleProfileError, ValueError) as e:
            sys.stderr.write(f"natnav gateway: {e}\n")
            return 2
        gateway.start()
        try:
            with shutdown_signals(node.stop):
                while not node.wait(MONITOR_PERIOD_S):
                    gateway.update_health()
        finally:
            gateway.stop()
    return 0


def _put(node: Node, put: Callable[[Message], Message], msg: Message) -> None:
    """Publish; an invalid message (EncodeError) is counted, never fatal."""
    try:
        put(msg)
    except ProtocolError as e:
        node.health.drop("encode_error", detail=str(e))


def cli(argv: list[str] | Sequence[str]) -> int:
    """Entry point of ``natnav gateway``: parse arguments, then :func:`main`."""
    parser = argparse.ArgumentParser(
        prog="natnav gateway",
        description="CAN (python-can) and SICK LMS (serial/UDP) in, odometry and scans "
        "out on Zenoh. Keys: see deploy/gateway.example.toml; set any with --set.",
    )
    parser.add_argument("--print-config", action="store_true",
                        help="print the resolved config with the layer of each key, then exit")
    try:
        config, ns = parse_args(SERVICE, DEFAULTS, list(argv), parser=parser)
    except ConfigError as e:
        sys.stderr.write(f"natnav gateway: {e}\n")
        return 2
    if ns.print_config:
        sys.stdout.write(config.describe() + "\n")
        return 0
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    return main(config)
