"""``natnav record -o run.mcap``: record the registry's recorded streams to MCAP.

Subscribes to every stream of :func:`protocol.streams.recorded_streams` (or
``--streams``) for the vehicle, and writes each sample twice (see
:mod:`services.recorder.mcapio`): the raw msgpack payload on a channel named by its
Zenoh key, and its Foxglove-schema views (``/scan``, ``/pose``, ...). Samples are
queued by the Zenoh callbacks and written by the main thread, which flushes a
chunk at least every ``flush_period_s``: a recorder killed with SIGKILL leaves a
file readable up to its last flushed chunk. SIGINT / SIGTERM finish the file
(summary and footer) and exit 0. With ``split_minutes`` > 0 the recording goes on
in ``<stem>-001.mcap``, ``<stem>-002.mcap``, ... (each a finished MCAP file), which
bounds the writer's in-memory index on long runs.

With ``--ros2`` the file is a rosbag2 (docs/ros2.md): the raw samples as CDR
``natnav_msgs/msg/RawSample`` and natnav's ROS 2 topics (``/natnav/pose``, ``/tf``,
...) instead of the Foxglove views; ``ros2 bag``, ``rosbags``, ``natnav report`` and
``natnav replay`` all read it.

Options: ``-o FILE`` (required), ``--streams a,b`` (registry names), ``--duration S``,
``--no-foxglove``, ``--ros2``, plus the config keys below (``--set key=value``) and the common
runtime flags (``--connect``, ``--zenoh-config``, ``--vehicle-id``, ...).
"""

from __future__ import annotations

import argparse
import os
import queue
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import zenoh

from protocol.errors import BadValueError, UsageError
from services.recorder.channels import subscription_keys
from services.recorder.mcapio import DEFAULT_CHUNK_BYTES, FLUSH_PERIOD_S, RecordingWriter
from services.runtime.command import entry_point, service_args
from services.runtime.config import ArgumentParser
from services.runtime.node import Node
from services.runtime.params import defaults, param, vehicle_profile_param
from services.runtime.shutdown import shutdown_signals

SERVICE = "recorder"


@dataclass(frozen=True)
class RecordParams:
    """Keys of ``natnav record`` (config table ``[recorder]``)."""

    chunk_kib: int = param(DEFAULT_CHUNK_BYTES // 1024, "KiB", "MCAP chunk size target",
                           gt=0)
    flush_period_s: float = param(FLUSH_PERIOD_S, "s", "close a chunk and flush at least this "
                                  "often (what a recorder killed with SIGKILL loses at most)",
                                  gt=0.0)
    queue_max: int = param(20_000, "samples", "samples waiting to be written; beyond, new "
                           "samples are dropped (drop queue_full)", ge=1)
    compression: Literal["zstd", "lz4", "none"] = param("zstd", "", "chunk compression")
    split_minutes: float = param(0.0, "min", "start a new file (run-001.mcap, ...) this often, "
                                 "each a finished MCAP file; 0 = never", ge=0.0)
    vehicle_profile: str = vehicle_profile_param("its model gives the --ros2 odometry twist")


DEFAULTS = defaults(RecordParams)
#: Longest wait for a queued sample before checking the flush clock and stop flag, s.
POLL_S = 0.05


def _parser() -> argparse.ArgumentParser:
    p = ArgumentParser(prog="natnav record", description=__doc__.split("\n\n")[0])
    p.add_argument("-o", "--output", type=Path, required=True, help="MCAP file to write")
    p.add_argument("--streams", default=None,
                   help="comma-separated registry streams (default: every recorded stream)")
    p.add_argument("--duration", type=float, default=None, metavar="S",
                   help="stop after S seconds (default: until SIGINT/SIGTERM)")
    p.add_argument("--no-foxglove", action="store_true",
                   help="write only the raw natnav channels")
    p.add_argument("--ros2", action="store_true",
                   help="write a rosbag2 (ros2msg/cdr): raw samples as CDR plus the ROS 2 "
                        "topics of docs/ros2.md, no Foxglove channels")
    return p


@entry_point("record")
def cli(argv: list[str]) -> int:
    """Entry point of ``natnav record``; returns the exit code."""
    config, ns = service_args(SERVICE, RecordParams, argv, parser=_parser())
    names = [s.strip() for s in ns.streams.split(",") if s.strip()] if ns.streams else None
    try:
        keys = subscription_keys(config.vehicle_id, names)
    except (KeyError, ValueError) as exc:
        raise UsageError(str(exc.args[0] if isinstance(exc, KeyError) else exc),
                         where="--streams") from exc
    twist_model = None
    if ns.ros2:
        from services.ros2.presentation import twist_model_for
        try:
            twist_model = twist_model_for(config.get_str("vehicle_profile"))
        except ValueError as exc:
            raise BadValueError(str(exc), key="vehicle_profile",
                                where=config.source("vehicle_profile")) from exc
    flush_period_s = config.get_float("flush_period_s")
    inbox: queue.Queue[tuple[str, bytes, int]] = queue.Queue(maxsize=config.get_int("queue_max"))

    with Node(SERVICE, config) as node:
        def on_sample(sample: zenoh.Sample) -> None:
            key = str(sample.key_expr)
            data = sample.payload.to_bytes()
            try:
                inbox.put_nowait((key, data, time.time_ns()))
                node.health.message_in("recorded")
            except queue.Full:
                node.health.drop("queue_full")

        split_s = 60.0 * config.get_float("split_minutes")
        parts: list[Path] = []
        totals = {"raw": 0, "foxglove": 0, "ros2": 0, "undecodable": 0}
        by_stream: dict[str, int] = {}

        def open_part() -> RecordingWriter:
            i = len(parts)
            path = ns.output if i == 0 else ns.output.with_name(
                f"{ns.output.stem}-{i:03d}{ns.output.suffix}")
            parts.append(path)
            w = RecordingWriter(
                path,
                chunk_size_bytes=config.get_int("chunk_kib") * 1024,
                compression=config.get_str("compression"),
                foxglove=not (ns.no_foxglove or ns.ros2), ros2=ns.ros2,
                ros2_namespace=config.get_str("ros2_namespace"), twist_model=twist_model,
                metadata={"vehicle_id": config.vehicle_id, "keys": ",".join(keys),
                          "pid": str(os.getpid()), "part": str(i),
                          "start_time_ns": str(time.time_ns())},
            )
            w.flush()  # header, metadata: a file readable from its first second
            return w

        def close_part(w: RecordingWriter) -> None:
            w.close()
            for k in totals:
                totals[k] += getattr(w.stats, k)
            for k, n in w.stats.by_stream.items():
                by_stream[k] = by_stream.get(k, 0) + n

        writer = open_part()
        try:
            for key in keys:
                node.session.declare_subscriber(key, on_sample)
            sys.stdout.write(f"natnav record: recording {len(keys)} key expressions to "
                             f"{ns.output}\n")
            sys.stdout.flush()
            deadline = None if ns.duration is None else time.monotonic() + ns.duration
            last_flush = part_start = time.monotonic()
            with shutdown_signals(node.stop):
                while not node.stopping:
                    now = time.monotonic()
                    if deadline is not None and now >= deadline:
                        break
                    try:
                        key, data, t_ns = inbox.get(timeout=POLL_S)
                        writer.write(key, data, t_ns)
                    except queue.Empty:
                        pass
                    now = time.monotonic()
                    if split_s > 0 and now - part_start >= split_s:
                        close_part(writer)
                        writer = open_part()
                        part_start = last_flush = now
                    elif now - last_flush >= flush_period_s:
                        writer.flush()
                        last_flush = now
                        node.health.metric("queue_len", inbox.qsize())
        finally:
            while True:
                try:
                    key, data, t_ns = inbox.get_nowait()
                except queue.Empty:
                    break
                writer.write(key, data, t_ns)
            close_part(writer)
        streams = ", ".join(f"{k} {v}" for k, v in sorted(by_stream.items()))
        sys.stdout.write(
            f"natnav record: {totals['raw']} raw messages ({streams}), "
            f"{totals['foxglove']} Foxglove messages, {totals['ros2']} ROS 2 messages, "
            f"{totals['undecodable']} undecodable, "
            f"{node.health.drops().get('queue_full', 0)} dropped; wrote "
            f"{', '.join(str(p) for p in parts)}\n")
    return 0
