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
  gateway's odometry and scans in stamp order (as the services do over Zenoh), through
  the one offline replay loop (:mod:`services.scoring.replay`);
- :func:`score`: poses against the simulator's truth of the live run (the one scorer,
  :mod:`services.scoring.metrics`).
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
from services.gateway.app import DEFAULTS, Gateway
from services.localizer.core import Localizer, PoseEstimate
from services.localizer.mapview import MapView
from services.localizer.node import defaults as localizer_defaults
from services.localizer.node import localizer_config
from services.mapper.build import BuildParams, PosedScan, build_map
from services.runtime.config import Config, flatten
from services.runtime.health import HealthState
from services.scoring.metrics import RunRecord, Track, Truth
from services.scoring.metrics import score as score_run
from services.scoring.replay import (
    PersistentExtractor,
    RunInputs,
    extract_features,
    replay_steps,
)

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
    inputs = RunInputs.from_messages(odometry, [s for _, s in scans])
    feats = extract_features(inputs, PersistentExtractor(params))
    posed = [PosedScan(scan.header.stamp_ns, run.scan_pose[k], f.range_m, f.bearing_rad, f.kind)
             for (k, scan), f in zip(scans, feats, strict=True) if f is not None]
    built = build_map(posed, BuildParams())
    return MapView.from_arrays(built.xy_m, built.cov_m2, built.ids)


def localize(odometry: Sequence[Odometry], scans: Sequence[LaserScan], view: MapView,
             initial_pose: tuple[float, float, float],
             params: CssParams | None = None) -> list[PoseEstimate]:
    """The extractor service and the localizer core over the gateway's messages.

    The offline replay loop (:mod:`services.scoring.replay`): inputs merged by their
    gateway stamp (odometry before a scan of the same stamp); the extractor's landmark
    message of each scan goes to the localizer at once, as the localizer service would
    receive it. Returns every pose the localizer released.
    """
    cfg = replace(localizer_config(Config("localizer", localizer_defaults(), {})),
                  initial_pose=initial_pose, start_trusted=True, reorder_window_s=0.0)
    loc = Localizer(cfg, map_view=view)
    inputs = RunInputs.from_messages(odometry, scans)
    feats = extract_features(inputs, PersistentExtractor(params))
    out: list[PoseEstimate] = []
    for _ in replay_steps(inputs, loc, feats, out):
        pass
    return out


@dataclass(frozen=True)
class TrialScore:
    """The trial's figures (``natnav hil --json`` ``trial``), from the one scorer.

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
    """Score poses against the truth (N,) stamps, (N, 3) ``[x_m, y_m, phi_rad]``
    (:func:`services.scoring.metrics.score`, keys of :data:`ALIASES` ``hil``)."""
    s = score_run(RunRecord(Track.from_estimates(poses),
                            Truth.from_poses(truth_stamp_ns, truth_pose))).to_json("hil")
    nan = math.nan
    return TrialScore(
        peak_pos_m=s["peak_pos_m"] if s["peak_pos_m"] is not None else nan,
        rms_pos_m=s["rms_pos_m"] if s["rms_pos_m"] is not None else nan,
        peak_heading_deg=s["peak_heading_deg"] if s["peak_heading_deg"] is not None else nan,
        rms_heading_deg=s["rms_heading_deg"] if s["rms_heading_deg"] is not None else nan,
        samples=int(s["samples"]),
        updates=int(s["updates"]),
        matched_per_update=s["matched_per_update"] if s["matched_per_update"] is not None
        else 0.0,
    )
