"""The typed error tree of natnav, rooted at :class:`NatnavError`.

Every package's typed errors derive from :class:`NatnavError`, so a command's entry
point catches that one class and prints one line, ``natnav CMD: what is wrong (where)``,
with exit status 2 (``services.runtime.command``). Families:

- :class:`ConfigError`: a configuration is wrong: :class:`UnknownKeyError`,
  :class:`BadValueError`, :class:`BadFileError` (each names the key and/or the file),
  :class:`UsageError` (a bad command-line argument);
- :class:`DataError`: an input file or folder (dataset, map, recording) is missing,
  unreadable or malformed;
- :class:`ProtocolError`: the wire contract. Every decoder in :mod:`protocol` raises a
  subclass of it for bad input, and nothing else; nodes catch it and count a drop.

Packages add their own subclasses (``ExtractorError``, ``HwSimError``,
``SessionError``, ...), always under one of these or :class:`NatnavError` itself.
"""

from __future__ import annotations


class NatnavError(Exception):
    """Root of every natnav error: what a command reports in one line, exit status 2.

    The message is ``what`` followed by ``(where)`` when the place is known:
    ``count: expected int, got float 1.5 (--set)``.

    Attributes:
        what: what is wrong, naming the key when there is one.
        key: the dotted config key, or "".
        where: the layer, file or folder it came from (``--set``, ``env NATNAV_X``,
            ``file deploy/x.toml [gateway]``, a path), or "".
    """

    def __init__(self, what: str = "", *, key: str = "", where: str = "") -> None:
        self.what = what
        self.key = key
        self.where = where
        super().__init__(f"{what} ({where})" if where else what)


class ConfigError(NatnavError, ValueError):
    """A configuration is wrong: an unknown key, a bad value, or an unreadable file (the
    message names the key and/or the file, and the layer)."""


class UnknownKeyError(ConfigError):
    """A config key (or environment variable) that the service does not have."""


class BadValueError(ConfigError):
    """A config value of the wrong type, out of its range, or not one of its choices."""


class BadFileError(ConfigError):
    """A config file (TOML, JSON5, DBC, vehicle profile) is missing, unreadable or malformed."""


class UsageError(ConfigError):
    """A command-line argument is unknown or malformed (the top config layer)."""


class DataError(NatnavError, ValueError):
    """An input file or folder (dataset, map, recording) is missing, unreadable or malformed."""


class ProtocolError(NatnavError):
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
