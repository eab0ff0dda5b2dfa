"""The service node: one Zenoh session, a liveliness token, health at 1 Hz.

Usage (see docs/runtime.md)::

    with Node("extractor", config) as node:
        node.subscribe("scan", on_scan, LaserScan)
        pub = node.publisher("landmarks")
        return node.spin()

Subscriptions decode with :func:`protocol.messages.decode`; a :class:`ProtocolError`
becomes a drop ``decode_<stream>``, an exception in a callback a drop
``callback_error`` plus the last error. Publishers stamp a per-publisher sequence
number. Zenoh callbacks run on Zenoh's threads: keep them short and thread-safe.
"""

from __future__ import annotations

import itertools
import logging
import os
import re
import socket
import threading
import time
from collections.abc import Callable
from dataclasses import replace
from types import TracebackType
from typing import TYPE_CHECKING, Any, TypeVar

import zenoh

from protocol.errors import DecodeError, ProtocolError
from protocol.messages import MESSAGE_TYPES, Message, decode, encode
from protocol.streams import StreamKind, key_for, stream
from services.runtime.config import Config, load_config
from services.runtime.health import HealthState
from services.runtime.session import session_from_config
from services.runtime.shutdown import shutdown_signals

if TYPE_CHECKING:
    from services.ros2.presentation import Presentation

log = logging.getLogger("natnav.runtime")

M = TypeVar("M", bound=Message)
#: A subscription callback receives the decoded message.
Callback = Callable[[Any], None]
#: A queryable handler maps the decoded request to the reply message.
Handler = Callable[[Any], Message]

#: Input streams are flagged slow below this fraction of their registry rate.
MIN_RATE_FRACTION = 0.5
#: Callback exceptions logged with a traceback per node, at most (then only counted).
MAX_LOGGED_TRACEBACKS = 5
#: How long :meth:`Node.spin` sleeps between checks of the stop flag, s.
SPIN_POLL_S = 0.1

_instances = itertools.count()


def make_instance_id() -> str:
    """A process-unique instance id usable as a key chunk: ``<host>-<pid>-<n>``."""
    host = re.sub(r"[^A-Za-z0-9_.-]", "_", socket.gethostname()) or "host"
    return f"{host}-{os.getpid()}-{next(_instances)}"


def message_type(kind: str) -> type[Message]:
    """Message class of wire kind ``kind`` (a registry ``payload``/``reply``)."""
    try:
        return MESSAGE_TYPES[kind]
    except KeyError:
        raise KeyError(f"no message type {kind!r}; known: {', '.join(MESSAGE_TYPES)}") from None


class _Stamper:
    """Per-publisher sequence numbers (wrap at 2^32) and default source."""

    def __init__(self, source: str) -> None:
        self.source = source
        self._seq = 0
        self._lock = threading.Lock()

    def stamp(self, msg: M) -> M:
        with self._lock:
            seq = self._seq
            self._seq = (seq + 1) % 2**32
        header = replace(msg.header, seq=seq, source=msg.header.source or self.source)
        return replace(msg, header=header)


class Publisher:
    """Publishes messages of one stream: encodes, stamps ``seq``, counts the out-rate."""

    def __init__(self, node: Node, stream_name: str, key: str, zpub: zenoh.Publisher) -> None:
        self.stream_name = stream_name
        self.key = key
        self._node = node
        self._zpub = zpub
        self._stamper = _Stamper(node.name)

    def put(self, msg: Message, *, keep_seq: bool = False) -> Message:
        """Publish ``msg``; returns the message as sent (with its stamped header).

        Args:
            msg: the message; its header ``seq`` is replaced by this publisher's
                counter (unless ``keep_seq``, e.g. for replay) and an empty
                ``source`` by the node name.

        Raises:
            EncodeError: the message is invalid (encoding is strict).
        """
        sent = msg if keep_seq else self._stamper.stamp(msg)
        self._zpub.put(encode(sent))
        self._node.health.message_out(self.stream_name)
        self._node.present(self.stream_name, sent)
        return sent

    def undeclare(self) -> None:
        """Undeclare the Zenoh publisher."""
        self._zpub.undeclare()


class Node:
    """A service process on the natnav bus.

    Args:
        service: service name (``gateway``, ``extractor``, ...); the node name in
            health and liveliness is ``config["name"]`` when set, else this.
        config: the service config (:func:`load_config`); default: the common keys
            from defaults and environment.
        session: an already open session to use (not closed by the node), e.g. the
            router's; default: open one from the config.
        instance: instance id (default :func:`make_instance_id`).
    """

    def __init__(
        self,
        service: str,
        config: Config | None = None,
        *,
        session: zenoh.Session | None = None,
        instance: str | None = None,
    ) -> None:
        self.config = config if config is not None else load_config(service, {})
        self.service = service
        self.name = self.config.node_name
        self.vehicle_id = self.config.vehicle_id
        self.instance = instance or make_instance_id()
        self.health_period_s = self.config.get_float("health_period_s")
        if self.health_period_s <= 0:
            raise ValueError(f"health_period_s must be > 0, got {self.health_period_s}")
        self.health = HealthState(self.name, self.instance, time.monotonic_ns())
        self._given_session = session
        self._session: zenoh.Session | None = None
        self._declared: list[Any] = []
        self._publishers: list[Publisher] = []
        self._query_stampers: dict[str, _Stamper] = {}
        self._stop = threading.Event()
        self._closed = threading.Event()
        self._started = False
        self._health_thread: threading.Thread | None = None
        self._health_pub: zenoh.Publisher | None = None
        self._tracebacks = 0
        self._lock = threading.Lock()
        #: The ROS 2 presentation (config ``ros2 = true``), after :meth:`start`.
        self.ros2: Presentation | None = None

    # ---------------------------------------------------------------- lifecycle
    def __enter__(self) -> Node:
        self.start()
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    @property
    def session(self) -> zenoh.Session:
        """The node's Zenoh session (after :meth:`start`)."""
        if self._session is None:
            raise RuntimeError(f"node {self.name}: not started")
        return self._session

    def start(self) -> None:
        """Open the session, declare the liveliness token, start health publication."""
        if self._started:
            return
        self._started = True
        self._session = self._given_session or session_from_config(self.config)
        try:
            s = self._session
            token_key = key_for("liveliness", self.vehicle_id, service=self.name,
                                instance=self.instance)
            self._declared.append(s.liveliness().declare_token(token_key))
            if self.config.get_bool("ros2"):
                self._start_ros2(s)
            health_key = key_for("health", self.vehicle_id, service=self.name)
            self._health_pub = s.declare_publisher(health_key)
            self._declared.append(s.declare_queryable(health_key, self._on_health_query))
            self._publish_health(close_period=False)
            self._health_thread = threading.Thread(
                target=self._health_loop, name=f"{self.name}-health", daemon=True
            )
            self._health_thread.start()
        except BaseException:
            self.close()
            raise

    def _start_ros2(self, s: zenoh.Session) -> None:
        """The ROS 2 presentation; a bad ros2_* value leaves it off (one line, the last
        error) and the natnav streams running."""
        from services.ros2.presentation import from_config
        try:
            self.ros2 = from_config(s, self.config, self.name)
        except ValueError as exc:
            self.health.error(f"ros2 presentation off: {exc}")
            log.error("%s: ros2 presentation off: %s", self.name, exc)
            return
        self._declared.append(self.ros2)

    def stop(self, signum: int | None = None) -> None:
        """Ask :meth:`spin` to return (thread-safe, callable from callbacks/signals)."""
        self._stop.set()

    @property
    def stopping(self) -> bool:
        """True once :meth:`stop` was called (or a stop signal arrived in :meth:`spin`)."""
        return self._stop.is_set()

    def wait(self, timeout_s: float) -> bool:
        """Sleep up to ``timeout_s`` or until stopped; True if stopped."""
        return self._stop.wait(timeout_s)

    def spin(self, duration_s: float | None = None) -> int:
        """Run until SIGINT/SIGTERM, :meth:`stop`, or ``duration_s``; then close. Returns 0."""
        deadline = None if duration_s is None else time.monotonic() + duration_s
        with shutdown_signals(self.stop):
            while not self._stop.wait(SPIN_POLL_S):
                if deadline is not None and time.monotonic() >= deadline:
                    break
        self.close()
        return 0

    def close(self) -> None:
        """Stop health, undeclare everything, close the session (if the node opened it).

        Idempotent.
        """
        with self._lock:
            if self._closed.is_set():
                return
            self._closed.set()
        self._stop.set()
        if self._health_thread is not None and self._health_thread is not threading.current_thread():
            self._health_thread.join(timeout=2.0)
        for obj in reversed(self._declared):
            try:
                obj.undeclare()
            except Exception as exc:  # noqa: BLE001 - best effort during shutdown
                log.debug("undeclare failed: %s", exc)
        for pub in self._publishers:
            try:
                pub.undeclare()
            except Exception as exc:  # noqa: BLE001
                log.debug("undeclare failed: %s", exc)
        if self._health_pub is not None:
            try:
                self._health_pub.undeclare()
            except Exception as exc:  # noqa: BLE001
                log.debug("undeclare failed: %s", exc)
        self._declared.clear()
        self._publishers.clear()
        if self._session is not None and self._given_session is None:
            self._session.close()

    @property
    def closed(self) -> bool:
        """True after :meth:`close`."""
        return self._closed.is_set()

    # ---------------------------------------------------------------- keys
    def key(self, stream_name: str, **parts: str) -> str:
        """Key expression of ``stream_name`` for this vehicle (``service=``, ``instance=``)."""
        return key_for(stream_name, self.vehicle_id, **parts)

    # ---------------------------------------------------------------- pub/sub
    def publisher(self, stream_name: str, **parts: str) -> Publisher:
        """A publisher on ``stream_name`` (must be a publication stream of the registry)."""
        row = stream(stream_name)
        if row.kind is not StreamKind.PUBLICATION:
            raise ValueError(f"stream {stream_name!r} is a {row.kind.value} stream, not a publication")
        key = self.key(stream_name, **parts)
        pub = Publisher(self, stream_name, key, self.session.declare_publisher(key))
        self._publishers.append(pub)
        if self.ros2 is not None:
            self.ros2.declare_stream(stream_name)
        return pub

    def present(self, stream_name: str, msg: Message) -> None:
        """Put ``msg`` on its ROS 2 topics too, if the node presents ROS 2; a failure is
        a drop ``ros2_<stream>`` (never an exception)."""
        if self.ros2 is None or self._closed.is_set():
            return
        try:
            self.ros2.publish(msg)
        except Exception as exc:  # noqa: BLE001 - the natnav stream must go on
            self.health.drop(f"ros2_{stream_name}", detail=f"{type(exc).__name__}: {exc}")

    def subscribe_ros2_set_pose(self, handler: Callable[[Any], Any]) -> bool:
        """Feed ROS 2 ``/initialpose`` requests, checked and converted to natnav
        ``SetPose`` messages, to ``handler`` (on a Zenoh thread). False (nothing done)
        when the node does not present ROS 2. Refused requests are drops
        ``ros2_initialpose_refused`` with the reason as the last error."""
        if self.ros2 is None:
            return False
        from services.ros2.presentation import subscribe_set_pose
        subscribe_set_pose(self.ros2, self.health,
                           lambda req: self._run_callback("initialpose", handler, req))
        return True

    def subscribe(
        self,
        stream_name: str,
        callback: Callback,
        msg_type: type[Message] | None = None,
        *,
        min_rate_hz: float | None = None,
        **parts: str,
    ) -> None:
        """Subscribe to ``stream_name`` and call ``callback(msg)`` with each decoded message.

        Args:
            stream_name: registry stream (publication).
            callback: called on a Zenoh thread with the decoded message.
            msg_type: expected message class (default: the registry payload's).
            min_rate_hz: below this measured rate health turns ``degraded``; default
                ``MIN_RATE_FRACTION`` x the registry rate, 0 to not check.
            parts: ``service=`` / ``instance=`` for templated keys (default ``*``).
        """
        row = stream(stream_name)
        if row.kind is not StreamKind.PUBLICATION:
            raise ValueError(f"stream {stream_name!r} is a {row.kind.value} stream, not a publication")
        cls = msg_type or message_type(row.payload)
        rate = MIN_RATE_FRACTION * row.rate_hz if min_rate_hz is None else min_rate_hz
        self.health.watch_input(stream_name, rate)
        drop_reason = f"decode_{stream_name}"

        def on_sample(sample: zenoh.Sample) -> None:
            if self._closed.is_set() or sample.kind != zenoh.SampleKind.PUT:
                return
            self.health.message_in(stream_name)
            try:
                msg = decode(sample.payload.to_bytes(), cls)
            except ProtocolError as exc:
                self.health.drop(drop_reason, detail=str(exc))
                return
            self._run_callback(stream_name, callback, msg)

        key = self.key(stream_name, **parts)
        self._declared.append(self.session.declare_subscriber(key, on_sample))

    def _run_callback(self, what: str, callback: Callable[[Any], Any], arg: Any) -> Any:
        try:
            return callback(arg)
        except Exception as exc:  # noqa: BLE001 - a callback error is counted, never fatal
            self._callback_failed(what, exc)
            return None

    def _callback_failed(self, what: str, exc: BaseException) -> None:
        self.health.drop("callback_error")
        self.health.error(f"{what}: {type(exc).__name__}: {exc}")
        if self._tracebacks < MAX_LOGGED_TRACEBACKS:
            self._tracebacks += 1
            log.error("%s: callback %s failed", self.name, what, exc_info=exc)

    # ---------------------------------------------------------------- query/reply
    def queryable(
        self,
        stream_name: str,
        handler: Handler,
        request_type: type[Message] | None = None,
        **parts: str,
    ) -> None:
        """Serve ``stream_name`` (a queryable stream): ``handler(request) -> reply``.

        A request that does not decode is a drop ``decode_<stream>`` and gets an error
        reply; an exception in the handler is a drop ``callback_error`` (and the last
        error) and gets an error reply. The reply is stamped with a per-stream seq.
        """
        row = stream(stream_name)
        if row.kind is not StreamKind.QUERYABLE:
            raise ValueError(f"stream {stream_name!r} is not a queryable stream")
        cls = request_type or message_type(row.payload)
        key = self.key(stream_name, **parts)
        stamper = _Stamper(self.name)
        drop_reason = f"decode_{stream_name}"

        def on_query(query: zenoh.Query) -> None:
            try:
                if self._closed.is_set():
                    return
                self.health.message_in(stream_name)
                try:
                    payload = query.payload
                    if payload is None:
                        raise DecodeError("query without payload")
                    request = decode(payload.to_bytes(), cls)
                except ProtocolError as exc:
                    self.health.drop(drop_reason, detail=str(exc))
                    query.reply_err(f"bad request: {exc}")
                    return
                try:
                    reply = stamper.stamp(handler(request))
                    data = encode(reply)
                except Exception as exc:  # noqa: BLE001 - counted and answered
                    self._callback_failed(stream_name, exc)
                    query.reply_err(f"{type(exc).__name__}: {exc}")
                    return
                query.reply(key, data)
                self.health.message_out(stream_name)
            finally:
                query.drop()

        self._declared.append(self.session.declare_queryable(key, on_query))

    def query(
        self, stream_name: str, request: Message, timeout_s: float = 1.0, **parts: str
    ) -> list[Message]:
        """Send ``request`` to the queryables of ``stream_name``; return the decoded replies.

        Blocks until every queryable answered or ``timeout_s`` passed. Replies that do
        not decode are drops ``decode_<stream>_reply``; error replies are drops
        ``reply_error_<stream>`` (their text becomes the last error).
        """
        row = stream(stream_name)
        if row.kind is not StreamKind.QUERYABLE:
            raise ValueError(f"stream {stream_name!r} is not a queryable stream")
        reply_cls = message_type(row.reply)
        stamper = self._query_stampers.setdefault(stream_name, _Stamper(self.name))
        payload = encode(stamper.stamp(request))
        key = self.key(stream_name, **parts)
        replies = self.session.get(key, payload=payload, timeout=timeout_s)
        self.health.message_out(stream_name)
        out: list[Message] = []
        for reply in replies:
            ok = reply.ok
            if ok is None:
                err = reply.err
                text = err.payload.to_string() if err is not None else "unknown error"
                self.health.drop(f"reply_error_{stream_name}", detail=text)
                continue
            try:
                out.append(decode(ok.payload.to_bytes(), reply_cls))
            except ProtocolError as exc:
                self.health.drop(f"decode_{stream_name}_reply", detail=str(exc))
        return out

    # ---------------------------------------------------------------- health
    def _publish_health(self, *, close_period: bool) -> None:
        now_ns = time.monotonic_ns()
        stamp_ns = time.time_ns()
        msg = (self.health.snapshot(now_ns, stamp_ns) if close_period
               else self.health.latest(now_ns, stamp_ns))
        if self._health_pub is not None and not self._closed.is_set():
            self._health_pub.put(encode(msg))
            self.present("health", msg)

    def _health_loop(self) -> None:
        while not self._stop.wait(self.health_period_s):
            try:
                self._publish_health(close_period=True)
            except Exception as exc:  # noqa: BLE001 - health must never kill the node
                if self._closed.is_set():
                    return
                self.health.error(f"health publication: {exc}")

    def _on_health_query(self, query: zenoh.Query) -> None:
        try:
            if not self._closed.is_set():
                msg = self.health.latest(time.monotonic_ns(), time.time_ns())
                query.reply(key_for("health", self.vehicle_id, service=self.name), encode(msg))
        finally:
            query.drop()


__all__ = ["Node", "Publisher", "make_instance_id", "message_type"]
