"""Reconnection delay policy: exponential backoff with a cap, reset on success. Pure."""

from __future__ import annotations

from dataclasses import dataclass, field


@dataclass
class Backoff:
    """Delays between reconnection attempts: ``initial_s * factor**k``, capped.

    Attributes:
        initial_s: delay after the first failure, s (> 0).
        max_s: largest delay, s (>= initial_s).
        factor: growth per consecutive failure (>= 1).
    """

    initial_s: float = 0.1
    max_s: float = 5.0
    factor: float = 2.0
    _failures: int = field(default=0, init=False)
    _exponent: int = field(default=0, init=False)

    def __post_init__(self) -> None:
        if not (self.initial_s > 0 and self.max_s >= self.initial_s and self.factor >= 1):
            raise ValueError(
                f"bad backoff: initial_s={self.initial_s}, max_s={self.max_s}, "
                f"factor={self.factor}"
            )

    @property
    def failures(self) -> int:
        """Consecutive failures since the last success."""
        return self._failures

    def next_delay_s(self) -> float:
        """Record one more failure and return the delay to wait before retrying, s."""
        delay = self.initial_s * self.factor**self._exponent
        if delay < self.max_s:
            self._exponent += 1  # stop growing once capped (no float overflow)
        self._failures += 1
        return min(delay, self.max_s)

    def reset(self) -> None:
        """Record a success: the next failure waits ``initial_s`` again."""
        self._failures = 0
        self._exponent = 0
