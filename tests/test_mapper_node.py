"""The map service on loopback Zenoh: region and whole-map queries, version updates.

In-process (a Node with the service attached) and as a ``natnav mapper`` subprocess
stopped with SIGINT.
"""

from __future__ import annotations

import os
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from protocol.messages import Header, LandmarkOffer, MapQuery, MapReply, decode, encode
from protocol.paths import INSTALL_ROOT
from protocol.streams import key_for
from services.mapper.node import MapService, attach, defaults
from services.mapper.store import Landmarks, MapStore
from services.runtime.config import load_config
from services.runtime.node import Node
from services.runtime.session import open_session
from tests.conftest import StopProcess

XY = np.array([[0.0, 0.0], [10.0, 0.0], [0.0, 30.0]])


def make_map(path: Path) -> None:
    with MapStore(path) as store:
        store.upsert(Landmarks.make(XY, sightings=np.array([3, 4, 5])))


def offer(session: str, xy: list[list[float]], passes: int, std_m: float = 0.05,
          tracks: list[int] | None = None) -> LandmarkOffer:
    n = len(xy)
    a = np.array(xy, dtype=float)
    return LandmarkOffer(
        Header(stamp_ns=5, seq=0, source="localizer"), session=session, map_version=2,
        track_ids=np.array(tracks or list(range(n)), dtype=np.int64), x_m=a[:, 0], y_m=a[:, 1],
        cov_xy=np.tile(np.eye(2) * std_m**2, (n, 1, 1)), kind=np.zeros(n, np.uint8),
        sightings=np.full(n, 6, np.int32), passes=np.full(n, passes, np.int32),
        first_seen_ns=np.full(n, 10, np.uint64), last_seen_ns=np.full(n, 20, np.uint64))


def test_offered_landmarks_are_kept_after_two_passes(tmp_path: Path) -> None:
    path = tmp_path / "map.sqlite"
    make_map(path)
    with MapStore(path) as store:
        service = MapService(store)
        # session a: one pass -> provisional, not served, version unchanged
        r = service.offer(offer("a", [[50.0, 50.0], [10.02, 0.01]], passes=1))
        assert (r.new, r.known, r.promoted, r.version) == (1, 1, [], 1)
        assert store.count() == 3 and store.count(provisional=True) == 1
        # re-sending the same session's offer does not add passes
        r = service.offer(offer("a", [[50.01, 50.0]], passes=1))
        assert (r.new, r.updated, r.promoted) == (0, 1, [])
        # another session sees it again (a second pass): kept, new version, served
        r = service.offer(offer("b", [[50.03, 49.98]], passes=1, tracks=[7]))
        assert r.promoted and r.version == 2 and store.count() == 4
        kept = store.query_radius(50.0, 50.0, 1.0)
        assert len(kept) == 1 and kept.status[0] == 0 and kept.passes_seen[0] == 2
        # the fused estimate of the two sessions, and a covariance no smaller than honest
        assert abs(kept.xy_m[0, 0] - 50.02) < 0.011
        assert kept.cov_m2[0, 0, 0] >= 0.05**2 / 2
        # one session with two passes of its own is enough; far from everything: new
        r = service.offer(offer("c", [[80.0, 80.0]], passes=2))
        assert r.new == 1 and r.promoted and store.count() == 5
        # outside the gate (10 cm std, 0.5 m away): not the same landmark
        r = service.offer(offer("d", [[80.5, 80.0]], passes=1, std_m=0.1))
        assert r.new == 1 and not r.promoted
        # a row that is not a covariance is skipped, the rest kept
        bad = offer("e", [[90.0, 90.0]], passes=2)
        bad.cov_xy[0] = np.array([[0.01, 0.02], [0.02, 0.01]])
        assert service.offer(bad).new == 0
        assert {k[0] for k in store.offers()} == {"a", "b", "c", "d"}
        runs = [r for r in store.runs() if r.source == "offer"]
        assert [r.name for r in runs] == ["a", "b", "c", "d", "e"]


def ask(session, vid: str, q: MapQuery) -> MapReply:  # type: ignore[no-untyped-def]
    replies = list(session.get(key_for("map_query", vid), payload=encode(q), timeout=5.0))
    assert replies and replies[0].ok is not None
    return decode(replies[0].ok.payload.to_bytes(), MapReply)


def query(x: float, y: float, r: float, whole: bool = False) -> MapQuery:
    return MapQuery(header=Header(stamp_ns=1, seq=0, source="test"), centre_x_m=x, centre_y_m=y,
                    radius_m=r, whole=whole)


def test_in_process_region_and_whole_queries(tmp_path: Path, free_port: Callable[[], int]) -> None:
    path = tmp_path / "map.sqlite"
    make_map(path)
    port = free_port()
    vid = "maptest"
    cfg = load_config("mapper", defaults(), ["--listen", f"tcp/127.0.0.1:{port}",
                                             "--vehicle-id", vid], environ={})
    with MapStore(path, readonly=True) as store, Node("mapper", cfg) as node:
        service = MapService(store)
        attach(node, service)
        with open_session(connect=[f"tcp/127.0.0.1:{port}"]) as session:
            time.sleep(0.3)
            r = ask(session, vid, query(0.0, 0.0, 12.0))
            assert sorted(r.ids.tolist()) == [1, 2] and r.map_version == 1
            np.testing.assert_allclose(np.column_stack([r.x_m, r.y_m])[np.argsort(r.ids)], XY[:2])
            assert sorted(r.sightings.tolist()) == [3, 4]
            w = ask(session, vid, query(0.0, 0.0, 0.0, whole=True))
            assert len(w) == 3
            assert len(ask(session, vid, query(500.0, 0.0, 10.0))) == 0
            # a writer changes the file: the service sees the new version
            assert service.whole_if_new() is not None  # first publication
            assert service.whole_if_new() is None
            with MapStore(path) as rw:
                rw.upsert(Landmarks.make(np.array([[5.0, 5.0]]), ids=np.array([9])))
            upd = service.whole_if_new()
            assert upd is not None and upd.map_version == 2 and len(upd) == 4
            assert ask(session, vid, query(5.0, 5.0, 1.0)).ids.tolist() == [9]
        assert node.health.counts()["queries"] == 4


def test_subprocess_publishes_updates_and_stops_on_sigint(
        tmp_path: Path, free_port: Callable[[], int], stop_process: StopProcess) -> None:
    path = tmp_path / "map.sqlite"
    make_map(path)
    port = free_port()
    vid = "mapsub"
    got: list[MapReply] = []
    lock = threading.Lock()

    def on_update(sample) -> None:  # type: ignore[no-untyped-def]
        with lock:
            got.append(decode(sample.payload.to_bytes(), MapReply))

    env = {k: v for k, v in os.environ.items() if not k.startswith("NATNAV_")}
    env["PYTHONPATH"] = str(INSTALL_ROOT)
    with open_session(listen=[f"tcp/127.0.0.1:{port}"]) as session:
        sub = session.declare_subscriber(key_for("map_update", vid), on_update)
        proc = subprocess.Popen(
            [sys.executable, "-m", "services.cli", "mapper", str(path),
             "--connect", f"tcp/127.0.0.1:{port}", "--vehicle-id", vid,
             "--set", "watch_period_s=0.2"],
            cwd=INSTALL_ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
        try:
            deadline = time.monotonic() + 20.0
            reply = None
            while time.monotonic() < deadline:  # the service republishes only on change:
                try:  # query until it answers, then expect the version-2 publication
                    reply = ask(session, vid, query(0.0, 0.0, 100.0, whole=True))
                    break
                except AssertionError:
                    time.sleep(0.2)
            assert reply is not None and len(reply) == 3
            with MapStore(path) as rw:
                rw.upsert(Landmarks.make(np.array([[7.0, 7.0]]), ids=np.array([11])))

            def published(version: int, resend: Callable[[], None] = lambda: None) -> MapReply:
                last = -1.0
                while time.monotonic() < deadline + 20.0:
                    with lock:
                        hit = [m for m in got if m.map_version == version]
                    if hit:
                        return hit[0]
                    if time.monotonic() - last >= 1.0:  # as a localizer: at most 1 Hz
                        resend()
                        last = time.monotonic()
                    time.sleep(0.05)
                raise AssertionError(f"no map_update of version {version}")

            assert len(published(2)) == 4
            # two localizer sessions offer one provisional landmark, one pass each: kept.
            # Offers are cumulative, so sending them again (as a localizer does) is harmless
            pub = session.declare_publisher(key_for("map_offer", vid))

            def send() -> None:
                for k, sess in enumerate(("run-a", "run-b")):
                    pub.put(encode(offer(sess, [[20.0, 20.0 + 0.02 * k]], passes=1)))

            v3 = [published(3, send)]
            assert len(v3[0]) == 5
            k = int(np.flatnonzero(v3[0].x_m > 19.0)[0])
            assert abs(v3[0].y_m[k] - 20.01) < 0.011 and 0.9 < v3[0].exist_prob[k] <= 1.0
        finally:
            stopped = stop_process(proc)
            sub.undeclare()
    assert stopped.returncode == 0 and not stopped.killed, stopped.stderr.decode()


def test_missing_map_is_a_config_error(tmp_path: Path) -> None:
    from services.mapper.node import cli
    assert cli([str(tmp_path / "nope.sqlite")]) == 2
