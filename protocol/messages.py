"""msgpack codecs of every natnav message.

Each message is a frozen dataclass with a common :class:`Header` (schema version on the
wire, stamp in ns, sequence number, source, validity flag). On the wire a message is a
msgpack map ``{"v": SCHEMA_VERSION, "k": KIND, "h": [stamp_ns, seq, source, valid],
<field>: <value>, ...}``. Arrays travel as packed little-endian bytes (float32 for
sensor data, float64 for world coordinates and covariances), never as lists.

:func:`encode` is strict (raises :class:`~protocol.errors.EncodeError`); :func:`decode`
raises a :class:`~protocol.errors.DecodeError` subclass for anything malformed: an
unknown version or kind, a missing or unexpected field, a wrong type, an array whose
byte length does not fit its shape, or a non-finite value where one is not allowed.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Callable
from dataclasses import dataclass, field, fields
from typing import Any, ClassVar, TypeVar

import msgpack
import numpy as np

from protocol.errors import (
    ArraySizeError,
    DecodeError,
    EncodeError,
    NonFiniteError,
    SchemaError,
    VersionError,
)

#: Version of the wire schema written by :func:`encode` and accepted by :func:`decode`.
SCHEMA_VERSION = 1
#: Largest message accepted by :func:`decode`, in bytes (a 10^5-landmark map reply fits).
MAX_MESSAGE_BYTES = 16 * 1024 * 1024

_MAX_U64 = 2**64 - 1
_MAX_I64 = 2**63 - 1


@dataclass(frozen=True)
class Header:
    """Common header.

    Attributes:
        stamp_ns: time of validity of the data, ns (sensor time of the measurement).
        seq: per-publisher sequence number, counts up from 0, wraps at 2^32.
        source: name of the producing service or device, e.g. ``"gateway"``.
        valid: False when the producer knows the content is not to be trusted.
    """

    stamp_ns: int
    seq: int
    source: str
    valid: bool = True


# --------------------------------------------------------------------------- fields
# A field codec is (to_wire, from_wire). from_wire raises DecodeError subclasses.


@dataclass(frozen=True)
class _F:
    """Wire description of one dataclass field.

    ``ok`` is a Python expression in ``v``, true when ``v`` is valid as it is on both sides
    (its Python value is its wire value): the per-message codecs generated below inline
    it and call ``enc``/``dec`` only when it is false. "" = always call them.
    """

    enc: Callable[[Any], Any]
    dec: Callable[[Any, str], Any]
    ok: str = ""


def _dec_int(lo: int, hi: int) -> Callable[[Any, str], int]:
    def dec(v: Any, name: str) -> int:
        if type(v) is not int:
            raise SchemaError(f"{name}: expected int, got {type(v).__name__}")
        if not lo <= v <= hi:
            raise SchemaError(f"{name}: {v} outside [{lo}, {hi}]")
        return v

    return dec


def _enc_int(lo: int, hi: int) -> Callable[[Any], int]:
    def enc(v: Any) -> int:
        if type(v) is int and lo <= v <= hi:  # fast path
            return v
        if isinstance(v, bool) or not isinstance(v, int | np.integer):
            raise EncodeError(f"expected int, got {type(v).__name__}")
        if not lo <= v <= hi:
            raise EncodeError(f"{v} outside [{lo}, {hi}]")
        return int(v)

    return enc


def _int(lo: int, hi: int) -> _F:
    return _F(_enc_int(lo, hi), _dec_int(lo, hi), f"type(v) is int and {lo} <= v <= {hi}")


def _dec_float(finite: bool) -> Callable[[Any, str], float]:
    def dec(v: Any, name: str) -> float:
        if type(v) is float:
            f = v
        elif type(v) is int:
            f = float(v)
        else:
            raise SchemaError(f"{name}: expected float, got {type(v).__name__}")
        if finite and not math.isfinite(f):
            raise NonFiniteError(f"{name}: {f} is not finite")
        return f

    return dec


def _enc_float(finite: bool) -> Callable[[Any], float]:
    def enc(v: Any) -> float:
        if type(v) is float and (not finite or math.isfinite(v)):  # fast path
            return v
        if isinstance(v, bool) or not isinstance(v, int | float | np.floating | np.integer):
            raise EncodeError(f"expected float, got {type(v).__name__}")
        f = float(v)
        if finite and not math.isfinite(f):
            raise EncodeError(f"{f} is not finite")
        return f

    return enc


def _dec_str(v: Any, name: str) -> str:
    if type(v) is not str:
        raise SchemaError(f"{name}: expected str, got {type(v).__name__}")
    return v


def _enc_str(v: Any) -> str:
    if not isinstance(v, str):
        raise EncodeError(f"expected str, got {type(v).__name__}")
    return v


def _dec_bool(v: Any, name: str) -> bool:
    if type(v) is not bool:
        raise SchemaError(f"{name}: expected bool, got {type(v).__name__}")
    return v


def _enc_bool(v: Any) -> bool:
    if not isinstance(v, bool | np.bool_):
        raise EncodeError(f"expected bool, got {type(v).__name__}")
    return bool(v)


def _opt(f: _F) -> _F:
    def enc(v: Any) -> Any:
        return None if v is None else f.enc(v)

    def dec(v: Any, name: str) -> Any:
        return None if v is None else f.dec(v, name)

    return _F(enc, dec, f"v is None or ({f.ok})" if f.ok else "")


def _enum(*allowed: str) -> _F:
    def dec(v: Any, name: str) -> str:
        s = _dec_str(v, name)
        if s not in allowed:
            raise SchemaError(f"{name}: {s!r} not one of {allowed}")
        return s

    def enc(v: Any) -> str:
        s = _enc_str(v)
        if s not in allowed:
            raise EncodeError(f"{s!r} not one of {allowed}")
        return s

    return _F(enc, dec)


def _dict_of(value: _F) -> _F:
    def enc(v: Any) -> dict[str, Any]:
        if not isinstance(v, dict):
            raise EncodeError(f"expected dict, got {type(v).__name__}")
        return {_enc_str(k): value.enc(x) for k, x in v.items()}

    def dec(v: Any, name: str) -> dict[str, Any]:
        if type(v) is not dict:
            raise SchemaError(f"{name}: expected map, got {type(v).__name__}")
        return {_dec_str(k, name): value.dec(x, f"{name}[{k!r}]") for k, x in v.items()}

    return _F(enc, dec)


def _not_finite(a: np.ndarray) -> bool:
    """True if ``a`` holds a NaN or an inf."""
    # sum is NaN iff some element is NaN or inf (or infs of both signs): one pass.
    return not math.isfinite(float(np.add.reduce(a, axis=None, dtype=np.float64)))


def _has_inf(a: np.ndarray, _isinf: Any = np.isinf, _count: Any = np.count_nonzero) -> bool:
    """True if ``a`` holds an inf (NaN allowed)."""
    # count_nonzero is a direct C loop; ndarray.any() goes through a Python-level
    # reduction wrapper that costs ~2 us a call (a whole scan decode is ~7 us).
    return _count(_isinf(a)) > 0


def _array(dtype: str, tail: tuple[int, ...] = (), *, finite: bool = True, nan_ok: bool = False) -> _F:
    """Packed array field of shape ``(n, *tail)``; ``tail == ()`` and n fixed by usage.

    ``finite``: reject NaN and inf; ``nan_ok``: allow NaN but not inf.
    """
    if not (finite or nan_ok):
        raise ValueError("an array field is finite or NaN-tolerant; inf is never allowed")
    dt = np.dtype(dtype).newbyteorder("<")
    per_row = int(np.prod(tail)) if tail else 1
    row_bytes = dt.itemsize * per_row
    ndim = 1 + len(tail)
    bad: Callable[[np.ndarray], bool] | None = (
        None if dt.kind != "f" else _has_inf if nan_ok else _not_finite)
    frombuffer = np.frombuffer

    def enc(v: Any) -> bytes:
        # fast path (a scan is encoded 75 times a second): already the wire dtype
        if type(v) is np.ndarray and v.dtype is dt and v.ndim == ndim and (
                not tail or v.shape[1:] == tail):
            out = v
        else:
            try:
                a = np.asarray(v)
            except Exception as exc:  # noqa: BLE001 - anything unconvertible is an encode error
                raise EncodeError(f"not an array: {exc}") from exc
            if a.ndim != ndim or tuple(a.shape[1:]) != tail:
                raise EncodeError(f"array shape {a.shape} is not (n, {', '.join(map(str, tail))})")
            if a.dtype.kind not in "fiub":
                raise EncodeError(f"array dtype {a.dtype} is not numeric")
            out = a.astype(dt, copy=False)
        if bad is not None and bad(out):
            raise EncodeError("array holds non-finite values")
        return out.tobytes()

    def dec(v: Any, name: str) -> np.ndarray:
        if type(v) is not bytes:
            raise SchemaError(f"{name}: expected packed bytes, got {type(v).__name__}")
        if len(v) % row_bytes:
            raise ArraySizeError(f"{name}: {len(v)} bytes is not a multiple of {row_bytes}")
        a = frombuffer(v, dt)  # positional: 0.2 us less than dtype=dt
        if tail:
            a = a.reshape((-1, *tail))
        if bad is not None and bad(a):
            raise NonFiniteError(f"{name}: array holds non-finite values")
        return a

    return _F(enc, dec)


def _matrix(n: int) -> _F:
    """A finite float64 n x n matrix as packed bytes."""
    arr = _array("f8", (n, n))

    def enc(v: Any) -> bytes:
        a = np.asarray(v, dtype=np.float64)
        if a.shape != (n, n):
            raise EncodeError(f"matrix shape {a.shape} is not ({n}, {n})")
        return arr.enc(a[None])

    def dec(v: Any, name: str) -> np.ndarray:
        a = arr.dec(v, name)
        if a.shape[0] != 1:
            raise ArraySizeError(f"{name}: expected one {n}x{n} matrix, got {a.shape[0]}")
        return a[0]

    return _F(enc, dec)


_U32 = _int(0, 2**32 - 1)
_I32 = _int(-(2**31), 2**31 - 1)
_U64 = _int(0, _MAX_U64)
_FLOAT = _F(_enc_float(True), _dec_float(True), "type(v) is float and isfinite(v)")
_FLOAT_NAN = _F(_enc_float(False), _dec_float(False), "type(v) is float")
_STR = _F(_enc_str, _dec_str, "type(v) is str")
_BOOL = _F(_enc_bool, _dec_bool, "type(v) is bool")


# --------------------------------------------------------------------------- messages

M = TypeVar("M", bound="Message")


@dataclass(frozen=True)
class Message:
    """Base of all messages. ``KIND`` names the type on the wire."""

    KIND: ClassVar[str] = ""
    #: field name -> wire codec, for every field but ``header``.
    WIRE: ClassVar[dict[str, _F]] = {}
    #: groups of array fields that must share their leading length.
    SAME_LENGTH: ClassVar[tuple[tuple[str, ...], ...]] = ()
    #: fields added after a message kind first shipped: name -> the value an older sender
    #: (or recording) that lacks it means, from the other (raw wire) fields. Always encoded.
    OPTIONAL: ClassVar[dict[str, Callable[[dict[str, Any]], Any]]] = {}

    header: Header

    def _check(self) -> None:
        """Extra semantic checks after decoding (override); raise DecodeError."""


@dataclass(frozen=True)
class Odometry(Message):
    """Wheel encoder and steering, one CAN sample.

    Attributes:
        wheel_speed_mps: speed of the encoder wheel (rear left on the ACFR ute), m/s.
        steer_rad: steering angle, rad, positive = turning left (CCW).
        encoder_ticks: cumulative encoder tick count as on the bus (wraps at 2^16).
        speed_raw_counts: raw speed count from the bus (before calibration).
        steer_raw_counts: raw LVDT A/D counts from the bus (before calibration).
        rx_stamp_ns: host receive time, ns.
        hw_stamp_ns: interface hardware timestamp, ns, or None when there is none.
    """

    KIND: ClassVar[str] = "odometry"
    WIRE: ClassVar[dict[str, _F]] = {
        "wheel_speed_mps": _FLOAT,
        "steer_rad": _FLOAT,
        "encoder_ticks": _U32,
        "speed_raw_counts": _I32,
        "steer_raw_counts": _I32,
        "rx_stamp_ns": _U64,
        "hw_stamp_ns": _opt(_U64),
    }

    wheel_speed_mps: float
    steer_rad: float
    encoder_ticks: int = 0
    speed_raw_counts: int = 0
    steer_raw_counts: int = 0
    rx_stamp_ns: int = 0
    hw_stamp_ns: int | None = None


@dataclass(frozen=True, eq=False)
class LaserScan(Message):
    """One laser scan in the laser frame (x forward, y left, bearing CCW from x).

    Attributes:
        angle_min_rad: bearing of beam 0, rad.
        angle_increment_rad: bearing step between beams, rad (non-zero).
        range_max_m: largest valid range, m.
        ranges_m: (N,) float32 ranges, m; NaN marks an invalid beam (no return,
            dazzle, masked).
        intensity: (N,) uint8 reflectivity level (LMS flag bits, 0 = none).
        scan_rate_hz: nominal scan rate of the device, Hz.
        rx_stamp_ns: host receive time of the telegram's last byte, ns.
        hw_stamp_ns: device timestamp, ns, or None.
    """

    KIND: ClassVar[str] = "scan"
    WIRE: ClassVar[dict[str, _F]] = {
        "angle_min_rad": _FLOAT,
        "angle_increment_rad": _FLOAT,
        "range_max_m": _FLOAT,
        "ranges_m": _array("f4", finite=False, nan_ok=True),
        "intensity": _array("u1"),
        "scan_rate_hz": _FLOAT,
        "rx_stamp_ns": _U64,
        "hw_stamp_ns": _opt(_U64),
    }
    SAME_LENGTH: ClassVar[tuple[tuple[str, ...], ...]] = (("ranges_m", "intensity"),)

    angle_min_rad: float
    angle_increment_rad: float
    range_max_m: float
    ranges_m: np.ndarray
    intensity: np.ndarray
    scan_rate_hz: float = 5.0
    rx_stamp_ns: int = 0
    hw_stamp_ns: int | None = None

    def _check(self) -> None:
        if self.angle_increment_rad == 0.0:
            raise SchemaError("angle_increment_rad must be non-zero")
        if self.range_max_m <= 0.0:
            raise SchemaError("range_max_m must be positive")

    def angles_rad(self) -> np.ndarray:
        """(N,) float64 bearing of each beam in the laser frame, rad."""
        return self.angle_min_rad + self.angle_increment_rad * np.arange(len(self.ranges_m))


#: Landmark kinds on the wire.
LANDMARK_CORNER = 0
LANDMARK_POINT = 1


@dataclass(frozen=True, eq=False)
class Landmarks(Message):
    """Persistent CSS landmarks of one scan, laser frame. Header stamp/seq = the scan's.

    All arrays have length M (number of landmarks).

    Attributes:
        scan_seq: sequence number of the scan they came from.
        x_m, y_m: (M,) float32 position in the laser frame, m.
        range_m, bearing_rad: (M,) float32 polar position, m and rad.
        cov_xy: (M, 2, 2) float32 covariance of (x, y), m^2.
        sigma: (M,) float32 scale at which the point was identified (unit of the
            extractor's ``sigma_unit``).
        kappa: (M,) float32 |curvature| at sigma_min, 1/m.
        segment_id: (M,) int32 segment index within the scan.
        persistence: (M,) int32 number of recent scans the point was seen in.
        kind: (M,) uint8, LANDMARK_CORNER or LANDMARK_POINT (pole / trunk centre).
        processing_s: extractor time spent on the scan, s.
        scan_rx_stamp_ns: gateway receive time of the scan, ns (for latency).
    """

    KIND: ClassVar[str] = "landmarks"
    WIRE: ClassVar[dict[str, _F]] = {
        "scan_seq": _U32,
        "x_m": _array("f4"),
        "y_m": _array("f4"),
        "range_m": _array("f4"),
        "bearing_rad": _array("f4"),
        "cov_xy": _array("f4", (2, 2)),
        "sigma": _array("f4"),
        "kappa": _array("f4"),
        "segment_id": _array("i4"),
        "persistence": _array("i4"),
        "kind": _array("u1"),
        "processing_s": _FLOAT,
        "scan_rx_stamp_ns": _U64,
    }
    SAME_LENGTH: ClassVar[tuple[tuple[str, ...], ...]] = (
        ("x_m", "y_m", "range_m", "bearing_rad", "cov_xy", "sigma", "kappa",
         "segment_id", "persistence", "kind"),
    )

    scan_seq: int
    x_m: np.ndarray
    y_m: np.ndarray
    range_m: np.ndarray
    bearing_rad: np.ndarray
    cov_xy: np.ndarray
    sigma: np.ndarray
    kappa: np.ndarray
    segment_id: np.ndarray
    persistence: np.ndarray
    kind: np.ndarray
    processing_s: float = 0.0
    scan_rx_stamp_ns: int = 0

    def __len__(self) -> int:
        return len(self.x_m)


@dataclass(frozen=True, eq=False)
class ScaleSpace(Message):
    """The whole CSS scale-space map of one scan: every |kappa| extremum at every scale.

    Attributes:
        scan_seq: sequence number of the scan.
        segment_id: (K,) int32 segment of each extremum.
        s: (K,) float32 path-length position of the extremum (extractor's unit).
        sigma: (K,) float32 scale of the extremum.
        kappa: (K,) float32 |curvature| there, 1/m.
    """

    KIND: ClassVar[str] = "scale_space"
    WIRE: ClassVar[dict[str, _F]] = {
        "scan_seq": _U32,
        "segment_id": _array("i4"),
        "s": _array("f4"),
        "sigma": _array("f4"),
        "kappa": _array("f4"),
    }
    SAME_LENGTH: ClassVar[tuple[tuple[str, ...], ...]] = (("segment_id", "s", "sigma", "kappa"),)

    scan_seq: int
    segment_id: np.ndarray
    s: np.ndarray
    sigma: np.ndarray
    kappa: np.ndarray


POSE_STATUSES = ("initialising", "tracking", "dead_reckoning", "lost", "relocalizing")


@dataclass(frozen=True, eq=False)
class Pose(Message):
    """EKF pose of the laser point, world frame (x east, y north, phi CCW from east).

    Attributes:
        x_m, y_m, phi_rad: the estimate.
        cov: (3, 3) float64 covariance of (x, y, phi), m^2 / m rad / rad^2.
        status: one of :data:`POSE_STATUSES`.
        updated: True when published right after a landmark update, False after a
            prediction.
        nis: normalised innovation squared of the last update: the MEAN over its
            ``matched`` landmarks of each one's 2-dof NIS (so 2 when consistent),
            NaN if none.
        matched, rejected: landmarks matched / rejected in the last update.
        input_rx_stamp_ns: gateway receive time of the input behind this pose, ns.
    """

    KIND: ClassVar[str] = "pose"
    WIRE: ClassVar[dict[str, _F]] = {
        "x_m": _FLOAT,
        "y_m": _FLOAT,
        "phi_rad": _FLOAT,
        "cov": _matrix(3),
        "status": _enum(*POSE_STATUSES),
        "updated": _BOOL,
        "nis": _FLOAT_NAN,
        "matched": _U32,
        "rejected": _U32,
        "input_rx_stamp_ns": _U64,
    }

    x_m: float
    y_m: float
    phi_rad: float
    cov: np.ndarray
    status: str = "tracking"
    updated: bool = False
    nis: float = float("nan")
    matched: int = 0
    rejected: int = 0
    input_rx_stamp_ns: int = 0


@dataclass(frozen=True)
class GroundTruth(Message):
    """Ground truth of the laser point (RTK DGPS or simulator), world frame.

    Attributes:
        x_m, y_m: position, m. phi_rad: heading, rad (NaN when unknown, e.g. a
            GPS fix at standstill). sigma_m: 1-sigma position accuracy, m.
    """

    KIND: ClassVar[str] = "ground_truth"
    WIRE: ClassVar[dict[str, _F]] = {
        "x_m": _FLOAT,
        "y_m": _FLOAT,
        "phi_rad": _FLOAT_NAN,
        "sigma_m": _FLOAT,
    }

    x_m: float
    y_m: float
    phi_rad: float
    sigma_m: float = 0.01


HEALTH_STATUSES = ("ok", "degraded", "error")


@dataclass(frozen=True)
class Health(Message):
    """Health of one service process, published at 1 Hz.

    Attributes:
        service: service name (``gateway``, ``extractor``, ...).
        instance: process instance id (unique per process).
        status: ``ok``, ``degraded`` or ``error``.
        uptime_s: seconds since the process started.
        rates_in, rates_out: stream name -> measured rate over the last period, Hz.
        counts: name -> cumulative count (e.g. ``scans_in``).
        drops: reason -> cumulative count of dropped inputs.
        metrics: name -> latest value (e.g. ``processing_ms_p50``).
        last_error: text of the most recent error, "" if none.
    """

    KIND: ClassVar[str] = "health"
    WIRE: ClassVar[dict[str, _F]] = {
        "service": _STR,
        "instance": _STR,
        "status": _enum(*HEALTH_STATUSES),
        "uptime_s": _FLOAT,
        "rates_in": _dict_of(_FLOAT),
        "rates_out": _dict_of(_FLOAT),
        "counts": _dict_of(_U64),
        "drops": _dict_of(_U64),
        "metrics": _dict_of(_FLOAT_NAN),
        "last_error": _STR,
    }

    service: str
    instance: str
    status: str = "ok"
    uptime_s: float = 0.0
    rates_in: dict[str, float] = field(default_factory=dict)
    rates_out: dict[str, float] = field(default_factory=dict)
    counts: dict[str, int] = field(default_factory=dict)
    drops: dict[str, int] = field(default_factory=dict)
    metrics: dict[str, float] = field(default_factory=dict)
    last_error: str = ""


@dataclass(frozen=True)
class MapQuery(Message):
    """Request to the map service: a disc (centre, radius) or the whole map.

    Attributes:
        centre_x_m, centre_y_m: centre of the region, world frame, m.
        radius_m: radius, m (>= 0). Ignored when ``whole`` is True.
        whole: ask for the whole map.
    """

    KIND: ClassVar[str] = "map_query"
    WIRE: ClassVar[dict[str, _F]] = {
        "centre_x_m": _FLOAT,
        "centre_y_m": _FLOAT,
        "radius_m": _FLOAT,
        "whole": _BOOL,
    }

    centre_x_m: float = 0.0
    centre_y_m: float = 0.0
    radius_m: float = 0.0
    whole: bool = False

    def _check(self) -> None:
        if self.radius_m < 0.0:
            raise SchemaError("radius_m must be >= 0")


@dataclass(frozen=True, eq=False)
class MapReply(Message):
    """Landmarks of the map in a region (or all of them), with the map version.

    Arrays have length M.

    Attributes:
        map_version: version of the map the reply comes from (increases on change).
        ids: (M,) int64 landmark id.
        x_m, y_m: (M,) float64 world position, m.
        cov_xy: (M, 2, 2) float64 position covariance, m^2.
        kind: (M,) uint8, LANDMARK_CORNER or LANDMARK_POINT.
        sightings: (M,) int32 number of sightings behind each landmark.
        exist_prob: (M,) float32 in [0, 1], probability that the landmark is still there
            (seen on the passes it was in view on; 1 = no evidence against it). Optional
            on the wire: an older sender's reply means 1 for every landmark.
    """

    KIND: ClassVar[str] = "map_reply"
    WIRE: ClassVar[dict[str, _F]] = {
        "map_version": _U64,
        "ids": _array("i8"),
        "x_m": _array("f8"),
        "y_m": _array("f8"),
        "cov_xy": _array("f8", (2, 2)),
        "kind": _array("u1"),
        "sightings": _array("i4"),
        "exist_prob": _array("f4"),
    }
    SAME_LENGTH: ClassVar[tuple[tuple[str, ...], ...]] = (
        ("ids", "x_m", "y_m", "cov_xy", "kind", "sightings", "exist_prob"),
    )
    OPTIONAL: ClassVar[dict[str, Callable[[dict[str, Any]], Any]]] = {
        "exist_prob": lambda w: np.ones(len(w["ids"]) // 8 if type(w.get("ids")) is bytes
                                        else 0, dtype=np.float32),
    }

    map_version: int
    ids: np.ndarray
    x_m: np.ndarray
    y_m: np.ndarray
    cov_xy: np.ndarray
    kind: np.ndarray
    sightings: np.ndarray
    exist_prob: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.float32))

    def __post_init__(self) -> None:
        if len(self.exist_prob) == 0 and len(self.ids):  # built without: no evidence against
            object.__setattr__(self, "exist_prob", np.ones(len(self.ids), dtype=np.float32))

    def _check(self) -> None:
        if len(self.exist_prob) and (float(self.exist_prob.min()) < 0.0
                                     or float(self.exist_prob.max()) > 1.0):
            raise SchemaError("exist_prob must be in [0, 1]")

    def __len__(self) -> int:
        return len(self.ids)


@dataclass(frozen=True, eq=False)
class LandmarkOffer(Message):
    """Provisional landmarks a localizer found past the map's edge (map-aided SLAM),
    offered to the map service; it keeps them once seen on two passes.

    Cumulative: a later offer of the same ``(session, track_ids[i])`` replaces the earlier
    one, so re-sending is harmless. Arrays have length M.

    Attributes:
        session: one localizer run (passes of different sessions add up; re-using a
            session's name across runs would count their passes once).
        map_version: version of the map the localizer was using (the frame).
        track_ids: (M,) int64 the localizer's id of each landmark, stable in the session.
        x_m, y_m: (M,) float64 world position, m. cov_xy: (M, 2, 2) float64 marginal
            position covariance, m^2.
        kind: (M,) uint8 kind (LANDMARK_CORNER, LANDMARK_POINT, ...).
        sightings: (M,) int32 observations of it in this session.
        passes: (M,) int32 separate visits of this session in which it was observed.
        first_seen_ns, last_seen_ns: (M,) uint64 stamps of its first / last observation.
    """

    KIND: ClassVar[str] = "landmark_offer"
    WIRE: ClassVar[dict[str, _F]] = {
        "session": _STR,
        "map_version": _U64,
        "track_ids": _array("i8"),
        "x_m": _array("f8"),
        "y_m": _array("f8"),
        "cov_xy": _array("f8", (2, 2)),
        "kind": _array("u1"),
        "sightings": _array("i4"),
        "passes": _array("i4"),
        "first_seen_ns": _array("u8"),
        "last_seen_ns": _array("u8"),
    }
    SAME_LENGTH: ClassVar[tuple[tuple[str, ...], ...]] = (
        ("track_ids", "x_m", "y_m", "cov_xy", "kind", "sightings", "passes", "first_seen_ns",
         "last_seen_ns"),
    )

    session: str
    map_version: int
    track_ids: np.ndarray
    x_m: np.ndarray
    y_m: np.ndarray
    cov_xy: np.ndarray
    kind: np.ndarray
    sightings: np.ndarray
    passes: np.ndarray
    first_seen_ns: np.ndarray
    last_seen_ns: np.ndarray

    def __len__(self) -> int:
        return len(self.track_ids)

    def _check(self) -> None:
        if not self.session:
            raise SchemaError("session must not be empty")
        if len(self.passes) and (int(self.passes.min()) < 0 or int(self.sightings.min()) < 0):
            raise SchemaError("passes and sightings must be >= 0")


@dataclass(frozen=True, eq=False)
class SetPose(Message):
    """Request to (re)initialise the localizer: pose of the laser point with covariance."""

    KIND: ClassVar[str] = "set_pose"
    WIRE: ClassVar[dict[str, _F]] = {
        "x_m": _FLOAT,
        "y_m": _FLOAT,
        "phi_rad": _FLOAT,
        "cov": _matrix(3),
    }

    x_m: float
    y_m: float
    phi_rad: float
    cov: np.ndarray


@dataclass(frozen=True)
class Ack(Message):
    """Generic reply to a request: ``ok`` and a human-readable ``message``."""

    KIND: ClassVar[str] = "ack"
    WIRE: ClassVar[dict[str, _F]] = {"ok": _BOOL, "message": _STR}

    ok: bool
    message: str = ""


#: Every message type by its wire kind.
MESSAGE_TYPES: dict[str, type[Message]] = {
    cls.KIND: cls
    for cls in (Odometry, LaserScan, Landmarks, ScaleSpace, Pose, GroundTruth, Health,
                MapQuery, MapReply, LandmarkOffer, SetPose, Ack)
}

_RESERVED = ("v", "k", "h")
_FIELD_NAMES: dict[type[Message], tuple[str, ...]] = {
    cls: tuple(f.name for f in fields(cls) if f.name != "header") for cls in MESSAGE_TYPES.values()
}
for _cls, _names in _FIELD_NAMES.items():
    assert set(_names) == set(_cls.WIRE), f"{_cls.__name__}: WIRE does not match its fields"
_DECODERS: dict[type[Message], tuple[tuple[str, Callable[[Any, str], Any], str], ...]] = {
    cls: tuple((n, cls.WIRE[n].dec, f"{cls.KIND}.{n}") for n in names)
    for cls, names in _FIELD_NAMES.items()
}
_KEYSETS: dict[type[Message], frozenset[str]] = {
    cls: frozenset((*_RESERVED, *names)) for cls, names in _FIELD_NAMES.items()
}
_MAX_U32 = 2**32 - 1
_HEADER_OK = (
    "type(stamp) is int and type(seq) is int and type(source) is str and type(valid) is bool"
    f" and 0 <= stamp <= {_MAX_U64} and 0 <= seq <= {_MAX_U32}"
)


# ------------------------------------------------------------------ generated codecs
# A scan is encoded and decoded 75 times a second on each hop: the generic loop over a
# message's WIRE table spent two thirds of the round trip in interpreter dispatch. Each
# message type gets straight-line functions generated from its WIRE table (as
# dataclasses generates __init__): a field whose codec has an ``ok`` expression is
# checked inline and its enc/dec is only called when the check fails (which converts it
# or raises); array fields always call theirs. WIRE stays the one description of a
# message.


def _gen_codecs(cls: type[Message]) -> tuple[Callable[[Message], dict[str, Any]],
                                             Callable[[dict[str, Any]], Message]]:
    """Return (fields_to_wire, wire_to_message) generated for ``cls``.

    ``fields_to_wire(msg)`` is the wire map of ``msg`` (header included; EncodeError on a
    bad field, without the field's name: :func:`encode` relabels). ``wire_to_message(obj)``
    builds the message from a wire map whose key set was checked (DecodeError on a bad
    field, with its name).
    """
    names = _FIELD_NAMES[cls]
    env: dict[str, Any] = {
        "isfinite": math.isfinite, "new": object.__new__, "cls": cls, "Header": Header,
        "enc_header": _enc_header_slow, "dec_header": _dec_header_slow,
        "EncodeError": EncodeError, "ArraySizeError": ArraySizeError, "SchemaError": SchemaError,
    }
    enc = ["def fields_to_wire(msg):", "    d = msg.__dict__", "    h = msg.header",
           "    stamp, seq, source, valid = h.stamp_ns, h.seq, h.source, h.valid",
           f"    hw = [stamp, seq, source, valid] if {_HEADER_OK} else enc_header(h)"]
    dec = ["def wire_to_message(obj):", "    h = obj['h']",
           "    if type(h) is not list or len(h) != 4:",
           f"        raise SchemaError('{cls.KIND}: header must be [stamp_ns, seq, source, valid]')",
           "    stamp, seq, source, valid = h",
           f"    if not ({_HEADER_OK}):",
           "        stamp, seq, source, valid = dec_header(h)",
           "    header = new(Header)",
           "    hd = header.__dict__",
           "    hd['stamp_ns'] = stamp",
           "    hd['seq'] = seq",
           "    hd['source'] = source",
           "    hd['valid'] = valid",
           # Every field is validated before it is stored: fill the frozen instance
           # without its __init__ (a third of the decode time of a scan).
           "    msg = new(cls)",
           "    md = msg.__dict__",
           "    md['header'] = header"]
    for group in cls.SAME_LENGTH:
        enc += [f"    if {' or '.join(f'len(d[{n!r}]) != len(d[{group[0]!r}])' for n in group[1:])}:",
                f"        lengths = {{n: len(d[n]) for n in {group!r}}}",
                f"        raise EncodeError(f'{cls.KIND}: arrays differ in length: {{lengths}}')"]
    enc.append(f"    out = {{'v': {SCHEMA_VERSION}, 'k': {cls.KIND!r}, 'h': hw}}")
    for i, n in enumerate(names):
        f = cls.WIRE[n]
        env[f"e{i}"], env[f"d{i}"] = f.enc, f.dec
        enc.append(f"    v = d[{n!r}]")
        dec.append(f"    v = obj[{n!r}]")
        if f.ok:
            enc.append(f"    out[{n!r}] = v if {f.ok} else e{i}(v)")
            dec.append(f"    md[{n!r}] = v if {f.ok} else d{i}(v, {cls.KIND + '.' + n!r})")
        else:
            enc.append(f"    out[{n!r}] = e{i}(v)")
            dec.append(f"    md[{n!r}] = d{i}(v, {cls.KIND + '.' + n!r})")
    for group in cls.SAME_LENGTH:
        dec += [f"    if {' or '.join(f'len(md[{n!r}]) != len(md[{group[0]!r}])' for n in group[1:])}:",
                f"        raise ArraySizeError({f'{cls.KIND}: arrays {group} differ in length'!r})"]
    enc.append("    return out")
    dec += ["    msg._check()", "    return msg"]
    exec("\n".join(enc) + "\n\n" + "\n".join(dec), env)  # noqa: S102 - source built above
    return env["fields_to_wire"], env["wire_to_message"]


def _enc_header_slow(h: Header) -> list[Any]:
    """Wire form of a header that failed the fast check: converts or raises EncodeError."""
    return [_U64.enc(h.stamp_ns), _U32.enc(h.seq), _enc_str(h.source), _enc_bool(h.valid)]


def _dec_header_slow(h: list[Any]) -> tuple[int, int, str, bool]:
    """Fields of a wire header that failed the fast check: raises the DecodeError."""
    return (_U64.dec(h[0], "header.stamp_ns"), _U32.dec(h[1], "header.seq"),
            _dec_str(h[2], "header.source"), _dec_bool(h[3], "header.valid"))


_CODECS = {cls: _gen_codecs(cls) for cls in MESSAGE_TYPES.values()}
_PACKERS = threading.local()  # a Packer per thread: 0.6 us less than msgpack.packb


def _label_encode_error(msg: Message) -> EncodeError:
    """The EncodeError of ``msg``'s first bad field, named (the slow path of errors)."""
    cls = type(msg)
    checks: list[tuple[str, Callable[[Any], Any], Any]] = [
        ("header", _enc_header_slow, msg.header),
        *((name, cls.WIRE[name].enc, getattr(msg, name)) for name in _FIELD_NAMES[cls]),
    ]
    for name, enc, value in checks:
        try:
            enc(value)
        except EncodeError as exc:
            return EncodeError(f"{cls.KIND}.{name}: {exc}")
    return EncodeError(f"{cls.KIND}: invalid message")


def encode(msg: Message) -> bytes:
    """Encode ``msg`` to msgpack bytes. Raises EncodeError for any invalid field."""
    codec = _CODECS.get(type(msg))
    if codec is None:
        raise EncodeError(f"not a natnav message: {type(msg).__name__}")
    try:
        out = codec[0](msg)
    except EncodeError as exc:
        if str(exc).startswith(f"{msg.KIND}:"):  # already says what (arrays' lengths)
            raise
        raise _label_encode_error(msg) from exc
    except (TypeError, ValueError, OverflowError) as exc:  # e.g. len() of a non-array
        raise EncodeError(f"{msg.KIND}: {exc}") from exc
    try:
        packer = _PACKERS.packer
    except AttributeError:
        packer = _PACKERS.packer = msgpack.Packer(use_bin_type=True)
    try:
        packed: bytes = packer.pack(out)
    except (TypeError, ValueError, OverflowError) as exc:
        _PACKERS.packer = msgpack.Packer(use_bin_type=True)  # its buffer may hold a part
        raise EncodeError(f"{msg.KIND}: {exc}") from exc
    return packed


def decode(data: bytes | bytearray | memoryview, expect: type[M] | None = None) -> M:
    """Decode msgpack bytes into a message.

    Args:
        data: the encoded message.
        expect: if given, the message must be of this type (else SchemaError).

    Raises:
        DecodeError (or a subclass) for any malformed input; never anything else.
    """
    if len(data) > MAX_MESSAGE_BYTES:
        raise DecodeError(f"message of {len(data)} bytes exceeds {MAX_MESSAGE_BYTES}")
    try:
        obj = msgpack.unpackb(data, raw=False, use_list=True, strict_map_key=True)
    except Exception as exc:  # noqa: BLE001 - msgpack raises many types; all are bad bytes
        raise DecodeError(f"not valid msgpack: {exc}") from exc
    if type(obj) is not dict:
        raise SchemaError(f"expected a map at top level, got {type(obj).__name__}")
    version = obj.get("v")
    if version != SCHEMA_VERSION or type(version) is not int:
        raise VersionError(f"unsupported schema version {version!r} (this build: {SCHEMA_VERSION})")
    kind = obj.get("k")
    cls = MESSAGE_TYPES.get(kind) if type(kind) is str else None
    if cls is None:
        raise SchemaError(f"unknown message kind {kind!r}")
    if expect is not None and cls is not expect:
        raise SchemaError(f"expected {expect.KIND!r}, got {cls.KIND!r}")
    if obj.keys() != _KEYSETS[cls]:
        missing = sorted(_KEYSETS[cls] - obj.keys())
        extra = sorted(str(k) for k in obj.keys() - _KEYSETS[cls])
        if extra or not set(missing) <= cls.OPTIONAL.keys():
            raise SchemaError(f"{cls.KIND}: missing fields {missing}, unexpected fields {extra}")
        for name in missing:  # an older sender: what its absence means, on the wire
            obj[name] = cls.WIRE[name].enc(cls.OPTIONAL[name](obj))
    return _CODECS[cls][1](obj)  # type: ignore[return-value]
