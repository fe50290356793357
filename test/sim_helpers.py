"""Helpers shared by the simulator tests (test_sim_*.py): hand-built scenarios and measurements."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from dynoslam_sim.scenario import Scenario
from dynoslam_sim.simulation import Simulation, SimulationConfig
from dynoslam_sim.waypoints import FixedRoutes, WaypointTracker

MASS = 70.0  # [kg], pyminisim default
RADIUS = 0.3  # [m], pyminisim default
ROBOT_RADIUS = 0.35  # [m]
FAR_AWAY = (-1000.0, -1000.0, 0.0)
"""A robot pose far from every hand-built scene, so that it cannot matter."""


def make_scenario(
    positions: Sequence[Sequence[float]],
    headings: Sequence[float],
    desired_speed: float | Sequence[float] = 1.2,
    relaxation_time: float = 0.2,
    robot_start: tuple[float, float, float] = FAR_AWAY,
    robot_goal: tuple[float, float] | None = None,
) -> Scenario:
    """A hand-built scenario with pyminisim's default pedestrians (70 kg, 0.3 m)."""
    points = np.asarray(positions, dtype=float).reshape(-1, 2)
    count = len(points)
    return Scenario(
        seed=0,
        positions=points,
        headings=np.asarray(headings, dtype=float).reshape(count),
        desired_speeds=np.broadcast_to(np.asarray(desired_speed, dtype=float), (count,)).copy(),
        masses=np.full(count, MASS),
        radii=np.full(count, RADIUS),
        relaxation_time=relaxation_time,
        robot_start=robot_start,
        robot_goal=robot_goal if robot_goal is not None else (robot_start[0] + 1000.0, robot_start[1]),
        robot_radius=ROBOT_RADIUS,
        world_half_size=5.0,
    )


class ArrivalRecorder:
    """Wraps a waypoint tracker and records the physics step at which each pedestrian first became steady.

    ``Simulation.physics_step`` calls ``update`` exactly once per step, so the call count is the step index.
    """

    def __init__(self, inner: WaypointTracker) -> None:
        self.inner = inner
        self.calls = 0
        self.arrival_step: np.ndarray | None = None

    @property
    def current(self) -> np.ndarray:
        """The wrapped tracker's current waypoints."""
        return self.inner.current

    def update(self, positions: np.ndarray) -> np.ndarray:
        """Delegate, and remember the first steady step of every pedestrian."""
        self.calls += 1
        steady = self.inner.update(positions)
        if self.arrival_step is None:
            self.arrival_step = np.full(len(positions), -1)
        self.arrival_step[(self.arrival_step < 0) & steady] = self.calls
        return steady

    def arrival_times(self, dt: float) -> np.ndarray:
        """First steady time per pedestrian [s]; NaN for those who never arrived."""
        steps = self.arrival_step if self.arrival_step is not None else np.full(len(self.current), -1)
        return np.where(steps > 0, steps * dt, np.nan)


def fixed_route_simulation(
    scenario: Scenario, goals: Sequence[Sequence[float]], config: SimulationConfig
) -> tuple[Simulation, ArrivalRecorder]:
    """A simulation in which pedestrian i walks to ``goals[i]`` and stops there (FixedRoutes, loop off)."""
    recorder = ArrivalRecorder(FixedRoutes([np.asarray(goal, dtype=float).reshape(1, 2) for goal in goals]))
    return Simulation(scenario, config, waypoints=recorder), recorder


def head_on_simulation(
    offset: float, physics_dt: float = 0.01, steps_per_tick: int = 10, length: float = 8.0
) -> tuple[Simulation, ArrivalRecorder]:
    """Two pedestrians walking towards each other over ``length`` m, lanes ``offset`` m apart; robot invisible."""
    half = 0.5 * length
    scenario = make_scenario([[-half, 0.0], [half, offset]], [0.0, np.pi])
    config = SimulationConfig(physics_dt=physics_dt, steps_per_tick=steps_per_tick, robot_visible=False)
    return fixed_route_simulation(scenario, [[half, 0.0], [-half, offset]], config)


def speeds(velocity: np.ndarray) -> np.ndarray:
    """Norm of each row of an (N, 2) velocity array."""
    return np.hypot(velocity[:, 0], velocity[:, 1])


def lateral_speeds(velocity: np.ndarray, heading: np.ndarray) -> np.ndarray:
    """Body-frame lateral speed v . o_hat, with o_hat = (-sin theta, cos theta)."""
    return velocity[:, 1] * np.cos(heading) - velocity[:, 0] * np.sin(heading)


def pair_distance(positions: np.ndarray) -> float:
    """Centre distance between the first two rows."""
    return float(np.hypot(*(positions[0] - positions[1])))
