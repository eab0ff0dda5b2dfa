"""Scenario files (TOML): world, vehicle, drive profile, sensor noise and seed.

:func:`load_scenario` reads and checks a file; every problem raises
:class:`~hw_sim.errors.ScenarioError` naming the dotted key (``drive.knots[3]``,
``world.car_rows[0].count``). Unknown keys are errors too (a typo must not silently
fall back to a default). The format is documented in ``docs/scenarios.md``.
"""

from __future__ import annotations

import math
import tomllib
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from hw_sim.errors import ScenarioError
from hw_sim.vehicle import DriveProfile
from hw_sim.world import Mover, World, car_row
from protocol.vehicle import DEFAULT_PROFILE, VehicleProfileError, load_profile

#: Folder of the shipped scenarios.
SCENARIOS_DIR = Path(__file__).resolve().parent / "scenarios"
#: The default scenario: the paper's trial among parked cars.
DEFAULT_SCENARIO = SCENARIOS_DIR / "paper_trial.toml"
#: Scan rates of the SICK LMS200, Hz.
LMS_SCAN_RATES_HZ = (5.0, 37.5, 75.0)
#: Encoder wheels the simulator knows.
ENCODER_WHEELS = ("rear_left", "rear_right")


@dataclass(frozen=True)
class LaserSpec:
    """Laser model parameters (see docs/scenarios.md, ``[laser]``)."""

    rate_hz: float = 5.0
    beams: int = 361
    angle_min_deg: float = -90.0
    angle_increment_deg: float = 0.5
    max_range_m: float = 50.0
    range_noise_m: float = 0.01
    quantum_m: float = 0.01
    dropout_prob: float = 0.005
    mixed_pixel_prob: float = 0.0
    mixed_pixel_jump_m: float = 0.5

    def bearings_rad(self) -> np.ndarray:
        """(beams,) bearing of each beam in the laser frame, rad."""
        return np.radians(self.angle_min_deg + self.angle_increment_deg * np.arange(self.beams))


@dataclass(frozen=True)
class EncoderSpec:
    """Wheel encoder model (``[encoder]``)."""

    rate_hz: float = 40.0
    speed_noise_mps: float = 0.01
    slip_fraction: float = 0.0
    slip_std: float = 0.0


@dataclass(frozen=True)
class SteeringSpec:
    """Steering LVDT model (``[steering]``)."""

    noise_rad: float = 0.001
    bias_rad: float = 0.0


@dataclass(frozen=True)
class GpsSpec:
    """DGPS ground truth model (``[gps]``)."""

    rate_hz: float = 5.0
    noise_m: float = 0.015
    heading_noise_rad: float = 0.0


@dataclass(frozen=True)
class Scenario:
    """A checked scenario.

    Attributes:
        name, description: from ``[scenario]``.
        seed: RNG seed; a run is a pure function of the scenario (seed included).
        duration_s: simulated time, s.
        profile: vehicle profile name or path (``protocol.vehicle.load_profile``).
        encoder_wheel: ``"rear_left"`` or ``"rear_right"``: moves the simulated encoder
            off the wheel the profile names (``""``, the default: the profile's side).
        start_laser_pose: ``(x_m, y_m, phi_rad)`` of the laser at t = 0.
        drive: speed / steering time series.
        world: objects and movers.
        laser, encoder, steering, gps: sensor models.
        source: file it came from ("" if built in memory).
    """

    name: str
    description: str
    seed: int
    duration_s: float
    profile: str
    encoder_wheel: str
    start_laser_pose: tuple[float, float, float]
    drive: DriveProfile
    world: World
    laser: LaserSpec = field(default_factory=LaserSpec)
    encoder: EncoderSpec = field(default_factory=EncoderSpec)
    steering: SteeringSpec = field(default_factory=SteeringSpec)
    gps: GpsSpec = field(default_factory=GpsSpec)
    source: str = ""


# --------------------------------------------------------------------------- checking


class _Table:
    """A TOML table being read: typed getters that name the key, and unknown-key check."""

    def __init__(self, data: Any, key: str, path: str) -> None:
        if not isinstance(data, dict):
            raise ScenarioError(key or "<root>", f"expected a table, got {type(data).__name__}", path)
        self.data = data
        self.key = key
        self.path = path
        self.used: set[str] = set()

    def _k(self, name: str) -> str:
        return f"{self.key}.{name}" if self.key else name

    def error(self, name: str, msg: str) -> ScenarioError:
        return ScenarioError(self._k(name), msg, self.path)

    def has(self, name: str) -> bool:
        return name in self.data

    def raw(self, name: str, default: Any = ...) -> Any:
        self.used.add(name)
        if name not in self.data:
            if default is ...:
                raise self.error(name, "missing required key")
            return default
        return self.data[name]

    def number(
        self, name: str, default: Any = ..., *, lo: float | None = None, hi: float | None = None,
        lo_open: bool = False,
    ) -> float:
        v = self.raw(name, default)
        if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
            raise self.error(name, f"expected a finite number, got {v!r}")
        if lo is not None and (v < lo or (lo_open and v == lo)):
            raise self.error(name, f"must be {'>' if lo_open else '>='} {lo}, got {v!r}")
        if hi is not None and v > hi:
            raise self.error(name, f"must be <= {hi}, got {v!r}")
        return float(v)

    def integer(self, name: str, default: Any = ..., *, lo: int | None = None) -> int:
        v = self.raw(name, default)
        if isinstance(v, bool) or not isinstance(v, int):
            raise self.error(name, f"expected an integer, got {v!r}")
        if lo is not None and v < lo:
            raise self.error(name, f"must be >= {lo}, got {v!r}")
        return int(v)

    def string(self, name: str, default: Any = ..., *, choices: tuple[str, ...] = ()) -> str:
        v = self.raw(name, default)
        if not isinstance(v, str):
            raise self.error(name, f"expected a string, got {v!r}")
        if choices and v not in choices:
            raise self.error(name, f"must be one of {', '.join(choices)}, got {v!r}")
        return v

    def boolean(self, name: str, default: Any = ...) -> bool:
        v = self.raw(name, default)
        if not isinstance(v, bool):
            raise self.error(name, f"expected true or false, got {v!r}")
        return v

    def points(self, name: str, default: Any = ..., *, cols: int = 2, min_rows: int = 1) -> np.ndarray:
        """A list of numeric rows, each ``cols`` long: returns (n, cols) float64."""
        v = self.raw(name, default)
        if not isinstance(v, list) or len(v) < min_rows:
            raise self.error(name, f"expected a list of at least {min_rows} [{cols} numbers]")
        out = np.zeros((len(v), cols))
        for i, row in enumerate(v):
            if not isinstance(row, list) or len(row) != cols or not all(
                isinstance(x, int | float) and not isinstance(x, bool) and math.isfinite(x)
                for x in row
            ):
                raise ScenarioError(f"{self._k(name)}[{i}]", f"expected {cols} finite numbers, got {row!r}", self.path)
            out[i] = row
        return out

    def vec(self, name: str, n: int, default: Any = ...) -> np.ndarray:
        """A list of exactly ``n`` finite numbers."""
        v = self.raw(name, default)
        if not isinstance(v, list) or len(v) != n or not all(
            isinstance(x, int | float) and not isinstance(x, bool) and math.isfinite(x) for x in v
        ):
            raise self.error(name, f"expected a list of {n} finite numbers, got {v!r}")
        return np.asarray(v, dtype=np.float64)

    def ints(self, name: str, default: Any = ...) -> list[int]:
        v = self.raw(name, default)
        if not isinstance(v, list) or not all(isinstance(x, int) and not isinstance(x, bool) for x in v):
            raise self.error(name, f"expected a list of integers, got {v!r}")
        return list(v)

    def table(self, name: str, *, required: bool = False) -> _Table:
        v = self.raw(name, ... if required else {})
        return _Table(v, self._k(name), self.path)

    def array_of_tables(self, name: str) -> Iterator[_Table]:
        v = self.raw(name, [])
        if not isinstance(v, list):
            raise self.error(name, "expected an array of tables ([[...]])")
        for i, item in enumerate(v):
            yield _Table(item, f"{self._k(name)}[{i}]", self.path)

    def done(self) -> None:
        """Raise for the first key that was never read (an unknown key)."""
        extra = sorted(set(self.data) - self.used)
        if extra:
            raise self.error(extra[0], "unknown key")


def _xy(v: np.ndarray) -> tuple[float, float]:
    return float(v[0]), float(v[1])


def _drive(t: _Table, steer_limit_deg: float) -> DriveProfile:
    """The drive table; ``steer_limit_deg``: the default of ``steer_limit_deg`` (the
    vehicle profile's mechanical limit)."""
    knots = t.points("knots", cols=3, min_rows=2)
    if knots[0, 0] != 0.0:
        raise ScenarioError(f"{t.key}.knots[0]", "the first knot must be at t_s = 0", t.path)
    bad = np.flatnonzero(np.diff(knots[:, 0]) <= 0)
    if len(bad):
        raise ScenarioError(f"{t.key}.knots[{bad[0] + 1}]", "knot times must increase strictly", t.path)
    steer_limit = t.number("steer_limit_deg", steer_limit_deg, lo=0.0, lo_open=True)
    over = np.flatnonzero(np.abs(knots[:, 2]) > steer_limit)
    if len(over):
        raise ScenarioError(
            f"{t.key}.knots[{over[0]}]", f"steering beyond +-{steer_limit} deg", t.path
        )
    t.done()
    return DriveProfile(knots[:, 0].copy(), knots[:, 1].copy(), np.radians(knots[:, 2]))


def _world(t: _Table, rng: np.random.Generator) -> World:
    cars: list[np.ndarray] = []
    for row in t.array_of_tables("car_rows"):
        count = row.integer("count", lo=1)
        gaps = row.ints("gaps", [])
        for i, g in enumerate(gaps):
            if not 0 <= g < count:
                raise ScenarioError(f"{row.key}.gaps[{i}]", f"slot {g} outside 0..{count - 1}", row.path)
        cars.append(car_row(
            _xy(row.vec("origin_xy_m", 2)),
            math.radians(row.number("heading_deg")),
            count,
            row.number("pitch_m", lo=0.0, lo_open=True),
            row.number("car_length_m", 4.5, lo=0.0, lo_open=True),
            row.number("car_width_m", 1.8, lo=0.0, lo_open=True),
            frozenset(gaps),
            math.radians(row.number("angle_offset_deg", 90.0)),
            row.number("jitter_m", 0.0, lo=0.0),
            math.radians(row.number("jitter_deg", 0.0, lo=0.0)),
            rng,
        ))
        row.done()
    for c in t.array_of_tables("cars"):
        xy = c.vec("xy_m", 2)
        cars.append(np.array([[xy[0], xy[1], math.radians(c.number("heading_deg")),
                               c.number("length_m", 4.5, lo=0.0, lo_open=True),
                               c.number("width_m", 1.8, lo=0.0, lo_open=True)]]))
        c.done()
    poles, refl, trees = [], [], []
    for p in t.array_of_tables("poles"):
        xy = p.vec("xy_m", 2)
        poles.append([xy[0], xy[1], p.number("radius_m", 0.05, lo=0.0, lo_open=True)])
        refl.append(p.boolean("reflective", True))
        p.done()
    for p in t.array_of_tables("trees"):
        xy = p.vec("xy_m", 2)
        trees.append([xy[0], xy[1], p.number("radius_m", 0.2, lo=0.0, lo_open=True)])
        p.done()
    lines: list[np.ndarray] = []
    for name in ("walls", "kerbs"):
        for w in t.array_of_tables(name):
            pts = w.points("points_m", min_rows=2)
            lines.extend(np.hstack([pts[:-1], pts[1:]]))
            w.done()
    movers = []
    for name, kind in (("people", "person"), ("passing_cars", "car")):
        for m in t.array_of_tables(name):
            movers.append(Mover(
                kind=kind,
                path_xy=m.points("path_m", min_rows=2),
                speed_mps=m.number("speed_mps", lo=0.0, lo_open=True),
                start_s=m.number("start_s", 0.0),
                loop=m.boolean("loop", False),
                radius_m=m.number("radius_m", 0.3, lo=0.0, lo_open=True) if kind == "person" else 0.3,
                length_m=m.number("length_m", 4.5, lo=0.0, lo_open=True) if kind == "car" else 4.5,
                width_m=m.number("width_m", 1.8, lo=0.0, lo_open=True) if kind == "car" else 1.8,
            ))
            m.done()
    t.done()
    return World(
        cars=np.vstack(cars) if cars else np.zeros((0, 5)),
        poles=np.array(poles).reshape(-1, 3),
        pole_reflective=np.array(refl, dtype=bool),
        trees=np.array(trees).reshape(-1, 3),
        lines=np.array(lines).reshape(-1, 4),
        movers=tuple(movers),
    )


def scenario_from_dict(doc: dict[str, Any], path: str = "", seed: int | None = None) -> Scenario:
    """Build a :class:`Scenario` from a parsed TOML document.

    ``seed`` overrides ``scenario.seed`` for everything, the parking jitter of the world
    included (``dataclasses.replace(scenario, seed=...)`` changes the sensor noise only).

    Raises:
        ScenarioError: naming the first bad, missing or unknown key.
    """
    root = _Table(doc, "", path)
    sc = root.table("scenario", required=True)
    name = sc.string("name")
    description = sc.string("description", "")
    file_seed = sc.integer("seed", lo=0)
    seed = file_seed if seed is None else seed
    duration_s = sc.number("duration_s", lo=0.0, lo_open=True)
    sc.done()

    ve = root.table("vehicle", required=True)
    profile = ve.string("profile", DEFAULT_PROFILE)
    try:
        limit_deg = math.degrees(load_profile(profile).steer_limit_rad)
    except VehicleProfileError as e:
        raise ve.error("profile", str(e)) from e
    wheel = ve.string("encoder_wheel", "")
    if wheel and wheel not in ENCODER_WHEELS:
        raise ve.error("encoder_wheel", f"must be one of {', '.join(ENCODER_WHEELS)}, got {wheel!r}")
    xy = ve.vec("start_laser_xy_m", 2)
    heading = math.radians(ve.number("start_heading_deg"))
    ve.done()

    drive = _drive(root.table("drive", required=True), limit_deg)
    if drive.duration_s < duration_s:
        raise ScenarioError("drive.knots", f"the last knot ({drive.duration_s} s) is before "
                            f"scenario.duration_s ({duration_s} s)", path)
    # The world's random parking jitter has its own stream so sensor noise changes
    # never move a car.
    world = _world(root.table("world", required=True), np.random.default_rng([seed, 1]))

    la = root.table("laser")
    d = LaserSpec()
    rate = la.number("rate_hz", d.rate_hz)
    if rate not in LMS_SCAN_RATES_HZ:
        raise la.error("rate_hz", f"must be one of the LMS200 rates {LMS_SCAN_RATES_HZ}, got {rate}")
    laser = LaserSpec(
        rate_hz=rate,
        beams=la.integer("beams", d.beams, lo=1),
        angle_min_deg=la.number("angle_min_deg", d.angle_min_deg),
        angle_increment_deg=la.number("angle_increment_deg", d.angle_increment_deg, lo=0.0, lo_open=True),
        max_range_m=la.number("max_range_m", d.max_range_m, lo=0.0, lo_open=True, hi=81.82),
        range_noise_m=la.number("range_noise_m", d.range_noise_m, lo=0.0),
        quantum_m=la.number("quantum_m", d.quantum_m, lo=0.0, lo_open=True),
        dropout_prob=la.number("dropout_prob", d.dropout_prob, lo=0.0, hi=1.0),
        mixed_pixel_prob=la.number("mixed_pixel_prob", d.mixed_pixel_prob, lo=0.0, hi=1.0),
        mixed_pixel_jump_m=la.number("mixed_pixel_jump_m", d.mixed_pixel_jump_m, lo=0.0, lo_open=True),
    )
    la.done()
    en = root.table("encoder")
    de = EncoderSpec()
    encoder = EncoderSpec(
        rate_hz=en.number("rate_hz", de.rate_hz, lo=0.0, lo_open=True, hi=1000.0),
        speed_noise_mps=en.number("speed_noise_mps", de.speed_noise_mps, lo=0.0),
        slip_fraction=en.number("slip_fraction", de.slip_fraction, lo=-0.5, hi=0.5),
        slip_std=en.number("slip_std", de.slip_std, lo=0.0),
    )
    en.done()
    st = root.table("steering")
    ds = SteeringSpec()
    steering = SteeringSpec(
        noise_rad=st.number("noise_rad", ds.noise_rad, lo=0.0),
        bias_rad=st.number("bias_rad", ds.bias_rad),
    )
    st.done()
    gp = root.table("gps")
    dg = GpsSpec()
    gps = GpsSpec(
        rate_hz=gp.number("rate_hz", dg.rate_hz, lo=0.0, lo_open=True, hi=100.0),
        noise_m=gp.number("noise_m", dg.noise_m, lo=0.0),
        heading_noise_rad=gp.number("heading_noise_rad", dg.heading_noise_rad, lo=0.0),
    )
    gp.done()
    root.done()
    return Scenario(name, description, seed, duration_s, profile, wheel,
                    (float(xy[0]), float(xy[1]), heading), drive, world,
                    laser, encoder, steering, gps, path)


def load_scenario(path: str | Path | None = None, seed: int | None = None) -> Scenario:
    """Load a scenario file; ``None`` or a bare name loads a shipped scenario.

    ``seed`` overrides the file's seed (world jitter and sensor noise alike).

    ``"paper_trial"`` and ``"figure_eight"`` name files in :data:`SCENARIOS_DIR`.

    Raises:
        ScenarioError: file missing or unreadable, not TOML, or a bad key.
    """
    if path is None:
        p = DEFAULT_SCENARIO
    else:
        p = Path(path)
        if p.suffix != ".toml" and p.parent == Path(".") and (SCENARIOS_DIR / f"{p}.toml").exists():
            p = SCENARIOS_DIR / f"{p}.toml"
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as e:
        raise ScenarioError("<file>", f"cannot read scenario: {e}", str(p)) from e
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ScenarioError("<toml>", f"not valid TOML: {e}", str(p)) from e
    return scenario_from_dict(doc, str(p), seed)
