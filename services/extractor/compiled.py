"""The compiled kernel of the extractor (``_csskernel.c``, built on install) behind the
same interface as the numpy path of :mod:`services.extractor.core`.

One scan is one C call: A1-A5, localisation, refinement and pole centres. The numpy
path stays the reference (the tests check that both give the same points); this module
only packs the parameters once per :class:`CssParams` and turns the kernel's flat
float64 records into :class:`DominantPoint`. Pure: no I/O, no clock.
"""

from __future__ import annotations

import importlib
import math
from types import ModuleType

import numpy as np
import numpy.typing as npt

from services.extractor import css
from services.extractor.errors import ExtractorError
from services.extractor.kernels import derivative_bank
from services.extractor.params import CssParams
from services.extractor.poles import SHAPE_SHARE
from services.extractor.refine import MIN_CORNER_ANGLE_RAD, split_threshold
from services.extractor.types import DominantPoint, ExtractionResult, Kind

FloatArray = npt.NDArray[np.float64]

_kernel: ModuleType | None
try:
    _kernel = importlib.import_module("services.extractor._csskernel")
except ImportError:  # not built (e.g. a source tree without ``pip install``): numpy path only
    _kernel = None

#: float64 fields of one kernel record: x_m, y_m, range_m, bearing_rad, cov_xx, cov_yy,
#: cov_xy, sigma_identified (NaN for poles), kappa_abs, segment_id, kind, s
RECORD_FIELDS = 12
_KINDS: tuple[Kind, Kind] = ("corner", "point")
#: (K, 12) -> (K, 2, 2) covariance from the record's cov_xx, cov_xy, cov_xy, cov_yy
_COV_COLS = np.array([4, 6, 6, 5])

#: the kernel's stages in order; ``run_kernel(r, a, _pack(p, stop_after=k))`` runs the first k.
KERNEL_STAGES = ("segment", "resample", "convolve", "curvature", "extrema", "track", "refine", "poles")

Packed = tuple[bytes, bytes, FloatArray, bytes, bytes, bytes, tuple[float, ...]]
_packed: dict[int, tuple[CssParams, Packed]] = {}


def available() -> bool:
    """True when the compiled kernel was built and imports."""
    return _kernel is not None


def _pack(p: CssParams, stop_after: int = 0) -> Packed:
    """Parameters in the kernel's layout (see the enums at the top of _csskernel.c);
    ``stop_after`` (bench only) ends the kernel after stage ``KERNEL_STAGES[stop_after - 1]``."""
    sig = p.sigmas()
    if p.sigma_unit == "arc_m":
        sig_samples = tuple(s / p.resample_step_m for s in sig)
    else:
        sig_samples = tuple(s * (p.resample_n - 1) for s in sig)
    bank = derivative_bank(sig_samples, p.kernel_half_width_sigma)
    if p.identify == "above_tr":
        j_tr = next(j for j in range(len(sig)) if sig[j] >= p.sigma_tr * (1 - 1e-9))
    else:
        j_tr = len(sig) - 1
    f = np.array(
        [p.min_range_m, p.max_range_m, p.seg_abs_m, p.seg_rel, p.small_extent_m, p.resample_step_m,
         p.min_kappa_sigma, p.extremum_floor, p.track_gate_sigma, p.corner_fit_arc_m,
         math.sin(MIN_CORNER_ANGLE_RAD), p.range_noise_m, p.bearing_noise_rad, p.loc_std_per_sigma,
         SHAPE_SHARE, split_threshold(p.corner_fit_split_p) if p.corner_fit_split_p > 0.0 else 0.0,
         p.corner_fit_noise_m**2],
        dtype=np.float64,
    )
    i = np.array(
        [p.sigma_unit == "normalised", p.resample_n, p.max_gap_beams, p.min_curve_points, p.small_objects,
         p.small_min_points, p.refine_corners, p.corner_fit_max_points, j_tr, len(sig), (bank.shape[0] - 1) // 2,
         stop_after],
        dtype=np.int64,
    )
    margins = css._margins(sig_samples, p.end_margin_sigma)
    return (f.tobytes(), i.tobytes(), bank, np.asarray(sig).tobytes(), np.asarray(sig_samples).tobytes(),
            np.ascontiguousarray(margins).tobytes(), sig)


def packed(p: CssParams) -> Packed:
    """:func:`_pack`, cached by the (immutable) parameter object."""
    hit = _packed.get(id(p))
    if hit is not None and hit[0] is p:
        return hit[1]
    out = _pack(p)
    if len(_packed) > 64:
        _packed.clear()
    _packed[id(p)] = (p, out)
    return out


def run_kernel(r: FloatArray, a: FloatArray, pk: Packed) -> tuple[int, bytes]:
    """One raw kernel call: (n_segments, records), n_segments -1 for a non-finite angle."""
    if _kernel is None:
        raise RuntimeError("the compiled CSS kernel is not built (pip install -e . builds it)")
    if not r.flags.c_contiguous:
        r = np.ascontiguousarray(r)
    if not a.flags.c_contiguous:
        a = np.ascontiguousarray(a)
    f, i, bank, sig_b, sigs_b, marg_b, _ = pk
    out: tuple[int, bytes] = _kernel.extract_scan(r, a, f, i, bank, sig_b, sigs_b, marg_b)
    return out


def extract_compiled(r: FloatArray, a: FloatArray, p: CssParams) -> ExtractionResult:
    """The dominant points of one scan (float64 (N,) ranges and angles of equal size, as
    returned by ``segment.check_shapes``) by the compiled kernel. Raises
    :class:`ExtractorError` for a non-finite angle."""
    nseg, rec = run_kernel(r, a, packed(p))
    if nseg < 0:
        raise ExtractorError("angles must be finite")
    if not rec:
        return ExtractionResult([], nseg, None)
    arr = np.frombuffer(rec).reshape(-1, RECORD_FIELDS)
    cov = arr[:, _COV_COLS].reshape(-1, 2, 2)
    kinds = _KINDS
    return ExtractionResult(
        [
            DominantPoint(x, y, rng, brg, cov[k], sig, kap, int(seg), kinds[int(kind)], s)
            for k, (x, y, rng, brg, _, _, _, sig, kap, seg, kind, s) in enumerate(arr.tolist())
        ],
        nseg,
        None,
    )
