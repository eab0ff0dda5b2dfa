"""Which router configs are insecure, and the loud lab-bench profile."""

from __future__ import annotations

from protocol.paths import INSTALL_ROOT
from services.runtime.certs import config_warnings, security_warnings
from services.runtime.profile import load_profile

SECURE = INSTALL_ROOT / "deploy" / "zenoh" / "secure"


def test_security_warnings_rules() -> None:
    assert security_warnings(["tls/0.0.0.0:7448", "tcp/127.0.0.1:7447"],
                             access_control=True, mtls=True) == []
    # Loopback only: nothing is exposed, whatever the rest says.
    assert security_warnings(["tcp/127.0.0.1:7447", "tcp/localhost:1", "tcp/[::1]:2"],
                             access_control=False, mtls=False) == []
    plain = security_warnings(["tcp/0.0.0.0:7447"], access_control=True, mtls=True)
    assert len(plain) == 1 and "plain tcp" in plain[0]
    no_mtls = security_warnings(["tls/10.0.0.5:7448#iface=eth0"], access_control=True,
                                mtls=False)
    assert len(no_mtls) == 1 and "client certificates" in no_mtls[0]
    no_acl = security_warnings(["tls/[fe80::1]:7448"], access_control=False, mtls=True)
    assert len(no_acl) == 1 and "access_control is off" in no_acl[0]


def test_deployed_router_configs() -> None:
    assert config_warnings(SECURE / "router.json5") == []
    insecure = config_warnings(SECURE / "INSECURE-lab-router.json5")
    assert any("plain tcp" in w for w in insecure)
    assert any("access_control is off" in w for w in insecure)
    # The hub config is loopback-only: fine as it is, not once opened to the network.
    hub = INSTALL_ROOT / "deploy" / "zenoh" / "router.json5"
    assert config_warnings(hub) == []
    assert config_warnings(hub, ["tcp/0.0.0.0:7447"]) != []


def test_insecure_profile_says_so_and_uses_the_insecure_router() -> None:
    path = INSTALL_ROOT / "deploy" / "profiles" / "vehicle-insecure.toml"
    text = path.read_text()
    assert text.count("INSECURE") >= 3 and "NEVER ON A VEHICLE" in text
    profile = load_profile(path)
    assert profile.description.startswith("INSECURE")
    assert not profile.router
    router = profile.service("router")
    config = router.argv[router.argv.index("--config") + 1]
    assert config_warnings(INSTALL_ROOT / config) != []
    assert [s.name for s in profile.services] == [
        "router", "gateway", "extractor", "mapper", "localizer"]


def test_default_vehicle_profile_runs_the_secure_router_first() -> None:
    profile = load_profile(INSTALL_ROOT / "deploy" / "profiles" / "vehicle.toml")
    assert not profile.router  # no plain hub router added by the launcher
    assert profile.services[0].name == "router"
    router = profile.service("router")
    config = router.argv[router.argv.index("--config") + 1]
    assert config == "deploy/zenoh/secure/router.json5"
    assert config_warnings(INSTALL_ROOT / config) == []
    assert {s.name for s in profile.services} == {
        "router", "gateway", "extractor", "mapper", "localizer"}
