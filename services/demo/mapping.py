"""The map of the mapping run: landmarks seen at ground-truth poses, clustered, stored.

As the paper built its map from DGPS-located extractions: each landmark message of
the mapping run is paired with the ground truth of the laser point at the scan's
stamp (interpolated, same host clock), then :func:`services.mapper.build.build_map`
clusters the sightings and the map is written to an SQLite store that the map
service serves.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from protocol.messages import Landmarks
from services.mapper.build import BuildParams, PosedScan, build_map
from services.mapper.store import Landmarks as MapLandmarks
from services.mapper.store import MapStore
from services.scoring.metrics import Truth

#: Scans farther than this from any truth sample in time are not used, s.
MAX_TRUTH_GAP_S = 0.5


def truth_at(truth: Truth, stamp_ns: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Laser poses (Q, 3) at ``stamp_ns`` (Q,) by linear interpolation of the truth, and
    a (Q,) mask of the stamps inside the truth's span with a sample within
    :data:`MAX_TRUTH_GAP_S`. Where the truth has no heading, it is the track angle."""
    q = np.asarray(stamp_ns, dtype=np.float64)
    out = np.full((len(q), 3), np.nan)
    if len(truth) < 2:
        return out, np.zeros(len(q), dtype=bool)
    t = truth.stamp_ns.astype(np.float64)
    inside = (q >= t[0]) & (q <= t[-1])
    j = np.clip(np.searchsorted(t, q), 1, len(t) - 1)
    near = np.minimum(np.abs(q - t[j - 1]), np.abs(t[j] - q)) <= MAX_TRUTH_GAP_S * 1e9
    ok = inside & near
    out[:, 0] = np.interp(q, t, truth.xy_m[:, 0])
    out[:, 1] = np.interp(q, t, truth.xy_m[:, 1])
    phi = truth.phi_rad
    if np.isfinite(phi).sum() >= 2:
        good = np.isfinite(phi)
        out[:, 2] = np.interp(q, t[good], np.unwrap(phi[good]))
    else:
        d = np.gradient(truth.xy_m, t, axis=0)
        out[:, 2] = np.interp(q, t, np.unwrap(np.arctan2(d[:, 1], d[:, 0])))
    return out, ok


def posed_scans(landmarks: Sequence[Landmarks], truth: Truth) -> list[PosedScan]:
    """One :class:`PosedScan` per landmark message inside the truth's span."""
    if not landmarks:
        return []
    stamps = np.array([m.header.stamp_ns for m in landmarks], dtype=np.int64)
    poses, ok = truth_at(truth, stamps)
    return [
        PosedScan(int(stamps[i]), poses[i], np.asarray(m.range_m, dtype=float),
                  np.asarray(m.bearing_rad, dtype=float), np.asarray(m.kind, dtype=np.int64))
        for i, m in enumerate(landmarks) if ok[i]
    ]


def build_and_store(scans: Sequence[PosedScan], path: Path, meta: dict[str, object],
                    params: BuildParams | None = None) -> MapLandmarks:
    """Build the map from ``scans`` and write it to a fresh SQLite file at ``path``.

    Returns:
        the landmarks written.
    """
    lms = build_map(scans, params)
    if path.exists():
        path.unlink()
    path.parent.mkdir(parents=True, exist_ok=True)
    with MapStore(path) as store:
        store.upsert(lms)
        for k, v in meta.items():
            store.set_meta(k, v if isinstance(v, str) else json.dumps(v))
    return lms
