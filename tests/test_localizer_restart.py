"""The issue's fault, for real: ``natnav localizer`` killed with SIGKILL and started
again with the same config resumes from its checkpoint file (not from its configured
start pose); a checkpoint that is too old starts it lost."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

from protocol.messages import encode
from protocol.paths import INSTALL_ROOT
from protocol.streams import key_for
from services.localizer.checkpoint import decode as decode_checkpoint
from services.runtime.session import open_session
from tests.conftest import StopProcess
from tests.test_localizer_node import Poses, odometry_msg

NS = 1_000_000_000


def _localizer(port: int, vid: str, ckpt: Path, max_age_s: float = 30.0) -> subprocess.Popen[bytes]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("NATNAV_")}
    env["PYTHONPATH"] = str(INSTALL_ROOT)
    return subprocess.Popen(
        [sys.executable, "-m", "services.cli", "localizer", "--connect", f"tcp/127.0.0.1:{port}",
         "--vehicle-id", vid, "--set", "initial_pose=[1.0, 2.0, 90.0]",
         "--set", "initial_pose_known=true", "--set", f"checkpoint_path=\"{ckpt}\"",
         "--set", "checkpoint_period_s=0.2", "--set", f"checkpoint_max_age_s={max_age_s}",
         "--set", "relocalize=false"],
        cwd=INSTALL_ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE)


def test_sigkill_then_restart_resumes_from_the_checkpoint(
        tmp_path: Path, free_port: Callable[[], int], stop_process: StopProcess) -> None:
    port = free_port()
    vid = "lockill"
    ckpt = tmp_path / "localizer.ckpt"
    poses = Poses()
    with open_session(listen=[f"tcp/127.0.0.1:{port}"]) as session:
        sub = session.declare_subscriber(key_for("pose", vid), poses)
        proc = _localizer(port, vid, ckpt)
        k = 0
        try:
            # standing until it answers, then north at 2 m/s for 3 s (40 Hz), then stand
            deadline = time.monotonic() + 60.0
            drive_from = None
            while time.monotonic() < deadline and (
                    drive_from is None or k < drive_from + 120 or not ckpt.exists()):
                if drive_from is None and poses.got:
                    drive_from = k
                v = 2.0 if drive_from is not None and k < drive_from + 120 else 0.0
                session.put(key_for("odometry", vid), encode(odometry_msg(k * NS // 40, k, v)))
                k += 1
                time.sleep(0.025)
            time.sleep(0.6)  # a checkpoint of the standing vehicle
            assert ckpt.exists(), "no checkpoint written"
            saved = decode_checkpoint(ckpt.read_bytes())
            assert 7.0 < saved.pose[1] < 9.0 and saved.status == "dead_reckoning"
            proc.send_signal(signal.SIGKILL)
            proc.wait(timeout=10)
        finally:
            if proc.poll() is None:
                stop_process(proc)
        with poses.lock:
            poses.got.clear()
        again = _localizer(port, vid, ckpt)
        # the sensor clock restarts 0.3 s after the checkpoint's stamp (the issue's
        # restart delay) and runs at 1 ms per sample while the new process comes up,
        # so the gap the bridge sees does not depend on how loaded the machine is
        t_ns = saved.stamp_ns + 3 * NS // 10
        try:
            deadline = time.monotonic() + 60.0
            while time.monotonic() < deadline and not poses.got:
                session.put(key_for("odometry", vid), encode(odometry_msg(t_ns, k, 0.0)))
                k += 1
                t_ns += NS // 1000
                time.sleep(0.025)
            first = poses.wait_for(lambda p: True, 2.0)
            assert first is not None, "no pose after the restart"
        finally:
            stopped = stop_process(again)
            sub.undeclare()
    err = stopped.stderr.decode()
    assert "natnav localizer: resuming from checkpoint" in err, err
    # where it was (y ~ 8 m), not its configured start (1, 2), and trusted
    assert abs(first.x_m - saved.pose[0]) < 0.5 and abs(first.y_m - saved.pose[1]) < 0.5
    assert first.status == "dead_reckoning"
    assert first.cov[0, 0] >= saved.cov[0, 0] and first.cov[1, 1] >= saved.cov[1, 1]


def test_a_checkpoint_too_old_starts_lost(
        tmp_path: Path, free_port: Callable[[], int], stop_process: StopProcess) -> None:
    import numpy as np

    from services.localizer.checkpoint import Checkpoint
    from services.localizer.checkpoint import encode as encode_checkpoint
    from services.localizer.checkpoint_file import write_atomic

    ckpt = tmp_path / "localizer.ckpt"
    write_atomic(ckpt, encode_checkpoint(Checkpoint(
        NS, np.array([30.0, 40.0, 0.0]), np.eye(3) * 0.01, "tracking",
        written_ns=time.time_ns() - 120 * NS, vehicle_id="lockold")))
    port = free_port()
    poses = Poses()
    with open_session(listen=[f"tcp/127.0.0.1:{port}"]) as session:
        sub = session.declare_subscriber(key_for("pose", "lockold"), poses)
        proc = _localizer(port, "lockold", ckpt, max_age_s=30.0)
        try:
            deadline = time.monotonic() + 60.0
            k = 0
            while time.monotonic() < deadline and not poses.got:
                session.put(key_for("odometry", "lockold"),
                            encode(odometry_msg(k * NS // 40, k, 0.0)))
                k += 1
                time.sleep(0.025)
            first = poses.wait_for(lambda p: True, 2.0)
        finally:
            stopped = stop_process(proc)
            sub.undeclare()
    err = stopped.stderr.decode()
    assert "s old (> 30 s): starting lost" in err, err
    assert first is not None and first.status == "lost"  # never from initial_pose
    assert first.cov[0, 0] > 100.0
