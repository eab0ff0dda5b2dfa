"""Open Zenoh sessions from the commented JSON5 files in ``deploy/zenoh/``.

:func:`open_session` reads a config file, applies overrides (mode, connect and listen
endpoints) and always forces multicast scouting off. Every session it opens is
tracked so that tests can check that none is left open (:func:`open_session_count`).
"""

from __future__ import annotations

import json
import logging
import re
import threading
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import zenoh

from protocol.errors import NatnavError
from services.runtime.config import DEFAULT_ZENOH_CONFIG, Config, resolve_zenoh_config

#: Zenoh modes a session may be opened in.
MODES = ("peer", "client", "router")
#: A peer alone this long after it opened (or after its connect timeout) says so, s.
ALONE_WARNING_S = 2.0

log = logging.getLogger("natnav.runtime")

_lock = threading.Lock()
_sessions: list[zenoh.Session] = []


class SessionError(NatnavError, RuntimeError):
    """A Zenoh session could not be configured or opened."""


#: Zenoh's errors end with the Rust source location: `` at /root/.cargo/.../lib.rs:1484.``
_RUST_AT = re.compile(r"\s+at\s+/\S+\.rs:\d+\.?")
#: serde's form: ``JSON error: Message { msg: "...", location: Some(Location { line: 1, column: 9 }) }``
_SERDE = re.compile(r'msg:\s*"(?P<msg>.*)",\s*location:\s*Some\(Location\s*\{\s*line:\s*'
                    r"(?P<line>\d+),\s*column:\s*(?P<col>\d+)")
#: pest's (JSON5 syntax) form: ``--> 1:41 | ... = expected array, ...``
_PEST = re.compile(r"-->\s*(?P<line>\d+):(?P<col>\d+).*?=\s*(?P<msg>[^\n]*)", re.S)


def zenoh_error_text(exc: BaseException) -> str:
    """Zenoh's error as one short line: the Rust source locations dropped, a JSON5
    syntax or schema error as ``line L col C: what``.

    >>> zenoh_error_text(Exception("Empty config file at /x/lib.rs:1475."))
    'Empty config file'
    """
    text = _RUST_AT.sub("", str(exc))
    for form in (_SERDE, _PEST):
        m = form.search(text)
        if m:
            msg = " ".join(m.group("msg").replace('\\"', '"').split()).rstrip(".")
            return f"line {m.group('line')} col {m.group('col')}: {msg}"
    return " ".join(text.split()).rstrip(".")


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
        raise SessionError(f"zenoh_config: not a valid Zenoh JSON5 config: {zenoh_error_text(exc)}",
                           key="zenoh_config", where=str(path)) from None
    overrides: list[tuple[str, Any]] = [("scouting/multicast/enabled", False)]
    if mode is not None:
        if mode not in MODES:
            raise SessionError(f"Zenoh mode {mode!r} is not one of {MODES}", where=str(path))
        overrides.append(("mode", mode))
    if connect:
        overrides.append(("connect/endpoints", list(connect)))
    if listen:
        overrides.append(("listen/endpoints", list(listen)))
    for key, value in overrides:
        try:
            conf.insert_json5(key, json.dumps(value))
        except Exception as exc:
            raise SessionError(f"cannot set Zenoh {key} = {value!r}: {zenoh_error_text(exc)}",
                               where=str(path)) from None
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
        raise SessionError(_open_failure(conf, exc), where=_where(config_path, connect, listen)) \
            from None
    with _lock:
        _sessions.append(session)
    if connect or _conf_value(conf, "connect/endpoints"):
        _warn_if_alone(session, conf)
    return session


def _warn_if_alone(session: zenoh.Session, conf: zenoh.Config) -> None:
    """A peer (``connect/exit_on_failure: false``) opens even when nothing answers at its
    connect endpoints, and Zenoh keeps retrying: say so once, after its connect timeout,
    so a wrong endpoint is not silent."""
    endpoints = _conf_value(conf, "connect/endpoints") or []
    timeout_ms = _conf_value(conf, "connect/timeout_ms")
    wait_s = max(float(timeout_ms) / 1000.0 if isinstance(timeout_ms, int | float) else 0.0,
                 ALONE_WARNING_S)

    def check() -> None:
        try:
            alone = not list(session.info.routers_zid()) and not list(session.info.peers_zid())
        except Exception:  # noqa: BLE001 - closed meanwhile
            return
        if alone:
            log.warning("no Zenoh router or peer answered at %s within %.3g s; Zenoh keeps "
                        "retrying (connect/exit_on_failure: true makes this an error)",
                        " ".join(map(str, endpoints)), wait_s)

    t = threading.Timer(wait_s, check)
    t.daemon = True
    t.start()


def _where(config_path: str | Path | None, connect: Sequence[str],
           listen: Sequence[str]) -> str:
    path = resolve_zenoh_config(config_path or DEFAULT_ZENOH_CONFIG)
    parts = [path.name]
    if connect:
        parts.append("connect " + " ".join(connect))
    if listen:
        parts.append("listen " + " ".join(listen))
    return ", ".join(parts)


def _conf_value(conf: zenoh.Config, key: str) -> Any:
    try:
        return json.loads(conf.get_json(key))
    except Exception:  # a key this zenoh does not have: say nothing about it
        return None


def _open_failure(conf: zenoh.Config, exc: BaseException) -> str:
    """What went wrong opening a session, in words a user acts on."""
    text = zenoh_error_text(exc)
    if "Unable to connect" in text or "Timeout" in text:
        endpoints = _conf_value(conf, "connect/endpoints") or []
        timeout_ms = _conf_value(conf, "connect/timeout_ms")
        within = f" within {timeout_ms / 1000:g} s" if isinstance(timeout_ms, int | float) else ""
        return (f"no Zenoh router or peer answered at {' '.join(map(str, endpoints)) or '?'}"
                f"{within} (is the router running? connect/timeout_ms sets the wait)")
    if "Address already in use" in text or "Can not create a new TCP listener" in text:
        return f"cannot listen: {text}"
    return f"cannot open a Zenoh session: {text}"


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
