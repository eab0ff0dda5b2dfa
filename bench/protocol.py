"""Benchmark of the wire contract's codecs (a benchmark, not a test).

Usage::

    .venv/bin/python bench/protocol.py          # table
    .venv/bin/python bench/protocol.py --json   # one JSON object

Figures (best of ``--repeat`` rounds, each the mean over a batch, in this thread's CPU
time ``time.thread_time``: the cost on one core, whatever else the shared machine runs):

- ``scan_roundtrip_us``: protocol.messages encode + decode of a 361-beam LaserScan
  (target <= 15 us); ``scan_roundtrip_us_wall`` the same on the wall clock
  (``time.perf_counter``, counts the time other processes take the core).
- ``lms_parse_mb_per_s``: LmsStreamParser throughput on a stream of real ACFR scans
  encoded as 732-byte telegrams, fed in 4096-byte reads; ``lms_parse_noisy_mb_per_s``
  the same with garbage bursts and corrupted telegrams mixed in. The sensor produces
  75 Hz x 732 B = 0.055 MB/s.
- ``lms_encode_us`` / ``lms_decode_us``: one 361-value telegram; ``lms_crc16_us``: CRC
  over 730 bytes.
- ``can_pack_parse_us``: CanPacker.pack + CanParser.parse of one WheelEncoder frame.
"""

from __future__ import annotations

import _boot  # noqa: F401  (bench/_boot.py: one BLAS thread, the checkout first on sys.path)

import argparse
import json
import time
from collections.abc import Callable

import numpy as np

from protocol.can import CanPacker, CanParser
from protocol.lms import (
    LmsStreamParser,
    crc16,
    decode_telegram,
    encode_measured_values,
)
from protocol.paths import DATA_DIR
from protocol.vehicle import default_profile


def best_us(fn: Callable[[], object], *, batch: int, repeat: int,
            clock: Callable[[], float] = time.thread_time) -> float:
    """Return the best over ``repeat`` rounds of the mean time of ``fn`` in a batch, us.

    The default clock is this thread's CPU time: the cost on one core, not counting the
    time the shared machine gives to other processes (``time.perf_counter`` for wall).
    """
    best = float("inf")
    for _ in range(repeat):
        t0 = clock()
        for _ in range(batch):
            fn()
        best = min(best, (clock() - t0) / batch)
    return best * 1e6


def acfr_words() -> np.ndarray:
    """(K, 361) uint16 raw LMS words of ACFR run 1."""
    with np.load(DATA_DIR / "run1_laser.npz") as z:
        return np.asarray(z["raw"], dtype=np.uint16)


def bench_scan_roundtrip(words: np.ndarray, repeat: int,
                         clock: Callable[[], float] = time.thread_time) -> float | None:
    """encode + decode of a 361-beam LaserScan; None if protocol.messages is missing."""
    try:
        from protocol.messages import Header, LaserScan, decode, encode
    except ImportError:
        return None
    laser = default_profile().laser  # the ACFR ute's LMS, as the logs
    ranges_m, intensity = laser.ranges_from_words(words[100])
    msg = LaserScan(
        Header(stamp_ns=1_000_000_000, seq=1, source="bench"),
        angle_min_rad=laser.angle_min_rad,
        angle_increment_rad=laser.angle_increment_rad,
        range_max_m=laser.range_max_m,
        ranges_m=ranges_m,
        intensity=intensity,
        scan_rate_hz=laser.scan_rate_hz,
        rx_stamp_ns=1_000_000_500,
    )
    out = decode(encode(msg), LaserScan)
    assert np.array_equal(out.ranges_m, ranges_m, equal_nan=True)
    return best_us(lambda: decode(encode(msg), LaserScan), batch=2000, repeat=repeat, clock=clock)


def make_stream(words: np.ndarray, *, noisy: bool, seed: int = 0) -> bytes:
    """Concatenate telegrams of every ACFR scan; with ``noisy``, add garbage bursts
    before ~10 % of them and corrupt one byte in ~5 %."""
    rng = np.random.default_rng(seed)
    parts = []
    for w in words:
        tel = encode_measured_values(w)
        if noisy and rng.random() < 0.10:
            parts.append(rng.integers(0, 256, int(rng.integers(1, 64)), dtype=np.uint8).tobytes())
        if noisy and rng.random() < 0.05:
            bad = bytearray(tel)
            bad[int(rng.integers(0, len(bad)))] ^= 0xFF
            tel = bytes(bad)
        parts.append(tel)
    return b"".join(parts)


def bench_stream(stream: bytes, repeat: int, chunk: int = 4096) -> tuple[float, int]:
    """Return (MB/s, telegrams found) of LmsStreamParser on ``stream``."""
    chunks = [stream[i : i + chunk] for i in range(0, len(stream), chunk)]
    best = float("inf")
    found = 0
    for _ in range(repeat):
        parser = LmsStreamParser()
        t0 = time.thread_time()
        for c in chunks:
            parser.feed(c)
        best = min(best, time.thread_time() - t0)
        found = parser.stats.telegrams
    return len(stream) / best / 1e6, found


def run(repeat: int) -> dict[str, float | int | None]:
    words = acfr_words()
    tel = encode_measured_values(words[100])
    body = tel[:-2]
    packer, parser = CanPacker(), CanParser()

    def can_round() -> None:
        parser.parse(*packer.pack("WheelEncoder", {"encoder_ticks": 1234,
                                                   "speed_raw_counts": 100}))

    clean = make_stream(words, noisy=False)
    noisy = make_stream(words, noisy=True)
    clean_mbps, clean_found = bench_stream(clean, repeat)
    noisy_mbps, noisy_found = bench_stream(noisy, repeat)
    return {
        "scan_roundtrip_us": bench_scan_roundtrip(words, repeat),
        "scan_roundtrip_us_wall": bench_scan_roundtrip(words, repeat, time.perf_counter),
        "lms_parse_mb_per_s": clean_mbps,
        "lms_parse_noisy_mb_per_s": noisy_mbps,
        "lms_telegrams_per_s": clean_mbps * 1e6 / len(tel),
        "lms_stream_bytes": len(clean),
        "lms_stream_telegrams": len(words),
        "lms_stream_found": clean_found,
        "lms_noisy_found": noisy_found,
        "lms_encode_us": best_us(lambda: encode_measured_values(words[100]), batch=2000,
                                 repeat=repeat),
        "lms_decode_us": best_us(lambda: decode_telegram(tel), batch=2000, repeat=repeat),
        "lms_crc16_us": best_us(lambda: crc16(body), batch=2000, repeat=repeat),
        "can_pack_parse_us": best_us(can_round, batch=2000, repeat=repeat),
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    ap.add_argument("--repeat", type=int, default=7, help="rounds per figure (best is kept)")
    args = ap.parse_args(argv)
    results = run(max(1, args.repeat))
    if args.json:
        print(json.dumps(results))
        return 0
    targets = {"scan_roundtrip_us": "<= 15", "lms_parse_mb_per_s": ">= 0.055 (75 Hz)"}
    print(f"{'figure':28s} {'value':>12s}  target")
    for k, v in results.items():
        shown = "n/a" if v is None else (f"{v:12.2f}" if isinstance(v, float) else f"{v:12d}")
        print(f"{k:28s} {shown:>12s}  {targets.get(k, '')}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
