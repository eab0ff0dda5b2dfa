"""Reader of a folder in the layout of ``data/acfr-carpark-2001`` (see its README).

All stamps become int nanoseconds on the run's logger clock, relative to the
earliest stamp of the run (laser, ute and GPS share one clock).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

#: Range codes >= this are not ranges (README: 8183..8191, 8191 = no return).
RANGE_CODE_MIN_CM = 8000
#: Beams 0..6 see the vehicle itself (README): masked.
SELF_BEAMS = 7
NS_PER_MS = 1_000_000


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


def _csv(path: Path) -> np.ndarray:
    return np.genfromtxt(path, delimiter=",", names=True)


def load_run(data_dir: Path, number: int) -> AcfrRun:
    """Load ``runN_ute.csv``, ``runN_laser.npz`` and ``runN_gps.csv`` from ``data_dir``."""
    ute = _csv(data_dir / f"run{number}_ute.csv")
    gps = _csv(data_dir / f"run{number}_gps.csv")
    with np.load(data_dir / f"run{number}_laser.npz") as z:
        t_laser = np.asarray(z["t_ms"], dtype=np.int64)
        range_cm = np.asarray(z["range_cm"], dtype=float)
        intensity = np.asarray(z["intensity"], dtype=np.uint8)
        angle = np.asarray(z["angle_rad"], dtype=float)
    t_ute = ute["time_ms"].astype(np.int64)
    t_gps = gps["time_ms"].astype(np.int64)
    t0 = int(min(t_ute[0], t_gps[0], t_laser[0]))
    range_m = np.where(range_cm >= RANGE_CODE_MIN_CM, np.nan, range_cm / 100.0)
    range_m[:, :SELF_BEAMS] = np.nan
    sigma = np.hypot(gps["sigma_lat_m"], gps["sigma_lon_m"]) / math.sqrt(2.0)
    return AcfrRun(
        number=number,
        ute=UteLog(
            (t_ute - t0) * NS_PER_MS,
            np.asarray(ute["speed_mps"], dtype=float),
            np.asarray(ute["steer_rad"], dtype=float),
        ),
        laser=LaserLog((t_laser - t0) * NS_PER_MS, range_m, intensity, angle - math.pi / 2.0),
        gps=GpsLog(
            (t_gps - t0) * NS_PER_MS,
            np.stack([gps["x_east_m"], gps["y_north_m"]], axis=1).astype(float),
            np.asarray(sigma, dtype=float),
        ),
    )
