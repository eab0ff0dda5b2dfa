"""``natnav record -o run.mcap``: record the registry's recorded streams to MCAP.

Subscribes to every stream of :func:`protocol.streams.recorded_streams` (or
``--streams``) for the vehicle, and writes each sample twice (see
:mod:`services.recorder.mcapio`): the raw msgpack payload on a channel named by its
Zenoh key, and its Foxglove-schema views (``/scan``, ``/pose``, ...). Samples are
queued by the Zenoh callbacks and written by the main thread, which flushes a
chunk at least every ``flush_period_s``: a recorder killed with SIGKILL leaves a
file readable up to its last flushed chunk. SIGINT / SIGTERM finish the file
(summary and footer) and exit 0.

Options: ``-o FILE`` (required), ``--streams a,b`` (registry names), ``--duration S``,
``--no-foxglove``, plus the config keys below (``--set key=value``) and the common
runtime flags (``--connect``, ``--zenoh-config``, ``--vehicle-id``, ...).
"""

from __future__ import annotations

import argparse
import os
import queue
import sys
import time
from pathlib import Path

import zenoh

from services.recorder.channels import subscription_keys
from services.recorder.mcapio import DEFAULT_CHUNK_BYTES, FLUSH_PERIOD_S, RecordingWriter
from services.runtime.config import ConfigError, parse_args
from services.runtime.node import Node
from services.runtime.shutdown import shutdown_signals

SERVICE = "recorder"
DEFAULTS = {
    "chunk_kib": DEFAULT_CHUNK_BYTES // 1024,  # int: MCAP chunk size target, KiB
    "flush_period_s": FLUSH_PERIOD_S,  # float: close a chunk and flush at least this often, s
    "queue_max": 20_000,  # int: samples waiting to be written; beyond, new samples are dropped
    "compression": "zstd",  # str: chunk compression, zstd | lz4 | none
}
#: Longest wait for a queued sample before checking the flush clock and stop flag, s.
POLL_S = 0.05


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="natnav record", description=__doc__.split("\n\n")[0])
    p.add_argument("-o", "--output", type=Path, required=True, help="MCAP file to write")
    p.add_argument("--streams", default=None,
                   help="comma-separated registry streams (default: every recorded stream)")
    p.add_argument("--duration", type=float, default=None, metavar="S",
                   help="stop after S seconds (default: until SIGINT/SIGTERM)")
    p.add_argument("--no-foxglove", action="store_true",
                   help="write only the raw natnav channels")
    return p


def cli(argv: list[str]) -> int:
    """Entry point of ``natnav record``; returns the exit code."""
    try:
        config, ns = parse_args(SERVICE, DEFAULTS, argv, parser=_parser())
    except ConfigError as exc:
        sys.stderr.write(f"natnav record: {exc}\n")
        return 2
    names = [s.strip() for s in ns.streams.split(",") if s.strip()] if ns.streams else None
    try:
        keys = subscription_keys(config.vehicle_id, names)
    except (KeyError, ValueError) as exc:
        sys.stderr.write(f"natnav record: {exc}\n")
        return 2
    if config.get_str("compression") not in ("zstd", "lz4", "none"):
        sys.stderr.write("natnav record: compression must be zstd, lz4 or none\n")
        return 2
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

        writer = RecordingWriter(
            ns.output,
            chunk_size_bytes=config.get_int("chunk_kib") * 1024,
            compression=config.get_str("compression"),
            foxglove=not ns.no_foxglove,
            metadata={"vehicle_id": config.vehicle_id, "keys": ",".join(keys),
                      "pid": str(os.getpid()), "start_time_ns": str(time.time_ns())},
        )
        try:
            for key in keys:
                node.session.declare_subscriber(key, on_sample)
            writer.flush()  # header, metadata: a file readable from the first second
            sys.stdout.write(f"natnav record: recording {len(keys)} key expressions to "
                             f"{ns.output}\n")
            sys.stdout.flush()
            deadline = None if ns.duration is None else time.monotonic() + ns.duration
            last_flush = time.monotonic()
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
                    if time.monotonic() - last_flush >= flush_period_s:
                        writer.flush()
                        last_flush = time.monotonic()
                        node.health.metric("queue_len", inbox.qsize())
        finally:
            while True:
                try:
                    key, data, t_ns = inbox.get_nowait()
                except queue.Empty:
                    break
                writer.write(key, data, t_ns)
            writer.close()
        st = writer.stats
        sys.stdout.write(
            f"natnav record: {st.raw} raw messages ({', '.join(f'{k} {v}' for k, v in sorted(st.by_stream.items()))}), "
            f"{st.foxglove} Foxglove messages, {st.undecodable} undecodable, "
            f"{node.health.drops().get('queue_full', 0)} dropped; wrote {ns.output}\n")
    return 0
