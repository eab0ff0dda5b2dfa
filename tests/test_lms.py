"""SICK LMS2xx telegrams: golden bytes, CRC vectors, round trips, stream resynchronisation."""

from __future__ import annotations

import numpy as np
import pytest

from protocol.errors import CrcError, FramingError, TelegramError
from protocol.lms import (
    MAX_TELEGRAM_BYTES,
    MAX_VALUES,
    UNIT_CM,
    UNIT_MM,
    LmsStreamParser,
    crc16,
    crc16_reference,
    decode_datagram,
    decode_telegram,
    encode_datagram,
    encode_measured_values,
)
from protocol.paths import DATA_DIR


def sick_crc_c_style(data: bytes) -> int:
    """The LMS manual's ``createCRC`` transcribed independently (abData[2] window)."""
    crc = 0
    ab = [0, 0]
    for byte in data:
        ab[1] = ab[0]
        ab[0] = byte
        if crc & 0x8000:
            crc = ((crc & 0x7FFF) << 1) ^ 0x8005
        else:
            crc = (crc << 1) & 0xFFFF
        crc ^= ab[0] | (ab[1] << 8)
    return crc


def with_crc(body: bytes) -> bytes:
    c = sick_crc_c_style(body)
    return body + bytes([c & 0xFF, c >> 8])


@pytest.fixture(scope="module")
def acfr_raw() -> np.ndarray:
    """(K, 361) uint16 raw words of ACFR run 1."""
    with np.load(DATA_DIR / "run1_laser.npz") as z:
        return np.asarray(z["raw"])


# ---------------------------------------------------------------- CRC


@pytest.mark.parametrize(
    "telegram",
    [
        # Host-to-LMS requests published in many LMS2xx drivers, CRC as the last 2 bytes.
        "02 00 02 00 20 24 34 08",  # start continuous output
        "02 00 02 00 20 25 35 08",  # stop continuous output
        "02 00 02 00 30 01 31 18",  # request measured values once
        "02 00 01 00 31 15 12",  # request status
        "02 00 05 00 3B B4 00 32 00 3B 1F",  # variant 180 deg, 0.5 deg
        "02 00 05 00 3B 64 00 64 00 1D 0F",  # variant 100 deg, 1 deg
        "02 80 03 00 A0 00 10 16 0A",  # LMS answer to a mode change (host-bound, status 0x10)
    ],
)
def test_crc_known_vectors(telegram: str) -> None:
    raw = bytes.fromhex(telegram)
    expected = raw[-2] | (raw[-1] << 8)
    assert crc16(raw[:-2]) == expected
    assert crc16_reference(raw[:-2]) == expected
    assert sick_crc_c_style(raw[:-2]) == expected


def test_crc_table_matches_bitwise_on_random_data() -> None:
    rng = np.random.default_rng(7)
    for n in [0, 1, 2, 3, 17, 731, MAX_TELEGRAM_BYTES - 1, MAX_TELEGRAM_BYTES, 2000]:
        data = rng.integers(0, 256, n, dtype=np.uint8).tobytes()
        assert crc16(data) == sick_crc_c_style(data), n
    assert crc16(bytearray(b"\x02\x00\x02\x00\x20\x24")) == 0x0834
    assert crc16(memoryview(b"\x02\x00\x02\x00\x20\x24")) == 0x0834


# ---------------------------------------------------------------- golden telegrams


def test_hand_crafted_telegram_golden_bytes() -> None:
    body = bytes([
        0x02,        # STX
        0x80,        # address: host-bound, device 0
        0x0A, 0x00,  # LEN = 10: command + count word + 3 values + status
        0xB0,        # measured values
        0x03, 0x00,  # count 3, unit cm, full scan
        0x23, 0x01,  # 0x0123: 291 cm, intensity 0
        0xF4, 0x21,  # 0x21F4: 500 cm, intensity 1
        0xFF, 0x1F,  # 0x1FFF: 8191 = no return
        0x10,        # status
    ])
    golden = with_crc(body)
    words = np.array([0x0123, 0x21F4, 0x1FFF], dtype=np.uint16)
    assert encode_measured_values(words) == golden
    tel = decode_telegram(golden)
    assert tel.address == 0x80 and tel.status == 0x10 and tel.unit == UNIT_CM
    assert not tel.partial_scan and tel.partial_scan_index == 0
    assert tel.words.tolist() == [0x0123, 0x21F4, 0x1FFF]
    assert tel.range_cm().tolist() == [291, 500, 8191]
    assert tel.intensity().tolist() == [0, 1, 0]
    assert tel.range_m().tolist() == pytest.approx([2.91, 5.0, 81.91])


def test_count_word_flag_bits_golden() -> None:
    words = np.array([1000], dtype=np.uint16)
    # unit mm (bit 14), partial scan (bit 13), partial index 2 (bits 11-12): 0x7001
    body = bytes([0x02, 0x81, 0x06, 0x00, 0xB0, 0x01, 0x70, 0xE8, 0x03, 0x07])
    golden = with_crc(body)
    out = encode_measured_values(words, address=0x81, status=0x07, unit_mm=True,
                                 partial_scan=True, partial_scan_index=2)
    assert out == golden
    tel = decode_telegram(golden)
    assert (tel.unit, tel.partial_scan, tel.partial_scan_index) == (UNIT_MM, True, 2)
    assert tel.range_m().tolist() == pytest.approx([1.0])


def test_full_scan_header_matches_the_published_lms_header(acfr_raw: np.ndarray) -> None:
    out = encode_measured_values(acfr_raw[0])
    assert len(out) == 732
    # STX, 0x80, LEN 726 (0x02D6), 0xB0, count 361 (0x0169): as LMS2xx drivers expect it
    assert out[:7] == bytes.fromhex("02 80 D6 02 B0 69 01")
    assert out[-3] == 0x10
    assert sick_crc_c_style(out[:-2]) == out[-2] | (out[-1] << 8)


# ---------------------------------------------------------------- round trips


def test_acfr_scans_round_trip(acfr_raw: np.ndarray) -> None:
    with np.load(DATA_DIR / "run1_laser.npz") as z:
        range_cm, intensity = z["range_cm"], z["intensity"]
    for k in range(0, len(acfr_raw), 97):
        tel = decode_telegram(encode_measured_values(acfr_raw[k]))
        assert tel.words.dtype == np.uint16
        assert np.array_equal(tel.words, acfr_raw[k])
        assert np.array_equal(tel.range_cm(), range_cm[k])
        assert np.array_equal(tel.intensity(), intensity[k])


def test_empty_and_max_telegrams_round_trip() -> None:
    assert decode_telegram(encode_measured_values(np.zeros(0, np.uint16))).words.size == 0
    words = np.arange(MAX_VALUES, dtype=np.uint16) * 150
    assert np.array_equal(decode_telegram(encode_measured_values(words)).words, words)


def test_datagram_is_the_telegram(acfr_raw: np.ndarray) -> None:
    dg = encode_datagram(acfr_raw[3])
    assert dg == encode_measured_values(acfr_raw[3])
    assert np.array_equal(decode_datagram(dg).words, acfr_raw[3])
    with pytest.raises(FramingError):
        decode_datagram(dg + dg)  # one telegram per datagram


def test_encoder_accepts_plain_int_arrays() -> None:
    a = encode_measured_values(np.array([1, 2, 65535]))
    assert decode_telegram(a).words.tolist() == [1, 2, 65535]


# ---------------------------------------------------------------- errors


@pytest.mark.parametrize(
    ("words", "kwargs"),
    [
        (np.zeros(MAX_VALUES + 1, np.uint16), {}),
        (np.array([-1]), {}),
        (np.array([65536]), {}),
        (np.array([1.5]), {}),
        (np.zeros((2, 2), np.uint16), {}),
        (np.zeros(3, np.uint16), {"address": 256}),
        (np.zeros(3, np.uint16), {"status": -1}),
        (np.zeros(3, np.uint16), {"partial_scan_index": 4}),
    ],
)
def test_encode_rejects(words: np.ndarray, kwargs: dict) -> None:
    with pytest.raises(FramingError):
        encode_measured_values(words, **kwargs)


def test_decode_errors_are_typed(acfr_raw: np.ndarray) -> None:
    good = encode_measured_values(acfr_raw[5])
    with pytest.raises(FramingError):
        decode_telegram(b"")
    with pytest.raises(FramingError):
        decode_telegram(b"\x03" + good[1:])
    with pytest.raises(FramingError):
        decode_telegram(good[:-1])
    with pytest.raises(CrcError):
        decode_telegram(good[:-1] + bytes([good[-1] ^ 1]))
    # CRC-valid but wrong command, wrong count, reserved unit
    with pytest.raises(FramingError, match="command"):
        decode_telegram(with_crc(bytes.fromhex("02 80 03 00 A0 00 10")))
    with pytest.raises(FramingError, match="count"):
        decode_telegram(with_crc(bytes.fromhex("02 80 06 00 B0 02 00 01 00 10")))
    with pytest.raises(FramingError, match="unit"):
        decode_telegram(with_crc(bytes.fromhex("02 80 06 00 B0 01 80 01 00 10")))
    with pytest.raises(FramingError, match="LEN"):
        decode_telegram(bytes.fromhex("02 80 FF FF B0") + bytes(70000))


def test_every_single_byte_corruption_is_detected(acfr_raw: np.ndarray) -> None:
    good = encode_measured_values(acfr_raw[11][:40])
    for i in range(len(good)):
        bad = bytearray(good)
        bad[i] ^= 0x5A
        with pytest.raises(TelegramError):
            decode_telegram(bytes(bad))


# ---------------------------------------------------------------- stream parser


def _stream(acfr_raw: np.ndarray, n: int) -> list[bytes]:
    return [encode_measured_values(acfr_raw[k]) for k in range(n)]


def _feed_in_chunks(parser: LmsStreamParser, data: bytes, sizes: np.ndarray) -> list:
    out = []
    pos = 0
    i = 0
    while pos < len(data):
        step = int(sizes[i % len(sizes)])
        out += parser.feed(data[pos : pos + step])
        pos += step
        i += 1
    return out


def _accounted(p: LmsStreamParser) -> int:
    s = p.stats
    return s.telegram_bytes + s.other_bytes + s.garbage_bytes + p.pending_bytes


@pytest.mark.parametrize("chunk", [1, 7, 731, 732, 733, 5000])
def test_clean_stream_any_chunking(acfr_raw: np.ndarray, chunk: int) -> None:
    tels = _stream(acfr_raw, 12)
    p = LmsStreamParser()
    out = _feed_in_chunks(p, b"".join(tels), np.array([chunk]))
    assert len(out) == 12
    assert all(np.array_equal(t.words, acfr_raw[k]) for k, t in enumerate(out))
    assert p.stats.telegrams == 12 and p.stats.garbage_bytes == 0
    assert p.stats.crc_errors == p.stats.framing_errors == p.stats.false_stx == 0
    assert p.pending_bytes == 0


def test_garbage_partial_and_bad_crc_resynchronise(acfr_raw: np.ndarray) -> None:
    tels = _stream(acfr_raw, 6)
    corrupted = bytearray(tels[2])
    corrupted[100] ^= 0xFF
    garbage = b"\x06\x15\xaa\x02\x02\x80"  # ACK, NAK, noise, false STX, false header start
    stream = (garbage + tels[0] + tels[1][:300] + tels[1] + bytes(corrupted) + garbage
              + tels[3] + b"\x02\x80\xff\x7f" + tels[4] + tels[5])
    p = LmsStreamParser()
    rng = np.random.default_rng(3)
    out = _feed_in_chunks(p, stream, rng.integers(1, 900, 64))
    got = [t.words for t in out]
    # telegram 1 is preceded by its own truncated copy: the parser finds the real one
    expect = [acfr_raw[k] for k in (0, 1, 3, 4, 5)]
    assert len(got) == 5 and all(np.array_equal(a, b) for a, b in zip(got, expect, strict=True))
    assert p.stats.crc_errors >= 2  # the truncated copy and the corrupted telegram
    assert p.stats.oversize >= 1 and p.stats.false_stx >= 3  # LEN 0x7FFF; the noise's STXs
    assert p.stats.garbage_bytes >= 2 * len(garbage) + 300 + len(corrupted)
    assert _accounted(p) == len(stream) == p.stats.bytes_in


def test_telegram_behind_a_false_stx_with_plausible_header(acfr_raw: np.ndarray) -> None:
    tel = encode_measured_values(acfr_raw[0])
    fake = tel[:7] + b"\x00" * 20  # a header promising 726 bytes, then the real telegram
    p = LmsStreamParser()
    out = p.feed(fake + tel)
    assert len(out) == 1 and np.array_equal(out[0].words, acfr_raw[0])
    # two false candidates: the fake STX (a measured-values header failing its CRC: a
    # telegram cut short), and the 0x02 high byte of its LEN 0x02D6 (address 0xB0,
    # command 0x01: no response bit, rejected at the header: garbage)
    assert p.stats.crc_errors == 1
    assert p.stats.false_stx == 1 and p.stats.framing_errors == 0
    assert p.stats.garbage_bytes == len(fake)


def test_other_commands_are_skipped_and_counted(acfr_raw: np.ndarray) -> None:
    ack = bytes.fromhex("02 80 03 00 A0 00 10 16 0A")
    tel = encode_measured_values(acfr_raw[1])
    p = LmsStreamParser()
    out = p.feed(ack + tel + ack)
    assert len(out) == 1
    assert p.stats.other_telegrams == 2 and p.stats.other_bytes == 2 * len(ack)
    assert p.stats.garbage_bytes == 0


def test_host_bit_check_can_be_disabled() -> None:
    tel = encode_measured_values(np.array([5, 6], np.uint16), address=0x00)
    p = LmsStreamParser()
    assert p.feed(tel) == []
    assert p.stats.false_stx == 2  # the real STX, and the count word's 0x02 byte
    assert len(LmsStreamParser(require_host_bit=False).feed(tel)) == 1


def test_request_telegrams_are_not_waited_for(acfr_raw: np.ndarray) -> None:
    """A host-to-LMS request (command without the response bit) is rejected at once,
    so a false header promising many bytes does not delay the next real telegram."""
    request_like = bytes.fromhex("02 80 20 03 30")  # LEN 800, command 0x30
    tel = encode_measured_values(acfr_raw[2])
    p = LmsStreamParser()
    out = p.feed(request_like + tel)
    assert len(out) == 1 and p.pending_bytes == 0
    assert p.stats.false_stx == 1 and p.stats.crc_errors == 0


def test_a_stray_stx_is_garbage_not_a_telegram() -> None:
    """Noise holds one 0x02 in 256 bytes: each is a false STX (garbage), never a lost
    telegram; a real telegram in the noise is still found."""
    rng = np.random.default_rng(7)
    noise = rng.integers(0, 256, 2_000_000, dtype=np.uint8).tobytes()
    tel = encode_measured_values(np.arange(361, dtype=np.uint16))
    p = LmsStreamParser()
    out = p.feed(noise[:1_000_000] + tel + noise[1_000_000:])
    assert len(out) == 1
    stx = noise.count(b"\x02")
    assert stx > 7000
    lost = p.stats.crc_errors + p.stats.framing_errors
    assert lost == 0, p.stats  # no stray STX counted as a telegram
    # each is one false STX (a few at the very end may still wait in the pending buffer)
    assert stx - 3 <= p.stats.false_stx <= stx, p.stats


def test_buffer_stays_bounded_on_noise() -> None:
    rng = np.random.default_rng(11)
    p = LmsStreamParser()
    total = 0
    for _ in range(40):
        chunk = rng.integers(0, 256, 25_000, dtype=np.uint8)
        chunk[rng.integers(0, chunk.size, 2000)] = 0x02  # many false STX
        data = chunk.tobytes()
        total += len(data)
        p.feed(data)
        assert p.pending_bytes < MAX_TELEGRAM_BYTES
    assert _accounted(p) == total
    p.reset()
    assert p.pending_bytes == 0 and p.stats.garbage_bytes + p.stats.other_bytes == total
