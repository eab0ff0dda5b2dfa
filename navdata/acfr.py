"""The one reader of a folder in the layout of ``data/acfr-carpark-2001`` (see its README).

Every consumer of the ACFR runs reads the files through here: :func:`load_run` (the
logged engineering values, for ``natnav eval``, the map builder and the extractor's
real-data evaluation) and :mod:`hw_sim.dataset` (the raw values, replayed as sensor
traffic) both use :func:`read_csv`, :func:`read_npz` and :func:`clock_zero_ms`.

All stamps become int nanoseconds on the run's logger clock, relative to the
earliest stamp of the run (laser, ute and GPS share one clock). The laser's layout
(status codes, beams that see the vehicle, bearings) comes from the vehicle profile's
``[laser]`` (:class:`protocol.vehicle.LaserConfig`; default the default profile, the
ACFR ute), not from numbers here.
"""

from __future__ import annotations

import math
import zipfile
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from protocol.errors import DataError
from protocol.vehicle import LaserConfig, VehicleProfile, default_profile

FloatArray = npt.NDArray[np.float64]

NS_PER_MS = 1_000_000

#: Columns and arrays :func:`load_run` needs.
UTE_COLUMNS = ("time_ms", "speed_mps", "steer_rad")
GPS_COLUMNS = ("time_ms", "x_east_m", "y_north_m", "sigma_lat_m", "sigma_lon_m")
LASER_ARRAYS = ("t_ms", "range_cm", "intensity", "angle_rad")


class AcfrDataError(DataError):
    """A dataset folder is missing a file, a column or an array."""


@dataclass(frozen=True)
class RunFiles:
    """Paths of one run's files: ``runN_ute.csv``, ``runN_laser.npz``, ``runN_gps.csv``."""

    ute: Path
    laser: Path
    gps: Path


def run_files(data_dir: str | Path, number: int) -> RunFiles:
    """Paths of run ``number`` in ``data_dir`` (not checked for existence)."""
    root = Path(data_dir)
    return RunFiles(root / f"run{number}_ute.csv", root / f"run{number}_laser.npz",
                    root / f"run{number}_gps.csv")


def run_numbers(data_dir: str | Path) -> list[int]:
    """Numbers of the runs in ``data_dir`` that have all three files, sorted."""
    root = Path(data_dir)
    out = []
    for p in root.glob("run*_ute.csv"):
        stem = p.name[len("run"):-len("_ute.csv")]
        if stem.isdigit():
            f = run_files(root, int(stem))
            if f.laser.is_file() and f.gps.is_file():
                out.append(int(stem))
    return sorted(out)


def read_csv(path: Path, columns: Sequence[str]) -> dict[str, FloatArray]:
    """Columns of a CSV file with a header row, each a float64 array (K,).

    Raises:
        AcfrDataError: the file or one of ``columns`` is missing.
    """
    _require(path)
    try:
        data: Any = np.genfromtxt(path, delimiter=",", names=True, dtype=np.float64)
    except (ValueError, OSError, UnicodeDecodeError) as exc:
        raise AcfrDataError(f"not a CSV log: {' '.join(str(exc).split())}", where=str(path)) \
            from None
    names = data.dtype.names or ()
    missing = [c for c in columns if c not in names]
    if missing:
        raise AcfrDataError(f"{path}: missing column(s) {', '.join(missing)}")
    return {c: np.atleast_1d(np.asarray(data[c], dtype=np.float64)) for c in columns}


def read_npz(path: Path, names: Sequence[str]) -> dict[str, np.ndarray]:
    """Arrays ``names`` of an ``.npz`` file, as stored (dtype and shape unchanged).

    Raises:
        AcfrDataError: the file or one of the arrays is missing.
    """
    _require(path)
    try:
        with np.load(path) as z:
            if any(n not in z for n in names):
                listed = " and ".join(names) if len(names) < 3 else ", ".join(names)
                raise AcfrDataError(f"{path}: needs arrays {listed}")
            return {n: np.asarray(z[n]) for n in names}
    except (ValueError, OSError, EOFError, zipfile.BadZipFile) as exc:
        if isinstance(exc, AcfrDataError):
            raise
        raise AcfrDataError(f"not an .npz laser log: {' '.join(str(exc).split())}",
                            where=str(path)) from None


def _require(path: Path) -> None:
    """A dataset file must exist (its folder named when the folder itself is missing)."""
    if path.is_file():
        return
    if not path.parent.is_dir():
        raise AcfrDataError("no such dataset folder", where=str(path.parent))
    raise AcfrDataError(f"missing dataset file {path}")


def check_runs(data_dir: str | Path, numbers: Sequence[int]) -> None:
    """Check that ``data_dir`` holds the files of every run in ``numbers`` (before any
    long work starts).

    Raises:
        AcfrDataError: the folder or a file is missing.
    """
    for n in numbers:
        files = run_files(data_dir, n)
        for path in (files.ute, files.laser, files.gps):
            _require(path)


def clock_zero_ms(*stamps_ms: np.ndarray) -> int:
    """The run's time zero (ms): the earliest first stamp of the given logs (one clock)."""
    return int(min(int(s[0]) for s in stamps_ms))


def ranges_from_cm(range_cm: npt.NDArray[np.integer] | FloatArray,
                   laser: LaserConfig | None = None) -> FloatArray:
    """Ranges (..., N) in metres, NaN for status codes (>= ``laser.range_code_min_cm``,
    the ute's 8000 cm) and the beams that see the vehicle (``laser.masked_beams``, the
    ute's 0-6). ``laser``: the vehicle profile's, default the default profile's."""
    la = laser if laser is not None else default_profile().laser
    cm = np.asarray(range_cm, dtype=np.float64)
    r: FloatArray = np.where(cm >= la.range_code_min_cm, np.nan, cm / 100.0)
    r[..., [b for b in la.masked_beams if b < r.shape[-1]]] = np.nan
    return r


def bearings(n_beams: int | None = None, laser: LaserConfig | None = None) -> FloatArray:
    """Beam j at ``angle_min_rad + j * angle_increment_rad`` in the laser frame (x forward,
    y left), (n_beams,) (default ``laser.beams``); ``laser`` as :func:`ranges_from_cm`.

    Computed from the beam index; :func:`load_run` uses the file's ``angle_rad`` instead
    (the two differ in the last bits).
    """
    la = laser if laser is not None else default_profile().laser
    n = la.beams if n_beams is None else n_beams
    out: FloatArray = la.angle_min_rad + np.arange(n, dtype=np.float64) * la.angle_increment_rad
    return out


@dataclass(frozen=True)
class UteLog:
    """40 Hz vehicle samples: stamp_ns (K,), speed_mps (K,) of the rear-left wheel,
    steer_rad (K,) positive left."""

    stamp_ns: np.ndarray
    speed_mps: np.ndarray
    steer_rad: np.ndarray


@dataclass(frozen=True)
class LaserLog:
    """Scans: stamp_ns (K,), range_m (K, 361) with NaN for codes / masked beams,
    intensity (K, 361), bearing_rad (361,) in the laser frame (CCW from forward)."""

    stamp_ns: np.ndarray
    range_m: np.ndarray
    intensity: np.ndarray
    bearing_rad: np.ndarray


@dataclass(frozen=True)
class GpsLog:
    """RTK fixes of the laser point: stamp_ns (K,), xy_m (K, 2) east/north,
    sigma_m (K,) horizontal std."""

    stamp_ns: np.ndarray
    xy_m: np.ndarray
    sigma_m: np.ndarray


@dataclass(frozen=True)
class AcfrRun:
    """One run: its number, ute, laser and GPS logs."""

    number: int
    ute: UteLog
    laser: LaserLog
    gps: GpsLog


def load_run(data_dir: Path, number: int, laser: LaserConfig | None = None) -> AcfrRun:
    """Load ``runN_ute.csv``, ``runN_laser.npz`` and ``runN_gps.csv`` from ``data_dir``;
    ranges decoded with ``laser`` (:func:`ranges_from_cm`).

    Raises:
        AcfrDataError: a file, a column or an array is missing.
    """
    files = run_files(data_dir, number)
    ute = read_csv(files.ute, UTE_COLUMNS)
    gps = read_csv(files.gps, GPS_COLUMNS)
    z = read_npz(files.laser, LASER_ARRAYS)
    t_laser = np.asarray(z["t_ms"], dtype=np.int64)
    intensity = np.asarray(z["intensity"], dtype=np.uint8)
    angle = np.asarray(z["angle_rad"], dtype=float)
    t_ute = ute["time_ms"].astype(np.int64)
    t_gps = gps["time_ms"].astype(np.int64)
    t0 = clock_zero_ms(t_ute, t_gps, t_laser)
    sigma = np.hypot(gps["sigma_lat_m"], gps["sigma_lon_m"]) / math.sqrt(2.0)
    return AcfrRun(
        number=number,
        ute=UteLog((t_ute - t0) * NS_PER_MS, ute["speed_mps"], ute["steer_rad"]),
        laser=LaserLog((t_laser - t0) * NS_PER_MS, ranges_from_cm(z["range_cm"], laser), intensity,
                       angle - math.pi / 2.0),
        gps=GpsLog(
            (t_gps - t0) * NS_PER_MS,
            np.stack([gps["x_east_m"], gps["y_north_m"]], axis=1).astype(float),
            np.asarray(sigma, dtype=float),
        ),
    )


def as_profile(run: AcfrRun, profile: VehicleProfile,
               logged_with: VehicleProfile | None = None) -> AcfrRun:
    """The run as a vehicle with ``profile`` reads it: the log's speed and steering were
    converted by ACFR with ``logged_with`` (default: the nominal profile
    ``protocol.vehicle.DEFAULT_PROFILE``); they are taken back to raw counts and through
    ``profile`` (a calibrated profile's wheel scale and steering polynomial), and the
    laser stamps get ``profile.laser.time_offset_s`` (onto the odometry's clock, as the
    gateway does) and the GPS stamps ``profile.gps.time_offset_s`` (onto it too: a map
    is built from fixes at scan stamps, a run scored against fixes at pose stamps). With
    the nominal profile the run is returned unchanged.
    """
    nominal = logged_with if logged_with is not None else default_profile()
    speed = np.asarray(run.ute.speed_mps, dtype=float)
    if profile.speed_mps_per_count != nominal.speed_mps_per_count:
        speed = speed * (profile.speed_mps_per_count / nominal.speed_mps_per_count)
    steer = np.asarray(run.ute.steer_rad, dtype=float)
    keys = ("steer_gain", "steer_centre_counts", "steer_rad_per_count", "steer_offset_rad",
            "steer_quadratic_per_rad", "steer_cubic_per_rad2")
    if any(getattr(profile, k) != getattr(nominal, k) for k in keys):
        steer = np.asarray(profile.steer_rad(nominal.steer_raw_from_rad(steer)), dtype=float)
    laser, gps = run.laser, run.gps
    if profile.laser.time_offset_ns:
        laser = LaserLog(laser.stamp_ns + profile.laser.time_offset_ns, laser.range_m,
                         laser.intensity, laser.bearing_rad)
    if profile.gps.time_offset_ns:
        gps = GpsLog(gps.stamp_ns + profile.gps.time_offset_ns, gps.xy_m, gps.sigma_m)
    return AcfrRun(run.number, UteLog(run.ute.stamp_ns, speed, steer), laser, gps)


def load_profiled_run(data_dir: Path, number: int, profile: VehicleProfile) -> AcfrRun:
    """Run ``number`` as the vehicle of ``profile`` reads it (:func:`as_profile` of
    :func:`load_run`): the one reader of every offline path that takes a profile (eval,
    cv, map build, relocalization, the live demo's references), so that each puts the
    laser and the GPS on the odometry's clock as the gateway puts the laser live."""
    return as_profile(load_run(data_dir, number, profile.laser), profile)
