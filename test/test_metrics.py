"""Unit tests of dynoslam_common.metrics on hand-computed cases (the arithmetic is in the comments)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from dynoslam_common.metrics import (
    IDEAL_COVERAGE,
    MeanInterval,
    align_se2,
    ate,
    average_nees_bounds,
    clustered_nees_bounds,
    coverage_and_nll,
    mean_confidence_interval,
    mean_interval,
    nees,
    position_rmse,
    prediction_errors,
    rate_interval,
    rpe,
    safety_distance_error,
)
from dynoslam_common.records import from_json, to_json

# An L-shaped, non-collinear path so the alignment is unique.
PATH = np.array([[0.0, 0.0], [1.0, 0.0], [2.0, 0.0], [3.0, 0.0], [3.0, 1.0], [3.0, 2.0], [2.5, 3.0]])


def rotation(angle: float) -> np.ndarray:
    return np.array([[math.cos(angle), -math.sin(angle)], [math.sin(angle), math.cos(angle)]])


def test_rmse_of_constant_offset_is_its_length() -> None:
    # every error is (3, 4): ‖e‖ = 5 -> RMSE 5
    assert position_rmse(PATH + np.array([3.0, 4.0]), PATH) == pytest.approx(5.0)


def test_rmse_of_mixed_errors() -> None:
    # errors (3, 4) and (0, 0): sqrt((25 + 0) / 2) = sqrt(12.5)
    estimated = np.array([[3.0, 4.0], [1.0, 1.0]])
    truth = np.array([[0.0, 0.0], [1.0, 1.0]])
    assert position_rmse(estimated, truth) == pytest.approx(math.sqrt(12.5))


@pytest.mark.parametrize(
    ('estimated', 'truth'),
    [(np.zeros((3, 2)), np.zeros((4, 2))), (np.zeros((0, 2)), np.zeros((0, 2))), (np.zeros((3, 3)), np.zeros((3, 3)))],
)
def test_rmse_rejects_bad_shapes(estimated: np.ndarray, truth: np.ndarray) -> None:
    with pytest.raises(ValueError):
        position_rmse(estimated, truth)


def test_ate_is_zero_for_rotated_and_translated_copy() -> None:
    # estimated = R(0.7) p + (5, -2), so the alignment is R(-0.7) and t = -R(-0.7) (5, -2)
    estimated = PATH @ rotation(0.7).T + [5.0, -2.0]
    r, t = align_se2(estimated, PATH)
    np.testing.assert_allclose(r, rotation(-0.7), atol=1e-12)
    np.testing.assert_allclose(t, -rotation(-0.7) @ [5.0, -2.0], atol=1e-12)
    assert ate(estimated, PATH) == pytest.approx(0.0, abs=1e-12)
    assert position_rmse(estimated, PATH) > 3.0


def test_ate_with_noise_is_small_while_rmse_is_large() -> None:
    rng = np.random.default_rng(1)
    estimated = PATH @ rotation(0.7).T + [5.0, -2.0] + rng.normal(0.0, 0.02, PATH.shape)
    assert 0.0 < ate(estimated, PATH) < 0.04
    assert position_rmse(estimated, PATH) > 3.0


def test_ate_hand_case_without_scale() -> None:
    # truth (0,0),(2,0); estimate (0,0),(4,0) rotated 90° and shifted. No scale: centred points ±(1,0) vs ±(2,0)
    # after rotation -> each residual 1 -> ATE 1
    truth = np.array([[0.0, 0.0], [2.0, 0.0]])
    estimated = np.array([[0.0, 0.0], [4.0, 0.0]]) @ rotation(math.pi / 2).T + [1.0, 1.0]
    assert ate(estimated, truth) == pytest.approx(1.0)


def test_alignment_of_mirrored_input_is_a_proper_rotation() -> None:
    # truth (1,0),(-1,0),(0,2),(0,-2); estimate mirrored in x. H = Σ ê pᵀ = diag(-2, 8): cost of R(φ) falls as
    # 6 cos φ, so R = I; residuals 2, 2, 0, 0 -> ATE sqrt(8 / 4) = sqrt(2) (a reflection would have given 0)
    truth = np.array([[1.0, 0.0], [-1.0, 0.0], [0.0, 2.0], [0.0, -2.0]])
    mirrored = truth * [-1.0, 1.0]
    r, t = align_se2(mirrored, truth)
    assert np.linalg.det(r) == pytest.approx(1.0)
    np.testing.assert_allclose(r, np.eye(2), atol=1e-12)
    np.testing.assert_allclose(t, [0.0, 0.0], atol=1e-12)
    assert ate(mirrored, truth) == pytest.approx(math.sqrt(2.0))


def test_rpe_is_zero_for_heading_offset_with_identical_robot_frame_steps() -> None:
    # the whole estimate rotated by 0.5 rad about the origin, headings included: robot-frame steps are unchanged
    headings = np.array([0.0, 0.3, 0.9, 1.4, 1.6, 2.0, 2.1])
    true_poses = np.column_stack((PATH, headings))
    estimated_poses = np.column_stack((PATH @ rotation(0.5).T, headings + 0.5))
    assert rpe(estimated_poses, true_poses) == pytest.approx(0.0, abs=1e-12)
    assert position_rmse(estimated_poses[:, :2], PATH) > 0.5


def test_rpe_hand_case() -> None:
    # true: (0,0,0) -> (1,0,π/2) -> (1,1,π/2): robot-frame steps (1,0) and R(π/2)ᵀ(0,1) = (1,0)
    # estimate keeps heading 0: steps (1,0) and (0,1); errors 0 and ‖(-1,1)‖ = sqrt(2) -> mean sqrt(2)/2
    true_poses = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, math.pi / 2], [1.0, 1.0, math.pi / 2]])
    estimated_poses = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [1.0, 1.0, 0.0]])
    assert rpe(estimated_poses, true_poses) == pytest.approx(math.sqrt(2.0) / 2.0)


def test_rpe_needs_two_poses() -> None:
    with pytest.raises(ValueError):
        rpe(np.zeros((1, 3)), np.zeros((1, 3)))


def test_safety_distance_error_hand_case() -> None:
    # t=0: true robot (0,0), peds (3,4) 5 and (6,8) 10 -> 5; est robot (0,0), peds (0,4) 4 and (6,8) 10 -> 4: |5-4| = 1
    # t=1: true robot (1,1), peds (1,3) 2 and (4,5) 5 -> 2; est robot (1,-2), peds (1,3) 5 and (4,2) 5 -> 5: |2-5| = 3
    # t=2: no pedestrian, skipped -> mean (1 + 3) / 2 = 2
    true_robot = np.array([[0.0, 0.0], [1.0, 1.0], [2.0, 2.0]])
    est_robot = np.array([[0.0, 0.0], [1.0, -2.0], [2.0, 2.0]])
    true_peds = [np.array([[3.0, 4.0], [6.0, 8.0]]), np.array([[1.0, 3.0], [4.0, 5.0]]), np.zeros((0, 2))]
    est_peds = [np.array([[0.0, 4.0], [6.0, 8.0]]), np.array([[1.0, 3.0], [4.0, 2.0]]), np.zeros((0, 2))]
    assert safety_distance_error(est_robot, true_robot, est_peds, true_peds) == pytest.approx(2.0)


def test_safety_distance_error_without_pedestrians_is_nan() -> None:
    empty = [np.zeros((0, 2))] * 2
    assert math.isnan(safety_distance_error(np.zeros((2, 2)), np.zeros((2, 2)), empty, empty))


def test_prediction_errors_of_constant_offset() -> None:
    # every error (0.3, 0.4): length 0.5 everywhere
    truth = np.random.default_rng(2).normal(size=(3, 20, 2))
    result = prediction_errors(truth + np.array([0.3, 0.4]), truth)
    assert result.rmse == pytest.approx({10: 0.5, 20: 0.5}) and (result.ade, result.fde) == pytest.approx((0.5, 0.5))


def growing_errors() -> tuple[np.ndarray, np.ndarray]:
    """Two forecasts of 20 steps whose error at step k (1-based) is 0.1 k and 0.2 k along x."""
    steps = np.arange(1, 21)
    truth = np.zeros((2, 20, 2))
    predicted = truth.copy()
    predicted[0, :, 0] = 0.1 * steps
    predicted[1, :, 0] = 0.2 * steps
    return predicted, truth


def test_prediction_errors_growing_error() -> None:
    # step 10: errors 1 and 2 -> sqrt((1 + 4) / 2) = sqrt(2.5); step 20: 2 and 4 -> sqrt((4 + 16) / 2) = sqrt(10)
    # ADE: forecast means 0.1 * 10.5 = 1.05 and 2.1 -> 1.575; FDE (2 + 4) / 2 = 3
    result = prediction_errors(*growing_errors())
    assert result.rmse == pytest.approx({10: math.sqrt(2.5), 20: math.sqrt(10.0)})
    assert (result.ade, result.fde) == pytest.approx((1.575, 3.0))


def test_prediction_errors_drop_whole_rows_with_missing_truth() -> None:
    # forecast 2 has no truth after step 10: it is left out of every mean, so all four figures are forecast 1's:
    # rmse_10 = 1, rmse_20 = FDE = 2, ADE = 0.1 * 10.5 = 1.05 (per entry, ADE would be 32 / 30 and rmse_10
    # sqrt(2.5): a mix of a whole future and a truncated one)
    predicted, truth = growing_errors()
    truth[1, 10:] = np.nan
    result = prediction_errors(predicted, truth)
    assert result.rmse == pytest.approx({10: 1.0, 20: 2.0})
    assert (result.ade, result.fde) == pytest.approx((1.05, 2.0))
    assert prediction_errors(predicted, truth) == prediction_errors(predicted[:1], truth[:1])


def test_prediction_errors_without_a_complete_row_are_nan() -> None:
    predicted, truth = growing_errors()
    truth[:, -1] = np.nan
    result = prediction_errors(predicted, truth)
    assert math.isnan(result.ade) and math.isnan(result.fde) and all(math.isnan(v) for v in result.rmse.values())


def test_rate_interval_is_wilson() -> None:
    # Wilson 95 %: 0 of 20 -> [0, z² / (n + z²)] = [0, 0.1611]; 14 of 20 -> [0.4810, 0.8545]; p stays the mean
    none = rate_interval([False] * 20)
    assert (none.mean, none.low, none.n) == (0.0, 0.0, 20) and none.high == pytest.approx(0.16113, abs=1e-4)
    some = rate_interval([True] * 14 + [False] * 6)
    assert some.mean == pytest.approx(0.7) and (some.low, some.high) == pytest.approx((0.48103, 0.85452), abs=1e-4)
    assert rate_interval([True] * 20).high == 1.0 and math.isnan(rate_interval([]).mean)


def test_prediction_errors_custom_horizon_and_out_of_range() -> None:
    predicted, truth = growing_errors()
    # step 5: errors 0.5 and 1 -> sqrt((0.25 + 1) / 2)
    assert prediction_errors(predicted, truth, horizons=(5,)).rmse[5] == pytest.approx(math.sqrt(0.625))
    with pytest.raises(ValueError):
        prediction_errors(predicted[:, :15], truth[:, :15])  # default horizon 20 > 15 steps
    with pytest.raises(ValueError):
        prediction_errors(predicted, truth, horizons=(0,))


def test_ideal_coverage_values() -> None:
    # 1 - exp(-k²/2): 1 - e^-0.5, 1 - e^-2, 1 - e^-4.5
    assert pytest.approx({1: 0.393469, 2: 0.864665, 3: 0.988891}, abs=1e-6) == IDEAL_COVERAGE


@pytest.mark.parametrize(('sigma_x', 'nll_offset'), [(1.0, 0.0), (2.0, math.log(2.0))])
def test_coverage_hand_case(sigma_x: float, nll_offset: float) -> None:
    # Mahalanobis radii 0.5, 1.5, 2.5, 3.5 (d² 0.25, 2.25, 6.25, 12.25, mean 21/4) in four directions, Σ = diag(sx², 1)
    # coverage d² <= 1, 4, 9: 1/4, 2/4, 3/4. NLL = 0.5 * 21/4 + 0.5 log((2π)² det Σ) = 2.625 + log 2π + log sx
    # identity: 2.625 + 1.837877 = 4.462877; sx = 2 adds log 2 = 0.693147
    directions = np.array([[1.0, 0.0], [0.0, 1.0], [-0.6, 0.8], [0.0, -1.0]])
    whitened = np.array([0.5, 1.5, 2.5, 3.5])[:, None] * directions
    truth = whitened * [sigma_x, 1.0]
    covariances = np.tile(np.diag([sigma_x**2, 1.0]), (4, 1, 1))
    result = coverage_and_nll(np.zeros((4, 2)), covariances, truth)
    assert result.coverage == pytest.approx({1: 0.25, 2: 0.5, 3: 0.75}, abs=1e-6)
    assert result.nll == pytest.approx(4.462877 + nll_offset, abs=1e-6)


def test_coverage_monte_carlo_matches_ideal() -> None:
    covariance = np.array([[2.0, 0.6], [0.6, 0.5]])
    rng = np.random.default_rng(3)
    count = 200_000
    mean = np.array([1.0, -2.0])
    truth = rng.multivariate_normal(mean, covariance, size=count)
    result = coverage_and_nll(np.tile(mean, (count, 1)), np.tile(covariance, (count, 1, 1)), truth)
    for k, ideal in IDEAL_COVERAGE.items():
        assert result.coverage[k] == pytest.approx(ideal, abs=0.005)
    # E[NLL] = 0.5 (E[d²] + log det(2πΣ)) = 0.5 (2 + log((2π)² * 0.64))
    assert result.nll == pytest.approx(0.5 * (2.0 + math.log((2 * math.pi) ** 2 * 0.64)), abs=0.01)


def test_nees_hand_case() -> None:
    # Σ = diag(4, 1, 0.25), e = (2, 1, 0.5): 4/4 + 1/1 + 0.25/0.25 = 3; e = (0, 0, 1): 1/0.25 = 4
    covariances = np.tile(np.diag([4.0, 1.0, 0.25]), (2, 1, 1))
    np.testing.assert_allclose(nees(np.array([[2.0, 1.0, 0.5], [0.0, 0.0, 1.0]]), covariances), [3.0, 4.0])


def test_average_nees_of_consistent_samples_lies_within_bounds() -> None:
    covariance = np.array([[0.04, 0.01, 0.0], [0.01, 0.09, 0.005], [0.0, 0.005, 0.01]])
    count = 500
    errors = np.random.default_rng(4).multivariate_normal(np.zeros(3), covariance, size=count)
    low, high = average_nees_bounds(3, count)
    assert low < nees(errors, np.tile(covariance, (count, 1, 1))).mean() < high


def test_average_nees_bounds_hand_case_and_shrinkage() -> None:
    # chi² with 2 dof is exponential with mean 2: ppf(p) = -2 ln(1 - p) -> (-2 ln 0.975, -2 ln 0.025)
    assert average_nees_bounds(2, 1) == pytest.approx((0.050636, 7.377759), abs=1e-6)
    bounds = [average_nees_bounds(3, count) for count in (1, 10, 100, 1000, 100_000)]
    lows, highs = zip(*bounds, strict=True)
    assert all(np.diff(lows) > 0) and all(np.diff(highs) < 0)
    assert lows[-1] == pytest.approx(3.0, abs=0.03) and highs[-1] == pytest.approx(3.0, abs=0.03)


@pytest.mark.parametrize(
    'covariance',
    [np.array([[1.0, 2.0], [2.0, 1.0]]), np.array([[1.0, 0.5], [0.0, 1.0]]), np.zeros((2, 2))],
    ids=['indefinite', 'asymmetric', 'singular'],
)
def test_non_spd_covariance_raises(covariance: np.ndarray) -> None:
    covariances = np.stack([np.eye(2), covariance])
    with pytest.raises(ValueError, match='covariance 1 is not'):
        coverage_and_nll(np.zeros((2, 2)), covariances, np.ones((2, 2)))
    with pytest.raises(ValueError, match='covariance 1 is not'):
        nees(np.ones((2, 2)), covariances)


def test_mean_confidence_interval_hand_case() -> None:
    # 1..5: mean 3, sample sd sqrt(2.5), standard error sqrt(2.5 / 5) = 0.707107; t(0.975, 4) = 2.776445 (table)
    # half-width 2.776445 * 0.707107 = 1.963243; the NaN is ignored
    mean, low, high = mean_confidence_interval([1.0, 2.0, math.nan, 3.0, 4.0, 5.0])
    assert (mean, low, high) == pytest.approx((3.0, 3.0 - 1.963243, 3.0 + 1.963243), abs=1e-6)


def test_mean_interval_counts_the_values() -> None:
    interval = mean_interval([1.0, 2.0, math.nan, 3.0, 4.0, 5.0])
    expected = (3.0, 3.0 - 1.963243, 3.0 + 1.963243)
    assert (interval.mean, interval.low, interval.high) == pytest.approx(expected, abs=1e-6)
    assert interval.n == 5 and from_json(MeanInterval, json.loads(json.dumps(to_json(interval)))) == interval
    assert mean_interval([]).n == 0 and not mean_interval([]).finite


def test_mean_confidence_interval_degenerate() -> None:
    assert mean_confidence_interval([2.5, math.nan]) == (2.5, 2.5, 2.5)
    assert all(math.isnan(value) for value in mean_confidence_interval([]))


def _random_walk_nees(rng: np.random.Generator, episodes: int, steps: int) -> tuple[np.ndarray, np.ndarray]:
    """Per-episode NEES sums and counts of a consistent dead reckoning: a 3-D random walk of unit steps whose
    covariance at step k is k I (the values of one episode strongly correlated, the episodes independent)."""
    lengths = rng.integers(steps // 2, steps + 1, episodes)
    sums = np.empty(episodes)
    for episode, length in enumerate(lengths):
        errors = np.cumsum(rng.standard_normal((length, 3)), axis=0)
        sums[episode] = np.sum(np.sum(errors**2, axis=1) / np.arange(1, length + 1))
    return sums, lengths


def test_clustered_nees_bounds_cover_a_consistent_random_walk_where_independent_bounds_do_not() -> None:
    rng = np.random.default_rng(11)
    trials, clustered_hits, independent_hits = 300, 0, 0
    for _ in range(trials):
        sums, counts = _random_walk_nees(rng, 40, 60)
        pooled = sums.sum() / counts.sum()
        low, high = clustered_nees_bounds(3, sums, counts)
        clustered_hits += low <= pooled <= high
        low, high = average_nees_bounds(3, int(counts.sum()))
        independent_hits += low <= pooled <= high
    assert 0.91 <= clustered_hits / trials <= 0.98  # nominal 95 %
    assert independent_hits / trials < 0.6  # the values of an episode are not independent


def test_clustered_nees_bounds_hand_case_and_bad_input() -> None:
    # two clusters, pooled (6 + 2) / (2 + 2) = 2; residuals 6 - 4 = 2, 2 - 4 = -2: SE = sqrt(8 / 2) / 2 = 1
    t = 12.706204736  # Student-t 97.5 % with 1 dof
    assert clustered_nees_bounds(2, [6.0, 2.0], [2, 2]) == pytest.approx((2.0 - t, 2.0 + t), rel=1e-6)
    with pytest.raises(ValueError):
        clustered_nees_bounds(2, [1.0, 2.0], [1, 0])  # one cluster with values
