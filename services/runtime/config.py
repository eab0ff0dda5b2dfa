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
``None`` accepts any value. An unknown key, a bad type or a bad value raises
:class:`ConfigError` naming the key and the layer it came from.
"""

from __future__ import annotations

import argparse
import os
import tomllib
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any, NoReturn

from protocol.paths import INSTALL_ROOT, ZENOH_CONFIG_DIR
from protocol.streams import DEFAULT_VEHICLE_ID

#: Default Zenoh session config of a service.
DEFAULT_ZENOH_CONFIG = "deploy/zenoh/peer.json5"

#: Keys every service has, with their defaults.
COMMON_DEFAULTS: dict[str, Any] = {
    "vehicle_id": DEFAULT_VEHICLE_ID,  # str: key chunk natnav/<vehicle_id>/...
    "zenoh_config": DEFAULT_ZENOH_CONFIG,  # str: path (or name in deploy/zenoh/) of a JSON5 file
    "connect": [],  # list[str]: Zenoh endpoints to connect to, e.g. tcp/127.0.0.1:7447
    "listen": [],  # list[str]: Zenoh endpoints to listen on
    "name": "",  # str: name in health / liveliness; "" = the service name
    "health_period_s": 1.0,  # float: health publication period, s
    "ros2": False,  # bool: also present the node's streams as ROS 2 topics (docs/ros2.md)
    "ros2_domain_id": 0,  # int: ROS_DOMAIN_ID of the ROS 2 side
    "ros2_namespace": "/natnav",  # str: ROS 2 namespace of the node and its relative topics
}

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


class ConfigError(ValueError):
    """A configuration value is unknown, of the wrong type, or unreadable."""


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

    def get_int(self, key: str) -> int:
        """Value of ``key`` as an int."""
        value = self[key]
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{self.service}.{key}: {value!r} is not an int")
        return value

    def get_str(self, key: str) -> str:
        """Value of ``key`` as a str."""
        value = self[key]
        if not isinstance(value, str):
            raise ConfigError(f"{self.service}.{key}: {value!r} is not a string")
        return value

    def get_bool(self, key: str) -> bool:
        """Value of ``key`` as a bool."""
        value = self[key]
        if not isinstance(value, bool):
            raise ConfigError(f"{self.service}.{key}: {value!r} is not a bool")
        return value

    def get_list(self, key: str) -> list[Any]:
        """Value of ``key`` as a list (a copy)."""
        value = self[key]
        if not isinstance(value, list):
            raise ConfigError(f"{self.service}.{key}: {value!r} is not a list")
        return list(value)

    @property
    def vehicle_id(self) -> str:
        """The vehicle id (common key)."""
        return self.get_str("vehicle_id")

    @property
    def node_name(self) -> str:
        """Name used in health and liveliness: ``name`` if set, else the service name."""
        return self.get_str("name") or self.service

    def describe(self) -> str:
        """One line per key: ``key = value  # source``, sorted by key."""
        return "\n".join(
            f"{k} = {self._values[k]!r}  # {self._sources[k]}" for k in sorted(self._values)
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
        ConfigError: naming ``key`` and ``origin`` when it does not fit.
    """
    try:
        value: Any = tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        if isinstance(default, str) or default is None:
            value = text
        elif isinstance(default, list):
            value = [part.strip() for part in text.split(",") if part.strip()]
        else:
            raise ConfigError(
                f"{key}: cannot parse {text!r} from {origin} as {type(default).__name__}"
            ) from None
    if isinstance(default, str) and not isinstance(value, str):
        value = text  # e.g. --set name=123 for a string key: take the text as written
    if isinstance(default, list) and isinstance(value, str):
        value = [value]
    return check_type(value, default, key, origin)


def check_type(value: Any, default: Any, key: str, origin: str) -> Any:
    """Return ``value`` if it has the type of ``default`` (ints widen to float).

    Raises:
        ConfigError: naming ``key``, the expected type and ``origin``.
    """
    if default is None:
        return value
    if isinstance(default, bool):
        ok = isinstance(value, bool)
    elif isinstance(default, int):
        ok = isinstance(value, int) and not isinstance(value, bool)
    elif isinstance(default, float):
        ok = isinstance(value, int | float) and not isinstance(value, bool)
        if ok:
            value = float(value)
    elif isinstance(default, list):
        ok = isinstance(value, list)
        if ok and default:
            proto = default[0]
            value = [check_type(v, proto, f"{key}[{i}]", origin) for i, v in enumerate(value)]
    else:
        ok = isinstance(value, type(default))
    if not ok:
        raise ConfigError(
            f"{key}: expected {type(default).__name__}, got {type(value).__name__} "
            f"{value!r} from {origin}"
        )
    return value


def resolve_zenoh_config(value: str | Path) -> Path:
    """Find a Zenoh JSON5 config: an existing path, a path relative to the installed tree
    (:data:`protocol.paths.INSTALL_ROOT`: ``deploy/zenoh/peer.json5``), or a name.

    ``"client"`` resolves to ``deploy/zenoh/client.json5``.

    Raises:
        ConfigError: when no such file exists.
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
    raise ConfigError(f"zenoh_config: no file {str(value)!r} (looked in {[str(c) for c in candidates]})")


class _RaisingParser(argparse.ArgumentParser):
    """An ArgumentParser that raises ConfigError instead of exiting."""

    def error(self, message: str) -> NoReturn:
        raise ConfigError(f"{self.prog}: {message}")


def add_common_args(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """Add ``--config``, ``--set`` and the common flags to ``parser`` (returned)."""
    g = parser.add_argument_group("natnav runtime")
    g.add_argument("--config", metavar="FILE", help="TOML config file ([common] + [<service>])")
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
    defaults: Mapping[str, Any],
    argv: Sequence[str] | None = None,
    *,
    environ: Mapping[str, str] | None = None,
) -> Config:
    """Load the layered config of ``service``.

    Args:
        service: service name (selects the file table and the env prefix).
        defaults: the service's own keys and defaults (nested mappings flatten to
            dotted keys); the common keys are added.
        argv: command-line arguments (``--config``, ``--set``, common flags only);
            ``None`` means no command-line layer.
        environ: environment to read (default ``os.environ``).

    Raises:
        ConfigError: unknown key, wrong type, unreadable file, bad argument.
    """
    config, _ = parse_args(service, defaults, argv, environ=environ)
    return config


def parse_args(
    service: str,
    defaults: Mapping[str, Any],
    argv: Sequence[str] | None,
    *,
    parser: argparse.ArgumentParser | None = None,
    environ: Mapping[str, str] | None = None,
) -> tuple[Config, argparse.Namespace]:
    """Like :func:`load_config`, for a service with its own extra arguments.

    ``parser`` (optional) holds the service's own arguments; the common ones are added
    to it. Returns the config and the parsed namespace. With a caller-supplied parser,
    argparse errors exit as usual (``SystemExit(2)``); without one they raise
    :class:`ConfigError`.
    """
    env = os.environ if environ is None else environ
    if parser is None:
        parser = _RaisingParser(prog=f"natnav {service}")
    add_common_args(parser)
    ns = parser.parse_args(list(argv or []))

    base = flatten({**COMMON_DEFAULTS, **dict(defaults)})
    values: dict[str, Any] = {}
    sources: dict[str, str] = {}
    for key, value in base.items():
        values[key] = list(value) if isinstance(value, list) else value
        sources[key] = "default"

    def apply(key: str, value: Any, origin: str, parsed: bool) -> None:
        if key not in base:
            known = ", ".join(sorted(base))
            raise ConfigError(f"{service}: unknown config key {key!r} from {origin} (known: {known})")
        if parsed:
            values[key] = check_type(value, base[key], key, origin)
        else:
            values[key] = parse_value(str(value), base[key], key, origin)
        sources[key] = origin

    # file
    path = ns.config or env.get(CONFIG_FILE_ENV)
    if path:
        try:
            with open(path, "rb") as f:
                doc = tomllib.load(f)
        except OSError as exc:
            raise ConfigError(f"{service}: cannot read config file {path}: {exc}") from exc
        except tomllib.TOMLDecodeError as exc:
            raise ConfigError(f"{service}: config file {path} is not valid TOML: {exc}") from exc
        for table in ("common", service):
            section = doc.get(table, {})
            if not isinstance(section, Mapping):
                raise ConfigError(f"{service}: [{table}] in {path} is not a table")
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
                raise ConfigError(
                    f"{service}: environment variable {var} names no config key "
                    f"(known: {', '.join(sorted(by_var))})"
                )
            apply(by_var[var], env[var], f"env {var}", parsed=False)

    # command line
    for item in ns.set_:
        key, sep, text = item.partition("=")
        if not sep or not key.strip():
            raise ConfigError(f"{service}: --set expects KEY=VALUE, got {item!r}")
        apply(key.strip(), text.strip(), "--set", parsed=False)
    flags: dict[str, Any] = {
        "vehicle_id": ns.vehicle_id,
        "zenoh_config": ns.zenoh_config,
        "connect": ns.connect,
        "listen": ns.listen,
        "name": ns.name,
    }
    for key, value in flags.items():
        if value is not None:
            apply(key, value, f"--{key.replace('_', '-')}", parsed=True)
    return Config(service, values, sources), ns
