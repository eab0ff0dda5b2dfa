"""Launch profiles: TOML files in ``deploy/profiles/`` naming the services of a stack.

Pure: :func:`parse_profile` turns a parsed TOML document into a :class:`Profile`;
:func:`load_profile` reads the file. Format (every key but ``services`` optional)::

    [profile]
    description = "two heartbeats behind a router"
    vehicle_id = "ute1"                  # NATNAV_VEHICLE_ID of every service
    endpoint = "tcp/127.0.0.1:7447"      # hub endpoint: services connect here
    router = true                        # launch `natnav router --listen <endpoint>` first
    zenoh_config = "client"              # session config of the services
    ros2 = false                         # every service presents ROS 2 (NATNAV_ROS2)

    [defaults]                           # per-service keys, for every service
    restart = "on-failure"               # "always" | "on-failure" | "never"
    backoff_initial_s = 0.5              # first restart delay, s (doubles per failure)
    backoff_max_s = 10.0                 # longest restart delay, s
    backoff_reset_s = 10.0               # a run this long resets the delay, s
    stop_timeout_s = 3.0                 # SIGINT -> SIGTERM after this, s

    [[services]]
    name = "hb1"                         # node name (NATNAV_NAME), unique
    command = ["heartbeat"]              # natnav subcommand and its arguments
    # argv = ["{python}", "-m", "x"]     # ... or any program (placeholders below)
    set = { exit_after_s = 0.0 }         # config overrides, passed as --set key=value
    env = { NATNAV_HEARTBEAT_EXIT_CODE = "3" }   # extra environment

Placeholders in ``command`` / ``argv`` items: ``{python}`` (the launcher's Python),
``{endpoint}``, ``{vehicle_id}``, ``{name}``, ``{repo}`` (the installed tree,
:data:`protocol.paths.INSTALL_ROOT`: the checkout, or site-packages from the wheel).
"""

from __future__ import annotations

import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from protocol.errors import BadFileError
from protocol.paths import PROFILE_DIR
from protocol.streams import DEFAULT_VEHICLE_ID

#: Restart policies.
RESTART_POLICIES = ("always", "on-failure", "never")
#: Default hub endpoint of a stack (the natnav default router port).
DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
#: Name of the router service the launcher adds when ``router = true``.
ROUTER_NAME = "router"

_SERVICE_DEFAULTS: dict[str, Any] = {
    "restart": "on-failure",
    "backoff_initial_s": 0.5,
    "backoff_max_s": 10.0,
    "backoff_reset_s": 10.0,
    "stop_timeout_s": 3.0,
}
_PROFILE_KEYS = {"description", "vehicle_id", "endpoint", "router", "zenoh_config", "ros2"}
_SERVICE_KEYS = {"name", "command", "argv", "set", "env", *_SERVICE_DEFAULTS}


class ProfileError(BadFileError):
    """A launch profile is missing, unreadable or invalid (the message names the key)."""


@dataclass(frozen=True)
class ServiceSpec:
    """One service of a profile.

    Attributes:
        name: unique name; the node name of the process (``NATNAV_NAME``).
        argv: program and arguments, placeholders not yet filled.
        natnav: True when ``argv`` is a natnav subcommand (run as
            ``{python} -m services.cli <argv>``).
        overrides: config overrides, passed as ``--set key=value``.
        env: extra environment variables.
        restart: ``always``, ``on-failure`` or ``never``.
        backoff_initial_s, backoff_max_s: restart delay bounds, s.
        backoff_reset_s: a run at least this long resets the delay, s.
        stop_timeout_s: time between SIGINT and SIGTERM at stop, s.
    """

    name: str
    argv: tuple[str, ...]
    natnav: bool = True
    overrides: dict[str, Any] = field(default_factory=dict)
    env: dict[str, str] = field(default_factory=dict)
    restart: str = "on-failure"
    backoff_initial_s: float = 0.5
    backoff_max_s: float = 10.0
    backoff_reset_s: float = 10.0
    stop_timeout_s: float = 3.0


@dataclass(frozen=True)
class Profile:
    """A parsed launch profile (see the module docstring for the format)."""

    name: str
    services: tuple[ServiceSpec, ...]
    description: str = ""
    vehicle_id: str = DEFAULT_VEHICLE_ID
    endpoint: str = DEFAULT_ENDPOINT
    router: bool = True
    zenoh_config: str = "client"
    ros2: bool = False
    path: Path | None = None

    def service(self, name: str) -> ServiceSpec:
        """The service ``name``; raises KeyError naming the known ones."""
        for s in self.services:
            if s.name == name:
                return s
        raise KeyError(f"profile {self.name}: no service {name!r}; has {[s.name for s in self.services]}")


def resolve_profile(name_or_path: str | Path) -> Path:
    """A profile file: an existing path, or a name in ``deploy/profiles/`` (``.toml`` optional)."""
    p = Path(name_or_path).expanduser()
    candidates = [p, PROFILE_DIR / p, PROFILE_DIR / f"{p}.toml"]
    for c in candidates:
        if c.is_file():
            return c
    known = sorted(x.stem for x in PROFILE_DIR.glob("*.toml"))
    raise ProfileError(f"no launch profile {str(name_or_path)!r} (known in {PROFILE_DIR}: {known})")


def load_profile(name_or_path: str | Path) -> Profile:
    """Read and parse a profile (see :func:`resolve_profile` for the lookup)."""
    path = resolve_profile(name_or_path)
    try:
        with open(path, "rb") as f:
            doc = tomllib.load(f)
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
        what = "not UTF-8 text" if isinstance(exc, UnicodeDecodeError) else str(exc)
        raise ProfileError(f"cannot read launch profile {path}: {what}") from None
    return parse_profile(doc, name=path.stem, path=path)


def _typed(table: Mapping[str, Any], key: str, kind: type | tuple[type, ...], where: str) -> Any:
    value = table[key]
    if isinstance(value, bool) and kind in (int, float, (int, float)):
        raise ProfileError(f"{where}.{key}: expected a number, got {value!r}")
    if not isinstance(value, kind):
        name = kind.__name__ if isinstance(kind, type) else "/".join(k.__name__ for k in kind)
        raise ProfileError(f"{where}.{key}: expected {name}, got {type(value).__name__} {value!r}")
    return value


def parse_profile(doc: Mapping[str, Any], *, name: str, path: Path | None = None) -> Profile:
    """Build a :class:`Profile` from a TOML document (pure).

    Raises:
        ProfileError: naming the offending key.
    """
    unknown = set(doc) - {"profile", "defaults", "services"}
    if unknown:
        raise ProfileError(f"profile {name}: unknown top-level keys {sorted(unknown)}")
    head = doc.get("profile", {})
    if not isinstance(head, Mapping):
        raise ProfileError(f"profile {name}: [profile] must be a table")
    bad = set(head) - _PROFILE_KEYS
    if bad:
        raise ProfileError(f"profile {name}: unknown keys in [profile]: {sorted(bad)}")
    where = f"{name}.profile"
    kwargs: dict[str, Any] = {}
    for key, kind in (("description", str), ("vehicle_id", str), ("endpoint", str),
                      ("router", bool), ("zenoh_config", str), ("ros2", bool)):
        if key in head:
            kwargs[key] = _typed(head, key, kind, where)

    defaults = dict(_SERVICE_DEFAULTS)
    table = doc.get("defaults", {})
    if not isinstance(table, Mapping):
        raise ProfileError(f"profile {name}: [defaults] must be a table")
    for key in table:
        if key not in _SERVICE_DEFAULTS:
            raise ProfileError(f"profile {name}: unknown key defaults.{key}")
    defaults.update(table)

    entries = doc.get("services", [])
    if not isinstance(entries, list) or not entries:
        raise ProfileError(f"profile {name}: needs at least one [[services]] entry")
    specs: list[ServiceSpec] = []
    seen: set[str] = set()
    for i, entry in enumerate(entries):
        specs.append(_parse_service(entry, defaults, f"{name}.services[{i}]"))
        if specs[-1].name in seen or specs[-1].name == ROUTER_NAME and kwargs.get("router", True):
            raise ProfileError(f"profile {name}: duplicate or reserved service name {specs[-1].name!r}")
        seen.add(specs[-1].name)
    return Profile(name=name, services=tuple(specs), path=path, **kwargs)


def _parse_service(entry: Any, defaults: Mapping[str, Any], where: str) -> ServiceSpec:
    if not isinstance(entry, Mapping):
        raise ProfileError(f"{where}: must be a table")
    bad = set(entry) - _SERVICE_KEYS
    if bad:
        raise ProfileError(f"{where}: unknown keys {sorted(bad)}")
    if "name" not in entry:
        raise ProfileError(f"{where}.name: missing")
    svc_name = _typed(entry, "name", str, where)
    where = f"{where}({svc_name})"
    if ("command" in entry) == ("argv" in entry):
        raise ProfileError(f"{where}: give exactly one of command (natnav subcommand) or argv")
    key = "command" if "command" in entry else "argv"
    argv = _typed(entry, key, list, where)
    if not argv or not all(isinstance(a, str) for a in argv):
        raise ProfileError(f"{where}.{key}: must be a non-empty list of strings")
    overrides = dict(_typed(entry, "set", dict, where)) if "set" in entry else {}
    env = dict(_typed(entry, "env", dict, where)) if "env" in entry else {}
    for k, v in env.items():
        if not isinstance(v, str):
            raise ProfileError(f"{where}.env.{k}: must be a string, got {v!r}")
    merged = {**defaults, **{k: entry[k] for k in _SERVICE_DEFAULTS if k in entry}}
    restart = merged["restart"]
    if restart not in RESTART_POLICIES:
        raise ProfileError(f"{where}.restart: {restart!r} is not one of {RESTART_POLICIES}")
    numbers = {}
    for k in ("backoff_initial_s", "backoff_max_s", "backoff_reset_s", "stop_timeout_s"):
        numbers[k] = float(_typed(merged, k, (int, float), where))
        if numbers[k] < 0:
            raise ProfileError(f"{where}.{k}: must be >= 0, got {numbers[k]}")
    return ServiceSpec(
        name=svc_name, argv=tuple(argv), natnav=key == "command", overrides=overrides,
        env=env, restart=restart, **numbers,
    )
