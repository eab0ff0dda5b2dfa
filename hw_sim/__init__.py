"""hw_sim: a simulated utility vehicle, its world and its sensors, on natnav's real wire protocols.

Public API::

    from hw_sim import load_scenario, simulate, Run, ScenarioError, load_dataset
    run = simulate(load_scenario("paper_trial"))   # arrays in memory (see Run)
    run.ranges_m, run.scan_pose, run.odometry, run.gps_xy_m, run.corners_xy

Scenario format: docs/scenarios.md. Command line: ``natnav sim`` (:mod:`hw_sim.cli`).
"""

from hw_sim.dataset import load_dataset
from hw_sim.errors import DatasetError, HwSimError, ScenarioError, TransportError
from hw_sim.scenario import Scenario, load_scenario, scenario_from_dict
from hw_sim.sim import Run, simulate, trajectory

__all__ = [
    "DatasetError",
    "HwSimError",
    "Run",
    "Scenario",
    "ScenarioError",
    "TransportError",
    "load_dataset",
    "load_scenario",
    "scenario_from_dict",
    "simulate",
    "trajectory",
]
