"""Lawicel / slcan ASCII frame lines, with the adapter's timestamp option. Pure codec.

A USB-CAN adapter speaking the Lawicel protocol (CANUSB, CANable, hw_sim's simulated
one) sends every frame it receives from the bus as one text line::

    tIIIL<2L hex data>[TTTT]\\r      standard id (3 hex digits), L = DLC 0..8
    TIIIIIIIIL<2L hex data>[TTTT]\\r extended id (8 hex digits)
    rIIIL[TTTT]\\r, RIIIIIIIIL[TTTT]\\r remote frames (no data)

``TTTT`` (4 hex digits) is there only after the host turned timestamps on with ``Z1``
(sent while the channel is closed): the adapter's clock when the frame was received
from the bus, in milliseconds, wrapping at 60,000 (one minute). Both sides use this
module: hw_sim's adapter encodes, the gateway decodes.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

#: The adapter's timestamp wraps at this many milliseconds.
TIMESTAMP_MODULO_MS = 60_000
#: Line terminator.
CR = b"\r"
_HEX = frozenset("0123456789abcdefABCDEF")
_HEAD = {"t": (3, False, False), "T": (8, True, False), "r": (3, False, True),
         "R": (8, True, True)}


@dataclass(frozen=True)
class SlcanFrame:
    """One decoded frame line.

    Attributes:
        arbitration_id: CAN id. data: payload (empty for remote frames).
        extended: 29-bit id. remote: remote frame.
        timestamp_ms: the adapter's time of reception, ms modulo 60,000, or None.
    """

    arbitration_id: int
    data: bytes
    extended: bool = False
    remote: bool = False
    timestamp_ms: int | None = None


def encode_frame(arbitration_id: int, data: bytes, *, extended: bool = False,
                 timestamp_ms: int | None = None) -> bytes:
    """ASCII line of one received data frame, CR included (timestamp taken mod 60,000).

    Raises:
        ValueError: id out of range for its format, or more than 8 data bytes.
    """
    if len(data) > 8:
        raise ValueError(f"classic CAN carries at most 8 bytes, got {len(data)}")
    if extended:
        if not 0 <= arbitration_id < 1 << 29:
            raise ValueError(f"extended id 0x{arbitration_id:X} out of range")
        head = f"T{arbitration_id:08X}{len(data)}"
    else:
        if not 0 <= arbitration_id < 1 << 11:
            raise ValueError(f"standard id 0x{arbitration_id:X} out of range")
        head = f"t{arbitration_id:03X}{len(data)}"
    tail = "" if timestamp_ms is None else f"{timestamp_ms % TIMESTAMP_MODULO_MS:04X}"
    return (head + data.hex().upper() + tail).encode("ascii") + CR


def decode_frame(line: bytes | str) -> SlcanFrame:
    """Decode one frame line (CR optional). The timestamp is read when 4 hex digits
    follow the data.

    Raises:
        ValueError: not a frame line, bad hex, a DLC over 8, or a length that is
            neither without nor with a timestamp.
    """
    s = (line.decode("ascii") if isinstance(line, bytes | bytearray) else line).rstrip("\r\n")
    spec = _HEAD.get(s[:1])
    if spec is None:
        raise ValueError(f"not a frame line: {s!r}")
    id_digits, extended, remote = spec
    if not all(c in _HEX for c in s[1:]):
        raise ValueError(f"non-hex character in {s!r}")
    off = 1 + id_digits
    if len(s) < off + 1:
        raise ValueError(f"frame line too short: {s!r}")
    fid = int(s[1:off], 16)
    dlc = int(s[off], 16)
    if dlc > 8:
        raise ValueError(f"DLC {dlc} > 8 in {s!r}")
    n_data = 0 if remote else 2 * dlc
    body = s[off + 1:]
    if len(body) == n_data:
        ts = None
    elif len(body) == n_data + 4:
        ts = int(body[n_data:], 16)
    else:
        raise ValueError(f"bad length of {s!r} for DLC {dlc}")
    data = bytes.fromhex(body[:n_data]) if n_data else b""
    return SlcanFrame(fid, data, extended, remote, ts)


#: The longest line a Lawicel adapter sends for classic CAN: ``T`` + 8 id digits + DLC
#: + 16 data digits + 4 timestamp digits (its CR not counted).
MAX_LINE_CHARS = 1 + 8 + 1 + 16 + 4
#: Bytes that end a line: CR (a frame or an OK reply) and BEL (an error reply).
TERMINATORS = b"\r\a"
_TERMINATOR = re.compile(rb"[\r\a]")


class LineSplitter:
    """Bytes from an slcan adapter -> text lines (terminator included), at most
    :data:`MAX_LINE_CHARS` long. Pure.

    A run of bytes longer than that without a terminator is no Lawicel line (noise, a
    wrong baud, another device on the tty): it is cut at once, counted in
    :attr:`overlong` (one per run), and its bytes up to the next terminator are skipped,
    so the buffer never grows past the maximum and a flood cannot stall the reader.

    Attributes:
        overlong: overlong runs cut so far.
        skipped_bytes: bytes dropped with them.
    """

    def __init__(self, max_chars: int = MAX_LINE_CHARS) -> None:
        self.max_chars = max_chars
        self.overlong = 0
        self.skipped_bytes = 0
        self._buf = bytearray()
        self._skipping = False

    @property
    def pending(self) -> int:
        """Bytes held for a line not finished yet."""
        return len(self._buf)

    def clear(self) -> None:
        """Forget a partial line (e.g. after a decode error or a reopen)."""
        self._buf.clear()

    def feed(self, data: bytes | bytearray) -> list[str]:
        """The lines completed by ``data``, in order."""
        out: list[str] = []
        start = 0
        n = len(data)
        while start < n:
            m = _TERMINATOR.search(data, start)
            end = m.start() if m is not None else -1
            stop = n if end < 0 else end + 1
            if self._skipping:
                self.skipped_bytes += stop - start
                self._skipping = end < 0
                start = stop
                continue
            self._buf += data[start:stop]
            start = stop
            if end >= 0:
                if len(self._buf) - 1 <= self.max_chars:
                    out.append(self._buf.decode("ascii", "replace"))
                else:  # a long line ended within this read: cut, counted once
                    self.overlong += 1
                    self.skipped_bytes += len(self._buf)
                self._buf.clear()
            elif len(self._buf) > self.max_chars:
                self.overlong += 1
                self.skipped_bytes += len(self._buf)
                self._buf.clear()
                self._skipping = True
        return out
