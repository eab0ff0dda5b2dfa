"""Typed errors of the CSS landmark extractor."""

from __future__ import annotations


class ExtractorError(ValueError):
    """Bad input to the extractor (wrong array shapes, inconsistent parameters)."""
