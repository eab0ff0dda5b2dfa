"""The registry of every natnav stream: one table, read by services, hw_sim, the
recorder, liveness checks and tests.

Key expressions live under ``natnav/<vehicle_id>/...``. ``payload`` names the message
kind from :mod:`protocol.messages` (the value of its ``KIND``). ``rate_hz`` is the
nominal rate used by health checks and hw_sim (0 for event-driven streams).
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum

#: Root of every natnav key expression.
ROOT = "natnav"
#: Vehicle id used when a config does not name one.
DEFAULT_VEHICLE_ID = "ute1"


class StreamKind(StrEnum):
    """How a stream is carried over Zenoh."""

    PUBLICATION = "pub"  # put/subscribe
    QUERYABLE = "query"  # get/queryable (request -> reply)
    LIVELINESS = "liveliness"  # liveliness tokens, no payload


@dataclass(frozen=True)
class Stream:
    """One row of the registry.

    Attributes:
        name: short name used in code and on the command line (``natnav echo pose``).
        key: key-expression template; ``{vehicle}`` and, for some, ``{service}`` /
            ``{instance}`` are filled by :func:`key_for`.
        payload: message kind carried (request kind for queryables), or "" for tokens.
        reply: reply message kind of a queryable, else "".
        rate_hz: nominal rate in Hz; 0 for event-driven streams.
        recorded: whether ``natnav record`` records it by default.
        kind: publication, queryable or liveliness.
        description: one line for ``--help`` and docs.
    """

    name: str
    key: str
    payload: str
    rate_hz: float
    recorded: bool
    kind: StreamKind = StreamKind.PUBLICATION
    reply: str = ""
    description: str = ""


STREAMS: dict[str, Stream] = {
    s.name: s
    for s in (
        Stream("odometry", "natnav/{vehicle}/sensor/odometry", "odometry", 40.0, True,
               description="encoder wheel speed and steering from CAN, at the CAN rate"),
        Stream("scan", "natnav/{vehicle}/sensor/scan", "scan", 5.0, True,
               description="laser scans (LMS2xx), ranges in the laser frame"),
        Stream("ground_truth", "natnav/{vehicle}/sensor/ground_truth", "ground_truth", 5.0, True,
               description="RTK DGPS / simulator truth of the laser point, for mapping and scoring"),
        Stream("landmarks", "natnav/{vehicle}/landmarks", "landmarks", 5.0, True,
               description="persistent CSS dominant points of each scan, laser frame"),
        Stream("scale_space", "natnav/{vehicle}/css/scale_space", "scale_space", 0.0, False,
               description="whole CSS scale-space map of a scan, on request"),
        Stream("pose", "natnav/{vehicle}/pose", "pose", 40.0, True,
               description="EKF pose of the laser point in the world frame, with covariance"),
        Stream("map_query", "natnav/{vehicle}/map/query", "map_query", 0.0, False,
               kind=StreamKind.QUERYABLE, reply="map_reply",
               description="region or whole-map queries to the map service"),
        Stream("map_update", "natnav/{vehicle}/map/update", "map_reply", 0.0, True,
               description="whole map, published by the map service at start and on each new version"),
        Stream("map_offer", "natnav/{vehicle}/map/offer", "landmark_offer", 0.0, True,
               description="provisional landmarks past the map's edge, offered by the localizer "
               "to the map service"),
        Stream("set_pose", "natnav/{vehicle}/localizer/set_pose", "set_pose", 0.0, False,
               kind=StreamKind.QUERYABLE, reply="ack",
               description="(re)initialise the localizer's pose with covariance"),
        Stream("health", "natnav/{vehicle}/health/{service}", "health", 1.0, True,
               description="per-service health at 1 Hz: rates, drops by reason, last error"),
        Stream("liveliness", "natnav/{vehicle}/alive/{service}/{instance}", "", 0.0, False,
               kind=StreamKind.LIVELINESS,
               description="one liveliness token per running process"),
    )
}


def stream(name: str) -> Stream:
    """Return the registry row ``name``; raises ``KeyError`` naming the known streams."""
    try:
        return STREAMS[name]
    except KeyError:
        raise KeyError(f"unknown stream {name!r}; known: {', '.join(STREAMS)}") from None


def key_for(name: str, vehicle_id: str, *, service: str = "*", instance: str = "*") -> str:
    """Key expression of stream ``name`` for ``vehicle_id``.

    ``service`` and ``instance`` fill the health and liveliness templates; their
    default ``*`` gives a wildcard expression for subscribers.
    """
    _check_chunk(vehicle_id, "vehicle_id")
    if service != "*":
        _check_chunk(service, "service")
    if instance != "*":
        _check_chunk(instance, "instance")
    return stream(name).key.format(vehicle=vehicle_id, service=service, instance=instance)


def recorded_streams() -> list[Stream]:
    """Streams recorded by default, in registry order."""
    return [s for s in STREAMS.values() if s.recorded]


def _check_chunk(value: str, what: str) -> None:
    bad = set("/*$?#") & set(value)
    if not value or bad:
        raise ValueError(f"{what} {value!r} must be a non-empty key chunk without / * $ ? #")
