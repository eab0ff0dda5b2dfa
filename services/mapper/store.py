"""Landmark map store: SQLite with an R*Tree spatial index (pure: no clock, no network).

Schema 2 (``meta.schema``; a schema-1 file is migrated in place on its first writable
open, and read as schema 2 with defaults when opened read-only):

- ``landmarks(id, x_m, y_m, cxx_m2, cxy_m2, cyy_m2, kind, sightings, last_seen_ns,
  in_view, seen, passes_in_view, passes_seen, exist_prob, status, runs,
  created_version, updated_version)``: the map, one row per landmark. ``in_view`` /
  ``seen`` count scans in which the landmark was in the laser's view (and not hidden)
  and in which it was seen; ``passes_*`` the same per pass; ``exist_prob`` the
  probability that it is still there (:mod:`services.mapper.existence`); ``status``
  :data:`CONFIRMED` (served) or :data:`PROVISIONAL` (offered by a localizer, not yet seen
  on enough passes, not served); ``runs`` how many runs saw it.
- ``landmarks_rtree(id, min_x, max_x, min_y, max_y)`` (R*Tree, a point box per row).
- ``runs(run_id, name, source, added_version, offset_*, matched, added, scans)``: every
  run merged into the map, with its alignment offset (added to the run's own positions to
  put them in the map frame) and, optionally, its posed raw scans (for the visibility of
  landmarks found by later runs).
- ``landmark_history(landmark_id, run_id, version, x_m, ... llr)``: each run's own
  estimate of each landmark (aligned) and its counts; the map row is their fusion.
- ``offers(session, track_id, landmark_id, passes, ...)``: provisional landmarks offered
  by localizers, per localizer session.
- ``meta(key, value)`` with ``version`` (incremented on every write transaction) and
  ``schema``.

A radius query takes the bounding box from the R*Tree, then keeps the exact circle.
Bad files (not SQLite, a newer schema, missing tables, non-finite rows) raise
:class:`~protocol.errors.BadFileError` naming the file.
"""

from __future__ import annotations

import sqlite3
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType

import numpy as np

from protocol.errors import BadFileError
from services.localizer.mapview import MapView

#: Schema written by this build (older ones are migrated, newer ones refused).
SCHEMA = 2
#: ``status`` of a served landmark.
CONFIRMED = 0
#: ``status`` of an offered landmark not yet seen on enough passes (not served).
PROVISIONAL = 1
#: Kind names (the wire's codes, :mod:`protocol.messages`: a corner, a point = pole or trunk
#: centre; 2 = occluding segment end).
KIND_NAMES = {0: "corner", 1: "point", 2: "segment_end"}

_BASE = """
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
#: Columns schema 2 adds to ``landmarks``: name -> (SQL type + default, default value).
_NEW_COLUMNS: dict[str, tuple[str, float]] = {
    "in_view": ("INTEGER NOT NULL DEFAULT 0", 0),
    "seen": ("INTEGER NOT NULL DEFAULT 0", 0),
    "passes_in_view": ("INTEGER NOT NULL DEFAULT 0", 0),
    "passes_seen": ("INTEGER NOT NULL DEFAULT 0", 0),
    # a landmark of an older map has no evidence against it: it is served as today
    "exist_prob": ("REAL NOT NULL DEFAULT 1.0", 1.0),
    "status": ("INTEGER NOT NULL DEFAULT 0", CONFIRMED),
    "runs": ("INTEGER NOT NULL DEFAULT 1", 1),
    "created_version": ("INTEGER NOT NULL DEFAULT 0", 0),
    "updated_version": ("INTEGER NOT NULL DEFAULT 0", 0),
    "seen_dirs": ("INTEGER NOT NULL DEFAULT 0", 0),
}
_TABLES_2 = """
CREATE TABLE IF NOT EXISTS runs (
    run_id INTEGER PRIMARY KEY,
    name TEXT NOT NULL, source TEXT NOT NULL,
    added_version INTEGER NOT NULL,
    offset_x_m REAL NOT NULL DEFAULT 0, offset_y_m REAL NOT NULL DEFAULT 0,
    offset_cxx_m2 REAL NOT NULL DEFAULT 0, offset_cxy_m2 REAL NOT NULL DEFAULT 0,
    offset_cyy_m2 REAL NOT NULL DEFAULT 0,
    matched INTEGER NOT NULL DEFAULT 0, added INTEGER NOT NULL DEFAULT 0,
    scans BLOB
);
CREATE TABLE IF NOT EXISTS landmark_history (
    landmark_id INTEGER NOT NULL, run_id INTEGER NOT NULL, version INTEGER NOT NULL,
    x_m REAL NOT NULL, y_m REAL NOT NULL,
    cxx_m2 REAL NOT NULL, cxy_m2 REAL NOT NULL, cyy_m2 REAL NOT NULL,
    sightings INTEGER NOT NULL, in_view INTEGER NOT NULL, seen INTEGER NOT NULL,
    passes_in_view INTEGER NOT NULL, passes_seen INTEGER NOT NULL, llr REAL NOT NULL,
    PRIMARY KEY (landmark_id, run_id)
);
CREATE TABLE IF NOT EXISTS offers (
    session TEXT NOT NULL, track_id INTEGER NOT NULL, landmark_id INTEGER NOT NULL,
    passes INTEGER NOT NULL, sightings INTEGER NOT NULL, map_version INTEGER NOT NULL,
    last_seen_ns INTEGER NOT NULL,
    PRIMARY KEY (session, track_id)
);
"""
_COLUMNS = ("id", "x_m", "y_m", "cxx_m2", "cxy_m2", "cyy_m2", "kind", "sightings",
            "last_seen_ns", *_NEW_COLUMNS)


def _int_default(n: int, v: np.ndarray | None, fill: int = 0) -> np.ndarray:
    return np.full(n, fill, dtype=np.int64) if v is None else np.asarray(v, np.int64).reshape(n)


@dataclass(frozen=True)
class Landmarks:
    """A batch of landmarks (row-aligned arrays).

    Attributes:
        ids: (N,) int64; xy_m: (N, 2) world positions; cov_m2: (N, 2, 2);
        kind: (N,) int64 feature type (:data:`KIND_NAMES`); sightings: (N,) int64;
        last_seen_ns: (N,) int64 stamp of the last sighting;
        in_view, seen: (N,) int64 scans in view / scans seen in;
        passes_in_view, passes_seen: (N,) int64 the same per pass;
        exist_prob: (N,) float probability that the landmark is there (1 = no evidence
        against it); status: (N,) int64 :data:`CONFIRMED` / :data:`PROVISIONAL`;
        runs: (N,) int64 runs that saw it; created_version, updated_version: (N,) int64
        map versions of its creation and of its last change (0 = unknown);
        seen_dirs: (N,) int64 bit mask of the 22.5 deg sectors of the directions it was
        seen from (:mod:`services.mapper.existence`; 0 = unknown).
    """

    ids: np.ndarray
    xy_m: np.ndarray
    cov_m2: np.ndarray
    kind: np.ndarray
    sightings: np.ndarray
    last_seen_ns: np.ndarray
    in_view: np.ndarray = None  # type: ignore[assignment]
    seen: np.ndarray = None  # type: ignore[assignment]
    passes_in_view: np.ndarray = None  # type: ignore[assignment]
    passes_seen: np.ndarray = None  # type: ignore[assignment]
    exist_prob: np.ndarray = None  # type: ignore[assignment]
    status: np.ndarray = None  # type: ignore[assignment]
    runs: np.ndarray = None  # type: ignore[assignment]
    created_version: np.ndarray = None  # type: ignore[assignment]
    updated_version: np.ndarray = None  # type: ignore[assignment]
    seen_dirs: np.ndarray = None  # type: ignore[assignment]

    def __post_init__(self) -> None:
        n = int(np.asarray(self.ids).shape[0])
        for name in ("in_view", "seen", "passes_in_view", "passes_seen", "created_version",
                     "updated_version", "seen_dirs"):
            object.__setattr__(self, name, _int_default(n, getattr(self, name)))
        object.__setattr__(self, "status", _int_default(n, self.status, CONFIRMED))
        object.__setattr__(self, "runs", _int_default(n, self.runs, 1))
        p = np.ones(n) if self.exist_prob is None else np.asarray(self.exist_prob, float)
        object.__setattr__(self, "exist_prob", p.reshape(n))

    def __len__(self) -> int:
        return int(self.ids.shape[0])

    @classmethod
    def _of_arrays(cls, arrays: dict[str, np.ndarray]) -> Landmarks:
        """A batch of every field's array, each already of its dtype and length (no
        defaults, no conversion: the map query's fast path, where ``__init__`` cost more
        than reading the rows)."""
        self = object.__new__(cls)
        for name in _FIELDS:
            object.__setattr__(self, name, arrays[name])
        return self

    def to_view(self, version: int = 0) -> MapView:
        """The localizer's array view of these landmarks (with kind and existence)."""
        return MapView.from_arrays(self.xy_m, self.cov_m2, self.ids, version, kind=self.kind,
                                   exist_prob=self.exist_prob)

    def take(self, index: np.ndarray) -> Landmarks:
        """The rows at ``index`` (an int index array or a bool mask)."""
        idx = np.asarray(index)
        return Landmarks(**{name: np.asarray(getattr(self, name))[idx] for name in _FIELDS})

    def replace(self, **arrays: np.ndarray) -> Landmarks:
        """A copy with some arrays replaced (same length)."""
        cur = {name: getattr(self, name) for name in _FIELDS}
        cur.update(arrays)
        return Landmarks(**cur)

    @staticmethod
    def concat(parts: list[Landmarks]) -> Landmarks:
        """The rows of every part, in order."""
        if not parts:
            return Landmarks.make(np.zeros((0, 2)))
        return Landmarks(**{name: np.concatenate([getattr(p, name) for p in parts])
                            for name in _FIELDS})

    @staticmethod
    def make(
        xy_m: np.ndarray, cov_m2: np.ndarray | None = None, kind: np.ndarray | None = None,
        sightings: np.ndarray | None = None, last_seen_ns: np.ndarray | None = None,
        ids: np.ndarray | None = None, **counts: np.ndarray,
    ) -> Landmarks:
        """Build a batch with defaults (ids 1..N, cov 0.05 m std, kind 0, no counts,
        existence 1, confirmed); ``counts`` sets any of the other arrays by name."""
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
            **counts,
        )


_FIELDS = tuple(Landmarks.__dataclass_fields__)


@dataclass(frozen=True)
class RunRecord:
    """One run merged into a map (a row of ``runs``).

    Attributes:
        run_id: 1, 2, ... in merge order; name: what it was (``"data/x run 2"``);
        source: ``gps`` (located by its GPS), ``localized`` (by the localizer on this map)
        or ``offer`` (a localizer's provisional landmarks); added_version: map version
        of the merge; offset_m: (2,) added to the run's positions (map frame = first
        run's); offset_cov_m2: (2, 2); matched / added: landmarks matched / new.
    """

    run_id: int
    name: str
    source: str
    added_version: int
    offset_m: np.ndarray
    offset_cov_m2: np.ndarray
    matched: int
    added: int


@dataclass(frozen=True)
class HistoryRow:
    """One run's estimate of one landmark (a row of ``landmark_history``); the counts are
    those of :class:`Landmarks`, ``llr`` its existence log-likelihood ratio."""

    landmark_id: int
    run_id: int
    version: int
    xy_m: np.ndarray
    cov_m2: np.ndarray
    sightings: int
    in_view: int
    seen: int
    passes_in_view: int
    passes_seen: int
    llr: float


#: Column positions in a row of :data:`_COLUMNS`.
_INT_AT = [i for i, name in enumerate(_COLUMNS)
           if name not in ("x_m", "y_m", "cxx_m2", "cxy_m2", "cyy_m2", "exist_prob")]
_INT_NAMES = tuple("ids" if _COLUMNS[i] == "id" else _COLUMNS[i] for i in _INT_AT)
_NS_AT = _COLUMNS.index("last_seen_ns")
_EXIST_AT = _COLUMNS.index("exist_prob")


def _rows_to_landmarks(rows: list[tuple], where: str) -> Landmarks:
    # A map query returns a few dozen rows: the cost is the number of numpy calls, so the
    # rows are converted once, as floats, and cut into columns by whole-block operations.
    if not rows:
        return Landmarks.make(np.zeros((0, 2)))
    a = np.array(rows, dtype=float)
    if not np.isfinite(a[:, 1:6]).all():
        bad = int(a[~np.isfinite(a[:, 1:6]).all(axis=1), 0][0])
        raise BadFileError(f"landmark {bad} has a non-finite position or covariance",
                           where=where)
    cxx, cxy, cyy = a[:, 3], a[:, 4], a[:, 5]
    bad_cov = (cxx <= 0.0) | (cxx * cyy - cxy * cxy <= 0.0)
    if bad_cov.any():
        raise BadFileError(f"landmark {int(a[bad_cov, 0][0])} has a covariance that is not "
                           "positive definite", where=where)
    cov = a[:, [3, 4, 4, 5]].reshape(-1, 2, 2)
    # every integer column is exact in a float but a stamp in ns
    arrays = dict(zip(_INT_NAMES, a[:, _INT_AT].T.astype(np.int64), strict=True))
    arrays["last_seen_ns"] = np.array([r[_NS_AT] for r in rows], dtype=np.int64)
    arrays["xy_m"] = a[:, 1:3].copy()
    arrays["cov_m2"] = cov
    arrays["exist_prob"] = np.clip(a[:, _EXIST_AT], 0.0, 1.0)
    return Landmarks._of_arrays(arrays)


class MapStore:
    """A landmark map in an SQLite file (or ``":memory:"``), used as a context manager.

    Args:
        path: database file path or ``":memory:"``.
        readonly: open an existing file read-only.

    Raises:
        BadFileError: the file is missing (read-only), not SQLite, not a natnav map, or
            of a newer schema.
    """

    def __init__(self, path: str | Path, readonly: bool = False) -> None:
        self.path = str(path)
        self.readonly = readonly
        try:
            if readonly:
                if self.path != ":memory:" and not Path(self.path).is_file():
                    raise BadFileError("no such map file", where=self.path)
                self._db = sqlite3.connect(f"file:{self.path}?mode=ro", uri=True,
                                           check_same_thread=False)
            else:
                parent = Path(self.path).parent
                if self.path != ":memory:" and not parent.is_dir():
                    raise BadFileError(f"cannot create a map: no folder {parent}", where=self.path)
                self._db = sqlite3.connect(self.path, check_same_thread=False)
            self._open()
        except sqlite3.DatabaseError as exc:  # "file is not a database", malformed, ...
            if hasattr(self, "_db"):
                self._db.close()
            raise BadFileError(f"not a natnav map file ({exc})", where=self.path) from None
        except BadFileError:
            if hasattr(self, "_db"):
                self._db.close()
            raise

    def _open(self) -> None:
        tables = {str(r[0]) for r in self._db.execute(
            "SELECT name FROM sqlite_master WHERE type IN ('table', 'view')")}
        check = self._db.execute("PRAGMA quick_check(1)").fetchone()  # a torn file
        if check is not None and check[0] != "ok":
            raise sqlite3.DatabaseError(str(check[0]))
        if self.readonly:
            missing = {"landmarks", "landmarks_rtree", "meta"} - tables
            if missing:
                raise BadFileError(f"not a natnav map file (no table {sorted(missing)[0]})",
                                   where=self.path)
        elif tables and "landmarks" not in tables:
            raise BadFileError("not a natnav map file (an SQLite file without a landmarks "
                               "table; refusing to write into it)", where=self.path)
        if not self.readonly:
            self._db.executescript(_BASE)
        schema = self._schema()
        if schema > SCHEMA:
            raise BadFileError(f"map schema {schema} is newer than this natnav ({SCHEMA}): "
                               "upgrade natnav", where=self.path)
        if not self.readonly:
            self._migrate()  # idempotent: only what is missing
        self._cols = {str(r[1]) for r in self._db.execute("PRAGMA table_info(landmarks)")}
        self._has_2 = "runs" in {str(r[0]) for r in self._db.execute(
            "SELECT name FROM sqlite_master WHERE type = 'table'")}
        sel = []
        for name in _COLUMNS:
            if name in self._cols:
                sel.append(f"l.{name}")
            else:  # read-only open of an older schema
                sel.append(f"{_NEW_COLUMNS[name][1]!r} AS {name}")
        self._select = ", ".join(sel)

    def _schema(self) -> int:
        row = self._db.execute("SELECT value FROM meta WHERE key='schema'").fetchone()
        if row is None:
            return 1
        try:
            return int(row[0])
        except ValueError:
            raise BadFileError(f"map schema {row[0]!r} is not a number", where=self.path) from None

    def _migrate(self) -> None:
        """Schema 1 -> 2 in one transaction: the new columns with their defaults (an old
        landmark: no counts, existence 1, confirmed, one run) and the new tables; a no-op
        on a complete schema-2 file."""
        cols = {str(r[1]) for r in self._db.execute("PRAGMA table_info(landmarks)")}
        with self._db:
            for name, (decl, _) in _NEW_COLUMNS.items():
                if name not in cols:
                    self._db.execute(f"ALTER TABLE landmarks ADD COLUMN {name} {decl}")
            for stmt in _TABLES_2.split(";"):
                if stmt.strip():
                    self._db.execute(stmt)
            self._db.execute("INSERT OR REPLACE INTO meta(key, value) VALUES ('schema', ?)",
                             (str(SCHEMA),))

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

    def _write_rows(self, lms: Landmarks, version: int) -> None:
        created = np.where(lms.created_version > 0, lms.created_version, version)
        rows = [
            (int(i), float(p[0]), float(p[1]), float(c[0, 0]), float(c[0, 1]), float(c[1, 1]),
             int(k), int(s), int(t), int(iv), int(se), int(piv), int(ps), float(ep), int(st),
             int(ru), int(cv), version, int(sd))
            for i, p, c, k, s, t, iv, se, piv, ps, ep, st, ru, cv, sd in zip(
                lms.ids, lms.xy_m, lms.cov_m2, lms.kind, lms.sightings, lms.last_seen_ns,
                lms.in_view, lms.seen, lms.passes_in_view, lms.passes_seen, lms.exist_prob,
                lms.status, lms.runs, created, lms.seen_dirs, strict=True)
        ]
        marks = ",".join("?" * len(_COLUMNS))
        self._db.executemany(
            f"INSERT OR REPLACE INTO landmarks({', '.join(_COLUMNS)}) VALUES ({marks})", rows)
        self._db.executemany(
            "INSERT OR REPLACE INTO landmarks_rtree VALUES (?,?,?,?,?)",
            [(r[0], r[1], r[1], r[2], r[2]) for r in rows],
        )

    def upsert(self, lms: Landmarks) -> int:
        """Insert or replace landmarks (by id) in one transaction; returns the new version.

        ``created_version`` 0 (a new landmark) becomes the new version;
        ``updated_version`` is always the new version."""
        with self._db:
            self._bump_version()
            self._write_rows(lms, self.version)
        return self.version

    def commit(self, lms: Landmarks, runs: list[tuple[RunRecord, bytes | None]],
               history: list[HistoryRow], delete_ids: np.ndarray | None = None,
               bump: bool = True,
               offers: list[tuple[str, int, int, int, int, int, int]] | None = None) -> int:
        """One merge (or a whole build) in one transaction: the changed landmarks, the new
        runs (each with an optional scans blob; ``added_version`` is set here; run ids must
        follow :meth:`next_run_id`), the history rows of the changed landmarks; returns the
        new version. ``bump`` False: the served map does not change (provisional landmarks
        only), the version stays. ``offers``: the latest offer of each (session,
        track_id, landmark_id, passes, sightings, map_version, last_seen_ns), same
        transaction."""
        with self._db:
            if bump:
                self._bump_version()
            version = self.version
            next_id = self.next_run_id()
            for k, (run, blob) in enumerate(runs):
                if run.run_id != next_id + k:
                    raise ValueError(f"run id {run.run_id} is not the next one ({next_id + k})")
                c = run.offset_cov_m2
                self._db.execute(
                    "INSERT INTO runs VALUES (?,?,?,?,?,?,?,?,?,?,?,?)",
                    (run.run_id, run.name, run.source, version, float(run.offset_m[0]),
                     float(run.offset_m[1]), float(c[0, 0]), float(c[0, 1]), float(c[1, 1]),
                     int(run.matched), int(run.added), blob))
            if delete_ids is not None and len(delete_ids):
                d = [(int(i),) for i in np.asarray(delete_ids).reshape(-1)]
                self._db.executemany("DELETE FROM landmarks WHERE id = ?", d)
                self._db.executemany("DELETE FROM landmarks_rtree WHERE id = ?", d)
                self._db.executemany("DELETE FROM landmark_history WHERE landmark_id = ?", d)
            self._write_rows(lms, version)
            self._db.executemany(
                "INSERT OR REPLACE INTO landmark_history VALUES (?,?,?,?,?,?,?,?,?,?,?,?,?,?)",
                [(h.landmark_id, h.run_id, version, float(h.xy_m[0]),
                  float(h.xy_m[1]), float(h.cov_m2[0, 0]), float(h.cov_m2[0, 1]),
                  float(h.cov_m2[1, 1]), h.sightings, h.in_view, h.seen, h.passes_in_view,
                  h.passes_seen, float(h.llr)) for h in history])
            if offers:
                self._db.executemany("INSERT OR REPLACE INTO offers VALUES (?,?,?,?,?,?,?)",
                                     offers)
        return version

    def session_run_id(self, session: str) -> int | None:
        """The run id of a localizer session's offers, or None before its first one."""
        if not self._has_2:
            return None
        row = self._db.execute("SELECT run_id FROM runs WHERE source = 'offer' AND name = ?",
                               (session,)).fetchone()
        return None if row is None else int(row[0])

    def delete(self, ids: np.ndarray) -> int:
        """Delete landmarks by id; returns the new version."""
        rows = [(int(i),) for i in np.asarray(ids).reshape(-1)]
        with self._db:
            self._db.executemany("DELETE FROM landmarks WHERE id = ?", rows)
            self._db.executemany("DELETE FROM landmarks_rtree WHERE id = ?", rows)
            if self._has_2:
                self._db.executemany("DELETE FROM landmark_history WHERE landmark_id = ?", rows)
            self._bump_version()
        return self.version

    def clear(self) -> int:
        """Delete every landmark (and the runs, history and offers); returns the new
        version."""
        with self._db:
            self._db.execute("DELETE FROM landmarks")
            self._db.execute("DELETE FROM landmarks_rtree")
            if self._has_2:
                for t in ("runs", "landmark_history", "offers"):
                    self._db.execute(f"DELETE FROM {t}")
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

    @property
    def schema(self) -> int:
        """Schema of the file (1 for an unmigrated read-only old file)."""
        return self._schema()

    def meta(self) -> dict[str, str]:
        """All metadata."""
        return {str(k): str(v) for k, v in self._db.execute("SELECT key, value FROM meta")}

    def _status_clause(self, provisional: bool | None) -> str:
        if provisional is None or "status" not in self._cols:
            return "" if provisional is not True else " AND 0"
        return f" AND l.status = {PROVISIONAL if provisional else CONFIRMED}"

    def count(self, provisional: bool | None = False) -> int:
        """Number of landmarks (confirmed by default; None = all)."""
        return int(self._db.execute(
            f"SELECT COUNT(*) FROM landmarks l WHERE 1{self._status_clause(provisional)}"
        ).fetchone()[0])

    def all(self, provisional: bool | None = False) -> Landmarks:
        """Every confirmed landmark (``provisional`` True: the provisional ones; None:
        both), ordered by id."""
        rows = self._db.execute(
            f"SELECT {self._select} FROM landmarks l WHERE 1{self._status_clause(provisional)} "
            "ORDER BY l.id").fetchall()
        return _rows_to_landmarks(rows, self.path)

    def bounds(self) -> tuple[float, float, float, float] | None:
        """``(min_x, min_y, max_x, max_y)`` of the confirmed landmarks, or None when empty."""
        row = self._db.execute(
            "SELECT MIN(x_m), MIN(y_m), MAX(x_m), MAX(y_m) FROM landmarks l "
            f"WHERE 1{self._status_clause(False)}").fetchone()
        return None if row[0] is None else (float(row[0]), float(row[1]), float(row[2]),
                                            float(row[3]))

    def query_radius(self, x_m: float, y_m: float, radius_m: float,
                     provisional: bool | None = False) -> Landmarks:
        """Landmarks within ``radius_m`` of ``(x_m, y_m)``: R*Tree box, then exact circle
        (confirmed ones by default)."""
        # The circle is tested in SQL, first on the R*Tree's (float32, rounded outwards)
        # box of each landmark, so that the square's corners are never looked up in the
        # table, then exactly; none of them becomes a Python row.
        r2 = radius_m * radius_m
        rows = self._db.execute(
            f"SELECT {self._select} FROM landmarks_rtree r JOIN landmarks l ON l.id = r.id "
            "WHERE r.min_x <= :x1 AND r.max_x >= :x0 AND r.min_y <= :y1 AND r.max_y >= :y0"
            " AND (max(r.min_x - :x, :x - r.max_x, 0.0) * max(r.min_x - :x, :x - r.max_x, 0.0)"
            " + max(r.min_y - :y, :y - r.max_y, 0.0) * max(r.min_y - :y, :y - r.max_y, 0.0))"
            " <= :r2 AND (l.x_m - :x) * (l.x_m - :x) + (l.y_m - :y) * (l.y_m - :y) <= :r2"
            f"{self._status_clause(provisional)}",
            {"x": x_m, "y": y_m, "x0": x_m - radius_m, "x1": x_m + radius_m,
             "y0": y_m - radius_m, "y1": y_m + radius_m, "r2": r2},
        ).fetchall()
        return _rows_to_landmarks(rows, self.path)

    def max_id(self) -> int:
        """Largest landmark id (0 for an empty map)."""
        return int(self._db.execute("SELECT COALESCE(MAX(id), 0) FROM landmarks").fetchone()[0])

    def next_run_id(self) -> int:
        """The id the next merged run gets."""
        if not self._has_2:
            return 1
        return int(self._db.execute("SELECT COALESCE(MAX(run_id), 0) + 1 FROM runs"
                                    ).fetchone()[0])

    def runs(self) -> list[RunRecord]:
        """Every run merged into the map, in merge order (empty for an older map)."""
        if not self._has_2:
            return []
        return [RunRecord(int(r[0]), str(r[1]), str(r[2]), int(r[3]), np.array([r[4], r[5]]),
                          np.array([[r[6], r[7]], [r[7], r[8]]]), int(r[9]), int(r[10]))
                for r in self._db.execute(
                    "SELECT run_id, name, source, added_version, offset_x_m, offset_y_m, "
                    "offset_cxx_m2, offset_cxy_m2, offset_cyy_m2, matched, added FROM runs "
                    "ORDER BY run_id")]

    def run_scans(self, run_id: int) -> bytes | None:
        """The posed-scans blob stored with a run, or None."""
        if not self._has_2:
            return None
        row = self._db.execute("SELECT scans FROM runs WHERE run_id = ?", (run_id,)).fetchone()
        return None if row is None or row[0] is None else bytes(row[0])

    def history(self, landmark_id: int | None = None) -> list[HistoryRow]:
        """Per-run estimates (of one landmark, or all), ordered by landmark then run."""
        if not self._has_2:
            return []
        where = "" if landmark_id is None else " WHERE landmark_id = ?"
        args = () if landmark_id is None else (int(landmark_id),)
        out = []
        for r in self._db.execute(
                f"SELECT * FROM landmark_history{where} ORDER BY landmark_id, run_id", args):
            out.append(HistoryRow(int(r[0]), int(r[1]), int(r[2]), np.array([r[3], r[4]]),
                                  np.array([[r[5], r[6]], [r[6], r[7]]]), int(r[8]), int(r[9]),
                                  int(r[10]), int(r[11]), int(r[12]), float(r[13])))
        return out

    def offers(self, session: str | None = None) -> dict[tuple[str, int], tuple[int, int]]:
        """``(session, track_id) -> (landmark_id, passes)`` of the offers kept (of one
        session, or all)."""
        if not self._has_2:
            return {}
        where = "" if session is None else " WHERE session = ?"
        args = () if session is None else (session,)
        return {(str(r[0]), int(r[1])): (int(r[2]), int(r[3])) for r in self._db.execute(
            f"SELECT session, track_id, landmark_id, passes FROM offers{where}", args)}
