"""The shortened paper trial of the HIL suite: scenario, map, cores and score.

The live half (hw_sim's sinks into the real gateway, at real time) is in
``tests/hil/test_trial.py``; this module holds what runs before and after it, all
in-process and free of I/O:

- :func:`trial_scenario`: the paper's trial (``hw_sim/scenarios/paper_trial.toml``)
  cut to its first seconds of drive, laser at 5 Hz, CAN at the scenario's 40 Hz;
- :func:`mapping_view`: the offline mapping run (the same scenario with another noise
  seed, simulated by ``hw_sim.sim.simulate``), its CAN frames and LMS telegrams
  decoded by the gateway's own ingest cores, landmarks from the extractor service
  (CSS + persistence), posed at the simulator's true laser pose of each scan and
  clustered by ``services.mapper.build.build_map``;
- :func:`localize`: the extractor service and the localizer core consuming the
  gateway's odometry and scans in stamp order (as the services do over Zenoh);
- :func:`score`: poses against the simulator's truth of the live run.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np

from hw_sim.scenario import DEFAULT_SCENARIO, LaserSpec, Scenario, load_scenario
from hw_sim.sim import Run, simulate
from protocol.lms import encode_datagram
from protocol.messages import LaserScan, Odometry
from services.extractor.params import CssParams
from services.extractor.service import ExtractorService
from services.gateway.app import DEFAULTS, Gateway
from services.localizer.core import LandmarksInput, Localizer, OdometryInput, PoseEstimate
from services.localizer.mapview import MapView
from services.localizer.node import defaults as localizer_defaults
from services.localizer.node import localizer_config
from services.mapper.build import BuildParams, PosedScan, build_map
from services.runtime.config import Config, flatten
from services.runtime.health import HealthState

#: Drive of the shortened trial, simulated seconds (the paper's trial is 50 s).
TRIAL_DURATION_S = 10.0
#: Laser rate of the trial (the LMS's slowest mode: the guest's CPU keeps up with it).
TRIAL_LASER_RATE_HZ = 5.0
#: Added to the scenario's seed for the mapping run (another noise draw), as the demo.
MAPPING_SEED_OFFSET = 1000
#: The paper's figures, asserted by the [5/7] end-to-end test too.
PEAK_POS_LIMIT_M = 0.25
PEAK_HEADING_LIMIT_DEG = 2.0
#: Arbitrary host-clock origin of the offline mapping run, ns.
MAPPING_BASE_NS = 1_000_000_000_000


def trial_scenario(duration_s: float = TRIAL_DURATION_S) -> Scenario:
    """The paper's trial cut to ``duration_s`` of drive, laser at 5 Hz."""
    sc = load_scenario(DEFAULT_SCENARIO)
    laser: LaserSpec = replace(sc.laser, rate_hz=TRIAL_LASER_RATE_HZ)
    return replace(sc, duration_s=duration_s, laser=laser)


def mapping_scenario(live: Scenario) -> Scenario:
    """The mapping run: the live scenario with another noise seed."""
    return replace(live, seed=live.seed + MAPPING_SEED_OFFSET)


def offline_gateway() -> Gateway:
    """A gateway whose ingest cores decode bytes handed to them (links never started)."""
    cfg = flatten(DEFAULTS)
    cfg.update({"can.interface": "virtual", "can.channel": "hil-offline",
                "laser.transport": "udp", "laser.udp_port": 9})
    return Gateway(cfg, publish_odometry=lambda _o: None, publish_scan=lambda _s: None,
                   health=HealthState("gateway", "hil-offline", 0))


def decode_offline(run: Run, base_ns: int = MAPPING_BASE_NS
                   ) -> tuple[list[Odometry], list[tuple[int, LaserScan]]]:
    """Decode a simulated run with the gateway's ingest cores, events at ``base_ns + t_sim``.

    Returns:
        the odometry messages, and ``(scan index, scan)`` for every decoded scan.
    """
    gw = offline_gateway()
    assert gw.can is not None and gw.laser is not None
    odometry: list[Odometry] = []
    scans: list[tuple[int, LaserScan]] = []
    sched = run.schedule()
    for t_ns, stream, idx in zip(sched.t_ns.tolist(), sched.stream.tolist(),
                                 sched.index.tolist(), strict=True):
        stamp = base_ns + int(t_ns)
        if stream == 0:
            data = run.can_data[idx].tobytes()
            odometry += gw.can.feed(int(run.can_id[idx]), data, None, stamp).messages
        elif stream == 1:
            got = gw.laser.feed_datagram(encode_datagram(run.range_words[idx]), stamp).messages
            scans += [(idx, s) for s in got]
    odometry += gw.can.flush().messages
    return odometry, scans


def mapping_view(live: Scenario, params: CssParams | None = None) -> MapView:
    """The map of the offline mapping run (see the module doc)."""
    run = simulate(mapping_scenario(live))
    odometry, scans = decode_offline(run)
    svc = ExtractorService(params or CssParams())
    for msg in odometry:
        svc.on_odometry(msg)
    posed: list[PosedScan] = []
    for k, scan in scans:
        lms, _ = svc.on_scan(scan)
        if lms is None:
            continue
        posed.append(PosedScan(scan.header.stamp_ns, run.scan_pose[k], lms.range_m.astype(float),
                               lms.bearing_rad.astype(float), lms.kind.astype(np.int64)))
    built = build_map(posed, BuildParams())
    return MapView.from_arrays(built.xy_m, built.cov_m2, built.ids)


def localize(odometry: Sequence[Odometry], scans: Sequence[LaserScan], view: MapView,
             initial_pose: tuple[float, float, float],
             params: CssParams | None = None) -> list[PoseEstimate]:
    """The extractor service and the localizer core over the gateway's messages.

    Inputs are merged by their gateway stamp (odometry before a scan of the same stamp);
    the extractor's landmark message of each scan goes to the localizer at once, as the
    localizer service would receive it. Returns every pose the localizer released.
    """
    cfg = replace(localizer_config(Config("localizer", localizer_defaults(), {})),
                  initial_pose=initial_pose, reorder_window_s=0.0)
    loc = Localizer(cfg, map_view=view)
    svc = ExtractorService(params or CssParams())
    events: list[tuple[int, int, Odometry | LaserScan]] = [
        (m.header.stamp_ns, 0, m) for m in odometry] + [(s.header.stamp_ns, 1, s) for s in scans]
    events.sort(key=lambda e: (e[0], e[1]))
    out: list[PoseEstimate] = []
    for stamp, _kind, msg in events:
        if isinstance(msg, Odometry):
            svc.on_odometry(msg)
            inp = OdometryInput(stamp, float(msg.wheel_speed_mps), float(msg.steer_rad))
            out += loc.handle(stamp, "odometry", inp)
        else:
            lms, _ = svc.on_scan(msg)
            if lms is not None:
                lin = LandmarksInput(stamp, lms.range_m.astype(float),
                                     lms.bearing_rad.astype(float))
                out += loc.handle(stamp, "landmarks", lin)
    return out + loc.flush()


@dataclass(frozen=True)
class TrialScore:
    """Pose errors of the trial at the truth samples inside the pose track.

    Attributes:
        peak_pos_m, rms_pos_m: position error of the laser point, m.
        peak_heading_deg, rms_heading_deg: heading error, degrees.
        samples: truth samples scored. updates: landmark updates of the localizer.
        matched_per_update: landmarks matched per update.
    """

    peak_pos_m: float
    rms_pos_m: float
    peak_heading_deg: float
    rms_heading_deg: float
    samples: int
    updates: int
    matched_per_update: float


def score(poses: Sequence[PoseEstimate], truth_stamp_ns: np.ndarray,
          truth_pose: np.ndarray) -> TrialScore:
    """Score poses against the truth (N,) stamps, (N, 3) ``[x_m, y_m, phi_rad]``.

    The estimate is interpolated (heading unwrapped) at the truth stamps inside its span.
    """
    track = [e for e in poses if e.source in ("odometry", "update")]
    te = np.array([e.stamp_ns for e in track], dtype=np.float64)
    pe = np.array([e.pose for e in track], dtype=np.float64).reshape(-1, 3)
    tg = np.asarray(truth_stamp_ns, dtype=np.float64)
    inside = (tg >= te[0]) & (tg <= te[-1]) if len(te) else np.zeros(len(tg), dtype=bool)
    t = tg[inside]
    ex = np.interp(t, te, pe[:, 0]) - truth_pose[inside, 0]
    ey = np.interp(t, te, pe[:, 1]) - truth_pose[inside, 1]
    dphi = np.interp(t, te, np.unwrap(pe[:, 2])) - truth_pose[inside, 2]
    eh = np.degrees(np.abs(np.arctan2(np.sin(dphi), np.cos(dphi))))
    pos = np.hypot(ex, ey)
    updates = [e for e in poses if e.source == "update"]
    nan = math.nan
    return TrialScore(
        peak_pos_m=float(pos.max()) if pos.size else nan,
        rms_pos_m=float(np.sqrt(np.mean(pos**2))) if pos.size else nan,
        peak_heading_deg=float(eh.max()) if eh.size else nan,
        rms_heading_deg=float(np.sqrt(np.mean(eh**2))) if eh.size else nan,
        samples=int(pos.size),
        updates=len(updates),
        matched_per_update=float(np.mean([e.matched for e in updates])) if updates else 0.0,
    )
