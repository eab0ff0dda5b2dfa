"""Node: health publication, liveliness, counted drops, seq stamping, query/reply."""

from __future__ import annotations

import queue
import time
from collections.abc import Callable, Iterator

import numpy as np
import pytest
import zenoh

from protocol.messages import (
    Ack,
    Header,
    Health,
    MapQuery,
    MapReply,
    Message,
    Odometry,
    Pose,
    decode,
    encode,
)
from protocol.streams import key_for
from services.runtime.config import load_config
from services.runtime.health import ERROR_HOLD_PERIODS, HealthState
from services.runtime.node import Node
from services.runtime.session import open_session

PERIOD_S = 0.2


def wait_for(pred: Callable[[], bool], timeout_s: float = 5.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(0.02)
    return pred()


def _pose(seq: int = 99) -> Pose:
    return Pose(Header(time.time_ns(), seq, "", True), x_m=1.0, y_m=2.0, phi_rad=0.1,
                cov=np.eye(3) * 0.01)


def _alive(session: zenoh.Session, key: str) -> bool:
    return any(r.ok is not None for r in session.liveliness().get(key, timeout=0.5))


@pytest.fixture
def node_and_peer(free_port: Callable[[], int]) -> Iterator[tuple[Node, zenoh.Session]]:
    """A started Node listening on a free port, and a peer session connected to it."""
    ep = f"tcp/127.0.0.1:{free_port()}"
    cfg = load_config("tnode", {}, ["--listen", ep, "--set", f"health_period_s={PERIOD_S}"],
                      environ={})
    node = Node("tnode", cfg)
    node.start()
    try:
        peer = open_session(connect=[ep])
    except BaseException:
        node.close()
        raise
    try:
        assert wait_for(lambda: _alive(peer, key_for("liveliness", "ute1"))), "link never came up"
        yield node, peer
    finally:
        peer.close()
        node.close()


# ------------------------------------------------------------------ pure health state


def test_health_state_rates_counts_and_status_rules() -> None:
    h = HealthState("svc", "i0", start_ns=0)
    h.watch_input("scan", 2.0)
    for _ in range(10):
        h.message_in("scan")
    h.message_out("pose", 4)
    h.count("scans_in", 10)
    h.metric("lat_ms", 1.5)
    first = h.snapshot(now_ns=2_000_000_000, stamp_ns=123)
    assert first.rates_in == {"scan": 5.0} and first.rates_out == {"pose": 2.0}
    assert first.counts == {"scans_in": 10} and first.metrics == {"lat_ms": 1.5}
    assert first.status == "ok" and first.uptime_s == 2.0 and first.header.stamp_ns == 123
    # second period with no input: below the watched rate -> degraded
    second = h.snapshot(now_ns=3_000_000_000, stamp_ns=124)
    assert second.rates_in == {"scan": 0.0} and second.status == "degraded"
    assert second.header.seq == first.header.seq + 1
    h.watch_input("scan", 0.0)
    assert h.snapshot(4_000_000_000, 0).status == "ok"
    h.drop("decode_scan", detail="bad bytes")
    dropped = h.snapshot(5_000_000_000, 0)
    assert dropped.status == "degraded" and dropped.drops == {"decode_scan": 1}
    assert dropped.last_error == "decode_scan: bad bytes"
    assert h.snapshot(6_000_000_000, 0).status == "ok"  # drops are per period, counts cumulative
    h.error("bus off")
    statuses = [h.snapshot((7 + i) * 1_000_000_000, 0).status for i in range(ERROR_HOLD_PERIODS + 1)]
    assert statuses == ["error"] * ERROR_HOLD_PERIODS + ["ok"]
    h.set_status("degraded")
    assert h.latest(20_000_000_000, 0).status == "degraded"
    with pytest.raises(ValueError):
        h.set_status("fine")
    # every snapshot is a valid wire message
    assert decode(encode(dropped), Health) == dropped


# ------------------------------------------------------------------ live node


def test_node_publishes_health_and_holds_a_liveliness_token(
    node_and_peer: tuple[Node, zenoh.Session],
) -> None:
    node, peer = node_and_peer
    inbox: queue.Queue[Health] = queue.Queue()
    sub = peer.declare_subscriber(key_for("health", "ute1"),
                                  lambda s: inbox.put(decode(s.payload.to_bytes(), Health)))
    try:
        first = inbox.get(timeout=3.0)
        second = inbox.get(timeout=3.0)
    finally:
        sub.undeclare()
    assert first.service == "tnode" and first.instance == node.instance
    assert second.header.seq > first.header.seq
    assert first.status == "ok"
    assert 0.5 * PERIOD_S < (second.header.stamp_ns - first.header.stamp_ns) * 1e-9 < 10 * PERIOD_S
    token = key_for("liveliness", "ute1", service="tnode", instance=node.instance)
    assert _alive(peer, token)
    # the node also answers health queries
    replies = list(peer.get(key_for("health", "ute1"), timeout=1.0))
    assert [decode(r.ok.payload.to_bytes(), Health).service for r in replies if r.ok] == ["tnode"]
    node.close()
    assert wait_for(lambda: not _alive(peer, token)), "token outlived the node"


def test_garbage_and_wrong_kind_payloads_are_counted_drops(
    node_and_peer: tuple[Node, zenoh.Session],
) -> None:
    node, peer = node_and_peer
    got: list[Pose] = []
    node.subscribe("pose", got.append)
    inbox: queue.Queue[Health] = queue.Queue()
    sub = peer.declare_subscriber(key_for("health", "ute1"),
                                  lambda s: inbox.put(decode(s.payload.to_bytes(), Health)))
    try:
        key = key_for("pose", "ute1")
        # the subscription may take a moment to reach the peer: send valid poses until one lands
        assert wait_for(lambda: bool(peer.put(key, encode(_pose())) or got), 5.0)
        for junk in (b"", b"\xff\x00garbage", b"\x81\xa1v\x09"):
            peer.put(key, junk)
        wrong = Odometry(Header(1, 0, "x", True), wheel_speed_mps=1.0, steer_rad=0.0)
        peer.put(key, encode(wrong))
        assert wait_for(lambda: node.health.drops().get("decode_pose", 0) == 4)
        n_ok = len(got)
        assert n_ok >= 1 and all(isinstance(p, Pose) for p in got)
        deadline = time.monotonic() + 3.0
        seen = None
        while time.monotonic() < deadline:
            h = inbox.get(timeout=3.0)
            if h.drops.get("decode_pose") == 4:
                seen = h
                break
        assert seen is not None, "health never reported the drops"
        assert seen.last_error.startswith("decode_pose")
        assert "pose" in seen.rates_in
    finally:
        sub.undeclare()


def test_callback_exception_is_counted_and_node_lives_on(
    node_and_peer: tuple[Node, zenoh.Session],
) -> None:
    node, peer = node_and_peer
    calls: list[int] = []

    def boom(msg: Pose) -> None:
        calls.append(1)
        raise RuntimeError("kaboom")

    node.subscribe("pose", boom)
    key = key_for("pose", "ute1")
    assert wait_for(lambda: bool(peer.put(key, encode(_pose())) or calls), 5.0)
    assert wait_for(lambda: node.health.drops().get("callback_error", 0) >= 1)
    assert "kaboom" in node.health.last_error
    assert node.health.latest(time.monotonic_ns(), 0).status == "error"
    before = len(calls)
    peer.put(key, encode(_pose()))
    assert wait_for(lambda: len(calls) > before), "node stopped delivering after an error"


def test_publisher_stamps_seq_and_source_and_counts_rate_out(
    node_and_peer: tuple[Node, zenoh.Session],
) -> None:
    node, peer = node_and_peer
    inbox: queue.Queue[Pose] = queue.Queue()
    sub = peer.declare_subscriber(key_for("pose", "ute1"),
                                  lambda s: inbox.put(decode(s.payload.to_bytes(), Pose)))
    try:
        pub = node.publisher("pose")
        assert pub.key == "natnav/ute1/pose"
        # wait until the peer's subscription is known, then send three
        probes: list[Message] = []

        def probe() -> bool:
            probes.append(pub.put(_pose()))
            return not inbox.empty()

        assert wait_for(probe, 5.0)
        while inbox.get(timeout=3.0).header.seq != probes[-1].header.seq:
            pass  # drain the probes up to the last one
        sent = [pub.put(_pose(seq=7)) for _ in range(3)]
        got = [inbox.get(timeout=3.0) for _ in range(3)]
    finally:
        sub.undeclare()
    seqs = [g.header.seq for g in got]
    assert seqs == [s.header.seq for s in sent]
    assert seqs[1] == seqs[0] + 1 and seqs[2] == seqs[1] + 1
    assert all(g.header.source == "tnode" for g in got)
    assert node.health.latest(time.monotonic_ns(), 0).rates_out["pose"] > 0
    with pytest.raises(ValueError):
        node.publisher("map_query")


def test_query_reply_between_two_nodes(free_port: Callable[[], int]) -> None:
    ep = f"tcp/127.0.0.1:{free_port()}"
    server_cfg = load_config("mapper", {}, ["--listen", ep], environ={})
    client_cfg = load_config("localizer", {}, ["--connect", ep], environ={})
    requests: list[MapQuery] = []

    def handler(req: MapQuery) -> MapReply:
        requests.append(req)
        if req.radius_m > 1000:
            raise ValueError("radius too large")
        k = 3
        return MapReply(Header(req.header.stamp_ns, 0, "", True), map_version=5,
                        ids=np.arange(k, dtype=np.int64), x_m=np.zeros(k), y_m=np.ones(k),
                        cov_xy=np.tile(np.eye(2), (k, 1, 1)), kind=np.zeros(k, np.uint8),
                        sightings=np.ones(k, np.int32))

    with Node("mapper", server_cfg) as server, Node("localizer", client_cfg) as client:
        server.queryable("map_query", handler)
        query = MapQuery(Header(time.time_ns(), 0, "", True), 1.0, 2.0, 30.0)
        replies: list[Message] = []

        def ask() -> bool:
            replies.extend(client.query("map_query", query, 0.5))
            return bool(replies)

        assert wait_for(ask)
        reply = replies[0]
        assert isinstance(reply, MapReply) and reply.map_version == 5 and len(reply) == 3
        assert requests[-1].radius_m == 30.0 and requests[-1].header.source == "localizer"
        # a handler error is an error reply, counted on both sides
        bad = MapQuery(Header(time.time_ns(), 0, "", True), 0.0, 0.0, 5000.0)
        assert client.query("map_query", bad, 1.0) == []
        assert server.health.drops().get("callback_error") == 1
        assert "radius too large" in client.health.last_error
        assert client.health.drops().get("reply_error_map_query") == 1
        # an undecodable request is a drop on the server and an error reply
        raw = list(client.session.get(client.key("map_query"), payload=b"junk", timeout=1.0))
        assert raw and raw[0].err is not None
        assert server.health.drops().get("decode_map_query") == 1
        with pytest.raises(ValueError):
            client.query("pose", query)
        assert isinstance(Ack(Header(0, 0, "", True), ok=True), Ack)


def test_spin_returns_on_stop_and_closes(free_port: Callable[[], int]) -> None:
    cfg = load_config("tnode", {}, ["--listen", f"tcp/127.0.0.1:{free_port()}"], environ={})
    node = Node("tnode", cfg)
    node.start()
    t0 = time.monotonic()
    assert node.spin(duration_s=0.3) == 0
    assert 0.25 < time.monotonic() - t0 < 3.0
    assert node.closed
    with Node("tnode", cfg) as again:
        again.stop()
        assert again.spin() == 0
