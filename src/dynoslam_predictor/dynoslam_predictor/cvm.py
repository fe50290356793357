"""The constant-velocity predictor (numpy only).

Kept apart from the learned models so that a node running CVM (the soak's restart, a user without weights)
never imports torch: torch's import alone took 0.8 s of the predictor's 0.94 s import on an idle host
(``python -X importtime``, Dec 24), several times that on a loaded one or with cold caches.
"""

from __future__ import annotations

import numpy as np

from dynoslam_common.forecasts import constant_velocity
from dynoslam_common.models import ModelName
from dynoslam_predictor.interface import ForecastBatch, History


def last_velocities(positions: np.ndarray, dt: float, steps: int = 1) -> np.ndarray:
    """(P, 2) mean velocity over the last ``steps`` finite displacements of each track (at least one exists)."""
    displacements = np.diff(positions[:, -(steps + 1) :], axis=1) / dt
    finite = np.isfinite(displacements).all(axis=2, keepdims=True)
    total = np.where(finite, displacements, 0.0).sum(axis=1)
    return total / np.maximum(finite.sum(axis=1), 1)


class CvmPredictor:
    """Constant velocity; with ``acceleration_density`` q > 0 the covariance of a white-acceleration CV model."""

    name = ModelName.CVM
    regions = None  # no fitted coverage regions: its covariance is the model's, not calibrated on data

    def __init__(self, velocity_steps: int = 1, acceleration_density: float = 0.0) -> None:
        self.velocity_steps = velocity_steps
        self.acceleration_density = acceleration_density

    def predict(self, history: History, horizon: int, num_samples: int = 0, seed: int = 0) -> ForecastBatch:
        """Extrapolate the last velocity; samples (if asked) are drawn from the Gaussian forecast."""
        now = history.positions[:, -1]
        velocity = last_velocities(history.positions, history.dt, self.velocity_steps)
        means, covariances = constant_velocity(now, velocity, horizon, history.dt, self.acceleration_density)
        variance = covariances[0, :, 0, 0] if len(now) else np.zeros(horizon)
        samples = None
        if num_samples > 0:
            noise = np.random.default_rng(seed).standard_normal((num_samples, *means.shape))
            samples = means[None] + noise * np.sqrt(variance)[None, None, :, None]
        return ForecastBatch(means=means, covariances=covariances, samples=samples)
