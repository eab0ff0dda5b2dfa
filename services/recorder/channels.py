"""Mapping between Zenoh keys of the stream registry and MCAP raw channels (pure).

A recording holds one *raw* MCAP channel per Zenoh key seen (``natnav/ute1/pose``,
``natnav/ute1/health/extractor``, ...): topic = the key itself, message encoding
:data:`RAW_ENCODING` (the natnav msgpack payload, byte for byte), no schema (schema
id 0), and metadata naming the registry stream, the vehicle id and the wire schema
version. Replay publishes these payloads back on their topic (or on the same stream
of another vehicle).

Foxglove-schema channels (see :mod:`services.recorder.foxglove_map`) have topics
starting with ``/`` and never collide with raw ones.
"""

from __future__ import annotations

from dataclasses import dataclass

from protocol.messages import SCHEMA_VERSION
from protocol.streams import STREAMS, Stream, StreamKind, recorded_streams, stream

#: MCAP message encoding of raw natnav payloads (msgpack maps, protocol.messages).
RAW_ENCODING = "natnav-msgpack"
#: Metadata keys of a raw channel.
META_STREAM = "natnav.stream"
META_VEHICLE = "natnav.vehicle_id"
META_SCHEMA_VERSION = "natnav.schema_version"
META_PAYLOAD = "natnav.payload"
#: Name of the MCAP metadata record describing the recording.
RECORDING_METADATA = "natnav.recording"


@dataclass(frozen=True)
class KeyMatch:
    """A concrete key resolved against the registry.

    Attributes:
        stream: the registry row.
        vehicle_id: the ``{vehicle}`` chunk of the key.
        parts: the other template chunks (``service``, ``instance``) by name.
    """

    stream: Stream
    vehicle_id: str
    parts: dict[str, str]


def match_key(key: str) -> KeyMatch | None:
    """Resolve a concrete key (no wildcards) to its registry stream, or None."""
    chunks = key.split("/")
    for s in STREAMS.values():
        template = s.key.split("/")
        if len(template) != len(chunks):
            continue
        found: dict[str, str] = {}
        for t, c in zip(template, chunks, strict=True):
            if t.startswith("{") and t.endswith("}"):
                if not c or any(ch in c for ch in "*$?#"):
                    break
                found[t[1:-1]] = c
            elif t != c:
                break
        else:
            vehicle = found.pop("vehicle", "")
            return KeyMatch(s, vehicle, found)
    return None


def rekey(match: KeyMatch, vehicle_id: str) -> str:
    """The key of the same stream (and service / instance) for another vehicle."""
    return match.stream.key.format(vehicle=vehicle_id, **{"service": "*", "instance": "*",
                                                           **match.parts})


def raw_metadata(match: KeyMatch) -> dict[str, str]:
    """Metadata of the raw MCAP channel of a key."""
    return {
        META_STREAM: match.stream.name,
        META_VEHICLE: match.vehicle_id,
        META_PAYLOAD: match.stream.payload,
        META_SCHEMA_VERSION: str(SCHEMA_VERSION),
    }


def subscription_keys(vehicle_id: str, names: list[str] | None = None) -> list[str]:
    """Key expressions the recorder subscribes to.

    Args:
        vehicle_id: vehicle whose streams to record.
        names: registry stream names; None means :func:`protocol.streams.recorded_streams`.
            Queryables and liveliness streams cannot be recorded (ValueError).
    """
    rows = recorded_streams() if names is None else [stream(n) for n in names]
    out = []
    for s in rows:
        if s.kind is not StreamKind.PUBLICATION:
            raise ValueError(f"stream {s.name!r} is a {s.kind.value}, not a publication")
        out.append(s.key.format(vehicle=vehicle_id, service="*", instance="*"))
    return out
