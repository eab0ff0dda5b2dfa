"""Vehicle profiles: geometry and raw-count calibration, loaded from commented TOML.

The DBC carries raw counts only; this module turns them into physical units. Profiles
live in ``protocol/vehicles/<name>.toml``; :func:`load_profile` accepts that name or a
path. Every key is required and checked (type, finiteness, sign); an unknown or bad key
raises :class:`VehicleProfileError` naming it as ``section.key``.
"""

from __future__ import annotations

import argparse
import functools
import math
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal, TypeVar, get_args

import numpy as np

from protocol.errors import BadFileError
from protocol.paths import PROTOCOL_DIR

#: Folder of the shipped vehicle profiles.
VEHICLES_DIR = PROTOCOL_DIR / "vehicles"
#: The vehicle used where a command or core is given none (``--vehicle-profile``).
DEFAULT_PROFILE = "acfr_ute"

#: A float or an array of floats (calibrations and kinematics work on either, elementwise).
Num = TypeVar("Num", float, np.ndarray)

#: Which rear wheel carries the speed encoder.
EncoderSide = Literal["left", "right"]
ENCODER_SIDES: tuple[str, ...] = get_args(EncoderSide)


class VehicleProfileError(BadFileError):
    """A vehicle profile file is missing, unreadable, or has a bad key."""


@dataclass(frozen=True, slots=True)
class VehicleGeometry:
    """Rigid geometry of an Ackermann vehicle with an offset laser (the paper's Fig. 2).

    The body frame has its origin at the rear-axle centre, x ahead along the
    centreline, y to the left. The kinematics using it are :mod:`protocol.kinematics`;
    the values come from a vehicle profile (``[geometry]`` of
    ``protocol/vehicles/<name>.toml``, the same key names).

    Attributes:
        wheelbase_m: L, rear axle to front axle, > 0.
        encoder_side: ``"left"`` or ``"right"``: the rear wheel carrying the encoder.
        encoder_offset_m: H, lateral distance of that wheel from the centreline, >= 0.
        laser_ahead_m: a, laser ahead of the rear axle (body x).
        laser_left_m: b, laser left of the centreline (body y).
    """

    wheelbase_m: float
    encoder_side: EncoderSide
    encoder_offset_m: float
    laser_ahead_m: float
    laser_left_m: float

    def __post_init__(self) -> None:
        if self.encoder_side not in ENCODER_SIDES:
            raise ValueError(f"encoder_side must be one of {ENCODER_SIDES}, got {self.encoder_side!r}")

    @property
    def encoder_left_m(self) -> float:
        """Body y of the encoder wheel, m: ``+H`` on the left wheel, ``-H`` on the right."""
        return self.encoder_offset_m if self.encoder_side == "left" else -self.encoder_offset_m


@dataclass(frozen=True)
class LaserConfig:
    """The scanning laser of a vehicle (SICK LMS2xx).

    Attributes:
        beams: beams per scan.
        angle_min_rad: bearing of beam 0 in the laser frame (x forward, y left, CCW).
        angle_increment_rad: angle between consecutive beams.
        range_bits: low bits of a raw word holding the range in cm.
        range_code_min_cm: raw ranges at or above this are status codes, not ranges.
        range_min_m: closest usable range.
        masked_beams: beam indices that see the vehicle itself.
        reflector_min_intensity: intensity level at or above which a return is a reflector.
        scan_rate_hz: nominal scan rate of the logged data.
        time_offset_s: optional ``[laser] time_offset_s`` (default 0): added to every
            laser stamp to put it on the odometry's clock (``natnav calibrate``'s
            laser_time_offset_s), s, any sign.
    """

    beams: int
    angle_min_rad: float
    angle_increment_rad: float
    range_bits: int
    range_code_min_cm: int
    range_min_m: float
    masked_beams: tuple[int, ...]
    reflector_min_intensity: int
    scan_rate_hz: float
    time_offset_s: float = 0.0

    @property
    def time_offset_ns(self) -> int:
        """``time_offset_s`` in ns: what the gateway (live) and the offline readers
        (:func:`navdata.acfr.as_profile`) add to a laser stamp, the one conversion."""
        return int(round(self.time_offset_s * 1e9))

    @property
    def range_max_m(self) -> float:
        """Largest usable range, metres (the first status code value)."""
        return self.range_code_min_cm / 100.0

    @property
    def angle_max_rad(self) -> float:
        """Bearing of the last beam in the laser frame."""
        return self.angle_min_rad + (self.beams - 1) * self.angle_increment_rad

    def ranges_from_words(self, words: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Split raw LMS words (cm mode) into ranges and intensities.

        Args:
            words: (N,) uint16 measured-value words as sent by the LMS.

        Returns:
            ``(ranges_m, intensity)``: (N,) float32 ranges in m with NaN for status codes
            (>= ``range_code_min_cm``), returns closer than ``range_min_m`` and masked
            beams; (N,) uint8 flag bits above the range field.
        """
        w = np.asarray(words, dtype=np.uint16)
        range_cm = w & np.uint16((1 << self.range_bits) - 1)
        ranges_m = range_cm.astype(np.float32) * np.float32(0.01)
        bad = (range_cm >= self.range_code_min_cm) | (ranges_m < self.range_min_m)
        ranges_m[bad] = np.nan
        masked = [b for b in self.masked_beams if b < w.shape[0]]
        ranges_m[masked] = np.nan
        intensity = (w >> np.uint16(self.range_bits)).astype(np.uint8)
        return ranges_m, intensity


@dataclass(frozen=True)
class GpsConfig:
    """The vehicle's RTK GPS (the ground truth of a logged run: map building, scoring).

    Attributes:
        time_offset_s: optional ``[gps] time_offset_s`` (default 0): added to every GPS
            fix stamp to put it on the odometry's clock, s, any sign; ``natnav
            calibrate`` writes minus its ``odom_time_offset_s`` (odometry stamp + that =
            GPS time). With ``[laser] time_offset_s`` it puts all three streams on one
            clock: the laser's alone would pair scans on the odometry clock with fixes
            on the GPS clock (30 ms apart on the ACFR ute).
    """

    time_offset_s: float = 0.0

    @property
    def time_offset_ns(self) -> int:
        """``time_offset_s`` in ns (the one conversion, as :attr:`LaserConfig.time_offset_ns`)."""
        return int(round(self.time_offset_s * 1e9))


@dataclass(frozen=True)
class VehicleProfile:
    """Geometry and calibration of one vehicle (see ``protocol/vehicles/acfr_ute.toml``).

    Attributes:
        name: profile name.
        description: free text.
        geometry: wheelbase, encoder wheel and laser mount (``[geometry]``).
        speed_scale_mps_per_count: ACFR speed scale (before correction).
        speed_correction: ACFR correction factor; ``mps = raw * scale * (1 - corr)``.
        sample_period_s: period the raw speed count refers to.
        ticks_per_m: encoder ticks per metre of wheel travel.
        ticks_bits: width of the wrapping tick counter.
        steer_gain, steer_centre_counts, steer_rad_per_count, steer_offset_rad: steering
            calibration ``steer_rad = gain * (raw - centre) * rad_per_count + offset``.
        steer_quadratic_per_rad, steer_cubic_per_rad2: optional non-linear terms
            applied after the linear calibration ``g``: ``steer = g + q2 g**2 + q3 g**3``
            (0 in a profile without them: linear).
        steer_raw_max_counts: largest raw steering value (12-bit A/D: 4095).
        steer_limit_rad: mechanical steering limit.
        laser: the scanning laser.
        gps: the RTK GPS (optional ``[gps]`` section: its time offset).
    """

    name: str
    description: str
    geometry: VehicleGeometry
    speed_scale_mps_per_count: float
    speed_correction: float
    sample_period_s: float
    ticks_per_m: float
    ticks_bits: int
    steer_gain: float
    steer_centre_counts: float
    steer_rad_per_count: float
    steer_offset_rad: float
    steer_raw_max_counts: int
    steer_limit_rad: float
    laser: LaserConfig
    steer_quadratic_per_rad: float = 0.0
    steer_cubic_per_rad2: float = 0.0
    gps: GpsConfig = GpsConfig()

    @property
    def speed_mps_per_count(self) -> float:
        """Wheel speed per raw speed count, m/s (0.024970 * (1 - 0.21) for the ute)."""
        return self.speed_scale_mps_per_count * (1.0 - self.speed_correction)

    def wheel_speed_mps(self, speed_raw: float) -> float:
        """Return the encoder wheel's speed in m/s from the raw speed count."""
        return speed_raw * self.speed_mps_per_count

    def speed_raw(self, wheel_speed_mps: float) -> int:
        """Return the nearest raw speed count for a wheel speed in m/s (inverse)."""
        return int(round(wheel_speed_mps / self.speed_mps_per_count))

    def ticks_to_m(self, ticks: float) -> float:
        """Return the wheel travel in metres for a tick difference."""
        return ticks / self.ticks_per_m

    def steer_rad(self, steer_raw: Num) -> Num:
        """Return the steering angle in rad (positive left) from raw LVDT counts (a float
        or an array, elementwise)."""
        g = (self.steer_gain * (steer_raw - self.steer_centre_counts) * self.steer_rad_per_count
             + self.steer_offset_rad)
        q2, q3 = self.steer_quadratic_per_rad, self.steer_cubic_per_rad2
        return g if q2 == 0.0 and q3 == 0.0 else g + g * g * (q2 + q3 * g)

    def steer_raw_from_rad(self, steer_rad: Num) -> Num:
        """Return the exact (fractional) raw count for a steering angle (a float or an
        array): inverse of :meth:`steer_rad`."""
        g = _invert_cubic(steer_rad, self.steer_quadratic_per_rad, self.steer_cubic_per_rad2)
        return (g - self.steer_offset_rad) / (
            self.steer_gain * self.steer_rad_per_count
        ) + self.steer_centre_counts

    def steer_raw(self, steer_rad: float) -> int:
        """Return the raw count an A/D would report for ``steer_rad``: rounded and
        clipped to ``0..steer_raw_max_counts``."""
        raw = int(round(self.steer_raw_from_rad(steer_rad)))
        return min(max(raw, 0), self.steer_raw_max_counts)


def _invert_cubic(y: Num, q2: float, q3: float) -> Num:
    """``g`` with ``g + q2 g**2 + q3 g**3 = y`` (Newton from ``g = y``; the profile loader
    checks the polynomial is increasing over the steering range)."""
    if q2 == 0.0 and q3 == 0.0:
        return y
    g = y
    for _ in range(_NEWTON_STEPS):
        g = g - (g + g * g * (q2 + q3 * g) - y) / (1.0 + g * (2.0 * q2 + 3.0 * q3 * g))
    return g


#: Newton steps of :func:`_invert_cubic` (quadratic convergence from g = y: a few
#: steps reach float precision for the small terms of a steering calibration).
_NEWTON_STEPS = 8


# ---- loading -------------------------------------------------------------------------

# Per section: key -> (kind, constraint). Kinds: "float", "int", "str", "ints".
# Constraints: "pos" (> 0), "nonneg" (>= 0), "any", "optional" (any, 0 when absent); for
# "str": "any" or "side" (one of ENCODER_SIDES).
_SCHEMA: dict[str, dict[str, tuple[str, str]]] = {
    "vehicle": {"name": ("str", "any"), "description": ("str", "any")},
    "geometry": {
        "wheelbase_m": ("float", "pos"),
        "encoder_side": ("str", "side"),
        "encoder_offset_m": ("float", "nonneg"),
        "laser_ahead_m": ("float", "any"),
        "laser_left_m": ("float", "any"),
    },
    "wheel_encoder": {
        "speed_scale_mps_per_count": ("float", "pos"),
        "speed_correction": ("float", "any"),
        "sample_period_s": ("float", "pos"),
        "ticks_per_m": ("float", "pos"),
        "ticks_bits": ("int", "pos"),
    },
    "steering": {
        "gain": ("float", "pos"),
        "centre_counts": ("float", "nonneg"),
        "rad_per_count": ("float", "pos"),
        "offset_rad": ("float", "any"),
        "raw_max_counts": ("int", "pos"),
        "limit_rad": ("float", "pos"),
        "quadratic_per_rad": ("float", "optional"),
        "cubic_per_rad2": ("float", "optional"),
    },
    "laser": {
        "beams": ("int", "pos"),
        "angle_min_deg": ("float", "any"),
        "angle_increment_deg": ("float", "pos"),
        "range_bits": ("int", "pos"),
        "range_code_min_cm": ("int", "pos"),
        "range_min_m": ("float", "nonneg"),
        "masked_beams": ("ints", "nonneg"),
        "reflector_min_intensity": ("int", "nonneg"),
        "scan_rate_hz": ("float", "pos"),
        "time_offset_s": ("float", "optional"),
    },
    "gps": {
        "time_offset_s": ("float", "optional"),
    },
}
#: Sections a profile may leave out (all their keys optional).
_OPTIONAL_SECTIONS = frozenset({"gps"})


def _check_number(where: str, v: Any, kind: str, constraint: str) -> float | int:
    if isinstance(v, bool):
        raise VehicleProfileError(f"{where}: expected a number, got {v!r}")
    if kind == "int":
        if not isinstance(v, int):
            raise VehicleProfileError(f"{where}: expected an integer, got {v!r}")
    elif not isinstance(v, (int, float)) or not math.isfinite(v):
        raise VehicleProfileError(f"{where}: expected a finite number, got {v!r}")
    if constraint == "pos" and not v > 0:
        raise VehicleProfileError(f"{where}: must be > 0, got {v!r}")
    if constraint == "nonneg" and not v >= 0:
        raise VehicleProfileError(f"{where}: must be >= 0, got {v!r}")
    return v


def _checked(doc: dict[str, Any]) -> dict[str, dict[str, Any]]:
    extra_sections = sorted(set(doc) - set(_SCHEMA))
    if extra_sections:
        raise VehicleProfileError(f"unknown section(s): {', '.join(extra_sections)}")
    out: dict[str, dict[str, Any]] = {}
    for section, keys in _SCHEMA.items():
        table = doc.get(section)
        if table is None and section in _OPTIONAL_SECTIONS:
            table = {}
        if not isinstance(table, dict):
            raise VehicleProfileError(f"{section}: missing section [{section}]")
        extra = sorted(set(table) - set(keys))
        if extra:
            raise VehicleProfileError(f"{section}.{extra[0]}: unknown key")
        values: dict[str, Any] = {}
        for key, (kind, constraint) in keys.items():
            where = f"{section}.{key}"
            if key not in table:
                if constraint == "optional":
                    values[key] = 0.0
                    continue
                raise VehicleProfileError(f"{where}: missing key")
            v = table[key]
            if kind == "str":
                if not isinstance(v, str):
                    raise VehicleProfileError(f"{where}: expected a string, got {v!r}")
                if constraint == "side" and v not in ENCODER_SIDES:
                    raise VehicleProfileError(
                        f"{where}: must be one of {', '.join(map(repr, ENCODER_SIDES))}, got {v!r}")
                values[key] = v
            elif kind == "ints":
                if not isinstance(v, list):
                    raise VehicleProfileError(f"{where}: expected a list of integers")
                values[key] = tuple(
                    int(_check_number(f"{where}[{i}]", x, "int", constraint))
                    for i, x in enumerate(v)
                )
            else:
                values[key] = _check_number(where, v, kind, constraint)
        out[section] = values
    return out


def profile_from_dict(doc: dict[str, Any]) -> VehicleProfile:
    """Build a profile from a parsed TOML document (tables as dicts).

    Raises:
        VehicleProfileError: a section or key is missing, unknown, or invalid.
    """
    s = _checked(doc)
    g, w, st, la = s["geometry"], s["wheel_encoder"], s["steering"], s["laser"]
    if not 0.0 <= w["speed_correction"] < 1.0:
        raise VehicleProfileError("wheel_encoder.speed_correction: must be in [0, 1)")
    if g["encoder_offset_m"] >= g["wheelbase_m"]:
        raise VehicleProfileError("geometry.encoder_offset_m: must be < wheelbase_m")
    q2, q3, lim = st["quadratic_per_rad"], st["cubic_per_rad2"], st["limit_rad"]
    # d/dg (g + q2 g^2 + q3 g^3) > 0 over the steering range (invertible, no fold)
    probe = [-lim, lim] + ([-q2 / (3.0 * q3)] if q3 > 0.0 and abs(q2 / (3.0 * q3)) < lim else [])
    if not all(1.0 + 2.0 * q2 * g + 3.0 * q3 * g * g > 0.0 for g in probe):
        raise VehicleProfileError(
            "steering.quadratic_per_rad: with cubic_per_rad2 the steering calibration must be"
            " increasing over +-limit_rad")
    if la["range_bits"] > 16:
        raise VehicleProfileError("laser.range_bits: must be <= 16")
    if la["range_code_min_cm"] > (1 << la["range_bits"]):
        raise VehicleProfileError("laser.range_code_min_cm: does not fit in range_bits")
    bad_beams = [b for b in la["masked_beams"] if b >= la["beams"]]
    if bad_beams:
        raise VehicleProfileError(f"laser.masked_beams: beam {bad_beams[0]} >= beams")
    laser = LaserConfig(
        beams=int(la["beams"]),
        angle_min_rad=math.radians(la["angle_min_deg"]),
        angle_increment_rad=math.radians(la["angle_increment_deg"]),
        range_bits=int(la["range_bits"]),
        range_code_min_cm=int(la["range_code_min_cm"]),
        range_min_m=float(la["range_min_m"]),
        masked_beams=tuple(la["masked_beams"]),
        reflector_min_intensity=int(la["reflector_min_intensity"]),
        scan_rate_hz=float(la["scan_rate_hz"]),
        time_offset_s=float(la["time_offset_s"]),
    )
    return VehicleProfile(
        name=s["vehicle"]["name"],
        description=s["vehicle"]["description"],
        geometry=VehicleGeometry(
            wheelbase_m=float(g["wheelbase_m"]),
            encoder_side=g["encoder_side"],
            encoder_offset_m=float(g["encoder_offset_m"]),
            laser_ahead_m=float(g["laser_ahead_m"]),
            laser_left_m=float(g["laser_left_m"]),
        ),
        speed_scale_mps_per_count=float(w["speed_scale_mps_per_count"]),
        speed_correction=float(w["speed_correction"]),
        sample_period_s=float(w["sample_period_s"]),
        ticks_per_m=float(w["ticks_per_m"]),
        ticks_bits=int(w["ticks_bits"]),
        steer_gain=float(st["gain"]),
        steer_centre_counts=float(st["centre_counts"]),
        steer_rad_per_count=float(st["rad_per_count"]),
        steer_offset_rad=float(st["offset_rad"]),
        steer_raw_max_counts=int(st["raw_max_counts"]),
        steer_limit_rad=float(st["limit_rad"]),
        laser=laser,
        steer_quadratic_per_rad=float(q2),
        steer_cubic_per_rad2=float(q3),
        gps=GpsConfig(time_offset_s=float(s["gps"]["time_offset_s"])),
    )


def profile_path(name_or_path: str | Path) -> Path:
    """Resolve a profile name (``"acfr_ute"``) or a path to a TOML file path."""
    p = Path(name_or_path)
    if p.suffix == ".toml" or p.parent != Path("."):
        return p
    return VEHICLES_DIR / f"{name_or_path}.toml"


def load_profile(name_or_path: str | Path) -> VehicleProfile:
    """Load a vehicle profile by name (``protocol/vehicles/<name>.toml``) or path.

    Raises:
        VehicleProfileError: file missing, not TOML, or a bad key (named in the message).
    """
    path = profile_path(name_or_path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as e:
        raise VehicleProfileError(f"cannot read vehicle profile {path}: {e}") from e
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise VehicleProfileError(f"{path}: not valid TOML: {e}") from e
    try:
        return profile_from_dict(doc)
    except VehicleProfileError as e:
        raise VehicleProfileError(f"{path}: {e}") from e


@functools.cache
def default_profile() -> VehicleProfile:
    """The profile :data:`DEFAULT_PROFILE`, loaded once (for cores and commands given
    no vehicle; a deployed service names its own with ``vehicle_profile``)."""
    return load_profile(DEFAULT_PROFILE)


def default_geometry() -> VehicleGeometry:
    """Geometry of :func:`default_profile` (a ``default_factory`` for config classes)."""
    return default_profile().geometry


# ---- command lines --------------------------------------------------------------------


def profile_arg(value: str) -> str:
    """``argparse`` type of ``--vehicle-profile``: the name or path, checked by loading
    it; a bad one is a usage error naming the file and the key (exit status 2)."""
    try:
        load_profile(value)
    except VehicleProfileError as e:
        raise argparse.ArgumentTypeError(str(e)) from e
    return value


def add_vehicle_profile_argument(
    parser: argparse.ArgumentParser | argparse._ArgumentGroup,
    default: str | None = DEFAULT_PROFILE, default_text: str = DEFAULT_PROFILE,
) -> None:
    """Add ``--vehicle-profile NAME|PATH``: ``args.vehicle_profile`` is the checked name
    or path (``default`` when not given; ``default_text`` says what that is in --help)."""
    names = ", ".join(sorted(p.stem for p in VEHICLES_DIR.glob("*.toml")))
    parser.add_argument(
        "--vehicle-profile", type=profile_arg, default=default, metavar="NAME|PATH",
        help=f"vehicle profile: a shipped name ({names}) or a path to a profile TOML"
        f" (default: {default_text})")
