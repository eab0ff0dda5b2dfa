"""``natnav view``: a Foxglove WebSocket server bridging the live Zenoh streams.

Open the Foxglove (or Lichtblick) app, "Open connection", Foxglove WebSocket,
``ws://<host>:8765``. Every recorded registry stream of the vehicle is subscribed and
shown on the Foxglove topics of :mod:`services.recorder.foxglove_map` (``/scan``,
``/pose``, ``/pose/uncertainty``, ``/tf``, ``/landmarks``, ``/map``, ...), all
advertised from the start (``/health/<service>`` when the service first reports).

Binds 127.0.0.1 by default: to view a vehicle from another machine, run
``natnav view`` on the operator's machine with the secure client config
(``--zenoh-config deploy/zenoh/secure/operator.json5``), not with ``--host 0.0.0.0``
on the vehicle; with ``--tls-cert`` / ``--tls-key`` the server accepts ``wss://`` only.
"""

from __future__ import annotations

import argparse
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import foxglove
import zenoh

from protocol import messages as pm
from protocol.errors import BadFileError, DecodeError, UsageError
from services.recorder.channels import subscription_keys
from services.recorder.foxglove_map import STATIC_TOPICS, schema_for, to_foxglove
from services.runtime.command import entry_point, service_args
from services.runtime.config import ArgumentParser
from services.runtime.node import Node
from services.runtime.params import defaults, param
from services.runtime.shutdown import shutdown_signals

SERVICE = "view"
DEFAULT_PORT = 8765


@dataclass(frozen=True)
class ViewParams:
    """Keys of ``natnav view``."""

    host: str = param("127.0.0.1", "", "address the WebSocket server binds (127.0.0.1 = this "
                      "machine only)")
    port: int = param(DEFAULT_PORT, "", "WebSocket port (0 = any free port; printed at start)",
                      ge=0, le=65535)
    backlog: int = param(256, "messages", "messages buffered per client; the oldest is dropped "
                         "beyond", ge=1)


DEFAULTS = defaults(ViewParams)


class Bridge:
    """Zenoh samples -> Foxglove channels of one foxglove ``Context``.

    The fixed topics are advertised from the start (so a client that connects early
    can subscribe at once); ``/health/<service>`` when a service first reports.
    Thread-safe: Zenoh calls :meth:`on_payload` from its threads.
    """

    def __init__(self, context: foxglove.Context) -> None:
        self._context = context
        self._channels: dict[str, foxglove.Channel] = {}
        self._lock = threading.Lock()
        self.forwarded = 0
        self.undecodable = 0
        for topic in STATIC_TOPICS:
            self._channel(topic)

    def _channel(self, topic: str) -> foxglove.Channel:
        with self._lock:
            chan = self._channels.get(topic)
            if chan is None:
                s = schema_for(topic)
                chan = foxglove.Channel(
                    topic, schema=foxglove.Schema(name=s.name, encoding=s.encoding, data=s.data),
                    message_encoding=s.message_encoding, context=self._context)
                self._channels[topic] = chan
            return chan

    def on_payload(self, payload: bytes, log_time_ns: int) -> int:
        """Forward one natnav payload; returns the number of Foxglove messages logged."""
        try:
            msg: pm.Message = pm.decode(payload)
        except DecodeError:
            self.undecodable += 1
            return 0
        outs = to_foxglove(msg)
        for out in outs:
            self._channel(out.topic).log(out.data, log_time=log_time_ns)
        self.forwarded += len(outs)
        return len(outs)

    def topics(self) -> list[str]:
        with self._lock:
            return sorted(self._channels)


def _parser() -> argparse.ArgumentParser:
    p = ArgumentParser(prog="natnav view", description=__doc__.split("\n\n")[0])
    p.add_argument("--host", default=None, help="bind address (sets the key host)")
    p.add_argument("--port", type=int, default=None, help="port (sets the key port)")
    p.add_argument("--duration", type=float, default=None, metavar="S",
                   help="stop after S seconds (default: until SIGINT/SIGTERM)")
    p.add_argument("--tls-cert", type=Path, default=None, help="PEM certificate: serve wss:// only")
    p.add_argument("--tls-key", type=Path, default=None, help="PEM PKCS#8 key of --tls-cert")
    return p


@entry_point(SERVICE)
def cli(argv: list[str]) -> int:
    """Entry point of ``natnav view``; returns the exit code."""
    config, ns = service_args(SERVICE, ViewParams, argv, parser=_parser(),
                              flags={"host": "host", "port": "port"})
    params: ViewParams = config.build(ViewParams)
    host, port = params.host, params.port
    if (ns.tls_cert is None) != (ns.tls_key is None):
        raise UsageError("--tls-cert and --tls-key go together", where="command line")
    tls: dict[str, Any] = {}
    if ns.tls_cert is not None:
        try:
            tls = {"tls_cert": ns.tls_cert.read_bytes(), "tls_key": ns.tls_key.read_bytes()}
        except OSError as exc:
            raise BadFileError(f"cannot read {exc.filename}: {exc.strerror}",
                               where="--tls-cert/--tls-key") from exc
    context = foxglove.Context()
    bridge = Bridge(context)
    server = foxglove.start_server(name=f"natnav {config.vehicle_id}", host=host, port=port,
                                   context=context,
                                   message_backlog_size=params.backlog, **tls)
    try:
        with Node(SERVICE, config) as node:
            def on_sample(sample: zenoh.Sample) -> None:
                node.health.message_in("bridged")
                bridge.on_payload(sample.payload.to_bytes(), time.time_ns())

            for key in subscription_keys(config.vehicle_id):
                node.session.declare_subscriber(key, on_sample)
            scheme = "wss" if tls else "ws"
            sys.stdout.write(f"natnav view: Foxglove WebSocket server on "
                             f"{scheme}://{host}:{server.port} (vehicle {config.vehicle_id})\n")
            sys.stdout.flush()
            deadline = None if ns.duration is None else time.monotonic() + ns.duration
            with shutdown_signals(node.stop):
                while not node.wait(0.5):
                    node.health.metric("forwarded", bridge.forwarded)
                    if deadline is not None and time.monotonic() >= deadline:
                        break
    finally:
        server.stop()
    sys.stdout.write(f"natnav view: forwarded {bridge.forwarded} messages on "
                     f"{len(bridge.topics())} topics\n")
    return 0
