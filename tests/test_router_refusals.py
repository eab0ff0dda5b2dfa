"""The router counts and tells what it refuses ([5/8] item 6): refused TLS handshakes and
operations denied by access control are health drops of the router, shown by
``natnav status``, and logged on stderr at most once per period per kind."""

from __future__ import annotations

import json
import socket
import ssl
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import zenoh

from protocol.paths import INSTALL_ROOT
from services.runtime.certs import write_bundle
from services.runtime.zenohlog import RateLimitedLog, Refusal, operation_name, parse_lines
from tests.test_security import _config

SECURE = INSTALL_ROOT / "deploy" / "zenoh" / "secure"
ZID = "57a13259e02acdf0d040bf0918a19e08"
OP = f"{ZID} on Interface(lo)+CertCommonName(natnav-operator)+Transport(Tls)+{ZID}"
T = "2026-12-17T21:10:48.499128Z"
ACL = "zenoh::net::routing::interceptor::access_control"


def _acl(msg: str, thread: int = 8, level: str = "TRACE") -> str:
    return f"{T} {level}  rx-0 ThreadId({thread:02d}) {ACL}: {msg}"


#: A log as Zenoh 1.10 writes it (texts copied from a secure router's log, ids shortened).
LOG = [
    f"\x1b[2m{T}\x1b[0m \x1b[33m WARN\x1b[0m acc-0 ThreadId(06) \x1b[2mzenoh_link_tls::unicast"
    "\x1b[0m\x1b[2m:\x1b[0m invalid peer certificate: BadSignature. Hint: increase the system "
    "open file limit.",
    f"{T}  WARN acc-0 ThreadId(05) zenoh_link_tls::unicast: peer sent no certificates. Hint: "
    "increase the system open file limit.",
    f"{T} DEBUG acc-0 ThreadId(05) zenoh_link_tls::unicast: Can not accept TLS connection: "
    "received corrupt message of type InvalidContentType",
    f"{T} DEBUG acc-0 ThreadId(06) zenoh_link_tls::unicast: Accepted TLS connection on "
    "127.0.0.1:17801: 127.0.0.1:42438. Common Name: natnav-operator.",
    _acl(f"{OP} is unauthorized to Put (ingress) on natnav/ute1/pose"),
    # the permission table of a declared key: not operations
    _acl("ACL (ingress): caching permissions for `natnav/ute1/odometry` ..."),
    *[_acl(f"{OP} is unauthorized to {op} (ingress) on natnav/ute1/odometry")
      for op in ("Query", "Reply", "Put", "Delete", "Declare/Undeclare Subscriber")],
    _acl("ACL (egress): caching permissions for `natnav/ute1/odometry` ..."),
    *[_acl(f"{OP} is unauthorized to {op} (egress) on natnav/ute1/odometry")
      for op in ("Query", "Put")],
    _acl(f"{OP} is unauthorized to Put (ingress) on natnav/ute1/pose"),
    _acl(f"{OP} is unauthorized to Put (ingress) on natnav/ute1/pose"),
    *[_acl(f"Using cached result: {ZID} is unauthorized to Put (ingress) on natnav/ute1/odometry")
      for _ in range(3)],
    _acl(f"Using cached result: {ZID} is authorized to Put (ingress) on natnav/ute1/scan"),
    # an egress denial is the rule filtering what a client receives: not counted
    _acl(f"{OP} is unauthorized to Put (egress) on natnav/ute1/scan", thread=9),
    # denied for one subject, allowed for another of the same transport: allowed
    _acl(f"{ZID} on A is unauthorized to Query (ingress) on natnav/ute1/map/query", thread=10),
    _acl(f"{ZID} on B is authorized to Query (ingress) on natnav/ute1/map/query", thread=10),
    # two denied queries in a row from one subject: two denials
    _acl(f"{ZID} on A is unauthorized to Query (ingress) on natnav/ute1/x", thread=11),
    _acl(f"{ZID} on A is unauthorized to Query (ingress) on natnav/ute1/x", thread=11),
    f"{T}  WARN ThreadId(01) zenoh::net::runtime::orchestrator: Unable to connect to tls/x",
]


def test_the_parser_counts_each_refusal_once_and_nothing_else() -> None:
    got = parse_lines(LOG)
    tls = [r.reason for r in got if r.kind == "tls"]
    assert tls == ["invalid peer certificate: BadSignature", "peer sent no certificates",
                   "received corrupt message of type InvalidContentType"]
    acl = [(r.reason, r.key) for r in got if r.kind == "acl"]
    assert sorted(acl) == sorted([("put", "natnav/ute1/pose")] * 3
                                 + [("put", "natnav/ute1/odometry")] * 3
                                 + [("query", "natnav/ute1/x")] * 2)
    assert {r.drop for r in got} == {"refused_tls", "denied_put", "denied_query"}
    assert all(r.zid == ZID for r in got if r.kind == "acl")
    assert operation_name("Declare/Undeclare Liveliness Token") == "declare_liveliness_token"


def test_the_log_is_rate_limited_per_kind() -> None:
    now = [0.0]
    lines: list[str] = []
    log = RateLimitedLog(lines.append, 10.0, lambda: now[0])
    tls = Refusal("tls", "invalid peer certificate: UnknownIssuer")
    put = Refusal("acl", "put", "natnav/ute1/pose", ZID)
    for _ in range(50):
        log.add(tls)
        log.add(put)
        now[0] += 0.1
    assert lines == ["refused a TLS handshake (last: invalid peer certificate: UnknownIssuer)",
                     f"denied an operation by access control (last: put on natnav/ute1/pose from "
                     f"client {ZID[:8]})"]
    now[0] = 10.0
    log.tick()
    assert lines[2:] == ["refused 49 TLS handshakes in the last 10 s (last: invalid peer "
                         "certificate: UnknownIssuer)",
                         f"denied 49 operations in the last 10 s by access control (last: put on "
                         f"natnav/ute1/pose from client {ZID[:8]})"]
    log.tick()
    assert len(lines) == 4


def _client(certs: Path, ca: Path, tls_port: int) -> zenoh.Config:
    return _config(SECURE / "operator.json5", {
        "connect/endpoints": [f"tls/127.0.0.1:{tls_port}"],
        "connect/timeout_ms": 3000,
        "transport/link/tls/root_ca_certificate": str(ca / "ca.pem"),
        "transport/link/tls/connect_private_key": str(certs / "natnav-operator-key.pem"),
        "transport/link/tls/connect_certificate": str(certs / "natnav-operator.pem"),
    })


def _tls_handshake_accepted(certs: Path, ca: Path, port: int) -> bool:
    """One TLS handshake with the operator's certificate of ``certs`` (trusting ``ca``)."""
    ctx = ssl.SSLContext(ssl.PROTOCOL_TLS_CLIENT)
    ctx.load_verify_locations(str(ca / "ca.pem"))
    ctx.load_cert_chain(str(certs / "natnav-operator.pem"), str(certs / "natnav-operator-key.pem"))
    ctx.check_hostname = False
    try:
        with socket.create_connection(("127.0.0.1", port), timeout=5.0) as raw, \
                ctx.wrap_socket(raw) as tls:
            tls.settimeout(2.0)
            return tls.recv(1) != b""  # TLS 1.3: the server's refusal comes after the client's
    except (ssl.SSLError, OSError):
        return False


def _status(tcp_port: int) -> dict[str, Any]:
    out = subprocess.run([sys.executable, "-m", "services.cli", "status", "--connect",
                          f"tcp/127.0.0.1:{tcp_port}", "--json"], capture_output=True, text=True,
                         timeout=60, check=False)
    views = json.loads(out.stdout)["services"]
    return next(v["health"] for v in views if v["service"] == "router" and v["health"])


def test_a_secure_router_counts_logs_and_shows_refusals(
        tmp_path: Path, free_port: Callable[[], int], stop_process: Any) -> None:
    certs, rogue = tmp_path / "certs", tmp_path / "rogue"
    write_bundle(certs)
    write_bundle(rogue)  # a certificate of another CA
    config = tmp_path / "router.json5"
    config.write_text((SECURE / "router.json5").read_text().replace("/etc/natnav/certs/",
                                                                     f"{certs}/"))
    tls_port, tcp_port = free_port(), free_port()
    router = subprocess.Popen(
        [sys.executable, "-m", "services.cli", "router", "--config", str(config),
         "--listen", f"tls/127.0.0.1:{tls_port}", "--listen", f"tcp/127.0.0.1:{tcp_port}",
         "--refusal-log-period", "1"], stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    try:
        from services.runtime.launch import wait_tcp_ready
        assert wait_tcp_ready(f"tcp/127.0.0.1:{tcp_port}", 30.0, alive=lambda: router.poll() is None)
        for _ in range(3):  # three handshakes with a certificate of another CA
            assert not _tls_handshake_accepted(rogue, certs, tls_port)
        with zenoh.open(_client(certs, certs, tls_port)) as operator:  # the real operator
            time.sleep(0.5)
            for _ in range(4):
                operator.put("natnav/ute1/pose", b"forged")
            got = operator.get("natnav/ute1/health/router", timeout=2.0)  # allowed? no: denied
            list(got)
            time.sleep(1.5)
        deadline = time.monotonic() + 20.0
        health: dict[str, Any] = {}
        while time.monotonic() < deadline:
            health = _status(tcp_port)
            if health["drops"].get("denied_put", 0) >= 4:
                break
            time.sleep(0.5)
        assert health["drops"].get("refused_tls") == 3, health
        assert health["drops"].get("denied_put") == 4, health
        assert health["drops"].get("denied_query") == 1, health
        text = subprocess.run([sys.executable, "-m", "services.cli", "status", "--connect",
                               f"tcp/127.0.0.1:{tcp_port}"], capture_output=True, text=True,
                              timeout=60, check=False).stdout
        assert "refusals at router/" in text and "3 TLS handshakes refused" in text, text
        assert "5 operations denied (put 4, query 1)" in text, text
    finally:
        stopped = stop_process(router)
    err = stopped.stderr.decode() if isinstance(stopped.stderr, bytes) else str(stopped.stderr)
    lines = [ln for ln in err.splitlines() if "refused" in ln or "denied" in ln]
    assert lines[0].startswith("natnav router: refused a TLS handshake (last: invalid peer "
                               "certificate"), err
    # rate-limited: the first of each kind at once, the rest summed in one line per period
    assert any("refused 2 TLS handshakes in the last 1 s" in ln for ln in lines), err
    assert len(lines) <= 6, err
    assert "Traceback" not in err
