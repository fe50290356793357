"""Evaluation metrics of the paper's protocol: trajectory, safety, forecast and calibration errors.

Plain numpy; positions are rows (x, y) in metres, poses rows (x, y, heading) with heading in radians.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy import stats

SIGMA_LEVELS = (1, 2, 3)
"""The k of the k-sigma ellipses whose coverage is measured."""
IDEAL_COVERAGE: dict[int, float] = {k: 1.0 - math.exp(-(k**2) / 2.0) for k in SIGMA_LEVELS}
"""Fraction of a 2-D Gaussian inside its k-sigma ellipse (key k): 39.35 / 86.47 / 98.89 %."""


@dataclass(frozen=True)
class MeanInterval:
    """A mean over independent values (episodes) with its two-sided Student-t interval.

    ``n`` counts the values that were not NaN; with fewer than 2, low = high = mean (no spread to estimate).
    """

    mean: float
    low: float
    high: float
    n: int
    confidence: float = 0.95

    @property
    def finite(self) -> bool:
        """The mean is a number (NaN: no value at all)."""
        return math.isfinite(self.mean)


@dataclass(frozen=True)
class Percentiles:
    """Median, 95th percentile and maximum of pooled samples (latencies, in the unit the field name gives)."""

    median: float
    p95: float
    max: float

    @classmethod
    def of(cls, values: Sequence[float] | np.ndarray, scale: float = 1.0) -> Percentiles | None:
        """Of ``values`` times ``scale`` (1e3: seconds to milliseconds); None without values."""
        data = np.asarray(values, dtype=float) * scale
        if not data.size:
            return None
        return cls(float(np.median(data)), float(np.percentile(data, 95)), float(data.max()))


@dataclass(frozen=True)
class PredictionErrors:
    """Displacement errors of a set of forecasts [m]."""

    rmse: dict[int, float]  # horizon [steps] -> RMSE at that step
    ade: float  # mean over every step
    fde: float  # mean at the last step


@dataclass(frozen=True)
class Calibration:
    """How well forecast Gaussians cover the truths."""

    coverage: dict[int, float]  # k -> fraction of truths inside the k-sigma ellipse (k of SIGMA_LEVELS)
    nll: float  # mean Gaussian negative log-likelihood


def _paired(estimated: np.ndarray, truth: np.ndarray, columns: int) -> tuple[np.ndarray, np.ndarray]:
    """Both arrays as float (N, columns) with N > 0, else ValueError."""
    est, tru = np.asarray(estimated, dtype=float), np.asarray(truth, dtype=float)
    if est.shape != tru.shape or est.ndim != 2 or est.shape[1] != columns:
        raise ValueError(f'expected two (N, {columns}) arrays of equal shape, got {est.shape} and {tru.shape}')
    if est.shape[0] == 0:
        raise ValueError('no rows to compare')
    return est, tru


def _nan_free_mean(values: np.ndarray) -> float:
    """Mean of the entries that are not NaN; nan if there are none."""
    kept = values[~np.isnan(values)]
    return float(kept.mean()) if kept.size else math.nan


def position_rmse(estimated: np.ndarray, truth: np.ndarray) -> float:
    """sqrt(mean ‖p̂ - p‖²) over the rows of two (N, 2) position arrays."""
    est, tru = _paired(estimated, truth, 2)
    return float(np.sqrt(np.mean(np.sum((est - tru) ** 2, axis=1))))


def align_se2(estimated: np.ndarray, truth: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rotation R (det +1) and translation t minimising Σ‖R p̂ + t - p‖² (Kabsch, no scale)."""
    est, tru = _paired(estimated, truth, 2)
    est_mean, tru_mean = est.mean(axis=0), tru.mean(axis=0)
    u, _, vt = np.linalg.svd((est - est_mean).T @ (tru - tru_mean))
    flip = np.sign(np.linalg.det(vt.T @ u.T))  # -1 would be a reflection: take the best proper rotation instead
    rotation = vt.T @ np.diag([1.0, flip]) @ u.T
    return rotation, tru_mean - rotation @ est_mean


def ate(estimated: np.ndarray, truth: np.ndarray) -> float:
    """Absolute trajectory error: position RMSE after the rigid SE(2) alignment of align_se2."""
    rotation, translation = align_se2(estimated, truth)
    return position_rmse(np.asarray(estimated, dtype=float) @ rotation.T + translation, truth)


def _robot_frame_steps(poses: np.ndarray) -> np.ndarray:
    """R(θ_i)ᵀ (p_{i+1} - p_i) for each consecutive pair of (x, y, heading) rows."""
    step = np.diff(poses[:, :2], axis=0)
    cos, sin = np.cos(poses[:-1, 2]), np.sin(poses[:-1, 2])
    return np.column_stack((cos * step[:, 0] + sin * step[:, 1], cos * step[:, 1] - sin * step[:, 0]))


def rpe(estimated_poses: np.ndarray, true_poses: np.ndarray) -> float:
    """Relative pose error: mean norm of the one-step translation error expressed in the robot frame (N ≥ 2)."""
    est, tru = _paired(estimated_poses, true_poses, 3)
    if est.shape[0] < 2:
        raise ValueError('rpe needs at least two poses')
    return float(np.mean(np.linalg.norm(_robot_frame_steps(est) - _robot_frame_steps(tru), axis=1)))


def safety_distance_error(
    est_robot: np.ndarray,
    true_robot: np.ndarray,
    est_pedestrians: Sequence[np.ndarray],
    true_pedestrians: Sequence[np.ndarray],
) -> float:
    """Mean over steps with pedestrians of |min_k ‖p_k - p_robot‖ (true) - min_k ‖p̂_k - p̂_robot‖ (estimated)|.

    The pedestrian arrays of step t are (K_t, 2), the same pedestrians in the same order in both; nan if no step
    has a pedestrian.
    """
    est_r, tru_r = _paired(est_robot, true_robot, 2)
    if not len(est_pedestrians) == len(true_pedestrians) == len(est_r):
        raise ValueError('need one pedestrian array per robot position, estimated and true')
    errors = []
    for t, (est_p, tru_p) in enumerate(zip(est_pedestrians, true_pedestrians, strict=True)):
        if len(tru_p) == len(est_p) == 0:
            continue
        est_k, tru_k = _paired(est_p, tru_p, 2)
        true_distance = np.linalg.norm(tru_k - tru_r[t], axis=1).min()
        errors.append(abs(true_distance - np.linalg.norm(est_k - est_r[t], axis=1).min()))
    return float(np.mean(errors)) if errors else math.nan


def prediction_errors(predicted: np.ndarray, truth: np.ndarray, horizons: Sequence[int] = (10, 20)) -> PredictionErrors:
    """RMSE at each horizon h (step h = index h - 1), ADE and FDE of (M, T, 2) forecasts.

    Rows of truth containing NaN (future not available: the episode ends, or the pedestrian leaves) are left out
    of every mean, so RMSE at 1 s, at 2 s, ADE and FDE are all over the same forecasts, each with its whole
    future (dropping NaN entry by entry instead would let ADE mix truncated futures, which are shorter and so
    have smaller errors); a mean with no row is nan.
    """
    pred, tru = np.asarray(predicted, dtype=float), np.asarray(truth, dtype=float)
    if pred.shape != tru.shape or pred.ndim != 3 or pred.shape[2] != 2:
        raise ValueError(f'expected two (M, T, 2) arrays of equal shape, got {pred.shape} and {tru.shape}')
    steps = pred.shape[1]
    if any(not 1 <= h <= steps for h in horizons):
        raise ValueError(f'horizons {tuple(horizons)} must lie in 1..{steps}')
    complete = ~np.isnan(tru).any(axis=(1, 2))
    error = np.linalg.norm(pred[complete] - tru[complete], axis=2)  # (M', T)
    rmse = {h: math.sqrt(_nan_free_mean(error[:, h - 1] ** 2)) for h in horizons}
    return PredictionErrors(rmse, _nan_free_mean(error), _nan_free_mean(error[:, -1]))


def _mahalanobis_sq(errors: np.ndarray, covariances: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """eᵀ Σ⁻¹ e and log det Σ per row via Cholesky; ValueError if a Σ is not symmetric positive definite."""
    err, cov = np.asarray(errors, dtype=float), np.asarray(covariances, dtype=float)
    if err.ndim != 2 or cov.shape != (*err.shape, err.shape[1]):
        raise ValueError(f'expected errors (M, d) and covariances (M, d, d), got {err.shape} and {cov.shape}')
    asymmetry = np.abs(cov - np.swapaxes(cov, 1, 2)).max(axis=(1, 2))
    bad = np.flatnonzero(asymmetry > 1e-9 * np.abs(cov).max(axis=(1, 2)))
    if bad.size:
        raise ValueError(f'covariance {bad[0]} is not symmetric: {cov[bad[0]].tolist()}')
    try:
        chol = np.linalg.cholesky(cov)
    except np.linalg.LinAlgError as exc:
        bad = np.flatnonzero(np.linalg.eigvalsh(cov).min(axis=1) <= 0.0)
        index = f' {bad[0]}' if bad.size else ''
        raise ValueError(f'covariance{index} is not positive definite') from exc
    whitened = np.linalg.solve(chol, err[..., None])[..., 0]
    return np.sum(whitened**2, axis=1), 2.0 * np.sum(np.log(np.diagonal(chol, axis1=1, axis2=2)), axis=1)


def coverage_and_nll(predicted: np.ndarray, covariances: np.ndarray, truth: np.ndarray) -> Calibration:
    """Fractions of truths inside the 1/2/3-sigma ellipses (d² ≤ k²) and mean Gaussian NLL of (M, 2) forecasts."""
    pred, tru = _paired(predicted, truth, 2)
    d2, logdet = _mahalanobis_sq(tru - pred, covariances)
    coverage = {k: float(np.mean(d2 <= k**2)) for k in SIGMA_LEVELS}
    return Calibration(coverage, float(np.mean(0.5 * (d2 + logdet + 2.0 * math.log(2.0 * math.pi)))))


def nees(errors: np.ndarray, covariances: np.ndarray) -> np.ndarray:
    """Normalised estimation error squared eᵀ Σ⁻¹ e of (M, d) errors (angles already wrapped), shape (M,)."""
    return _mahalanobis_sq(errors, covariances)[0]


def average_nees_bounds(dof: int, count: int, confidence: float = 0.95) -> tuple[float, float]:
    """Two-sided chi-square bounds of the average of `count` independent NEES values with `dof` degrees of freedom."""
    if dof < 1 or count < 1 or not 0.0 < confidence < 1.0:
        raise ValueError('need dof >= 1, count >= 1 and 0 < confidence < 1')
    total = dof * count
    low, high = stats.chi2.ppf([(1.0 - confidence) / 2.0, (1.0 + confidence) / 2.0], total)
    return float(low) / count, float(high) / count


def clustered_nees_bounds(
    dof: int, sums: Sequence[float], counts: Sequence[int], confidence: float = 0.95
) -> tuple[float, float]:
    """Two-sided bounds of a consistent estimator's pooled mean NEES sum(sums) / sum(counts) when only the
    clusters (episodes) are independent, not the values inside one: dof -/+ t * SE, with SE the ratio
    estimator's standard error over the clusters (the spread of each cluster's sum around the pooled mean
    times its count) and Student-t with one less than the number of clusters.

    The values of one episode are not independent (a pose error is a random walk between corrections; every
    pedestrian of a step shares the robot's error), so ``average_nees_bounds`` of all of them is far too
    tight: measured on 300 held-out episodes (CVM, no posts), the robot's pooled 2.87 lies outside those
    bounds [2.967, 3.033] but inside these [2.80, 3.20]. The clusters must be ≥ 2 and have values.
    """
    sums_arr, counts_arr = np.asarray(sums, dtype=float), np.asarray(counts, dtype=float)
    kept = counts_arr > 0
    sums_arr, counts_arr = sums_arr[kept], counts_arr[kept]
    clusters = len(counts_arr)
    if dof < 1 or clusters < 2 or not 0.0 < confidence < 1.0:
        raise ValueError('need dof >= 1, two or more clusters with values and 0 < confidence < 1')
    pooled = sums_arr.sum() / counts_arr.sum()
    residuals = sums_arr - pooled * counts_arr
    se = math.sqrt(float(np.sum(residuals**2)) / (clusters * (clusters - 1))) / float(counts_arr.mean())
    half = float(stats.t.ppf((1.0 + confidence) / 2.0, clusters - 1)) * se
    return dof - half, dof + half


def mean_confidence_interval(values: Sequence[float], confidence: float = 0.95) -> tuple[float, float, float]:
    """(mean, low, high) with a Student-t interval over the non-NaN values; low = high = mean for < 2 values."""
    data = np.asarray(values, dtype=float)
    data = data[~np.isnan(data)]
    mean = _nan_free_mean(data)
    if data.size < 2:
        return mean, mean, mean
    half = float(stats.t.ppf((1.0 + confidence) / 2.0, data.size - 1)) * float(data.std(ddof=1)) / math.sqrt(data.size)
    return mean, mean - half, mean + half


def mean_interval(values: Sequence[float], confidence: float = 0.95) -> MeanInterval:
    """``mean_confidence_interval`` as a ``MeanInterval`` (with the count of non-NaN values)."""
    mean, low, high = mean_confidence_interval(values, confidence)
    return MeanInterval(mean, low, high, int(np.count_nonzero(~np.isnan(np.asarray(values, dtype=float)))), confidence)


def rate_interval(outcomes: Sequence[bool] | np.ndarray, confidence: float = 0.95) -> MeanInterval:
    """The share of true outcomes with its Wilson score interval (``MeanInterval``; NaN without outcomes).

    For rates over few episodes (20 per cell) the Student-t interval of ``mean_interval`` collapses to a point
    at 0 or 100 % (0 of 20 collisions gives [0, 0]); Wilson's stays inside [0, 1] and keeps a width there
    (0 of 20: [0, 16.1 %]), so two forecasters' intervals only fail to overlap when the episodes say so.
    """
    data = np.asarray(outcomes, dtype=bool)
    n = int(data.size)
    if n == 0:
        return MeanInterval(math.nan, math.nan, math.nan, 0, confidence)
    share = float(data.mean())
    z = float(stats.norm.ppf((1.0 + confidence) / 2.0))
    centre = (share + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(share * (1 - share) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return MeanInterval(share, max(0.0, centre - half), min(1.0, centre + half), n, confidence)
