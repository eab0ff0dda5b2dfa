"""Dataset source: the ACFR car-park logs as a :class:`~hw_sim.sim.Run`.

Any folder in the layout of ``data/acfr-carpark-2001/`` works: ``runN_ute.csv``
(40 Hz raw counts), ``runN_laser.npz`` (raw LMS words) and ``runN_gps.csv`` (RTK fixes),
optionally ``survey_points.csv``. The logged raw values are carried unchanged: each ute
sample becomes a ``WheelEncoder`` frame (``counts_raw`` as the 16-bit tick counter,
``speed_raw``) and a ``SteeringLvdt`` frame (``steer_raw``), each logged scan's words
become one LMS telegram at its logged time, and each GPS fix a ground-truth message.
All times are relative to the earliest stamp of the three logs (one logger clock).
Truth fields a log does not have (true pose, true speed) are NaN.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from hw_sim.errors import DatasetError
from hw_sim.sensors import steer_from_counts, words_to_ranges
from hw_sim.sim import Run
from navdata.acfr import AcfrDataError, clock_zero_ms, read_csv, read_npz, run_files
from protocol.can import CanPacker
from protocol.vehicle import DEFAULT_PROFILE, load_profile

_UTE_COLUMNS = ("time_ms", "counts_raw", "steer_raw", "speed_raw")
_GPS_COLUMNS = ("time_ms", "x_east_m", "y_north_m", "sigma_lat_m", "sigma_lon_m")
_SURVEY_COLUMNS = ("x_east_m_median", "y_north_m_median")


def load_dataset(folder: str | Path, run: int, profile: str = DEFAULT_PROFILE) -> Run:
    """Read run ``run`` of a dataset folder into a :class:`Run` (files read by
    :mod:`navdata.acfr`, the one reader of the layout).

    Raises:
        DatasetError: a file or a column is missing, or the laser file is malformed.
    """
    root = Path(folder)
    files = run_files(root, run)
    try:
        ute = read_csv(files.ute, _UTE_COLUMNS)
        gps = read_csv(files.gps, _GPS_COLUMNS)
        z = read_npz(files.laser, ("t_ms", "raw"))
    except AcfrDataError as exc:
        raise DatasetError(str(exc)) from exc
    laser_path = files.laser
    scan_t_ms = z["t_ms"].astype(np.int64)
    words = z["raw"].astype(np.uint16)
    if words.ndim != 2 or len(words) != len(scan_t_ms):
        raise DatasetError(f"{laser_path}: raw must be (K, N) with K = len(t_ms)")
    prof = load_profile(profile)

    ute_t_ms = ute["time_ms"].astype(np.int64)
    gps_t_ms = gps["time_ms"].astype(np.int64)
    t0 = clock_zero_ms(ute_t_ms, scan_t_ms, gps_t_ms)
    counts = ute["counts_raw"].astype(np.int64)
    speed_raw = ute["speed_raw"].astype(np.int64)
    steer_raw = ute["steer_raw"].astype(np.int64)

    packer = CanPacker()
    m = len(ute_t_ms)
    can_id = np.zeros(2 * m, dtype=np.int64)
    can_data = np.zeros((2 * m, 8), dtype=np.uint8)
    for k in range(m):
        fid, data = packer.encode_wheel_encoder(int(counts[k]), int(speed_raw[k]))
        can_id[2 * k], can_data[2 * k] = fid, np.frombuffer(data, np.uint8)
        fid, data = packer.encode_steering(int(steer_raw[k]))
        can_id[2 * k + 1], can_data[2 * k + 1] = fid, np.frombuffer(data, np.uint8)

    ranges, intensity = words_to_ranges(words)
    k_scans, n_beams = words.shape
    period_ms = float(np.median(np.diff(scan_t_ms))) if k_scans > 1 else 200.0
    nan3 = np.full((k_scans, 3), np.nan)
    survey = root / "survey_points.csv"
    poles = np.zeros((0, 2))
    if survey.is_file():
        try:
            s = read_csv(survey, _SURVEY_COLUMNS)
        except AcfrDataError as exc:
            raise DatasetError(str(exc)) from exc
        poles = np.column_stack([s["x_east_m_median"], s["y_north_m_median"]])
    return Run(
        name=f"{root.name}/run{run}",
        seed=0,
        scan_rate_hz=1000.0 / period_ms,
        angles_rad=prof.laser.angle_min_rad + prof.laser.angle_increment_rad * np.arange(n_beams),
        scan_t_s=(scan_t_ms - t0) / 1000.0,
        ranges_m=ranges,
        intensity=intensity,
        range_words=words,
        true_ranges_m=np.full(words.shape, np.nan, dtype=np.float32),
        scan_pose=nan3,
        odom_t_s=(ute_t_ms - t0) / 1000.0,
        odom_wheel_speed_mps=speed_raw * prof.speed_mps_per_count,
        odom_steer_rad=steer_from_counts(steer_raw, prof),
        encoder_ticks=counts,
        speed_raw_counts=speed_raw,
        steer_raw_counts=steer_raw,
        true_speed_mps=np.full(m, np.nan),
        true_steer_rad=np.full(m, np.nan),
        odom_pose=np.full((m, 3), np.nan),
        can_t_ns=np.repeat((ute_t_ms - t0) * 1_000_000, 2),
        can_id=can_id,
        can_data=can_data,
        gps_t_s=(gps_t_ms - t0) / 1000.0,
        gps_xy_m=np.column_stack([gps["x_east_m"], gps["y_north_m"]]),
        gps_phi_rad=np.full(len(gps_t_ms), np.nan),
        gps_sigma_m=np.maximum(gps["sigma_lat_m"], gps["sigma_lon_m"]),
        gps_true=np.full((len(gps_t_ms), 3), np.nan),
        corners_xy=np.zeros((0, 2)),
        poles_xy=poles,
    )
