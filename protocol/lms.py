"""SICK LMS2xx binary telegrams: the measured-values response (0xB0) and a stream parser.

Telegram layout (all multi-byte fields little-endian)::

    offset  size  field
    0       1     STX = 0x02
    1       1     address (host-bound responses: 0x80 | device address)
    2       2     LEN = number of bytes from the command byte to the status byte inclusive
    4       1     command (response 0xB0: measured values)
    5       2     value-count word: bits 0-9 count N, bit 10 reserved (0),
                  bits 11-12 partial-scan index (0 = 0 deg, 1 = 0.25, 2 = 0.5, 3 = 0.75),
                  bit 13 partial-scan flag, bits 14-15 unit (0 = cm, 1 = mm)
    7       2N    measured values, one 16-bit word each (ACFR's cm mode: bits 0-12 range
                  in cm, bits 13-15 intensity / flag bits)
    7+2N    1     status byte
    8+2N    2     CRC-16 over bytes 0 .. 7+2N (SICK's routine, see :func:`crc16`)

so ``LEN = 4 + 2N`` and a 361-beam telegram is 732 bytes. The CRC is the LMS manual's
C routine ``createCRC`` (generator 0x8005): per byte the register is shifted left once
(XOR 0x8005 when bit 15 falls out) and XORed with ``byte | previous_byte << 8``. It is
linear over GF(2), so :func:`crc16` evaluates it with one table lookup per byte
(``table[distance from end][byte]``) and one numpy XOR-reduction.

**Layouts.** The LMS2xx scans 180 degrees at 1 or 0.5 degree steps (181 or 361 values)
or 100 degrees at 1, 0.5 or 0.25 degree steps (101, 201 or 401 values); the value count
says which (:func:`layout_of`), the count word's unit bits say cm or mm. Value 0 is at
the scanner's 0 degree direction (its right) for 180 degrees and at 40 degrees for 100
degrees (the 100 degree field is centred on the scanner's axis).

The same bytes travel one telegram per UDP datagram (:func:`encode_datagram`,
:func:`decode_datagram`), optionally behind a **stamped carriage** that adds the
sender's clock at the moment it sent the datagram::

    offset  size  field
    0       4     magic b"NNT1"
    4       8     send stamp, ns, unsigned little-endian (the sender's clock)
    12      ...   the telegram

A bare telegram starts with STX (0x02), so both forms can share a socket
(:func:`decode_stamped_datagram`). Everything here is pure: no serial port, no socket.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass, field

import numpy as np

from protocol.errors import CrcError, FramingError

#: Start of text, first byte of every telegram.
STX = 0x02
#: Command byte of the measured-values response.
CMD_MEASURED_VALUES = 0xB0
#: Address byte of a telegram sent to the host by device 0.
HOST_ADDRESS = 0x80
#: Bit of the address byte set in every host-bound (device to host) telegram.
HOST_BOUND_BIT = 0x80
#: Bit set in the command byte of every LMS response (response = request + 0x80).
RESPONSE_BIT = 0x80
#: Status byte the LMS usually sends with measured values (no error).
DEFAULT_STATUS = 0x10
#: CRC generator polynomial of the SICK routine.
CRC16_GEN_POL = 0x8005
#: Bytes of STX + address + LEN.
HEADER_BYTES = 4
#: Bytes of the trailing CRC.
CRC_BYTES = 2
#: Largest LEN accepted (the LMS2xx payload limit used by sicktoolbox), bytes.
MAX_LEN = 812
#: Smallest LEN of any telegram: command byte + status byte.
MIN_LEN = 2
#: Largest whole telegram, bytes.
MAX_TELEGRAM_BYTES = HEADER_BYTES + MAX_LEN + CRC_BYTES
#: Most values a measured-values telegram can carry under :data:`MAX_LEN`.
MAX_VALUES = (MAX_LEN - 4) // 2
#: Unit codes of the value-count word (bits 14-15).
UNIT_CM = 0
UNIT_MM = 1

#: Magic of the stamped UDP carriage (see the module doc).
CARRIAGE_MAGIC = b"NNT1"
#: Bytes of the carriage before the telegram.
CARRIAGE_BYTES = 12


@dataclass(frozen=True)
class LmsLayout:
    """Angular layout of a measured-values telegram.

    Attributes:
        values: number of values. field_deg: 180 or 100.
        resolution_deg: 1, 0.5 or 0.25. start_deg: scanner angle of value 0 (0 for
            180 degrees, 40 for 100 degrees; the scanner's 0 degrees is its right).
    """

    values: int
    field_deg: int
    resolution_deg: float
    start_deg: float

    def __str__(self) -> str:
        return f"{self.field_deg} deg at {self.resolution_deg:g} deg ({self.values} values)"


#: Every LMS2xx layout, by value count.
LAYOUTS: dict[int, LmsLayout] = {
    n: LmsLayout(n, field, res, start) for n, field, res, start in (
        (181, 180, 1.0, 0.0), (361, 180, 0.5, 0.0),
        (101, 100, 1.0, 40.0), (201, 100, 0.5, 40.0), (401, 100, 0.25, 40.0))
}


def layout_of(n_values: int) -> LmsLayout | None:
    """The layout of a telegram of ``n_values`` values, or None when no LMS2xx mode
    sends that many."""
    return LAYOUTS.get(n_values)


_COUNT_MASK = 0x03FF
# STX, address, LEN, command, count word.
_HEADER = struct.Struct("<BBHBH")
_PSCAN_INDEX_SHIFT = 11
_PSCAN_FLAG = 1 << 13
_UNIT_SHIFT = 14


# --------------------------------------------------------------------------- CRC


def crc16_reference(data: bytes | bytearray | memoryview) -> int:
    """Return SICK's CRC-16 of ``data`` byte by byte (the manual's routine; slow, exact)."""
    crc = 0
    prev = 0
    for b in bytes(data):
        crc = ((crc << 1) & 0xFFFF) ^ CRC16_GEN_POL if crc & 0x8000 else (crc << 1) & 0xFFFF
        crc ^= b | (prev << 8)
        prev = b
    return crc


def _build_table(max_len: int) -> np.ndarray:
    """Return (max_len, 256) uint16: entry [m, b] is the CRC contribution of byte ``b``
    standing ``m`` bytes before the end of the data.

    Byte ``b`` enters the register twice: as the low byte of its own step (then shifted
    ``m`` more times) and as the high byte of the next step (shifted ``m - 1`` times,
    i.e. ``x^(m+7)``). Contributions of different bytes simply XOR.
    """
    n_pow = max_len + 16
    pw = np.zeros(n_pow, dtype=np.uint32)  # pw[e] = x^e mod P as 16 bits
    r = 1
    for e in range(n_pow):
        pw[e] = r
        r = ((r << 1) & 0xFFFF) ^ CRC16_GEN_POL if r & 0x8000 else (r << 1) & 0xFFFF
    m = np.arange(max_len)
    table = np.zeros((max_len, 256), dtype=np.uint32)
    byte = np.arange(256)
    for k in range(8):
        per_bit = pw[m + k] ^ np.where(m >= 1, pw[np.minimum(m + 7 + k, n_pow - 1)], 0)
        has_bit = ((byte >> k) & 1).astype(bool)
        table[:, has_bit] ^= per_bit[:, None]
    return table.astype(np.uint16)


_TABLE_LEN = MAX_TELEGRAM_BYTES
_TABLE = _build_table(_TABLE_LEN).ravel()
# _ROW_FROM_END[i] = row offset for the byte i positions before the end.
_ROW_OFFSETS = np.arange(_TABLE_LEN, dtype=np.intp) * 256


def crc16(data: bytes | bytearray | memoryview) -> int:
    """Return SICK's LMS CRC-16 of ``data`` (generator 0x8005, register start 0).

    Table-driven and vectorised for inputs up to :data:`MAX_TELEGRAM_BYTES`; longer
    inputs fall back to :func:`crc16_reference`. Known vector: the request
    ``02 00 02 00 20 24`` has CRC 0x0834 (sent as ``34 08``).
    """
    n = len(data)
    if n == 0:
        return 0
    if n > _TABLE_LEN:
        return crc16_reference(data)
    b = np.frombuffer(data, dtype=np.uint8, count=n)
    idx = _ROW_OFFSETS[n - 1 :: -1] + b if n > 1 else b.astype(np.intp)
    return int(np.bitwise_xor.reduce(_TABLE[idx]))


# --------------------------------------------------------------------------- telegram


@dataclass(frozen=True, eq=False)
class LmsTelegram:
    """One measured-values (0xB0) telegram.

    Attributes:
        address: address byte (0x80 for device 0 talking to the host).
        words: (N,) uint16 measured-value words as sent (range bits + flag bits).
        unit: :data:`UNIT_CM` or :data:`UNIT_MM` (bits 14-15 of the count word).
        partial_scan: bit 13 of the count word.
        partial_scan_index: bits 11-12 (0..3, offset in quarter degrees).
        status: status byte.
    """

    address: int
    words: np.ndarray
    unit: int = UNIT_CM
    partial_scan: bool = False
    partial_scan_index: int = 0
    status: int = DEFAULT_STATUS

    def range_raw(self, range_bits: int = 13) -> np.ndarray:
        """(N,) uint16 range field of each word (``word & (2**range_bits - 1)``), in
        the telegram's unit (cm or mm); values >= 8000 (cm mode) are status codes."""
        return self.words & np.uint16((1 << range_bits) - 1)

    def range_cm(self, range_bits: int = 13) -> np.ndarray:
        """(N,) uint16 range field in cm mode (see :meth:`range_raw`)."""
        return self.range_raw(range_bits)

    def intensity(self, range_bits: int = 13) -> np.ndarray:
        """(N,) uint8 flag bits above the range field (``word >> range_bits``)."""
        return (self.words >> np.uint16(range_bits)).astype(np.uint8)

    def range_m(self, range_bits: int = 13) -> np.ndarray:
        """(N,) float32 range field in metres (codes are not masked)."""
        scale = 0.001 if self.unit == UNIT_MM else 0.01
        return self.range_raw(range_bits).astype(np.float32) * np.float32(scale)


def count_word(n_values: int, *, unit: int, partial_scan: bool, partial_scan_index: int) -> int:
    """Return the 16-bit value-count word for ``n_values`` values (see module doc)."""
    return (
        (n_values & _COUNT_MASK)
        | ((partial_scan_index & 0x3) << _PSCAN_INDEX_SHIFT)
        | (_PSCAN_FLAG if partial_scan else 0)
        | ((unit & 0x3) << _UNIT_SHIFT)
    )


def encode_measured_values(
    words: np.ndarray,
    *,
    address: int = HOST_ADDRESS,
    status: int = DEFAULT_STATUS,
    unit_mm: bool = False,
    partial_scan: bool = False,
    partial_scan_index: int = 0,
) -> bytes:
    """Encode a measured-values (0xB0) telegram.

    Args:
        words: (N,) values that fit in uint16 (range bits + flag bits), N <= MAX_VALUES.
        address: address byte, 0..255.
        status: status byte, 0..255.
        unit_mm: set the unit bits to mm (default cm).
        partial_scan: set bit 13 of the count word.
        partial_scan_index: bits 11-12 of the count word, 0..3.

    Returns:
        The whole telegram, ``8 + 2N`` bytes.

    Raises:
        FramingError: a field does not fit (too many values, value out of 0..65535, a
            byte outside 0..255).
    """
    arr = np.asarray(words)
    if arr.ndim != 1:
        raise FramingError(f"words must be 1-D, got shape {arr.shape}")
    n = int(arr.shape[0])
    if n > MAX_VALUES:
        raise FramingError(f"{n} values exceed the telegram limit {MAX_VALUES}")
    if arr.dtype != np.uint16:
        if n and (
            arr.dtype.kind not in "iu" or int(arr.min()) < 0 or int(arr.max()) > 0xFFFF
        ):
            raise FramingError("measured values must be integers in 0..65535")
        arr = arr.astype(np.uint16)
    for name, v, hi in (("address", address, 0xFF), ("status", status, 0xFF),
                        ("partial_scan_index", partial_scan_index, 3)):
        if not 0 <= v <= hi:
            raise FramingError(f"{name} {v} outside 0..{hi}")
    length = 4 + 2 * n
    cw = count_word(
        n, unit=UNIT_MM if unit_mm else UNIT_CM, partial_scan=partial_scan,
        partial_scan_index=partial_scan_index,
    )
    body = (
        _HEADER.pack(STX, address, length, CMD_MEASURED_VALUES, cw)
        + arr.astype("<u2", copy=False).tobytes()
        + bytes((status,))
    )
    crc = crc16(body)
    return body + bytes((crc & 0xFF, crc >> 8))


def _decode_body(data: bytes | memoryview, start: int, length: int) -> LmsTelegram:
    """Decode the measured-values fields of a CRC-checked telegram at ``data[start:]``.

    Raises:
        FramingError: not a 0xB0 telegram, or count and LEN disagree, or a bad unit.
    """
    cmd = data[start + 4]
    if cmd != CMD_MEASURED_VALUES:
        raise FramingError(f"command 0x{cmd:02X} is not measured values (0xB0)")
    if length < 4:
        raise FramingError(f"LEN {length} too short for measured values")
    cw = data[start + 5] | (data[start + 6] << 8)
    n = cw & _COUNT_MASK
    if length != 4 + 2 * n:
        raise FramingError(f"value count {n} does not match LEN {length}")
    unit = cw >> _UNIT_SHIFT
    if unit not in (UNIT_CM, UNIT_MM):
        raise FramingError(f"reserved unit code {unit}")
    words = np.frombuffer(data, dtype="<u2", count=n, offset=start + 7).astype(np.uint16)
    return LmsTelegram(
        address=data[start + 1],
        words=words,
        unit=unit,
        partial_scan=bool(cw & _PSCAN_FLAG),
        partial_scan_index=(cw >> _PSCAN_INDEX_SHIFT) & 0x3,
        status=data[start + 7 + 2 * n],
    )


def decode_telegram(data: bytes | bytearray | memoryview) -> LmsTelegram:
    """Decode exactly one measured-values telegram (no leading or trailing bytes).

    Raises:
        FramingError: wrong STX, size, LEN, command, count or unit.
        CrcError: the CRC does not match.
    """
    buf = bytes(data)
    if len(buf) < HEADER_BYTES + MIN_LEN + CRC_BYTES:
        raise FramingError(f"{len(buf)} bytes is shorter than any telegram")
    if buf[0] != STX:
        raise FramingError(f"first byte 0x{buf[0]:02X} is not STX")
    length = buf[2] | (buf[3] << 8)
    if length > MAX_LEN:
        raise FramingError(f"LEN {length} exceeds {MAX_LEN}")
    if len(buf) != HEADER_BYTES + length + CRC_BYTES:
        raise FramingError(f"{len(buf)} bytes but LEN {length} needs {length + 6}")
    got = buf[-2] | (buf[-1] << 8)
    want = crc16(memoryview(buf)[:-2])
    if got != want:
        raise CrcError(f"CRC 0x{got:04X}, computed 0x{want:04X}")
    return _decode_body(buf, 0, length)


def encode_datagram(
    words: np.ndarray,
    *,
    address: int = HOST_ADDRESS,
    status: int = DEFAULT_STATUS,
    unit_mm: bool = False,
    send_stamp_ns: int | None = None,
) -> bytes:
    """Encode one UDP datagram: exactly one telegram (same bytes as the serial form),
    behind the stamped carriage when ``send_stamp_ns`` is given.

    Raises:
        FramingError: as :func:`encode_measured_values`, or a stamp outside 0..2**64-1.
    """
    tel = encode_measured_values(words, address=address, status=status, unit_mm=unit_mm)
    return tel if send_stamp_ns is None else stamp_datagram(tel, send_stamp_ns)


def stamp_datagram(telegram: bytes, send_stamp_ns: int) -> bytes:
    """The stamped carriage of an encoded telegram (see the module doc)."""
    if not 0 <= send_stamp_ns < 1 << 64:
        raise FramingError(f"send stamp {send_stamp_ns} outside 0..2**64-1")
    return CARRIAGE_MAGIC + struct.pack("<Q", send_stamp_ns) + telegram


def decode_datagram(data: bytes | bytearray | memoryview) -> LmsTelegram:
    """Decode one UDP datagram holding exactly one telegram, bare or in the stamped
    carriage (see :func:`decode_telegram`)."""
    return decode_stamped_datagram(data)[0]


def decode_stamped_datagram(data: bytes | bytearray | memoryview
                            ) -> tuple[LmsTelegram, int | None]:
    """``(telegram, send stamp ns or None)`` of one datagram, bare or stamped.

    Raises:
        FramingError: a carriage shorter than its header, or a bad telegram.
        CrcError: the telegram's CRC does not match.
    """
    buf = bytes(data)
    if buf[:4] != CARRIAGE_MAGIC:
        return decode_telegram(buf), None
    if len(buf) < CARRIAGE_BYTES:
        raise FramingError(f"stamped carriage of {len(buf)} bytes is shorter than its header")
    (stamp,) = struct.unpack_from("<Q", buf, 4)
    return decode_telegram(buf[CARRIAGE_BYTES:]), int(stamp)


# --------------------------------------------------------------------------- stream


@dataclass
class LmsStreamStats:
    """Counts kept by :class:`LmsStreamParser` since it was made.

    Every byte fed ends up in exactly one of: a delivered telegram, a skipped
    well-formed telegram of another command (``other_bytes``), ``garbage_bytes``, or the
    pending buffer.

    Attributes:
        bytes_in: bytes fed.
        telegrams: measured-values telegrams delivered.
        telegram_bytes: bytes of the delivered telegrams.
        crc_errors: measured-values telegrams (a consistent 0xB0 header: host and
            response bits, LEN = 4 + 2 x count) whose CRC did not match: a telegram lost.
        framing_errors: candidates with a good CRC but a bad 0xB0 body (reserved unit).
        false_stx: 0x02 bytes that began no telegram: an impossible header (host or
            response bit clear, LEN too short or beyond :data:`MAX_LEN`, a 0xB0 count
            disagreeing with LEN) or a bad CRC behind a header that is not a
            measured-values one. Garbage, not telegrams: a flood of noise holds one
            0x02 in 256 bytes.
        oversize: those of ``false_stx`` whose LEN exceeds :data:`MAX_LEN`.
        other_telegrams: CRC-valid telegrams of another command (skipped whole).
        other_bytes: bytes of those.
        garbage_bytes: bytes dropped while searching for a telegram.
    """

    bytes_in: int = 0
    telegrams: int = 0
    telegram_bytes: int = 0
    crc_errors: int = 0
    framing_errors: int = 0
    false_stx: int = 0
    oversize: int = 0
    other_telegrams: int = 0
    other_bytes: int = 0
    garbage_bytes: int = 0

    def errors_by_kind(self) -> dict[str, int]:
        """Return the error counts keyed ``crc``, ``framing``, ``false_stx`` (disjoint;
        ``oversize`` is part of ``false_stx``)."""
        return {"crc": self.crc_errors, "framing": self.framing_errors,
                "false_stx": self.false_stx}


@dataclass
class LmsStreamParser:
    """Finds measured-values telegrams in a byte stream (serial port, TCP, file).

    Resynchronisation: at each STX the header is checked (when ``require_host_bit``: the
    address byte's host-bound bit and the command byte's response bit 0x80; always
    ``MIN_LEN <= LEN <= MAX_LEN``, and for command 0xB0 the value count against LEN); a
    failed check or a bad CRC drops that STX byte only and the search restarts at the
    next byte, so a telegram hidden behind a false STX is still
    found. A failed header, or a bad CRC behind a header that is not a measured-values
    one, is a ``false_stx`` (garbage); only a measured-values header with a bad CRC
    counts as a lost telegram (``crc_errors``). The pending buffer never holds more than ``MAX_TELEGRAM_BYTES - 1`` bytes
    between calls.
    """

    require_host_bit: bool = True
    stats: LmsStreamStats = field(default_factory=LmsStreamStats)
    _pending: bytes = field(default=b"", init=False, repr=False)

    @property
    def pending_bytes(self) -> int:
        """Bytes held back waiting for the rest of a telegram."""
        return len(self._pending)

    def reset(self) -> None:
        """Drop pending bytes (counted as garbage), e.g. after a port reopen."""
        self.stats.garbage_bytes += len(self._pending)
        self._pending = b""

    def feed(self, chunk: bytes | bytearray | memoryview) -> list[LmsTelegram]:
        """Consume ``chunk`` and return the telegrams completed by it, in stream order."""
        return [t for t, _, _ in self.feed_ends(chunk)]

    def feed_ends(self, chunk: bytes | bytearray | memoryview
                  ) -> list[tuple[LmsTelegram, int, int]]:
        """As :meth:`feed`, with each telegram's size in bytes and the number of bytes of
        ``chunk`` that came after its last byte (to date the last byte of a telegram
        that completed early in a chunk read late: ``tail / byte rate`` before the read)."""
        st = self.stats
        st.bytes_in += len(chunk)
        data = self._pending + bytes(chunk) if self._pending else bytes(chunk)
        n = len(data)
        out: list[tuple[LmsTelegram, int, int]] = []
        pos = 0
        find = data.find
        while True:
            i = find(b"\x02", pos)
            if i < 0:
                st.garbage_bytes += n - pos
                pos = n
                break
            st.garbage_bytes += i - pos
            pos = i
            if n - pos < 7:
                break  # wait for STX, address, LEN, command, count word
            length = data[pos + 2] | (data[pos + 3] << 8)
            if length > MAX_LEN:
                st.oversize += 1
                st.false_stx += 1
                st.garbage_bytes += 1
                pos += 1
                continue
            cmd = data[pos + 4]
            bad_header = length < MIN_LEN or (
                self.require_host_bit
                and not (data[pos + 1] & HOST_BOUND_BIT and cmd & RESPONSE_BIT)
            )
            if not bad_header and cmd == CMD_MEASURED_VALUES:
                count = (data[pos + 5] | (data[pos + 6] << 8)) & _COUNT_MASK
                bad_header = length != 4 + 2 * count
            if bad_header:
                st.false_stx += 1
                st.garbage_bytes += 1
                pos += 1
                continue
            total = HEADER_BYTES + length + CRC_BYTES
            if n - pos < total:
                break  # partial telegram: keep it
            body_end = pos + HEADER_BYTES + length
            got = data[body_end] | (data[body_end + 1] << 8)
            if got != crc16(memoryview(data)[pos:body_end]):
                if cmd == CMD_MEASURED_VALUES:
                    st.crc_errors += 1  # a scan's telegram, corrupted or cut short
                else:
                    st.false_stx += 1
                st.garbage_bytes += 1
                pos += 1
                continue
            if cmd != CMD_MEASURED_VALUES:
                st.other_telegrams += 1
                st.other_bytes += total
                pos += total
                continue
            try:
                tel = _decode_body(data, pos, length)
            except FramingError:
                st.framing_errors += 1
                st.garbage_bytes += 1
                pos += 1
                continue
            st.telegrams += 1
            st.telegram_bytes += total
            pos += total
            out.append((tel, total, n - pos))
        self._pending = data[pos:]
        return out
