"""``natnav mapper``: the map service, a Zenoh queryable over a landmark map file.

Answers ``map_query`` (stream registry) with a ``map_reply``: the confirmed landmarks
within a disc (centre, radius) or the whole map, with the map version and each one's
existence probability. Publishes the whole map on ``map_update`` at start and whenever
the file's version changes (e.g. after ``natnav map build`` or ``natnav map merge``
wrote to it, or an offered landmark was kept).

With ``accept_offers`` it subscribes to ``map_offer``: provisional landmarks a localizer
found past the map's edge; they are kept in the file and served once seen on
``offer_promote_passes`` passes (:mod:`services.mapper.offers`).

Config keys (besides the runtime's common ones; docs/runtime.md for the layers):
:class:`MapperParams` (``natnav mapper --help``); ``natnav mapper MAP.sqlite`` sets
``map_path``.
"""

from __future__ import annotations

import os
import sqlite3
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from protocol.errors import BadFileError
from protocol.messages import Header, LandmarkOffer, MapQuery, MapReply
from services.mapper.offers import OfferParams, OfferResult, apply_offer
from services.mapper.store import Landmarks, MapStore
from services.runtime.command import entry_point, service_args
from services.runtime.config import ArgumentParser, Config
from services.runtime.node import Node
from services.runtime.params import defaults as schema_defaults
from services.runtime.params import nested, param
from services.runtime.shutdown import shutdown_signals

SERVICE = "mapper"


@dataclass(frozen=True)
class MapperParams:
    """Keys of ``natnav mapper``."""

    map_path: str = param("", "path", "SQLite map file to serve (natnav map build -o); "
                          "required")
    watch_period_s: float = param(1.0, "s", "how often the file's map version is checked "
                                  "(a new version is published on map_update)", gt=0.0)
    publish_on_start: bool = param(True, "", "publish the whole map on map_update once at "
                                   "start")
    accept_offers: bool = param(True, "", "keep the provisional landmarks localizers offer on "
                                "map_offer (opens the map file writable; a read-only file is "
                                "served without)")
    offer: OfferParams = nested(OfferParams, "offer_", "offered landmarks")


def defaults() -> dict[str, Any]:
    """Config defaults of the map service."""
    return schema_defaults(MapperParams)


def to_reply(lms: Landmarks, version: int, stamp_ns: int = 0) -> MapReply:
    """Landmarks as a wire ``MapReply``."""
    return MapReply(
        header=Header(stamp_ns=stamp_ns, seq=0, source=SERVICE),
        map_version=int(version),
        ids=lms.ids.astype(np.int64),
        x_m=lms.xy_m[:, 0].astype(np.float64),
        y_m=lms.xy_m[:, 1].astype(np.float64),
        cov_xy=lms.cov_m2.astype(np.float64),
        kind=np.clip(lms.kind, 0, 255).astype(np.uint8),
        sightings=np.clip(lms.sightings, 0, 2**31 - 1).astype(np.int32),
        exist_prob=np.clip(lms.exist_prob, 0.0, 1.0).astype(np.float32),
    )


class MapService:
    """The service's behaviour over an open store (thread-safe)."""

    def __init__(self, store: MapStore, offer: OfferParams | None = None) -> None:
        self.store = store
        self.offer_params = offer or OfferParams()
        self._lock = threading.Lock()
        self.published_version = -1

    def offer(self, msg: LandmarkOffer) -> OfferResult:
        """Keep a localizer's offered landmarks (the store must be writable)."""
        with self._lock:
            return apply_offer(self.store, msg, self.offer_params)

    def answer(self, q: MapQuery) -> MapReply:
        """Reply to a region or whole-map query."""
        with self._lock:
            version = self.store.version
            lms = self.store.all() if q.whole else self.store.query_radius(
                q.centre_x_m, q.centre_y_m, q.radius_m)
        return to_reply(lms, version, q.header.stamp_ns)

    def whole_if_new(self) -> MapReply | None:
        """The whole map when its version differs from the last published one."""
        with self._lock:
            version = self.store.version
            if version == self.published_version:
                return None
            self.published_version = version
            return to_reply(self.store.all(), version)


def attach(node: Node, service: MapService) -> None:
    """Wire the service into a started node (the queryable)."""

    def handler(q: MapQuery) -> MapReply:
        reply = service.answer(q)
        node.health.count("queries")
        node.health.metric("last_reply_landmarks", float(len(reply)))
        return reply

    node.queryable("map_query", handler, MapQuery)


def attach_offers(node: Node, service: MapService) -> None:
    """Subscribe to ``map_offer`` (the store must be writable)."""

    def on_offer(msg: LandmarkOffer) -> None:
        try:
            res = service.offer(msg)
        except (ValueError, np.linalg.LinAlgError, sqlite3.Error) as exc:  # counted, not fatal
            node.health.drop("offer_rejected")
            node.health.error(f"offer from {msg.session!r} rejected: {exc}")
            return
        node.health.count("offers")
        node.health.count("offered_landmarks", len(msg))
        if res.promoted:
            node.health.count("landmarks_kept", len(res.promoted))
        node.health.metric("provisional_landmarks", float(service.store.count(provisional=True)))

    node.subscribe("map_offer", on_offer, LandmarkOffer, min_rate_hz=0.0)


def main(config: Config) -> int:
    """Run the map service until SIGINT/SIGTERM; 0 on a clean stop.

    Raises:
        BadFileError: no map file, before the session is opened.
    """
    path = config.get_str("map_path")
    if not path or not Path(path).exists():
        raise BadFileError(f"map_path {path!r} does not exist" if path else
                           "no map file: give natnav mapper MAP.sqlite or --set map_path=...",
                           key="map_path", where=config.source("map_path"))
    if Path(path).is_file() and Path(path).stat().st_size == 0:
        # an empty file is no map (a writable open would make it a new, empty one)
        raise BadFileError("not a natnav map file (an empty file; build one with natnav map "
                           "build)", key="map_path", where=path)
    params: MapperParams = config.build(MapperParams)
    writable = params.accept_offers and os.access(path, os.W_OK) and \
        os.access(Path(path).parent, os.W_OK)
    with MapStore(path, readonly=not writable) as store, Node(SERVICE, config) as node:
        service = MapService(store, params.offer)
        attach(node, service)
        if writable:
            attach_offers(node, service)
        elif params.accept_offers:
            node.health.error(f"map file {path} is read-only: offered landmarks are not kept")
        pub = node.publisher("map_update")
        if not config.get_bool("publish_on_start"):
            service.published_version = store.version
        period = config.get_float("watch_period_s")
        with shutdown_signals(node.stop):
            while True:
                reply = service.whole_if_new()
                if reply is not None:
                    pub.put(reply)
                    node.health.count("map_updates")
                    node.health.metric("map_version", float(reply.map_version))
                    node.health.metric("map_landmarks", float(len(reply)))
                if node.wait(period):
                    break
    return 0


@entry_point(SERVICE)
def cli(argv: list[str]) -> int:
    """Entry point of ``natnav mapper``: ``natnav mapper [MAP.sqlite] [options]``."""
    parser = ArgumentParser(prog=f"natnav {SERVICE}")
    parser.add_argument("map", nargs="?", default=None, metavar="MAP.sqlite",
                        help="the map file to serve (sets map_path)")
    config, _ = service_args(SERVICE, MapperParams, argv, description=__doc__, parser=parser,
                             flags={"map": "map_path"})
    return main(config)
