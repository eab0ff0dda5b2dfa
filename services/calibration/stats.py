"""Estimates with standard errors, and the block bootstrap used for them.

Residuals of a vehicle run are correlated in time, so standard errors are taken from
a bootstrap over blocks of consecutive samples (or over whole fit windows), never from
the i.i.d. formula.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Estimate:
    """A fitted value and its standard error (same unit); ``n`` = samples it rests on."""

    value: float
    se: float
    n: int = 0

    def as_dict(self) -> dict[str, float | int]:
        """``{"value", "se", "n"}`` for JSON (NaN as None is left to the writer)."""
        return {"value": self.value, "se": self.se, "n": self.n}

    def scaled(self, k: float) -> Estimate:
        """The estimate of ``k * value``."""
        return Estimate(self.value * k, abs(self.se * k), self.n)


NAN = Estimate(math.nan, math.nan, 0)


def block_sums(values: np.ndarray, block: int) -> np.ndarray:
    """(B, ...) sums of ``values`` (n, ...) over consecutive blocks of ``block`` rows
    (the last, partial block included)."""
    n = len(values)
    if n == 0:
        return np.zeros((0, *values.shape[1:]))
    starts = np.arange(0, n, block)
    return np.add.reduceat(values, starts, axis=0)


def ratio_with_se(
    num: np.ndarray, den: np.ndarray, block: int, n_boot: int, rng: np.random.Generator,
    transform: Callable[[np.ndarray], np.ndarray] | None = None,
) -> Estimate:
    """``sum(num) / sum(den)`` (optionally transformed) with a block-bootstrap SE.

    Args:
        num, den: (n,) per-sample numerator and denominator in time order.
        block: samples per bootstrap block.
        n_boot: bootstrap resamples (0: no SE, NaN).
        transform: applied to the ratio (vectorised), e.g. a square root.
    """
    f = transform or (lambda r: r)
    total = float(np.sum(den))
    if total <= 0:
        return NAN
    value = float(f(np.array([np.sum(num) / total]))[0])
    nb = block_sums(np.column_stack([num, den]).astype(np.float64), max(1, block))
    if n_boot <= 0 or len(nb) < 2:
        return Estimate(value, math.nan, int(total))
    idx = rng.integers(0, len(nb), (n_boot, len(nb)))
    s = nb[idx].sum(axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        boot = f(s[:, 0] / s[:, 1])
    boot = boot[np.isfinite(boot)]
    return Estimate(value, float(np.std(boot)) if len(boot) > 1 else math.nan, int(total))


def bootstrap_se(
    values: np.ndarray, stat: Callable[[np.ndarray], float], n_boot: int,
    rng: np.random.Generator,
) -> float:
    """Bootstrap SE of ``stat`` over the rows of ``values`` (rows resampled i.i.d.; use
    rows that are independent, e.g. one per fit window)."""
    if n_boot <= 0 or len(values) < 2:
        return math.nan
    idx = rng.integers(0, len(values), (n_boot, len(values)))
    boot = np.array([stat(values[i]) for i in idx])
    boot = boot[np.isfinite(boot)]
    return float(np.std(boot)) if len(boot) > 1 else math.nan
