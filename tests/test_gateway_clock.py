"""The clock-tracking filter (services/gateway/clock.py): offset + skew, robust to late
arrivals.

Streams are synthetic: local time ``k * T`` of a device whose clock runs 100 ppm fast,
observed on an epoch-ns host clock with late-only delays. Bounds are about twice the
errors measured over seeds 0-9 (``|stamp - true|`` after 30 s at 5 Hz with 20 ms of
jitter: p99 at most 1.26 ms, max 1.65 ms, skew within 10.2 ppm of the truth; after 10 s at
40 Hz: p99 at most 0.39 ms; with the 300 ms stalls at most 0.083 ms).
"""

from __future__ import annotations

import numpy as np
import pytest

from services.gateway.clock import EARLY_RESET, ClockParams, ClockTracker, Fit

EPOCH_NS = 1_700_000_000_000_000_000
SKEW = 100e-6


def _stream(rate_hz: float, seconds: float, jitter_s: float, seed: int,
            stall_s: float = 0.0, stall_every_s: float = 5.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(local_ns, obs_ns, true_ns): a device at ``rate_hz`` with a 100 ppm fast clock,
    observed late by U(0, jitter); with ``stall_s``, the sender stops that long every
    ``stall_every_s`` and sends what fell due at the end of the stall."""
    rng = np.random.default_rng(seed)
    period = int(round(1e9 / rate_hz))
    k = np.arange(int(seconds * rate_hz))
    local = k * period
    true = EPOCH_NS + np.round(local / (1.0 + SKEW)).astype(np.int64)  # the device runs fast
    delay = np.round(rng.uniform(0.0, jitter_s, len(k)) * 1e9).astype(np.int64)
    if stall_s > 0:
        phase = (true - true[0]) % int(stall_every_s * 1e9)
        stalled = phase < int(stall_s * 1e9)
        delay[stalled] = np.maximum(delay[stalled], int(stall_s * 1e9) - phase[stalled])
    return local, true + delay, true


def _errors(local: np.ndarray, obs: np.ndarray, true: np.ndarray, skip_s: float, rate_hz: float,
            tracker: ClockTracker | None = None) -> np.ndarray:
    tr = tracker or ClockTracker()
    err = np.array([tr.update(int(a), int(b)) for a, b in zip(local, obs, strict=True)]) - true
    return np.abs(err[int(skip_s * rate_hz):]) / 1e6  # ms


@pytest.mark.parametrize("seed", range(3))
def test_converges_on_a_scan_stream_with_20ms_jitter_and_100ppm_skew(seed: int) -> None:
    local, obs, true = _stream(5.0, 300.0, 0.020, seed)
    tr = ClockTracker()
    err = _errors(local, obs, true, 30.0, 5.0, tr)
    assert np.percentile(err, 99) < 2.5 and err.max() < 3.3, (np.percentile(err, 99), err.max())
    # the device's clock runs 100 ppm fast: obs - local falls by 100 ppm of local time
    assert tr.skew == pytest.approx(-SKEW, abs=20e-6)
    assert tr.stats.early == 0 and tr.stats.resets == 0


def test_a_faster_stream_converges_to_a_fraction_of_a_millisecond() -> None:
    local, obs, true = _stream(40.0, 120.0, 0.020, 4)
    err = _errors(local, obs, true, 10.0, 40.0)
    assert np.percentile(err, 99) < 0.8, np.percentile(err, 99)


def test_a_sender_stalling_300ms_every_5s_does_not_move_the_stamps() -> None:
    local, obs, true = _stream(40.0, 120.0, 0.002, 5, stall_s=0.3)
    tr = ClockTracker()
    err = _errors(local, obs, true, 10.0, 40.0, tr)
    raw = np.abs(obs - true)[400:] / 1e6
    assert raw.max() > 250.0  # the arrivals really were 300 ms late
    assert err.max() < 0.17, err.max()  # the stamps were not
    assert tr.stats.late > 0.05 * len(local)


def test_epoch_nanoseconds_keep_their_precision() -> None:
    tr = ClockTracker(ClockParams(min_span_ns=0))
    for k in range(50):
        assert tr.update(k * 25_000_000, EPOCH_NS + k * 25_000_000 + 7) == EPOCH_NS + k * 25_000_000 + 7
    f = tr.fit
    assert f is not None and f.local_of(f.at(123_456_789)) == 123_456_789


def test_a_clock_step_restarts_the_line() -> None:
    tr = ClockTracker()
    period = 25_000_000
    for k in range(200):  # 5 s on one line
        tr.update(k * period, EPOCH_NS + k * period)
    # the device clock steps 0.5 s back: every arrival now looks 0.5 s early
    stamps = [tr.update(k * period, EPOCH_NS + k * period - 500_000_000) for k in range(200, 210)]
    assert tr.stats.early == EARLY_RESET and tr.stats.resets == 1
    assert stamps[-1] == EPOCH_NS + 209 * period - 500_000_000


def test_local_time_going_back_restarts_and_inverse_matches() -> None:
    tr = ClockTracker()
    for k in range(100):
        tr.update(1_000_000_000 + k * 10_000_000, EPOCH_NS + k * 10_000_000)
    tr.update(0, EPOCH_NS + 2_000_000_000)  # the adapter restarted its clock
    assert tr.stats.resets == 1 and tr.stamp(0) == EPOCH_NS + 2_000_000_000
    f = Fit(base_ns=EPOCH_NS, offset_ns=12.5, skew=-0.75, ref_ns=10**10)
    for local in (0, 10**10, 3 * 10**10):
        assert abs(f.local_of(f.at(local)) - local) <= 2


def test_params_are_checked() -> None:
    with pytest.raises(ValueError):
        ClockParams(bucket_ns=0)
    with pytest.raises(ValueError):
        ClockParams(prior_skew=0.5, max_skew=0.01)
    with pytest.raises(ValueError):
        ClockParams(prior_skew=-1.0, max_skew=2.0)
    with pytest.raises(RuntimeError):
        ClockTracker().stamp(0)


def test_a_wrapping_adapter_clock_unwraps() -> None:
    from services.gateway.clock import WrappingClock

    w = WrappingClock(60_000_000_000)
    raw = [59_990_000_000, 59_999_000_000, 5_000_000, 20_000_000_000, 40_000_000_000,
           59_000_000_000, 1_000_000_000, 999_000_000]
    got = [w.unwrap(r) for r in raw]
    assert got == [59_990_000_000, 59_999_000_000, 60_005_000_000, 80_000_000_000,
                   100_000_000_000, 119_000_000_000, 121_000_000_000, 120_999_000_000]


def test_a_4x_simulator_maps_host_times_onto_its_clock() -> None:
    """Device mode: the reference (CAN at 40 Hz, sim time) runs 4x the host; a host
    receive time maps back to the sim time of the moment."""
    from services.gateway.clock import Timebase

    rng = np.random.default_rng(7)
    tb = Timebase("device")
    period = 25_000_000
    errs = []
    for k in range(4000):  # 100 s of sim time, 25 s of host time
        sim = k * period
        host = EPOCH_NS + sim // 4 + int(rng.uniform(0, 1e6))
        out = tb.from_reference(sim, host)
        assert out == sim + tb.from_reference.__self__._shift_ns  # type: ignore[attr-defined]
        if k % 8 == 3 and k > 40:  # a laser sample taken at sim + 5 ms, received 0-1 ms later
            t_sim = sim + 5_000_000
            rx = EPOCH_NS + t_sim // 4 + int(rng.uniform(0, 1e6))
            assert tb._shift_ns is not None
            errs.append(tb.from_host(rx) - (t_sim + tb._shift_ns))
    e = np.array(errs) / 1e6
    assert tb.scale() == pytest.approx(4.0, rel=1e-3)
    assert 0.0 <= np.median(e) < 4.0 and e.max() < 4.5 and e.min() > -0.5, (e.min(), e.max())


def test_device_mode_anchors_on_the_fastest_arrivals_not_the_first() -> None:
    """The device clock's zero is placed at its host time (a simulator stamps its ground
    truth from it), though the first frame comes 90 ms of device time after zero and
    arrives 50 ms late (the reader just opened)."""
    from services.gateway.clock import Timebase

    tb = Timebase("device")
    period = 25_000_000
    rng = np.random.default_rng(8)
    outs = []
    for k in range(400):
        sim = 90_000_000 + k * period
        delay = 50_000_000 if k == 0 else int(rng.uniform(0, 2e6))
        outs.append(tb.from_reference(sim, EPOCH_NS + sim // 4 + delay) - sim)
    shift = outs[-1]
    assert all(o == shift for o in outs[40:])  # frozen after 0.2 s of device time
    assert 0 <= shift - EPOCH_NS < 2_000_000  # the jitter, not the 50 ms of the first frame
