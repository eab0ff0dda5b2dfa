"""Layered config: defaults < file < environment < command line, and its errors."""

from __future__ import annotations

from pathlib import Path

import pytest

from services.runtime.config import (
    ConfigError,
    env_name,
    flatten,
    load_config,
    parse_value,
    resolve_zenoh_config,
)

DEFAULTS = {"rate_hz": 5.0, "count": 3, "label": "a", "enabled": False, "ids": [1], "can": {"bitrate": 500000}}


def _write(tmp_path: Path, text: str) -> str:
    p = tmp_path / "svc.toml"
    p.write_text(text)
    return str(p)


def test_defaults_only() -> None:
    c = load_config("svc", DEFAULTS, [], environ={})
    assert c["rate_hz"] == 5.0 and c["count"] == 3 and c["can.bitrate"] == 500000
    assert c.vehicle_id == "ute1"
    assert c.get_list("connect") == []
    assert c.node_name == "svc"
    assert c.source("count") == "default"


def test_each_layer_wins_over_the_previous(tmp_path: Path) -> None:
    path = _write(tmp_path, """
[common]
vehicle_id = "ute7"
health_period_s = 2
[svc]
rate_hz = 10
count = 4
label = "file"
[svc.can]
bitrate = 250000
""")
    env = {"NATNAV_SVC_COUNT": "5", "NATNAV_SVC_LABEL": "env", "NATNAV_VEHICLE_ID": "ute8",
           "NATNAV_SVC_CAN__BITRATE": "125000"}
    c = load_config("svc", DEFAULTS, ["--config", path, "--set", "label=\"cli\"",
                                      "--set", "enabled=true"], environ=env)
    assert c["rate_hz"] == 10.0 and isinstance(c["rate_hz"], float)  # file (int widened)
    assert c["health_period_s"] == 2.0  # [common] from file
    assert c["count"] == 5  # env over file
    assert c["can.bitrate"] == 125000  # env, nested key
    assert c["vehicle_id"] == "ute8"  # generic env over file [common]
    assert c["label"] == "cli"  # --set over env
    assert c["enabled"] is True
    assert c.source("label") == "--set"
    assert c.source("count") == "env NATNAV_SVC_COUNT"
    assert c.source("rate_hz").startswith("file ")


def test_service_env_beats_generic_env_and_flags_beat_env() -> None:
    env = {"NATNAV_VEHICLE_ID": "a", "NATNAV_SVC_VEHICLE_ID": "b",
           "NATNAV_CONNECT": "tcp/127.0.0.1:1,tcp/127.0.0.1:2"}
    c = load_config("svc", DEFAULTS, [], environ=env)
    assert c.vehicle_id == "b"
    assert c.get_list("connect") == ["tcp/127.0.0.1:1", "tcp/127.0.0.1:2"]
    c = load_config("svc", DEFAULTS, ["--vehicle-id", "c", "--connect", "tcp/127.0.0.1:3",
                                      "--name", "svc2"], environ=env)
    assert c.vehicle_id == "c"
    assert c.get_list("connect") == ["tcp/127.0.0.1:3"]
    assert c.node_name == "svc2"


def test_unknown_keys_are_errors_naming_the_key(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="'nope'"):
        load_config("svc", DEFAULTS, ["--set", "nope=1"], environ={})
    with pytest.raises(ConfigError, match="NATNAV_SVC_NOPE"):
        load_config("svc", DEFAULTS, [], environ={"NATNAV_SVC_NOPE": "1"})
    path = _write(tmp_path, "[svc]\nbogus = 1\n")
    with pytest.raises(ConfigError, match="'bogus'"):
        load_config("svc", DEFAULTS, ["--config", path], environ={})


def test_type_errors_name_key_and_origin(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match=r"count: expected int.*--set"):
        load_config("svc", DEFAULTS, ["--set", "count=1.5"], environ={})
    with pytest.raises(ConfigError, match=r"enabled.*env NATNAV_SVC_ENABLED"):
        load_config("svc", DEFAULTS, [], environ={"NATNAV_SVC_ENABLED": "maybe"})
    with pytest.raises(ConfigError, match=r"ids\[1\]"):
        load_config("svc", DEFAULTS, ["--set", "ids=[1, \"x\"]"], environ={})
    path = _write(tmp_path, "[svc]\nrate_hz = \"fast\"\n")
    with pytest.raises(ConfigError, match="rate_hz"):
        load_config("svc", DEFAULTS, ["--config", path], environ={})
    with pytest.raises(ConfigError, match="KEY=VALUE"):
        load_config("svc", DEFAULTS, ["--set", "count"], environ={})
    with pytest.raises(ConfigError, match="unrecognized"):
        load_config("svc", DEFAULTS, ["--frobnicate"], environ={})


def test_bad_or_missing_file(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="cannot read"):
        load_config("svc", DEFAULTS, ["--config", str(tmp_path / "missing.toml")], environ={})
    path = _write(tmp_path, "[svc\n")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_config("svc", DEFAULTS, ["--config", path], environ={})
    # NATNAV_CONFIG names the file when --config is absent
    ok = _write(tmp_path, "[svc]\ncount = 9\n")
    assert load_config("svc", DEFAULTS, [], environ={"NATNAV_CONFIG": ok})["count"] == 9


def test_config_is_read_only() -> None:
    c = load_config("svc", DEFAULTS, [], environ={})
    with pytest.raises(TypeError):
        c["count"] = 4  # type: ignore[index]
    lst = c.get_list("ids")
    lst.append(2)
    assert c["ids"] == [1]


def test_helpers() -> None:
    assert flatten({"a": {"b": {"c": 1}}, "d": 2}) == {"a.b.c": 1, "d": 2}
    assert env_name("map-service", "can.bitrate") == "NATNAV_MAP_SERVICE_CAN__BITRATE"
    assert parse_value("tcp/127.0.0.1:7447", "", "k", "x") == "tcp/127.0.0.1:7447"
    assert parse_value("\"quoted\"", "", "k", "x") == "quoted"
    assert parse_value("0.25", 1.0, "k", "x") == 0.25
    assert parse_value("tcp/a:1", [], "k", "x") == ["tcp/a:1"]
    assert parse_value("123", "", "k", "x") == "123"  # a string key takes the text
    assert parse_value("true", "", "k", "x") == "true"
    assert resolve_zenoh_config("client").name == "client.json5"
    assert resolve_zenoh_config("deploy/zenoh/peer.json5").is_file()
    with pytest.raises(ConfigError, match="no file"):
        resolve_zenoh_config("no-such-config")
