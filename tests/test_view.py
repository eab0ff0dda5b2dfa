"""``natnav view``: a real WebSocket client speaks the Foxglove protocol to the bridge."""

from __future__ import annotations

import base64
import json
import re
import struct
import threading
import time
from collections.abc import Callable
from contextlib import ExitStack
from pathlib import Path
from typing import Any

import pytest
from websockets.sync.client import connect

from protocol.messages import encode
from protocol.streams import key_for
from services.runtime.certs import write_bundle
from services.runtime.session import open_session
from tests.conftest import StopProcess
from tests.test_record_helpers import (
    decode_protobuf,
    natnav,
    pose,
    scan,
    wait_line,
    yaw_of,
)
from tests.test_security import SECURE, Net

VID = "ute1"
SUBPROTOCOLS = ["foxglove.sdk.v1", "foxglove.websocket.v1"]
#: Binary opcode of a message-data frame (server -> client).
OP_MESSAGE_DATA = 0x01


class Feed:
    """Publishes poses (and scans) at 20 Hz from a listening peer session."""

    def __init__(self, port: int) -> None:
        self.session = open_session(listen=[f"tcp/127.0.0.1:{port}"], mode="peer")
        self.sent = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        while not self._stop.wait(0.05):
            self.session.put(key_for("pose", VID), encode(pose(self.sent)))
            if self.sent % 4 == 0:
                self.session.put(key_for("scan", VID), encode(scan(self.sent)))
            self.sent += 1

    def __enter__(self) -> Feed:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join(5.0)
        self.session.close()


def _recv_json_until(ws: Any, want: Callable[[dict[str, Any]], bool], timeout_s: float) -> dict[str, Any]:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        frame = ws.recv(timeout=max(0.01, deadline - time.monotonic()))
        if isinstance(frame, str):
            obj = json.loads(frame)
            if want(obj):
                return obj
    raise AssertionError("expected JSON message did not arrive")


def test_websocket_client_subscribes_and_decodes_a_pose(
    free_port: Callable[[], int], stop_process: StopProcess
) -> None:
    zport = free_port()
    with Feed(zport) as feed:
        proc = natnav(["view", "--port", "0", "--connect", f"tcp/127.0.0.1:{zport}"])
        try:
            line = wait_line(proc, "WebSocket server on")
            m = re.search(r"ws://127\.0\.0\.1:(\d+)", line)
            assert m, line
            url = f"ws://127.0.0.1:{m.group(1)}"
            with connect(url, subprotocols=SUBPROTOCOLS, open_timeout=10) as ws:  # type: ignore[arg-type]
                assert ws.subprotocol in SUBPROTOCOLS
                info = _recv_json_until(ws, lambda o: o.get("op") == "serverInfo", 10)
                assert "natnav" in info["name"]
                # Channels are advertised once their first message arrives.
                channels: dict[str, dict[str, Any]] = {}

                def has_pose(o: dict[str, Any]) -> bool:
                    if o.get("op") == "advertise":
                        channels.update({c["topic"]: c for c in o["channels"]})
                    return "/pose" in channels

                _recv_json_until(ws, has_pose, 20)
                chan = channels["/pose"]
                assert chan["encoding"] == "protobuf"
                assert chan["schemaName"] == "foxglove.PoseInFrame"
                ws.send(json.dumps({"op": "subscribe",
                                    "subscriptions": [{"id": 7, "channelId": chan["id"]}]}))
                deadline = time.monotonic() + 20
                decoded = None
                while decoded is None and time.monotonic() < deadline:
                    frame = ws.recv(timeout=10)
                    if isinstance(frame, bytes) and frame[0] == OP_MESSAGE_DATA:
                        sub_id, log_time_ns = struct.unpack_from("<IQ", frame, 1)
                        assert sub_id == 7 and log_time_ns > 0
                        decoded = decode_protobuf(chan["schemaName"],
                                                  base64.b64decode(chan["schema"]), frame[13:])
                assert decoded is not None, "no pose message data frame"
        finally:
            stopped = stop_process(proc)
        sent = feed.sent
    assert stopped.returncode == 0, stopped.stderr
    assert "forwarded" in stopped.stdout
    assert decoded.frame_id == "world"
    # It is one of the poses the feed published: recover its seq from x, then check y, yaw.
    seq = round((decoded.pose.position.x - 10.0) / 0.1)
    assert 0 <= seq < sent
    expected = pose(seq)
    assert decoded.pose.position.y == pytest.approx(expected.y_m)
    assert yaw_of(decoded.pose.orientation) == pytest.approx(expected.phi_rad)


def test_view_off_vehicle_through_the_secure_router_sees_only_what_it_may(
    tmp_path: Path, free_port: Callable[[], int], stop_process: StopProcess
) -> None:
    """natnav view as an operator: poses come through TLS, scans are not given to it."""
    certs = tmp_path / "certs"
    write_bundle(certs)
    with ExitStack() as stack:
        net = Net(certs, free_port(), free_port(), stack)
        vehicle = net.loopback_service()
        text = (SECURE / "operator.json5").read_text()
        text = text.replace("/etc/natnav/certs", str(certs))
        text = text.replace("tls/localhost:7448", f"tls/127.0.0.1:{net.tls_port}")
        cfg = tmp_path / "operator.json5"
        cfg.write_text(text)
        proc = natnav(["view", "--port", "0", "--zenoh-config", str(cfg)])
        stop_feed = threading.Event()

        def feed() -> None:
            i = 0
            while not stop_feed.wait(0.05):
                vehicle.put(key_for("pose", VID), encode(pose(i)))
                vehicle.put(key_for("scan", VID), encode(scan(i)))
                i += 1

        thread = threading.Thread(target=feed, daemon=True)
        thread.start()
        try:
            line = wait_line(proc, "WebSocket server on")
            m = re.search(r"ws://127\.0\.0\.1:(\d+)", line)
            assert m, line
            channels: dict[str, dict[str, Any]] = {}

            def note(o: dict[str, Any]) -> bool:
                if o.get("op") == "advertise":
                    channels.update({c["topic"]: c for c in o["channels"]})
                return "/pose" in channels and "/scan" in channels

            frames: dict[int, int] = {1: 0, 2: 0}
            with connect(f"ws://127.0.0.1:{m.group(1)}", subprotocols=SUBPROTOCOLS,  # type: ignore[arg-type]
                         open_timeout=10) as ws:
                _recv_json_until(ws, note, 20)
                ws.send(json.dumps({"op": "subscribe", "subscriptions": [
                    {"id": 1, "channelId": channels["/pose"]["id"]},
                    {"id": 2, "channelId": channels["/scan"]["id"]}]}))
                # Scans flow on the vehicle at the pose rate: 2 s shows whether any come.
                end = time.monotonic() + 2.0
                while time.monotonic() < end:
                    try:
                        frame = ws.recv(timeout=0.2)
                    except TimeoutError:
                        continue
                    if isinstance(frame, bytes) and frame[0] == OP_MESSAGE_DATA:
                        sub_id = struct.unpack_from("<I", frame, 1)[0]
                        frames[sub_id] += 1
        finally:
            stop_feed.set()
            thread.join(5.0)
            stopped = stop_process(proc)
    assert stopped.returncode == 0, stopped.stderr
    assert frames[1] > 5  # poses come through TLS and the ACL
    assert frames[2] == 0  # the ACL gives an off-vehicle client no sensor data
