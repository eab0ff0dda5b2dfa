"""The localizer's checkpoint: codec (torn and corrupted files caught), atomic file,
bounded write rate, the restart bridge, and the node's start decision (fresh ->
resume; missing, too old, torn, other vehicle -> lost, never the configured pose)."""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from protocol.vehicle import default_geometry
from services.localizer.checkpoint import (
    Checkpoint,
    CheckpointError,
    GapNoise,
    bridge,
    decode,
    encode,
)
from services.localizer.checkpoint_file import CheckpointWriter, write_atomic
from services.localizer.core import LandmarksInput, Localizer, LocalizerConfig, OdometryInput
from services.localizer.mapview import MapView
from services.localizer.model import ObservationNoise, ProcessNoise
from services.localizer.node import LocalizerApp, start_from_checkpoint
from services.localizer.params import LocalizerParams
from services.localizer.relocalize import Relocalizer, RelocParams
from services.localizer.synthetic import SyntheticTrial, make_trial

GEOM = default_geometry()
PROCESS = ProcessNoise(speed_std_mps=0.05, speed_scale_std=0.02, steer_std_rad=math.radians(1.0))
OBS = ObservationNoise(range_std_m=0.05, bearing_std_rad=math.radians(0.5))
S = 1_000_000_000


def ckpt(**kw: object) -> Checkpoint:
    base = {"stamp_ns": 12 * S, "pose": np.array([24.7, 48.2, math.radians(8.5)]),
            "cov": np.diag([0.01, 0.02, 1e-4]), "status": "tracking",
            "status_reason": "matching", "map_version": 3, "speed_mps": 2.5,
            "steer_rad": 0.05, "written_ns": 1_700_000_000 * S, "vehicle_id": "ute1"}
    base.update(kw)
    return Checkpoint(**base)  # type: ignore[arg-type]


def test_codec_round_trips_and_every_torn_or_corrupted_file_is_caught() -> None:
    c = ckpt()
    data = encode(c)
    assert len(data) < 400  # a small file
    back = decode(data)
    assert back.stamp_ns == c.stamp_ns and back.status == "tracking" and back.map_version == 3
    assert np.array_equal(back.pose, c.pose) and np.array_equal(back.cov, c.cov)
    assert (back.speed_mps, back.steer_rad, back.vehicle_id) == (2.5, 0.05, "ute1")
    # every truncation (a torn write) and every single flipped byte is refused
    for n in range(len(data)):
        with pytest.raises(CheckpointError):
            decode(data[:n])
    for i in range(len(data)):
        bad = bytearray(data)
        bad[i] ^= 0x5A
        with pytest.raises(CheckpointError):
            decode(bytes(bad))
    with pytest.raises(CheckpointError, match="non-finite"):
        decode(encode(ckpt(pose=np.array([np.nan, 0.0, 0.0]))))


def test_atomic_write_leaves_the_old_or_the_new_file_and_the_writer_is_rate_bounded(
        tmp_path: Path) -> None:
    path = tmp_path / "state" / "localizer.ckpt"
    write_atomic(path, encode(ckpt(stamp_ns=1)))
    assert decode(path.read_bytes()).stamp_ns == 1
    assert not path.with_name(path.name + ".tmp").exists()
    w = CheckpointWriter(path, period_s=0.5)
    written = [w.maybe_write(ckpt(stamp_ns=k), now_ns=k * S // 10) for k in range(2, 32)]
    # 3 s of 10 Hz offers at 0.5 s: 6 writes, each the state of its time
    assert sum(written) == w.written == 6
    assert decode(path.read_bytes()).stamp_ns == 27
    assert not w.maybe_write(ckpt(stamp_ns=27), now_ns=100 * S)  # nothing new: no write
    # a place that cannot be written (its folder is a file): counted, not raised
    (tmp_path / "file").write_text("")
    bad = CheckpointWriter(tmp_path / "file" / "x.ckpt", period_s=0.0)
    assert not bad.maybe_write(ckpt(), now_ns=0)
    assert bad.failures == 1 and "cannot write checkpoint" in bad.last_error


def test_bridge_grows_the_covariance_with_the_gap_and_the_control_change() -> None:
    standing = ckpt(speed_mps=0.0, steer_rad=0.0)
    x0, P0 = bridge(standing, standing.stamp_ns + S // 2, 0.0, 0.0, GEOM)
    assert np.allclose(x0, standing.pose)  # a standing vehicle stays
    x1, P1 = bridge(ckpt(), ckpt().stamp_ns + S // 2, 2.5, 0.05, GEOM)
    x3, P3 = bridge(ckpt(), ckpt().stamp_ns + 3 * S, 2.5, 0.05, GEOM)
    assert 1.0 < float(np.hypot(*(x1[:2] - ckpt().pose[:2]))) < 1.5  # 0.5 s at 2.5 m/s
    assert P1[0, 0] > ckpt().cov[0, 0] and P1[1, 1] > ckpt().cov[1, 1]
    assert np.trace(P3[:2, :2]) > 4.0 * np.trace(P1[:2, :2])
    # a change of speed over the gap (braked to a stop) is less known than a steady one
    _, Pb = bridge(ckpt(), ckpt().stamp_ns + 3 * S, 0.0, 0.05, GEOM)
    assert np.trace(Pb[:2, :2]) > np.trace(P3[:2, :2])
    # the bias model covers the truth: 2000 random constant-control errors within 3 sigma
    rng = np.random.default_rng(4)
    n = GapNoise()
    gap = 2 * S
    from protocol.kinematics import motion_jacobians

    exact = ckpt(cov=np.zeros((3, 3)))  # the spread is the control bias alone
    x_b, P_b = bridge(exact, exact.stamp_ns + gap, 2.5, 0.05, GEOM, n)
    errs = []
    for _ in range(2000):
        dv = rng.normal(0.0, n.speed_std_mps + 0.5 * n.accel_std_mps2 * 2.0)
        dg = rng.normal(0.0, n.steer_std_rad + 0.5 * n.steer_rate_std_rps * 2.0)
        x = ckpt().pose.copy()
        for _k in range(40):
            x, _, _ = motion_jacobians(x, 2.5 + dv, 0.05 + dg, 0.05, GEOM)
        errs.append(x[:2] - x_b[:2])
    e = np.array(errs)
    nees = np.einsum("ni,ij,nj->n", e, np.linalg.inv(P_b[:2, :2]), e)
    assert 1.7 < float(np.mean(nees)) < 2.3  # 2 dof: the linearised bias model fits


def straight(speed_mps: float):  # type: ignore[no-untyped-def]
    def drive(t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return np.full(len(t), speed_mps), np.zeros(len(t))
    return drive


def feed(loc: Localizer, trial: SyntheticTrial, t_from_s: float, t_to_s: float
         ) -> list[tuple[float, str, str, float, float]]:
    """Odometry and scans of ``[t_from_s, t_to_s)``; (t, status, reason, position
    error, position std) after each scan."""
    out = []
    k = int(np.searchsorted(trial.odom_t_ns, t_from_s * S))
    for s, ts in enumerate(trial.scan_t_ns):
        if not t_from_s * S <= ts < t_to_s * S:
            continue
        while k < len(trial.odom_t_ns) and trial.odom_t_ns[k] <= ts:
            loc.handle(int(trial.odom_t_ns[k]), "odometry", OdometryInput(
                int(trial.odom_t_ns[k]), float(trial.speed_mps[k]), float(trial.steer_rad[k]),
                is_encoder_wheel=False))
            k += 1
        e = loc.handle(int(ts), "landmarks", LandmarksInput(
            int(ts), trial.obs_range_m[s], trial.obs_bearing_rad[s]))[-1]
        out.append((ts / S, e.status, e.status_reason,
                    float(np.hypot(*(e.pose[:2] - trial.truth_scan[s][:2]))),
                    math.sqrt(max(e.cov[0, 0], e.cov[1, 1]))))
    return out


@pytest.fixture(scope="module")
def trial() -> tuple[SyntheticTrial, np.ndarray]:
    rng = np.random.default_rng(21)
    lms = rng.uniform([-80, -40], [80, 40], (200, 2))
    return make_trial(rng, lms, straight(3.0), 25.0, np.array([-60.0, 0.0, 0.0]), GEOM,
                      PROCESS, OBS), lms


def config(trial: SyntheticTrial, **kw: object) -> LocalizerConfig:
    return LocalizerConfig(geometry=GEOM, process_noise=PROCESS, observation_noise=OBS,
                           initial_pose=tuple(trial.truth_odom[0]),  # type: ignore[arg-type]
                           **kw)  # type: ignore[arg-type]


@pytest.mark.parametrize("gap_s", [0.3, 1.0])
def test_a_restarted_localizer_resumes_where_it_was_not_at_its_start_pose(
        trial: tuple[SyntheticTrial, np.ndarray], gap_s: float) -> None:
    """The issue's kill -9: a localizer tracking for 10 s is killed; the new process
    (same config: start pose = the run's start) resumes from the checkpoint, bridged over
    the gap in which the vehicle drove on at 3 m/s, and tracks again at once; its first
    pose's error is within 3 sigma of its grown covariance."""
    tr, lms = trial
    view = MapView.from_arrays(lms, version=1)
    first = Localizer(config(tr), map_view=view)
    before = feed(first, tr, 0.0, 10.0)
    assert before[-1][1] == "tracking"
    saved = decode(encode(first.checkpoint(written_ns=5, vehicle_id="ute1")))  # type: ignore[arg-type]
    again = Localizer(config(tr, start_trusted=False), map_view=view, relocalizer=Relocalizer())
    again.resume(saved, max_gap_s=30.0)
    assert again.status == "lost" and not again.trusted  # until the first odometry
    after = feed(again, tr, 10.0 + gap_s, 25.0)
    t, status, reason, err, std = after[0]
    assert status in ("tracking", "dead_reckoning") and err < 3.0 * std + 0.05
    assert std > before[-1][4]  # grown over the gap
    assert again.stats.resumed == 1
    assert all(s == "tracking" for _, s, _, _, _ in after[3:])
    assert max(e for *_, e, _ in after) < 0.3


def test_a_checkpoint_of_a_lost_localizer_or_a_gap_too_long_is_not_trusted(
        trial: tuple[SyntheticTrial, np.ndarray]) -> None:
    """A checkpoint that was lost, a gap beyond max_gap_s, or a gap after which the
    grown position std exceeds lost_pos_std_m (3 s at 3 m/s: about 3 m): the pose is not
    trusted (relocalizing from the map, never dead reckoning on it)."""
    tr, lms = trial
    view = MapView.from_arrays(lms, version=1)
    first = Localizer(config(tr), map_view=view)
    feed(first, tr, 0.0, 10.0)
    saved = first.checkpoint()
    assert saved is not None
    x, P = bridge(saved, saved.stamp_ns + 3 * S, saved.speed_mps, saved.steer_rad, GEOM)
    assert math.sqrt(float(np.linalg.eigvalsh(P[:2, :2])[-1])) > first.config.lost_pos_std_m
    for ck, max_gap in ((replace(saved, status="lost"), 30.0), (saved, 1.0), (saved, 30.0)):
        loc = Localizer(config(tr, start_trusted=False), map_view=view,
                        relocalizer=Relocalizer())
        loc.resume(ck, max_gap_s=max_gap)
        trace = feed(loc, tr, saved.stamp_ns / S + 3.0, 25.0)
        statuses = [s for _, s, _, _, _ in trace]
        assert statuses[0] == "relocalizing" and trace[0][2] == "no_trusted_pose"
        first_track = statuses.index("tracking")  # relocalized from the map
        assert "dead_reckoning" not in statuses[:first_track]
        assert max(e for _, s, _, e, _ in trace if s == "tracking") < 0.3


def _app(known: bool) -> LocalizerApp:
    cfg = LocalizerConfig(initial_pose=(-2.2, -0.65, math.radians(90.0)), start_trusted=known)
    return LocalizerApp(cfg, reloc=RelocParams())


def test_the_node_starts_from_a_fresh_checkpoint_else_lost_never_from_its_pose(
        tmp_path: Path) -> None:
    path = tmp_path / "localizer.ckpt"
    params = LocalizerParams(checkpoint_path=str(path), checkpoint_max_age_s=30.0)
    now = 1_700_000_000 * S
    # none written yet: the configured pose when it is known, else lost
    app = _app(True)
    assert "from its configured pose" in start_from_checkpoint(app, params, "ute1", now)
    assert app.localizer.trusted and app.localizer.status == "dead_reckoning"
    app = _app(False)
    assert "lost" in start_from_checkpoint(app, params, "ute1", now)
    assert not app.localizer.trusted and app.localizer.status == "lost"
    # fresh: resumed (trusted at the first odometry, see the core test)
    write_atomic(path, encode(ckpt(written_ns=now - 2 * S)))
    app = _app(True)
    line = start_from_checkpoint(app, params, "ute1", now)
    assert line.startswith("resuming from checkpoint") and "2.0 s old" in line
    assert np.allclose(app.localizer.filter.pose[:2], [24.7, 48.2])
    # too old, torn, of another vehicle: lost, even with a known start pose
    cases = {"too old": encode(ckpt(written_ns=now - 31 * S)),
             "torn": encode(ckpt(written_ns=now))[:-7],
             "corrupted": encode(ckpt(written_ns=now))[:-1] + b"\x00",
             "other vehicle": encode(ckpt(written_ns=now, vehicle_id="ute2"))}
    for what, data in cases.items():
        write_atomic(path, data)
        app = _app(True)
        line = start_from_checkpoint(app, params, "ute1", now)
        assert "starting lost" in line, (what, line)
        assert app.localizer.status == "lost" and not app.localizer.trusted, what
        est = app.localizer.handle(now, "odometry", OdometryInput(now, 0.0, 0.0))[-1]
        assert est.status in ("lost", "relocalizing"), what
        assert math.sqrt(est.cov[0, 0]) > 10.0, what  # a pose it does not trust
