"""Loading the vehicle DBC with cantools and describing its frames.

Every frame of a natnav DBC carries a 4-bit rolling ``counter`` signal and an 8-bit,
byte-aligned ``checksum`` signal (see :mod:`protocol.can.checksum`); all other signals
are raw counts (scale 1, offset 0). :func:`load_frames` checks these rules when the
file is loaded, so packer and parser can rely on them.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import Any

from protocol.errors import BadFileError
from protocol.paths import PROTOCOL_DIR

#: The DBC of the ACFR ute shipped with natnav.
DEFAULT_DBC = PROTOCOL_DIR / "can" / "vehicle.dbc"
#: Name of the rolling-counter signal in every frame.
COUNTER_SIGNAL = "counter"
#: Name of the checksum signal in every frame.
CHECKSUM_SIGNAL = "checksum"


class DbcError(BadFileError):
    """The DBC file breaks one of natnav's frame rules (a configuration error)."""


@dataclass(frozen=True)
class FrameSpec:
    """One frame of the DBC as the packer and parser use it.

    Attributes:
        name: frame name in the DBC (``WheelEncoder``).
        frame_id: 11-bit arbitration id.
        dlc: data length in bytes.
        signals: names of the data signals (raw counts), without counter and checksum.
        counter_modulo: the counter wraps at this value (16 for 4 bits).
        checksum_byte: index of the checksum byte in the payload.
        message: the cantools message object (for encode/decode).
    """

    name: str
    frame_id: int
    dlc: int
    signals: tuple[str, ...]
    counter_modulo: int
    checksum_byte: int
    message: Any


def _spec(message: Any) -> FrameSpec:
    names = [s.name for s in message.signals]
    for required in (COUNTER_SIGNAL, CHECKSUM_SIGNAL):
        if required not in names:
            raise DbcError(f"frame {message.name}: no {required!r} signal")
    if message.is_extended_frame or not 0 <= message.frame_id <= 0x7FF:
        raise DbcError(f"frame {message.name}: not a standard 11-bit id")
    counter = message.get_signal_by_name(COUNTER_SIGNAL)
    checksum = message.get_signal_by_name(CHECKSUM_SIGNAL)
    if checksum.length != 8 or checksum.start % 8 != 0 or checksum.byte_order != "little_endian":
        raise DbcError(f"frame {message.name}: checksum must be one whole byte")
    for s in message.signals:
        if s.scale != 1 or s.offset != 0:
            raise DbcError(f"frame {message.name}: signal {s.name} is not raw (scale 1, offset 0)")
    data = tuple(n for n in names if n not in (COUNTER_SIGNAL, CHECKSUM_SIGNAL))
    return FrameSpec(
        name=message.name,
        frame_id=int(message.frame_id),
        dlc=int(message.length),
        signals=data,
        counter_modulo=1 << int(counter.length),
        checksum_byte=int(checksum.start) // 8,
        message=message,
    )


@lru_cache(maxsize=8)
def _load(path: str) -> tuple[FrameSpec, ...]:
    # Imported here: cantools' package __init__ pulls in python-can (cantools.tester),
    # which only code that really loads a DBC should pay for.
    import cantools

    try:
        db = cantools.database.load_file(path, database_format="dbc")
    except (OSError, cantools.database.errors.Error) as e:
        raise DbcError(f"cannot load DBC {path}: {e}") from e
    if not isinstance(db, cantools.database.can.Database):
        raise DbcError(f"{path} is not a CAN database")
    return tuple(_spec(m) for m in db.messages)


def load_frames(path: str | Path | None = None) -> tuple[FrameSpec, ...]:
    """Load and check a DBC (default: the ACFR ute's); cached per path.

    Raises:
        DbcError: the file cannot be read or breaks a frame rule.
    """
    return _load(str(path if path is not None else DEFAULT_DBC))
