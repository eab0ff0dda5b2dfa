"""Parameters declared once: the schema mechanism, the generated docs, the CLI shape and
the one error root."""

from __future__ import annotations

import math
import subprocess
import sys
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Literal

import pytest

from protocol.errors import (
    BadFileError,
    BadValueError,
    ConfigError,
    DataError,
    NatnavError,
    ProtocolError,
    UnknownKeyError,
    UsageError,
)
from services import paramdocs
from services.cli import main as natnav
from services.localizer.core import Localizer
from services.localizer.types import LocalizerConfig
from services.runtime.config import load_config
from services.runtime.params import (
    DEG,
    build,
    defaults,
    derived,
    example_toml,
    help_text,
    markdown_table,
    nested,
    param,
    specs,
)

REPO = Path(__file__).resolve().parent.parent


@dataclass(frozen=True)
class _Inner:
    rate_hz: float = param(5.0, "Hz", "how often", gt=0.0)
    mode: Literal["a", "b"] = param("a", "", "which mode")


@dataclass(frozen=True)
class _Schema:
    name: str = param("x", "", "a name")
    steer_rad: float = param(math.radians(10.0), "rad", "an angle", key="steer_deg",
                             shown=DEG, ge=0.0)
    pose: tuple[float, float] = param((1.0, 2.0), "m", "a point")
    ids: list[int] = param([1, 2], "", "some ids")
    inner: _Inner = nested(_Inner, "inner.")
    flat: _Inner = nested(_Inner, "flat_")
    geometry: str = derived("set by the node", default="g")


def test_specs_flatten_prefix_and_show_config_units() -> None:
    d = defaults(_Schema)
    assert d == {"name": "x", "steer_deg": 10.0, "pose": [1.0, 2.0], "ids": [1, 2],
                 "inner.rate_hz": 5.0, "inner.mode": "a", "flat_rate_hz": 5.0,
                 "flat_mode": "a"}
    by_key = {s.key: s for s in specs(_Schema)}
    assert by_key["steer_deg"].unit == "deg" and by_key["inner.mode"].choices == ("a", "b")
    assert by_key["inner.rate_hz"].bounds_text() == "> 0.0"
    d["ids"].append(3)
    assert defaults(_Schema)["ids"] == [1, 2]  # fresh lists


def test_build_converts_and_checks_every_value() -> None:
    p = build(_Schema, {"steer_deg": 90, "pose": [3, 4], "inner.mode": "b", "flat_rate_hz": 2})
    assert p.steer_rad == pytest.approx(math.pi / 2) and p.pose == (3.0, 4.0)
    assert p.inner.mode == "b" and p.flat.rate_hz == 2.0 and p.geometry == "g"
    assert build(_Schema, {}) == _Schema()
    with pytest.raises(BadValueError, match=r"inner\.mode: \"c\" is not one of \"a\", \"b\" \(--set\)"):
        build(_Schema, {"inner.mode": "c"}, sources={"inner.mode": "--set"})
    with pytest.raises(BadValueError, match=r"flat_rate_hz: 0\.0 is out of range, must be > 0\.0"):
        build(_Schema, {"flat_rate_hz": 0.0})
    with pytest.raises(BadValueError, match=r"steer_deg: expected float, got str"):
        build(_Schema, {"steer_deg": "left"})
    with pytest.raises(BadValueError, match="pose: expected 2 values, got 3"):
        build(_Schema, {"pose": [1, 2, 3]})


def test_every_field_needs_a_declaration() -> None:
    @dataclass(frozen=True)
    class Bare:
        rate_hz: float = 1.0

    with pytest.raises(TypeError, match="Bare.rate_hz: declare it with param"):
        specs(Bare)

    @dataclass(frozen=True)
    class Bad:
        x: int = field(default=1)

    with pytest.raises(TypeError):
        specs(Bad)


def test_help_tables_and_example_name_every_key() -> None:
    text, table, toml = help_text(_Schema), markdown_table(_Schema), example_toml(_Schema, "svc")
    for s in specs(_Schema):
        assert f"  {s.key} = " in text
        assert f"| `{s.key}` |" in table
    assert "[svc.inner]" in toml and "rate_hz = 5.0" in toml and "steer_deg = 10.0" in toml


@pytest.mark.parametrize("name", sorted(paramdocs.SCHEMAS))
def test_every_registered_schema_declares_every_field(name: str) -> None:
    keys = specs(paramdocs.schema(name))
    assert keys and all(s.doc for s in keys)


def test_docs_and_example_config_are_generated_from_the_dataclasses() -> None:
    assert paramdocs.stale() == [], "run: .venv/bin/python -m services.paramdocs"
    shown = {name for d in paramdocs.DOCS
             for name in paramdocs.blocks((REPO / d).read_text(encoding="utf-8"))}
    assert shown == set(paramdocs.SCHEMAS)


def test_drift_is_detected(tmp_path: Path) -> None:
    for rel in (*paramdocs.DOCS, *paramdocs.EXAMPLES):
        (tmp_path / rel).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / rel).write_text((REPO / rel).read_text(encoding="utf-8"), encoding="utf-8")
    doc = tmp_path / "docs/localizer.md"
    doc.write_text(doc.read_text(encoding="utf-8").replace("| `range_std_m` | `0.07` |",
                                                           "| `range_std_m` | `0.1` |"))
    assert paramdocs.stale(tmp_path) == [doc]


def test_the_plain_localizer_is_the_deployed_filter() -> None:
    """A plain ``Localizer()`` runs what ``natnav localizer`` runs with no config."""
    from services.localizer.node import localizer_config

    svc = localizer_config(load_config("localizer", paramdocs.schema("localizer"), [],
                                       environ={}))
    core = Localizer().config
    for f in fields(LocalizerConfig):
        if f.name == "start_trusted":
            # the one deliberate difference: a service's configured start pose is not
            # known unless initial_pose_known (it starts lost and relocalizes); an
            # in-process caller hands the pose it knows
            assert svc.start_trusted is False and core.start_trusted is True
            continue
        assert getattr(svc, f.name) == pytest.approx(getattr(core, f.name)), f.name
    assert core.observation_noise.range_std_m == 0.07 and core.reorder_window_s == 0.0


def test_the_localizer_exposes_every_core_parameter() -> None:
    keys = {s.path[-1] for s in specs(paramdocs.schema("localizer"))}
    # start_trusted is the node's initial_pose_known
    core = {f.name for f in fields(LocalizerConfig)} - {"geometry", "process_noise",
                                                        "observation_noise", "gap_noise",
                                                        "start_trusted", "map_aided"}
    core |= {f.name for f in fields(LocalizerConfig().process_noise)}
    core |= {f.name for f in fields(LocalizerConfig().observation_noise)}
    core |= {f.name for f in fields(LocalizerConfig().gap_noise)}
    core |= {f.name for f in fields(LocalizerConfig().map_aided)}
    assert core <= keys and "initial_pose_known" in keys


def test_one_error_root() -> None:
    from hw_sim.errors import DatasetError, HwSimError, ScenarioError
    from navdata.acfr import AcfrDataError
    from protocol.can.dbc import DbcError
    from protocol.vehicle import VehicleProfileError
    from services.extractor.errors import ExtractorError
    from services.gateway.app import GatewayConfigError
    from services.hil.initramfs import HilSetupError
    from services.runtime.profile import ProfileError
    from services.runtime.session import SessionError

    for cls in (ConfigError, DataError, ProtocolError, SessionError, ExtractorError,
                HwSimError, HilSetupError, AcfrDataError, DatasetError):
        assert issubclass(cls, NatnavError), cls
    for cls in (UnknownKeyError, BadValueError, BadFileError, UsageError, VehicleProfileError,
                DbcError, ProfileError, ScenarioError, GatewayConfigError):
        assert issubclass(cls, ConfigError) and issubclass(cls, ValueError), cls
    e = ScenarioError("world.cars", "bad", "x.toml")
    assert (e.key, e.where, str(e)) == ("world.cars", "x.toml", "world.cars: bad (x.toml)")


#: Every command that takes the layered config: its schema name and the arguments it
#: requires besides.
SERVICES = {"gateway": ("gateway", []), "extractor": ("extractor", []),
            "localizer": ("localizer", []), "mapper": ("mapper", []),
            "heartbeat": ("heartbeat", []), "record": ("recorder", ["-o", "unused.mcap"]),
            "replay": ("replay", ["unused.mcap"]), "view": ("view", [])}


@pytest.mark.parametrize("service", sorted(SERVICES))
@pytest.mark.parametrize("args, message", [
    (["--set", "bogus_key=1"], "unknown {svc} config key 'bogus_key'"),
    (["--set", "health_period_s=\"fast\""], "health_period_s: expected float, got str"),
    (["--config", "/nonexistent/natnav.toml"], "cannot read config file /nonexistent/natnav.toml"),
    (["--frobnicate"], "unrecognized arguments: --frobnicate"),
])
def test_bad_input_is_one_line_and_status_2(service: str, args: list[str], message: str,
                                            capsys: pytest.CaptureFixture[str],
                                            monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("NATNAV_CONFIG", raising=False)
    schema, required = SERVICES[service]
    assert natnav([service, *required, *args]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith(f"natnav {service}: ")
    assert message.format(svc=schema) in err


@pytest.mark.parametrize("service, bad", [
    ("gateway", "can.timestamps=\"gps\""),
    ("extractor", "sigma_min=0.5"),  # > sigma_tr: the dataclass's own check
    ("localizer", "gate_probability=1.5"),
    ("mapper", "watch_period_s=0"),
    ("record", "compression=\"gzip\""),
    ("view", "port=70000"),
])
def test_bad_values_are_caught_before_the_network(service: str, bad: str,
                                                  capsys: pytest.CaptureFixture[str]) -> None:
    assert natnav([service, *SERVICES[service][1], "--set", bad]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"natnav {service}: ") and err.count("\n") == 1
    assert "(--set" in err or "from --set" in err


@pytest.mark.parametrize("service", sorted(SERVICES))
def test_help_and_print_config_come_from_the_schema(service: str,
                                                    capsys: pytest.CaptureFixture[str]) -> None:
    assert natnav([service, "--help"]) == 0
    text = capsys.readouterr().out
    name, required = SERVICES[service]
    schema = paramdocs.schema(name)
    for s in (*specs(schema), *specs(paramdocs.schema("common"))):
        assert f"  {s.key} = " in text, s.key
    assert natnav([service, *required, "--print-config", "--set", "health_period_s=2"]) == 0
    out = capsys.readouterr().out.splitlines()
    assert "health_period_s = 2.0  # --set" in out
    assert len(out) == len(defaults(schema)) + len(defaults(paramdocs.schema("common")))


def test_a_service_subprocess_says_one_line() -> None:
    proc = subprocess.run([sys.executable, "-m", "services.cli", "localizer", "--set",
                           "range_std=0.1"], capture_output=True, text=True, timeout=60,
                          cwd=REPO)
    assert proc.returncode == 2
    assert proc.stderr == ("natnav localizer: unknown localizer config key 'range_std', "
                           "did you mean 'range_std_m'? (--set)\n")


@pytest.mark.parametrize("profile_name", sorted(p.stem for p in (REPO / "deploy/profiles").glob("*.toml")))
def test_profiles_set_only_what_differs_from_the_defaults(profile_name: str) -> None:
    """A deploy profile sets only what differs per deployment: an override equal to the
    service's default is a default nobody should need to repeat (or a wrong default)."""
    from services.runtime.profile import load_profile

    common = defaults(paramdocs.schema("common"))
    for spec in load_profile(profile_name).services:
        if not spec.natnav or spec.argv[0] not in SERVICES:
            continue
        own = defaults(paramdocs.schema(SERVICES[spec.argv[0]][0]))
        for key, value in spec.overrides.items():
            default = {**common, **own}[key]
            same = value == default or (isinstance(default, float) and value == pytest.approx(default))
            assert not same, f"{profile_name}: {spec.name}.{key} = {value!r} is the default"


@pytest.mark.parametrize("argv", [
    ["demo"], ["launch", "test"], ["status"], ["echo", "pose"], ["router"], ["map", "info", "m"],
    ["css-plot", "--scan", "1"], ["eval", "acfr"], ["sim"], ["hil"], ["record", "-o", "x"],
    ["replay", "x"], ["report", "x", "-o", "y"], ["view"], ["certs", "-o", "x"],
    *[[s] for s in SERVICES if s not in ("record", "replay", "view")],
])
def test_every_command_says_a_bad_argument_in_one_line(argv: list[str],
                                                       capsys: pytest.CaptureFixture[str]) -> None:
    assert natnav([*argv, "--frobnicate"]) == 2
    err = capsys.readouterr().err
    assert err == (f"natnav {argv[0]}: unrecognized arguments: --frobnicate "
                   f"(see natnav {argv[0]} --help)\n")


def test_eval_takes_the_localizer_keys_and_checks_them_before_reading_data(
        capsys: pytest.CaptureFixture[str]) -> None:
    assert natnav(["eval", "acfr", "--quiet", "--set", "range_std=0.1"]) == 2
    assert capsys.readouterr().err == ("natnav eval: unknown localizer config key 'range_std', "
                                       "did you mean 'range_std_m'? (--set)\n")
    assert natnav(["eval", "acfr", "--quiet", "--data", "/nonexistent"]) == 2
    assert capsys.readouterr().err == "natnav eval: no such dataset folder (/nonexistent)\n"
    from services.evaluation.cli import _parser, localizer_config

    args = _parser().parse_args(["acfr", "--set", "late_tolerance_s=0", "--range-std", "0.05"])
    cfg = localizer_config(args, "simple", LocalizerConfig().geometry)
    assert cfg.late_tolerance_s == 0.0 and cfg.observation_noise.range_std_m == 0.05
    assert cfg.lost_match_ratio == 0.1 and cfg.gate_probability == LocalizerConfig().gate_probability


def test_the_demo_checks_its_service_sets_before_starting(
        capsys: pytest.CaptureFixture[str]) -> None:
    assert natnav(["demo", "--set", "gateway.bogus=1"]) == 2
    assert capsys.readouterr().err == ("natnav demo: unknown gateway config key 'bogus'; "
                                       "'natnav gateway --help' lists them (--set)\n")
    assert natnav(["demo", "--localizer-set", "range_std_m=x"]) == 2
    assert "range_std_m: cannot parse 'x' as float (--localizer-set)" in capsys.readouterr().err
    from services.demo.cli import _service_sets

    got = _service_sets(["extractor.persist_k=1", "localizer.health_period_s=2"])
    assert got == {"extractor": {"persist_k": 1}, "localizer": {"health_period_s": 2.0}}
