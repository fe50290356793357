"""What every predictor consumes and produces, and the trajectory format shared by the simulated dataset and
ETH/UCY (ROS-free).

``Trajectories`` is one scene on a regular time grid: training reads it, the simulated dataset and the ETH/UCY
loader produce it. ``History`` is what a predictor sees at one instant (never anything after it), ``ForecastBatch``
what it returns.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Protocol

import numpy as np

from dynoslam_common.forecasts import PedestrianForecast

if TYPE_CHECKING:
    from dynoslam_predictor.calibration import CoverageRegions

WEIGHTS_DIR = Path(__file__).resolve().parent / 'weights'
"""The shipped weights and model cards (the ETH/UCY folds' in its ``ethucy_<fold>`` directories)."""


@dataclass(frozen=True)
class Trajectories:
    """Positions of every pedestrian of one scene on a regular grid of period ``dt``."""

    positions: np.ndarray  # (S, A, 2) [m], world frame; NaN where the pedestrian is absent
    ids: np.ndarray  # (A,) pedestrian ids
    dt: float  # [s]
    robot: np.ndarray | None = None  # (S, 2) robot positions [m]; None in real data (no robot)


@dataclass(frozen=True)
class History:
    """The last H + 1 positions (oldest first, the last is now) of the pedestrians to predict."""

    positions: np.ndarray  # (P, H + 1, 2) [m]; NaN before a track starts (at least the last two are finite)
    dt: float  # [s]
    robot: np.ndarray | None = None  # (H + 1, 2) [m] the robot's last positions, or None


@dataclass(frozen=True)
class ForecastBatch:
    """A model's output for P pedestrians at once: per-step mean and full covariance, and the samples behind them.

    The batch is what the networks produce in one call; :meth:`pedestrian` cuts it into the one forecast
    type the graph exchanges (:class:`dynoslam_common.forecasts.PedestrianForecast`).
    """

    means: np.ndarray  # (P, T, 2) [m]
    covariances: np.ndarray  # (P, T, 2, 2) [m^2]; zeros for a deterministic forecast
    samples: np.ndarray | None = None  # (N, P, T, 2) [m] Monte-Carlo rollouts, or None

    def pedestrian(self, row: int, pedestrian: int, dt: float) -> PedestrianForecast:
        """Row ``row`` of the batch as the forecast of track ``pedestrian`` (steps of ``dt`` s)."""
        return PedestrianForecast(pedestrian, dt, self.means[row], self.covariances[row])


class Predictor(Protocol):
    """A motion model: CVM, MLP, GAT or stochastic GAT."""

    name: str
    regions: CoverageRegions | None  # split-conformal radii of its published covariance (the card's), or None

    def predict(self, history: History, horizon: int, num_samples: int = 0, seed: int = 0) -> ForecastBatch:
        """Forecast ``horizon`` steps of ``history.dt``; ``num_samples`` > 0 asks for Monte-Carlo samples."""
        ...
