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
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from hw_sim.errors import ScenarioError
from hw_sim.vehicle import DriveProfile
from hw_sim.world import Mover, World, WorldChanges, apply_changes, car_row_bays
from protocol.vehicle import DEFAULT_PROFILE, VehicleProfileError, load_profile

#: Folder of the shipped scenarios.
SCENARIOS_DIR = Path(__file__).resolve().parent / "scenarios"
#: Folder of the shipped sensor blocks (``[scenario] sensors = "<name>"``).
SENSORS_DIR = Path(__file__).resolve().parent / "sensors"
#: The default scenario: the paper's trial among parked cars.
DEFAULT_SCENARIO = SCENARIOS_DIR / "paper_trial.toml"
#: Scan rates of the SICK LMS200, Hz: 75 Hz at 1 deg, 37.5 Hz at 0.5 deg (two interlaced
#: sweeps), 18.75 Hz at 0.25 deg (four), and 5 Hz (the ACFR ute's, limited by its serial
#: line, at any resolution).
LMS_SCAN_RATES_HZ = (5.0, 18.75, 37.5, 75.0)
#: Fastest scan rate of each LMS200 angular resolution (deg -> Hz).
LMS_MAX_RATE_HZ = {1.0: 75.0, 0.5: 37.5, 0.25: 18.75}
#: Fields of view of the LMS200 (deg) and the resolutions each allows.
LMS_FIELDS_DEG = {180.0: (1.0, 0.5), 100.0: (1.0, 0.5, 0.25)}
#: Phases of a scenario: the mapping run sees the world as built, the localization run
#: the changes of ``[world.changes]``.
PHASES = ("mapping", "localization")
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
    """Wheel encoder model (``[encoder]``).

    Measured travel per sample = true travel * (1 + scale_error) * (1 - slip) + white
    noise, with slip = slip_fraction + a Gauss-Markov process of std ``slip_std`` and
    correlation time ``slip_tau_s`` (0: independent per sample).
    """

    rate_hz: float = 40.0
    speed_noise_mps: float = 0.01
    slip_fraction: float = 0.0
    slip_std: float = 0.0
    slip_tau_s: float = 0.0
    scale_error: float = 0.0


@dataclass(frozen=True)
class SteeringSpec:
    """Steering LVDT model (``[steering]``).

    The angle the LVDT reports (decoded with the profile's calibration) for a true angle
    g is ``bias + (1 + gain_error) g + quadratic g^2 + cubic g^3 + drift + noise``:
    drift is a Gauss-Markov process (``drift_std_rad``, ``drift_tau_s``), noise is white.
    """

    noise_rad: float = 0.001
    bias_rad: float = 0.0
    gain_error: float = 0.0
    quadratic_per_rad: float = 0.0
    cubic_per_rad2: float = 0.0
    drift_std_rad: float = 0.0
    drift_tau_s: float = 1.0

    def reading_rad(self, steer_rad: np.ndarray) -> np.ndarray:
        """(M,) noise-free reading for true angles ``steer_rad`` (M,), rad."""
        g = np.asarray(steer_rad, dtype=np.float64)
        return (self.bias_rad + (1.0 + self.gain_error) * g + self.quadratic_per_rad * g**2
                + self.cubic_per_rad2 * g**3)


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
        changes: what ``[world.changes]`` says differs in the localization run.
        changed_world: the world of the localization run (None without changes).
        corner_exists: (4 Nc,) bool per corner of ``world``: still there in
            ``changed_world`` (None without changes).
        phase: ``mapping`` (the world as built) or ``localization`` (the changed one).
        initial_error: ``(dx_m, dy_m, dphi_rad)`` of the start pose a localizer is given
            from the true one; initial_std: ``(std_xy_m, std_phi_rad)`` it is told, or
            None (its default).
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
    changes: WorldChanges | None = None
    changed_world: World | None = None
    corner_exists: np.ndarray | None = None
    phase: str = "mapping"
    initial_error: tuple[float, float, float] = (0.0, 0.0, 0.0)
    initial_std: tuple[float, float] | None = None

    def initial_estimate(self) -> tuple[tuple[float, float, float], tuple[float, float, float] | None]:
        """The start pose a localizer is given (the true laser start plus
        ``[vehicle] initial_error_*``) and its variances ``(var_x, var_y, var_phi)``
        from ``initial_std_*`` (None: the localizer's own default)."""
        x, y, phi = self.start_laser_pose
        dx, dy, dphi = self.initial_error
        pose = (x + dx, y + dy, phi + dphi)
        if self.initial_std is None:
            return pose, None
        sxy, sphi = self.initial_std
        return pose, (sxy * sxy, sxy * sxy, sphi * sphi)

    @property
    def active_world(self) -> World:
        """The world of this run: the changed one in the localization phase."""
        if self.phase == "localization" and self.changed_world is not None:
            return self.changed_world
        return self.world

    def for_phase(self, phase: str, seed: int | None = None) -> Scenario:
        """The same scenario in ``phase`` (``mapping`` or ``localization``), optionally
        with another noise seed (the world and its changes stay)."""
        if phase not in PHASES:
            raise ScenarioError("phase", f"must be one of {', '.join(PHASES)}, got {phase!r}",
                                self.source)
        return replace(self, phase=phase, seed=self.seed if seed is None else seed)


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


def _movers(t: _Table) -> tuple[Mover, ...]:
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
    return tuple(movers)


def _changes(t: _Table) -> WorldChanges | None:
    if not t.data:
        t.done()
        return None
    d = WorldChanges()
    ch = WorldChanges(
        leave_share=t.number("leave_share", d.leave_share, lo=0.0, hi=1.0),
        arrive_share=t.number("arrive_share", d.arrive_share, lo=0.0, hi=1.0),
        repark_share=t.number("repark_share", d.repark_share, lo=0.0, hi=1.0),
        repark_m=t.number("repark_m", d.repark_m, lo=0.0),
        repark_rad=math.radians(t.number("repark_deg", math.degrees(d.repark_rad), lo=0.0)),
        movers=_movers(t),
    )
    t.done()
    return ch


def _world(t: _Table, rng: np.random.Generator) -> tuple[World, WorldChanges | None]:
    cars: list[np.ndarray] = []
    bays: list[np.ndarray] = []
    for row in t.array_of_tables("car_rows"):
        count = row.integer("count", lo=1)
        gaps = row.ints("gaps", [])
        for i, g in enumerate(gaps):
            if not 0 <= g < count:
                raise ScenarioError(f"{row.key}.gaps[{i}]", f"slot {g} outside 0..{count - 1}", row.path)
        row_cars, row_bays = car_row_bays(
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
        )
        cars.append(row_cars)
        bays.append(row_bays)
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
    movers = _movers(t)
    changes = _changes(t.table("changes"))
    t.done()
    return World(
        cars=np.vstack(cars) if cars else np.zeros((0, 5)),
        poles=np.array(poles).reshape(-1, 3),
        pole_reflective=np.array(refl, dtype=bool),
        trees=np.array(trees).reshape(-1, 3),
        lines=np.array(lines).reshape(-1, 4),
        movers=movers,
        empty_bays=np.vstack(bays) if bays else np.zeros((0, 7)),
    ), changes



#: Sensor tables of a scenario (and of a sensor block file).
SENSOR_TABLES = ("laser", "encoder", "steering", "gps")


def sensors_path(name_or_path: str, scenario_path: str = "") -> Path:
    """Resolve ``[scenario] sensors``: a bare name is ``hw_sim/sensors/<name>.toml``, a
    relative path is taken from the scenario file's folder."""
    p = Path(name_or_path)
    if p.suffix != ".toml" and p.parent == Path("."):
        return SENSORS_DIR / f"{name_or_path}.toml"
    if not p.is_absolute() and scenario_path:
        return Path(scenario_path).parent / p
    return p


def _read_toml(p: Path, what: str) -> dict[str, Any]:
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as e:
        raise ScenarioError("<file>", f"cannot read {what}: {e}", str(p)) from e
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ScenarioError("<toml>", f"not valid TOML: {e}", str(p)) from e


def load_sensor_block(name_or_path: str, scenario_path: str = "") -> dict[str, dict[str, Any]]:
    """Read and check a sensor block file: ``{table: {key: value}}`` for the tables of
    :data:`SENSOR_TABLES` it has (a leading ``[sensors]`` table with ``name`` and
    ``description`` is allowed and dropped).

    Raises:
        ScenarioError: file missing, not TOML, or a bad or unknown key (naming the file).
    """
    p = sensors_path(name_or_path, scenario_path)
    doc = _read_toml(p, "sensor block")
    root = _Table(doc, "", str(p))
    head = root.table("sensors")
    head.string("name", "")
    head.string("description", "")
    head.done()
    out = {name: dict(root.table(name).data) for name in SENSOR_TABLES if root.has(name)}
    for name in SENSOR_TABLES:
        root.raw(name, {})
    root.done()
    _sensor_specs(_Table({k: v for k, v in out.items()}, "", str(p)), "", str(p))  # check keys
    return out


def _check_lms_layout(la: _Table, laser: LaserSpec) -> None:
    """A laser at one of the LMS200's resolutions must be one of its layouts (a field of
    180 or 100 deg, centred) at a rate that resolution allows; other spacings are free
    (synthetic lasers)."""
    inc = laser.angle_increment_deg
    if inc not in LMS_MAX_RATE_HZ:
        return
    field = (laser.beams - 1) * inc
    allowed = [f for f, incs in LMS_FIELDS_DEG.items() if inc in incs]
    if not any(abs(field - f) < 1e-9 for f in allowed):
        raise la.error("beams", f"{laser.beams} beams at {inc:g} deg span {field:g} deg; the "
                       f"LMS200 scans {' or '.join(f'{f:g}' for f in allowed)} deg at {inc:g} deg "
                       f"({', '.join(str(int(f / inc) + 1) for f in allowed)} beams)")
    if abs(laser.angle_min_deg + field / 2.0) > 1e-9:
        raise la.error("angle_min_deg", f"must be {-field / 2.0:g} for a {field:g} deg field, "
                       f"got {laser.angle_min_deg:g}")
    top = LMS_MAX_RATE_HZ[inc]
    if laser.rate_hz > top:
        raise la.error("rate_hz", f"{laser.rate_hz:g} Hz needs a coarser resolution: at {inc:g} "
                       f"deg the LMS200 scans at most {top:g} Hz")


def _sensor_specs(
    root: _Table, sensors: str, path: str
) -> tuple[LaserSpec, EncoderSpec, SteeringSpec, GpsSpec]:
    """The four sensor models: the sensor block ``sensors`` (if any), overridden key by
    key by the scenario's own tables."""
    base = load_sensor_block(sensors, path) if sensors else {}

    def table(name: str) -> _Table:
        own = root.table(name)
        merged = {**base.get(name, {}), **own.data}
        t = _Table(merged, own.key, path)
        return t

    la = table("laser")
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
    _check_lms_layout(la, laser)
    en = table("encoder")
    de = EncoderSpec()
    encoder = EncoderSpec(
        rate_hz=en.number("rate_hz", de.rate_hz, lo=0.0, lo_open=True, hi=1000.0),
        speed_noise_mps=en.number("speed_noise_mps", de.speed_noise_mps, lo=0.0),
        slip_fraction=en.number("slip_fraction", de.slip_fraction, lo=-0.5, hi=0.5),
        slip_std=en.number("slip_std", de.slip_std, lo=0.0),
        slip_tau_s=en.number("slip_tau_s", de.slip_tau_s, lo=0.0),
        scale_error=en.number("scale_error", de.scale_error, lo=-0.5, hi=0.5),
    )
    en.done()
    st = table("steering")
    ds = SteeringSpec()
    steering = SteeringSpec(
        noise_rad=st.number("noise_rad", ds.noise_rad, lo=0.0),
        bias_rad=st.number("bias_rad", ds.bias_rad),
        gain_error=st.number("gain_error", ds.gain_error, lo=-0.5, hi=0.5),
        quadratic_per_rad=st.number("quadratic_per_rad", ds.quadratic_per_rad, lo=-1.0, hi=1.0),
        cubic_per_rad2=st.number("cubic_per_rad2", ds.cubic_per_rad2, lo=-1.0, hi=1.0),
        drift_std_rad=st.number("drift_std_rad", ds.drift_std_rad, lo=0.0),
        drift_tau_s=st.number("drift_tau_s", ds.drift_tau_s, lo=0.0, lo_open=True),
    )
    st.done()
    gp = table("gps")
    dg = GpsSpec()
    gps = GpsSpec(
        rate_hz=gp.number("rate_hz", dg.rate_hz, lo=0.0, lo_open=True, hi=100.0),
        noise_m=gp.number("noise_m", dg.noise_m, lo=0.0),
        heading_noise_rad=gp.number("heading_noise_rad", dg.heading_noise_rad, lo=0.0),
    )
    gp.done()
    return laser, encoder, steering, gps


def scenario_from_dict(doc: dict[str, Any], path: str = "", seed: int | None = None,
                       phase: str = "mapping") -> Scenario:
    """Build a :class:`Scenario` from a parsed TOML document.

    ``seed`` overrides ``scenario.seed`` for everything, the parking jitter of the world
    included (``dataclasses.replace(scenario, seed=...)`` changes the sensor noise only).

    Raises:
        ScenarioError: naming the first bad, missing or unknown key.
    """
    if phase not in PHASES:
        raise ScenarioError("phase", f"must be one of {', '.join(PHASES)}, got {phase!r}", path)
    root = _Table(doc, "", path)
    sc = root.table("scenario", required=True)
    name = sc.string("name")
    description = sc.string("description", "")
    file_seed = sc.integer("seed", lo=0)
    seed = file_seed if seed is None else seed
    duration_s = sc.number("duration_s", lo=0.0, lo_open=True)
    sensors = sc.string("sensors", "")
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
    err_xy = ve.vec("initial_error_xy_m", 2, [0.0, 0.0])
    initial_error = (float(err_xy[0]), float(err_xy[1]),
                     math.radians(ve.number("initial_error_deg", 0.0)))
    initial_std: tuple[float, float] | None = None
    if ve.has("initial_std_xy_m") or ve.has("initial_std_deg"):
        initial_std = (ve.number("initial_std_xy_m", 0.1, lo=0.0, lo_open=True),
                       math.radians(ve.number("initial_std_deg", 2.0, lo=0.0, lo_open=True)))
    ve.done()

    drive = _drive(root.table("drive", required=True), limit_deg)
    if drive.duration_s < duration_s:
        raise ScenarioError("drive.knots", f"the last knot ({drive.duration_s} s) is before "
                            f"scenario.duration_s ({duration_s} s)", path)
    # The world's random parking jitter has its own stream so sensor noise changes
    # never move a car.
    world, changes = _world(root.table("world", required=True), np.random.default_rng([seed, 1]))
    changed_world, exists = (None, None)
    if changes is not None:  # its own random stream: the mapping world never moves
        changed_world, exists = apply_changes(world, changes, np.random.default_rng([seed, 6]))

    laser, encoder, steering, gps = _sensor_specs(root, sensors, path)
    root.done()
    return Scenario(name, description, seed, duration_s, profile, wheel,
                    (float(xy[0]), float(xy[1]), heading), drive, world,
                    laser, encoder, steering, gps, path, changes, changed_world, exists, phase,
                    initial_error, initial_std)


def load_scenario(path: str | Path | None = None, seed: int | None = None,
                  phase: str = "mapping") -> Scenario:
    """Load a scenario file; ``None`` or a bare name loads a shipped scenario.

    ``seed`` overrides the file's seed (world jitter and sensor noise alike); ``phase``
    is ``mapping`` (the world as built) or ``localization`` (with ``[world.changes]``).

    ``"paper_trial"`` and ``"figure_eight"`` name files in :data:`SCENARIOS_DIR`.

    Raises:
        ScenarioError: file missing or unreadable, not TOML, or a bad key.
    """
    p = scenario_path(path)
    doc = _with_base(_read_toml(p, "scenario"), p, frozenset())
    return scenario_from_dict(doc, str(p), seed, phase)


def scenario_path(name_or_path: str | Path | None, relative_to: Path | None = None) -> Path:
    """A scenario file: None is the default, a bare name a shipped one (when it exists),
    a relative path is taken from ``relative_to``'s folder when given."""
    if name_or_path is None:
        return DEFAULT_SCENARIO
    p = Path(name_or_path)
    if p.suffix != ".toml" and p.parent == Path(".") and (SCENARIOS_DIR / f"{p}.toml").exists():
        return SCENARIOS_DIR / f"{p}.toml"
    if relative_to is not None and not p.is_absolute():
        return relative_to.parent / p
    return p


def _merge(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    """``over`` on top of ``base``: tables merge key by key, anything else (values,
    arrays, arrays of tables) is replaced."""
    out = dict(base)
    for k, v in over.items():
        out[k] = _merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def _with_base(doc: dict[str, Any], path: Path, seen: frozenset[Path]) -> dict[str, Any]:
    """Resolve ``[scenario] base = "NAME|path"``: the base file's document with this one
    merged on top (:func:`_merge`), recursively."""
    head = doc.get("scenario")
    base = head.get("base") if isinstance(head, dict) else None
    if base is None:
        return doc
    if not isinstance(base, str):
        raise ScenarioError("scenario.base", f"expected a string, got {base!r}", str(path))
    bp = scenario_path(base, path).resolve()
    if bp in seen or bp == path.resolve():
        raise ScenarioError("scenario.base", f"{base!r} is part of a cycle of bases", str(path))
    try:
        bdoc = _with_base(_read_toml(bp, "base scenario"), bp, seen | {path.resolve()})
    except ScenarioError as e:
        raise ScenarioError("scenario.base", str(e), str(path)) from e
    merged = _merge(bdoc, doc)
    merged["scenario"] = {k: v for k, v in merged["scenario"].items() if k != "base"}
    return merged
