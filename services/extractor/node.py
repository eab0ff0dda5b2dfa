"""``natnav extractor``: the CSS landmark extractor as a Zenoh service.

Subscribes to ``scan`` and ``odometry`` (stream registry), publishes ``landmarks`` with
the scan's header stamp and sequence number (and, with ``publish_scale_space``, the
whole ``scale_space`` map). Health (1 Hz, by the runtime): counts ``scans_in``,
``odometry_in``, ``landmarks_out``; drops by reason (``bad_scan``, ``no_odometry``,
``scan_out_of_order``, ``odometry_out_of_order``, ``decode_*``); metric
``processing_ms`` (last scan) and ``processing_ms_max``.

Config keys (besides the runtime's common ones): every field of
:class:`~services.extractor.params.CssParams` under its own name (``sigma_min``,
``sigma_unit``, ``persist_k``, ... see docs/extractor.md), ``vehicle_profile``
(str, "acfr_ute": geometry for the odometry motion between scans) and
``publish_scale_space`` (bool, false).
"""

from __future__ import annotations

import sys
from collections.abc import Mapping
from dataclasses import fields
from typing import Any

from protocol.messages import LaserScan, Odometry
from protocol.vehicle import DEFAULT_PROFILE, VehicleProfileError, load_profile
from services.extractor.errors import ExtractorError
from services.extractor.params import CssParams
from services.extractor.service import ExtractorService
from services.runtime.config import Config, ConfigError, load_config
from services.runtime.node import Node

SERVICE = "extractor"


def defaults() -> dict[str, Any]:
    """Config defaults: the CssParams fields plus the node's own keys."""
    base = CssParams()
    out: dict[str, Any] = {f.name: getattr(base, f.name) for f in fields(CssParams)}
    out["vehicle_profile"] = DEFAULT_PROFILE
    out["publish_scale_space"] = False
    return out


def params_from_config(config: Mapping[str, Any]) -> CssParams:
    """CssParams from a config mapping (unknown keys ignored); raises ExtractorError."""
    kw: dict[str, Any] = {}
    for f in fields(CssParams):
        if f.name in config:
            v = config[f.name]
            kw[f.name] = float(v) if isinstance(getattr(CssParams(), f.name), float) else v
    return CssParams(**kw)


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
    """Run the extractor until SIGINT/SIGTERM; returns the exit code."""
    params = params_from_config(config)
    geometry = load_profile(config.get_str("vehicle_profile")).geometry
    with Node(SERVICE, config) as node:
        service = ExtractorService(params, geometry, source=config.node_name)
        attach(node, service, publish_scale_space=config.get_bool("publish_scale_space"))
        return node.spin()


def cli(argv: list[str]) -> int:
    """Entry point of ``natnav extractor``."""
    if argv and argv[0] in ("-h", "--help"):
        sys.stdout.write(
            "usage: natnav extractor [--set KEY=VALUE ...] [--config FILE] [--connect EP] "
            "[--listen EP] [--name NAME] [--vehicle-id ID]\n"
            "keys: " + ", ".join(sorted(defaults())) + "\n"
        )
        return 0
    try:
        config = load_config(SERVICE, defaults(), argv)
        return main(config)
    except (ConfigError, ExtractorError, VehicleProfileError) as exc:
        sys.stderr.write(f"natnav extractor: {exc}\n")
        return 2
