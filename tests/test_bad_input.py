"""Every command meets bad input with one line, ``natnav CMD: what is wrong (where)``,
and exit status 2, before it joins the network where it can ([5/8] item 4).

The cases, run as a user runs them (``natnav ...`` in a subprocess), cover for every
command of ``natnav --help`` what applies to it: a malformed Zenoh JSON5 file, an
endpoint that does not answer (client mode, after its ``connect/timeout_ms``), an
empty / random / wrong-schema / truncated map file, a missing data folder, a corrupt
recording or profile, and an unknown config key (or an unknown argument for a command
without config keys). ``natnav launch`` and ``natnav demo`` must not restart a service
that exited with status 2: they stop and print its line last.

A listening socket that nobody answers ("trap") is given as the connect endpoint of
the cases that must fail before joining the network: after the command, the trap must
have seen no connection.
"""

from __future__ import annotations

import os
import socket
import sqlite3
import subprocess
import sys
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from services.cli import COMMANDS

#: The connect timeout of the unreachable-endpoint cases, ms (client mode).
CONNECT_TIMEOUT_MS = 1000
#: Longest any case may take, s (the demo and launch cases start a router first).
CASE_TIMEOUT_S = 90.0


@dataclass(frozen=True)
class Case:
    """One bad input: ``natnav ARGV`` must print one line containing ``expect``.

    ``offline``: it must fail before joining the network (the trap sees nothing).
    ``stack``: a command that prints progress (demo, launch): the line must be its last.
    """

    id: str
    argv: tuple[str, ...]
    expect: str
    offline: bool = True
    stack: bool = False

    @property
    def command(self) -> str:
        return self.argv[0]


@dataclass(frozen=True)
class Files:
    dir: Path
    bad_json5: Path
    unknown_json5: Path
    client_short: Path
    maps: dict[str, Path]
    good_map: Path
    recording: Path
    bad_recordings: dict[str, Path]
    unknown_toml: Path
    profile_unknown: Path
    profile_random: Path
    profile_bad_zenoh: Path


def _write_files(d: Path) -> Files:
    from services.mapper.store import Landmarks, MapStore
    from services.recorder.mcapio import RecordingWriter

    rng = np.random.default_rng(5)
    (d / "bad.json5").write_text('{ mode: "peer", connect: { endpoints: [ }\n')
    (d / "unknown.json5").write_text('{ mode: "peer", no_such_zenoh_key: 1 }\n')
    (d / "client_short.json5").write_text(
        '{ mode: "client", connect: { endpoints: [], timeout_ms: '
        f"{CONNECT_TIMEOUT_MS}, exit_on_failure: true }}, scouting: {{ multicast: "
        "{ enabled: false } } }\n")
    good = d / "good.sqlite"
    with MapStore(good) as store:
        store.upsert(Landmarks.make(rng.uniform(-20.0, 20.0, (200, 2))))
    data = good.read_bytes()
    maps = {"empty": d / "empty.sqlite", "random": d / "random.sqlite",
            "wrong_schema": d / "wrong.sqlite", "truncated": d / "truncated.sqlite"}
    maps["empty"].write_bytes(b"")
    maps["random"].write_bytes(rng.bytes(8192))
    with sqlite3.connect(maps["wrong_schema"]) as db:
        db.execute("CREATE TABLE landmarks_v0 (a, b)")
    maps["truncated"].write_bytes(data[: len(data) * 2 // 3])
    rec = d / "good.mcap"
    from protocol.messages import encode
    from protocol.streams import key_for
    from tests.message_samples import sample_messages
    w = RecordingWriter(rec)
    w.write(key_for("pose", "ute1"), encode(sample_messages()["pose"]), 1_000_000)
    w.close()
    bad_recs = {"random": d / "random.mcap", "empty": d / "empty.mcap"}
    bad_recs["random"].write_bytes(rng.bytes(4096))
    bad_recs["empty"].write_bytes(b"")
    (d / "unknown.toml").write_text("[gateway]\nno_such_key = 1\n")
    (d / "profile_unknown.toml").write_text("[profile]\nno_such_key = 1\n")
    (d / "profile_random.toml").write_bytes(b"\xd2\x00" + rng.bytes(300))
    (d / "profile_bad_zenoh.toml").write_text(
        f'[profile]\nrouter = true\nzenoh_config = "{d / "bad.json5"}"\n'
        '[[services]]\nname = "hb"\ncommand = ["heartbeat"]\nrestart = "always"\n')
    return Files(d, d / "bad.json5", d / "unknown.json5", d / "client_short.json5", maps, good,
                 rec, bad_recs, d / "unknown.toml", d / "profile_unknown.toml",
                 d / "profile_random.toml", d / "profile_bad_zenoh.toml")


def cases(f: Files, trap: str, closed: str) -> list[Case]:
    """Every case, for every command (test_every_command_has_a_case checks the cover)."""
    net = ("--connect", trap)
    unreachable = ("--zenoh-config", str(f.client_short), "--connect", closed)
    json5 = ("--zenoh-config", str(f.bad_json5))

    def hub() -> str:  # a port of its own for each launched router
        return f"tcp/127.0.0.1:{_closed_port()}"

    out: list[Case] = []
    for svc, extra in (("gateway", ()), ("extractor", ()), ("localizer", ()),
                       ("heartbeat", ()), ("mapper", (str(f.good_map),)),
                       ("record", ("-o", str(f.dir / "x.mcap"))), ("view", ("--port", "0")),
                       ("replay", (str(f.recording),))):
        out += [
            Case(f"{svc}-json5", (svc, *extra, *json5), "line 1 col 41: expected array"),
            Case(f"{svc}-json5-unknown-field", (svc, *extra, "--zenoh-config",
                                                 str(f.unknown_json5)), "unknown field"),
            Case(f"{svc}-unreachable", (svc, *extra, *unreachable),
                 f"no Zenoh router or peer answered at {closed} within 1 s", offline=False),
            Case(f"{svc}-unknown-key", (svc, *extra, *net, "--set", "no_such_key=1"),
                 "config key 'no_such_key'"),
        ]
    out.append(Case("gateway-unknown-key-in-file", ("gateway", *net, "--config",
                                                     str(f.unknown_toml)),
                    "unknown gateway config key 'no_such_key'"))
    for name, path in f.maps.items():
        out += [Case(f"mapper-map-{name}", ("mapper", str(path), *net), "not a natnav map file"),
                Case(f"map-info-{name}", ("map", "info", str(path)), "not a natnav map file")]
    out += [
        Case("mapper-map-missing", ("mapper", str(f.dir / "none.sqlite"), *net), "does not exist"),
        Case("map-query-truncated", ("map", "query", str(f.maps["truncated"]), "--x", "0",
                                     "--y", "0", "--radius", "5"), "not a natnav map file"),
        Case("map-build-no-data", ("map", "build", "--data", str(f.dir / "none"), "--runs", "1",
                                   "-o", str(f.dir / "built.sqlite")), "no such dataset folder"),
        Case("eval-no-data", ("eval", "acfr", "--quiet", "--data", str(f.dir / "none")),
             "no such dataset folder"),
        Case("eval-map-random", ("eval", "acfr", "--quiet", "--map", str(f.maps["random"])),
             "not a natnav map file"),
        Case("eval-unknown-key", ("eval", "acfr", "--set", "no_such_key=1"),
             "config key 'no_such_key'"),
        Case("css-plot-no-data", ("css-plot", "--data", str(f.dir / "none"), "--scan", "3"),
             "no such dataset folder"),
        Case("sim-no-data", ("sim", "--dataset", str(f.dir / "none"), *net), "no such dataset folder"),
        Case("sim-json5", ("sim", "--duration", "2", *json5), "line 1 col 41"),
        Case("sim-unreachable", ("sim", "--duration", "2", *unreachable),
             "no Zenoh router or peer answered", offline=False),
        Case("status-json5", ("status", *json5), "line 1 col 41"),
        Case("status-unreachable", ("status", *unreachable), "no Zenoh router or peer answered",
             offline=False),
        Case("status-unknown-option", ("status", "--no-such-option"), "unrecognized arguments"),
        Case("echo-json5", ("echo", "pose", *json5), "line 1 col 41"),
        Case("echo-unreachable", ("echo", "pose", *unreachable), "no Zenoh router or peer answered",
             offline=False),
        Case("echo-unknown-stream", ("echo", "no_such_stream", *net), "no_such_stream"),
        Case("router-json5", ("router", "--config", str(f.bad_json5)), "line 1 col 41"),
        Case("router-unknown-option", ("router", "--no-such-option"), "unrecognized arguments"),
        Case("replay-random", ("replay", str(f.bad_recordings["random"]), *net),
             "not a natnav recording"),
        Case("replay-empty", ("replay", str(f.bad_recordings["empty"]), *net),
             "not a natnav recording: an empty file"),
        Case("report-random", ("report", str(f.bad_recordings["random"]), "-o",
                               str(f.dir / "rep")), "not a natnav recording"),
        Case("report-missing", ("report", str(f.dir / "none.mcap"), "-o", str(f.dir / "rep")),
             "no such file"),
        Case("hil-bad-choice", ("hil", "--transport", "no_such_bus"), "invalid choice"),
        Case("calibrate-no-data", ("calibrate", "--data", str(f.dir / "none")), "not a folder"),
        Case("bench-unknown", ("bench", "no_such_benchmark"), "unknown benchmark"),
        Case("certs-out-is-a-file", ("certs", "-o", str(f.unknown_toml)),
             "cannot write the certificates"),
        Case("launch-profile-unknown-key", ("launch", str(f.profile_unknown)),
             "unknown keys in [profile]"),
        Case("launch-profile-random", ("launch", str(f.profile_random)), "not UTF-8 text"),
        Case("launch-unknown-service-key", ("launch", "test", "--connect", hub(), "--set",
                                            "hb_b.no_such_key=1", "--for-seconds", "60"),
             "natnav heartbeat: unknown heartbeat config key 'no_such_key'", offline=False,
             stack=True),
        Case("launch-service-bad-json5", ("launch", str(f.profile_bad_zenoh), "--connect", hub(),
                                          "--for-seconds", "60"),
             "natnav heartbeat: zenoh_config: not a valid Zenoh JSON5 config", offline=False,
             stack=True),
        Case("demo-unknown-key", ("demo", "--set", "gateway.no_such_key=1"),
             "unknown gateway config key 'no_such_key'"),
        Case("demo-no-data", ("demo", "--dataset", str(f.dir / "none")), "no such dataset folder"),
        Case("demo-map-truncated", ("demo", "--map", str(f.maps["truncated"])),
             "not a natnav map file"),
        Case("demo-scenario-missing", ("demo", "--scenario", str(f.dir / "none.toml")),
             "cannot read scenario"),
        Case("demo-service-bad-json5", ("demo", "--out", str(f.dir / "demo"), "--duration", "30",
                                        "--no-figures", "--set",
                                        f"gateway.zenoh_config={f.bad_json5}"),
             "natnav demo: gateway stopped on bad input: zenoh_config: not a valid Zenoh JSON5",
             offline=False, stack=True),
    ]
    return out


@pytest.fixture(scope="module")
def trap() -> Iterator[socket.socket]:
    """A loopback listener nobody answers: a connection to it means a command joined."""
    s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    s.bind(("127.0.0.1", 0))
    s.listen(64)
    s.setblocking(False)
    yield s
    s.close()


@pytest.fixture(scope="module")
def files(tmp_path_factory: pytest.TempPathFactory) -> Files:
    return _write_files(tmp_path_factory.mktemp("bad_input"))


def _closed_port() -> int:
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = int(s.getsockname()[1])
    s.close()  # nothing listens there now
    return port


def _run(case: Case, cwd: Path) -> tuple[int, str]:
    env = dict(os.environ, NATNAV_VEHICLE_ID="badinput")
    for k in ("NATNAV_CONNECT", "NATNAV_ZENOH_CONFIG"):
        env.pop(k, None)
    try:
        p = subprocess.run([sys.executable, "-m", "services.cli", *case.argv], cwd=cwd, env=env,
                           stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                           stderr=subprocess.PIPE, timeout=CASE_TIMEOUT_S, check=False)
    except subprocess.TimeoutExpired as exc:
        return -1, (exc.stderr or b"").decode(errors="replace") + "\n<timed out>"
    return p.returncode, p.stderr.decode(errors="replace")


def _accepted(trap: socket.socket) -> int:
    n = 0
    while True:
        try:
            conn, _ = trap.accept()
        except BlockingIOError:
            return n
        conn.close()
        n += 1


def _problem(case: Case, rc: int, err: str) -> str:
    lines = [ln for ln in err.splitlines() if ln.strip()]
    if rc != 2:
        return f"status {rc}"
    if "Traceback" in err:
        return "a traceback"
    if not lines:
        return "no line"
    if not case.stack and len(lines) != 1:
        return f"{len(lines)} lines"
    last = lines[-1]
    if not last.startswith("natnav "):
        return f"last line not 'natnav ...': {last!r}"
    if case.expect not in last:
        return f"line lacks {case.expect!r}: {last!r}"
    return ""


def test_every_bad_input_is_one_line_and_status_2(files: Files, trap: socket.socket,
                                                  tmp_path: Path) -> None:
    trap_ep = f"tcp/127.0.0.1:{trap.getsockname()[1]}"
    all_cases = cases(files, trap_ep, f"tcp/127.0.0.1:{_closed_port()}")
    offline = [c for c in all_cases if c.offline]
    online = [c for c in all_cases if not c.offline]
    failures: list[str] = []
    with ThreadPoolExecutor(max_workers=3) as pool:
        for group in (offline, online):
            results = list(pool.map(lambda c: _run(c, tmp_path), group))
            for case, (rc, err) in zip(group, results, strict=True):
                why = _problem(case, rc, err)
                if why:
                    tail = " | ".join(err.strip().splitlines()[-3:])[:400]
                    failures.append(f"{case.id}: {why}; stderr: {tail}")
            if group is offline:
                joined = _accepted(trap)
                if joined:
                    failures.append(f"{joined} connection(s) to the trap: a command joined the "
                                    "network before it checked its input")
    assert not failures, f"{len(failures)} of {len(all_cases)} cases:\n" + "\n".join(failures)


def test_every_command_has_a_case(files: Files) -> None:
    covered = {c.command for c in cases(files, "tcp/127.0.0.1:1", "tcp/127.0.0.1:2")}
    assert set(COMMANDS) <= covered, sorted(set(COMMANDS) - covered)


def test_the_kinds_of_bad_input_cover_every_service(files: Files) -> None:
    """Each service has the JSON5, endpoint and unknown-key cases; each map reader every
    bad map."""
    ids = {c.id for c in cases(files, "tcp/127.0.0.1:1", "tcp/127.0.0.1:2")}
    for svc in ("gateway", "extractor", "localizer", "mapper", "heartbeat", "record", "view",
                "replay"):
        assert {f"{svc}-json5", f"{svc}-unreachable", f"{svc}-unknown-key"} <= ids
    for bad in ("empty", "random", "wrong_schema", "truncated"):
        assert {f"mapper-map-{bad}", f"map-info-{bad}"} <= ids


def test_a_peer_alone_at_its_endpoint_says_so(caplog: pytest.LogCaptureFixture) -> None:
    """A peer (exit_on_failure false: the services start before the router) opens even
    when nothing answers; after its connect timeout it logs one warning, not silence."""
    import logging
    import time

    from services.runtime import session as rt

    caplog.set_level(logging.WARNING, logger="natnav.runtime")
    closed = f"tcp/127.0.0.1:{_closed_port()}"
    with rt.open_session("peer", connect=[closed]):
        time.sleep(rt.ALONE_WARNING_S + 1.0)
    lines = [r.getMessage() for r in caplog.records if r.name == "natnav.runtime"]
    assert any(f"no Zenoh router or peer answered at {closed}" in m for m in lines), lines
