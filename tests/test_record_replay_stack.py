"""Replay through the real services: a recorded run, replayed, gives the same outputs.

Live: synthetic LMS scans of a car park (10 Hz) and odometry (40 Hz) go through the
hub router to ``natnav extractor`` and ``natnav localizer`` (with ``natnav mapper``
serving a map of the car park); ``natnav record`` records everything. Replay: fresh services, ``natnav replay --streams
odometry,scan`` of the live recording, a second recording. The landmarks (and poses)
of both runs must be the same, message for message, within floating-point noise,
with none lost.
"""

from __future__ import annotations

import subprocess
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest
import zenoh

from protocol.messages import Header, Landmarks, LaserScan, Odometry, Pose, decode, encode
from protocol.streams import key_for
from services.extractor.synth import car_park, lms_angles, raycast
from services.mapper.store import Landmarks as MapLandmarks
from services.mapper.store import MapStore
from services.recorder import channels as ch
from services.recorder.mcapio import read_recording
from services.runtime.session import open_session
from tests.conftest import StopProcess
from tests.test_record_helpers import natnav, run_to_end, wait_line

VID = "ute1"
SCAN_HZ = 10.0
ODO_HZ = 40.0
DURATION_S = 5.0
SPEED_MPS = 2.0
#: The localizer's reorder window in this test, s (see below).
WINDOW_S = 2.0


def _live_inputs(t0_ns: int) -> list[tuple[float, str, bytes]]:
    """(offset_s, key, payload) of the live run, in time order."""
    world = car_park(8, seed=2)
    angles = lms_angles()
    rng = np.random.default_rng(5)
    out: list[tuple[float, str, bytes]] = []
    n_odo = int(DURATION_S * ODO_HZ)
    for i in range(n_odo):
        t = i / ODO_HZ
        stamp = t0_ns + int(t * 1e9)
        out.append((t, key_for("odometry", VID), encode(Odometry(
            Header(stamp, i, "test"), SPEED_MPS, 0.0, i, rx_stamp_ns=stamp))))
    for j in range(int(DURATION_S * SCAN_HZ)):
        t = j / SCAN_HZ + 0.003
        stamp = t0_ns + int(t * 1e9)
        ranges = raycast(world, (SPEED_MPS * t, 0.0, 0.0), angles, range_noise_m=0.01, rng=rng)
        out.append((t, key_for("scan", VID), encode(LaserScan(
            Header(stamp, j, "test"), float(angles[0]), float(angles[1] - angles[0]), 80.0,
            ranges.astype(np.float32), np.zeros(len(ranges), np.uint8), scan_rate_hz=SCAN_HZ,
            rx_stamp_ns=stamp))))
    out.sort(key=lambda x: x[0])
    return out


def _wait_alive(session: zenoh.Session, service: str, timeout_s: float = 30.0) -> None:
    key = key_for("liveliness", VID, service=service)
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if any(r.ok is not None for r in session.liveliness().get(key, timeout=0.5)):
            return
        time.sleep(0.1)
    raise AssertionError(f"{service} did not come up")


@contextmanager
def _running(args_list: list[list[str]], stop_process: StopProcess
             ) -> Iterator[list[subprocess.Popen[str]]]:
    procs = [natnav(a) for a in args_list]
    try:
        yield procs
    finally:
        for p in reversed(procs):
            stop_process(p)


def _landmarks(path: Path) -> list[Landmarks]:
    return [decode(m.data, Landmarks) for m in read_recording(path).raw()
            if m.metadata[ch.META_STREAM] == "landmarks"]


def _poses(path: Path) -> list[Pose]:
    """Poses by (stamp, updated): the localizer publishes from two callback threads, so
    two poses released at once may reach the recorder in either order."""
    poses = [decode(m.data, Pose) for m in read_recording(path).raw()
             if m.metadata[ch.META_STREAM] == "pose"]
    return sorted(poses, key=lambda p: (p.header.stamp_ns, p.updated))


def _write_map(path: Path) -> None:
    """The world's car corners and pole centres as the map service's map."""
    world = car_park(8, seed=2)
    with MapStore(path) as store:
        store.upsert(MapLandmarks.make(np.vstack([world.walls[:, :2], world.circles[:, :2]])))


def test_replayed_run_gives_the_same_landmarks_and_poses(
    tmp_path: Path, free_port: Callable[[], int], stop_process: StopProcess
) -> None:
    hub = f"tcp/127.0.0.1:{free_port()}"
    common = ["--connect", hub, "--zenoh-config", "client"]
    live = tmp_path / "live.mcap"
    again = tmp_path / "replayed.mcap"
    map_path = tmp_path / "map.sqlite"
    _write_map(map_path)
    services = [
        ["extractor", *common],
        ["mapper", *common, "--set", f"map_path={map_path}"],
        # A wide reorder window: on a loaded machine a landmark message may come late
        # (the extractor's first scan, a busy core), and a late input takes another path
        # (compensated or dropped) in one run and not in the other. Poses then come
        # out 2 s behind the inputs: the last 2 s of the run are not compared.
        ["localizer", *common, "--set", f"reorder_window_s={WINDOW_S}",
         "--set", "initial_pose=[0.0, 0.0, 0.0]", "--set", "initial_pose_known=true"],
    ]

    def wait_stack() -> None:
        for name in ("extractor", "mapper", "localizer", "recorder"):
            _wait_alive(session, name)
        time.sleep(1.5)  # the localizer has asked for and cached its map region
    with _running([["router", "--listen", hub]], stop_process):
        session = open_session("client", connect=[hub])
        try:
            # Live run.
            with _running([*services, ["record", "-o", str(live), *common]], stop_process) as procs:
                wait_line(procs[-1], "recording")
                wait_stack()
                inputs = _live_inputs(time.time_ns())
                start = time.monotonic()
                pubs = {k: session.declare_publisher(
                            k, congestion_control=zenoh.CongestionControl.BLOCK)
                        for k in {k for _, k, _ in inputs}}
                for t, key, data in inputs:
                    time.sleep(max(0.0, start + t - time.monotonic()))
                    pubs[key].put(data)
                time.sleep(1.5)  # the last landmarks and poses reach the recorder
                for p in pubs.values():
                    p.undeclare()
            # Replay into fresh services.
            with _running([*services, ["record", "-o", str(again), *common]], stop_process) as procs:
                wait_line(procs[-1], "recording")
                wait_stack()
                rc, out, err = run_to_end(natnav(
                    ["replay", str(live), "--streams", "odometry,scan", *common]))
                assert rc == 0, err
                time.sleep(1.5)
        finally:
            session.close()

    live_lm = _landmarks(live)
    again_lm = _landmarks(again)
    n_scans = int(DURATION_S * SCAN_HZ)
    assert len(live_lm) > n_scans // 2  # the extractor worked on the live run
    assert sum(len(lm) for lm in live_lm) > 0  # and found landmarks
    assert [lm.scan_seq for lm in again_lm] == [lm.scan_seq for lm in live_lm]  # none lost
    for a, b in zip(live_lm, again_lm, strict=True):
        assert a.header.stamp_ns == b.header.stamp_ns
        assert len(a) == len(b)
        for name in ("x_m", "y_m", "range_m", "bearing_rad", "sigma", "kappa"):
            assert np.allclose(getattr(a, name), getattr(b, name), rtol=0, atol=1e-5), name
        assert np.array_equal(a.kind, b.kind) and np.array_equal(a.segment_id, b.segment_id)
    # The localizer tracked on the live run, and gives the same poses on the replay.
    live_p, again_p = _poses(live), _poses(again)
    # A pose per odometry sample at least, but for the last WINDOW_S still held.
    assert len(live_p) >= int((DURATION_S - WINDOW_S) * ODO_HZ) - 2
    assert sum(p.updated for p in live_p) > (DURATION_S - WINDOW_S) * SCAN_HZ / 2  # updates
    t0_ns = min(decode(m.data, Odometry).header.stamp_ns for m in read_recording(live).raw()
                if m.metadata[ch.META_STREAM] == "odometry")
    truth_x = np.array([SPEED_MPS * (p.header.stamp_ns - t0_ns) / 1e9 for p in live_p])
    assert truth_x[-1] > 1.0  # the vehicle went somewhere
    assert np.abs(np.array([p.x_m for p in live_p]) - truth_x).max() < 0.3
    assert np.abs([p.y_m for p in live_p]).max() < 0.3
    live_keys = [(p.header.stamp_ns, p.updated) for p in live_p]
    again_keys = [(p.header.stamp_ns, p.updated) for p in again_p]
    assert again_keys == live_keys, (
        f"only live: {sorted(set(live_keys) - set(again_keys))[:5]}, "
        f"only replayed: {sorted(set(again_keys) - set(live_keys))[:5]}")
    for a, b in zip(live_p, again_p, strict=True):
        assert [a.x_m, a.y_m, a.phi_rad] == pytest.approx([b.x_m, b.y_m, b.phi_rad], abs=1e-9)
        assert np.allclose(a.cov, b.cov, rtol=1e-9, atol=1e-12)
        assert (a.status, a.matched, a.rejected) == (b.status, b.matched, b.rejected)
    # The replayed recording holds the replayed inputs, every one of them.
    live_in = [(m.topic, m.data) for m in read_recording(live).raw()
               if m.metadata[ch.META_STREAM] in ("odometry", "scan")]
    again_in = [(m.topic, m.data) for m in read_recording(again).raw()
                if m.metadata[ch.META_STREAM] in ("odometry", "scan")]
    assert sorted(again_in) == sorted(live_in)
    assert len(live_in) == int(DURATION_S * (SCAN_HZ + ODO_HZ))
