"""Which provisional landmarks to offer to the map service, and when (pure: a backend's
landmarks and stamps in, :class:`~protocol.messages.LandmarkOffer` out).

A backend that builds landmarks past the map's edge exposes
``provisional() -> (MapView, sightings (N,), passes (N,))`` (world positions, marginal
covariances, its own stable ids, kinds). The node offers them on ``map_offer``: at most
every ``min_period_s``, only the landmarks whose sightings or passes changed since they
were last offered, and all of them once at shutdown. Offers are cumulative snapshots per
``(session, track_id)``, so a lost or repeated one does no harm.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from protocol.messages import LANDMARK_POINT, Header, LandmarkOffer

NS_PER_S = 1_000_000_000


class OfferTracker:
    """Remembers what was offered in one localizer session.

    Args:
        session: the session's name (one localizer run), e.g. ``f"{instance}-{start_ns}"``.
        source: the header's source; min_period_s: shortest interval between offers.
    """

    def __init__(self, session: str, source: str = "localizer", min_period_s: float = 1.0
                 ) -> None:
        self.session = session
        self.source = source
        self.min_period_ns = int(min_period_s * NS_PER_S)
        self._sent: dict[int, tuple[int, int]] = {}
        self._first: dict[int, int] = {}
        self._last: dict[int, int] = {}
        self._last_offer_ns: int | None = None
        self.offers = 0

    def due(self, backend: Any, stamp_ns: int, map_version: int, final: bool = False
            ) -> LandmarkOffer | None:
        """The offer to publish now (None: nothing new, too soon, or a backend without
        provisional landmarks). ``stamp_ns``: the latest estimate's stamp; ``final``: at
        shutdown, every landmark whatever the period."""
        provisional: Callable[[], Any] | None = getattr(backend, "provisional", None)
        if provisional is None:
            return None
        if (not final and self._last_offer_ns is not None
                and stamp_ns - self._last_offer_ns < self.min_period_ns):
            return None
        view, sightings, passes = provisional()
        ids = np.asarray(view.ids, dtype=np.int64)
        if len(ids) == 0:
            return None
        sightings = np.asarray(sightings, dtype=np.int64)
        passes = np.asarray(passes, dtype=np.int64)
        xy = np.asarray(view.xy_m, float)
        finite = np.isfinite(xy).all(axis=1)
        if view.cov_m2 is not None:
            finite &= np.isfinite(np.asarray(view.cov_m2, float)).all(axis=(1, 2))
        pick = []
        for k, i in enumerate(ids.tolist()):
            if not finite[k]:
                continue  # a diverged landmark is not offered
            now = (int(sightings[k]), int(passes[k]))
            self._first.setdefault(i, stamp_ns)
            if self._sent.get(i) != now:
                self._last[i] = stamp_ns
            if final or self._sent.get(i) != now:
                pick.append(k)
        if not pick:
            return None
        sel = np.array(pick, dtype=np.int64)
        cov = (np.tile(np.eye(2) * 1e-2, (len(sel), 1, 1)) if view.cov_m2 is None
               else np.asarray(view.cov_m2, dtype=float)[sel])
        kind = (np.full(len(sel), LANDMARK_POINT) if view.kind is None
                else np.asarray(view.kind)[sel])
        offer = LandmarkOffer(
            header=Header(stamp_ns=int(stamp_ns), seq=0, source=self.source),
            session=self.session, map_version=int(map_version),
            track_ids=ids[sel], x_m=np.asarray(view.xy_m, float)[sel, 0],
            y_m=np.asarray(view.xy_m, float)[sel, 1], cov_xy=cov,
            kind=np.clip(kind, 0, 255).astype(np.uint8),
            sightings=np.clip(sightings[sel], 0, 2**31 - 1).astype(np.int32),
            passes=np.clip(passes[sel], 0, 2**31 - 1).astype(np.int32),
            first_seen_ns=np.array([self._first[int(i)] for i in ids[sel]], dtype=np.uint64),
            last_seen_ns=np.array([self._last.get(int(i), stamp_ns) for i in ids[sel]],
                                  dtype=np.uint64))
        for k in pick:
            self._sent[int(ids[k])] = (int(sightings[k]), int(passes[k]))
        self._last_offer_ns = stamp_ns
        self.offers += 1
        return offer
