"""The typed error tree of the wire contract.

Every decoder in :mod:`protocol` raises a subclass of :class:`ProtocolError` for bad
input, and nothing else. Nodes catch :class:`ProtocolError` and count it as a drop.
"""

from __future__ import annotations


class ProtocolError(Exception):
    """Root of every wire-contract error."""


class DecodeError(ProtocolError, ValueError):
    """Bytes could not be decoded into a valid message."""


class VersionError(DecodeError):
    """The message carries a schema version this build does not understand."""


class SchemaError(DecodeError):
    """A field is missing, has the wrong type, or an unexpected key is present."""


class ArraySizeError(DecodeError):
    """A packed array has a byte length that does not match its declared shape."""


class NonFiniteError(DecodeError):
    """A NaN or infinity where the schema requires a finite number."""


class EncodeError(ProtocolError, ValueError):
    """A message could not be encoded (encoding is strict)."""


class CanError(ProtocolError):
    """Root of CAN frame errors."""


class UnknownFrameError(CanError, DecodeError):
    """An arbitration id that is not in the vehicle DBC."""


class DlcError(CanError, DecodeError):
    """A frame's data length does not match the DBC."""


class ChecksumError(CanError, DecodeError):
    """A frame's checksum does not match its payload."""


class CounterError(CanError, DecodeError):
    """A frame's rolling counter did not advance as expected (stale or skipped)."""


class TelegramError(ProtocolError):
    """Root of SICK LMS telegram errors."""


class CrcError(TelegramError, DecodeError):
    """A telegram's CRC-16 does not match."""


class FramingError(TelegramError, DecodeError):
    """A telegram is truncated, has a bad STX, length or command byte."""


class ProtocolTimeoutError(ProtocolError, TimeoutError):
    """A peer did not answer in time (used by query helpers)."""
