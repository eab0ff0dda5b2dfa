"""Typed errors of hw_sim."""

from __future__ import annotations

from protocol.errors import BadFileError, DataError, NatnavError


class HwSimError(NatnavError):
    """Root of hw_sim errors."""


class ScenarioError(HwSimError, BadFileError):
    """A scenario file is malformed; ``key`` names the offending TOML key (dotted path).

    Attributes:
        key: dotted path of the bad key, e.g. ``"world.car_rows[2].count"``.
        path: the scenario file, or "" for an in-memory scenario.
    """

    def __init__(self, key: str, message: str, path: str = "") -> None:
        super().__init__(f"{key}: {message}", key=key, where=path)
        self.path = path


class DatasetError(HwSimError, DataError):
    """A dataset folder is missing a file or a column."""


class TransportError(HwSimError, OSError):
    """A sink (CAN bus, pty, UDP socket, Zenoh) could not be opened or written."""
