"""Inputs, outputs, config and counters of the :class:`~services.localizer.core.Localizer`."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np

from protocol.vehicle import VehicleGeometry, default_geometry
from services.localizer.checkpoint import GapNoise
from services.localizer.mapaided import MapAidedParams
from services.localizer.model import ObservationNoise, ProcessNoise
from services.runtime.params import Shown, derived, nested, param

Status = Literal["tracking", "dead_reckoning", "lost", "relocalizing"]


def _pose_to_config(p: tuple[float, float, float]) -> list[float]:
    return [p[0], p[1], math.degrees(p[2])]


def _pose_from_config(c: list[float]) -> tuple[float, float, float]:
    return (c[0], c[1], math.radians(c[2]))


def _std_to_config(v: tuple[float, float, float]) -> list[float]:
    return [math.sqrt(v[0]), math.sqrt(v[1]), math.degrees(math.sqrt(v[2]))]


def _std_from_config(s: list[float]) -> tuple[float, float, float]:
    return (s[0] ** 2, s[1] ** 2, math.radians(s[2]) ** 2)


#: A (3,) pose in (m, m, rad) shown in the config as [x_m, y_m, phi_deg].
POSE_M_M_DEG = Shown("m, m, deg", _pose_to_config, _pose_from_config)
#: A (3,) variance diagonal in (m^2, m^2, rad^2) shown as standard deviations [m, m, deg].
STD_M_M_DEG = Shown("m, m, deg", _std_to_config, _std_from_config)
InputKind = Literal["odometry", "landmarks", "set_pose"]


@dataclass(frozen=True)
class OdometryInput:
    """Wheel odometry sample.

    Attributes:
        stamp_ns: sample time.
        speed_mps: speed of the encoder wheel (``is_encoder_wheel``) or of the
            rear-axle centre.
        steer_rad: steering angle, positive left.
        is_encoder_wheel: convert to the rear-axle speed with
            :func:`protocol.kinematics.axle_speed_mps` (either side) when True.
    """

    stamp_ns: int
    speed_mps: float
    steer_rad: float
    is_encoder_wheel: bool = True


@dataclass(frozen=True)
class LandmarksInput:
    """Landmark observations of one scan in the laser frame.

    Attributes:
        stamp_ns: scan time.
        range_m: (M,) ranges; bearing_rad: (M,) bearings (CCW from laser x).
        cov_rb: (M, 2, 2) range/bearing covariances, or None for the configured R.
    """

    stamp_ns: int
    range_m: np.ndarray
    bearing_rad: np.ndarray
    cov_rb: np.ndarray | None = None


@dataclass(frozen=True)
class SetPoseInput:
    """Re-initialise the pose: (3,) ``pose`` and (3, 3) ``cov`` at ``stamp_ns``."""

    stamp_ns: int
    pose: np.ndarray
    cov: np.ndarray


@dataclass(frozen=True)
class PoseEstimate:
    """One output of the localizer.

    Attributes:
        stamp_ns: time the pose refers to.
        pose: (3,) laser-point pose ``[x_m, y_m, phi_rad]``; cov: (3, 3).
        status: tracking / dead_reckoning / lost.
        status_reason: the evidence behind the status (e.g. ``no_match``,
            ``nis_window``, ``position_std``, ``diverged_reset``).
        source: ``odometry`` (after a prediction) or ``update`` (after a scan).
        nis: NIS of each update of this scan (empty for odometry outputs).
        matched: landmarks used in this scan; rejected: observations not used.
        flags: event names of this step (e.g. ``odometry_gap``, ``diverged_reset``).
    """

    stamp_ns: int
    pose: np.ndarray
    cov: np.ndarray
    status: Status
    status_reason: str
    source: str
    nis: tuple[float, ...] = ()
    matched: int = 0
    rejected: int = 0
    flags: tuple[str, ...] = ()


@dataclass(frozen=True)
class LocalizerConfig:
    """Localizer parameters (units in the names; thresholds as probabilities/seconds).

    The defaults are the deployed filter: ``Localizer()`` runs what ``natnav localizer``
    and ``natnav eval`` run; a deploy profile sets only what differs per deployment
    (the start pose). Each field's unit and meaning is in its declaration; the config
    keys are listed by ``natnav localizer --help`` and docs/localizer.md.

    Attributes:
        geometry: vehicle geometry (L, encoder side and H, a, b); default: the
            profile ``protocol.vehicle.DEFAULT_PROFILE`` (the node loads ``vehicle_profile``).
        process_noise: control noise of the prediction.
        observation_noise: range/bearing noise used when a scan carries no covariance.
        map_aided: the default backend's keys (:mod:`services.localizer.mapaided`).
        gate_probability: chi-square (2 dof) probability of the association gate.
        max_range_m: observations beyond this range are ignored.
        reorder_window_s: inputs are held at least this long to be sorted by stamp
            (behind the newest stamp; a scan also waits for its odometry).
        reorder_measured: size the window from the measured lateness of the scans
            (``reorder_quantile`` of it, within ``[reorder_window_s, late_tolerance_s]``).
        reorder_quantile: quantile of the scans' lateness behind the newest odometry.
        scan_hold_s: a scan waiting for its odometry is released after this much
            arrival time (``Localizer.release_held``; the odometry stopped).
        late_tolerance_s: a landmarks input up to this much older than what was
            processed is not dropped: its points are moved into the current laser frame
            with the odometry motion since its stamp (flag ``late_scan_compensated``);
            0 drops every late input.
        odometry_gap_s: an odometry interval longer than this is flagged.
        odometry_timeout_s: no odometry for this long means dead reckoning is stale.
        max_speed_mps / max_steer_rad: odometry beyond these is rejected (held).
        max_accel_mps2, speed_jump_tolerance_mps: a speed change larger than
            ``max_accel * dt + tolerance`` since the last accepted sample is a spike.
        moving_speed_mps: the no-match timers run only while faster than this (a
            standing vehicle does not drift).
        tracking_timeout_s: no match for this long (moving) -> dead_reckoning.
        lost_after_s: no match for this long (moving) -> lost.
        lost_pos_std_m: position std (sqrt of the larger eigenvalue) above this -> lost.
        nis_window_s: window of the NIS consistency check.
        nis_window_min: minimum updates in the window before it is judged.
        nis_bound_probability: two-sided chi-square probability of the windowed mean.
        match_window_s: window of the matched-observation ratio check.
        match_window_min_obs: minimum observations in that window before it is judged.
        lost_match_ratio: fewer matched / observed than this in the window -> lost (a
            diverged filter stops matching what it sees; ambiguous observations are
            not counted); 0 disables the check.
        initial_pose: (3,) start pose; initial_cov: (3, 3) its covariance.
        start_trusted: the start pose is known (e.g. from DGPS, or a set-pose); False:
            it is only a guess, the localizer reports ``lost`` (``relocalizing`` while
            a relocalizer searches) and uses no landmark until a verified global fix.
        untrusted_cov: covariance published with a pose it does not trust.
        reset_cov: covariance after a divergence reset.
        gap_noise: how unseen controls grow the covariance: over a restart gap
            (:func:`services.localizer.checkpoint.bridge`) and over a stretch without
            odometry (:meth:`~services.localizer.checkpoint.GapNoise.blind_q`).
    """

    geometry: VehicleGeometry = derived("from the vehicle profile (vehicle_profile)",
                                        factory=default_geometry)
    process_noise: ProcessNoise = nested(ProcessNoise, "", "control noise Q")
    observation_noise: ObservationNoise = nested(ObservationNoise, "", "observation noise R")
    map_aided: MapAidedParams = nested(MapAidedParams, "", "the map-aided backend (map "
                                       "landmarks' errors in the state, SLAM past the edge)")
    gate_probability: float = param(0.99, "probability", "chi-square (2 dof) probability of "
                                    "the association gate", gt=0.0, lt=1.0)
    max_range_m: float = param(30.0, "m", "observations beyond this range are ignored",
                               gt=0.0)
    reorder_window_s: float = param(
        0.0, "s", "inputs are held at least this long to be sorted by stamp (behind the "
        "newest stamp); with reorder_measured the window grows to the measured lateness of "
        "the scans; a scan later than the window is moved by odometry (late_tolerance_s)",
        ge=0.0)
    reorder_measured: bool = param(
        True, "", "size the reorder window from the measured lateness of the scans behind the "
        "newest odometry (reorder_quantile of it, at most late_tolerance_s): scans are then "
        "used at their own stamp rather than moved by the odometry since then; the "
        "odometry waits that long")
    reorder_quantile: float = param(0.95, "probability", "quantile of the scans' lateness "
                                    "that sizes the measured window", gt=0.0, le=1.0)
    scan_hold_s: float = param(
        0.5, "s", "a scan waiting for its odometry (it arrived ahead of it: the CAN path "
        "slower than the laser's) is used after this much arrival time without it", gt=0.0)
    late_tolerance_s: float = param(
        0.3, "s", "a landmarks input up to this much older than what was processed is moved "
        "into the current laser frame with the odometry since its stamp and used; 0 drops "
        "every late input", ge=0.0)
    odometry_gap_s: float = param(0.1, "s", "an odometry interval longer than this is "
                                  "flagged odometry_gap", gt=0.0)
    odometry_timeout_s: float = param(0.5, "s", "no odometry for this long: dead reckoning "
                                      "is stale (odometry_timeout)", gt=0.0)
    max_speed_mps: float = param(20.0, "m/s", "odometry faster than this is rejected (the "
                                 "previous controls are held)", gt=0.0)
    max_steer_rad: float = param(0.8, "rad", "odometry steering beyond this is rejected",
                                 gt=0.0)
    max_accel_mps2: float = param(15.0, "m/s^2", "a speed change larger than max_accel * dt "
                                  "+ speed_jump_tolerance_mps since the last accepted sample "
                                  "is a spike (rejected)", gt=0.0)
    speed_jump_tolerance_mps: float = param(0.5, "m/s", "allowance of the spike test",
                                            ge=0.0)
    moving_speed_mps: float = param(0.2, "m/s", "the no-match timers run only while faster "
                                    "than this (a standing vehicle does not drift)", ge=0.0)
    tracking_timeout_s: float = param(2.0, "s", "no match for this long while moving -> "
                                      "dead_reckoning", gt=0.0)
    lost_after_s: float = param(15.0, "s", "no match for this long while moving -> lost",
                                gt=0.0)
    lost_pos_std_m: float = param(2.0, "m", "position std (sqrt of the larger eigenvalue) "
                                  "above this -> lost; raise it for SLAM without a map, where "
                                  "the absolute uncertainty grows by design", gt=0.0)
    nis_window_s: float = param(5.0, "s", "window of the NIS consistency check", gt=0.0)
    nis_window_min: int = param(10, "updates", "fewest updates in the window before it is "
                                "judged", ge=1)
    nis_bound_probability: float = param(0.999, "probability", "two-sided chi-square "
                                         "probability of the windowed mean NIS (above the "
                                         "bound -> lost)", gt=0.0, lt=1.0)
    match_window_s: float = param(10.0, "s", "window of the matched-observation ratio check",
                                  gt=0.0)
    match_window_min_obs: int = param(20, "observations", "fewest observations in that window "
                                      "before it is judged", ge=1)
    lost_match_ratio: float = param(
        0.4, "", "fewer matched / observed than this in the window -> lost (a diverged filter "
        "stops matching what it sees; ambiguous observations are not counted); 0 disables. "
        "It depends on the extractor: 0.4 for CSS, 0.1 for natnav eval's simple one",
        ge=0.0, le=1.0)
    initial_pose: tuple[float, float, float] = param(
        (0.0, 0.0, 0.0), "m, m, rad", "start pose of the laser point [x_m, y_m, phi]",
        shown=POSE_M_M_DEG)
    initial_cov: tuple[float, float, float] = param(
        (0.1**2, 0.1**2, math.radians(2.0) ** 2), "m^2, m^2, rad^2", "standard deviations of "
        "the start pose", key="initial_std", shown=STD_M_M_DEG, ge=0.0)
    start_trusted: bool = derived("the node's initial_pose_known (True in-process: the caller "
                                  "gave the start pose)", default=True)
    untrusted_cov: tuple[float, float, float] = param(
        (100.0**2, 100.0**2, math.pi**2), "m^2, m^2, rad^2", "standard deviations published "
        "with a pose the localizer does not trust (no known start, a checkpoint too old)",
        key="untrusted_std", shown=STD_M_M_DEG, gt=0.0)
    reset_cov: tuple[float, float, float] = param(
        (5.0**2, 5.0**2, math.radians(30.0) ** 2), "m^2, m^2, rad^2", "standard deviations "
        "of the pose after a divergence reset", key="reset_std", shown=STD_M_M_DEG, ge=0.0)
    gap_noise: GapNoise = nested(GapNoise, "gap_", "how unseen controls grow the covariance "
                                 "(a restart gap, a stretch without odometry)")


@dataclass
class LocalizerStats:
    """Counters published with the health of the localizer."""

    odometry: int = 0
    scans: int = 0
    matched: int = 0
    rejected: int = 0
    ambiguous: int = 0
    dropped_late: int = 0
    held_released: int = 0
    late_compensated: int = 0
    odometry_gaps: int = 0
    odometry_timeouts: int = 0
    blind_predictions: int = 0
    odometry_rejected: int = 0
    resets: int = 0
    set_poses: int = 0
    relocalized: int = 0
    verify_failed: int = 0
    resumed: int = 0
