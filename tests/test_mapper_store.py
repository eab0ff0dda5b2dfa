"""The SQLite + R*Tree landmark store."""

from __future__ import annotations

import sqlite3
from pathlib import Path

import numpy as np
import pytest

from services.mapper.store import Landmarks, MapStore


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
