"""Typed errors of the CSS landmark extractor."""

from __future__ import annotations

from protocol.errors import NatnavError


class ExtractorError(NatnavError, ValueError):
    """Bad input to the extractor (wrong array shapes, inconsistent parameters)."""
