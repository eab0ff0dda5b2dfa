"""Nearest-neighbour data association with ambiguity rejection (paper Section 3.4).

An observation is matched to the map landmark with the smallest NIS inside the gate.
An observation that gates with two or more landmarks is ambiguous and not used (the
paper's "two landmarks that differ only slightly"). When two observations pick the
same landmark, only the one with the smaller NIS keeps it.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from protocol.pose2d import wrap_angles
from services.localizer.ekf import observe_many


@dataclass
class Association:
    """Outcome of associating M observations with N landmarks.

    Attributes:
        pairs: list of ``(obs_index, landmark_index, nis)`` accepted matches.
        unmatched: observation indices that gated with no landmark.
        ambiguous: observation indices that gated with two or more landmarks.
        conflicts: observation indices that lost a landmark to a better observation.
    """

    pairs: list[tuple[int, int, float]] = field(default_factory=list)
    unmatched: list[int] = field(default_factory=list)
    ambiguous: list[int] = field(default_factory=list)
    conflicts: list[int] = field(default_factory=list)


def nis_matrix(
    x: np.ndarray,
    P_vv: np.ndarray,
    z: np.ndarray,
    R: np.ndarray,
    landmarks_xy: np.ndarray,
    landmarks_cov: np.ndarray | None = None,
) -> np.ndarray:
    """NIS of every observation against every landmark.

    Args:
        x: (3,) pose; P_vv: (3, 3) pose covariance.
        z: (M, 2) observations ``[range_m, bearing_rad]``.
        R: (M, 2, 2) observation covariances.
        landmarks_xy: (N, 2) landmark positions (world, m).
        landmarks_cov: (N, 2, 2) landmark position covariances, or None (exact map).

    Returns:
        (M, N) NIS values (``inf`` where the innovation covariance is singular).
    """
    M, N = z.shape[0], landmarks_xy.shape[0]
    if M == 0 or N == 0:
        return np.zeros((M, N))
    z_pred, H = observe_many(x, landmarks_xy)  # (N, 2), (N, 2, 3)
    S_v = np.einsum("nij,jk,nlk->nil", H, P_vv, H)  # (N, 2, 2)
    if landmarks_cov is not None:
        Hl = -H[:, :, :2]
        S_v = S_v + np.einsum("nij,njk,nlk->nil", Hl, landmarks_cov, Hl)
    S = S_v[None, :, :, :] + R[:, None, :, :]  # (M, N, 2, 2)
    y0 = z[:, None, 0] - z_pred[None, :, 0]
    y1 = wrap_angles(z[:, None, 1] - z_pred[None, :, 1])
    a, b, c, d = S[..., 0, 0], S[..., 0, 1], S[..., 1, 0], S[..., 1, 1]
    det = a * d - b * c
    with np.errstate(divide="ignore", invalid="ignore"):
        q = (d * y0 * y0 - (b + c) * y0 * y1 + a * y1 * y1) / det
    q = np.where(det > 0.0, q, np.inf)
    return np.asarray(q)


def associate(nis_mn: np.ndarray, gate: float) -> Association:
    """Nearest-neighbour association on an (M, N) NIS matrix with ambiguity rejection.

    Args:
        nis_mn: (M, N) NIS of observation m against landmark n.
        gate: chi-square threshold (NIS <= gate is inside).
    """
    out = Association()
    M = nis_mn.shape[0]
    if nis_mn.shape[1] == 0:
        out.unmatched = list(range(M))
        return out
    inside = nis_mn <= gate
    n_in = inside.sum(axis=1)
    best: dict[int, tuple[int, float]] = {}
    for m in range(M):
        if n_in[m] == 0:
            out.unmatched.append(m)
            continue
        if n_in[m] >= 2:
            out.ambiguous.append(m)
            continue
        n = int(np.argmin(nis_mn[m]))
        q = float(nis_mn[m, n])
        prev = best.get(n)
        if prev is None:
            best[n] = (m, q)
        elif q < prev[1]:
            out.conflicts.append(prev[0])
            best[n] = (m, q)
        else:
            out.conflicts.append(m)
    out.pairs = sorted((m, n, q) for n, (m, q) in best.items())
    return out
