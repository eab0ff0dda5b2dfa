"""CSS natural landmark extractor (the paper's Section 2 and Appendix A).

Public API: :func:`extract`, :class:`CssParams`, :class:`PersistenceTracker`,
:class:`DominantPoint`, :class:`Landmark`, :class:`ExtractionResult`,
:class:`ExtractorError`.
"""

from services.extractor.core import extract
from services.extractor.errors import ExtractorError
from services.extractor.params import NORMALISED_DEFAULTS, CssParams
from services.extractor.persistence import PersistenceTracker
from services.extractor.types import DominantPoint, ExtractionResult, Landmark, SegmentScaleSpace

__all__ = [
    "NORMALISED_DEFAULTS",
    "CssParams",
    "DominantPoint",
    "ExtractionResult",
    "ExtractorError",
    "Landmark",
    "PersistenceTracker",
    "SegmentScaleSpace",
    "extract",
]
