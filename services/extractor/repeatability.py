"""Repeatability of landmarks on real data (pure).

Every landmark of every scan is projected into the world with the scan's ground-truth
laser pose. An observation made at time t counts as *re-observable* when, in some scan at
least ``min_dt_s`` later (a later pass, not the same drive-by), its world point is
within the field of view and range of the laser and that scan's beam towards it returns
a range within ``surface_tol_m`` of the expected one (the surface is seen again, not
occluded or out of view). It counts as *re-observed* when a landmark of such a later
scan lies within ``radius_m``. Repeatability = re-observed / re-observable.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from protocol.pose2d import to_local

FloatArray = npt.NDArray[np.float64]


@dataclass(frozen=True, slots=True)
class Repeatability:
    """Result: ``value`` = re-observed / re-observable (NaN if none re-observable)."""

    value: float
    n_observations: int
    n_reobservable: int
    n_reobserved: int


def repeatability(
    t_s: FloatArray,
    poses: FloatArray,
    ranges_m: FloatArray,
    angles_rad: FloatArray,
    landmarks_world: list[FloatArray],
    *,
    radius_m: float = 0.30,
    min_dt_s: float = 20.0,
    max_range_m: float = 30.0,
    surface_tol_m: float = 0.5,
) -> Repeatability:
    """See the module docstring. ``landmarks_world[k]`` (Lk, 2) are scan k's landmarks.

    t_s (K,), poses (K, 3), ranges_m (K, N) with NaN for no return, angles_rad (N,)
    evenly spaced.
    """
    k_scans = t_s.size
    obs_scan = np.concatenate([np.full(len(w), k) for k, w in enumerate(landmarks_world)]) if k_scans else np.zeros(0)
    obs = np.vstack([w.reshape(-1, 2) for w in landmarks_world]) if landmarks_world else np.zeros((0, 2))
    n_obs = obs.shape[0]
    if n_obs == 0:
        return Repeatability(math.nan, 0, 0, 0)
    a0 = float(angles_rad[0])
    da = float(angles_rad[1] - angles_rad[0])
    n_beams = angles_rad.size
    reobservable = np.zeros(n_obs, dtype=bool)
    reobserved = np.zeros(n_obs, dtype=bool)
    for k in range(k_scans):
        later = t_s[k] - t_s[obs_scan.astype(np.intp)] >= min_dt_s  # observations made >= min_dt before scan k
        if not later.any():
            continue
        idx = np.flatnonzero(later)
        p = obs[idx]
        local = to_local(poses[k], p)
        lx, ly = local[:, 0], local[:, 1]
        rng = np.hypot(lx, ly)
        beam = np.rint((np.arctan2(ly, lx) - a0) / da).astype(np.intp)
        inview = (beam >= 0) & (beam < n_beams) & (rng < max_range_m)
        bc = np.clip(beam, 0, n_beams - 1)
        with np.errstate(invalid="ignore"):
            seen = inview & (np.abs(ranges_m[k, bc] - rng) <= surface_tol_m)
        reobservable[idx[seen]] = True
        w = landmarks_world[k]
        if len(w) and seen.any():
            d2 = ((p[seen][:, None, :] - w[None, :, :]) ** 2).sum(axis=2)
            hit = d2.min(axis=1) <= radius_m**2
            reobserved[idx[seen][hit]] = True
    n_able = int(reobservable.sum())
    n_hit = int((reobserved & reobservable).sum())
    return Repeatability(n_hit / n_able if n_able else math.nan, n_obs, n_able, n_hit)
