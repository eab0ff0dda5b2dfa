"""One command-line shape for every natnav service, and one way to fail.

A service declares its parameters once, as a dataclass (:mod:`services.runtime.params`),
and its entry point is::

    @entry_point("mapper")
    def cli(argv: list[str]) -> int:
        config, _ = service_args("mapper", MapperParams, argv, description=__doc__)
        return main(config)

:func:`service_args` builds the parser: the service's own arguments (``parser=``, an
:class:`~services.runtime.config.ArgumentParser` holding them), the runtime's common
flags (``--config FILE``, ``--set KEY=VALUE``, ``--vehicle-id``, ``--zenoh-config``,
``--connect``, ``--listen``, ``--name``), ``--print-config`` (the resolved value and
layer of every key, then exit 0), and a ``--help`` that lists every key with its
default, unit, allowed values and meaning, generated from the dataclass. ``flags=``
maps the destinations of the service's own options (or positionals) to config keys,
set in the command-line layer. Layers, lowest first: defaults < file < environment <
command line (``docs/runtime.md``).

:func:`entry_point` is the one place a command fails: any
:class:`~protocol.errors.NatnavError` (a bad config key, value or file, an unreadable
map, a session that cannot open, ...) becomes one line on stderr,
``natnav CMD: what is wrong (where)``, and exit status :data:`EXIT_BAD_INPUT` (2).
"""

from __future__ import annotations

import argparse
import functools
import sys
from collections.abc import Callable, Mapping, Sequence
from typing import IO, Any, TypeVar, cast

from protocol.errors import NatnavError
from services.runtime.config import (
    COMMON_ENV,
    CONFIG_FILE_ENV,
    ArgumentParser,
    CommonParams,
    Config,
    env_name,
    parse_args,
)
from services.runtime.params import help_text

__all__ = ["EXIT_BAD_INPUT", "entry_point", "keys_help", "report", "service_args",
           "service_parser"]

#: Exit status of a command stopped by bad input (config, file, endpoint, argument).
EXIT_BAD_INPUT = 2

Cli = TypeVar("Cli", bound=Callable[..., int])


def report(command: str, exc: BaseException, stream: IO[str] | None = None) -> None:
    """Write ``natnav COMMAND: <exc>`` as one line (newlines in the message folded)."""
    text = " ".join(str(exc).split()) or type(exc).__name__
    out = sys.stderr if stream is None else stream
    out.write(f"natnav {command}: {text}\n")
    out.flush()


def entry_point(command: str) -> Callable[[Cli], Cli]:
    """Decorate the ``cli(argv) -> int`` of ``natnav COMMAND``: a :class:`NatnavError`
    anywhere below becomes one line on stderr and exit status 2; ``SystemExit`` from
    argparse (``--help``) becomes its return code."""

    def decorate(fn: Cli) -> Cli:
        @functools.wraps(fn)
        def wrapper(*args: Any, **kwargs: Any) -> int:
            try:
                return int(fn(*args, **kwargs))
            except NatnavError as exc:
                report(command, exc)
                return EXIT_BAD_INPUT
            except SystemExit as exc:
                if exc.code is None or isinstance(exc.code, int):
                    return int(exc.code or 0)
                raise

        return cast(Cli, wrapper)

    return decorate


def keys_help(service: str, schema: type | None) -> str:
    """The key section of ``--help``: the service's keys, the common ones, the layers."""
    lines = []
    if schema is not None:
        lines += [f"config keys (--set KEY=VALUE; env {env_name(service, '<KEY>')}; "
                  f"[{service}] in a --config file):", help_text(schema), ""]
    lines += [f"common keys (every service; [common] in a --config file; env "
              f"{', '.join(COMMON_ENV.values())}):", help_text(CommonParams), "",
              f"layers, lowest first: defaults < --config FILE (or env {CONFIG_FILE_ENV}) < "
              f"environment < command line (--set and the flags).",
              "--print-config shows the value of every key and the layer it came from."]
    return "\n".join(lines)


def service_parser(service: str, schema: type | None, *, description: str = "",
                   parser: argparse.ArgumentParser | None = None) -> argparse.ArgumentParser:
    """The parser of ``natnav SERVICE``: ``parser`` (its own arguments) or a new one, with
    ``--print-config`` and the generated key list as the epilog of ``--help``; the common
    runtime flags are added by :func:`~services.runtime.config.parse_args`."""
    p = parser if parser is not None else ArgumentParser(prog=f"natnav {service}")
    if description and not p.description:
        p.description = description.strip().split("\n\n")[0]
    p.formatter_class = argparse.RawDescriptionHelpFormatter
    p.epilog = keys_help(service, schema) + (f"\n\n{p.epilog}" if p.epilog else "")
    p.add_argument("--print-config", action="store_true",
                   help="print every key's resolved value and the layer it came from, "
                        "then exit")
    return p


def service_args(
    service: str,
    schema: type | None,
    argv: Sequence[str],
    *,
    description: str = "",
    parser: argparse.ArgumentParser | None = None,
    flags: Mapping[str, str] | None = None,
    environ: Mapping[str, str] | None = None,
) -> tuple[Config, argparse.Namespace]:
    """Parse ``argv`` of ``natnav SERVICE`` into its layered config (checked against
    ``schema``) and the namespace of its own arguments.

    ``--print-config`` prints the config and raises ``SystemExit(0)`` (which
    :func:`entry_point` returns as 0), as ``--help`` does.

    Raises:
        ConfigError: unknown key, bad value (the schema's checks included), unreadable
            file, bad argument; each names the key or file and the layer.
    """
    p = service_parser(service, schema, description=description, parser=parser)
    config, ns = parse_args(service, schema or {}, argv, parser=p, environ=environ,
                            flags=flags)
    if schema is not None:
        config.build(schema)  # every value checked before anything opens
    if ns.print_config:
        sys.stdout.write(config.describe() + "\n")
        sys.stdout.flush()
        raise SystemExit(0)
    return config, ns
