"""k-of-n persistence of dominant points over scans, with motion compensation."""

from __future__ import annotations

import math

import numpy as np
import pytest

from services.extractor import CssParams, DominantPoint
from services.extractor.persistence import PersistenceTracker, move_points


def pt(x: float, y: float, kind: str = "corner") -> DominantPoint:
    return DominantPoint(x, y, math.hypot(x, y), math.atan2(y, x), np.eye(2) * 1e-4, 0.4, 5.0, 0, kind)  # type: ignore[arg-type]


def world_to_laser(pose: tuple[float, float, float], x: float, y: float) -> tuple[float, float]:
    c, s = math.cos(pose[2]), math.sin(pose[2])
    return c * (x - pose[0]) + s * (y - pose[1]), -s * (x - pose[0]) + c * (y - pose[1])


def test_move_points_inverse_of_motion() -> None:
    xy = np.array([[5.0, 1.0], [2.0, -3.0]])
    moved = move_points(xy, (1.0, 0.5, 0.3))
    # the point seen from the new frame, moved back into the old one
    c, s = math.cos(0.3), math.sin(0.3)
    back = np.column_stack((c * moved[:, 0] - s * moved[:, 1] + 1.0, s * moved[:, 0] + c * moved[:, 1] + 0.5))
    assert np.allclose(back, xy)


def test_landmark_after_k_of_n_with_motion() -> None:
    p = CssParams(persist_k=2, persist_n=3, assoc_gate_m=0.3)
    tr = PersistenceTracker(p)
    poses = [(0.0, 0.0, 0.0), (0.8, 0.1, 0.05), (1.6, 0.3, 0.12), (2.4, 0.6, 0.2)]
    landmark = (10.0, 2.0)
    got = []
    prev = poses[0]
    for i, pose in enumerate(poses):
        motion = (0.0, 0.0, 0.0)
        if i:
            c, s = math.cos(prev[2]), math.sin(prev[2])
            dx, dy = pose[0] - prev[0], pose[1] - prev[1]
            motion = (c * dx + s * dy, -s * dx + c * dy, pose[2] - prev[2])
        x, y = world_to_laser(pose, *landmark)
        clutter = (3.0 + i, -2.0 * i)  # never at the same world place
        got.append(tr.update([pt(x, y), pt(*clutter)], motion))
        prev = pose
    assert got[0] == []  # seen once
    assert [lm.persistence for lm in got[1]] == [2]
    assert [lm.persistence for lm in got[2]] == [3]
    assert [lm.persistence for lm in got[3]] == [3]  # window of n = 3 scans
    assert all(lm.point.x_m > 6.0 for g in got for lm in g)


def test_without_motion_compensation_the_landmark_is_lost() -> None:
    """Same data but motion ignored: the points move 0.8 m per scan and never associate."""
    p = CssParams(persist_k=2, persist_n=3, assoc_gate_m=0.3)
    tr = PersistenceTracker(p)
    out = []
    for i in range(4):
        x, y = world_to_laser((0.8 * i, 0.0, 0.0), 10.0, 2.0)
        out += tr.update([pt(x, y)], (0.0, 0.0, 0.0))
    assert out == []


def test_kinds_do_not_associate_and_bad_motion_resets() -> None:
    p = CssParams(persist_k=2, persist_n=2)
    tr = PersistenceTracker(p)
    assert tr.update([pt(5.0, 0.0, "point")]) == []
    assert tr.update([pt(5.0, 0.0, "corner")]) == []
    assert len(tr.update([pt(5.0, 0.0, "corner")])) == 1
    assert tr.update([pt(5.0, 0.0, "corner")], (math.nan, 0.0, 0.0)) == []


@pytest.mark.parametrize("n", [1, 3, 5])
def test_memory_is_bounded(n: int) -> None:
    tr = PersistenceTracker(CssParams(persist_k=1, persist_n=n))
    for i in range(50):
        assert len(tr.update([pt(5.0 + i, 0.0)] * 3)) == 3
    assert len(tr._past) == n - 1
