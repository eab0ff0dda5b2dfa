"""Reader of the ACFR car-park runs (``data/acfr-carpark-2001``): scans in the laser
frame and the ground-truth laser pose at every scan. This module does file I/O; the
geometry lives in :mod:`services.extractor.groundtruth`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import numpy.typing as npt

from services.extractor import groundtruth as gt

FloatArray = npt.NDArray[np.float64]

#: beams 0-6 see the vehicle (README); range codes >= 8000 cm are not ranges.
MASKED_BEAMS = 7
CODE_MIN_CM = 8000


@dataclass(frozen=True, slots=True)
class AcfrRun:
    """One run: ``ranges_m`` (K, 361) with NaN for invalid, ``angles_rad`` (361,) in the
    laser frame, ``t_s`` (K,) scan times from the first GPS fix, ``pose`` (K, 3) the
    GPS laser pose [x_east_m, y_north_m, phi_rad] at each scan, ``intensity`` (K, 361)."""

    ranges_m: FloatArray
    angles_rad: FloatArray
    t_s: FloatArray
    pose: FloatArray
    intensity: npt.NDArray[np.uint8]


def ranges_from_cm(range_cm: npt.NDArray[np.integer]) -> FloatArray:
    """Metres with NaN for codes (>= 8000 cm) and for the masked beams 0-6."""
    r: FloatArray = range_cm.astype(np.float64) / 100.0
    r[range_cm >= CODE_MIN_CM] = np.nan
    r[..., :MASKED_BEAMS] = np.nan
    return r


def bearings(n_beams: int = 361) -> FloatArray:
    """Beam j at j*pi/360 - pi/2 in the laser frame (x forward, y left)."""
    out: FloatArray = np.arange(n_beams, dtype=np.float64) * (math.pi / 360.0) - math.pi / 2.0
    return out


def load_run(data_dir: Path, run: int) -> AcfrRun:
    """Load run ``run`` (1 or 2) from ``data_dir``."""
    lz = np.load(data_dir / f"run{run}_laser.npz")
    gps = np.genfromtxt(data_dir / f"run{run}_gps.csv", delimiter=",", names=True)
    ute = np.genfromtxt(data_dir / f"run{run}_ute.csv", delimiter=",", names=True)
    t0 = float(gps["time_ms"][0])
    tg = (gps["time_ms"] - t0) / 1000.0
    tu = (ute["time_ms"] - t0) / 1000.0
    steer = np.interp(tg, tu, ute["steer_rad"])
    x, y = gps["x_east_m"].astype(np.float64), gps["y_north_m"].astype(np.float64)
    phi = gt.heading_from_track(tg, x, y, steer)
    ts = (lz["t_ms"].astype(np.float64) - t0) / 1000.0
    pose = gt.pose_at(ts, tg, x, y, phi)
    return AcfrRun(ranges_from_cm(lz["range_cm"]), bearings(lz["range_cm"].shape[1]), ts, pose, lz["intensity"])
