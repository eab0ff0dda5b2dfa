"""The frame checksum of the vehicle DBC: CRC-8/SAE-J1850 over the id and the payload.

Algorithm (the AUTOSAR "CRC8" / SAE J1850 parameters): width 8, polynomial 0x1D,
initial value 0xFF, no reflection, final XOR 0xFF; check value over ASCII
``"123456789"`` is 0x4B. The covered bytes are ``[id & 0xFF, (id >> 8) & 0xFF]``
followed by the payload bytes except the checksum byte itself, so a frame replayed under
another id fails the check (the id plays the role of AUTOSAR E2E's data id).
"""

from __future__ import annotations

from collections.abc import Iterable

#: Generator polynomial x^8 + x^4 + x^3 + x^2 + 1 (the x^8 term implied).
CRC8_POLY = 0x1D
#: Register start value.
CRC8_INIT = 0xFF
#: Final XOR.
CRC8_XOROUT = 0xFF


def _make_table() -> tuple[int, ...]:
    table = []
    for byte in range(256):
        crc = byte
        for _ in range(8):
            crc = ((crc << 1) ^ CRC8_POLY) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
        table.append(crc)
    return tuple(table)


_TABLE = _make_table()


def crc8_j1850(data: Iterable[int]) -> int:
    """Return CRC-8/SAE-J1850 of ``data`` (bytes or ints 0..255), an int 0..255."""
    crc = CRC8_INIT
    table = _TABLE
    for b in data:
        crc = table[crc ^ b]
    return crc ^ CRC8_XOROUT


def frame_checksum(
    arbitration_id: int, data: bytes | bytearray | memoryview, checksum_byte: int
) -> int:
    """Return the checksum of one frame.

    Args:
        arbitration_id: 11-bit CAN id.
        data: the whole payload (DLC bytes); the byte at ``checksum_byte`` is skipped.
        checksum_byte: index of the checksum byte in ``data``.
    """
    covered = bytes((arbitration_id & 0xFF, (arbitration_id >> 8) & 0xFF))
    covered += bytes(data[:checksum_byte]) + bytes(data[checksum_byte + 1 :])
    return crc8_j1850(covered)
