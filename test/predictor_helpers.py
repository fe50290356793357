"""Test-only: simulated episodes as ``Trajectories`` (go-to-goal robot), for the predictor tests."""

from __future__ import annotations

import numpy as np

from dynoslam_predictor.interface import Trajectories
from dynoslam_sim.controller import GoToGoalController
from dynoslam_sim.scenario import generate_scenario
from dynoslam_sim.simulation import Simulation, SimulationConfig, Status


def simulate_trajectories(seed: int, max_duration: float = 25.0, num_pedestrians: int | None = None) -> Trajectories:
    """Run one episode and log ground-truth pedestrian and robot positions every tick."""
    scenario = generate_scenario(seed, num_pedestrians=num_pedestrians)
    sim = Simulation(scenario, SimulationConfig(max_duration=max_duration))
    controller = GoToGoalController()
    positions, robot = [], []
    while True:
        truth = sim.observe().ground_truth
        positions.append(truth.positions)
        robot.append(truth.robot_pose[:2])
        if sim.status is not Status.RUNNING:
            break
        sim.advance(*controller.command(*truth.robot_pose, scenario.robot_goal))
    return Trajectories(np.array(positions), truth.ids.copy(), sim.tick_period_ns * 1e-9, np.array(robot))
