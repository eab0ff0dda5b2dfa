"""Landmark map store: SQLite with an R*Tree spatial index (pure: no clock, no network).

Schema:
- ``landmarks(id, x_m, y_m, cxx_m2, cxy_m2, cyy_m2, kind, sightings, last_seen_ns)``
- ``landmarks_rtree(id, min_x, max_x, min_y, max_y)`` (R*Tree, a point box per row)
- ``meta(key, value)`` with ``version`` (incremented on every write transaction).

A radius query takes the bounding box from the R*Tree, then keeps the exact circle.
"""

from __future__ import annotations

import sqlite3
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType

import numpy as np

from protocol.errors import BadFileError
from services.localizer.mapview import MapView

_SCHEMA = """
CREATE TABLE IF NOT EXISTS landmarks (
    id INTEGER PRIMARY KEY,
    x_m REAL NOT NULL, y_m REAL NOT NULL,
    cxx_m2 REAL NOT NULL, cxy_m2 REAL NOT NULL, cyy_m2 REAL NOT NULL,
    kind INTEGER NOT NULL DEFAULT 0,
    sightings INTEGER NOT NULL DEFAULT 0,
    last_seen_ns INTEGER NOT NULL DEFAULT 0
);
CREATE VIRTUAL TABLE IF NOT EXISTS landmarks_rtree USING rtree(id, min_x, max_x, min_y, max_y);
CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
INSERT OR IGNORE INTO meta(key, value) VALUES ('version', '0');
"""


@dataclass(frozen=True)
class Landmarks:
    """A batch of landmarks (row-aligned arrays).

    Attributes:
        ids: (N,) int64; xy_m: (N, 2) world positions; cov_m2: (N, 2, 2);
        kind: (N,) int64 feature type; sightings: (N,) int64;
        last_seen_ns: (N,) int64 stamp of the last sighting.
    """

    ids: np.ndarray
    xy_m: np.ndarray
    cov_m2: np.ndarray
    kind: np.ndarray
    sightings: np.ndarray
    last_seen_ns: np.ndarray

    def __len__(self) -> int:
        return int(self.ids.shape[0])

    def to_view(self, version: int = 0) -> MapView:
        """The localizer's array view of these landmarks."""
        return MapView.from_arrays(self.xy_m, self.cov_m2, self.ids, version)

    @staticmethod
    def make(
        xy_m: np.ndarray, cov_m2: np.ndarray | None = None, kind: np.ndarray | None = None,
        sightings: np.ndarray | None = None, last_seen_ns: np.ndarray | None = None,
        ids: np.ndarray | None = None,
    ) -> Landmarks:
        """Build a batch with defaults (ids 1..N, cov 0.05 m std, kind 0)."""
        xy = np.asarray(xy_m, dtype=float).reshape(-1, 2)
        n = xy.shape[0]
        cov = np.tile(np.eye(2) * 0.05**2, (n, 1, 1)) if cov_m2 is None else np.asarray(cov_m2)
        z = np.zeros(n, dtype=np.int64)
        return Landmarks(
            np.arange(1, n + 1, dtype=np.int64) if ids is None else np.asarray(ids, np.int64),
            xy, np.asarray(cov, dtype=float).reshape(n, 2, 2),
            z.copy() if kind is None else np.asarray(kind, np.int64),
            z.copy() if sightings is None else np.asarray(sightings, np.int64),
            z.copy() if last_seen_ns is None else np.asarray(last_seen_ns, np.int64),
        )


def _rows_to_landmarks(rows: list[tuple]) -> Landmarks:
    if not rows:
        return Landmarks.make(np.zeros((0, 2)))
    a = np.array(rows, dtype=float)
    cov = np.zeros((len(rows), 2, 2))
    cov[:, 0, 0] = a[:, 3]
    cov[:, 0, 1] = cov[:, 1, 0] = a[:, 4]
    cov[:, 1, 1] = a[:, 5]
    return Landmarks(
        a[:, 0].astype(np.int64), a[:, 1:3].copy(), cov, a[:, 6].astype(np.int64),
        a[:, 7].astype(np.int64), np.array([r[8] for r in rows], dtype=np.int64),
    )


_COLS = "l.id, l.x_m, l.y_m, l.cxx_m2, l.cxy_m2, l.cyy_m2, l.kind, l.sightings, l.last_seen_ns"


class MapStore:
    """A landmark map in an SQLite file (or ``":memory:"``), used as a context manager.

    Args:
        path: database file path or ``":memory:"``.
        readonly: open an existing file read-only.
    """

    def __init__(self, path: str | Path, readonly: bool = False) -> None:
        self.path = str(path)
        try:
            if readonly:
                if self.path != ":memory:" and not Path(self.path).is_file():
                    raise BadFileError("no such map file", where=self.path)
                self._db = sqlite3.connect(f"file:{self.path}?mode=ro", uri=True,
                                           check_same_thread=False)
            else:
                self._db = sqlite3.connect(self.path, check_same_thread=False)
                self._db.executescript(_SCHEMA)
                self._db.commit()
            tables = {r[0] for r in self._db.execute(
                "SELECT name FROM sqlite_master WHERE type IN ('table', 'view')")}
            check = self._db.execute("PRAGMA quick_check(1)").fetchone()  # torn pages
            if check is not None and check[0] != "ok":
                raise sqlite3.DatabaseError(str(check[0]))
        except sqlite3.DatabaseError as exc:  # "file is not a database", malformed, ...
            raise BadFileError(f"not a natnav map file ({exc})", where=self.path) from None
        missing = {"landmarks", "landmarks_rtree", "meta"} - tables
        if missing:
            self._db.close()
            raise BadFileError(f"not a natnav map file (no table {sorted(missing)[0]})",
                               where=self.path)

    def close(self) -> None:
        """Close the database."""
        self._db.close()

    def __enter__(self) -> MapStore:
        return self

    def __exit__(
        self, et: type[BaseException] | None, ev: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()

    # ------------------------------------------------------------- writes
    def _bump_version(self) -> None:
        self._db.execute(
            "UPDATE meta SET value = CAST(CAST(value AS INTEGER) + 1 AS TEXT) WHERE key='version'"
        )

    def upsert(self, lms: Landmarks) -> int:
        """Insert or replace landmarks (by id) in one transaction; returns the new version."""
        rows = [
            (int(i), float(p[0]), float(p[1]), float(c[0, 0]), float(c[0, 1]), float(c[1, 1]),
             int(k), int(s), int(t))
            for i, p, c, k, s, t in zip(lms.ids, lms.xy_m, lms.cov_m2, lms.kind, lms.sightings,
                                        lms.last_seen_ns, strict=True)
        ]
        with self._db:
            self._db.executemany(
                "INSERT OR REPLACE INTO landmarks VALUES (?,?,?,?,?,?,?,?,?)", rows
            )
            self._db.executemany(
                "INSERT OR REPLACE INTO landmarks_rtree VALUES (?,?,?,?,?)",
                [(r[0], r[1], r[1], r[2], r[2]) for r in rows],
            )
            self._bump_version()
        return self.version

    def delete(self, ids: np.ndarray) -> int:
        """Delete landmarks by id; returns the new version."""
        rows = [(int(i),) for i in np.asarray(ids).reshape(-1)]
        with self._db:
            self._db.executemany("DELETE FROM landmarks WHERE id = ?", rows)
            self._db.executemany("DELETE FROM landmarks_rtree WHERE id = ?", rows)
            self._bump_version()
        return self.version

    def clear(self) -> int:
        """Delete every landmark; returns the new version."""
        with self._db:
            self._db.execute("DELETE FROM landmarks")
            self._db.execute("DELETE FROM landmarks_rtree")
            self._bump_version()
        return self.version

    def set_meta(self, key: str, value: str) -> None:
        """Store a metadata string (e.g. the source runs of a built map)."""
        with self._db:
            self._db.execute("INSERT OR REPLACE INTO meta(key, value) VALUES (?, ?)", (key, value))

    # -------------------------------------------------------------- reads
    @property
    def version(self) -> int:
        """Map version (incremented by every write)."""
        row = self._db.execute("SELECT value FROM meta WHERE key='version'").fetchone()
        return int(row[0]) if row else 0

    def meta(self) -> dict[str, str]:
        """All metadata."""
        return {str(k): str(v) for k, v in self._db.execute("SELECT key, value FROM meta")}

    def count(self) -> int:
        """Number of landmarks."""
        return int(self._db.execute("SELECT COUNT(*) FROM landmarks").fetchone()[0])

    def all(self) -> Landmarks:
        """Every landmark, ordered by id."""
        rows = self._db.execute(f"SELECT {_COLS} FROM landmarks l ORDER BY l.id").fetchall()
        return _rows_to_landmarks(rows)

    def bounds(self) -> tuple[float, float, float, float] | None:
        """``(min_x, min_y, max_x, max_y)`` of the map, or None when empty."""
        row = self._db.execute("SELECT MIN(x_m), MIN(y_m), MAX(x_m), MAX(y_m) FROM landmarks"
                               ).fetchone()
        return None if row[0] is None else (float(row[0]), float(row[1]), float(row[2]),
                                            float(row[3]))

    def query_radius(self, x_m: float, y_m: float, radius_m: float) -> Landmarks:
        """Landmarks within ``radius_m`` of ``(x_m, y_m)``: R*Tree box, then exact circle."""
        rows = self._db.execute(
            f"SELECT {_COLS} FROM landmarks_rtree r JOIN landmarks l ON l.id = r.id "
            "WHERE r.min_x <= ? AND r.max_x >= ? AND r.min_y <= ? AND r.max_y >= ?",
            (x_m + radius_m, x_m - radius_m, y_m + radius_m, y_m - radius_m),
        ).fetchall()
        r2 = radius_m * radius_m
        rows = [r for r in rows if (r[1] - x_m) ** 2 + (r[2] - y_m) ** 2 <= r2]
        return _rows_to_landmarks(rows)
