"""The SLAM dataset format read by ``natnav eval slam`` (docs/slam.md is its reference).

A dataset is a folder of CSV files with a header line, comma-separated, one record per
line, ``#`` comment lines allowed, columns in any order, unknown columns ignored:

- ``odometry.csv`` (required): ``t_s, speed_mps, steer_rad``; ``speed_mps`` is the
  speed of the ENCODER wheel of the vehicle profile (the ACFR ute: rear LEFT wheel),
  signed (negative = reversing); a column ``axle_speed_mps`` instead gives the rear-axle
  centre speed. ``steer_rad``: front-wheel steering angle of the bicycle model,
  positive = turning left.
- ``detections.csv`` (required): ``t_s, range_m, bearing_rad`` per detection; the rows
  of one stamp are one scan; a row with empty range and bearing is a scan without
  detections. Polar coordinates of the landmark centre from the LASER (the profile's
  ``laser_ahead_m``/``laser_left_m``): bearing 0 along the vehicle's heading, positive
  to the left (counter-clockwise seen from above), radians in [-pi, pi]. Optional
  covariance: ``cov_rr_m2, cov_rb_m_rad, cov_bb_rad2`` (all three), or
  ``range_std_m, bearing_std_rad`` (both; optional ``rb_corr``); optional
  ``diameter_m`` (trunk diameter: gives the covariance when none is given).
- ``gps.csv`` (optional, for scoring only): ``t_s, x_m, y_m`` in any metric Cartesian
  frame (the score aligns rigidly), optional ``std_m`` (1-sigma horizontal); missing
  rows are gaps.
- ``truth.csv`` (optional, simulations): ``t_s, x_m, y_m, phi_rad`` of the laser point.
- ``dataset.toml`` (optional): ``[dataset] vehicle_profile``, ``description``,
  ``range_std_m``, ``bearing_std_deg`` (defaults for detections without covariance),
  ``gps_std_m``, ``initial_pose = [x_m, y_m, phi_deg]`` (the start pose of the laser point
  in the GPS/truth frame, when known), ``initial_std = [x_m, y_m, phi_deg]`` (its std;
  default: the localizer's ``initial_std``; a simulation's exact start says so).

Times: seconds (float), one clock for all files, any epoch. Bad rows are not fatal: a row
with a non-numeric or non-finite required value, a range <= 0, a bearing outside
[-pi, pi], a negative std or variance, or a non-positive-definite covariance is dropped and
counted by reason (:attr:`SlamData.dropped`); rows out of time order are sorted (stable),
a repeated odometry stamp keeps the first row. A missing file or required column is a
:class:`~protocol.errors.DataError` naming it.

Pure parsing plus file reading; no clock.
"""

from __future__ import annotations

import contextlib
import csv
import io
import math
import tomllib
from collections import Counter
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from protocol.errors import DataError

NS_PER_S = 1_000_000_000
ODOMETRY_FILE = "odometry.csv"
DETECTIONS_FILE = "detections.csv"
GPS_FILE = "gps.csv"
TRUTH_FILE = "truth.csv"
META_FILE = "dataset.toml"
_COV_COLS = ("cov_rr_m2", "cov_rb_m_rad", "cov_bb_rad2")
_STD_COLS = ("range_std_m", "bearing_std_rad")


@dataclass(frozen=True)
class Scan:
    """The detections of one scan (laser frame).

    Attributes:
        stamp_ns: scan time. range_m, bearing_rad: (M,).
        cov_rb: (M, 2, 2) range/bearing covariance, NaN rows where the file gave none.
        diameter_m: (M,) trunk diameters, NaN where unknown.
    """

    stamp_ns: int
    range_m: np.ndarray
    bearing_rad: np.ndarray
    cov_rb: np.ndarray
    diameter_m: np.ndarray


@dataclass(frozen=True)
class SlamData:
    """A dataset in memory.

    Attributes:
        odom_stamp_ns: (N,) int64; speed_mps: (N,); steer_rad: (N,);
        speed_is_axle: True when the file gave the rear-axle centre speed.
        scans: in time order.
        gps_stamp_ns: (G,) int64; gps_xy_m: (G, 2); gps_std_m: (G,) (NaN = not given).
        truth_stamp_ns: (T,) int64; truth_pose: (T, 3) (empty without truth.csv).
        meta: the ``[dataset]`` table of dataset.toml (empty without it).
        dropped: rows dropped, by ``"file: reason"``.
    """

    odom_stamp_ns: np.ndarray
    speed_mps: np.ndarray
    steer_rad: np.ndarray
    speed_is_axle: bool
    scans: list[Scan]
    gps_stamp_ns: np.ndarray
    gps_xy_m: np.ndarray
    gps_std_m: np.ndarray
    truth_stamp_ns: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    truth_pose: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    meta: dict[str, object] = field(default_factory=dict)
    dropped: dict[str, int] = field(default_factory=dict)

    @property
    def detections(self) -> int:
        """Detections in all scans."""
        return int(sum(len(s.range_m) for s in self.scans))


def _table(path: Path, required: Sequence[str], alternatives: Sequence[Sequence[str]] = ()
           ) -> tuple[list[str], list[list[str]]]:
    """Header and rows of a CSV file (comment and blank lines skipped)."""
    try:
        text = path.read_text(encoding="utf-8-sig")
    except FileNotFoundError:
        raise DataError(f"missing {path.name} ({path})") from None
    except (OSError, UnicodeDecodeError) as e:
        raise DataError(f"cannot read {path.name}: {e} ({path})") from None
    lines = [ln for ln in text.splitlines() if ln.strip() and not ln.lstrip().startswith("#")]
    if not lines:
        raise DataError(f"{path.name} is empty (a header line is required) ({path})")
    rows = list(csv.reader(io.StringIO("\n".join(lines))))
    header = [h.strip() for h in rows[0]]
    for col in required:
        if col in header:
            continue
        alt = next((a for a in alternatives if col in a), None)
        if alt is not None and any(c in header for c in alt):
            continue
        raise DataError(f"{path.name} has no column {col!r} (header: {', '.join(header)}) ({path})")
    return header, rows[1:]


def _floats(header: list[str], rows: list[list[str]], cols: Iterable[str]) -> np.ndarray:
    """(R, C) float array of the named columns; NaN where missing, empty or not a number."""
    idx = [header.index(c) if c in header else -1 for c in cols]
    out = np.full((len(rows), len(idx)), np.nan)
    for i, row in enumerate(rows):
        for j, k in enumerate(idx):
            if 0 <= k < len(row):
                cell = row[k].strip()
                if cell:
                    with contextlib.suppress(ValueError):  # not a number: stays NaN
                        out[i, j] = float(cell)
    return out


def _count(dropped: Counter[str], name: str, reason: str, n: int) -> None:
    if n:
        dropped[f"{name}: {reason}"] += int(n)


def _stamps(t_s: np.ndarray) -> np.ndarray:
    return np.round(t_s * NS_PER_S).astype(np.int64)


def read_odometry(path: Path, dropped: Counter[str]) -> tuple[np.ndarray, np.ndarray,
                                                               np.ndarray, bool]:
    """(stamp_ns, speed_mps, steer_rad, speed_is_axle) of an odometry file."""
    header, rows = _table(path, ("t_s", "speed_mps", "steer_rad"),
                          (("speed_mps", "axle_speed_mps"),))
    axle = "speed_mps" not in header
    a = _floats(header, rows, ("t_s", "axle_speed_mps" if axle else "speed_mps", "steer_rad"))
    ok = np.all(np.isfinite(a), axis=1)
    _count(dropped, path.name, "non-numeric or non-finite value", int((~ok).sum()))
    a = a[ok]
    order = np.argsort(a[:, 0], kind="stable")
    a = a[order]
    t = _stamps(a[:, 0])
    keep = np.ones(len(t), dtype=bool)
    keep[1:] = np.diff(t) > 0
    _count(dropped, path.name, "repeated stamp", int((~keep).sum()))
    if not keep.any():
        raise DataError(f"{path.name} has no valid row ({path})")
    return t[keep], a[keep, 1], a[keep, 2], axle


def read_detections(path: Path, dropped: Counter[str]) -> list[Scan]:
    """The scans of a detections file, in time order."""
    header, rows = _table(path, ("t_s", "range_m", "bearing_rad"))
    a = _floats(header, rows, ("t_s", "range_m", "bearing_rad", *_COV_COLS, *_STD_COLS,
                               "rb_corr", "diameter_m"))
    t, r, b = a[:, 0], a[:, 1], a[:, 2]
    cov = np.full((len(a), 2, 2), np.nan)
    has_cov = np.all(np.isfinite(a[:, 3:6]), axis=1)
    cov[has_cov, 0, 0] = a[has_cov, 3]
    cov[has_cov, 0, 1] = cov[has_cov, 1, 0] = a[has_cov, 4]
    cov[has_cov, 1, 1] = a[has_cov, 5]
    has_std = ~has_cov & np.all(np.isfinite(a[:, 6:8]), axis=1)
    rho = np.where(np.isfinite(a[:, 8]), a[:, 8], 0.0)
    sr, sb = a[:, 6], a[:, 7]
    cov[has_std, 0, 0] = sr[has_std] ** 2
    cov[has_std, 1, 1] = sb[has_std] ** 2
    cov[has_std, 0, 1] = cov[has_std, 1, 0] = (rho * sr * sb)[has_std]
    diameter = a[:, 9]
    good_t = np.isfinite(t)
    _count(dropped, path.name, "non-numeric or non-finite t_s", int((~good_t).sum()))
    empty = good_t & np.isnan(r) & np.isnan(b)  # a scan without detections
    det = good_t & ~empty
    bad_num = det & ~(np.isfinite(r) & np.isfinite(b))
    _count(dropped, path.name, "non-numeric or non-finite range/bearing", int(bad_num.sum()))
    det &= ~bad_num
    bad_r = det & (r <= 0.0)
    _count(dropped, path.name, "range <= 0", int(bad_r.sum()))
    bad_b = det & (np.abs(b) > math.pi + 1e-9)
    _count(dropped, path.name, "bearing outside [-pi, pi]", int(bad_b.sum()))
    det &= ~bad_r & ~bad_b
    with np.errstate(invalid="ignore"):
        c00, c11, c01 = cov[:, 0, 0], cov[:, 1, 1], cov[:, 0, 1]
        pd = (c00 > 0.0) & (c11 > 0.0) & (c00 * c11 - c01 * c01 > 0.0)
        bad_std = has_std & ((sr < 0.0) | (sb < 0.0) | (np.abs(rho) >= 1.0))
    bad_cov = det & (has_cov | has_std) & (~pd | bad_std)
    _count(dropped, path.name, "negative std or covariance not positive definite",
           int(bad_cov.sum()))
    det &= ~bad_cov
    bad_d = det & np.isfinite(diameter) & (diameter < 0.0)
    diameter = np.where(bad_d, np.nan, diameter)
    _count(dropped, path.name, "negative diameter (ignored, detection kept)", int(bad_d.sum()))
    keep = det | empty
    stamps = _stamps(np.where(good_t, t, 0.0))
    idx = np.flatnonzero(keep)
    idx = idx[np.argsort(stamps[idx], kind="stable")]
    scans: list[Scan] = []
    if not idx.size:
        return scans
    st = stamps[idx]
    cuts = np.flatnonzero(np.diff(st)) + 1
    for grp in np.split(idx, cuts):
        g = grp[det[grp]]
        scans.append(Scan(int(stamps[grp[0]]), r[g].copy(), b[g].copy(), cov[g].copy(),
                          diameter[g].copy()))
    return scans


def read_gps(path: Path, dropped: Counter[str]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(stamp_ns, xy_m (G, 2), std_m (G,)) of a GPS file (rows without a fix are gaps)."""
    header, rows = _table(path, ("t_s", "x_m", "y_m"))
    a = _floats(header, rows, ("t_s", "x_m", "y_m", "std_m"))
    ok = np.all(np.isfinite(a[:, :3]), axis=1)
    gap = np.isfinite(a[:, 0]) & np.isnan(a[:, 1]) & np.isnan(a[:, 2])
    _count(dropped, path.name, "non-numeric or non-finite value", int((~ok & ~gap).sum()))
    bad_std = ok & np.isfinite(a[:, 3]) & (a[:, 3] <= 0.0)
    _count(dropped, path.name, "std_m <= 0 (std ignored)", int(bad_std.sum()))
    a[bad_std, 3] = np.nan
    a = a[ok]
    order = np.argsort(a[:, 0], kind="stable")
    a = a[order]
    return _stamps(a[:, 0]), a[:, 1:3].copy(), a[:, 3].copy()


def read_truth(path: Path, dropped: Counter[str]) -> tuple[np.ndarray, np.ndarray]:
    """(stamp_ns, pose (T, 3)) of a truth file."""
    header, rows = _table(path, ("t_s", "x_m", "y_m", "phi_rad"))
    a = _floats(header, rows, ("t_s", "x_m", "y_m", "phi_rad"))
    ok = np.all(np.isfinite(a), axis=1)
    _count(dropped, path.name, "non-numeric or non-finite value", int((~ok).sum()))
    a = a[ok]
    a = a[np.argsort(a[:, 0], kind="stable")]
    return _stamps(a[:, 0]), a[:, 1:4].copy()


def read_meta(path: Path) -> dict[str, object]:
    """The ``[dataset]`` table of dataset.toml ({} when the file is absent)."""
    if not path.exists():
        return {}
    try:
        doc = tomllib.loads(path.read_text(encoding="utf-8"))
    except (OSError, tomllib.TOMLDecodeError) as e:
        raise DataError(f"cannot read {path.name}: {e} ({path})") from None
    table = doc.get("dataset", {})
    if not isinstance(table, dict):
        raise DataError(f"{path.name}: [dataset] must be a table ({path})")
    return dict(table)


def load(folder: Path | str) -> SlamData:
    """Read a dataset folder (see the module doc). Raises DataError."""
    d = Path(folder)
    if not d.is_dir():
        raise DataError(f"not a dataset folder ({d})")
    dropped: Counter[str] = Counter()
    t, v, g, axle = read_odometry(d / ODOMETRY_FILE, dropped)
    scans = read_detections(d / DETECTIONS_FILE, dropped)
    if (d / GPS_FILE).exists():
        gt, gxy, gstd = read_gps(d / GPS_FILE, dropped)
    else:
        gt, gxy, gstd = np.zeros(0, np.int64), np.zeros((0, 2)), np.zeros(0)
    tt, tp = (read_truth(d / TRUTH_FILE, dropped) if (d / TRUTH_FILE).exists()
              else (np.zeros(0, np.int64), np.zeros((0, 3))))
    return SlamData(t, v, g, axle, scans, gt, gxy, gstd, tt, tp, read_meta(d / META_FILE),
                    dict(dropped))


# ---------------------------------------------------------------------------- writer
def _fmt(x: float) -> str:
    return "" if not math.isfinite(x) else repr(float(x))


def write(folder: Path | str, data: SlamData) -> Path:
    """Write ``data`` in the format (creates the folder). Returns the folder."""
    d = Path(folder)
    d.mkdir(parents=True, exist_ok=True)
    col = "axle_speed_mps" if data.speed_is_axle else "speed_mps"
    with open(d / ODOMETRY_FILE, "w", encoding="utf-8", newline="") as f:
        f.write(f"t_s,{col},steer_rad\n")
        for t, v, g in zip(data.odom_stamp_ns.tolist(), data.speed_mps.tolist(),
                           data.steer_rad.tolist(), strict=True):
            f.write(f"{t / NS_PER_S:.6f},{v:.5f},{g:.6f}\n")
    with open(d / DETECTIONS_FILE, "w", encoding="utf-8", newline="") as f:
        f.write("t_s,range_m,bearing_rad,cov_rr_m2,cov_rb_m_rad,cov_bb_rad2,diameter_m\n")
        for s in data.scans:
            ts = f"{s.stamp_ns / NS_PER_S:.6f}"
            if not len(s.range_m):
                f.write(f"{ts},,,,,,\n")
            for i in range(len(s.range_m)):
                c = s.cov_rb[i]
                covs = (",".join(f"{x:.4e}" for x in (c[0, 0], c[0, 1], c[1, 1]))
                        if np.all(np.isfinite(c)) else ",,")
                dia = s.diameter_m[i]
                f.write(f"{ts},{s.range_m[i]:.4f},{s.bearing_rad[i]:.6f},{covs},"
                        f"{'' if not math.isfinite(dia) else f'{dia:.3f}'}\n")
    if len(data.gps_stamp_ns):
        with open(d / GPS_FILE, "w", encoding="utf-8", newline="") as f:
            f.write("t_s,x_m,y_m,std_m\n")
            for t, (x, y), sd in zip(data.gps_stamp_ns.tolist(), data.gps_xy_m.tolist(),
                                     data.gps_std_m.tolist(), strict=True):
                f.write(f"{t / NS_PER_S:.6f},{x:.3f},{y:.3f},{_fmt(sd)}\n")
    if len(data.truth_stamp_ns):
        with open(d / TRUTH_FILE, "w", encoding="utf-8", newline="") as f:
            f.write("t_s,x_m,y_m,phi_rad\n")
            for t, (x, y, p) in zip(data.truth_stamp_ns.tolist(), data.truth_pose.tolist(),
                                    strict=True):
                f.write(f"{t / NS_PER_S:.6f},{x:.4f},{y:.4f},{p:.6f}\n")
    if data.meta:
        lines = ["[dataset]"]
        for k, v in data.meta.items():
            lines.append(f"{k} = {_toml(v)}")
        (d / META_FILE).write_text("\n".join(lines) + "\n", encoding="utf-8")
    return d


def _toml(v: object) -> str:
    if isinstance(v, list):
        return "[" + ", ".join(_toml(x) for x in v) + "]"
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int | float):
        return repr(v)
    return '"' + str(v).replace("\\", "\\\\").replace('"', '\\"') + '"'
