"""The demo's score table (pure), built on the recorder's shared metrics.

:mod:`services.recorder.metrics` aligns the estimate with the ground truth (estimate
interpolated at the truth stamps inside its span) and computes errors, 2-sigma shares
and NEES. This module adds what the demo reports on top: the peak heading error, the
worst-axis 2-sigma share, landmarks matched per scan and the end-to-end latency
(gateway receipt of a scan to receipt of the pose it produced, same host clock).

- ``within_2sigma``: the share of truth samples with ``|e_i| <= 2 sqrt(P_ii)`` on the
  WORST of the axes x, y, phi (a consistent filter is near 95.4 % on each axis);
- ``nees_mean``: mean 3-dof NEES ``e^T P^-1 e`` (3 when consistent; the 2-dof position
  NEES where the truth has no heading, e.g. RTK GPS);
- ``matched_per_scan``: landmarks matched summed over updates / scans given to the
  localizer;
- ``nis_mean_per_dof``: the localizer node publishes in ``Pose.nis`` the MEAN of the
  per-landmark NIS of a scan's sequential updates (2 dof each), so this is
  ``mean(Pose.nis) / 2`` over the updates (1 when consistent).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from services.recorder.metrics import Errors, Track, Truth, align, summarize


@dataclass(frozen=True)
class Score:
    """The demo's table; NaN where nothing was scored.

    Attributes:
        peak_pos_m, rms_pos_m: position error, m. peak_heading_deg, rms_heading_deg: deg.
        within_2sigma: worst-axis share within 2 sigma; within_2sigma_axes per axis.
        nees_mean: mean NEES (3 dof, or 2 dof without truth heading); nees_dof: which.
        nis_mean_per_dof: mean NIS per degree of freedom (1 when consistent).
        matched_per_scan: landmarks matched per scan.
        latency_ms: ``p50``, ``p99``, ``max`` and ``n`` of the scan-to-pose latency, ms.
        truth_samples: truth samples scored. updates: landmark updates. scans: scans.
        status_s: seconds spent per localizer status.
    """

    peak_pos_m: float
    rms_pos_m: float
    peak_heading_deg: float
    rms_heading_deg: float
    within_2sigma: float
    within_2sigma_axes: dict[str, float]
    nees_mean: float
    nees_dof: int
    nis_mean_per_dof: float
    matched_per_scan: float
    latency_ms: dict[str, float]
    truth_samples: int
    updates: int
    scans: int
    status_s: dict[str, float] = field(default_factory=dict)

    def to_json(self) -> dict[str, Any]:
        """A JSON-ready dict (non-finite floats become None)."""
        def clean(v: Any) -> Any:
            if isinstance(v, dict):
                return {k: clean(x) for k, x in v.items()}
            if isinstance(v, float) and not math.isfinite(v):
                return None
            return v
        return {k: clean(v) for k, v in self.__dict__.items()}


def latency_percentiles_ms(latency_ns: np.ndarray) -> dict[str, float]:
    """``{"p50", "p99", "max", "n"}`` of the non-negative latencies (ns in, ms out)."""
    lat = np.asarray(latency_ns, dtype=np.float64)
    lat = lat[lat >= 0] / 1e6
    if lat.size == 0:
        return {"p50": math.nan, "p99": math.nan, "max": math.nan, "n": 0}
    return {"p50": float(np.percentile(lat, 50)), "p99": float(np.percentile(lat, 99)),
            "max": float(lat.max()), "n": int(lat.size)}


def _nis_per_dof(track: Track) -> float:
    if not len(track):
        return math.nan
    upd = track.updated & np.isfinite(track.nis) & (track.matched > 0)
    return float(np.mean(track.nis[upd]) / 2.0) if upd.any() else math.nan


def score(track: Track, truth: Truth, *, latency_ns: np.ndarray, scans: int) -> tuple[Score, Errors]:
    """Score a localization run.

    Args:
        track: the localizer's poses (K).
        truth: ground truth of the laser point (N).
        latency_ns: (U,) scan-to-pose latencies of the updated poses, ns (-1 = unknown).
        scans: scans (landmark messages) the localizer was given.

    Returns:
        the score and the aligned errors (for the figures).
    """
    errors = align(track, truth)
    m = summarize(track, errors).values
    pos = np.hypot(errors.err[:, 0], errors.err[:, 1])
    hdg = np.degrees(np.abs(errors.err[:, 2]))
    hdg = hdg[np.isfinite(hdg)]
    axes = {a: m[f"within_2sigma_{a}"] for a in ("x", "y", "phi")}
    finite = [v for v in axes.values() if math.isfinite(v)]
    has_pose_nees = math.isfinite(m["mean_nees_pose"])
    upd = track.updated if len(track) else np.zeros(0, bool)
    matched_total = float(track.matched[upd].sum()) if len(track) else 0.0
    status_s = {s: round(m.get(f"{s}_s", 0.0), 3) for s in ("tracking", "dead_reckoning", "lost")}
    s = Score(
        peak_pos_m=float(pos.max()) if pos.size else math.nan,
        rms_pos_m=m["rms_pos_m"],
        peak_heading_deg=float(hdg.max()) if hdg.size else math.nan,
        rms_heading_deg=m["rms_heading_deg"],
        within_2sigma=min(finite) if finite else math.nan,
        within_2sigma_axes=axes,
        nees_mean=m["mean_nees_pose"] if has_pose_nees else m["mean_nees_pos"],
        nees_dof=3 if has_pose_nees else 2,
        nis_mean_per_dof=_nis_per_dof(track),
        matched_per_scan=matched_total / scans if scans > 0 else math.nan,
        latency_ms=latency_percentiles_ms(latency_ns),
        truth_samples=len(errors),
        updates=int(upd.sum()),
        scans=int(scans),
        status_s=status_s,
    )
    return s, errors


def format_table(s: Score, title: str = "natnav demo") -> str:
    """The end-of-run table as text (one metric per line)."""
    def f(v: float, fmt: str) -> str:
        return format(v, fmt) if math.isfinite(v) else "n/a"
    lat = s.latency_ms
    rows = [
        ("peak position error", f"{f(s.peak_pos_m * 100, '.1f')} cm"),
        ("RMS position error", f"{f(s.rms_pos_m * 100, '.1f')} cm"),
        ("peak heading error", f"{f(s.peak_heading_deg, '.2f')} deg"),
        ("RMS heading error", f"{f(s.rms_heading_deg, '.2f')} deg"),
        ("within 2 sigma (worst axis)", f"{f(s.within_2sigma * 100, '.1f')} %  ("
         + ", ".join(f"{k} {f(v * 100, '.1f')}" for k, v in s.within_2sigma_axes.items()) + ")"),
        (f"mean NEES ({s.nees_dof} dof, ideal {s.nees_dof})", f(s.nees_mean, ".2f")),
        ("mean NIS per dof (ideal 1)", f(s.nis_mean_per_dof, ".2f")),
        ("landmarks matched per scan", f(s.matched_per_scan, ".2f")),
        ("latency scan->pose p50", f"{f(lat['p50'], '.2f')} ms"),
        ("latency scan->pose p99", f"{f(lat['p99'], '.2f')} ms"),
        ("truth samples / updates / scans", f"{s.truth_samples} / {s.updates} / {s.scans}"),
        ("time per status", ", ".join(f"{k} {v:.1f} s" for k, v in s.status_s.items())),
    ]
    width = max(len(r[0]) for r in rows)
    line = "-" * (width + 32)
    return "\n".join([title, line, *[f"{k:<{width}}  {v}" for k, v in rows], line])
