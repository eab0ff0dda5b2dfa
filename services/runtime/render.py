"""Turn messages into JSON-ready dicts and short one-line summaries (pure).

Used by ``natnav echo`` and ``natnav status``. Arrays become (nested) lists, NaN and
infinities become ``None`` so that the output is strict JSON.
"""

from __future__ import annotations

import math
from dataclasses import fields
from typing import Any

import numpy as np

from protocol.messages import Message

#: Fields summarised first in a one-line summary, when present.
_PRIORITY = ("status", "x_m", "y_m", "phi_rad", "wheel_speed_mps", "steer_rad", "service")


def to_jsonable(value: Any) -> Any:
    """``value`` as JSON-ready data: arrays -> lists, non-finite floats -> None."""
    if isinstance(value, np.ndarray):
        return to_jsonable(value.tolist())
    if isinstance(value, np.generic):
        return to_jsonable(value.item())
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {str(k): to_jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [to_jsonable(v) for v in value]
    return value


def message_dict(msg: Message) -> dict[str, Any]:
    """``{"kind", "header": {...}, <field>: <value>...}`` of ``msg``, JSON-ready."""
    h = msg.header
    out: dict[str, Any] = {
        "kind": msg.KIND,
        "header": {"stamp_ns": h.stamp_ns, "seq": h.seq, "source": h.source, "valid": h.valid},
    }
    for f in fields(msg):
        if f.name != "header":
            out[f.name] = to_jsonable(getattr(msg, f.name))
    return out


def _short(value: Any) -> str:
    if isinstance(value, np.ndarray):
        return f"[{'x'.join(str(d) for d in value.shape)}]"
    if isinstance(value, float):
        return f"{value:.4g}"
    if isinstance(value, dict):
        inner = ", ".join(f"{k}: {_short(v)}" for k, v in list(value.items())[:4])
        more = ", ..." if len(value) > 4 else ""
        return "{" + inner + more + "}"
    if isinstance(value, str):
        return repr(value) if len(value) <= 40 else repr(value[:37] + "...")
    return str(value)


def summary(msg: Message, max_fields: int = 8) -> str:
    """Key fields of ``msg`` on one line: scalars as values, arrays as their shape."""
    names = [f.name for f in fields(msg) if f.name != "header"]
    ordered = [n for n in _PRIORITY if n in names] + [n for n in names if n not in _PRIORITY]
    parts = [f"{n}={_short(getattr(msg, n))}" for n in ordered[:max_fields]]
    if len(ordered) > max_fields:
        parts.append("...")
    return " ".join(parts)
