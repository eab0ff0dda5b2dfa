"""The localizer's offers of provisional landmarks, and the map service keeping them."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from protocol.messages import LandmarkOffer, decode, encode
from services.localizer.core import LocalizerConfig
from services.localizer.mapview import MapView
from services.localizer.node import LocalizerApp
from services.localizer.offering import OfferTracker
from services.mapper.node import MapService
from services.mapper.store import Landmarks, MapStore

S = 1_000_000_000


class FakeBackend:
    """A backend with provisional landmarks (as map-aided SLAM's ``provisional()``)."""

    def __init__(self) -> None:
        self.xy = np.array([[30.0, 5.0], [32.0, -4.0]])
        self.sightings = np.array([4, 2])
        self.passes = np.array([1, 1])

    def provisional(self) -> tuple[MapView, np.ndarray, np.ndarray]:
        view = MapView.from_arrays(self.xy, np.tile(np.eye(2) * 0.03**2, (len(self.xy), 1, 1)),
                                   np.arange(1_000_000, 1_000_000 + len(self.xy)),
                                   kind=np.ones(len(self.xy), np.int64))
        return view, self.sightings.copy(), self.passes.copy()


def test_offers_changed_landmarks_at_most_once_a_period_and_all_at_the_end() -> None:
    be = FakeBackend()
    tr = OfferTracker("loc-1", min_period_s=1.0)
    assert tr.due(object(), 0, 3) is None  # a backend without provisional landmarks
    first = tr.due(be, 10 * S, 3)
    assert first is not None and first.track_ids.tolist() == [1_000_000, 1_000_001]
    assert first.session == "loc-1" and first.map_version == 3
    assert first.first_seen_ns.tolist() == [10 * S] * 2
    assert isinstance(decode(encode(first)), LandmarkOffer)  # it is a valid wire message
    be.sightings[0] += 3
    assert tr.due(be, 10 * S + S // 2, 3) is None  # too soon
    second = tr.due(be, 11 * S, 3)
    assert second is not None and second.track_ids.tolist() == [1_000_000]  # changed only
    assert second.sightings.tolist() == [7] and second.first_seen_ns.tolist() == [10 * S]
    assert tr.due(be, 13 * S, 3) is None  # nothing changed
    be.xy[1] = np.nan  # a diverged landmark is not offered
    final = tr.due(be, 13 * S + 1, 3, final=True)
    assert final is not None and final.track_ids.tolist() == [1_000_000]


def test_two_sessions_passes_make_a_map_landmark(tmp_path: Path) -> None:
    path = tmp_path / "map.sqlite"
    with MapStore(path) as store:
        store.upsert(Landmarks.make(np.array([[0.0, 0.0], [5.0, 0.0], [0.0, 5.0]])))
        service = MapService(store)
        for k, session in enumerate(("run-1", "run-2")):
            app = LocalizerApp(LocalizerConfig(), session=session)
            be = FakeBackend()
            be.xy = be.xy + 0.02 * k
            app.localizer.filter = be  # type: ignore[assignment]
            msg = app.offer_due(final=True)
            assert msg is not None and msg.session == session
            res = service.offer(msg)
            assert (res.new, res.updated) == ((2, 0) if k == 0 else (0, 2))
            assert bool(res.promoted) == (k == 1)
        served = store.all()
        assert len(served) == 5 and store.count(provisional=True) == 0
        got = served.take(served.xy_m[:, 0] > 20.0)
        np.testing.assert_allclose(np.sort(got.xy_m[:, 0]), [30.01, 32.01], atol=1e-9)
        assert got.passes_seen.tolist() == [2, 2] and np.all(got.exist_prob > 0.9)
