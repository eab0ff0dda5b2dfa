"""CanIngest: frames packed by protocol.can's packer -> odometry; bad frames counted."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from protocol.can import STEERING_LVDT_ID, WHEEL_ENCODER_ID, CanPacker, Hysteresis
from protocol.messages import Odometry, decode, encode
from protocol.vehicle import load_profile
from services.gateway.can_ingest import DROP_REASONS, CanIngest

PROFILE = load_profile("acfr_ute")
PERIOD_NS = 25_000_000  # 40 Hz


def _truth(n: int) -> tuple[np.ndarray, np.ndarray]:
    """A drive: wheel speed m/s and steering rad per 25 ms sample."""
    t = np.arange(n) * 0.025
    speed = 2.0 + 1.5 * np.sin(0.7 * t)
    steer = 0.5 * np.sin(0.4 * t + 0.3)
    return speed, steer


def _stream(packer: CanPacker, speed: np.ndarray, steer: np.ndarray):
    """Frames of the drive: per sample, steering then encoder, host-stamped."""
    ticks = 0
    for k, (v, s) in enumerate(zip(speed, steer, strict=True)):
        raw_speed = PROFILE.speed_raw(float(v))
        ticks += raw_speed
        rx = 1_000_000_000 + k * PERIOD_NS
        yield (*packer.encode_steering(PROFILE.steer_raw(float(s))), None, rx)
        yield (*packer.encode_wheel_encoder(ticks, raw_speed), None, rx + 100_000)


def _feed_all(ingest: CanIngest, frames) -> tuple[list[Odometry], dict[str, int]]:
    out: list[Odometry] = []
    drops: dict[str, int] = {}
    for arb_id, data, hw, rx in frames:
        r = ingest.feed(arb_id, data, hw, rx)
        out += r.messages
        for k, n in r.drops.items():
            drops[k] = drops.get(k, 0) + n
    return out, drops


def test_good_stream_gives_odometry_equal_to_truth_within_quantisation() -> None:
    speed, steer = _truth(400)
    ingest = CanIngest(PROFILE)
    odom, drops = _feed_all(ingest, _stream(CanPacker(), speed, steer))
    assert drops == {}
    assert len(odom) == len(speed)  # one per encoder frame, steering arrives first
    got_v = np.array([o.wheel_speed_mps for o in odom])
    got_s = np.array([o.steer_rad for o in odom])
    speed_q = PROFILE.speed_mps_per_count / 2
    steer_q = PROFILE.steer_gain * PROFILE.steer_rad_per_count / 2
    assert np.max(np.abs(got_v - speed)) <= speed_q + 1e-12
    assert np.max(np.abs(got_s - steer)) <= steer_q + 1e-12
    # Ticks are cumulative, unsigned 16 bit on the wire; differences are the raw speed.
    ticks = np.array([o.encoder_ticks for o in odom])
    raw = np.array([o.speed_raw_counts for o in odom])
    assert np.array_equal((np.diff(ticks) % 65536), raw[1:] % 65536)
    assert ticks.max() < 65536 and ticks.sum() > 0
    # Stamps: no hardware stamp -> header stamp is the host receive time.
    assert all(o.hw_stamp_ns is None and o.header.stamp_ns == o.rx_stamp_ns for o in odom)
    assert odom[1].header.stamp_ns - odom[0].header.stamp_ns == PERIOD_NS
    # Valid after the hysteresis (3 good frames of each), and encodable on the wire.
    assert [o.header.valid for o in odom[:3]] == [False, False, True]
    assert all(o.header.valid for o in odom[3:])
    assert decode(encode(odom[10]), Odometry) == odom[10]
    assert ingest.frames_ok == 2 * len(speed) and ingest.odometry_out == len(speed)


def test_hardware_stamp_is_used_and_both_stamps_kept() -> None:
    ingest = CanIngest(PROFILE, hysteresis=Hysteresis(1, 1))
    packer = CanPacker()
    ingest.feed(*packer.encode_steering(2022), 5_000, 9_000)
    r = ingest.feed(*packer.encode_wheel_encoder(7, 7), 6_000, 10_000)
    (o,) = r.messages
    assert (o.header.stamp_ns, o.hw_stamp_ns, o.rx_stamp_ns) == (6_000, 6_000, 10_000)
    assert o.header.valid


def test_no_odometry_before_steering_is_known() -> None:
    ingest = CanIngest(PROFILE)
    packer = CanPacker()
    r = ingest.feed(*packer.encode_wheel_encoder(1, 1), None, 1)
    assert r.messages == [] and r.drops == {}


def test_stale_steering_marks_odometry_invalid() -> None:
    ingest = CanIngest(PROFILE, hysteresis=Hysteresis(1, 1), steer_max_age_ns=50_000_000)
    packer = CanPacker()
    ingest.feed(*packer.encode_steering(2022), None, 0)
    # the encoder frame of the same sample (same counter) pairs at once
    (ok,) = ingest.feed(*packer.encode_wheel_encoder(1, 1), None, 40_000_000).messages
    # Steering frames stop: the next encoder frame waits for its steering, then goes
    # out with the latest one when the next frame comes (or on flush).
    assert ingest.feed(*packer.encode_wheel_encoder(2, 1), None, 60_000_000).messages == []
    (late,) = ingest.flush().messages
    assert (ok.header.stamp_ns, late.header.stamp_ns) == (40_000_000, 60_000_000)
    assert ok.header.valid and not late.header.valid
    assert ingest.flush().messages == [] and ingest.steer_unpaired == 1


def test_encoder_first_order_pairs_with_the_same_sample() -> None:
    """hw_sim (like the ute's logger) sends encoder then steering for each sample."""
    speed, steer = _truth(200)
    frames = list(_stream(CanPacker(), speed, steer))
    swapped = []
    for k in range(0, len(frames), 2):  # (steering, encoder) -> (encoder, steering)
        st_f, enc_f = frames[k], frames[k + 1]
        swapped += [(*enc_f[:2], enc_f[2], st_f[3]), (*st_f[:2], st_f[2], st_f[3] + 50_000)]
    ingest = CanIngest(PROFILE)
    odom, drops = _feed_all(ingest, swapped)
    assert drops == {} and len(odom) == len(speed)
    got_s = np.array([o.steer_rad for o in odom])
    steer_q = PROFILE.steer_gain * PROFILE.steer_rad_per_count / 2
    assert np.max(np.abs(got_s - steer)) <= steer_q + 1e-12  # not the previous sample's
    assert [o.header.stamp_ns for o in odom] == [f[3] for f in swapped[::2]]


def test_lost_steering_frame_uses_the_previous_one() -> None:
    ingest = CanIngest(PROFILE, hysteresis=Hysteresis(1, 1))
    packer = CanPacker()
    out = []
    for k in range(4):
        t = k * PERIOD_NS
        out += ingest.feed(*packer.encode_wheel_encoder(k, 1), None, t).messages
        if k != 2:
            out += ingest.feed(*packer.encode_steering(2000 + k), None, t + 1000).messages
        else:
            packer.pack("SteeringLvdt", {"steer_raw_counts": 0})  # lost on the bus
    assert [o.steer_raw_counts for o in out] == [2000, 2001, 2001, 2003]
    assert [o.header.stamp_ns for o in out] == [k * PERIOD_NS for k in range(4)]
    assert ingest.lost_frames == 1 and ingest.drops["stale_counter"] == 0


@pytest.mark.parametrize(
    ("reason", "corrupt"),
    [
        ("bad_checksum", lambda i, d: (i, d[:7] + bytes([d[7] ^ 0x01]))),
        ("bad_dlc", lambda i, d: (i, d[:6])),
        ("unknown_id", lambda i, d: (0x321, d)),
    ],
)
def test_bad_frames_are_counted_and_dropped(reason: str, corrupt) -> None:
    speed, steer = _truth(60)
    frames = list(_stream(CanPacker(), speed, steer))
    # Corrupt every 10th encoder frame (odd index = encoder).
    bad = set(range(21, len(frames), 20))
    frames = [
        (*corrupt(i, d), hw, rx) if k in bad else (i, d, hw, rx)
        for k, (i, d, hw, rx) in enumerate(frames)
    ]
    ingest = CanIngest(PROFILE)
    odom, drops = _feed_all(ingest, frames)
    # The frame after each dropped one shows a counter gap: it is used. A corrupted
    # frame (checksum, DLC) is counted once, as what it is; a frame replaced by one of
    # another id never arrived: the gap is one lost frame.
    lost = len(bad) if reason == "unknown_id" else 0
    assert drops == {reason: len(bad), **({"lost_frames": lost} if lost else {})}
    assert ingest.drops[reason] == len(bad) and ingest.lost_frames == lost
    assert len(odom) == len(speed) - len(bad)
    assert all(math.isfinite(o.wheel_speed_mps) for o in odom)


def test_repeated_counter_is_a_stale_counter_drop() -> None:
    ingest = CanIngest(PROFILE)
    packer = CanPacker()
    ingest.feed(*packer.encode_steering(2022), None, 0)
    ingest.feed(*packer.encode_wheel_encoder(1, 1), None, 1)
    ingest.feed(*packer.encode_steering(2022), None, 2)
    r_good = ingest.feed(*packer.pack("WheelEncoder", {"encoder_ticks": 2, "speed_raw_counts": 1},
                                      counter=1), None, 2)
    r_repeat = ingest.feed(
        *packer.pack("WheelEncoder", {"encoder_ticks": 3, "speed_raw_counts": 1}, counter=1),
        None, 3,
    )
    assert len(r_good.messages) == 1
    assert r_repeat.messages == [] and r_repeat.drops == {"stale_counter": 1}
    assert "counter" in r_repeat.last_error


def test_validity_drops_after_bad_frames_and_recovers() -> None:
    ingest = CanIngest(PROFILE, hysteresis=Hysteresis(valid_after=3, invalid_after=2))
    packer = CanPacker()
    rx = 0

    def good() -> list[Odometry]:
        nonlocal rx
        rx += PERIOD_NS
        ingest.feed(*packer.encode_steering(2022), None, rx)
        return ingest.feed(*packer.encode_wheel_encoder(rx // PERIOD_NS, 1), None, rx).messages

    for _ in range(5):
        good()
    assert ingest.valid()
    flags = []
    for _ in range(2):  # two samples whose steering frame is corrupted -> invalid
        rx += PERIOD_NS
        i, d = packer.encode_steering(2022)
        ingest.feed(i, d[:7] + bytes([d[7] ^ 0xFF]), None, rx)
        flags += [o.header.valid for o in
                  ingest.feed(*packer.encode_wheel_encoder(rx // PERIOD_NS, 1), None, rx).messages]
    assert not ingest.valid()
    flags += [o.header.valid for _ in range(4) for o in good()]
    # The encoder frame of each bad sample waits for a steering frame that never comes and
    # goes out (invalid) when the next frame arrives (the second one inside good(), not
    # collected here); the first good steering frame after the loss is a counter skip
    # (bad), then 3 good ones make the steering valid again.
    assert flags == [False, False, False, False, True], flags


def test_extended_and_remote_frames_are_dropped() -> None:
    ingest = CanIngest(PROFILE)
    i, d = CanPacker().encode_steering(2022)
    assert ingest.feed(i, d, None, 0, is_extended_id=True).drops == {"extended_id": 1}
    assert ingest.feed(i, b"", None, 0, is_remote_frame=True).drops == {"remote_frame": 1}
    assert ingest.foreign_frames == 2


def test_filters_name_exactly_the_dbc_frames() -> None:
    ingest = CanIngest(PROFILE)
    assert ingest.frame_ids() == [WHEEL_ENCODER_ID, STEERING_LVDT_ID]
    assert ingest.can_filters() == [
        {"can_id": WHEEL_ENCODER_ID, "can_mask": 0x7FF, "extended": False},
        {"can_id": STEERING_LVDT_ID, "can_mask": 0x7FF, "extended": False},
    ]


_frame = st.tuples(
    st.one_of(st.sampled_from([WHEEL_ENCODER_ID, STEERING_LVDT_ID]), st.integers(0, 0x7FF)),
    st.binary(min_size=0, max_size=64),
    st.one_of(st.none(), st.integers(0, 2**63)),
    st.integers(0, 2**63),
)


@settings(max_examples=200, deadline=None)
@given(st.lists(_frame, max_size=40))
def test_random_frames_never_raise(frames) -> None:
    ingest = CanIngest(PROFILE, hysteresis=Hysteresis(1, 1))
    packer = CanPacker()
    # Interleave good frames so that odometry is also produced from mixed streams.
    for k, (arb_id, data, hw, rx) in enumerate(frames):
        r = ingest.feed(arb_id, data, hw, rx)
        # At most one drop reason per frame (a counter skip counts every lost frame under
        # one reason) and at most two odometry samples: a waiting one + this one.
        assert len(r.drops) <= 1
        assert len(r.messages) <= 2
        if k % 3 == 0:
            ingest.feed(*packer.encode_steering(k % 4096), hw, rx)
            for o in ingest.feed(*packer.encode_wheel_encoder(k, k), hw, rx).messages:
                assert decode(encode(o), Odometry) == o
    assert set(ingest.drops) == set(DROP_REASONS)
    assert ingest.frames_in == len(frames) + 2 * len(range(0, len(frames), 3))
