"""Provisional landmarks offered by localizers, kept once seen on enough passes (pure:
a store and a message in, a decision out).

A localizer running map-aided SLAM past the map's edge offers its new landmarks
(:class:`~protocol.messages.LandmarkOffer`, cumulative per ``(session, track_id)``). Each
offered landmark is, in order:

1. the same track as before in that session: its session estimate is replaced;
2. a confirmed map landmark (within ``match_radius_m`` and the 2-dof 99 % gate): only
   remembered (the map's own estimate is better than a SLAM one);
3. a provisional landmark of another session (same test): this session's estimate is
   added to it;
4. else a new provisional landmark.

A provisional landmark's position is the fusion of its sessions' estimates
(:func:`services.mapper.merge.fuse`); its passes are the sum over sessions of each
session's latest ``passes``. At ``promote_passes`` it becomes confirmed: a new map version,
served (and published on ``map_update``) from then on, to this run and the next ones.
Until then nothing served changes and the version stays.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from protocol.messages import LandmarkOffer
from services.mapper.existence import ExistParams, exist_over_runs
from services.mapper.merge import CHI2_2DOF_99, fuse
from services.mapper.store import CONFIRMED, PROVISIONAL, HistoryRow, Landmarks, MapStore, RunRecord
from services.runtime.params import param


@dataclass(frozen=True)
class OfferParams:
    """How the map service treats offered landmarks."""

    promote_passes: int = param(2, "", "an offered landmark is kept (served) once seen on this "
                                "many passes, summed over localizer sessions", ge=1)
    match_radius_m: float = param(0.6, "m", "an offered landmark this close to a map or "
                                  "provisional landmark (and inside the 99 % gate) is that one",
                                  gt=0.0)


@dataclass(frozen=True)
class OfferResult:
    """What one offer did: landmarks ``new`` provisional, ``updated`` provisional, ``known``
    (map landmarks), ``promoted`` ids, and the map ``version`` after it."""

    new: int
    updated: int
    known: int
    promoted: list[int]
    version: int


def _match(lms: Landmarks, xy: np.ndarray, cov: np.ndarray, kind: int, radius_m: float) -> int:
    """Index of the nearest landmark of ``kind`` within the radius and the gate, or -1."""
    if len(lms) == 0:
        return -1
    d = np.hypot(lms.xy_m[:, 0] - xy[0], lms.xy_m[:, 1] - xy[1])
    best, best_d = -1, math.inf
    for k in np.flatnonzero((d <= radius_m) & (lms.kind == kind)):
        r = lms.xy_m[k] - xy
        m2 = float(r @ np.linalg.solve(lms.cov_m2[k] + cov, r))
        if m2 <= CHI2_2DOF_99 and d[k] < best_d:
            best, best_d = int(k), float(d[k])
    return best


def apply_offer(store: MapStore, offer: LandmarkOffer, params: OfferParams | None = None,
                exist: ExistParams | None = None) -> OfferResult:
    """Apply one offer to a writable schema-2 ``store`` (one transaction)."""
    p = params or OfferParams()
    ex = exist or ExistParams()
    seen_llr = math.log(ex.max_detect / ex.false_alarm)
    confirmed = store.all()
    prov = store.all(provisional=True)
    known_tracks = store.offers(offer.session)
    run_id = store.session_run_id(offer.session)
    new_runs: list[tuple[RunRecord, bytes | None]] = []
    if run_id is None:
        run_id = store.next_run_id()
        new_runs.append((RunRecord(run_id, offer.session, "offer", 0, np.zeros(2),
                                   np.zeros((2, 2)), 0, 0), None))
    next_id = store.max_id() + 1
    rows: list[HistoryRow] = []
    offers: list[tuple[str, int, int, int, int, int, int]] = []
    new_lms: list[Landmarks] = []
    touched: set[int] = set()
    n_new = n_upd = n_known = 0
    for i in range(len(offer)):
        xy = np.array([offer.x_m[i], offer.y_m[i]], dtype=float)
        cov = np.asarray(offer.cov_xy[i], dtype=float)
        kind, tid = int(offer.kind[i]), int(offer.track_ids[i])
        passes, sightings = int(offer.passes[i]), int(offer.sightings[i])
        if not (np.isfinite(xy).all() and np.isfinite(cov).all()) or cov[0, 0] <= 0 or \
                np.linalg.det(cov) <= 0:
            continue  # a bad row (not positive definite) is not kept
        lid = known_tracks.get((offer.session, tid), (-1, 0))[0]
        if lid < 0:
            k = _match(confirmed, xy, cov, kind, p.match_radius_m)
            if k >= 0:
                lid = int(confirmed.ids[k])
        if lid >= 0 and lid in set(confirmed.ids.tolist()):
            n_known += 1
        else:
            if lid < 0:
                k = _match(prov, xy, cov, kind, p.match_radius_m)
                lid = int(prov.ids[k]) if k >= 0 else -1
            if lid < 0:
                lid = next_id
                next_id += 1
                new_lms.append(Landmarks.make(xy[None], cov[None], np.array([kind]),
                                              np.array([sightings]),
                                              np.array([int(offer.last_seen_ns[i])]),
                                              ids=np.array([lid]),
                                              status=np.array([PROVISIONAL]),
                                              runs=np.array([0])))
                n_new += 1
            else:
                n_upd += 1
            rows.append(HistoryRow(lid, run_id, 0, xy, cov, sightings, 0, sightings, passes,
                                   passes, passes * seen_llr))
            touched.add(lid)
        offers.append((offer.session, tid, lid, passes, sightings, int(offer.map_version),
                       int(offer.last_seen_ns[i])))
    # recompute the touched provisional landmarks from all their sessions
    pool = Landmarks.concat([prov, *new_lms])
    changed: list[Landmarks] = []
    promoted: list[int] = []
    for lid in sorted(touched):
        k = int(np.flatnonzero(pool.ids == lid)[0])
        hist = {r.run_id: r for r in store.history(lid)}
        for r in rows:
            if r.landmark_id == lid:
                hist[r.run_id] = r
        hs = list(hist.values())
        xy, cov = fuse(hs)
        total_passes = sum(r.passes_seen for r in hs)
        status = CONFIRMED if total_passes >= p.promote_passes else PROVISIONAL
        if status == CONFIRMED:
            promoted.append(lid)
        changed.append(pool.take(np.array([k])).replace(
            xy_m=xy[None], cov_m2=cov[None],
            sightings=np.array([sum(r.sightings for r in hs)]),
            seen=np.array([sum(r.seen for r in hs)]),
            passes_in_view=np.array([total_passes]), passes_seen=np.array([total_passes]),
            exist_prob=np.array([exist_over_runs(
                [r.llr for r in sorted(hs, key=lambda r: r.run_id)], ex)]),
            status=np.array([status]), runs=np.array([len(hs)]),
            last_seen_ns=np.array([max(int(pool.last_seen_ns[k]),
                                       max(o[6] for o in offers if o[2] == lid))])))
    lms = Landmarks.concat(changed)
    version = store.commit(lms, new_runs, rows, bump=bool(promoted), offers=offers)
    return OfferResult(n_new, n_upd, n_known, promoted, version)
