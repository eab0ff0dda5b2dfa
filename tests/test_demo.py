"""Unit tests of the demo's pure parts: scoring, map pairing, process specs, CPU sampling.

The end-to-end runs (separate processes over Zenoh) are in tests/test_stack.py.
"""

from __future__ import annotations

import io
import math
import os
from pathlib import Path

import numpy as np
import pytest

from protocol.messages import GroundTruth, Header, Landmarks
from protocol.paths import DEPLOY_DIR
from services.demo import stack
from services.demo.cli import _sets
from services.demo.mapping import build_and_store, posed_scans, truth_at
from services.demo.run import _cpu_pct, format_table, targets_met
from services.demo.run import demo_score as score
from services.mapper.store import MapStore
from services.scoring.metrics import Track, Truth, latency_percentiles_ms

NS = 1_000_000_000


def _line_truth(n: int = 51, speed_mps: float = 2.0) -> Truth:
    """Straight drive east at ``speed_mps``, 5 Hz, heading 0."""
    t = np.arange(n, dtype=np.int64) * (NS // 5) + 10 * NS
    x = speed_mps * (t - t[0]) / NS
    return Truth(t, np.stack([x, np.zeros(n)], axis=1), np.zeros(n), np.full(n, 0.01))


def _track_from(truth: Truth, err: np.ndarray, sigma: np.ndarray, *, matched: int = 4) -> Track:
    """A 40 Hz track = truth + constant error ``err`` (3,), std ``sigma`` (3,)."""
    t = np.arange(truth.stamp_ns[0], truth.stamp_ns[-1] + 1, NS // 40, dtype=np.int64)
    x = np.interp(t, truth.stamp_ns, truth.xy_m[:, 0]) + err[0]
    y = np.interp(t, truth.stamp_ns, truth.xy_m[:, 1]) + err[1]
    phi = np.full(len(t), err[2])
    cov = np.tile(np.diag(sigma**2), (len(t), 1, 1))
    updated = (np.arange(len(t)) % 8) == 0
    nis = np.where(updated, 2.0 * matched, np.nan)
    return Track(t, np.stack([x, y, phi], axis=1), cov, np.full(len(t), "tracking"),
                 updated, nis, np.where(updated, matched, 0))


def test_score_of_a_constant_error() -> None:
    truth = _line_truth()
    err = np.array([0.03, -0.04, math.radians(0.5)])
    track = _track_from(truth, err, np.array([0.05, 0.05, math.radians(1.0)]))
    lat = np.array([2_000_000, 3_000_000, 4_000_000, -1])
    s, errors = score(track, truth, latency_ns=lat, scans=int(track.updated.sum()))
    assert s.peak_pos_m == pytest.approx(0.05, abs=1e-6)
    assert s.rms_pos_m == pytest.approx(0.05, abs=1e-6)
    assert s.peak_heading_deg == pytest.approx(0.5, abs=1e-6)
    assert s.within_2sigma == 1.0
    # NEES of a constant error e with diagonal P: sum (e_i / s_i)^2
    assert s.nees_mean == pytest.approx(0.6**2 + 0.8**2 + 0.5**2, rel=1e-6)
    assert s.nees_dof == 3
    assert s.matched_per_scan == pytest.approx(4.0)
    assert s.latency_ms["p50"] == pytest.approx(3.0)
    assert s.latency_ms["n"] == 3
    assert len(errors) == len(truth)
    assert all(targets_met(s).values())
    text = format_table(s)
    assert "5.0 cm" in text and "0.50 deg" in text


def test_score_flags_an_inconsistent_filter_and_missed_targets() -> None:
    truth = _line_truth()
    err = np.array([0.3, 0.0, 0.0])  # 30 cm off, claimed 5 cm std
    track = _track_from(truth, err, np.array([0.05, 0.05, 0.02]))
    s, _ = score(track, truth, latency_ns=np.zeros(0, np.int64), scans=100)
    assert s.within_2sigma_axes["x"] == 0.0
    assert s.within_2sigma == 0.0
    assert s.nees_mean > 30.0
    met = targets_met(s)
    assert not met["peak_pos_le_15cm"] and not met["within_2sigma_ge_95pct"]
    assert math.isnan(s.latency_ms["p50"])
    # matched per scan divides by the scans given, not by the updates
    assert s.matched_per_scan == pytest.approx(4.0 * int(track.updated.sum()) / 100)


def test_score_without_truth_heading_uses_position_nees() -> None:
    truth = _line_truth()
    truth = Truth(truth.stamp_ns, truth.xy_m, np.full(len(truth), np.nan), truth.sigma_m)
    track = _track_from(truth, np.array([0.05, 0.0, 0.1]), np.array([0.05, 0.05, 0.02]))
    s, _ = score(track, truth, latency_ns=np.zeros(0, np.int64), scans=10)
    assert s.nees_dof == 2
    assert s.nees_mean == pytest.approx(1.0, rel=1e-6)
    assert math.isnan(s.peak_heading_deg)
    assert s.to_json()["peak_heading_deg"] is None


def test_latency_percentiles_ignore_unknown_stamps() -> None:
    lat = latency_percentiles_ms(np.array([-1, 1_000_000, 2_000_000, 3_000_000, 100_000_000]))
    assert lat["n"] == 4
    assert lat["p50"] == pytest.approx(2.5)
    assert lat["max"] == pytest.approx(100.0)


def _lm_msg(stamp_ns: int, pose: np.ndarray, world_xy: np.ndarray) -> Landmarks:
    """Landmarks of the world points seen from ``pose`` (laser frame)."""
    d = world_xy - pose[:2]
    r = np.hypot(d[:, 0], d[:, 1])
    b = np.arctan2(d[:, 1], d[:, 0]) - pose[2]
    m = len(r)
    f4 = np.float32
    return Landmarks(Header(stamp_ns, 0, "test"), scan_seq=0,
                     x_m=(r * np.cos(b)).astype(f4), y_m=(r * np.sin(b)).astype(f4),
                     range_m=r.astype(f4), bearing_rad=b.astype(f4),
                     cov_xy=np.tile(np.eye(2, dtype=f4) * 1e-4, (m, 1, 1)),
                     sigma=np.ones(m, f4), kappa=np.ones(m, f4), segment_id=np.zeros(m, np.int32),
                     persistence=np.full(m, 3, np.int32), kind=np.zeros(m, np.uint8))


def test_mapping_pairs_landmarks_with_truth_and_recovers_the_world(tmp_path: Path) -> None:
    truth = _line_truth()
    world = np.array([[5.0, 4.0], [12.0, -6.0], [20.0, 3.0]])
    msgs = []
    for k in range(1, len(truth) - 1, 2):
        t = int(truth.stamp_ns[k]) + NS // 10  # between two truth samples
        pose, ok = truth_at(truth, np.array([t]))
        assert ok[0]
        msgs.append(_lm_msg(t, pose[0], world))
    late = _lm_msg(int(truth.stamp_ns[-1]) + 5 * NS, np.zeros(3), world)  # outside the truth
    scans = posed_scans([*msgs, late], truth)
    assert len(scans) == len(msgs)
    lms = build_and_store(scans, tmp_path / "map.sqlite", {"source": "test"})
    assert len(lms) == 3
    with MapStore(tmp_path / "map.sqlite", readonly=True) as store:
        got = store.all()
        assert store.meta()["source"] == "test"
    order = np.lexsort((got.xy_m[:, 1], got.xy_m[:, 0]))
    assert np.abs(got.xy_m[order] - world).max() < 1e-3


def test_truth_at_uses_the_track_angle_without_heading() -> None:
    truth = _line_truth()
    truth = Truth(truth.stamp_ns, truth.xy_m[:, ::-1].copy(), np.full(len(truth), np.nan),
                  truth.sigma_m)  # driving north
    pose, ok = truth_at(truth, truth.stamp_ns[5:7] + NS // 10)
    assert ok.all()
    assert pose[:, 2] == pytest.approx([math.pi / 2] * 2, abs=1e-9)


def test_sim_argv_and_stack_services(tmp_path: Path) -> None:
    argv = stack.SimOptions(scenario="x.toml", seed=7, duration_s=12.0, clock="scaled:2",
                            laser_rate_hz=37.5).argv("tcp/127.0.0.1:9")
    assert argv[:2] == ["sim", "--can"]
    for pair in (["--scenario", "x.toml"], ["--seed", "7"], ["--duration", "12.0"],
                 ["--clock", "scaled:2"], ["--laser-rate", "37.5"],
                 ["--connect", "tcp/127.0.0.1:9"], ["--truth", "zenoh"]):
        i = argv.index(pair[0])
        assert argv[i:i + 2] == pair
    assert "--wait-client" in argv  # slcan: hw_sim waits for the gateway
    assert "--wait-client" not in stack.SimOptions(can="socketcan").argv("e")
    devices = stack.SimDevices("slcan", "/dev/pts/9", "serial", "/dev/pts/10")
    names = [s.name for s in stack.stack_services(stack.StackOptions(devices))]
    assert names == ["gateway", "extractor"]
    specs = stack.stack_services(stack.StackOptions(devices, map_path=tmp_path / "m.sqlite",
                                                    initial_pose=(1.0, 2.0, 0.5)))
    by = {s.name: s for s in specs}
    assert set(by) == {"gateway", "extractor", "mapper", "localizer"}
    assert by["gateway"].overrides["can.channel"] == "/dev/pts/9"
    assert by["gateway"].overrides["laser.port"] == "/dev/pts/10"
    assert all(s.restart == "on-failure" for s in specs)
    udp = stack.stack_services(stack.StackOptions(
        stack.SimDevices("socketcan", "vcan0", "udp", laser_udp_port=4321)))[0]
    assert udp.overrides["laser.transport"] == "udp"
    assert udp.overrides["laser.udp_port"] == 4321


def test_can_transport_choice() -> None:
    assert stack.can_transport("slcan") == "slcan"
    assert stack.can_transport("auto") == ("socketcan" if stack.have_vcan() else "slcan")
    with pytest.raises(ValueError, match="CAN transport"):
        stack.can_transport("virtual")


def test_cpu_sampling_of_this_process() -> None:
    c0 = stack.cpu_seconds(os.getpid())
    assert c0 is not None and c0 >= 0.0
    x = 0
    for i in range(2_000_000):
        x += i
    c1 = stack.cpu_seconds(os.getpid())
    assert c1 is not None and c1 >= c0
    assert stack.cpu_seconds(2**22 + 12345) is None  # beyond pid_max: no such process
    pct = _cpu_pct({"a": (1, 1.0, 10.0), "b": (2, 0.0, 10.0)},
                   {"a": (1, 1.5, 11.0), "b": (3, 5.0, 11.0)})
    assert pct == {"a": 50.0}  # b restarted (new pid): left out


def test_localizer_sets_parse_toml_values() -> None:
    """TOML values, checked against the localizer's keys (an int widens to a float key,
    a plain word is a string key's text)."""
    assert _sets("localizer", ["range_std_m=1", "late_tolerance_s=0.5", 'name="x"',
                               "initial_pose=[1, 2, 3]", "vehicle_profile=plain"], "--x") == {
        "range_std_m": 1.0, "late_tolerance_s": 0.5, "name": "x",
        "initial_pose": [1.0, 2.0, 3.0], "vehicle_profile": "plain"}
    with pytest.raises(ValueError, match="KEY=VALUE"):
        _sets("localizer", ["novalue"], "--x")
    with pytest.raises(ValueError, match="unknown localizer config key 'a'"):
        _sets("localizer", ["a=1"], "--x")


def test_scale_space_figure_of_a_synthetic_scan(tmp_path: Path) -> None:
    from services.scoring.figures import scale_space_figure

    # an L-shaped corner 8 m ahead (a parked car's corner)
    bearings = np.radians(np.arange(0, 361) * 0.5 - 90.0)
    ranges = np.full(361, np.nan)
    for j, b in enumerate(bearings):
        c, s = math.cos(b), math.sin(b)
        hits = []
        if c > 1e-9:
            t = 8.0 / c
            if -3.0 <= t * s <= 0.0:
                hits.append(t)
        if s < -1e-9:
            t = -3.0 / s
            if 3.0 <= t * c <= 8.0:
                hits.append(t)
        if hits:
            ranges[j] = min(hits)
    out = scale_space_figure(tmp_path / "fig04_scale_space.png", ranges, bearings)
    assert out.is_file() and out.stat().st_size > 5000


@pytest.mark.parametrize("name", ["simulation", "dataset", "vehicle"])
def test_launch_profiles_parse_and_use_known_keys(name: str) -> None:
    import importlib

    from services.gateway.app import DEFAULTS as GATEWAY_DEFAULTS
    from services.runtime.config import COMMON_DEFAULTS, flatten
    from services.runtime.profile import load_profile

    known = {"gateway": set(flatten(GATEWAY_DEFAULTS))}
    for svc in ("extractor", "localizer", "mapper"):
        known[svc] = set(importlib.import_module(f"services.{svc}.node").defaults())
    profile = load_profile(name)
    # Every stack has a router hub: added by the launcher, or (vehicle: the secure
    # router) declared as the first service.
    assert profile.router or profile.services[0].name == "router"
    assert profile.zenoh_config == "client"
    names = {s.name for s in profile.services}
    assert {"gateway", "extractor", "mapper", "localizer"} <= names
    for spec in profile.services:
        if spec.name in known:
            assert spec.natnav and spec.argv[0] == spec.name
            unknown = set(spec.overrides) - known[spec.name] - set(COMMON_DEFAULTS)
            assert not unknown, (spec.name, unknown)


def test_dataset_reference_poses_follow_the_host_clock_offset() -> None:
    from navdata.acfr import load_run
    from protocol.paths import DATA_DIR
    from protocol.vehicle import load_profile
    from services.demo.collect import LiveRun
    from services.demo.run import _dataset_reference, _dataset_truth_heading
    from services.mapper.survey import reference_poses
    from services.recorder.report import Decoded

    run = load_run(DATA_DIR, 1)
    offset = 1_700_000_000 * NS + 123_456_789  # host clock = log clock + offset
    g = len(run.gps.stamp_ns)
    truth = Truth(run.gps.stamp_ns + offset, run.gps.xy_m.copy(), np.full(g, np.nan),
                  run.gps.sigma_m.copy())
    world = np.array([[0.0, 0.0]])
    scans = [_lm_msg(int(t) + offset, np.zeros(3), world) for t in run.laser.stamp_ns[100:110]]
    fixes = [GroundTruth(Header(int(t), k, "gps"), float(x), float(y), math.nan, float(sg))
             for k, (t, (x, y), sg) in enumerate(zip(truth.stamp_ns, truth.xy_m, truth.sigma_m,
                                                    strict=True))]
    data = LiveRun(Decoded([], np.zeros(0, np.int64), fixes, scans, None, 0))
    ref = _dataset_reference(DATA_DIR, 1, data)
    want = reference_poses(run, load_profile("acfr_ute").geometry, run.laser.stamp_ns[100:110])
    assert np.array_equal(ref.stamp_ns, run.laser.stamp_ns[100:110] + offset)
    assert np.allclose(np.column_stack([ref.xy_m, ref.phi_rad]), want, atol=1e-9)
    filled = _dataset_truth_heading(DATA_DIR, 1, truth, np.arange(g))
    assert np.isfinite(filled.phi_rad).sum() > 0.3 * g  # headings where the ute moves


def test_systemd_units_one_per_service_with_restart_policies() -> None:
    import configparser

    units = DEPLOY_DIR / "systemd"
    for name in ("router", "gateway", "extractor", "localizer", "mapper"):
        cp = configparser.ConfigParser(strict=True, interpolation=None)
        cp.optionxform = str  # type: ignore[assignment, method-assign]
        cp.read(units / f"natnav-{name}.service")
        svc = cp["Service"]
        assert svc["ExecStart"].startswith(f"/opt/natnav/.venv/bin/natnav {name} ")
        assert svc["Restart"] == ("always" if name == "router" else "on-failure")
        assert float(svc["RestartSec"]) > 0 and svc["KillSignal"] == "SIGINT"
        assert svc["RestartPreventExitStatus"] == "2"  # bad input: a restart cannot mend it
        assert cp["Install"]["WantedBy"] == "natnav.target"
        if name != "router":
            assert "natnav-router.service" in cp["Unit"]["Requires"]
    target = (units / "natnav.target").read_text()
    assert all(f"natnav-{n}.service" in target
               for n in ("router", "gateway", "extractor", "localizer", "mapper"))


def test_service_sets_parse_per_service() -> None:
    from services.demo.cli import _service_sets

    assert _service_sets(["extractor.persist_k=1", "localizer.gate_probability=0.95",
                          "gateway.can.bitrate=250000"]) == {
        "extractor": {"persist_k": 1}, "localizer": {"gate_probability": 0.95},
        "gateway": {"can.bitrate": 250000}}
    with pytest.raises(ValueError, match="SERVICE.KEY=VALUE"):
        _service_sets(["router.x=1"])


def test_paper_verdict_fails_at_the_papers_figure_and_on_no_score() -> None:
    from services.demo.run import paper_verdict

    ok, line = paper_verdict(0.081, 0.9)
    assert ok and line.startswith("ok: within the paper's figure") and "8.1 cm" in line
    for pos, head, what in ((0.25, 0.5, "peak position error 25.0 cm >= 25 cm"),
                            (0.1, 2.0, "peak heading error 2.00 deg >= 2 deg"),
                            (1.46, 8.5, "146.0 cm >= 25 cm; peak heading error 8.50 deg")):
        ok, line = paper_verdict(pos, head)
        assert not ok and line.startswith("FAILED: worse than the paper's figure") and what in line
    ok, line = paper_verdict(math.nan, math.nan)
    assert not ok and "could not be scored" in line


def test_demo_gives_the_localizer_a_known_start_and_a_checkpoint(tmp_path: Path) -> None:
    specs = stack.stack_services(stack.StackOptions(
        stack.SimDevices("slcan", "/dev/pts/9"), map_path=tmp_path / "m.sqlite",
        initial_pose=(1.0, 2.0, 0.5), checkpoint_path=tmp_path / "localizer.ckpt"))
    loc = next(s for s in specs if s.name == "localizer")
    assert loc.overrides["initial_pose_known"] is True
    assert loc.overrides["checkpoint_path"] == str(tmp_path / "localizer.ckpt")


def test_a_diverged_run_is_a_failure() -> None:
    from services.demo.run import LOST_SHARE_MAX, failure

    ok = {"status_s": {"tracking": 300.0, "dead_reckoning": 5.0, "lost": 6.0}, "rms_pos_m": 0.1}
    assert failure(ok) == ""
    bad = {"status_s": {"tracking": 70.0, "dead_reckoning": 5.0, "lost": 236.0},
           "rms_pos_m": 6.1, "logs": "out/demo/logs"}
    line = failure(bad)
    assert "diverged" in line and "236 of 311 s" in line and "6.10 m" in line, line
    edge = {"status_s": {"tracking": 100.0 * (1 - LOST_SHARE_MAX), "lost": 100.0 * LOST_SHARE_MAX}}
    assert failure(edge) == ""
    assert failure({}) == ""


def test_the_laser_line_baud_is_the_scan_rate_s_for_hw_sim_and_the_gateway() -> None:
    """A scenario at 75 Hz without --laser-rate runs on the 500 kbaud line in both phases,
    and the gateway, which dates a serial scan by its bytes at the baud, is told the same
    (at 38,400 baud a 181-value telegram takes ~96 ms: 13 scans/s at most)."""
    from services.demo.run import Demo, DemoOptions, _service_extra

    for opts, want in ((DemoOptions(scenario="lms_180_1deg_75hz"), stack.FAST_LASER_BAUD),
                       (DemoOptions(scenario="paper_trial"), stack.LASER_BAUD),
                       (DemoOptions(scenario="paper_trial", laser_rate_hz=37.5),
                        stack.FAST_LASER_BAUD)):
        demo = Demo(opts, log=io.StringIO())
        for mapping in (True, False):
            assert demo._sim_options(mapping=mapping).laser_baud == want, (opts, mapping)
        assert _service_extra(opts, "acfr_ute")["gateway"]["laser.baud"] == want, opts


def test_the_verdict_line_joins_both_failures_and_no_fail_keeps_it() -> None:
    from services.demo.cli import _verdict

    good = {"paper": {"ok": True, "line": "ok: within the paper's figure (x)"},
            "status_s": {"tracking": 100.0}}
    assert _verdict(good, True) == ("natnav demo: ok: within the paper's figure (x)", False)
    bad = {"paper": {"ok": False, "line": "FAILED: worse than the paper's figure: p"},
           "status_s": {"tracking": 10.0, "relocalizing": 90.0}, "rms_pos_m": 3.0}
    line, fails = _verdict(bad, True)
    assert fails and line.startswith("natnav demo: FAILED: worse than the paper's figure: p; "
                                     "the localization diverged")
    assert line.endswith("exit 1 (--no-fail to exit 0)")
    line, fails = _verdict(bad, False)
    assert not fails and line.endswith("(--no-fail: exit 0)")
