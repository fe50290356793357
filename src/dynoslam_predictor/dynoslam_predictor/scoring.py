"""Offline scores of any sampling predictor through the ``Predictor`` protocol (ROS-free).

The card metrics (``evaluation.evaluate``) roll a ``MotionNet`` out directly; a model with another structure (the
flow head, ``flow.py``) has no rollout, so the comparison of generative predictors calls ``Predictor.predict``
on every window, as the service does, and scores its ``ForecastBatch``: ADE/FDE of the mean, best of the N
samples, and per metric step the RMSE, the 1/2/3-sigma coverage, the Gaussian NLL and the energy score of the
published ellipse (``calibration.step_scores``, the calibration pages' definitions).

Window ``row`` is forecast with seed ``seed + row``, so two models see the same windows with the same seeds and a
re-run gives the same numbers.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass

import numpy as np

from dynoslam_predictor.calibration import IDEAL, LEVELS, TOLERANCE, step_scores
from dynoslam_predictor.evaluation import WindowSource, metric_steps
from dynoslam_predictor.interface import History, Predictor

LOWER_IS_BETTER = ('ade', 'fde', 'best_ade', 'best_fde', 'rmse', 'nll', 'energy')
"""Scores where the smaller value is the better one (coverage: the one closer to the Gaussian's share)."""


@dataclass(frozen=True)
class StepResult:
    """Scores of the forecasts at one metric step."""

    forecasts: int  # pedestrians whose position at the step is known
    rmse: float  # [m] of the mean
    coverage: dict[int, float]  # k -> share of truths inside the k-sigma ellipse
    nll: float  # [nats] Gaussian NLL of the truth
    energy: float  # [m] energy score of the Gaussian


@dataclass(frozen=True)
class SampleScores:
    """One predictor's scores on a set of windows."""

    model: str
    windows: int
    pedestrians: int  # forecasts (pedestrian, window) with at least one known future step
    samples: int  # N per forecast
    ade: float  # [m] of the mean over every known future step
    fde: float  # [m] of the mean at the last step
    best_ade: float  # [m] per forecast, the smallest ADE among the N samples, averaged
    best_fde: float  # [m] the same at the last step
    sample_mean_ade: float  # [m] ADE of the samples' average (the flow's centre is its learned mean instead)
    steps: dict[str, StepResult]  # by metric time ('1.0s')

    def to_dict(self) -> dict:
        """JSON-able form (model card, ``--json``)."""
        return asdict(self)

    def value(self, metric: str, label: str | None = None) -> float:
        """A scalar by name: 'ade', 'fde', 'best_ade', 'best_fde', or with ``label`` 'rmse', 'nll', 'energy',
        'coverage_1' .. 'coverage_3'."""
        if label is None:
            return float(getattr(self, metric))
        step = self.steps[label]
        if metric.startswith('coverage_'):
            return step.coverage[int(metric.removeprefix('coverage_'))]
        return float(getattr(step, metric))


def score(
    predictor: Predictor,
    windows: WindowSource,
    rows: np.ndarray,
    times: Sequence[float],
    num_samples: int,
    seed: int = 0,
    model: str | None = None,
) -> SampleScores:
    """Scores of ``predictor`` with ``num_samples`` samples on the windows ``rows`` (every pedestrian whose last
    two positions are known is forecast; each known future step is scored)."""
    horizon, dt = windows.horizon, windows.dt
    steps = metric_steps(times, dt, horizon)
    distances, finals, best, best_final, sample_mean, forecasts = [], [], [], [], [], 0
    errors: dict[str, list[np.ndarray]] = {label: [] for label in steps}
    covariances: dict[str, list[np.ndarray]] = {label: [] for label in steps}
    for row in rows:
        past, future, robot = windows.window(int(row))
        present = np.isfinite(past[:, -2:]).all(axis=(1, 2))
        known = np.isfinite(future).all(axis=2) & present[:, None]  # (A, T)
        forecast_rows = known.any(axis=1)
        if not forecast_rows.any():
            continue
        history = History(np.asarray(past[present], dtype=float), dt, None if robot is None else np.asarray(robot))
        forecast = predictor.predict(history, horizon, num_samples, seed + int(row))
        chosen = forecast_rows[present]
        forecasts += int(chosen.sum())
        truth, mask = np.asarray(future[present][chosen], dtype=float), known[present][chosen]
        means, cov = forecast.means[chosen], forecast.covariances[chosen]
        distance = np.linalg.norm(means - np.nan_to_num(truth), axis=-1)  # (E, T)
        distances.append(distance[mask])
        finals.append(distance[mask[:, -1], -1])
        if forecast.samples is not None:
            samples = forecast.samples[:, chosen]
            sample_distance = np.linalg.norm(samples - np.nan_to_num(truth), axis=-1)  # (N, E, T)
            per_sample = (sample_distance * mask).sum(axis=2) / mask.sum(axis=1)  # (N, E)
            best.append(per_sample.min(axis=0))
            best_final.append(sample_distance[:, mask[:, -1], -1].min(axis=0))
            average = np.linalg.norm(samples.mean(axis=0) - np.nan_to_num(truth), axis=-1)
            sample_mean.append(average[mask])
        for label, step in steps.items():
            at = mask[:, step - 1]
            errors[label].append(truth[at, step - 1] - means[at, step - 1])
            covariances[label].append(cov[at, step - 1])
    if not distances:
        raise ValueError('no window with a known future')

    def mean(parts: list[np.ndarray]) -> float:
        return float(np.concatenate(parts).mean()) if parts else float('nan')

    results = {}
    for label in steps:
        e, c = np.concatenate(errors[label]), np.concatenate(covariances[label])
        scores = step_scores(e, c)
        results[label] = StepResult(len(e), float(np.sqrt((e**2).sum(axis=1).mean())), scores.coverage,
                                    scores.nll, scores.energy)
    return SampleScores(
        model=str(model or predictor.name),
        windows=len(rows),
        pedestrians=forecasts,
        samples=num_samples,
        ade=mean(distances),
        fde=mean(finals),
        best_ade=mean(best),
        best_fde=mean(best_final),
        sample_mean_ade=mean(sample_mean),
        steps=results,
    )


def better(metric: str, first: float, second: float) -> int:
    """0 if ``first`` is the better value of ``metric``, 1 if ``second`` is, -1 on a tie (or a NaN).

    Lower is better for ``LOWER_IS_BETTER``; for 'coverage_k' the value closer to the Gaussian's share IDEAL[k].
    """
    if not (np.isfinite(first) and np.isfinite(second)) or first == second:
        return -1
    if metric.startswith('coverage_'):
        ideal = IDEAL[int(metric.removeprefix('coverage_'))]
        first, second = abs(first - ideal), abs(second - ideal)
        if first == second:
            return -1
    elif metric not in LOWER_IS_BETTER:
        raise ValueError(f'unknown metric {metric}')
    return 0 if first < second else 1


def calibrated(result: StepResult, tolerance: float = TOLERANCE) -> dict[int, bool]:
    """Per level k: the coverage within ``tolerance`` of the Gaussian's share (the project's calibration goal)."""
    return {k: abs(result.coverage[k] - IDEAL[k]) <= tolerance for k in LEVELS}
