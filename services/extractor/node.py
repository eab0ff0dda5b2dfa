"""``natnav extractor``: the CSS landmark extractor as a Zenoh service.

Subscribes to ``scan`` and ``odometry`` (stream registry), publishes ``landmarks`` with
the scan's header stamp and sequence number (and, with ``publish_scale_space``, the
whole ``scale_space`` map). Health (1 Hz, by the runtime): counts ``scans_in``,
``odometry_in``, ``landmarks_out``; drops by reason (``bad_scan``, ``no_odometry``,
``scan_out_of_order``, ``odometry_out_of_order``, ``decode_*``); metric
``processing_ms`` (last scan) and ``processing_ms_max``.

Config keys (besides the runtime's common ones): :class:`ExtractorParams`, i.e. every
field of :class:`~services.extractor.params.CssParams` under its own name
(``sigma_min``, ``sigma_unit``, ``persist_k``, ...), ``vehicle_profile`` and
``publish_scale_space``; ``natnav extractor --help`` lists them, docs/extractor.md
explains the defaults.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from protocol.messages import LaserScan, Odometry
from protocol.vehicle import load_profile
from services.extractor.params import CssParams, ExtractorParams
from services.extractor.service import ExtractorService
from services.runtime.command import entry_point, service_args
from services.runtime.config import Config
from services.runtime.node import Node
from services.runtime.params import build
from services.runtime.params import defaults as schema_defaults

SERVICE = "extractor"


def defaults() -> dict[str, Any]:
    """Config defaults: the CssParams fields plus the node's own keys."""
    return schema_defaults(ExtractorParams)


def params_from_config(config: Mapping[str, Any]) -> CssParams:
    """CssParams from a config mapping (other keys ignored), checked.

    Raises:
        BadValueError: a value of the wrong type or out of range (naming the key).
    """
    sources = {k: config.source(k) for k in config} if isinstance(config, Config) else None
    css: CssParams = build(CssParams, config, sources=sources)
    return css


def attach(node: Node, service: ExtractorService, *, publish_scale_space: bool = False) -> None:
    """Wire the service into a started node: subscriptions, publishers, health."""
    pub = node.publisher("landmarks")
    ss_pub = node.publisher("scale_space") if publish_scale_space else None
    worst = [0.0]

    def on_odometry(msg: Odometry) -> None:
        service.on_odometry(msg)
        node.health.count("odometry_in")

    def on_scan(msg: LaserScan) -> None:
        drops_before = dict(service.counters.drops)
        lms, ss = service.on_scan(msg, want_scale_space=publish_scale_space)
        for reason, n in service.counters.drops.items():
            if n > drops_before.get(reason, 0):
                node.health.drop(reason, n - drops_before.get(reason, 0))
        node.health.count("scans_in")
        if lms is None:
            return
        pub.put(lms, keep_seq=True)
        if ss_pub is not None and ss is not None:
            ss_pub.put(ss, keep_seq=True)
        node.health.count("landmarks_out", len(lms))
        ms = 1e3 * service.counters.last_processing_s
        worst[0] = max(worst[0], ms)
        node.health.metric("processing_ms", ms)
        node.health.metric("processing_ms_max", worst[0])

    node.subscribe("odometry", on_odometry, Odometry)
    node.subscribe("scan", on_scan, LaserScan)


def main(config: Config) -> int:
    """Run the extractor until SIGINT/SIGTERM; returns the exit code.

    Raises:
        ConfigError: a bad value or vehicle profile, before the session is opened.
    """
    params: ExtractorParams = config.build(ExtractorParams)
    geometry = load_profile(params.vehicle_profile).geometry
    with Node(SERVICE, config) as node:
        service = ExtractorService(params.css, geometry, source=config.node_name)
        attach(node, service, publish_scale_space=params.publish_scale_space)
        return node.spin()


@entry_point(SERVICE)
def cli(argv: list[str]) -> int:
    """Entry point of ``natnav extractor``."""
    config, _ = service_args(SERVICE, ExtractorParams, argv, description=__doc__)
    return main(config)
