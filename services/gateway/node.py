"""``natnav gateway``: CAN odometry and LMS scans from the vehicle onto Zenoh.

Publishes ``odometry`` (at the CAN encoder frame rate) and ``scan`` (one per telegram)
for the configured vehicle, health at 1 Hz (from the runtime node) with the counts of
both links. Config: the keys of :class:`~services.gateway.params.GatewayParams`
(``natnav gateway --help`` lists them; ``deploy/gateway.example.toml`` sets each), layered
defaults < file < environment < command line (docs/runtime.md).
"""

from __future__ import annotations

import logging
from collections.abc import Callable

from protocol.errors import ProtocolError
from protocol.messages import LaserScan, Message, Odometry
from services.gateway.app import Gateway, check_config
from services.gateway.params import GatewayParams
from services.runtime.command import entry_point, service_args
from services.runtime.config import Config
from services.runtime.node import Node
from services.runtime.shutdown import shutdown_signals

log = logging.getLogger("natnav.gateway")

#: Service name (config table, health, liveliness).
SERVICE = "gateway"
#: How often link state is copied into health, s.
MONITOR_PERIOD_S = 0.2


def main(config: Config) -> int:
    """Run the gateway until SIGINT/SIGTERM; return the exit code (0 on a clean stop).

    Raises:
        ConfigError: a bad value or vehicle profile, before the session is opened.
    """
    check_config(config)
    with Node(SERVICE, config) as node:
        odom_pub = node.publisher("odometry")
        scan_pub = node.publisher("scan")

        def put_odometry(msg: Odometry) -> None:
            _put(node, odom_pub.put, msg)

        def put_scan(msg: LaserScan) -> None:
            _put(node, scan_pub.put, msg)

        gateway = Gateway(config, publish_odometry=put_odometry, publish_scan=put_scan,
                          health=node.health, source=node.name)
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


@entry_point(SERVICE)
def cli(argv: list[str]) -> int:
    """Entry point of ``natnav gateway``: parse arguments, then :func:`main`."""
    config, _ = service_args(
        SERVICE, GatewayParams, argv,
        description="CAN (python-can) and SICK LMS (serial/UDP) in, odometry and scans out "
                    "on Zenoh.")
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    return main(config)
