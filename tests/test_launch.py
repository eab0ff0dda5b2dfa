"""natnav launch: profiles, real processes, kill -9 and restart, status and echo."""

from __future__ import annotations

import io
import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from typing import Any

import pytest

from protocol.paths import INSTALL_ROOT
from services.runtime.launch import Launcher, apply_sets, describe_exit
from services.runtime.profile import ProfileError, load_profile, parse_profile, resolve_profile
from services.runtime.session import open_session
from services.runtime.status import ServiceView, collect
from tests.conftest import StopProcess

NATNAV = [sys.executable, "-m", "services.cli"]


def wait_for(pred: Callable[[], bool], timeout_s: float, poll: Callable[[], object] | None = None) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if poll is not None:
            poll()
        if pred():
            return True
        time.sleep(0.05)
    return pred()


# ------------------------------------------------------------------ profiles (pure)


def test_test_profile_parses() -> None:
    assert resolve_profile("test") == INSTALL_ROOT / "deploy" / "profiles" / "test.toml"
    p = load_profile("test")
    assert p.router and p.zenoh_config == "client"
    assert [s.name for s in p.services] == ["hb_a", "hb_b"]
    hb_a = p.service("hb_a")
    assert hb_a.natnav and hb_a.argv == ("heartbeat",) and hb_a.restart == "always"
    assert p.service("hb_b").restart == "on-failure" and p.service("hb_b").backoff_initial_s == 0.2
    q = apply_sets(p, ["hb_b.exit_code=4"])
    assert q.service("hb_b").overrides == {"health_period_s": 0.5, "exit_code": 4}


@pytest.mark.parametrize(
    ("doc", "match"),
    [
        ({}, "at least one"),
        ({"services": [{"name": "a"}]}, "exactly one of command"),
        ({"services": [{"name": "a", "command": ["x"], "argv": ["y"]}]}, "exactly one"),
        ({"services": [{"name": "a", "command": ["x"], "restart": "sometimes"}]}, "restart"),
        ({"services": [{"name": "a", "command": ["x"], "colour": 1}]}, "colour"),
        ({"services": [{"name": "a", "command": ["x"]}, {"name": "a", "command": ["y"]}]}, "duplicate"),
        ({"services": [{"name": "router", "command": ["x"]}]}, "reserved"),
        ({"profile": {"router": "yes"}, "services": [{"name": "a", "command": ["x"]}]}, "router"),
        ({"defaults": {"backoff_max_s": -1}, "services": [{"name": "a", "command": ["x"]}]}, "backoff_max_s"),
        ({"servces": []}, "servces"),
    ],
)
def test_bad_profiles_name_the_problem(doc: dict[str, object], match: str) -> None:
    with pytest.raises(ProfileError, match=match):
        parse_profile(doc, name="bad")


def test_unknown_profile_and_bad_set() -> None:
    with pytest.raises(ProfileError, match="no launch profile"):
        resolve_profile("no-such-profile")
    with pytest.raises(ProfileError, match="SERVICE.KEY"):
        apply_sets(load_profile("test"), ["exit_code=3"])
    with pytest.raises(ProfileError, match="no service"):
        apply_sets(load_profile("test"), ["nobody.exit_code=3"])


def test_argv_and_environment_of_children() -> None:
    launcher = Launcher(load_profile("test"), endpoint="tcp/127.0.0.1:1", vehicle_id="ute9",
                        out=io.StringIO())
    hb = launcher.process("hb_a")
    assert hb.argv == [*NATNAV, "heartbeat", "--set", "health_period_s=0.5"]
    assert hb.env["NATNAV_CONNECT"] == "tcp/127.0.0.1:1"
    assert hb.env["NATNAV_VEHICLE_ID"] == "ute9" and hb.env["NATNAV_NAME"] == "hb_a"
    assert hb.env["NATNAV_ZENOH_CONFIG"] == "client"
    router = launcher.process("router")
    assert router.argv[3:] == ["router", "--listen", "tcp/127.0.0.1:1", "--vehicle-id", "ute9"]
    assert "NATNAV_CONNECT" not in router.env
    assert describe_exit(-9) == "killed by signal 9 (SIGKILL)"
    assert describe_exit(3) == "exited with code 3"


# ------------------------------------------------------------------ real processes


@pytest.fixture
def endpoint(free_port: Callable[[], int]) -> str:
    return f"tcp/127.0.0.1:{free_port()}"


@pytest.fixture
def launcher(endpoint: str) -> Iterator[tuple[Launcher, io.StringIO]]:
    out = io.StringIO()
    lau = Launcher(load_profile("test"), endpoint=endpoint, out=out)
    try:
        lau.start()
        yield lau, out
    finally:
        lau.stop()


def _alive(views: list[ServiceView]) -> dict[str, ServiceView]:
    return {v.service: v for v in views if v.alive}


def test_kill_9_of_a_service_restarts_it_and_status_sees_it_again(
    launcher: tuple[Launcher, io.StringIO], endpoint: str,
) -> None:
    lau, out = launcher
    assert lau.wait_alive(timeout_s=20.0), out.getvalue()
    with open_session("client", connect=[endpoint]) as s:
        views: dict[str, ServiceView] = {}

        def all_up() -> bool:
            views.update(_alive(collect(s, "ute1", 0.3)))
            return {"router", "hb_a", "hb_b"} <= set(views) and all(
                views[n].health is not None for n in ("hb_a", "hb_b"))

        assert wait_for(all_up, 20.0, poll=lau.poll), f"not all up: {views}; log: {out.getvalue()}"
        old = lau.process("hb_b")
        old_pid = old.pid
        assert old_pid is not None and str(old_pid) in views["hb_b"].instance
        os.kill(old_pid, signal.SIGKILL)
        assert wait_for(lambda: lau.process("hb_b").restarts == 1 and lau.process("hb_b").state == "running",
                        10.0, poll=lau.poll), out.getvalue()
        new_pid = lau.process("hb_b").pid
        assert new_pid is not None and new_pid != old_pid
        log = out.getvalue()
        assert f"hb_b (pid {old_pid}) killed by signal 9 (SIGKILL)" in log
        assert "restart #1 in 0.20 s" in log and f"restarted hb_b (pid {new_pid})" in log

        def back() -> bool:
            v = _alive(collect(s, "ute1", 0.3)).get("hb_b")
            return v is not None and str(new_pid) in v.instance and v.health is not None

        assert wait_for(back, 20.0, poll=lau.poll), "restarted hb_b never showed up alive"
        # the killed instance's token is gone, the others did not restart
        assert all(str(old_pid) not in v.instance for v in collect(s, "ute1", 0.3) if v.alive)
        assert lau.process("hb_a").restarts == 0 and lau.process("router").restarts == 0
    codes = lau.stop()
    assert codes == {"router": 0, "hb_a": 0, "hb_b": 0}, out.getvalue()


def test_exit_codes_backoff_and_policies(endpoint: str) -> None:
    profile = parse_profile({
        "profile": {"router": False, "zenoh_config": "peer", "endpoint": endpoint},
        "defaults": {"backoff_initial_s": 0.1, "backoff_max_s": 0.4, "backoff_reset_s": 60.0},
        "services": [
            {"name": "crashy", "command": ["heartbeat"], "set": {"exit_after_s": 0.2, "exit_code": 3}},
            {"name": "once", "command": ["heartbeat"], "restart": "never",
             "set": {"exit_after_s": 0.2, "exit_code": 5}},
            {"name": "script", "argv": ["{python}", "-c", "import sys; sys.exit(0)"],
             "restart": "on-failure"},
        ],
    }, name="crash")
    out = io.StringIO()
    with Launcher(profile, out=out) as lau:
        assert wait_for(lambda: lau.process("crashy").restarts >= 3, 30.0, poll=lau.poll), out.getvalue()
        assert wait_for(lambda: lau.process("once").state == "failed", 10.0, poll=lau.poll)
        assert wait_for(lambda: lau.process("script").state == "stopped", 10.0, poll=lau.poll)
    log = out.getvalue()
    assert "crashy" in log and "exited with code 3" in log
    # exponential backoff: 0.1, 0.2, 0.4 (capped)
    assert "restart #1 in 0.10 s" in log and "restart #2 in 0.20 s" in log and "restart #3 in 0.40 s" in log
    assert "once" in log and "exited with code 5" in log and "not restarted (restart = 'never')" in log
    assert lau.process("once").restarts == 0 and lau.process("script").restarts == 0


def test_cli_launch_status_echo_and_ctrl_c(endpoint: str, stop_process: StopProcess) -> None:
    launch = subprocess.Popen(
        [*NATNAV, "launch", "test", "--connect", endpoint, "--for-seconds", "60",
         "--status-period", "0"],
        cwd=INSTALL_ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
    )
    try:
        status: dict[str, Any] = {}
        deadline = time.monotonic() + 30.0
        while time.monotonic() < deadline:
            assert launch.poll() is None, launch.communicate()[0].decode()
            r = subprocess.run([*NATNAV, "status", "--connect", endpoint, "--json", "--wait", "0.5"],
                               cwd=INSTALL_ROOT, capture_output=True, timeout=30)
            if r.returncode == 0:
                status = json.loads(r.stdout)
                names = {s["service"] for s in status["services"] if s["alive"]}
                if {"router", "hb_a", "hb_b"} <= names:
                    break
            time.sleep(0.2)
        else:
            raise AssertionError(f"status never saw the stack: {status}")
        text = subprocess.run([*NATNAV, "status", "--connect", endpoint], cwd=INSTALL_ROOT,
                              capture_output=True, timeout=30, text=True)
        assert text.returncode == 0 and "hb_a" in text.stdout and "ALIVE" in text.stdout
        echo = subprocess.run(
            [*NATNAV, "echo", "health", "--connect", endpoint, "--json", "--count", "4",
             "--duration", "15"],
            cwd=INSTALL_ROOT, capture_output=True, timeout=30, text=True,
        )
        assert echo.returncode == 0, echo.stderr
        lines = [json.loads(line) for line in echo.stdout.splitlines()]
        assert len(lines) == 4 and all(x["kind"] == "health" for x in lines)
        assert {x["service"] for x in lines} <= {"router", "hb_a", "hb_b"}
        assert all(x["key"] == f"natnav/ute1/health/{x['service']}" for x in lines)
    finally:
        stopped = stop_process(launch)
    output = stopped.stdout.decode()
    assert stopped.returncode == 0, output
    assert stopped.took_s < 10.0
    assert "stopped: router exited with code 0, hb_a exited with code 0, hb_b exited with code 0" in output
    # usage errors of echo: unknown stream, queryable stream
    for bad in ("nope", "map_query"):
        r = subprocess.run([*NATNAV, "echo", bad], cwd=INSTALL_ROOT, capture_output=True, timeout=30)
        assert r.returncode == 2 and bad.encode() in r.stderr


def test_children_die_with_a_killed_launcher(endpoint: str) -> None:
    launch = subprocess.Popen(
        [*NATNAV, "launch", "test", "--connect", endpoint, "--for-seconds", "60",
         "--status-period", "0"],
        cwd=INSTALL_ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
    )
    pids: list[int] = []
    try:
        assert launch.stdout is not None
        for line in launch.stdout:
            if line.startswith("launch: started "):
                pids.append(int(line.split("(pid ")[1].split(")")[0]))
            if len(pids) == 3:
                break
        assert len(pids) == 3
        launch.kill()
        launch.wait(timeout=10)
    finally:
        if launch.poll() is None:
            launch.kill()
        launch.communicate()

    def gone(pid: int) -> bool:
        try:
            with open(f"/proc/{pid}/stat") as f:
                return f.read().rsplit(")", 1)[-1].split()[0] == "Z"
        except FileNotFoundError:
            return True

    assert wait_for(lambda: all(gone(p) for p in pids), 10.0), "children outlived the launcher"


def test_cli_show_health_prints_every_service_alive(endpoint: str) -> None:
    r = subprocess.run(
        [*NATNAV, "launch", "test", "--connect", endpoint, "--for-seconds", "0.5",
         "--show-health", "--status-period", "0"],
        cwd=INSTALL_ROOT, capture_output=True, text=True, timeout=90,
    )
    assert r.returncode == 0, r.stderr
    rows = {line.split()[0]: line.split() for line in r.stdout.splitlines()[1:] if line.strip()}
    assert set(rows) == {"router", "hb_a", "hb_b"}, r.stdout
    assert all(row[2] == "yes" and row[3] == "ok" for row in rows.values()), r.stdout
    assert "every service is alive" in r.stderr
