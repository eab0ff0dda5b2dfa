"""Open Zenoh sessions from the commented JSON5 files in ``deploy/zenoh/``.

:func:`open_session` reads a config file, applies overrides (mode, connect and listen
endpoints) and always forces multicast scouting off. Every session it opens is
tracked so that tests can check that none is left open (:func:`open_session_count`).
"""

from __future__ import annotations

import json
import threading
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import zenoh

from protocol.errors import NatnavError
from services.runtime.config import DEFAULT_ZENOH_CONFIG, Config, resolve_zenoh_config

#: Zenoh modes a session may be opened in.
MODES = ("peer", "client", "router")

_lock = threading.Lock()
_sessions: list[zenoh.Session] = []


class SessionError(NatnavError, RuntimeError):
    """A Zenoh session could not be configured or opened."""


def make_zenoh_config(
    config_path: str | Path | None = None,
    *,
    connect: Sequence[str] = (),
    listen: Sequence[str] = (),
    mode: str | None = None,
) -> zenoh.Config:
    """Build a ``zenoh.Config`` from a JSON5 file plus overrides (see :func:`open_session`)."""
    path = resolve_zenoh_config(config_path or DEFAULT_ZENOH_CONFIG)
    try:
        conf = zenoh.Config.from_file(str(path))
    except Exception as exc:  # zenoh raises ZError for unreadable / invalid files
        raise SessionError(f"cannot load Zenoh config {path}: {exc}") from exc
    overrides: list[tuple[str, Any]] = [("scouting/multicast/enabled", False)]
    if mode is not None:
        if mode not in MODES:
            raise SessionError(f"Zenoh mode {mode!r} is not one of {MODES}")
        overrides.append(("mode", mode))
    if connect:
        overrides.append(("connect/endpoints", list(connect)))
    if listen:
        overrides.append(("listen/endpoints", list(listen)))
    for key, value in overrides:
        try:
            conf.insert_json5(key, json.dumps(value))
        except Exception as exc:
            raise SessionError(f"Zenoh config {path}: cannot set {key} = {value!r}: {exc}") from exc
    return conf


def open_session(
    config_path: str | Path | None = None,
    *,
    connect: Sequence[str] = (),
    listen: Sequence[str] = (),
    mode: str | None = None,
) -> zenoh.Session:
    """Open a tracked Zenoh session.

    Args:
        config_path: JSON5 file (path, repo-relative path, or a name such as
            ``"client"`` for ``deploy/zenoh/client.json5``); default ``peer.json5``.
        connect: endpoints to connect to (replace the file's), e.g.
            ``["tcp/127.0.0.1:7447"]``.
        listen: endpoints to listen on (replace the file's).
        mode: ``peer``, ``client`` or ``router`` (replaces the file's).

    Returns:
        An open session; close it with ``session.close()`` or use it in a ``with``.

    Raises:
        SessionError: the file is missing or invalid, or Zenoh refused to open.
    """
    conf = make_zenoh_config(config_path, connect=connect, listen=listen, mode=mode)
    try:
        session = zenoh.open(conf)
    except Exception as exc:
        where = f" (connect {list(connect)}, listen {list(listen)})" if connect or listen else ""
        raise SessionError(f"cannot open Zenoh session{where}: {exc}") from exc
    with _lock:
        _sessions.append(session)
    return session


def session_from_config(config: Config, *, mode: str | None = None) -> zenoh.Session:
    """Open a session with the common keys of a service config.

    Uses ``zenoh_config``, ``connect`` and ``listen`` of ``config``.
    """
    return open_session(
        config.get_str("zenoh_config"),
        connect=config.get_list("connect"),
        listen=config.get_list("listen"),
        mode=mode,
    )


def open_session_count() -> int:
    """Number of sessions opened by :func:`open_session` that are not closed yet."""
    with _lock:
        _sessions[:] = [s for s in _sessions if not s.is_closed()]
        return len(_sessions)


def close_all() -> int:
    """Close every tracked session still open (last-resort cleanup); returns how many."""
    with _lock:
        still = [s for s in _sessions if not s.is_closed()]
    for s in still:
        s.close()
    return len(still)
