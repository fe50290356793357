"""A predictor as the backend evaluation's forecaster and source of learned velocity priors (ROS-free).

After each update the tracked pedestrians' histories are read from the backend's window
(:func:`dynoslam_backend.priors.track_histories`) and forecast; the first step becomes the next update's
velocity prior (:func:`dynoslam_backend.priors.velocity_priors`).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

from dynoslam_backend.priors import PriorConfig, track_histories, velocity_priors
from dynoslam_backend.slam import DynamicSlam, StepEstimate
from dynoslam_common.forecasts import PedestrianForecast
from dynoslam_common.models import ModelName
from dynoslam_experiments.slam_evaluation import StepForecasts
from dynoslam_predictor.histories import history_length
from dynoslam_predictor.interface import History, Predictor


@dataclass
class LearnedForecaster:
    """Forecasts of ``predictor`` (``num_samples`` Monte-Carlo samples if it is stochastic) and their priors."""

    predictor: Predictor
    dt: float = 0.1  # [s] the model's step
    horizon: int = 20
    num_samples: int = 32
    priors: PriorConfig = field(default_factory=PriorConfig)
    seed: int = 0

    @property
    def stochastic(self) -> bool:
        return ModelName.parse(self.predictor.name).stochastic

    def __call__(self, slam: DynamicSlam, estimate: StepEstimate, step_dt: float) -> StepForecasts:
        tracks = track_histories(slam, estimate, history_length(self.predictor))
        if tracks is None:
            return StepForecasts({})
        history = History(tracks.positions, self.dt, tracks.robot)
        samples = self.num_samples if self.stochastic else 0
        forecast = self.predictor.predict(history, self.horizon, samples, self.seed + estimate.step)
        first_covariances = forecast.covariances[:, 0] if self.stochastic else None
        priors = velocity_priors(
            tracks.ids, tracks.positions[:, -2:], forecast.means[:, 0], first_covariances, self.dt, self.priors
        )
        forecasts = {p: (forecast.means[row], forecast.covariances[row]) for row, p in enumerate(tracks.ids)}
        return StepForecasts({p: f for p, f in forecasts.items() if p in priors}, priors)


def make_learned_forecaster(
    model: str, num_samples: int = 32, threads: int = 1, priors: PriorConfig | None = None
) -> LearnedForecaster:
    """The shipped ``model`` ('cvm', 'mlp', 'gat', 'gat_stochastic', 'gat_flow') as a forecaster whose velocity
    priors follow ``priors``; torch on ``threads``."""
    import torch

    from dynoslam_predictor.service import make_predictor

    torch.set_num_threads(threads)
    return LearnedForecaster(make_predictor(model), num_samples=num_samples, priors=priors or PriorConfig())


def make_planner_forecaster(
    model: str, num_samples: int = 32, dt: float = 0.1, threads: int = 1, mean_only: bool = False
):
    """The shipped ``model`` as the closed loop's forecaster: perceived histories -> one obstacle each.

    ``mean_only`` drops the covariances (the planner then keeps only the radii clear of the means).
    """
    import torch

    from dynoslam_predictor.service import ForecastService, ServiceConfig, make_predictor

    torch.set_num_threads(threads)
    service = ForecastService(make_predictor(model, dt=dt), ServiceConfig(num_samples=num_samples))

    def forecast(ids: list[int], histories, robot, horizon: int) -> list[PedestrianForecast]:
        _, forecasts, _ = service.forecast(ids, History(histories, dt, robot), horizon)
        return [replace(f, covariances=0.0 * f.covariances) if mean_only else f for f in forecasts]

    return forecast
