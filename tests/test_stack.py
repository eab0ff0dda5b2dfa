"""End to end: ``natnav demo`` on the first seconds of the paper's trial, every piece a
separate process over Zenoh (hw_sim, router, gateway on slcan-over-pty or vcan0 plus a
serial pty, extractor, map service, localizer).

- the run beats the paper's figures (peak position < 25 cm, heading < 2 deg), and every
  service was its own process talking over Zenoh: distinct pids, each of which the
  demo's Zenoh client saw declare its liveliness token;
- ``natnav echo pose --connect tcp/127.0.0.1:PORT``, a separate process, sees the poses
  through the demo's ``natnav router``;
- killing the extractor mid-run: the launcher restarts it, the localizer dead-reckons
  meanwhile and then tracks again.
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest
import zenoh

from protocol.messages import Pose, decode
from protocol.paths import INSTALL_ROOT
from protocol.streams import key_for
from services.runtime.session import open_session
from tests.conftest import Stopped, StopProcess

#: Seconds of the paper's trial per run (north up the aisle and into the right turn).
DURATION_S = 15.0
#: Longest a demo subprocess may take, s.
DEMO_TIMEOUT_S = 240.0
SERVICES = ("gateway", "extractor", "mapper", "localizer")

pytestmark = pytest.mark.slow


@dataclass
class DemoProcess:
    """A ``natnav demo`` subprocess with its stderr read line by line in a thread, stopped
    with the ``stop_process`` fixture."""

    argv: list[str]
    stop_process: StopProcess
    proc: subprocess.Popen[str] = field(init=False)
    lines: list[str] = field(default_factory=list)
    port: int | None = None
    _cond: threading.Condition = field(default_factory=threading.Condition)

    def __post_init__(self) -> None:
        env = dict(os.environ, PYTHONPATH=str(INSTALL_ROOT))
        env.pop("NATNAV_CONFIG", None)
        self.proc = subprocess.Popen([sys.executable, "-m", "services.cli", "demo", *self.argv],
                                     cwd=INSTALL_ROOT, env=env, stdout=subprocess.PIPE,
                                     stderr=subprocess.PIPE, text=True)
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        assert self.proc.stderr is not None
        for line in self.proc.stderr:
            with self._cond:
                self.lines.append(line.rstrip("\n"))
                m = re.search(r"router tcp/127\.0\.0\.1:(\d+)", line)
                if m and self.port is None:
                    self.port = int(m.group(1))
                self._cond.notify_all()

    def wait_line(self, pattern: str, timeout_s: float) -> str:
        """The first stderr line matching ``pattern``; fails the test on timeout."""
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while True:
                for line in self.lines:
                    if re.search(pattern, line):
                        return line
                left = deadline - time.monotonic()
                if left <= 0 or self.proc.poll() is not None:
                    pytest.fail(f"no line /{pattern}/ from natnav demo:\n" + self.log_tail())
                self._cond.wait(min(left, 0.2))

    def log_tail(self, n: int = 40) -> str:
        with self._cond:
            return "\n".join(self.lines[-n:])

    def wait(self, timeout_s: float) -> int:
        """Wait for the demo to exit (stderr is read by the thread, to its end)."""
        rc = self.proc.wait(timeout=timeout_s)
        self._reader.join(timeout=10)
        return rc

    def finish(self) -> dict[str, Any]:
        """Wait for the demo to end; its JSON result (one line on stdout, small)."""
        try:
            self.wait(DEMO_TIMEOUT_S)
        except subprocess.TimeoutExpired:
            self.stop()
            pytest.fail("natnav demo timed out:\n" + self.log_tail())
        assert self.proc.stdout is not None
        out = self.proc.stdout.read()
        # 1: a scored run worse than the paper's figure (the accuracy test says which)
        assert self.proc.returncode in (0, 1), f"natnav demo exited {self.proc.returncode}:\n" \
            + self.log_tail()
        result: dict[str, Any] = json.loads(out.strip().splitlines()[-1])
        result["_returncode"] = self.proc.returncode
        result["_last_line"] = self.lines[-1] if self.lines else ""
        return result

    def stop(self, timeout_s: float = 30.0) -> Stopped:
        """SIGINT the demo, wait for it (killed after ``timeout_s``); the thread reads
        its stderr to the end."""
        stopped = self.stop_process(self.proc, timeout_s, read=False)
        self._reader.join(timeout=10)
        return stopped

    def kill(self) -> None:
        self.stop()
        for f in (self.proc.stdout, self.proc.stderr):
            if f is not None and not f.closed:
                f.close()


@dataclass
class DemoRun:
    result: dict[str, Any]
    out: Path
    echo_rc: int
    echo_lines: list[str]
    demo_pid: int


@pytest.fixture(scope="module")
def demo_run(tmp_path_factory: pytest.TempPathFactory, stop_process: StopProcess
             ) -> Iterator[DemoRun]:
    """One whole demo (mapping + localization), with ``natnav echo pose`` from another
    process through the demo's router while the localization run drives."""
    out = tmp_path_factory.mktemp("demo")
    demo = DemoProcess(["--duration", str(DURATION_S), "--out", str(out), "--json"],
                       stop_process)
    try:
        demo.wait_line(r"phase localization: services alive", DEMO_TIMEOUT_S)
        assert demo.port is not None
        env = dict(os.environ, PYTHONPATH=str(INSTALL_ROOT))
        echo = subprocess.run(
            [sys.executable, "-m", "services.cli", "echo", "pose", "--connect",
             f"tcp/127.0.0.1:{demo.port}", "--count", "5", "--json", "--duration", "20"],
            cwd=INSTALL_ROOT, env=env, capture_output=True, text=True, timeout=60)
        result = demo.finish()
    finally:
        demo.kill()
    yield DemoRun(result, out, echo.returncode, echo.stdout.splitlines(), demo.proc.pid)


def test_demo_beats_the_papers_accuracy(demo_run: DemoRun) -> None:
    r = demo_run.result
    # the verdict: exit status and last line agree with the score
    ok = r["peak_pos_m"] < 0.25 and r["peak_heading_deg"] < 2.0
    assert r["paper"]["ok"] == ok and r["_returncode"] == (0 if ok else 1)
    assert r["_last_line"].startswith("natnav demo: ok: within the paper's figure" if ok
                                      else "natnav demo: FAILED: worse than the paper's")
    assert r["truth_samples"] >= 0.8 * DURATION_S * 5  # 5 Hz truth over the run
    assert r["updates"] >= 0.6 * r["scans"] > 0
    assert r["peak_pos_m"] < 0.25, r
    assert r["peak_heading_deg"] < 2.0
    assert r["rms_pos_m"] < 0.10
    assert r["within_2sigma"] > 0.8
    assert 0.0 < r["nees_mean"] < 10.0
    assert r["matched_per_scan"] >= 1.0
    assert r["latency_ms"]["n"] > 0 and 0.0 < r["latency_ms"]["p50"] < r["latency_ms"]["p99"] + 1e-9
    assert r["map"]["landmarks"] >= 10


def test_every_service_was_a_separate_process_on_zenoh(demo_run: DemoRun) -> None:
    r = demo_run.result
    loc = r["phases"]["localization"]
    pids = {name: loc["pids"][name] for name in (*SERVICES, "sim-localization")}
    flat = [p for v in pids.values() for p in v]
    assert all(len(v) == 1 for v in pids.values()), pids  # nothing restarted
    assert len(set(flat)) == len(flat), pids
    assert r["demo_pid"] not in flat and os.getpid() not in flat
    # each service's liveliness token reached the demo's Zenoh client from that pid
    for name in SERVICES:
        seen = {int(i.split("-")[-2]) for i in r["instances"][name]}
        assert pids[name][0] in seen, (name, pids[name], r["instances"][name])
    assert r["instances"]["router"]
    assert loc["poses"] > 0 and loc["landmark_msgs"] > 0 and loc["truth"] > 0
    assert loc["sim"]["dropped"] == {"can": 0, "laser": 0, "ground_truth": 0}
    assert r["can_transport"] in ("slcan", "socketcan")


def test_echo_through_the_router_sees_poses(demo_run: DemoRun) -> None:
    assert demo_run.echo_rc == 0
    poses = [json.loads(line) for line in demo_run.echo_lines]
    assert len(poses) >= 5
    assert all(p["kind"] == "pose" and p["key"] == "natnav/ute1/pose" for p in poses)
    assert all(p["status"] in ("tracking", "dead_reckoning") for p in poses)
    assert all(len(p["cov"]) == 3 for p in poses)


def test_figures_and_result_are_written(demo_run: DemoRun) -> None:
    for name in ("fig08_09_path.png", "fig10a_errors.png", "fig10b_innovations.png",
                 "fig04_scale_space.png", "result.json", "map.sqlite"):
        f = demo_run.out / name
        assert f.is_file() and f.stat().st_size > 1000, f
    assert json.loads((demo_run.out / "result.json").read_text())["rms_pos_m"] == \
        demo_run.result["rms_pos_m"]


class _Watch:
    """Pose statuses and extractor liveliness seen by the test's own Zenoh client."""

    def __init__(self, session: zenoh.Session) -> None:
        self.lock = threading.Lock()
        self.statuses: list[tuple[float, str]] = []
        self.extractors: dict[int, float] = {}  # pid -> monotonic time first seen
        self.subs = [
            session.declare_subscriber(key_for("pose", "ute1"), self._pose),
            session.liveliness().declare_subscriber(
                key_for("liveliness", "ute1", service="extractor"), self._token, history=True),
        ]

    def _pose(self, sample: zenoh.Sample) -> None:
        msg = decode(sample.payload.to_bytes(), Pose)
        with self.lock:
            self.statuses.append((time.monotonic(), msg.status))

    def _token(self, sample: zenoh.Sample) -> None:
        if sample.kind == zenoh.SampleKind.PUT:
            pid = int(str(sample.key_expr).split("/")[-1].split("-")[-2])
            with self.lock:
                self.extractors.setdefault(pid, time.monotonic())

    def wait(self, cond: Callable[[], bool], timeout_s: float, what: str) -> None:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            with self.lock:
                if cond():
                    return
            time.sleep(0.05)
        pytest.fail(f"timed out waiting for {what}")

    def close(self) -> None:
        for s in self.subs:
            s.undeclare()


def test_killing_the_extractor_mid_run(demo_run: DemoRun, free_port: Callable[[], int],
                                      tmp_path: Path, stop_process: StopProcess) -> None:
    port = free_port()
    # the same stretch of the trial as the map (a longer run would drive off the map);
    # dead reckoning after 0.5 s without a match (the restarted extractor may be quick)
    demo = DemoProcess(["--map", str(demo_run.out / "map.sqlite"), "--duration", str(DURATION_S),
                        "--port", str(port), "--out", str(tmp_path), "--json", "--no-figures",
                        "--localizer-set", "tracking_timeout_s=0.5"], stop_process)
    session = None
    watch = None
    try:
        demo.wait_line(r"phase localization: services alive", DEMO_TIMEOUT_S)
        session = open_session("client", connect=[f"tcp/127.0.0.1:{port}"])
        w = watch = _Watch(session)
        w.wait(lambda: sum(s == "tracking" for _, s in w.statuses) >= 20 and len(w.extractors) == 1,
               30.0, "tracking poses and the extractor's token")
        with w.lock:
            (old_pid,) = w.extractors
        t_kill = time.monotonic()
        os.kill(old_pid, signal.SIGKILL)
        w.wait(lambda: len(w.extractors) == 2, 30.0, "the restarted extractor's token")
        w.wait(lambda: any(t > t_kill and s == "tracking" for t, s in w.statuses
                           if any(t2 > t_kill and s2 == "dead_reckoning" and t2 < t
                                  for t2, s2 in w.statuses)),
               30.0, "tracking again after dead reckoning")
        result = demo.finish()
    finally:
        if watch is not None:
            watch.close()
        if session is not None:
            session.close()
        demo.kill()
    with w.lock:
        after = [s for t, s in w.statuses if t > t_kill]
        new_pid = next(p for p in w.extractors if p != old_pid)
    first_dr = after.index("dead_reckoning")
    assert "tracking" in after[first_dr:]
    assert "lost" not in after
    loc = result["phases"]["localization"]
    assert loc["restarts"]["extractor"] == 1
    assert sorted(loc["pids"]["extractor"]) == sorted([old_pid, new_pid])
    assert loc["restarts"]["localizer"] == 0 and loc["restarts"]["gateway"] == 0
    # localization continued through the outage: the whole run stays well bounded
    assert result["peak_pos_m"] < 0.5
    assert result["status_s"]["dead_reckoning"] > 0.3


def test_ctrl_c_stops_every_child(demo_run: DemoRun, free_port: Callable[[], int],
                                  tmp_path: Path, stop_process: StopProcess) -> None:
    demo = DemoProcess(["--map", str(demo_run.out / "map.sqlite"), "--duration", str(DURATION_S),
                        "--port", str(free_port()), "--out", str(tmp_path), "--no-figures"],
                       stop_process)
    try:
        demo.wait_line(r"phase localization: services alive", DEMO_TIMEOUT_S)
        demo.stop(60)
    finally:
        demo.kill()
    assert demo.proc.returncode == 130, demo.log_tail()
    started = [int(m.group(1)) for line in demo.lines
               for m in [re.search(r"launch: started \S+ \(pid (\d+)\)", line)] if m]
    assert len(started) >= 6  # router, extractor, mapper, localizer, sim, gateway
    for pid in started:
        assert not Path(f"/proc/{pid}").exists() or \
            Path(f"/proc/{pid}/stat").read_text().split(")")[-1].split()[0] == "Z", pid
    assert "interrupted; every process stopped" in demo.log_tail()


def test_simulation_profile_launches_every_service(demo_run: DemoRun,
                                                   free_port: Callable[[], int]) -> None:
    """``natnav launch simulation``: router, map service, localizer, extractor and gateway
    come up as processes holding liveliness tokens (hw_sim needs vcan0, which this
    test does not require: without it the gateway keeps retrying the bus)."""
    from services.runtime.launch import Launcher, apply_sets
    from services.runtime.profile import load_profile

    profile = apply_sets(load_profile("simulation"),
                         [f'mapper.map_path="{demo_run.out / "map.sqlite"}"'])
    launcher = Launcher(profile, endpoint=f"tcp/127.0.0.1:{free_port()}")
    try:
        launcher.start()
        assert launcher.wait_alive(["router", *SERVICES], timeout_s=60.0)
        pids = {p.name: p.pid for p in launcher.processes if p.name != "sim"}
        assert None not in pids.values() and len(set(pids.values())) == len(pids)
    finally:
        launcher.stop(timeout_s=3.0)
