"""The SQLite + R*Tree landmark store."""

from __future__ import annotations

import sqlite3
from pathlib import Path

import numpy as np
import pytest

from protocol.errors import BadFileError
from services.mapper.store import CONFIRMED, PROVISIONAL, Landmarks, MapStore


def test_sqlite_has_rtree() -> None:
    db = sqlite3.connect(":memory:")
    db.execute("CREATE VIRTUAL TABLE t USING rtree(id, min_x, max_x, min_y, max_y)")
    db.close()


def random_map(n: int, seed: int = 0) -> Landmarks:
    rng = np.random.default_rng(seed)
    xy = rng.uniform(-100.0, 100.0, (n, 2))
    cov = np.tile(np.diag([0.01, 0.02]), (n, 1, 1))
    cov[:, 0, 1] = cov[:, 1, 0] = 0.001
    return Landmarks.make(xy, cov, kind=rng.integers(0, 3, n), sightings=rng.integers(1, 50, n),
                          last_seen_ns=rng.integers(0, 10**12, n))


def test_radius_query_equals_brute_force() -> None:
    lms = random_map(5000)
    with MapStore(":memory:") as store:
        store.upsert(lms)
        assert store.count() == 5000
        for cx, cy, r in ((0.0, 0.0, 10.0), (95.0, -95.0, 12.0), (30.0, 40.0, 0.5),
                          (500.0, 0.0, 5.0)):
            got = store.query_radius(cx, cy, r)
            want = np.flatnonzero(np.hypot(lms.xy_m[:, 0] - cx, lms.xy_m[:, 1] - cy) <= r)
            assert sorted(got.ids.tolist()) == sorted(lms.ids[want].tolist())
            if len(got):
                k = int(np.flatnonzero(lms.ids == got.ids[0])[0])
                np.testing.assert_allclose(got.xy_m[0], lms.xy_m[k])
                np.testing.assert_allclose(got.cov_m2[0], lms.cov_m2[k])
                assert got.kind[0] == lms.kind[k] and got.sightings[0] == lms.sightings[k]
                assert got.last_seen_ns[0] == lms.last_seen_ns[k]


def test_radius_query_keeps_the_circle_edge_and_every_field() -> None:
    """The circle is tested in SQL (on the R*Tree's float32 box, then exactly): a
    landmark exactly on the circle is in, one a hair outside is out, at coordinates no
    float32 holds, and every column comes back as it was written (a stamp beyond 2**53
    to the nanosecond)."""
    cx, cy = 1234.567891, -987.654321
    r = 5.0
    on = np.array([cx + 3.0, cy + 4.0])  # 3-4-5: (dx^2 + dy^2) is exactly r^2
    inside_cases = [on, np.array([cx, cy + r]), np.array([cx - r, cy])]
    ring = [np.array([cx + r * np.cos(a), cy + r * np.sin(a)]) for a in np.linspace(0, 6, 40)]
    xy = np.vstack([*inside_cases, *ring])
    want = [(p[0] - cx) ** 2 + (p[1] - cy) ** 2 <= r * r for p in xy]
    n = len(xy)
    rng = np.random.default_rng(3)
    lms = Landmarks.make(
        xy, np.tile(np.array([[0.01, 0.002], [0.002, 0.03]]), (n, 1, 1)),
        kind=rng.integers(0, 3, n), sightings=rng.integers(1, 50, n),
        last_seen_ns=2**60 + rng.integers(0, 10**6, n), in_view=rng.integers(0, 99, n),
        seen=rng.integers(0, 9, n), passes_in_view=rng.integers(0, 5, n),
        passes_seen=rng.integers(0, 5, n), exist_prob=rng.uniform(0.0, 1.0, n),
        runs=rng.integers(1, 4, n), created_version=rng.integers(1, 9, n),
        updated_version=rng.integers(9, 19, n), seen_dirs=rng.integers(0, 2**16, n))
    with MapStore(":memory:") as store:
        version = store.upsert(lms)
        got = store.query_radius(cx, cy, r)
    lms = lms.replace(updated_version=np.full(n, version))  # what a write sets
    assert sum(want) not in (0, n)  # both sides of the edge are exercised
    assert sorted(got.ids.tolist()) == sorted(lms.ids[np.array(want)].tolist())
    k = np.searchsorted(lms.ids, got.ids)
    for name in ("ids", "xy_m", "cov_m2", "kind", "sightings", "last_seen_ns", "in_view", "seen",
                 "passes_in_view", "passes_seen", "exist_prob", "status", "runs",
                 "created_version", "updated_version", "seen_dirs"):
        mine, theirs = getattr(got, name), getattr(lms, name)[k]
        assert mine.dtype == theirs.dtype and mine.shape == theirs.shape, name
        assert np.array_equal(mine, theirs), name


def test_versions_and_updates(tmp_path: Path) -> None:
    path = tmp_path / "map.sqlite"
    with MapStore(path) as store:
        assert store.version == 0 and store.count() == 0 and store.bounds() is None
        v1 = store.upsert(Landmarks.make(np.array([[1.0, 2.0], [3.0, 4.0]])))
        assert v1 == 1
        moved = Landmarks.make(np.array([[1.5, 2.5]]), ids=np.array([1]))
        assert store.upsert(moved) == 2
        assert store.count() == 2
        got = store.query_radius(1.5, 2.5, 0.01)
        assert got.ids.tolist() == [1]
        assert store.query_radius(1.0, 2.0, 0.1).ids.tolist() == []  # the R*Tree row moved too
        assert store.delete(np.array([2])) == 3
        assert store.all().ids.tolist() == [1]
        store.set_meta("source", "test")
        assert store.bounds() == (1.5, 2.5, 1.5, 2.5)
    with MapStore(path, readonly=True) as ro:
        assert ro.version == 3 and ro.meta()["source"] == "test"
        with pytest.raises(sqlite3.OperationalError):
            ro.upsert(Landmarks.make(np.array([[0.0, 0.0]])))


def test_view_for_the_localizer() -> None:
    lms = random_map(10)
    v = lms.to_view(version=7)
    assert len(v) == 10 and v.version == 7
    np.testing.assert_array_equal(v.ids, lms.ids)


#: The schema-1 tables exactly as natnav wrote them before map schema 2.
SCHEMA_1 = """
CREATE TABLE landmarks (
    id INTEGER PRIMARY KEY,
    x_m REAL NOT NULL, y_m REAL NOT NULL,
    cxx_m2 REAL NOT NULL, cxy_m2 REAL NOT NULL, cyy_m2 REAL NOT NULL,
    kind INTEGER NOT NULL DEFAULT 0,
    sightings INTEGER NOT NULL DEFAULT 0,
    last_seen_ns INTEGER NOT NULL DEFAULT 0
);
CREATE VIRTUAL TABLE landmarks_rtree USING rtree(id, min_x, max_x, min_y, max_y);
CREATE TABLE meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
INSERT INTO meta(key, value) VALUES ('version', '4');
INSERT INTO meta(key, value) VALUES ('source', 'old build');
INSERT INTO landmarks VALUES (1, 1.0, 2.0, 0.01, 0.0, 0.02, 1, 30, 99);
INSERT INTO landmarks VALUES (2, 5.0, 6.0, 0.03, 0.001, 0.04, 0, 7, 98);
INSERT INTO landmarks_rtree VALUES (1, 1.0, 1.0, 2.0, 2.0);
INSERT INTO landmarks_rtree VALUES (2, 5.0, 5.0, 6.0, 6.0);
"""


def old_map(path: Path) -> Path:
    db = sqlite3.connect(path)
    db.executescript(SCHEMA_1)
    db.commit()
    db.close()
    return path


def test_a_schema_1_map_reads_read_only_and_migrates_on_write(tmp_path: Path) -> None:
    path = old_map(tmp_path / "old.sqlite")
    with MapStore(path, readonly=True) as ro:  # read as schema 2, file untouched
        assert ro.schema == 1 and ro.version == 4 and ro.count() == 2
        lms = ro.all()
        assert lms.kind.tolist() == [1, 0] and lms.sightings.tolist() == [30, 7]
        assert lms.exist_prob.tolist() == [1.0, 1.0] and lms.status.tolist() == [0, 0]
        assert ro.runs() == [] and ro.history() == [] and ro.count(provisional=True) == 0
        assert ro.query_radius(1.0, 2.0, 0.5).ids.tolist() == [1]
    with MapStore(path) as rw:  # migrated in place, nothing lost
        assert rw.schema == 2 and rw.version == 4 and rw.meta()["source"] == "old build"
        got = rw.all()
        np.testing.assert_allclose(got.cov_m2[1], [[0.03, 0.001], [0.001, 0.04]])
        assert got.exist_prob.tolist() == [1.0, 1.0] and got.runs.tolist() == [1, 1]
        assert rw.next_run_id() == 1
    with MapStore(path, readonly=True) as ro:
        assert ro.schema == 2 and ro.count() == 2


def test_bad_map_files_are_one_clear_error(tmp_path: Path) -> None:
    garbage = tmp_path / "garbage.sqlite"
    garbage.write_bytes(b"this is not a database at all" * 100)
    other = tmp_path / "other.sqlite"
    db = sqlite3.connect(other)
    db.execute("CREATE TABLE t (x)")
    db.commit()
    db.close()
    newer = old_map(tmp_path / "newer.sqlite")
    db = sqlite3.connect(newer)
    db.execute("INSERT INTO meta VALUES ('schema', '9')")
    db.commit()
    db.close()
    nan = old_map(tmp_path / "nan.sqlite")
    db = sqlite3.connect(nan)
    db.execute("UPDATE landmarks SET cxx_m2 = -1 WHERE id = 2")
    db.commit()
    db.close()
    cases = [
        (tmp_path / "missing.sqlite", True, "no such map file"),
        (garbage, True, "not a natnav map file"),
        (garbage, False, "not a natnav map file"),
        (other, True, "no table landmarks"),
        (other, False, "refusing to write"),
        (newer, True, "newer than this natnav"),
        (tmp_path / "no" / "dir" / "m.sqlite", False, "no folder"),
    ]
    for path, ro, text in cases:
        with pytest.raises(BadFileError) as exc:
            MapStore(path, readonly=ro)
        assert text in str(exc.value) and str(path) in str(exc.value), (path, ro, exc.value)
        assert "\n" not in str(exc.value)
    with MapStore(nan, readonly=True) as store, pytest.raises(BadFileError) as exc:
        store.all()
    assert "landmark 2" in str(exc.value) and "positive definite" in str(exc.value)


def test_provisional_landmarks_are_not_served(tmp_path: Path) -> None:
    with MapStore(tmp_path / "m.sqlite") as store:
        store.upsert(Landmarks.make(np.array([[0.0, 0.0], [1.0, 1.0]]),
                                    status=np.array([CONFIRMED, PROVISIONAL])))
        assert store.count() == 1 and store.count(provisional=True) == 1
        assert store.count(provisional=None) == 2
        assert store.all().ids.tolist() == [1] and store.all(provisional=True).ids.tolist() == [2]
        assert store.query_radius(0.5, 0.5, 2.0).ids.tolist() == [1]
        assert store.bounds() == (0.0, 0.0, 0.0, 0.0)
        view = store.all().to_view(3)
        assert view.kind is not None and view.exist_prob is not None
        assert view.exist_prob.tolist() == [1.0]


def test_a_map_reply_without_exist_prob_decodes_as_no_evidence_against() -> None:
    import msgpack

    from protocol.errors import SchemaError as WireSchemaError
    from protocol.messages import Header, MapReply, decode, encode

    r = MapReply(Header(1, 0, "mapper"), 3, np.array([4, 5]), np.zeros(2), np.ones(2),
                 np.tile(np.eye(2), (2, 1, 1)), np.zeros(2, np.uint8), np.full(2, 3, np.int32),
                 exist_prob=np.array([0.2, 0.9], np.float32))
    np.testing.assert_allclose(decode(encode(r)).exist_prob, [0.2, 0.9], rtol=1e-6)
    old = msgpack.unpackb(encode(r))
    del old["exist_prob"]  # what a map service before schema 2 sends
    got = decode(msgpack.packb(old, use_bin_type=True), MapReply)
    assert got.exist_prob.tolist() == [1.0, 1.0] and got.ids.tolist() == [4, 5]
    del old["sightings"]  # a required field is still required
    with pytest.raises(WireSchemaError):
        decode(msgpack.packb(old, use_bin_type=True))
