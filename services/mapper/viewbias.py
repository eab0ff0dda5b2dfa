"""Do the landmarks move with the viewpoint? Cross-view consistency of located runs (pure).

A landmark seen from many poses of runs located by RTK GPS should land in one place. If
the laser's range scale or bearing zero disagrees with the pose frame (or the extractor's
point sits off the object's centre along the ray), its sightings move with the view, by
a rule common to every landmark: with ``u`` the unit ray from the laser to the sighting,
``n`` its left normal and ``r`` the range,

    sighting = c_L + (along_m + along_per_m r) u + (across_m + across_per_m r) n

(``c_L`` per landmark). ``along_per_m`` is a range scale error (+0.01 = ranges 1 % long),
``across_per_m`` a bearing offset in rad (+ = sightings turned counter-clockwise about
the laser). A map fused from runs that saw a landmark from other lanes and ranges is then
a mixture of differently displaced points, and a map from more data can be worse for a
run whose views match one of them: the failure of "more data never worse".

The test (:func:`cross_run`) is out of sample: the rule and the centres are fitted on one
run's sightings and predict another run's; the sightings of one pass are correlated, so
only a prediction across runs says the rule is real. ``natnav map view-bias`` prints it;
docs/maps.md has the ACFR numbers.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from protocol.pose2d import polar_to_world
from services.mapper.build import PosedScan
from services.mapper.store import Landmarks

#: The rule's terms (see the module doc), in order.
TERMS = ("along_m", "along_per_m", "across_m", "across_per_m")
#: The models ``natnav map view-bias`` compares: name -> terms.
MODELS: dict[str, tuple[str, ...]] = {
    "centre only": (),
    "range scale": ("along_per_m",),
    "scale + bearing": ("along_per_m", "across_per_m"),
    "all four": TERMS,
}


@dataclass(frozen=True)
class Sightings:
    """Located sightings associated with landmarks.

    Attributes:
        run: (N,) index of the run in the list given; landmark: (N,) index into the
        landmarks; xy_m: (N, 2) world position; ray_rad: (N,) world direction of the
        ray from the laser; range_m: (N,).
    """

    run: np.ndarray
    landmark: np.ndarray
    xy_m: np.ndarray
    ray_rad: np.ndarray
    range_m: np.ndarray

    def __len__(self) -> int:
        return int(self.run.shape[0])

    def basis(self, term: str) -> np.ndarray:
        """(N, 2) the displacement of each sighting per unit of ``term``."""
        u = np.column_stack([np.cos(self.ray_rad), np.sin(self.ray_rad)])
        n = np.column_stack([-u[:, 1], u[:, 0]])
        r = self.range_m[:, None]
        return {"along_m": u, "along_per_m": u * r, "across_m": n,
                "across_per_m": n * r}[term]


def sightings(runs: Sequence[Sequence[PosedScan]], lms: Landmarks,
              radius_m: float = 0.6) -> Sightings:
    """Every observation of the runs' scans within ``radius_m`` of a landmark (the
    nearest), at the scans' poses."""
    tree = cKDTree(lms.xy_m) if len(lms) else None
    cols: list[list[np.ndarray]] = [[], [], [], [], []]
    for i, scans in enumerate(runs):
        for s in scans:
            if tree is None or not len(s.range_m):
                continue
            w = polar_to_world(s.pose, s.range_m, s.bearing_rad)
            d, j = tree.query(w, distance_upper_bound=radius_m)
            ok = np.isfinite(d)
            if not ok.any():
                continue
            cols[0].append(np.full(int(ok.sum()), i))
            cols[1].append(j[ok])
            cols[2].append(w[ok])
            cols[3].append(float(s.pose[2]) + np.asarray(s.bearing_rad, dtype=float)[ok])
            cols[4].append(np.asarray(s.range_m, dtype=float)[ok])
    if not cols[0]:
        z = np.zeros(0)
        return Sightings(z.astype(np.int64), z.astype(np.int64), np.zeros((0, 2)), z, z)
    return Sightings(np.concatenate(cols[0]).astype(np.int64),
                     np.concatenate(cols[1]).astype(np.int64), np.vstack(cols[2]),
                     np.concatenate(cols[3]), np.concatenate(cols[4]))


@dataclass(frozen=True)
class ViewFit:
    """The rule fitted on some sightings: ``coef`` per term (m, or per m), and each
    landmark's centre ``centres[landmark]`` (2,)."""

    coef: dict[str, float]
    centres: dict[int, np.ndarray]

    def predict(self, s: Sightings, mask: np.ndarray) -> np.ndarray:
        """(M, 2) where the rule puts the sightings ``mask`` (their landmarks must have
        a centre)."""
        out = np.array([self.centres[int(k)] for k in s.landmark[mask]]).reshape(-1, 2)
        for t, v in self.coef.items():
            out = out + v * s.basis(t)[mask]
        return out


def _demeaned(values: np.ndarray, groups: np.ndarray) -> np.ndarray:
    """(M, 2) values minus their group's mean."""
    out = values.astype(float).copy()
    for g in np.unique(groups):
        k = groups == g
        out[k] -= out[k].mean(axis=0)
    return out


def fit(s: Sightings, mask: np.ndarray, terms: Sequence[str]) -> ViewFit:
    """Least squares of the rule with a free centre per landmark (fixed effects: the
    terms are fitted on the sightings' deviations from their landmark's mean)."""
    lm = s.landmark[mask]
    xy = s.xy_m[mask]
    coef: dict[str, float] = {}
    if terms:
        y = _demeaned(xy, lm).reshape(-1)
        x = np.column_stack([_demeaned(s.basis(t)[mask], lm).reshape(-1) for t in terms])
        sol = np.linalg.lstsq(x, y, rcond=None)[0]
        coef = {t: float(v) for t, v in zip(terms, sol, strict=True)}
    moved = xy.copy()
    for t, v in coef.items():
        moved -= v * s.basis(t)[mask]
    centres = {int(g): moved[lm == g].mean(axis=0) for g in np.unique(lm)}
    return ViewFit(coef, centres)


@dataclass(frozen=True)
class CrossRun:
    """One model tested across runs.

    Attributes:
        terms: the model's terms. landmarks: landmarks seen often enough in every run.
        mse_m2: mean squared distance of each run's sightings from the prediction
            fitted on another run (every ordered pair of runs, pooled), m^2.
        coef: per run, the terms fitted on that run alone.
    """

    terms: tuple[str, ...]
    landmarks: int
    mse_m2: float
    coef: list[dict[str, float]]


def cross_run(s: Sightings, terms: Sequence[str], min_per_run: int = 8) -> CrossRun:
    """Fit the rule on each run and predict every other run's sightings of the landmarks
    each run saw at least ``min_per_run`` times.

    Raises:
        ValueError: fewer than two runs, or no landmark seen often enough in all of them.
    """
    runs = np.unique(s.run)
    if len(runs) < 2:
        raise ValueError("the cross-run test needs sightings from two runs or more")
    common = None
    for r in runs:
        ids, counts = np.unique(s.landmark[s.run == r], return_counts=True)
        often = set(ids[counts >= min_per_run].tolist())
        common = often if common is None else common & often
    if not common:
        raise ValueError(f"no landmark is seen {min_per_run} times or more in every run")
    keep = np.isin(s.landmark, sorted(common))
    fits = {int(r): fit(s, keep & (s.run == r), terms) for r in runs}
    sq, n = 0.0, 0
    for a in runs:
        for b in runs:
            if a == b:
                continue
            mb = keep & (s.run == b)
            d = s.xy_m[mb] - fits[int(a)].predict(s, mb)
            sq += float((d * d).sum())
            n += int(mb.sum())
    return CrossRun(tuple(terms), len(common), sq / n, [fits[int(r)].coef for r in runs])
