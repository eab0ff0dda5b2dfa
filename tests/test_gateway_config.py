"""The gateway's config: the commented example file sets every key to its default."""

from __future__ import annotations

import tomllib

import pytest

from protocol.paths import DEPLOY_DIR
from services.gateway.app import DEFAULTS, GatewayConfigError, check_config, hw_timestamps_for
from services.runtime.config import flatten, load_config

EXAMPLE = DEPLOY_DIR / "gateway.example.toml"


def test_example_file_names_every_key_with_its_default() -> None:
    doc = tomllib.loads(EXAMPLE.read_text(encoding="utf-8"))
    in_file = flatten(doc["gateway"])
    assert in_file == flatten(DEFAULTS)
    cfg = load_config("gateway", DEFAULTS, ["--config", str(EXAMPLE)], environ={})
    assert all(cfg.source(k).startswith("file") for k in flatten(DEFAULTS))
    check_config(cfg)


def test_environment_and_set_override_file() -> None:
    cfg = load_config(
        "gateway", DEFAULTS,
        ["--config", str(EXAMPLE), "--set", "laser.transport=udp"],
        environ={"NATNAV_GATEWAY_CAN__CHANNEL": "vcan0"},
    )
    assert cfg["can.channel"] == "vcan0" and cfg["laser.transport"] == "udp"


@pytest.mark.parametrize("bad", [
    {"can.timestamps": "gps"},
    {"laser.transport": "tcp"},
    {"can.enabled": False, "laser.enabled": False},
    {"reconnect.initial_s": 0.0},
])
def test_bad_values_are_rejected(bad: dict[str, object]) -> None:
    cfg = dict(load_config("gateway", DEFAULTS, [], environ={}))
    cfg.update(bad)
    with pytest.raises(GatewayConfigError):
        check_config(cfg)


def test_timestamp_sources() -> None:
    assert hw_timestamps_for("socketcan", "auto")
    assert not hw_timestamps_for("slcan", "auto")
    assert not hw_timestamps_for("virtual", "auto")
    assert hw_timestamps_for("slcan", "interface")
    assert not hw_timestamps_for("socketcan", "host")
