"""SIGINT / SIGTERM handling shared by nodes, the launcher, the router and the tools.

:func:`shutdown_signals` installs handlers for the duration of a ``with`` block: the
first signal calls ``on_signal(signum)`` (which should ask the loop to stop); a second
signal while shutting down ends the process at once with ``128 + signum`` so that
nothing can hang on a stuck shutdown. Outside the main thread it installs nothing
(Python only delivers signals to the main thread).
"""

from __future__ import annotations

import os
import signal
import sys
import threading
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from types import FrameType

#: Signals that ask a natnav process to stop.
STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)


def signal_name(signum: int) -> str:
    """``SIGINT`` for 2, etc.; ``signal N`` for unknown numbers."""
    try:
        return signal.Signals(signum).name
    except ValueError:
        return f"signal {signum}"


@contextmanager
def shutdown_signals(
    on_signal: Callable[[int], None], on_second: Callable[[int], None] | None = None
) -> Iterator[None]:
    """Call ``on_signal(signum)`` on the first SIGINT/SIGTERM inside the block.

    A second stop signal calls ``on_second(signum)`` if given (e.g. the launcher
    kills its children at once), else exits the process immediately
    (``os._exit(128 + signum)``). Previous handlers are restored on exit from the block.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    received: list[int] = []

    def handler(signum: int, frame: FrameType | None) -> None:
        if received and on_second is not None:
            on_second(signum)
            return
        if received:
            sys.stderr.write(f"natnav: second {signal_name(signum)}, exiting now\n")
            sys.stderr.flush()
            os._exit(128 + signum)
        received.append(signum)
        on_signal(signum)

    previous = {s: signal.getsignal(s) for s in STOP_SIGNALS}
    for s in STOP_SIGNALS:
        signal.signal(s, handler)
    try:
        yield
    finally:
        for s, h in previous.items():
            signal.signal(s, h)
