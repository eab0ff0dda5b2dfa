"""``natnav heartbeat``: a minimal node that publishes only its health.

Used to exercise ``natnav launch`` / ``natnav status`` before the real services exist,
and by the runtime tests. Config keys (besides the common ones): :class:`HeartbeatParams`.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

from services.runtime.command import entry_point, service_args
from services.runtime.node import Node
from services.runtime.params import defaults, param

SERVICE = "heartbeat"


@dataclass(frozen=True)
class HeartbeatParams:
    """Keys of ``natnav heartbeat``."""

    exit_after_s: float = param(0.0, "s", "exit on its own after this long; 0 = never",
                                ge=0.0)
    exit_code: int = param(3, "", "exit status used by exit_after_s", ge=0, le=255)


DEFAULTS = defaults(HeartbeatParams)


def main(argv: list[str]) -> int:
    """Run the heartbeat node until SIGINT/SIGTERM (or ``exit_after_s``); returns the exit code."""
    config, _ = service_args(SERVICE, HeartbeatParams, argv, description=__doc__)
    exit_after_s = config.get_float("exit_after_s")
    with Node("heartbeat", config) as node:
        node.health.metric("pid", float(os.getpid()))
        node.spin(duration_s=exit_after_s if exit_after_s > 0 else None)
    return config.get_int("exit_code") if exit_after_s > 0 else 0


@entry_point(SERVICE)
def cli(argv: list[str]) -> int:
    """Entry point of ``natnav heartbeat``."""
    return main(argv)
