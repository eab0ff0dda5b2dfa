"""Layered service configuration: defaults < file < environment < command line.

A service declares its keys and their defaults (the defaults fix each key's type) and
calls :func:`load_config`. Layers, lowest first:

1. **defaults**: the ``defaults`` mapping of the service, plus :data:`COMMON_DEFAULTS`.
2. **file**: ``--config FILE`` (or ``NATNAV_CONFIG``), a TOML file; the service reads
   the shared table ``[common]`` and then its own table ``[<service>]`` (which wins).
   Nested tables flatten to dotted keys (``[gateway.can] bitrate = 500000`` is the key
   ``can.bitrate`` of the service ``gateway``).
3. **environment**: ``NATNAV_VEHICLE_ID``, ``NATNAV_ZENOH_CONFIG``, ``NATNAV_CONNECT``,
   ``NATNAV_LISTEN``, ``NATNAV_NAME``, ``NATNAV_HEALTH_PERIOD_S``, ``NATNAV_ROS2``,
   ``NATNAV_ROS2_DOMAIN_ID``, ``NATNAV_ROS2_NAMESPACE`` for the common keys,
   then ``NATNAV_<SERVICE>_<KEY>`` for any key (key upper-cased, ``.`` -> ``__``,
   ``-`` -> ``_``), which wins over the generic one.
4. **command line**: ``--set key=value`` (repeatable), and the common flags
   ``--vehicle-id``, ``--zenoh-config FILE``, ``--connect ENDPOINT`` (repeatable),
   ``--listen ENDPOINT`` (repeatable), ``--name NAME``.

Values from the environment and ``--set`` are parsed as TOML values (``3``, ``0.5``,
``true``, ``"x"``, ``[1, 2]``); for a string key the text is taken as written unless it
is a quoted TOML string; for a list key a value that is not valid TOML is split on
commas. Every value
must match the type of its default (an int is accepted for a float); a default of
``None`` accepts any value. An unknown key, a bad type or a bad value raises a
:class:`ConfigError` (:class:`UnknownKeyError`, :class:`BadValueError`,
:class:`BadFileError`, :class:`UsageError`) naming the key and the layer it came from.

A service declares its keys once, as a dataclass (:mod:`services.runtime.params`);
``load_config`` takes that dataclass (or a plain ``{key: default}`` mapping), and
:meth:`Config.build` turns the layered values into an instance, checked.
"""

from __future__ import annotations

import argparse
import difflib
import os
import tomllib
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, is_dataclass
from pathlib import Path
from typing import Any, NoReturn

from protocol.errors import (
    BadFileError,
    BadValueError,
    ConfigError,
    UnknownKeyError,
    UsageError,
)
from protocol.paths import INSTALL_ROOT, ZENOH_CONFIG_DIR
from protocol.streams import DEFAULT_VEHICLE_ID
from services.runtime.params import build, check_type, defaults, format_value, param

__all__ = [
    "COMMON_DEFAULTS", "COMMON_ENV", "CONFIG_FILE_ENV", "DEFAULT_ZENOH_CONFIG",
    "ZENOH_CONFIG_DIR", "ArgumentParser", "BadFileError", "BadValueError", "CommonParams",
    "Config", "ConfigError", "UnknownKeyError", "UsageError", "add_common_args", "check_type",
    "env_name", "flatten", "load_config", "parse_args", "parse_sets", "parse_value",
    "resolve_zenoh_config",
]

#: Default Zenoh session config of a service.
DEFAULT_ZENOH_CONFIG = "deploy/zenoh/peer.json5"



@dataclass(frozen=True)
class CommonParams:
    """The keys every service has (``[common]`` in a config file)."""

    vehicle_id: str = param(DEFAULT_VEHICLE_ID, "", "vehicle id: the key chunk of every "
                            "stream, natnav/<vehicle_id>/...")
    zenoh_config: str = param(DEFAULT_ZENOH_CONFIG, "path", "Zenoh session config: a JSON5 "
                              "file, or a name in deploy/zenoh/ (peer, client, router)")
    connect: list[str] = param([], "endpoints", "Zenoh endpoints to connect to, e.g. "
                               "tcp/127.0.0.1:7447 (replace the session config's)")
    listen: list[str] = param([], "endpoints", "Zenoh endpoints to listen on (replace the "
                              "session config's)")
    name: str = param("", "", "node name in health and liveliness; empty = the service name")
    health_period_s: float = param(1.0, "s", "health publication period", gt=0.0)
    ros2: bool = param(False, "", "also present the node's streams as ROS 2 topics "
                       "(docs/ros2.md)")
    ros2_domain_id: int = param(0, "", "ROS_DOMAIN_ID of the ROS 2 side", ge=0)
    ros2_namespace: str = param("/natnav", "", "ROS 2 namespace of the node and its relative "
                                "topics")


#: Keys every service has, with their defaults.
COMMON_DEFAULTS: dict[str, Any] = defaults(CommonParams)

#: Environment variables of the common keys.
COMMON_ENV: dict[str, str] = {
    "vehicle_id": "NATNAV_VEHICLE_ID",
    "zenoh_config": "NATNAV_ZENOH_CONFIG",
    "connect": "NATNAV_CONNECT",
    "listen": "NATNAV_LISTEN",
    "name": "NATNAV_NAME",
    "health_period_s": "NATNAV_HEALTH_PERIOD_S",
    "ros2": "NATNAV_ROS2",
    "ros2_domain_id": "NATNAV_ROS2_DOMAIN_ID",
    "ros2_namespace": "NATNAV_ROS2_NAMESPACE",
}

#: Environment variable naming the TOML config file (when ``--config`` is not given).
CONFIG_FILE_ENV = "NATNAV_CONFIG"


class Config(Mapping[str, Any]):
    """Read-only mapping of dotted keys to values, with the layer each value came from.

    Attributes:
        service: the service name the config was loaded for.
    """

    def __init__(self, service: str, values: Mapping[str, Any], sources: Mapping[str, str]) -> None:
        self.service = service
        self._values = dict(values)
        self._sources = dict(sources)

    def __getitem__(self, key: str) -> Any:
        try:
            return self._values[key]
        except KeyError:
            raise KeyError(f"{self.service}: no config key {key!r}") from None

    def __iter__(self) -> Iterator[str]:
        return iter(self._values)

    def __len__(self) -> int:
        return len(self._values)

    def __repr__(self) -> str:
        return f"Config({self.service!r}, {self._values!r})"

    def source(self, key: str) -> str:
        """Layer that set ``key``: ``default``, ``file <path>``, ``env <VAR>`` or ``--set``."""
        return self._sources[key]

    def get_float(self, key: str) -> float:
        """Value of ``key`` as a float (the key's default must be a number)."""
        return float(self[key])

    def _typed(self, key: str, kind: type | tuple[type, ...], name: str) -> Any:
        value = self[key]
        if isinstance(value, bool) and kind is int or not isinstance(value, kind):
            raise BadValueError(f"{self.service}.{key}: {value!r} is not {name}", key=key,
                                where=self._sources.get(key, ""))
        return value

    def get_int(self, key: str) -> int:
        """Value of ``key`` as an int."""
        return int(self._typed(key, int, "an int"))

    def get_str(self, key: str) -> str:
        """Value of ``key`` as a str."""
        return str(self._typed(key, str, "a string"))

    def get_bool(self, key: str) -> bool:
        """Value of ``key`` as a bool."""
        return bool(self._typed(key, bool, "a bool"))

    def get_list(self, key: str) -> list[Any]:
        """Value of ``key`` as a list (a copy)."""
        return list(self._typed(key, list, "a list"))

    def build(self, schema: type) -> Any:
        """An instance of the dataclass ``schema`` from these values, checked (type,
        choices, bounds, the dataclass's own checks); keys of other schemas are ignored.

        Raises:
            BadValueError: naming the key and the layer it came from.
        """
        return build(schema, self._values, sources=self._sources)

    @property
    def vehicle_id(self) -> str:
        """The vehicle id (common key)."""
        return self.get_str("vehicle_id")

    @property
    def node_name(self) -> str:
        """Name used in health and liveliness: ``name`` if set, else the service name."""
        return self.get_str("name") or self.service

    def describe(self) -> str:
        """One line per key, ``key = value  # source``, sorted by key (TOML values, so the
        lines are a valid ``[<service>]`` table body)."""
        return "\n".join(
            f"{k} = {format_value(self._values[k])}  # {self._sources[k]}"
            for k in sorted(self._values)
        )


# --------------------------------------------------------------------------- helpers


def flatten(table: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    """Flatten nested mappings to dotted keys: ``{"a": {"b": 1}}`` -> ``{"a.b": 1}``."""
    out: dict[str, Any] = {}
    for key, value in table.items():
        full = f"{prefix}{key}"
        if isinstance(value, Mapping):
            out.update(flatten(value, full + "."))
        else:
            out[full] = value
    return out


def env_name(service: str, key: str) -> str:
    """Environment variable of ``key`` for ``service``: ``NATNAV_<SERVICE>_<KEY>``."""
    svc = service.upper().replace("-", "_")
    k = key.upper().replace(".", "__").replace("-", "_")
    return f"NATNAV_{svc}_{k}"


def parse_value(text: str, default: Any, key: str, origin: str) -> Any:
    """Parse ``text`` (from env or ``--set``) as a TOML value and check it against ``default``.

    Raises:
        BadValueError: naming ``key`` and ``origin`` when it does not fit.
    """
    try:
        value: Any = tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        if isinstance(default, str) or default is None:
            value = text
        elif isinstance(default, list):
            value = [part.strip() for part in text.split(",") if part.strip()]
        else:
            raise BadValueError(
                f"{key}: cannot parse {text!r} as {type(default).__name__}", key=key,
                where=origin) from None
    if isinstance(default, str) and not isinstance(value, str):
        value = text  # e.g. --set name=123 for a string key: take the text as written
    if isinstance(default, list) and isinstance(value, str):
        value = [value]
    return check_type(value, default, key, origin)


def resolve_zenoh_config(value: str | Path) -> Path:
    """Find a Zenoh JSON5 config: an existing path, a path relative to the installed tree
    (:data:`protocol.paths.INSTALL_ROOT`: ``deploy/zenoh/peer.json5``), or a name.

    ``"client"`` resolves to ``deploy/zenoh/client.json5``.

    Raises:
        BadFileError: when no such file exists.
    """
    p = Path(value).expanduser()
    candidates = [p]
    if not p.is_absolute():
        candidates.append(INSTALL_ROOT / p)
        if p.suffix == "" and len(p.parts) == 1:
            candidates.append(ZENOH_CONFIG_DIR / f"{p}.json5")
    for c in candidates:
        if c.is_file():
            return c.resolve()
    raise BadFileError(f"zenoh_config: no file {str(value)!r}", key="zenoh_config",
                       where="looked in " + ", ".join(str(c) for c in candidates))


class ArgumentParser(argparse.ArgumentParser):
    """An ``argparse.ArgumentParser`` that raises :class:`UsageError` instead of printing
    the usage and exiting, so a bad argument is one line like any other bad input.
    Sub-parsers (``add_subparsers``) are of this class too."""

    def error(self, message: str) -> NoReturn:
        raise UsageError(message, where=f"see {self.prog} --help")


def add_common_args(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """Add ``--config``, ``--set`` and the common flags to ``parser`` (returned).

    A parser that already has a ``--config`` of its own (``natnav router``: its Zenoh
    config) keeps it; the TOML file then comes from ``NATNAV_CONFIG`` only.
    """
    g = parser.add_argument_group("natnav runtime")
    if "--config" not in parser._option_string_actions:
        g.add_argument("--config", metavar="FILE", dest="config",
                       help="TOML config file ([common] + [<service>])")
    g.add_argument("--set", metavar="KEY=VALUE", action="append", default=[],
                   dest="set_", help="override one config key (TOML value); repeatable")
    g.add_argument("--vehicle-id", metavar="ID", help="vehicle id (key chunk)")
    g.add_argument("--zenoh-config", metavar="FILE", help="Zenoh JSON5 session config")
    g.add_argument("--connect", metavar="ENDPOINT", action="append",
                   help="Zenoh endpoint to connect to, e.g. tcp/127.0.0.1:7447; repeatable")
    g.add_argument("--listen", metavar="ENDPOINT", action="append",
                   help="Zenoh endpoint to listen on; repeatable")
    g.add_argument("--name", metavar="NAME", help="node name in health and liveliness")
    return parser


# --------------------------------------------------------------------------- loading


def load_config(
    service: str,
    defaults: Mapping[str, Any] | type,
    argv: Sequence[str] | None = None,
    *,
    environ: Mapping[str, str] | None = None,
) -> Config:
    """Load the layered config of ``service``.

    Args:
        service: service name (selects the file table and the env prefix).
        defaults: the service's own keys: its parameter dataclass (see
            :mod:`services.runtime.params`), or a ``{key: default}`` mapping (nested
            mappings flatten to dotted keys); the common keys are added.
        argv: command-line arguments (``--config``, ``--set``, common flags only);
            ``None`` means no command-line layer.
        environ: environment to read (default ``os.environ``).

    Raises:
        ConfigError: unknown key (:class:`UnknownKeyError`), wrong type or value
            (:class:`BadValueError`), unreadable file (:class:`BadFileError`), bad
            argument (:class:`UsageError`).
    """
    config, _ = parse_args(service, defaults, argv, environ=environ)
    return config


def _defaults_of(schema: Mapping[str, Any] | type) -> dict[str, Any]:
    if isinstance(schema, type):
        if not is_dataclass(schema):
            raise TypeError(f"{schema!r} is neither a mapping nor a dataclass type")
        return defaults(schema)
    return flatten(schema)


def _unknown(service: str, key: str, known: Sequence[str], origin: str) -> UnknownKeyError:
    close = difflib.get_close_matches(key, known, n=1, cutoff=0.75)
    hint = f", did you mean {close[0]!r}?" if close else f"; 'natnav {service} --help' lists them"
    return UnknownKeyError(f"unknown {service} config key {key!r}{hint}", key=key, where=origin)


def parse_args(
    service: str,
    defaults: Mapping[str, Any] | type,
    argv: Sequence[str] | None,
    *,
    parser: argparse.ArgumentParser | None = None,
    environ: Mapping[str, str] | None = None,
    flags: Mapping[str, str] | None = None,
) -> tuple[Config, argparse.Namespace]:
    """Like :func:`load_config`, for a service with its own extra arguments.

    ``parser`` (optional) holds the service's own arguments; the common ones are added
    to it. ``flags`` maps destinations of its own options (or positionals) to config
    keys: a value given on the command line sets the key (after ``--set``). Returns the config and the parsed namespace. Argument errors raise
    :class:`UsageError` with a parser of :class:`ArgumentParser` (the default); a plain
    ``argparse.ArgumentParser`` exits as usual (``SystemExit(2)``).
    """
    env = os.environ if environ is None else environ
    if parser is None:
        parser = ArgumentParser(prog=f"natnav {service}")
    add_common_args(parser)
    ns = parser.parse_args(list(argv or []))

    base = {**COMMON_DEFAULTS, **_defaults_of(defaults)}
    values: dict[str, Any] = {}
    sources: dict[str, str] = {}
    for key, value in base.items():
        values[key] = list(value) if isinstance(value, list) else value
        sources[key] = "default"

    def apply(key: str, value: Any, origin: str, parsed: bool) -> None:
        if key not in base:
            raise _unknown(service, key, list(base), origin)
        if parsed:
            values[key] = check_type(value, base[key], key, origin)
        else:
            values[key] = parse_value(str(value), base[key], key, origin)
        sources[key] = origin

    # file
    file_flag = ns.config if parser._option_string_actions["--config"].dest == "config" else None
    path = file_flag or env.get(CONFIG_FILE_ENV)
    if path:
        try:
            with open(path, "rb") as f:
                doc = tomllib.load(f)
        except OSError as exc:
            raise BadFileError(f"cannot read config file {path}: {exc.strerror or exc}",
                               where="--config" if file_flag else f"env {CONFIG_FILE_ENV}") from exc
        except tomllib.TOMLDecodeError as exc:
            raise BadFileError(f"config file {path} is not valid TOML: {exc}",
                               where="--config" if file_flag else f"env {CONFIG_FILE_ENV}") from exc
        for table in ("common", service):
            section = doc.get(table, {})
            if not isinstance(section, Mapping):
                raise BadFileError(f"[{table}] in {path} is not a table", where=f"file {path}")
            for key, value in flatten(section).items():
                apply(key, value, f"file {path} [{table}]", parsed=True)

    # environment: generic common variables, then NATNAV_<SERVICE>_<KEY>
    for key, var in COMMON_ENV.items():
        if var in env:
            apply(key, env[var], f"env {var}", parsed=False)
    prefix = env_name(service, "")
    by_var = {env_name(service, k): k for k in base}
    for var in sorted(env):
        if var.startswith(prefix):
            if var not in by_var:
                close = difflib.get_close_matches(var, list(by_var), n=1, cutoff=0.75)
                hint = f", did you mean {close[0]}?" if close else \
                    f"; 'natnav {service} --help' lists the keys"
                raise UnknownKeyError(f"environment variable {var} names no {service} config "
                                      f"key{hint}", key=var, where="environment")
            apply(by_var[var], env[var], f"env {var}", parsed=False)

    # command line
    for item in ns.set_:
        key, sep, text = item.partition("=")
        if not sep or not key.strip():
            raise UsageError(f"--set expects KEY=VALUE, got {item!r}", where="command line")
        apply(key.strip(), text.strip(), "--set", parsed=False)
    common_flags: dict[str, Any] = {
        "vehicle_id": ns.vehicle_id,
        "zenoh_config": ns.zenoh_config,
        "connect": ns.connect,
        "listen": ns.listen,
        "name": ns.name,
    }
    for key, value in common_flags.items():
        if value is not None:
            apply(key, value, f"--{key.replace('_', '-')}", parsed=True)
    for dest, key in (flags or {}).items():
        value = getattr(ns, dest, None)
        if value is not None:
            apply(key, value, _flag_name(parser, dest), parsed=True)
    return Config(service, values, sources), ns


def parse_sets(service: str, schema: Mapping[str, Any] | type, items: Sequence[str],
               origin: str = "--set") -> tuple[dict[str, Any], dict[str, str]]:
    """``KEY=VALUE`` items (TOML values) checked against the keys of ``schema``, for a
    tool that takes a service's keys without its layered config (``natnav eval --set``).

    Returns:
        ``{key: value}`` and ``{key: origin}`` (what :func:`~services.runtime.params.build`
        takes).

    Raises:
        UnknownKeyError, BadValueError, UsageError: naming the key and ``origin``.
    """
    base = _defaults_of(schema)
    values: dict[str, Any] = {}
    for item in items:
        key, sep, text = item.partition("=")
        key = key.strip()
        if not sep or not key:
            raise UsageError(f"{origin} expects KEY=VALUE, got {item!r}", where="command line")
        if key not in base:
            raise _unknown(service, key, list(base), origin)
        values[key] = parse_value(text.strip(), base[key], key, origin)
    return values, dict.fromkeys(values, origin)


def _flag_name(parser: argparse.ArgumentParser, dest: str) -> str:
    for action in parser._actions:
        if action.dest == dest:
            return action.option_strings[-1] if action.option_strings else \
                f"argument {action.metavar or dest}"
    return dest
