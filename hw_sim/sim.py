"""Simulate a whole scenario into a :class:`Run` (arrays in memory, or an NPZ file).

Pure apart from :meth:`Run.save` / :meth:`Run.load`: a run is a function of the
scenario (its seed included). The localizer and extractor tests use
:func:`simulate` for Monte Carlo runs without any process or transport.
"""

from __future__ import annotations

import dataclasses
from dataclasses import MISSING, dataclass, field, fields, replace
from pathlib import Path

import numpy as np

from hw_sim.scenario import Scenario
from hw_sim.schedule import Schedule, merge, sample_times_ns
from hw_sim.sensors import (
    encoder_ticks,
    gps_fixes,
    laser_scan,
    steer_from_counts,
    steering_counts,
    words_to_ranges,
)
from hw_sim.vehicle import Trajectory, integrate
from protocol.can import CanPacker
from protocol.kinematics import wheel_speed_mps
from protocol.vehicle import EncoderSide, VehicleGeometry, VehicleProfile, load_profile

#: Sub-steps per CAN sample used to integrate the encoder wheel's travel.
_TRAVEL_SUBSTEPS = 16


@dataclass(eq=False)
class Run:
    """Everything one simulated (or logged) run produced.

    Scans (K of them, N beams):
        scan_t_s (K,) s; ranges_m (K, N) float32, laser frame, NaN = no return (as the
        gateway decodes the words); intensity (K, N) uint8; range_words (K, N) uint16,
        the LMS words on the wire; true_ranges_m (K, N) float32 noise-free (NaN = no
        hit); scan_pose (K, 3) true laser pose ``[x_m, y_m, phi_rad]``; angles_rad (N,)
        laser-frame bearing of each beam; scan_rate_hz.
    Odometry (M CAN samples):
        odom_t_s (M,); odom_wheel_speed_mps (M,) encoder-wheel speed and odom_steer_rad
        (M,) decoded from the raw counts with the profile's calibration; encoder_ticks
        (M,) int64 unwrapped cumulative ticks; speed_raw_counts, steer_raw_counts (M,)
        int64; true_speed_mps (M,) rear-axle centre speed; true_steer_rad (M,);
        odom_pose (M, 3) true laser pose.
    CAN frames (F = 2 M, WheelEncoder then SteeringLvdt per sample):
        can_t_ns (F,) int64; can_id (F,) int64; can_data (F, 8) uint8.
    Ground truth (G fixes):
        gps_t_s (G,); gps_xy_m (G, 2) noisy fix of the laser point; gps_phi_rad (G,);
        gps_sigma_m (G,); gps_true (G, 3) true laser pose.
    World truth:
        corners_xy (C, 2) parked-car corners; poles_xy (P, 2) pole and tree centres, of
        this run's world; map_corners_xy (C0, 2) the corners of the MAPPING run's world
        and map_corners_exist (C0,) bool: whether each is still there in this run (all
        True in the mapping run; ``[world.changes]`` moves or removes some).
    """

    name: str
    seed: int
    scan_rate_hz: float
    angles_rad: np.ndarray
    scan_t_s: np.ndarray
    ranges_m: np.ndarray
    intensity: np.ndarray
    range_words: np.ndarray
    true_ranges_m: np.ndarray
    scan_pose: np.ndarray
    odom_t_s: np.ndarray
    odom_wheel_speed_mps: np.ndarray
    odom_steer_rad: np.ndarray
    encoder_ticks: np.ndarray
    speed_raw_counts: np.ndarray
    steer_raw_counts: np.ndarray
    true_speed_mps: np.ndarray
    true_steer_rad: np.ndarray
    odom_pose: np.ndarray
    can_t_ns: np.ndarray
    can_id: np.ndarray
    can_data: np.ndarray
    gps_t_s: np.ndarray
    gps_xy_m: np.ndarray
    gps_phi_rad: np.ndarray
    gps_sigma_m: np.ndarray
    gps_true: np.ndarray
    corners_xy: np.ndarray
    poles_xy: np.ndarray
    map_corners_xy: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    map_corners_exist: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=bool))

    @property
    def scan_t_ns(self) -> np.ndarray:
        """(K,) int64 scan stamps, ns."""
        return np.round(self.scan_t_s * 1e9).astype(np.int64)

    @property
    def gps_t_ns(self) -> np.ndarray:
        """(G,) int64 ground-truth stamps, ns."""
        return np.round(self.gps_t_s * 1e9).astype(np.int64)

    @property
    def odometry(self) -> np.ndarray:
        """(M, 3) odometry samples ``[t_s, wheel_speed_mps, steer_rad]``."""
        return np.column_stack([self.odom_t_s, self.odom_wheel_speed_mps, self.odom_steer_rad])

    def until(self, t_s: float) -> Run:
        """A copy holding only the events stamped at or before ``t_s`` (every stream cut
        at the same simulated time; e.g. ``natnav sim --dataset ... --duration S``)."""
        k_scan = self.scan_t_s <= t_s
        k_odo = self.odom_t_s <= t_s
        k_can = self.can_t_ns <= int(round(t_s * 1e9))
        k_gps = self.gps_t_s <= t_s
        per_stream = {
            "scan": (k_scan, ("scan_t_s", "ranges_m", "intensity", "range_words",
                              "true_ranges_m", "scan_pose")),
            "odom": (k_odo, ("odom_t_s", "odom_wheel_speed_mps", "odom_steer_rad",
                             "encoder_ticks", "speed_raw_counts", "steer_raw_counts",
                             "true_speed_mps", "true_steer_rad", "odom_pose")),
            "can": (k_can, ("can_t_ns", "can_id", "can_data")),
            "gps": (k_gps, ("gps_t_s", "gps_xy_m", "gps_phi_rad", "gps_sigma_m", "gps_true")),
        }
        cut = {name: getattr(self, name)[keep] for keep, names in per_stream.values()
               for name in names}
        return replace(self, **cut)

    def schedule(self) -> Schedule:
        """All events of the run merged by simulated time."""
        return merge(self.can_t_ns, self.scan_t_ns, self.gps_t_ns)

    def save(self, path: str | Path) -> None:
        """Write the run to a compressed NPZ (every field under its own name)."""
        arrays = {f.name: np.asarray(getattr(self, f.name)) for f in fields(self)}
        np.savez_compressed(Path(path), **arrays)  # type: ignore[arg-type]

    @classmethod
    def load(cls, path: str | Path) -> Run:
        """Read a run written by :meth:`save`."""
        with np.load(Path(path)) as z:
            # fields added later (with a default) may be missing from older files
            kw = {f.name: z[f.name] for f in fields(cls)
                  if f.name in z or (f.default is MISSING and f.default_factory is MISSING)}
        kw["name"] = str(kw["name"])
        kw["seed"] = int(kw["seed"])
        kw["scan_rate_hz"] = float(kw["scan_rate_hz"])
        return cls(**kw)


def vehicle_geometry(profile: VehicleProfile, encoder_wheel: str = "") -> VehicleGeometry:
    """The simulated vehicle's geometry: the profile's, with the encoder on
    ``encoder_wheel`` (``"rear_left"`` / ``"rear_right"``) when a scenario names one
    (a vehicle whose encoder is not where its profile says); ``""``: the profile's."""
    if not encoder_wheel:
        return profile.geometry
    side: EncoderSide = "left" if encoder_wheel == "rear_left" else "right"
    return dataclasses.replace(profile.geometry, encoder_side=side)


def trajectory(scenario: Scenario, profile: VehicleProfile | None = None) -> Trajectory:
    """The scenario's true trajectory (no sensors)."""
    prof = profile or load_profile(scenario.profile)
    return integrate(scenario.drive, vehicle_geometry(prof, scenario.encoder_wheel),
                     scenario.start_laser_pose, scenario.duration_s)


def _wheel_travel(tr: Trajectory, t0_s: np.ndarray, dt_s: float) -> np.ndarray:
    """(M,) travel of the encoder wheel over ``[t0, t0 + dt]`` (midpoint sub-steps)."""
    h = dt_s / _TRAVEL_SUBSTEPS
    tm = t0_s[:, None] + (np.arange(_TRAVEL_SUBSTEPS) + 0.5)[None, :] * h
    v, g = tr.drive.inputs_at(tm)
    return (wheel_speed_mps(v, g, tr.geometry) * h).sum(axis=1)


def simulate(scenario: Scenario) -> Run:
    """Run a scenario to completion and return every stream as arrays.

    Random streams are independent per sensor (laser, encoder, steering, GPS), each
    seeded from ``(scenario.seed, k)``, so the same scenario always gives the same run.
    """
    profile = load_profile(scenario.profile)
    tr = trajectory(scenario, profile)
    rng_laser = np.random.default_rng([scenario.seed, 2])
    rng_enc = np.random.default_rng([scenario.seed, 3])
    rng_steer = np.random.default_rng([scenario.seed, 4])
    rng_gps = np.random.default_rng([scenario.seed, 5])

    # ---- laser
    world = scenario.active_world
    spec = scenario.laser
    scan_t_ns = sample_times_ns(spec.rate_hz, scenario.duration_s)
    scan_t_s = scan_t_ns / 1e9
    scan_pose = tr.laser_at(scan_t_s)
    words = np.zeros((len(scan_t_s), spec.beams), dtype=np.uint16)
    true_r = np.zeros((len(scan_t_s), spec.beams), dtype=np.float32)
    for k, t in enumerate(scan_t_s):
        w, r = laser_scan(world.geometry_at(float(t)), scan_pose[k], spec, rng_laser)
        words[k] = w
        true_r[k] = np.where(np.isfinite(r), r, np.nan)
    ranges, intensity = words_to_ranges(words)

    # ---- odometry (CAN)
    enc = scenario.encoder
    odom_t_ns = sample_times_ns(enc.rate_hz, scenario.duration_s)
    odom_t_s = odom_t_ns / 1e9
    dt = 1.0 / enc.rate_hz
    ticks, speed_raw = encoder_ticks(_wheel_travel(tr, odom_t_s, dt), enc, profile, dt, rng_enc)
    v_true, g_true = scenario.drive.inputs_at(odom_t_s)
    steer_raw = steering_counts(g_true, scenario.steering, profile, rng_steer, dt)
    packer = CanPacker()
    can_id = np.zeros(2 * len(odom_t_s), dtype=np.int64)
    can_data = np.zeros((2 * len(odom_t_s), 8), dtype=np.uint8)
    for k in range(len(odom_t_s)):
        fid, data = packer.encode_wheel_encoder(int(ticks[k]), int(speed_raw[k]))
        can_id[2 * k], can_data[2 * k] = fid, np.frombuffer(data, np.uint8)
        fid, data = packer.encode_steering(int(steer_raw[k]))
        can_id[2 * k + 1], can_data[2 * k + 1] = fid, np.frombuffer(data, np.uint8)

    # ---- ground truth
    gps_t_ns = sample_times_ns(scenario.gps.rate_hz, scenario.duration_s)
    gps_true = tr.laser_at(gps_t_ns / 1e9)
    gps_xy, gps_phi = gps_fixes(gps_true, scenario.gps, rng_gps)

    return Run(
        name=scenario.name,
        seed=scenario.seed,
        scan_rate_hz=spec.rate_hz,
        angles_rad=spec.bearings_rad(),
        scan_t_s=scan_t_s,
        ranges_m=ranges,
        intensity=intensity,
        range_words=words,
        true_ranges_m=true_r,
        scan_pose=scan_pose,
        odom_t_s=odom_t_s,
        odom_wheel_speed_mps=speed_raw * profile.speed_mps_per_count,
        odom_steer_rad=steer_from_counts(steer_raw, profile),
        encoder_ticks=ticks,
        speed_raw_counts=speed_raw,
        steer_raw_counts=steer_raw,
        true_speed_mps=v_true,
        true_steer_rad=g_true,
        odom_pose=tr.laser_at(odom_t_s),
        can_t_ns=np.repeat(odom_t_ns, 2),
        can_id=can_id,
        can_data=can_data,
        gps_t_s=gps_t_ns / 1e9,
        gps_xy_m=gps_xy,
        gps_phi_rad=gps_phi,
        gps_sigma_m=np.full(len(gps_t_ns), scenario.gps.noise_m),
        gps_true=gps_true,
        corners_xy=world.corners_xy(),
        poles_xy=world.point_landmarks_xy(),
        map_corners_xy=scenario.world.corners_xy(),
        map_corners_exist=(scenario.corner_exists if world is not scenario.world
                           and scenario.corner_exists is not None
                           else np.ones(len(scenario.world.corners_xy()), dtype=bool)),
    )
