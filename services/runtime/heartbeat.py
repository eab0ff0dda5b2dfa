"""``natnav heartbeat``: a minimal node that publishes only its health.

Used to exercise ``natnav launch`` / ``natnav status`` before the real services exist,
and by the runtime tests. Config keys (besides the common ones):

- ``exit_after_s`` (float, default 0 = never): exit on its own after this many s.
- ``exit_code`` (int, default 3): exit code used by ``exit_after_s``.
"""

from __future__ import annotations

import os
import sys

from services.runtime.config import ConfigError, load_config
from services.runtime.node import Node

DEFAULTS: dict[str, float | int] = {"exit_after_s": 0.0, "exit_code": 3}


def main(argv: list[str]) -> int:
    """Run the heartbeat node until SIGINT/SIGTERM (or ``exit_after_s``); returns the exit code."""
    config = load_config("heartbeat", DEFAULTS, argv)
    exit_after_s = config.get_float("exit_after_s")
    with Node("heartbeat", config) as node:
        node.health.metric("pid", float(os.getpid()))
        node.spin(duration_s=exit_after_s if exit_after_s > 0 else None)
    return config.get_int("exit_code") if exit_after_s > 0 else 0


def cli(argv: list[str]) -> int:
    """Entry point of ``natnav heartbeat``."""
    if argv and argv[0] in ("-h", "--help"):
        sys.stdout.write(
            "usage: natnav heartbeat [--set exit_after_s=S] [--set exit_code=N] "
            "[--connect EP] [--listen EP] [--name NAME] [--vehicle-id ID] [--config FILE]\n"
        )
        return 0
    try:
        return main(argv)
    except ConfigError as exc:
        sys.stderr.write(f"natnav heartbeat: {exc}\n")
        return 2
