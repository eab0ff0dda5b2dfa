"""Crash-safe MCAP writing and lenient reading of natnav recordings.

Writing (:class:`RecordingWriter`): chunked MCAP (zstd), chunks of at most
:data:`DEFAULT_CHUNK_BYTES`; the caller calls :meth:`RecordingWriter.flush` at least
every second, which closes the open chunk and flushes the file. A recorder killed
with SIGKILL therefore leaves a file whose every complete record is readable: all
messages but those of the last, unflushed, second. (The writer keeps one index
entry per chunk for the summary, about 0.5 KiB each: at one chunk a second that is
2 MiB an hour; ``natnav record --set split_minutes=N`` bounds it.)

Reading (:func:`read_recording`): walks the records sequentially and stops at the
first incomplete or damaged one (no footer / summary needed), so a cut file reads up
to its last complete chunk. A finished file reads the same way, to its end.
"""

from __future__ import annotations

import struct
from collections.abc import Iterator
from dataclasses import dataclass, field
from io import BytesIO
from pathlib import Path
from typing import BinaryIO

from mcap.exceptions import McapError
from mcap.records import Channel, Chunk, Footer, Message, Metadata, Schema
from mcap.stream_reader import StreamReader, breakup_chunk
from mcap.writer import CompressionType, Writer

from protocol import messages as pm
from protocol.errors import DataError, DecodeError, EncodeError
from protocol.ros2.convert import TwistModel, present
from services.recorder import channels as ch
from services.recorder import ros2bag
from services.recorder.foxglove_map import schema_for, to_foxglove

#: Largest uncompressed chunk, bytes. The periodic flush closes chunks sooner (so a
#: crash loses at most one flush period); larger chunks mean fewer index entries.
DEFAULT_CHUNK_BYTES = 1024 * 1024
#: The caller should flush at least this often, s.
FLUSH_PERIOD_S = 1.0
MCAP_MAGIC = b"\x89MCAP0\r\n"
_RECORD_HEADER = struct.Struct("<BQ")  # opcode, length


@dataclass
class WriterStats:
    """Counters of a :class:`RecordingWriter`."""

    raw: int = 0
    foxglove: int = 0
    ros2: int = 0
    ros2_failed: int = 0
    undecodable: int = 0
    unknown_key: int = 0
    flushes: int = 0
    by_stream: dict[str, int] = field(default_factory=dict)


class RecordingWriter:
    """Writes raw natnav payloads and their Foxglove views to one MCAP file.

    Args:
        out: path or binary stream (the writer does not close a stream it did not open).
        chunk_size_bytes: chunk size target, bytes.
        compression: ``"zstd"``, ``"lz4"`` or ``"none"``.
        foxglove: also write the Foxglove-schema channels.
        metadata: string pairs stored as the ``natnav.recording`` metadata record.
        ros2: write the rosbag2 layout instead (:mod:`services.recorder.ros2bag`): raw
            samples as CDR ``RawSample`` channels plus the ROS 2 presentation topics;
            excludes ``foxglove``.
        ros2_namespace: namespace of the presentation's relative topic names.
        twist_model: vehicle model for the odometry topic (None: no odometry topic).
    """

    def __init__(
        self,
        out: Path | BinaryIO,
        *,
        chunk_size_bytes: int = DEFAULT_CHUNK_BYTES,
        compression: str = "zstd",
        foxglove: bool = True,
        metadata: dict[str, str] | None = None,
        ros2: bool = False,
        ros2_namespace: str = "/natnav",
        twist_model: TwistModel | None = None,
    ) -> None:
        if ros2 and foxglove:
            raise ValueError("the rosbag2 layout has no Foxglove channels (foxglove=False)")
        comp = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4,
                "none": CompressionType.NONE}[compression]
        if isinstance(out, Path):
            self._file: BinaryIO | None = open(out, "wb")  # noqa: SIM115 - closed in close()
            stream: BinaryIO = self._file
        else:
            self._file, stream = None, out
        self._stream = stream
        self._writer = Writer(stream, chunk_size=chunk_size_bytes, compression=comp)
        self._writer.start(profile=ros2bag.PROFILE if ros2 else "", library="natnav-recorder")
        self._ros2 = ros2
        self._ros2_namespace = ros2_namespace
        self._twist_model = twist_model
        self._bag = ros2bag.BagStats()
        self._bag_file = out.name if isinstance(out, Path) else "recording.mcap"
        self._ros_ids: dict[str, tuple[int, ros2bag.ChannelSpec]] = {}
        if metadata:
            self._writer.add_metadata(ch.RECORDING_METADATA, dict(metadata))
        self._foxglove = foxglove
        self._raw_ids: dict[str, int] = {}
        self._fox_ids: dict[str, int] = {}
        self._schema_ids: dict[str, int] = {}
        self._seq: dict[int, int] = {}
        self.stats = WriterStats()
        self._closed = False

    def _raw_channel(self, key: str, match: ch.KeyMatch) -> int:
        cid = self._raw_ids.get(key)
        if cid is None:
            cid = self._writer.register_channel(key, ch.RAW_ENCODING, 0, ch.raw_metadata(match))
            self._raw_ids[key] = cid
        return cid

    def _ros_channel(self, spec: ros2bag.ChannelSpec) -> int:
        found = self._ros_ids.get(spec.topic)
        if found is not None:
            return found[0]
        sid = self._schema_ids.get(spec.schema.name)
        if sid is None:
            sid = self._writer.register_schema(spec.schema.name, spec.schema.encoding,
                                               spec.schema.data)
            self._schema_ids[spec.schema.name] = sid
        cid = self._writer.register_channel(spec.topic, ros2bag.cdr.MESSAGE_ENCODING, sid,
                                            spec.metadata)
        self._ros_ids[spec.topic] = (cid, spec)
        return cid

    def _add_ros(self, spec: ros2bag.ChannelSpec, log_time_ns: int, publish_ns: int,
                 data: bytes) -> None:
        self._add(self._ros_channel(spec), log_time_ns, publish_ns, data)
        self._bag.add(spec, log_time_ns)

    def _write_ros2(self, key: str, match: ch.KeyMatch, payload: bytes, msg: pm.Message | None,
                    log_time_ns: int, publish_ns: int) -> None:
        raw = ros2bag.raw_channel(key, ch.raw_metadata(match))
        self._add_ros(raw, log_time_ns, publish_ns, ros2bag.raw_sample(key, payload))
        if msg is None:
            return
        try:
            out = [(ros2bag.presentation_channel(p.topic, self._ros2_namespace),
                    ros2bag.cdr.serialize(p.message, p.topic.msgtype))
                   for p in present(msg, vehicle_id=match.vehicle_id,
                                    twist_model=self._twist_model)]
        except EncodeError:
            self.stats.ros2_failed += 1
            return
        for spec, data in out:
            self._add_ros(spec, log_time_ns, publish_ns, data)
            self.stats.ros2 += 1

    def _fox_channel(self, topic: str) -> int:
        cid = self._fox_ids.get(topic)
        if cid is None:
            s = schema_for(topic)
            sid = self._schema_ids.get(s.name)
            if sid is None:
                sid = self._writer.register_schema(s.name, s.encoding, s.data)
                self._schema_ids[s.name] = sid
            cid = self._writer.register_channel(topic, s.message_encoding, sid, {})
            self._fox_ids[topic] = cid
        return cid

    def _add(self, cid: int, log_time_ns: int, publish_time_ns: int, data: bytes) -> None:
        seq = self._seq.get(cid, 0)
        self._seq[cid] = (seq + 1) & 0xFFFFFFFF
        self._writer.add_message(cid, log_time_ns, data, publish_time_ns, seq)

    def write(self, key: str, payload: bytes, log_time_ns: int) -> bool:
        """Record one sample received on ``key`` at ``log_time_ns`` (ns, recorder clock).

        The raw payload is written whatever it holds (publish time = its header stamp
        if it decodes, else ``log_time_ns``); the Foxglove views only if it decodes.
        Returns False (and counts) for a key outside the registry.
        """
        match = ch.match_key(key)
        if match is None:
            self.stats.unknown_key += 1
            return False
        try:
            msg: pm.Message | None = pm.decode(payload)
        except DecodeError:
            msg = None
            self.stats.undecodable += 1
        publish_ns = msg.header.stamp_ns if msg is not None else log_time_ns
        if self._ros2:
            self._write_ros2(key, match, bytes(payload), msg, log_time_ns, publish_ns)
        else:
            self._add(self._raw_channel(key, match), log_time_ns, publish_ns, bytes(payload))
        self.stats.raw += 1
        name = match.stream.name
        self.stats.by_stream[name] = self.stats.by_stream.get(name, 0) + 1
        if self._foxglove and msg is not None:
            for out in to_foxglove(msg):
                self._add(self._fox_channel(out.topic), log_time_ns, publish_ns, out.data)
                self.stats.foxglove += 1
        return True

    def flush(self) -> None:
        """Close the open chunk and flush the file to the OS (survives SIGKILL)."""
        self._writer.flush()
        self.stats.flushes += 1

    def close(self) -> None:
        """Write the summary and footer; close the file if this writer opened it."""
        if self._closed:
            return
        self._closed = True
        if self._ros2:
            self._writer.add_metadata("rosbag2", {
                "serialized_metadata": ros2bag.bag_metadata(self._bag, self._bag_file)})
        self._writer.finish()
        self._stream.flush()
        if self._file is not None:
            self._file.close()


# --------------------------------------------------------------------------- reading


def complete_prefix(data: bytes | memoryview) -> tuple[int, bool]:
    """Length of the longest prefix of ``data`` made of whole MCAP records, and whether
    the file is finished (footer and closing magic present).

    Raises McapError if ``data`` does not start with the MCAP magic.
    """
    if bytes(data[: len(MCAP_MAGIC)]) != MCAP_MAGIC:
        raise McapError("not an MCAP file (bad magic)")
    pos = len(MCAP_MAGIC)
    size = len(data)
    while pos + _RECORD_HEADER.size <= size:
        opcode, length = _RECORD_HEADER.unpack_from(data, pos)
        end = pos + _RECORD_HEADER.size + length
        if end > size:
            break
        pos = end
        if opcode == 0x02:  # footer
            return pos, bytes(data[pos:pos + len(MCAP_MAGIC)]) == MCAP_MAGIC
    return pos, False


@dataclass(frozen=True)
class RecordedMessage:
    """One message of a recording with its channel.

    Attributes:
        topic: Zenoh key (raw) or Foxglove topic.
        encoding: channel message encoding (:data:`channels.RAW_ENCODING`, protobuf, json).
        schema_name: schema name, "" for raw channels.
        metadata: channel metadata.
        log_time_ns, publish_time_ns: MCAP times, ns.
        sequence: per-channel counter.
        data: message bytes.
    """

    topic: str
    encoding: str
    schema_name: str
    metadata: dict[str, str]
    log_time_ns: int
    publish_time_ns: int
    sequence: int
    data: bytes

    @property
    def is_raw(self) -> bool:
        return self.encoding == ch.RAW_ENCODING


@dataclass
class Recording:
    """What :func:`read_recording` found.

    Attributes:
        messages: every readable message, in file order.
        schemas: schema id -> Schema record.
        metadata: the ``natnav.recording`` metadata (empty if none).
        finished: the file has its footer (the recorder closed it).
        readable_bytes: bytes of whole records read; total_bytes: file size.
        damaged: a chunk failed its CRC or could not be decompressed (reading stopped).
    """

    messages: list[RecordedMessage] = field(default_factory=list)
    schemas: dict[int, Schema] = field(default_factory=dict)
    metadata: dict[str, str] = field(default_factory=dict)
    finished: bool = False
    readable_bytes: int = 0
    total_bytes: int = 0
    damaged: bool = False

    def raw(self) -> list[RecordedMessage]:
        """Raw natnav messages, in file order."""
        return [m for m in self.messages if m.is_raw]


def _records(data: bytes) -> Iterator[object]:
    reader = StreamReader(BytesIO(data), emit_chunks=True, validate_crcs=False)
    try:
        yield from reader.records
    except McapError:  # EndOfFile at the end of an unfinished prefix
        return


def read_recording(path: Path | str) -> Recording:
    """Read every complete record of an MCAP recording (finished or cut short).

    Raises:
        DataError: no such file, unreadable, or not an MCAP file (bad magic).
    """
    try:
        data = Path(path).read_bytes()
    except FileNotFoundError:
        raise DataError("no such recording", where=str(path)) from None
    except OSError as exc:
        raise DataError(f"cannot read the recording: {exc.strerror or exc}", where=str(path)) \
            from None
    try:
        end, finished = complete_prefix(data)
    except McapError as exc:
        what = "an empty file" if not data else str(exc)
        raise DataError(f"not a natnav recording: {what}", where=str(path)) from None
    rec = Recording(finished=finished, readable_bytes=end, total_bytes=len(data))
    chans: dict[int, Channel] = {}

    def take(record: object) -> None:
        if isinstance(record, Schema):
            rec.schemas[record.id] = record
        elif isinstance(record, Channel):
            chans[record.id] = record
        elif isinstance(record, Metadata) and record.name == ch.RECORDING_METADATA:
            rec.metadata = dict(record.metadata)
        elif isinstance(record, Message):
            c = chans.get(record.channel_id)
            if c is None:
                return
            s = rec.schemas.get(c.schema_id)
            if s is not None and s.name == ros2bag.cdr.RAW_SAMPLE:
                try:  # a raw natnav sample of the rosbag2 layout: as a raw channel
                    key, payload = ros2bag.raw_of(record.data)
                except DecodeError:
                    rec.damaged = True
                    return
                rec.messages.append(RecordedMessage(
                    key, ch.RAW_ENCODING, "", dict(c.metadata), record.log_time,
                    record.publish_time, record.sequence, payload))
                return
            rec.messages.append(RecordedMessage(
                c.topic, c.message_encoding, s.name if s else "", dict(c.metadata),
                record.log_time, record.publish_time, record.sequence, bytes(record.data)))

    for record in _records(data[:end]):
        if isinstance(record, Chunk):
            try:
                inner = breakup_chunk(record, validate_crc=True)
            except Exception:  # noqa: BLE001 - CRC, zstd, lz4 or parse error: a damaged chunk
                rec.damaged = True
                break
            for r in inner:
                take(r)
        elif isinstance(record, Footer):
            break
        else:
            take(record)
    return rec
