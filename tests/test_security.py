"""TLS with mutual authentication and access control on the vehicle router, on loopback.

The router runs the deployed ``deploy/zenoh/secure/router.json5`` with only its
endpoints and certificate paths overridden; clients use the deployed
``operator.json5`` / ``vehicle-tls.json5``. Certificates come from
:func:`services.runtime.certs.write_bundle`.
"""

from __future__ import annotations

import json
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import ExitStack
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import zenoh

from protocol.messages import Header, Pose, decode, encode
from protocol.paths import INSTALL_ROOT
from protocol.streams import key_for
from services.runtime.certs import write_bundle

SECURE = INSTALL_ROOT / "deploy" / "zenoh" / "secure"
VID = "ute1"
#: Time allowed for declarations to propagate through the router, s.
SETTLE_S = 0.5
#: Time to wait for a message that should arrive, s.
ARRIVE_S = 5.0


def _config(path: Path, overrides: dict[str, Any]) -> zenoh.Config:
    cfg = zenoh.Config.from_file(str(path))
    for key, value in overrides.items():
        cfg.insert_json5(key, json.dumps(value))
    # Whatever the file says, tests never scout (as open_session guarantees).
    cfg.insert_json5("scouting/multicast/enabled", "false")
    return cfg


def _tls_paths(certs: Path, client: str | None) -> dict[str, Any]:
    out: dict[str, Any] = {"transport/link/tls/root_ca_certificate": str(certs / "ca.pem")}
    if client is None:
        out["transport/link/tls/enable_mtls"] = False
        out["transport/link/tls/connect_private_key"] = None
        out["transport/link/tls/connect_certificate"] = None
    else:
        out["transport/link/tls/connect_private_key"] = str(certs / f"{client}-key.pem")
        out["transport/link/tls/connect_certificate"] = str(certs / f"{client}.pem")
    return out


class Net:
    """A secure router on loopback and a factory of client sessions (all closed at the end)."""

    def __init__(self, certs: Path, tls_port: int, tcp_port: int, stack: ExitStack) -> None:
        self.certs = certs
        self.tls_port = tls_port
        self.tcp_port = tcp_port
        self._stack = stack
        router = _config(SECURE / "router.json5", {
            "listen/endpoints": [f"tls/127.0.0.1:{tls_port}", f"tcp/127.0.0.1:{tcp_port}"],
            "transport/link/tls/root_ca_certificate": str(certs / "ca.pem"),
            "transport/link/tls/listen_private_key": str(certs / "router-key.pem"),
            "transport/link/tls/listen_certificate": str(certs / "router.pem"),
            "transport/link/tls/connect_private_key": str(certs / "natnav-vehicle-key.pem"),
            "transport/link/tls/connect_certificate": str(certs / "natnav-vehicle.pem"),
        })
        self.router = self._open(router)

    def _open(self, cfg: zenoh.Config) -> zenoh.Session:
        session = zenoh.open(cfg)
        self._stack.callback(session.close)
        return session

    def client_config(self, client: str | None, certs: Path | None = None) -> zenoh.Config:
        """Config of a TLS client presenting ``client``'s certificate (None: no certificate)."""
        base = SECURE / ("vehicle-tls.json5" if client == "natnav-vehicle" else "operator.json5")
        return _config(base, {
            "connect/endpoints": [f"tls/127.0.0.1:{self.tls_port}"],
            **_tls_paths(certs or self.certs, client),
        })

    def tls_client(self, client: str | None) -> zenoh.Session:
        return self._open(self.client_config(client))

    def loopback_service(self) -> zenoh.Session:
        """An on-vehicle service on the router's loopback tcp listener (no certificate)."""
        return self._open(_config(SECURE / "vehicle-tls.json5", {
            "connect/endpoints": [f"tcp/127.0.0.1:{self.tcp_port}"],
            "transport/link/protocols": ["tcp"],
        }))


@pytest.fixture
def net(tmp_path: Path, free_port: Callable[[], int]) -> Iterator[Net]:
    certs = tmp_path / "certs"
    write_bundle(certs)
    with ExitStack() as stack:
        yield Net(certs, free_port(), free_port(), stack)


class Inbox:
    """Thread-safe list of (key, payload) received by a subscriber callback."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self.items: list[tuple[str, bytes]] = []

    def __call__(self, sample: zenoh.Sample) -> None:
        with self._lock:
            self.items.append((str(sample.key_expr), sample.payload.to_bytes()))

    def keys(self) -> list[str]:
        with self._lock:
            return [k for k, _ in self.items]

    def wait_for(self, key: str, timeout_s: float = ARRIVE_S) -> bool:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if key in self.keys():
                return True
            time.sleep(0.02)
        return False


def _pose(seq: int) -> bytes:
    return encode(Pose(Header(1_000 + seq, seq, "localizer"), 1.0 + seq, 2.0, 0.5,
                       np.eye(3) * 0.01))


def test_client_without_certificate_cannot_connect(net: Net, tmp_path: Path) -> None:
    with pytest.raises(zenoh.ZError):
        net.tls_client(None)
    # A certificate from another CA is refused as well.
    other = tmp_path / "other-ca"
    write_bundle(other)
    cfg = net.client_config("natnav-operator", certs=other)
    cfg.insert_json5("transport/link/tls/root_ca_certificate", json.dumps(str(net.certs / "ca.pem")))
    with pytest.raises(zenoh.ZError):
        zenoh.open(cfg).close()
    # Control: the same client with the vehicle CA's certificate connects.
    net.tls_client("natnav-operator")


def test_plain_tcp_from_off_vehicle_port_is_refused(net: Net) -> None:
    """The tls listener does not speak plain tcp, so a no-TLS client cannot sneak in."""
    cfg = _config(SECURE / "operator.json5", {
        "connect/endpoints": [f"tcp/127.0.0.1:{net.tls_port}"],
        "transport/link/protocols": ["tcp"],
    })
    with pytest.raises(zenoh.ZError):
        zenoh.open(cfg).close()


def test_read_only_client_receives_poses_but_cannot_publish(net: Net) -> None:
    vehicle_pub = net.loopback_service()
    vehicle_sub = net.loopback_service()
    operator = net.tls_client("natnav-operator")
    vehicle_remote = net.tls_client("natnav-vehicle")

    poses = Inbox()
    operator.declare_subscriber(key_for("pose", VID), poses)
    on_vehicle = Inbox()
    for name in ("scan", "odometry", "landmarks", "pose"):
        vehicle_sub.declare_subscriber(key_for(name, VID), on_vehicle)
    time.sleep(SETTLE_S)

    # The read-only client receives the localizer's poses.
    deadline = time.monotonic() + ARRIVE_S
    seq = 0
    while not poses.items and time.monotonic() < deadline:
        vehicle_pub.put(key_for("pose", VID), _pose(seq))
        seq += 1
        time.sleep(0.05)
    assert poses.items, "read-only client received no pose"
    got = decode(poses.items[0][1], Pose)
    assert got.y_m == 2.0 and got.header.source == "localizer"
    assert on_vehicle.wait_for(key_for("pose", VID))  # the on-vehicle subscriber works

    # Its publications on sensor, landmark and pose keys reach no subscriber...
    bad_keys = [key_for(n, VID) for n in ("scan", "odometry", "landmarks")]
    before = len(on_vehicle.items)
    for _ in range(5):
        for key in bad_keys:
            operator.put(key, b"forged")
        operator.put(key_for("pose", VID), _pose(999))
        time.sleep(0.02)
    # ... while the same put from an on-vehicle certificate does (control, same path).
    vehicle_remote.put(key_for("scan", VID), b"genuine")
    assert on_vehicle.wait_for(key_for("scan", VID))
    time.sleep(SETTLE_S)
    forged = [(k, p) for k, p in on_vehicle.items[before:] if p == b"forged" or p == _pose(999)]
    assert forged == []
    assert (key_for("scan", VID), b"genuine") in on_vehicle.items


def test_unauthorised_query_is_refused(net: Net) -> None:
    service = net.loopback_service()
    operator = net.tls_client("natnav-operator")

    def reply(text: str) -> Callable[[zenoh.Query], None]:
        def handler(query: zenoh.Query) -> None:
            query.reply(query.key_expr, text.encode())
        return handler

    service.declare_queryable(key_for("set_pose", VID), reply("pose set"))
    service.declare_queryable(key_for("map_query", VID), reply("map"))
    time.sleep(SETTLE_S)

    def ask(session: zenoh.Session, name: str, timeout_s: float = 2.0) -> list[bytes]:
        replies = session.get(key_for(name, VID), payload=b"q", timeout=timeout_s)
        return [r.ok.payload.to_bytes() for r in replies if r.ok is not None]

    # Control first: reading the map is allowed for this client, so the queryables are
    # known to the router and a refusal below is the access control's.
    deadline = time.monotonic() + ARRIVE_S
    while not (got := ask(operator, "map_query", 0.5)) and time.monotonic() < deadline:
        pass
    assert got == [b"map"]
    # Commanding the localizer from off the vehicle is refused: no reply.
    assert ask(operator, "set_pose") == []
    # An on-vehicle client gets its set_pose answered.
    remote = net.tls_client("natnav-vehicle")
    assert ask(remote, "set_pose") == [b"pose set"]


def test_read_only_client_cannot_serve_a_queryable(net: Net) -> None:
    """An off-vehicle client cannot impersonate the map service."""
    operator = net.tls_client("natnav-operator")
    operator.declare_queryable(key_for("map_query", VID),
                               lambda q: q.reply(q.key_expr, b"fake map"))
    # Control: a queryable declared by an on-vehicle certificate at the same time works.
    remote = net.tls_client("natnav-vehicle")
    remote.declare_queryable(key_for("set_pose", VID), lambda q: q.reply(q.key_expr, b"ok"))
    service = net.loopback_service()
    time.sleep(SETTLE_S)

    def ask(name: str) -> list[bytes]:
        return [r.ok.payload.to_bytes() for r in service.get(key_for(name, VID), timeout=1.0)
                if r.ok is not None]

    deadline = time.monotonic() + ARRIVE_S
    while not (got := ask("set_pose")) and time.monotonic() < deadline:
        pass
    assert got == [b"ok"]
    assert ask("map_query") == []


def test_certs_cli_writes_bundle(tmp_path: Path) -> None:
    out = tmp_path / "c"
    proc = subprocess.run(
        [sys.executable, "-m", "services.cli", "certs", "-o", str(out), "--client", "alice"],
        cwd=INSTALL_ROOT, capture_output=True, text=True, timeout=60,
    )
    assert proc.returncode == 0, proc.stderr
    assert {p.name for p in out.iterdir()} == {
        "ca.pem", "ca-key.pem", "router.pem", "router-key.pem", "alice.pem", "alice-key.pem"}
    assert (out / "alice-key.pem").stat().st_mode & 0o077 == 0
    # A second run refuses to overwrite the CA.
    again = subprocess.run(
        [sys.executable, "-m", "services.cli", "certs", "-o", str(out)],
        cwd=INSTALL_ROOT, capture_output=True, text=True, timeout=60,
    )
    assert again.returncode == 1
