"""End-of-sweep stamps of serial LMS telegrams (services/gateway/laser_time.py).

A synthetic scanner whose period is 0.14 % short of the nominal (as the ACFR ute's,
213.63 ms against 16/75 s) sends 732-byte telegrams; they arrive after their sweep, the
transmission at the baud, and a late-only delay. Bounds are about twice the errors
measured over seeds 0-4 (after 30 s: p99 0.75-1.0 ms with 20 ms of jitter at 4.68-5 Hz,
with or without 300 ms stalls every 5 s; 0.02 ms at 37.5 Hz with 5 ms of jitter).
"""

from __future__ import annotations

import numpy as np
import pytest

from services.gateway.laser_time import BEHIND_SAMPLES, SweepClock

EPOCH_NS = 1_700_000_000_000_000_000
TELEGRAM_BYTES = 732
SHORT = 0.0014  # the scanner's period is 0.14 % below the nominal


def _arrivals(rate_hz: float, seconds: float, jitter_s: float, baud: int, seed: int,
              stall_s: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    period = 1e9 / rate_hz
    n = int(seconds * rate_hz)
    true = EPOCH_NS + np.round(np.arange(n) * period * (1.0 - SHORT)).astype(np.int64)
    delay = np.round(rng.uniform(0.0, jitter_s, n) * 1e9).astype(np.int64)
    if stall_s:
        phase = (true - true[0]) % 5_000_000_000
        stalled = phase < int(stall_s * 1e9)
        delay[stalled] = np.maximum(delay[stalled], int(stall_s * 1e9) - phase[stalled])
    tx = TELEGRAM_BYTES * 10 * 1_000_000_000 // baud
    return true, true + tx + delay


def _errors_ms(clock: SweepClock, true: np.ndarray, rx: np.ndarray, keep: np.ndarray | None = None
               ) -> np.ndarray:
    idx = np.arange(len(true)) if keep is None else np.flatnonzero(keep)
    return np.array([clock.stamp(int(rx[i]), TELEGRAM_BYTES).stamp_ns - true[i] for i in idx]) / 1e6


@pytest.mark.parametrize(("rate_hz", "stall_s"), [(4.68, 0.0), (5.0, 0.0), (5.0, 0.3)])
@pytest.mark.parametrize("seed", range(2))
def test_stamps_converge_with_20ms_jitter_and_a_skewed_scanner(rate_hz: float, stall_s: float,
                                                               seed: int) -> None:
    true, rx = _arrivals(rate_hz, 200.0, 0.020, 38400, seed, stall_s)
    clock = SweepClock(int(1e9 / rate_hz), 38400)
    err = np.abs(_errors_ms(clock, true, rx))[int(30 * rate_hz):]
    raw = (rx - true)[int(30 * rate_hz):] / 1e6
    assert raw.min() > 190.0  # 732 bytes at 38400 baud take 190.6 ms
    assert np.percentile(err, 99) < 2.0 and err.max() < 2.5, (np.percentile(err, 99), err.max())
    assert clock.tracker.skew == pytest.approx(-SHORT, abs=1e-4)
    assert clock.renumbered == 0


@pytest.mark.parametrize("off", [1.03, 1 / 1.03], ids=["3%-fast", "3%-slow"])
@pytest.mark.parametrize(("rate_hz", "jitter_s", "baud"), [(5.0, 0.020, 38400),
                                                          (37.5, 0.005, 500_000)])
@pytest.mark.parametrize("seed", range(2))
def test_a_scanner_3_percent_off_its_nominal_rate_gets_its_true_period(
        off: float, rate_hz: float, jitter_s: float, baud: int, seed: int) -> None:
    """A profile rate 3 % off the scanner's (between the 1 % the sweep line's skew fits
    and a whole number of sweeps): the period check measures the true period on the
    first telegrams' lower support line and the line fits the rest. Measured over seeds
    0-4: p99 / max after 30 s 0.99 / 1.07 ms at 5 Hz with 20 ms of jitter (as on the
    nominal rate), 0.05 ms at 37.5 Hz with 5 ms; after 10 s at 37.5 Hz at most 0.21 ms;
    the period (nominal x (1 + skew)) within 1.3e-5 of the true one. Before, the line's
    skew stopped at 1 %: 18 ms (3 % fast) and 1.1 s (3 % slow) after 30 s."""
    true, rx = _arrivals(rate_hz * off, 200.0 if rate_hz < 10 else 100.0, jitter_s, baud, seed)
    clock = SweepClock(int(1e9 / rate_hz), baud)
    err = np.abs(_errors_ms(clock, true, rx))
    late = err[int(30 * rate_hz):]
    if rate_hz < 10:
        assert np.percentile(late, 99) < 2.0 and late.max() < 2.5, (np.percentile(late, 99),
                                                                   late.max())
    else:
        assert late.max() < 0.1 and err[int(10 * rate_hz):].max() < 0.5, late.max()
    period = clock.period_ns * (1.0 + clock.tracker.skew)
    assert period == pytest.approx(1e9 / (rate_hz * off) * (1.0 - SHORT), rel=2.6e-5)
    assert clock.period_changes == 1 and clock.renumbered == 0 and clock.tracker.stats.early == 0


@pytest.mark.parametrize(("rate_hz", "baud", "bound_ms"), [(5.0, 38400, 0.6), (37.5, 500_000, 0.4)])
def test_before_the_period_check_a_mode_that_is_not_the_profiles_is_dated_on_its_sweeps(
        rate_hz: float, baud: int, bound_ms: float) -> None:
    """The bench's 5 Hz trial: a scanner at 5 Hz (or 37.5 Hz) on a profile of 4.67 Hz, its
    telegrams mostly 0-0.5 ms late, 8 % of them up to 15 ms (a loaded reader). Before
    the period check (the first 16 telegrams, 1 s) the nominal line dated each late one
    at its receive estimate (up to 13-15 ms off: the bench's laser p99 of 4-8 ms at 5 Hz);
    on the envelope of a whole number of sweeps they are within 0.3 / 0.2 ms (worst of
    seeds 0-19) from the 4th on."""
    worst = 0.0
    for seed in range(20):
        rng = np.random.default_rng(seed)
        n = int(6 * rate_hz)
        true = EPOCH_NS + np.round(np.arange(n) * 1e9 / rate_hz).astype(np.int64)
        delay = rng.uniform(0.0, 0.0005, n)
        spike = rng.random(n) < 0.08
        delay[spike] = rng.uniform(0.0, 0.015, int(spike.sum()))
        tx = TELEGRAM_BYTES * 10 * 1_000_000_000 // baud
        rx = true + tx + np.round(delay * 1e9).astype(np.int64)
        clock = SweepClock(int(1e9 / 4.67), baud)
        err = np.abs(_errors_ms(clock, true, rx))
        worst = max(worst, float(err[3:].max()))
    assert worst < bound_ms, worst


def test_a_fast_stream_through_a_stalling_reader() -> None:
    true, rx = _arrivals(37.5, 100.0, 0.005, 500_000, 0, stall_s=0.3)
    clock = SweepClock(int(1e9 / 37.5), 500_000)
    err = np.abs(_errors_ms(clock, true, rx))[1000:]
    assert err.max() < 0.1, err.max()
    assert clock.renumbered == 0


def test_sweeps_skipped_silently_are_renumbered_after_a_few_telegrams() -> None:
    true, rx = _arrivals(5.0, 200.0, 0.020, 38400, 3)
    keep = np.ones(len(true), dtype=bool)
    keep[np.arange(300, len(true), 97)] = False
    clock = SweepClock(200_000_000, 38400)
    err = np.abs(_errors_ms(clock, true, rx, keep))
    assert clock.renumbered == int((~keep).sum())
    bad = err > 5.0
    # each skip costs the telegram after it and BEHIND_SAMPLES - 1 more (the last of them
    # is renumbered), one more for the jitter; then it is right again
    assert bad.sum() <= (~keep).sum() * (BEHIND_SAMPLES + 1), bad.sum()
    assert np.percentile(err[150:], 90) < 2.0


def test_a_gap_the_parser_saw_is_numbered_from_the_time() -> None:
    true, rx = _arrivals(5.0, 60.0, 0.002, 38400, 4)
    clock = SweepClock(200_000_000, 38400)
    for i in range(100):
        clock.stamp(int(rx[i]), TELEGRAM_BYTES)
    s = clock.stamp(int(rx[103]), TELEGRAM_BYTES, gap=True)  # 3 telegrams lost to bad CRCs
    assert s.sweep == 103 and abs(s.stamp_ns - true[103]) < 3_000_000
    clock.reset()  # the port went down; 10 more sweeps passed
    s = clock.stamp(int(rx[114]), TELEGRAM_BYTES)
    assert s.sweep == 114 and abs(s.stamp_ns - true[114]) < 3_000_000


def test_a_wrong_nominal_period_is_measured_instead() -> None:
    true, rx = _arrivals(37.5, 30.0, 0.003, 500_000, 5)
    clock = SweepClock(int(1e9 / 4.67), 500_000)  # the profile's rate, not the scanner's mode
    err = np.abs(_errors_ms(clock, true, rx))[200:]
    assert clock.period_changes == 1 and clock.period_ns == 2 * 13_333_333
    assert np.percentile(err, 99) < 0.2, np.percentile(err, 99)


def test_transmission_time_and_arguments() -> None:
    assert SweepClock(200_000_000, 38400).transmit_ns(732) == 190_625_000
    assert SweepClock(200_000_000, 0).transmit_ns(732) == 0
    with pytest.raises(ValueError):
        SweepClock(0, 38400)
    with pytest.raises(ValueError):
        SweepClock(200_000_000, -1)


def test_a_sender_that_falls_behind_skips_no_sweep() -> None:
    """A loaded simulator at 37.5 Hz, 5 s in (after the nominal period was checked),
    falls 1.5 s behind over 20 s without a silence, then keeps up: every sweep arrived, so none is renumbered (before, the lateness was
    taken for skipped sweeps and the stamps jumped by whole sweeps). The stamps drift by
    no more than the sweep line's skew bound allows (1 %, the nominal period's possible
    error: measured 61 ms per 200 sweeps, 627 ms after 60 s; raw arrivals 1.5 s late)."""
    true, rx = _arrivals(37.5, 60.0, 0.002, 500_000, 5)
    n = len(true)
    start, ramp = int(5 * 37.5), int(20 * 37.5)
    lag = np.zeros(n, dtype=np.int64)
    lag[start:start + ramp] = np.round(np.linspace(0.0, 1.5e9, ramp))
    lag[start + ramp:] = int(1.5e9)
    clock = SweepClock(int(1e9 / 37.5), 500_000)
    err = np.abs(_errors_ms(clock, true, rx + lag))
    assert clock.renumbered == 0
    assert err[:start].max() < 3.3, err[:start].max()
    assert err.max() < 1300.0, err.max()  # < the 1.5 s of lag, 2x the measured 627 ms
