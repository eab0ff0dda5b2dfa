"""A3: banks of sampled Gaussian-derivative kernels, cached by their sample widths.

A bank holds, for every scale j, the first- and second-derivative kernels of the
Gaussian g(t, sigma_j) of Appendix A, sampled at integer offsets t = -P..P (unit:
resampled samples) and laid out as columns so that ``windows @ bank`` convolves.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]


def half_width(sigma_samples: float, half_width_sigma: float) -> int:
    """Half width P (samples) of a kernel truncated at ``half_width_sigma`` sigmas."""
    return max(2, int(np.ceil(half_width_sigma * sigma_samples)))


@lru_cache(maxsize=64)
def derivative_bank(sigmas_samples: tuple[float, ...], half_width_sigma: float) -> FloatArray:
    """Kernel bank of shape (2P+1, 2S): columns [g'(s_0)..g'(s_{S-1}), g''(s_0)..].

    Column c applied to a window w (w[m] = f(i - P + m)) gives the convolution
    (f (x) g)(i) = sum_m w[m] g(P - m). The sampled kernels are normalised so that a
    linear f gives exactly f' and a quadratic exactly f'' (first/second moments), which
    removes the truncation and sampling bias of small sigmas.
    """
    p = half_width(max(sigmas_samples), half_width_sigma)
    m = np.arange(2 * p + 1, dtype=np.float64)
    t = p - m  # offset in samples, (2P+1,)
    n_s = len(sigmas_samples)
    bank = np.zeros((2 * p + 1, 2 * n_s))
    for j, sig in enumerate(sigmas_samples):
        inside = np.abs(t) <= half_width_sigma * sig + 1e-9
        e = np.exp(-(t**2) / (2.0 * sig**2)) * inside
        g1 = -t * e  # proportional to g'(t)
        g2 = (t**2 / sig**2 - 1.0) * e  # proportional to g''(t)
        # window sample m holds f at offset u = m - P = -t from the centre.
        u = -t
        g1 = g1 / np.sum(u * g1)
        g2 = g2 - inside * (np.sum(g2) / max(np.sum(inside), 1))
        g2 = g2 / np.sum(0.5 * u**2 * g2)
        bank[:, j] = g1
        bank[:, n_s + j] = g2
    bank.setflags(write=False)
    return bank
