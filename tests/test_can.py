"""CAN frames of the ACFR ute: DBC layout, golden bytes, round trips, counter/checksum checks."""

from __future__ import annotations

import ast
import csv
from pathlib import Path

import pytest

from protocol.can import (
    DEFAULT_DBC,
    STEERING_LVDT_ID,
    WHEEL_ENCODER_ID,
    CanPacker,
    CanParser,
    Hysteresis,
    crc8_j1850,
    load_frames,
    ticks_delta,
)
from protocol.errors import (
    ChecksumError,
    CounterError,
    DlcError,
    EncodeError,
    ProtocolError,
    UnknownFrameError,
)
from protocol.paths import DATA_DIR, PROTOCOL_DIR


def crc8_bitwise(data: bytes) -> int:
    """Independent CRC-8/SAE-J1850: bit by bit, no table (poly 0x1D, init/xorout 0xFF)."""
    reg = 0xFF
    for byte in data:
        for bit in range(7, -1, -1):
            top = (reg >> 7) & 1
            inbit = (byte >> bit) & 1
            reg = (reg << 1) & 0xFF
            if top ^ inbit:
                reg ^= 0x1D
    return reg ^ 0xFF


def _ute_rows(run: int) -> list[dict[str, str]]:
    with open(DATA_DIR / f"run{run}_ute.csv", newline="") as f:
        return list(csv.DictReader(f))


# ---------------------------------------------------------------- DBC layout


def test_dbc_frames_ids_and_lengths() -> None:
    frames = {f.name: f for f in load_frames()}
    assert set(frames) == {"WheelEncoder", "SteeringLvdt"}
    assert frames["WheelEncoder"].frame_id == WHEEL_ENCODER_ID == 0x110
    assert frames["SteeringLvdt"].frame_id == STEERING_LVDT_ID == 0x120
    assert all(f.dlc == 8 and f.checksum_byte == 7 and f.counter_modulo == 16
               for f in frames.values())
    assert frames["WheelEncoder"].signals == ("encoder_ticks", "speed_raw_counts")
    assert frames["SteeringLvdt"].signals == ("steer_raw_counts",)
    assert CanParser().frame_ids() == {0x110, 0x120}
    assert DEFAULT_DBC == PROTOCOL_DIR / "can" / "vehicle.dbc"


def test_crc8_check_value() -> None:
    assert crc8_j1850(b"123456789") == 0x4B
    assert crc8_bitwise(b"123456789") == 0x4B
    for data in (b"", b"\x00", b"\xff" * 9, bytes(range(40))):
        assert crc8_j1850(data) == crc8_bitwise(data)


def test_protocol_can_sources_do_not_import_python_can() -> None:
    for path in (PROTOCOL_DIR / "can").glob("*.py"):
        tree = ast.parse(path.read_text())
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                names = [node.module or ""]
            else:
                continue
            assert not any(n == "can" or n.startswith("can.") for n in names), (path, names)


# ---------------------------------------------------------------- golden bytes


def test_wheel_encoder_golden_bytes() -> None:
    fid, data = CanPacker().encode_wheel_encoder(0x1234, 232)
    body = bytes([0x34, 0x12, 0xE8, 0x00, 0x00, 0x00, 0x00])  # ticks LE, speed LE, pad, ctr 0
    expected = body + bytes([crc8_bitwise(bytes([0x10, 0x01]) + body)])
    assert fid == 0x110
    assert data == expected


def test_wheel_encoder_negative_speed_and_signed_log_ticks() -> None:
    packer = CanPacker()
    packer.pack("WheelEncoder", {"encoder_ticks": 0, "speed_raw_counts": 0})  # counter 0
    fid, data = packer.encode_wheel_encoder(-2, -49)  # the log prints ticks as int16
    body = bytes([0xFE, 0xFF, 0xCF, 0xFF, 0x00, 0x00, 0x01])  # counter 1 in byte 6
    assert data == body + bytes([crc8_bitwise(bytes([0x10, 0x01]) + body)])
    parsed = CanParser().parse(fid, data)
    assert parsed.values == {"encoder_ticks": 0xFFFE, "speed_raw_counts": -49}


def test_steering_golden_bytes_with_counter_in_low_nibble() -> None:
    packer = CanPacker()
    for _ in range(5):
        packer.encode_steering(2022)
    fid, data = packer.encode_steering(0xABC)  # sixth frame: counter 5
    body = bytes([0xBC, 0x0A, 0, 0, 0, 0, 0x05])
    assert fid == 0x120
    assert data == body + bytes([crc8_bitwise(bytes([0x20, 0x01]) + body)])


# ---------------------------------------------------------------- round trips


@pytest.mark.parametrize("run", [1, 2])
def test_every_logged_value_round_trips(run: int) -> None:
    packer, parser = CanPacker(), CanParser()
    rows = _ute_rows(run)
    for row in rows:
        ticks, speed, steer = int(row["counts_raw"]), int(row["speed_raw"]), int(row["steer_raw"])
        w = parser.parse(*packer.encode_wheel_encoder(ticks, speed))
        s = parser.parse(*packer.encode_steering(steer))
        assert w.values == {"encoder_ticks": ticks & 0xFFFF, "speed_raw_counts": speed}
        assert s.values == {"steer_raw_counts": steer}
    assert parser.stats.frames_ok == 2 * len(rows)
    assert sum(parser.stats.errors_by_kind().values()) == 0
    assert parser.is_valid("WheelEncoder") and parser.is_valid("SteeringLvdt")


def test_counter_rolls_over_modulo_16() -> None:
    packer, parser = CanPacker(), CanParser()
    counters = [parser.parse(*packer.encode_steering(100)).counter for _ in range(40)]
    assert counters == [i % 16 for i in range(40)]


def test_ticks_delta_wraps() -> None:
    assert ticks_delta(0, 65535) == 1
    assert ticks_delta(65535, 0) == -1
    assert ticks_delta(5, 3) == 2
    assert ticks_delta(-32768, 32767) == 1


# ---------------------------------------------------------------- parse errors


def test_unknown_id_and_dlc_errors_are_typed_and_counted() -> None:
    packer, parser = CanPacker(), CanParser()
    fid, data = packer.encode_steering(2000)
    with pytest.raises(UnknownFrameError):
        parser.parse(0x7FF, data)
    with pytest.raises(DlcError):
        parser.parse(fid, data[:7])
    with pytest.raises(DlcError):
        parser.parse(fid, data + b"\x00")
    assert parser.stats.errors_by_kind() == {"unknown_id": 1, "dlc": 2, "checksum": 0,
                                             "counter": 0}
    assert isinstance(UnknownFrameError("x"), ProtocolError)


def test_every_single_bit_flip_is_a_checksum_error() -> None:
    fid, data = CanPacker().encode_wheel_encoder(12345, 77)
    for bit in range(64):
        bad = bytearray(data)
        bad[bit // 8] ^= 1 << (bit % 8)
        parser = CanParser()
        with pytest.raises(ChecksumError):
            parser.parse(fid, bytes(bad))
        assert parser.stats.checksum_errors == 1


def test_frame_under_another_id_fails_checksum() -> None:
    fid, data = CanPacker().encode_wheel_encoder(1, 1)
    with pytest.raises(ChecksumError):
        CanParser().parse(STEERING_LVDT_ID, data)


def test_repeated_and_skipped_counters() -> None:
    packer, parser = CanPacker(), CanParser()
    parser.parse(*packer.encode_steering(1))  # counter 0
    parser.parse(*packer.encode_steering(1))  # counter 1
    with pytest.raises(CounterError, match="repeated"):
        parser.parse(*packer.pack("SteeringLvdt", {"steer_raw_counts": 1}, counter=1))
    # the packer continues from the override: counter 2 is in sequence again
    assert parser.parse(*packer.encode_steering(1)).counter == 2
    with pytest.raises(CounterError, match="skipped"):
        parser.parse(*packer.pack("SteeringLvdt", {"steer_raw_counts": 1}, counter=9))
    assert parser.parse(*packer.encode_steering(1)).counter == 10  # resynchronised
    assert parser.stats.counter_errors == 2
    # counters are per frame: the wheel encoder's first frame is fine at any value
    assert parser.parse(*packer.pack(
        "WheelEncoder", {"encoder_ticks": 0, "speed_raw_counts": 0}, counter=7)).counter == 7


def test_validity_hysteresis() -> None:
    packer = CanPacker()
    parser = CanParser(counter_hysteresis=Hysteresis(valid_after=3, invalid_after=2))
    fid, good = packer.encode_steering(1)

    def ok() -> None:
        parser.parse(*packer.encode_steering(1))

    def bad() -> None:
        with pytest.raises(ChecksumError):
            parser.parse(fid, good[:7] + bytes([good[7] ^ 0xFF]))

    assert not parser.is_valid("SteeringLvdt")
    parser.parse(fid, good)
    ok()
    assert not parser.is_valid("SteeringLvdt")  # 2 good
    ok()
    assert parser.is_valid("SteeringLvdt")  # 3 good
    bad()
    assert parser.is_valid("SteeringLvdt")  # 1 bad: still valid
    ok()
    bad()
    assert parser.is_valid("SteeringLvdt")  # bad streak broken by a good frame
    bad()
    assert not parser.is_valid("SteeringLvdt")  # 2 bad in a row
    ok()
    ok()
    assert not parser.is_valid("SteeringLvdt")
    ok()
    assert parser.is_valid("SteeringLvdt")
    assert not parser.is_valid("WheelEncoder")  # never seen


def test_last_good_stamp_is_kept() -> None:
    packer, parser = CanPacker(), CanParser()
    parser.parse(*packer.encode_steering(1), stamp_ns=1_000)
    fid, data = packer.encode_steering(1)
    with pytest.raises(ChecksumError):
        parser.parse(fid, data[:7] + bytes([data[7] ^ 1]), stamp_ns=2_000)
    assert parser.last_good_stamp_ns("SteeringLvdt") == 1_000


def test_hysteresis_rejects_zero() -> None:
    with pytest.raises(ValueError):
        Hysteresis(valid_after=0)


# ---------------------------------------------------------------- pack errors


@pytest.mark.parametrize(
    ("frame", "values", "counter"),
    [
        ("Nope", {"steer_raw_counts": 1}, None),
        ("SteeringLvdt", {}, None),
        ("SteeringLvdt", {"steer_raw_counts": 1, "extra": 2}, None),
        ("SteeringLvdt", {"steer_raw_counts": 4096}, None),
        ("SteeringLvdt", {"steer_raw_counts": -1}, None),
        ("SteeringLvdt", {"steer_raw_counts": 1.5}, None),
        ("SteeringLvdt", {"steer_raw_counts": True}, None),
        ("SteeringLvdt", {"steer_raw_counts": 1}, 16),
        ("WheelEncoder", {"encoder_ticks": 65536, "speed_raw_counts": 0}, None),
        ("WheelEncoder", {"encoder_ticks": 0, "speed_raw_counts": 40000}, None),
        ("WheelEncoder", {"encoder_ticks": 0, "speed_raw_counts": 0, "counter": 1}, None),
    ],
)
def test_pack_rejects_bad_values(frame: str, values: dict, counter: int | None) -> None:
    with pytest.raises(EncodeError):
        CanPacker().pack(frame, values, counter=counter)


def test_loading_a_dbc_without_counter_fails(tmp_path: Path) -> None:
    from protocol.can import DbcError

    text = DEFAULT_DBC.read_text().replace(
        ' SG_ counter : 48|4@1+ (1,0) [0|15] "" GATEWAY\n', "", 1)
    bad = tmp_path / "bad.dbc"
    bad.write_text(text)
    with pytest.raises(DbcError, match="counter"):
        CanParser(bad)
