"""``natnav sim``: offline files, errors, and a live process served on ptys."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import can
import pytest
import serial

from hw_sim.cli import cli
from hw_sim.sim import Run
from protocol.can import CanParser
from protocol.lms import LmsStreamParser
from protocol.messages import GroundTruth, decode
from protocol.paths import INSTALL_ROOT
from protocol.streams import key_for
from tests.conftest import StopProcess


def test_offline_writes_a_loadable_run(tmp_path: Path) -> None:
    out = tmp_path / "run.npz"
    assert cli(["--offline", "-o", str(out), "--scenario", "figure_eight", "--duration", "4",
                "--laser-rate", "37.5"]) == 0
    run = Run.load(out)
    assert run.name == "figure_eight" and run.scan_rate_hz == 37.5
    assert len(run.scan_t_s) == 151 and len(run.can_id) == 2 * 161
    assert run.scan_pose.shape == (151, 3) and len(run.corners_xy) > 100


def test_seed_changes_noise_and_world_seed_the_world(tmp_path: Path) -> None:
    runs = {}
    for name, extra in (("a", []), ("noise", ["--seed", "99"]), ("world", ["--world-seed", "99"])):
        out = tmp_path / f"{name}.npz"
        assert cli(["--offline", "-o", str(out), "--duration", "2", *extra]) == 0
        runs[name] = Run.load(out)
    assert (runs["noise"].corners_xy == runs["a"].corners_xy).all()
    assert not (runs["noise"].range_words == runs["a"].range_words).all()
    assert not (runs["world"].corners_xy == runs["a"].corners_xy).all()


def test_check_reports_clearance_and_corners(capsys: pytest.CaptureFixture[str]) -> None:
    assert cli(["--check", "--scenario", "paper_trial", "--duration", "10"]) == 0
    out = capsys.readouterr().out
    assert "clearance" in out and "corners in view" in out


def test_bad_inputs_exit_2_naming_the_problem(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    bad = tmp_path / "bad.toml"
    text = (INSTALL_ROOT / "hw_sim/scenarios/paper_trial.toml").read_text(encoding="utf-8")
    bad.write_text(text.replace("rate_hz = 5.0\nmax_range_m", "rate_hz = 12.0\nmax_range_m"),
                   encoding="utf-8")
    assert cli(["--offline", "-o", str(tmp_path / "x.npz"), "--scenario", str(bad)]) == 2
    err = capsys.readouterr().err
    assert "laser.rate_hz" in err
    assert cli(["--clock", "slow", "--offline", "-o", "x.npz"]) == 2
    assert cli(["--offline"]) == 2


def test_live_process_serves_slcan_serial_and_zenoh(
    free_port: Callable[[], int], stop_process: StopProcess
) -> None:
    from services.runtime.session import open_session

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    fixes: list[GroundTruth] = []
    with open_session(listen=[endpoint]) as session:
        sub = session.declare_subscriber(
            key_for("ground_truth", "simcli"),
            lambda s: fixes.append(decode(bytes(s.payload), GroundTruth)))
        try:
            out, frames, scans, parser = _run_live(endpoint, stop_process)
        finally:
            sub.undeclare()
    # 1.5 s at 40 Hz, two frames per sample; laser and GPS at 5 Hz (loose: startup, latency)
    assert 80 <= frames <= 140, frames
    assert 5 <= scans <= 10, scans
    assert parser.stats.errors_by_kind() == dict.fromkeys(parser.stats.errors_by_kind(), 0)
    done = json.loads(out.split("hw_sim: done ", 1)[1].splitlines()[0])
    assert done["stopped"] is True and done["can_frames"] >= frames
    assert 5 <= len(fixes) <= done["fixes"]
    assert [f.header.seq for f in fixes] == list(range(fixes[0].header.seq, fixes[0].header.seq + len(fixes)))
    assert abs(fixes[0].x_m - (-2.2)) < 1.0 and fixes[0].header.source == "hw_sim"


def _run_live(endpoint: str, stop_process: StopProcess) -> tuple[str, int, int, CanParser]:
    proc = subprocess.Popen(
        [sys.executable, "-m", "hw_sim.cli", "--can", "slcan", "--laser", "pty",
         "--truth", "zenoh", "--vehicle-id", "simcli", "--connect", endpoint,
         "--clock", "realtime", "--duration", "20", "--wait-client", "10"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=INSTALL_ROOT,
    )
    try:
        assert proc.stdout is not None
        ready: dict[str, str] = {}
        deadline = time.monotonic() + 30.0
        while time.monotonic() < deadline:
            line = proc.stdout.readline()
            if line.startswith("hw_sim: ready "):
                ready = json.loads(line.removeprefix("hw_sim: ready "))
                break
        assert ready["can"].startswith("slcan /dev/") and ready["laser"].startswith("serial /dev/")
        port = serial.Serial(ready["laser"].split()[1], timeout=0)
        bus = can.Bus(interface="slcan", channel=ready["can"].split()[1], bitrate=500_000,
                      sleep_after_open=0)
        parser, lms = CanParser(), LmsStreamParser()
        frames, scans = 0, 0
        try:
            t_end = time.monotonic() + 1.5
            while time.monotonic() < t_end:
                m = bus.recv(0.01)
                if m is not None:
                    parser.parse(m.arbitration_id, bytes(m.data))  # raises on a bad frame
                    frames += 1
                scans += len(lms.feed(port.read(4096)))
        finally:
            bus.shutdown()
            port.close()
    finally:
        stopped = stop_process(proc)
    assert stopped.returncode == 0 and not stopped.killed, stopped.stderr
    return stopped.stdout, frames, scans, parser
