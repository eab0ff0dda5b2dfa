"""Parameters declared once: a frozen dataclass per service, with unit, meaning and default.

Declare each parameter with :func:`param` (a ``dataclasses.field`` carrying metadata),
group with :func:`nested` (a dataclass inside, its keys prefixed), and mark fields that
are not config keys (set by the node from another key) with :func:`derived`::

    @dataclass(frozen=True)
    class MapperParams:
        map_path: str = param("", "path", "SQLite map file (natnav map build -o)")
        watch_period_s: float = param(1.0, "s", "how often the map version is checked", gt=0)

From the dataclass come the service's config defaults (:func:`defaults`), the checked
construction from a layered config (:func:`build`), ``--help`` (:func:`help_text`),
and the docs tables (:func:`markdown_table`). Every field must be declared with one of
the three helpers (:func:`specs` raises ``TypeError`` otherwise), so no parameter is
without a unit and a meaning.

A config key is the field name, or ``key=`` when the config shows the value in another
unit than the core (``shown=``: e.g. a core field in rad shown as ``..._deg`` in deg).
Value types: bool, int, float, str, ``Literal[...]`` of str (choices), tuples and lists
of those (lists in the config). Pure: no I/O, no clock, no environment.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import textwrap
import typing
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, fields, is_dataclass
from typing import Any

from protocol.errors import BadValueError, ConfigError, NatnavError
from protocol.vehicle import DEFAULT_PROFILE

#: Metadata key of the declarations below.
META = "natnav.param"


@dataclass(frozen=True)
class Shown:
    """How a field is shown in the config when that differs from the core's value.

    Attributes:
        unit: the unit in the config (``deg``).
        to_config: core value -> config value (``math.degrees``).
        from_config: config value -> core value (``math.radians``).
    """

    unit: str
    to_config: Callable[[Any], Any]
    from_config: Callable[[Any], Any]


#: A core value in rad, shown in deg.
DEG = Shown("deg", math.degrees, math.radians)


@dataclass(frozen=True)
class ParamInfo:
    """The declaration of one parameter (see :func:`param`)."""

    unit: str
    doc: str
    key: str | None = None
    shown: Shown | None = None
    choices: tuple[Any, ...] | None = None
    gt: float | None = None
    ge: float | None = None
    lt: float | None = None
    le: float | None = None


@dataclass(frozen=True)
class Nested:
    """A dataclass field whose own fields are keys, each prefixed with ``prefix``."""

    prefix: str
    doc: str = ""


@dataclass(frozen=True)
class Derived:
    """A field that is not a config key: the node sets it (from the key ``source``)."""

    doc: str


def param(
    default: Any,
    unit: str,
    doc: str,
    *,
    key: str | None = None,
    shown: Shown | None = None,
    choices: Sequence[Any] | None = None,
    gt: float | None = None,
    ge: float | None = None,
    lt: float | None = None,
    le: float | None = None,
) -> Any:
    """A dataclass field that is a config key.

    Args:
        default: the default in the core's unit (a list is copied per instance).
        unit: the core's unit (``m``, ``s``, ``rad``, ``m/s``, ``Hz``; "" when none);
            write the unit in the name too where it has one (``range_std_m``).
        doc: what it means, one or two sentences; thresholds say their sense.
        key: the config key when it differs from the field name (e.g. ``steer_std_deg``
            for the field ``steer_std_rad`` with ``shown=DEG``).
        shown: how the config shows the value (unit and conversions), e.g. :data:`DEG`.
        choices: allowed values (a ``Literal`` type gives them too).
        gt, ge, lt, le: bounds of a number (of each element of a sequence), in the
            config's unit.
    """
    info = ParamInfo(unit, doc, key, shown, tuple(choices) if choices is not None else None,
                     gt, ge, lt, le)
    if isinstance(default, list | dict | set):
        return field(default_factory=functools.partial(_copy, default), metadata={META: info})
    return field(default=default, metadata={META: info})


def _copy(value: Any) -> Any:
    return type(value)(value)


def nested(cls: type, prefix: str = "", doc: str = "") -> Any:
    """A dataclass field holding a ``cls`` whose fields are keys prefixed by ``prefix``.

    ``prefix`` is prepended as written: ``"can."`` gives dotted keys (``can.bitrate``,
    a ``[gateway.can]`` table in a file), ``"map_"`` flat ones, ``""`` the field names.
    """
    return field(default_factory=cls, metadata={META: Nested(prefix, doc)})


def derived(doc: str, *, default: Any = dataclasses.MISSING,
            factory: Callable[[], Any] | None = None) -> Any:
    """A dataclass field that is not a config key (``doc`` says where it comes from), with
    a ``default`` or a ``factory``."""
    if factory is not None:
        return field(default_factory=factory, metadata={META: Derived(doc)})
    return field(default=default, metadata={META: Derived(doc)})


def vehicle_profile_param(use: str) -> Any:
    """The ``vehicle_profile`` key of a service that needs the vehicle (one declaration
    for all); ``use`` says what the service takes from the profile."""
    return param(DEFAULT_PROFILE, "", "vehicle profile: a name in protocol/vehicles/ or a path "
                 f"to a TOML file; {use}")


@dataclass(frozen=True)
class ParamSpec:
    """One config key of a schema, flattened.

    Attributes:
        key: the config key (``can.bitrate``, ``steer_std_deg``).
        path: attribute names from the schema down to the field.
        default: the default as the config shows it (list for a tuple, deg for ``DEG``).
        kind: the config type, for help (``float``, ``list[float]``, ``str``).
        unit: the config's unit ("" when none).
        doc: the meaning.
        choices: the allowed values, or None.
        info: the declaration.
        hint: the field's type in the core.
    """

    key: str
    path: tuple[str, ...]
    default: Any
    kind: str
    unit: str
    doc: str
    choices: tuple[Any, ...] | None
    info: ParamInfo
    hint: Any

    def bounds_text(self) -> str:
        """The bounds as text: ``> 0``, ``0 < x <= 1``, or ""."""
        i = self.info
        lo = ("<", i.gt) if i.gt is not None else ("<=", i.ge) if i.ge is not None else None
        hi = ("<", i.lt) if i.lt is not None else ("<=", i.le) if i.le is not None else None
        if lo and hi:
            return f"{format_value(lo[1])} {lo[0]} x {hi[0]} {format_value(hi[1])}"
        if lo:
            return f"{'>' if lo[0] == '<' else '>='} {format_value(lo[1])}"
        if hi:
            return f"{hi[0]} {format_value(hi[1])}"
        return ""

    def constraint_text(self) -> str:
        """Choices or bounds as text (for help and docs), or ""."""
        if self.choices is not None:
            return "one of " + ", ".join(format_value(c) for c in self.choices)
        return self.bounds_text()


def format_value(value: Any) -> str:
    """A config value as TOML would write it: ``"x"``, ``true``, ``0.05``, ``[1.0, 2.0]``."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(value, float):
        return repr(value)  # the shortest text that reads back the same float (inf, nan too)
    if isinstance(value, list | tuple):
        return "[" + ", ".join(format_value(v) for v in value) + "]"
    if isinstance(value, Mapping):
        return "{" + ", ".join(f"{k} = {format_value(v)}" for k, v in value.items()) + "}"
    return str(value)


def _round(value: Any) -> Any:
    """Floats to 12 significant digits (so degrees(radians(0.7)) shows as 0.7)."""
    if isinstance(value, float) and math.isfinite(value):
        return float(f"{value:.12g}")
    if isinstance(value, list | tuple):
        return [_round(v) for v in value]
    return value


def _kind(hint: Any) -> tuple[str, tuple[Any, ...] | None]:
    """(config type name, Literal choices or None) of a type hint."""
    origin = typing.get_origin(hint)
    if origin is typing.Literal:
        args = typing.get_args(hint)
        return type(args[0]).__name__, args
    if origin in (tuple, list):
        items = [a for a in typing.get_args(hint) if a is not Ellipsis]
        inner = _kind(items[0])[0] if items else "any"
        return f"list[{inner}]", None
    if isinstance(hint, type):
        return hint.__name__, None
    return str(hint), None


@functools.cache
def specs(schema: type, prefix: str = "") -> tuple[ParamSpec, ...]:
    """Every config key of ``schema`` (a dataclass type), nested ones flattened, in order.

    Raises:
        TypeError: a field is declared without :func:`param`, :func:`nested` or
            :func:`derived`, or two fields give the same key.
    """
    if not (isinstance(schema, type) and is_dataclass(schema)):
        raise TypeError(f"{schema!r} is not a dataclass type")
    hints = typing.get_type_hints(schema)
    out: list[ParamSpec] = []
    for f in fields(schema):
        meta = f.metadata.get(META)
        if isinstance(meta, Derived):
            continue
        if isinstance(meta, Nested):
            sub = hints[f.name]
            out += [dataclasses.replace(s, path=(f.name, *s.path))
                    for s in specs(sub, prefix + meta.prefix)]
            continue
        if not isinstance(meta, ParamInfo):
            raise TypeError(f"{schema.__name__}.{f.name}: declare it with param(), nested() or "
                            "derived() (every parameter has a unit, a meaning and a default)")
        default = _field_default(f)
        if meta.shown is not None:
            default = meta.shown.to_config(default)
        hint = hints[f.name]
        kind, literal = _kind(hint)
        default = _round(list(default) if isinstance(default, tuple) else default)
        out.append(ParamSpec(
            key=prefix + (meta.key or f.name), path=(f.name,), default=default, kind=kind,
            unit=meta.shown.unit if meta.shown is not None else meta.unit, doc=meta.doc,
            choices=meta.choices if meta.choices is not None else literal, info=meta, hint=hint))
    keys = [s.key for s in out]
    dup = {k for k in keys if keys.count(k) > 1}
    if dup:
        raise TypeError(f"{schema.__name__}: duplicate config keys {sorted(dup)}")
    return tuple(out)


def _field_default(f: dataclasses.Field[Any]) -> Any:
    if f.default_factory is not dataclasses.MISSING:
        return f.default_factory()
    return f.default


def defaults(schema: type) -> dict[str, Any]:
    """``{key: default}`` of every key of ``schema``, as the config shows them (fresh lists)."""
    return {s.key: list(s.default) if isinstance(s.default, list) else s.default
            for s in specs(schema)}


def check_type(value: Any, default: Any, key: str, origin: str) -> Any:
    """Return ``value`` if it has the type of ``default`` (ints widen to float).

    A default of ``None`` accepts anything; a list default checks each element against
    its first element (an empty list accepts any list).

    Raises:
        BadValueError: naming ``key``, the expected type and ``origin``.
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
    elif isinstance(default, list | tuple):
        ok = isinstance(value, list | tuple)
        if ok:
            value = list(value)
            if default:
                proto = default[0]
                value = [check_type(v, proto, f"{key}[{i}]", origin) for i, v in enumerate(value)]
    else:
        ok = isinstance(value, type(default))
    if not ok:
        raise BadValueError(
            f"{key}: expected {type(default).__name__}, got {type(value).__name__} {value!r}",
            key=key, where=origin)
    return value


def check_value(spec: ParamSpec, value: Any, origin: str = "") -> Any:
    """``value`` (config form) checked against the type, choices and bounds of ``spec``.

    Raises:
        BadValueError: naming the key, what is allowed, and ``origin``.
    """
    value = check_type(value, spec.default, spec.key, origin)
    if spec.choices is not None and value not in spec.choices:
        raise BadValueError(f"{spec.key}: {format_value(value)} is not "
                            f"{spec.constraint_text()}", key=spec.key, where=origin)
    n = _tuple_len(spec.hint)
    if n is not None and len(value) != n:
        raise BadValueError(f"{spec.key}: expected {n} values, got {len(value)}",
                            key=spec.key, where=origin)
    i = spec.info
    for v in value if isinstance(value, list) else [value]:
        if not isinstance(v, int | float) or isinstance(v, bool):
            continue
        bad = ((i.gt is not None and not v > i.gt) or (i.ge is not None and not v >= i.ge)
               or (i.lt is not None and not v < i.lt) or (i.le is not None and not v <= i.le))
        if bad:
            raise BadValueError(f"{spec.key}: {format_value(value)} is out of range, must be "
                                f"{spec.bounds_text()}", key=spec.key, where=origin)
    return value


def _tuple_len(hint: Any) -> int | None:
    if typing.get_origin(hint) is not tuple:
        return None
    args = typing.get_args(hint)
    return None if Ellipsis in args else len(args)


def build(schema: type, values: Mapping[str, Any], *,
          sources: Mapping[str, str] | None = None, _prefix: str = "") -> Any:
    """An instance of ``schema`` from config values (keys absent from ``values`` keep their
    defaults), every value checked (type, choices, bounds) and converted to the core's form.

    Args:
        schema: the dataclass type.
        values: ``{key: value}`` in the config's form (a :class:`Config`, or a dict).
        sources: ``{key: layer}`` for the messages (a Config's ``source``).

    Raises:
        BadValueError: a value does not fit; or the dataclass rejected the combination
            (its ``__post_init__`` raised), naming the keys set outside the defaults.
    """
    src = sources or {}
    hints = typing.get_type_hints(schema)
    kw: dict[str, Any] = {}
    mine: list[str] = []
    for f in fields(schema):
        meta = f.metadata.get(META)
        if isinstance(meta, Nested):
            kw[f.name] = build(hints[f.name], values, sources=src, _prefix=_prefix + meta.prefix)
            continue
        if not isinstance(meta, ParamInfo):
            continue
        key = _prefix + (meta.key or f.name)
        if key not in values:
            continue
        spec = next(s for s in specs(schema, _prefix) if s.key == key)
        value = check_value(spec, values[key], src.get(key, ""))
        if meta.shown is not None:
            value = meta.shown.from_config(value)
        if typing.get_origin(spec.hint) is tuple and isinstance(value, list):
            value = tuple(value)
        kw[f.name] = value
        mine.append(key)
    try:
        return schema(**kw)
    except ConfigError:
        raise
    except (NatnavError, ValueError, TypeError) as exc:
        changed = [f"{k} from {src[k]}" for k in mine if src.get(k, "default") != "default"]
        raise BadValueError(str(exc), where=", ".join(changed)) from exc


def _wrap(text: str, width: int, indent: str) -> list[str]:
    return textwrap.wrap(text, width=width, initial_indent=indent, subsequent_indent=indent) or [indent]


def help_text(schema: type, *, width: int = 100) -> str:
    """Every key of ``schema`` for ``--help``: ``key = default  [unit]  (constraint)``, then
    its meaning indented on the next lines."""
    lines: list[str] = []
    for s in specs(schema):
        head = f"  {s.key} = {format_value(s.default)}"
        if s.unit:
            head += f"  [{s.unit}]"
        c = s.constraint_text()
        if c:
            head += f"  ({c})"
        lines.append(head)
        lines += _wrap(s.doc, width, "      ")
    return "\n".join(lines)


def markdown_table(schema: type) -> str:
    """Every key of ``schema`` as a Markdown table: key, default, unit, meaning."""
    rows = ["| key | default | unit | meaning |", "|---|---|---|---|"]
    for s in specs(schema):
        c = s.constraint_text()
        doc = s.doc + (f" ({c})" if c else "")
        doc = doc.replace("|", "\\|")
        rows.append(f"| `{s.key}` | `{format_value(s.default)}` | {s.unit} | {doc} |")
    return "\n".join(rows)


def example_toml(schema: type, table: str, *, width: int = 90) -> str:
    """Every key of ``schema`` as a commented TOML table ``[table]`` (sub-tables for dotted
    keys), each set to its default."""
    groups: dict[str, list[ParamSpec]] = {}
    for s in specs(schema):
        head, _, _ = s.key.rpartition(".")
        groups.setdefault(head, []).append(s)
    out: list[str] = []
    for head, items in groups.items():
        out.append(f"[{table}.{head}]" if head else f"[{table}]")
        for s in items:
            note = s.doc[:1].upper() + s.doc[1:]
            note += "" if note.endswith(".") else "."
            if s.unit:
                note += f" Unit: {s.unit}."
            c = s.constraint_text()
            if c:
                note += f" Allowed: {c}."
            note += f" Default {format_value(s.default)}."
            out += _wrap(note, width, "# ")
            out.append(f"{s.key.rpartition('.')[2]} = {format_value(s.default)}")
        out.append("")
    return "\n".join(out)
