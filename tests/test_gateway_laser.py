"""LaserIngest: LMS telegrams (real ACFR words) -> scans; garbage, truncation, CRC counted."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from protocol.lms import encode_measured_values
from protocol.messages import LaserScan, decode, encode
from protocol.paths import DATA_DIR
from protocol.vehicle import load_profile
from services.gateway.laser_ingest import DROP_REASONS, LaserIngest

LASER = load_profile("acfr_ute").laser


@pytest.fixture(scope="module")
def acfr_words() -> np.ndarray:
    """(K, 361) uint16 raw words of the first 20 scans of ACFR run 1."""
    with np.load(DATA_DIR / "run1_laser.npz") as z:
        return np.asarray(z["raw"][:20], dtype=np.uint16)


def _expected(words: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    range_cm = words & 0x1FFF
    ranges = range_cm.astype(np.float64) / 100.0
    bad = range_cm >= 8000
    bad[:7] = True  # masked beams 0-6 of the ute
    bad |= ranges < LASER.range_min_m
    ranges[bad] = np.nan
    inten = (words >> 13).astype(np.uint8)
    inten[bad] = 0
    return ranges, inten


def test_real_acfr_scan_becomes_laser_frame_scan(acfr_words: np.ndarray) -> None:
    ingest = LaserIngest(LASER)
    r = ingest.feed(encode_measured_values(acfr_words[0]), rx_stamp_ns=123_456_789)
    assert r.drops == {}
    (scan,) = r.messages
    want_r, want_i = _expected(acfr_words[0])
    assert scan.ranges_m.dtype == np.float32 and scan.ranges_m.shape == (361,)
    np.testing.assert_allclose(scan.ranges_m, want_r, rtol=0, atol=1e-5, equal_nan=True)
    assert np.array_equal(scan.intensity, want_i)
    assert np.isnan(scan.ranges_m[:7]).all()
    assert 0 < np.isfinite(scan.ranges_m).sum() < 361
    # Angles in the laser frame: beam j at j * 0.5 deg - 90 deg; beam 180 straight ahead.
    angles = scan.angles_rad()
    assert angles[0] == pytest.approx(-math.pi / 2)
    assert angles[180] == pytest.approx(0.0, abs=1e-12)
    assert angles[360] == pytest.approx(math.pi / 2)
    assert scan.range_max_m == pytest.approx(80.0)
    assert scan.scan_rate_hz == pytest.approx(LASER.scan_rate_hz)
    assert (scan.header.stamp_ns, scan.rx_stamp_ns, scan.hw_stamp_ns) == (123_456_789,) * 2 + (None,)
    back = decode(encode(scan), LaserScan)
    np.testing.assert_array_equal(back.ranges_m, scan.ranges_m)


def test_stream_in_odd_chunks_with_garbage(acfr_words: np.ndarray) -> None:
    rng = np.random.default_rng(1)
    parts = []
    for w in acfr_words:
        parts.append(rng.integers(0, 256, int(rng.integers(0, 40))).astype(np.uint8).tobytes())
        parts.append(encode_measured_values(w))
    stream = b"".join(parts)
    ingest = LaserIngest(LASER)
    scans: list[LaserScan] = []
    pos = 0
    stamp = 0
    while pos < len(stream):
        n = int(rng.integers(1, 300))
        stamp += 1
        scans += ingest.feed(stream[pos : pos + n], stamp).messages
        pos += n
    assert len(scans) == len(acfr_words)
    for scan, w in zip(scans, acfr_words, strict=True):
        np.testing.assert_allclose(scan.ranges_m, _expected(w)[0], atol=1e-5, equal_nan=True)
    stamps = [s.rx_stamp_ns for s in scans]
    assert stamps == sorted(stamps) and len(set(stamps)) == len(stamps)
    assert ingest.parser.stats.garbage_bytes > 0


def test_bad_crc_is_counted_and_dropped(acfr_words: np.ndarray) -> None:
    good = encode_measured_values(acfr_words[0])
    bad = bytearray(encode_measured_values(acfr_words[1]))
    bad[100] ^= 0x40
    ingest = LaserIngest(LASER)
    r = ingest.feed(good + bytes(bad) + good, 1)
    assert len(r.messages) == 2
    assert r.drops.get("bad_crc", 0) >= 1 and ingest.drops["bad_crc"] == r.drops["bad_crc"]
    assert r.last_error


def test_truncated_telegram_is_counted(acfr_words: np.ndarray) -> None:
    good = encode_measured_values(acfr_words[0])
    ingest = LaserIngest(LASER)
    # A telegram cut short, then a whole one: the cut one fails its CRC, the next is found.
    r = ingest.feed(good[:400] + good, 1)
    assert len(r.messages) == 1
    assert sum(r.drops.values()) >= 1 and set(r.drops) <= {"bad_crc", "bad_framing"}
    # A telegram cut short by the link closing: discarded on reset as truncated.
    assert ingest.feed(good[:500], 2).messages == []
    assert ingest.reset().drops == {"truncated": 1}
    assert ingest.reset().drops == {}
    assert len(ingest.feed(good, 3).messages) == 1


def test_garbage_stream_gives_no_scans_and_counts(acfr_words: np.ndarray) -> None:
    rng = np.random.default_rng(7)
    ingest = LaserIngest(LASER)
    junk = rng.integers(0, 256, 20_000).astype(np.uint8)
    junk[::50] = 0x02  # many false STX
    junk[1::50] = 0x80
    for k in range(0, len(junk), 512):
        assert ingest.feed(junk[k : k + 512].tobytes(), k).messages == []
    assert ingest.parser.stats.garbage_bytes > 10_000
    # every false STX is garbage, none a dropped telegram
    assert ingest.parser.stats.false_stx >= 400 - 2
    assert sum(ingest.drops.values()) == 0, ingest.drops
    # The stream recovers at once when real telegrams follow.
    assert len(ingest.feed(encode_measured_values(acfr_words[0]) * 2, 1).messages) >= 1


def test_wrong_beam_count_and_partial_scan_dropped() -> None:
    ingest = LaserIngest(LASER)
    r = ingest.feed(encode_measured_values(np.full(200, 500, np.uint16)), 1)
    assert r.messages == [] and r.drops == {"beam_count": 1}
    assert "200 values" in r.last_error and "181, 201, 361" in r.last_error
    r = ingest.feed(encode_measured_values(np.full(361, 500, np.uint16), partial_scan=True), 1)
    assert r.messages == [] and r.drops == {"partial_scan": 1}


def test_mm_unit_scales_ranges() -> None:
    words = np.full(361, 1234, np.uint16)
    scan = LaserIngest(LASER).feed(encode_measured_values(words, unit_mm=True), 1).messages[0]
    assert scan.ranges_m[100] == pytest.approx(1.234, abs=1e-6)
    assert scan.range_max_m == pytest.approx(8.0)


def test_datagrams(acfr_words: np.ndarray) -> None:
    ingest = LaserIngest(LASER, stamp_offset_ns=1_000)
    good = encode_measured_values(acfr_words[3])
    (scan,) = ingest.feed_datagram(good, 5_000).messages
    assert (scan.header.stamp_ns, scan.rx_stamp_ns) == (4_000, 5_000)
    bad = bytearray(good)
    bad[-1] ^= 1
    assert ingest.feed_datagram(bytes(bad), 1).drops == {"bad_crc": 1}
    assert ingest.feed_datagram(good[:-10], 1).drops == {"bad_framing": 1}
    assert ingest.feed_datagram(b"", 1).drops == {"bad_framing": 1}


@settings(max_examples=150, deadline=None)
@given(st.lists(st.binary(max_size=900), max_size=12), st.data())
def test_random_chunks_never_raise(chunks: list[bytes], data: st.DataObject) -> None:
    ingest = LaserIngest(LASER)
    good = encode_measured_values(np.arange(361, dtype=np.uint16) * 20)
    total = 0
    for k, c in enumerate(chunks):
        if data.draw(st.booleans()):
            c = c + good  # mix valid telegrams in
        r = ingest.feed(c, k)
        total += len(r.messages)
        for s in r.messages:
            assert s.ranges_m.shape == (361,)
            decode(encode(s), LaserScan)
        ingest.feed_datagram(c, k)
        if data.draw(st.booleans()):
            ingest.reset()
    assert set(ingest.drops) == set(DROP_REASONS)
    assert ingest.scans_out >= total
