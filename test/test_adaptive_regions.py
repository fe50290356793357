"""Adaptive coverage regions: the tracked radius reaches the quantile of a shifted stream and its long-run misses
the nominal share, the replay is causal (a forecast's radius depends only on forecasts matured before it), the
choice of rate on validation streams, and the stream fields of the forecast errors."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from dynoslam_predictor.adaptive_regions import (
    MAX_LOG_CHANGE,
    RATES,
    AdaptiveRegions,
    choose_rate,
    coverage_of,
    pinball_loss,
    published_d2,
    replay,
)
from dynoslam_predictor.calibration import (
    IDEAL,
    REGION_COVERAGES,
    CoverageRegions,
    ForecastErrors,
    gaussian_radius2,
)

STEPS, DT = 2, 0.4
GAUSSIAN_RADII = np.sqrt(gaussian_radius2(np.array(REGION_COVERAGES)))


def gaussian_regions(scale: float = 1.0) -> CoverageRegions:
    return CoverageRegions(REGION_COVERAGES, np.tile(GAUSSIAN_RADII * scale, (STEPS, 1)), DT, False)


def column(level: int) -> int:
    return REGION_COVERAGES.index(IDEAL[level])


def test_tracking_moves_a_wrong_prior_to_the_streams_quantiles_within_the_guaranteed_share() -> None:
    rng = np.random.default_rng(5)
    rate = 0.05
    tracker = AdaptiveRegions(gaussian_regions(), rate=rate)  # the prior: unit Gaussian errors
    d2 = 4.0 * rng.chisquare(2, 20000)  # this scene: errors twice the size (radius 2x the prior's)
    misses = np.zeros(len(REGION_COVERAGES))
    for score in d2:  # one forecast per tick, published with the radii of the moment
        published = tracker.radii(1)
        misses += score > published**2
        assert tracker.update(1, np.array([score]), published) == 1
    share, alpha = misses / len(d2), 1.0 - np.array(REGION_COVERAGES)
    bound = (2 * MAX_LOG_CHANGE + rate) / (rate * len(d2))  # adaptive conformal inference's, any sequence
    assert np.all(np.abs(share - alpha) <= bound), (share, alpha, bound)
    assert np.allclose(tracker.current().radii[0], 2.0 * GAUSSIAN_RADII, rtol=0.15)  # the scene's quantiles
    assert np.allclose(tracker.current().radii[1], gaussian_regions().radii[1], rtol=1e-12)  # other steps: prior
    assert tracker.matured.tolist() == [20000, 0]


def test_one_tick_is_one_update_whatever_the_crowd() -> None:
    few, many = AdaptiveRegions(gaussian_regions(), rate=0.2), AdaptiveRegions(gaussian_regions(), rate=0.2)
    few.update(1, np.full(2, 1e6), GAUSSIAN_RADII)
    many.update(1, np.full(50, 1e6), np.tile(GAUSSIAN_RADII, (50, 1)))  # 50 pedestrians missing together
    assert np.allclose(few.log_radii, many.log_radii)
    assert np.allclose(few.log_radii[0] - np.log(GAUSSIAN_RADII), 0.2 * np.array(REGION_COVERAGES))


def test_updates_skip_bad_scores_stay_bounded_and_monotone() -> None:
    tracker = AdaptiveRegions(gaussian_regions(), rate=0.5)
    assert tracker.update(2, np.array([np.nan, np.inf, -1.0]), GAUSSIAN_RADII) == 0
    assert np.allclose(tracker.current().radii, gaussian_regions().radii, rtol=1e-12)
    for _ in range(100):  # misses at every level, forever: bounded at MAX_LOG_CHANGE from the prior
        tracker.update(2, np.full(10, 1e12), GAUSSIAN_RADII)
    assert np.allclose(np.log(tracker.current().radii[1] / GAUSSIAN_RADII), MAX_LOG_CHANGE)
    tracker.update(1, np.full(50, 1.2), GAUSSIAN_RADII)  # radii below 1.1 grow, those above shrink: in order
    assert np.all(np.diff(tracker.current().radii, axis=1) >= 0.0)
    assert np.array_equal(tracker.radii(1), tracker.current().radii[0])
    with pytest.raises(ValueError):
        tracker.update(3, np.ones(1), GAUSSIAN_RADII)
    with pytest.raises(ValueError):
        AdaptiveRegions(gaussian_regions(), rate=0.0)


def test_the_replay_is_causal_and_matures_before_it_forecasts() -> None:
    rng = np.random.default_rng(1)
    issued = np.repeat(np.arange(30) * DT, 3)  # three pedestrians per window, one window per step
    d2 = rng.chisquare(2, (len(issued), STEPS)) * 9.0
    radii = replay(gaussian_regions(), d2, issued, DT, rate=0.05)
    assert radii.shape == (len(issued), STEPS, len(REGION_COVERAGES))
    assert np.allclose(radii[:3, 0], np.tile(GAUSSIAN_RADII, (3, 1)), rtol=1e-12)  # nothing matured yet: the prior
    assert not np.array_equal(radii[3:6, 0], radii[:3, 0])  # window 0's step 1 matured at DT, as window 1 came
    assert np.allclose(radii[:6, 1], np.tile(GAUSSIAN_RADII, (6, 1)), rtol=1e-12)  # step 2 matures two steps later
    assert not np.array_equal(radii[6:9, 1], radii[:3, 1])
    changed = d2.copy()
    changed[30:] = 0.0  # the future of window 10 on changes nothing published before it matures
    again = replay(gaussian_regions(), changed, issued, DT, rate=0.05)
    assert np.array_equal(again[:33, 0], radii[:33, 0]) and np.array_equal(again[:36, 1], radii[:36, 1])
    assert not np.array_equal(again[33:36, 0], radii[33:36, 0])
    tracked = coverage_of(d2[:, 0], radii[:, 0])
    fixed = coverage_of(d2[:, 0], np.tile(GAUSSIAN_RADII, (len(issued), 1)))
    assert tracked[column(2)] > fixed[column(2)]  # errors 3x the prior's: the tracked regions cover more


def test_replay_at_equal_times_matures_first() -> None:
    issued = np.array([0.0, DT, DT])
    d2 = np.array([[1e6, 1e6], [1.0, 1.0], [1.0, 1.0]])
    radii = replay(gaussian_regions(), d2, issued, DT, rate=0.1)
    assert np.all(radii[1:, 0] > radii[0, 0])  # the first forecast's miss grew both later forecasts' radius
    with pytest.raises(ValueError):
        replay(gaussian_regions(), d2, issued[:2], DT, rate=0.1)


def streams(rng: np.random.Generator, scales: list[float], count: int) -> ForecastErrors:
    """Streams of unit-covariance Gaussian errors, stream i scaled by scales[i] (scenes that differ)."""
    parts = []
    for index, scale in enumerate(scales):
        errors = rng.standard_normal((count, STEPS, 2)) * scale
        covariances = np.broadcast_to(np.eye(2), (count, STEPS, 2, 2)).copy()
        issued = np.arange(count) * DT + 1e4 * index
        parts.append(ForecastErrors(errors, covariances, DT, 32, '', issued=issued, streams=np.full(count, index)))
    return ForecastErrors.concatenate(parts)


def test_the_rate_is_chosen_where_tracking_covers_best_on_held_out_streams() -> None:
    rng = np.random.default_rng(2)
    shifted = streams(rng, [0.5, 1.0, 2.0, 1.0], 600)  # scenes whose errors differ 4x
    choice = choose_rate(shifted, shifted.covariances, False, 0.0)
    assert choice.streams == 4 and set(choice.losses) == set(choice.coverage_errors) == set(RATES)
    assert choice.rate == min(choice.losses, key=choice.losses.get) and choice.rate not in (min(RATES), max(RATES))
    assert choice.coverage_errors[choice.rate] < 0.015  # within 1.5 points of every level on unseen streams
    assert choice.coverage_errors[min(RATES)] > 1.5 * choice.coverage_errors[choice.rate]  # too slow: behind
    assert choice.losses[max(RATES)] > choice.losses[choice.rate]  # too fast: radii that swing cost pinball
    with pytest.raises(ValueError):
        choose_rate(streams(rng, [1.0], 200), np.zeros((200, STEPS, 2, 2)), False, 0.0)


def test_the_pinball_loss_is_least_at_the_true_quantile_and_charges_a_swinging_radius() -> None:
    rng = np.random.default_rng(9)
    d2 = rng.chisquare(2, 50000)
    coverages = (0.5, 0.9)
    true = np.sqrt(gaussian_radius2(np.array(coverages)))

    def loss(radii):
        return pinball_loss(d2, np.broadcast_to(radii, (len(d2), 2)), coverages)

    assert loss(true) < min(loss(true * 0.8), loss(true * 1.25))
    swinging = true * np.exp(rng.choice([-0.7, 0.7], (len(d2), 1)))  # right on average in log, but jumping
    assert pinball_loss(d2, swinging, coverages) > loss(true) + 0.05


def test_published_distances_include_the_diagonal_and_keep_unknowns() -> None:
    errors = np.array([[[1.0, 0.0], [np.nan, np.nan]]])
    covariances = np.broadcast_to(np.eye(2), (1, 2, 2, 2)).copy()
    d2 = published_d2(ForecastErrors(errors, covariances, DT, 1), covariances, 1.0)
    assert d2[0, 0] == pytest.approx(0.5) and np.isnan(d2[0, 1])


def test_forecast_errors_keep_their_streams_through_select_concatenate_and_files(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    both = streams(rng, [1.0, 2.0], 5)
    assert both.streams.tolist() == [0] * 5 + [1] * 5 and both.issued[5] == 1e4
    second = both.select(both.streams == 1)
    assert len(second.errors) == 5 and second.issued[0] == 1e4 and second.past is None
    both.save(tmp_path / 'e.npz')
    loaded = ForecastErrors.load(tmp_path / 'e.npz')
    assert np.array_equal(loaded.issued, both.issued) and np.array_equal(loaded.streams, both.streams)
    with pytest.raises(ValueError):
        ForecastErrors(both.errors, both.covariances, DT, 1, issued=np.zeros(3))


def test_the_rate_round_trips_with_the_regions() -> None:
    regions = CoverageRegions(REGION_COVERAGES, gaussian_regions().radii, DT, False, adaptive_rate=0.02)
    assert CoverageRegions.from_dict(regions.to_dict()).adaptive_rate == 0.02
    old = regions.to_dict()
    del old['adaptive_rate']  # a card written before the rate existed
    assert CoverageRegions.from_dict(old).adaptive_rate is None


def test_the_page_and_the_report_score_the_adaptive_regions_of_a_shifted_scene() -> None:
    from dataclasses import replace

    from dynoslam_experiments.calibration_report import CalibrationRun, adaptive_table, evaluate, goal_lines
    from dynoslam_experiments.report_calibration import (
        calibration_discussion,
        calibration_goal_checks,
        calibration_headline,
        calibration_section,
    )
    from dynoslam_predictor.calibration import fit_regions
    from dynoslam_tools.commands.calibrate import adaptive_verdict

    rng = np.random.default_rng(8)
    other_scenes = streams(rng, [1.0, 1.0], 1500)
    scene = streams(rng, [2.0], 3000)  # the held-out scene's errors are twice the other scenes'
    regions = fit_regions(other_scenes, other_scenes.covariances, False)
    steps = {'0.4s': 1, '0.8s': 2}
    split = evaluate('ETH', scene, None, steps, regions)
    assert split.horizons[0].adaptive_coverage is None and adaptive_verdict(split) is None  # no rate: not run
    tracked = evaluate('ETH', scene, None, steps, replace(regions, adaptive_rate=0.1))
    for horizon in tracked.horizons:
        assert not any(horizon.region_met().values())  # the other scenes' radii are far too small here
        assert all(horizon.adaptive_met().values()), horizon.adaptive_coverage  # tracked on the scene: right
        assert horizon.region_coverage == split.horizons[horizon.step - 1].region_coverage
    assert adaptive_verdict(tracked) is True
    assert all(line.endswith('**met**') for line in goal_lines(tracked, adaptive=True))
    rows = adaptive_table([tracked], {'ETH': 0.1})
    assert len(rows) == 4 and rows[2].startswith('| ETH | 0.1 | 0.4s |')
    run = CalibrationRun('dynoslam calibrate --data ethucy', 'gat_stochastic', 'ethucy', 'none', (tracked,))
    checks = calibration_goal_checks([run])
    assert len(checks) == 12 and [c.met for c in checks] == [False] * 6 + [True] * 6  # split, then adaptive
    assert all('adaptive' in c.goal for c in checks[6:]) and len(calibration_goal_checks([run], adaptive=True)) == 6
    (line,) = calibration_headline([run])
    assert line.endswith('every level and horizon: no; regions tracked online '
                         + ' / '.join(f'{100 * tracked.horizons[1].adaptive_coverage[k]:.1f}' for k in (1, 2, 3))
                         + ' %, within at every level and horizon: yes).')
    (text,) = calibration_discussion([run])
    assert 'miss some level' in text and 'they cover every level within the tolerance for gat_stochastic' in text
    table = '\n'.join(calibration_section([run]))
    assert f'{100 * tracked.horizons[0].adaptive_coverage[1]:.1f} %' in table


def test_scene_forecasts_are_streams_on_one_clock_each_scene_after_the_last_matured() -> None:
    from dynoslam_experiments.forecast_calibration import scene_errors
    from dynoslam_predictor.cvm import CvmPredictor
    from dynoslam_predictor.ethucy import PREDICTED
    from dynoslam_predictor.interface import Trajectories

    steps = np.arange(30, dtype=float)
    walker = np.stack([steps * 0.4, np.zeros(30)], axis=1)[:, None, :]  # one pedestrian, 1 m/s
    scenes = [Trajectories(walker.copy(), np.array([0]), 0.4), Trajectories(walker + 5.0, np.array([0]), 0.4)]
    errors = scene_errors(CvmPredictor(), scenes, samples=0)
    first, second = errors.issued[errors.streams == 0], errors.issued[errors.streams == 1]
    assert len(first) == len(second) == 30 - 8 - PREDICTED + 1  # every window of each scene
    assert np.all(np.diff(first) == pytest.approx(0.4)) and first[0] == pytest.approx(7 * 0.4)
    assert second[0] > first[-1] + PREDICTED * 0.4  # the first scene's forecasts have all matured
    assert np.allclose(errors.errors, 0.0, atol=1e-9)  # constant velocity is exact for this walker


def test_online_regions_mature_forecasts_from_later_observations_as_the_replay_does() -> None:
    from dynoslam_predictor.adaptive_regions import OnlineRegions

    rng = np.random.default_rng(12)
    dt_ns = round(DT * 1e9)
    online = OnlineRegions(gaussian_regions(), rate=0.2)
    ticks, ids = 40, [3, 7, 9]
    walk = rng.standard_normal((ticks + STEPS, len(ids), 2)) * 2.0  # positions: errors 2x the prior's scale
    means, covariances = np.zeros((len(ids), STEPS, 2)), np.broadcast_to(np.eye(2), (len(ids), STEPS, 2, 2))
    d2, issued = np.full((ticks * len(ids), STEPS), np.nan), np.repeat(np.arange(ticks) * DT, len(ids))
    for tick in range(ticks + STEPS):
        used, reasons = online.observed(tick * dt_ns + 1000, dict(zip(ids, walk[tick], strict=True)))  # 1 us jitter
        assert reasons == [] and used == len(ids) * min(tick, STEPS, max(0, ticks + STEPS - tick))
        if tick < ticks:
            online.forecasted(tick * dt_ns, ids, means, covariances)
            for h in range(1, STEPS + 1):
                d2[tick * len(ids):(tick + 1) * len(ids), h - 1] = np.sum(walk[tick + h] ** 2, axis=1)
    expected = replay(gaussian_regions(), d2, issued, DT, 0.2)
    assert online.ticks == ticks * STEPS and online.pending == []
    assert np.all(online.regions.radii > gaussian_regions().radii)  # grown towards the scene's errors
    replayed = AdaptiveRegions(gaussian_regions(), 0.2)
    for h in range(1, STEPS + 1):  # the same updates in the same order as the replay's
        for tick in range(ticks):
            rows = slice(tick * len(ids), (tick + 1) * len(ids))
            replayed.update(h, d2[rows, h - 1], expected[rows.start, h - 1])
    assert np.allclose(online.regions.radii, replayed.current().radii)


def test_online_regions_survive_repeats_jumps_back_and_bad_positions() -> None:
    from dynoslam_predictor.adaptive_regions import OnlineRegions

    dt_ns = round(DT * 1e9)
    online = OnlineRegions(gaussian_regions(), rate=0.2)
    online.forecasted(0, [1, 2], np.zeros((2, STEPS, 2)), np.broadcast_to(np.eye(2), (2, STEPS, 2, 2)))
    used, _ = online.observed(dt_ns, {1: np.array([5.0, 0.0]), 2: np.array([np.nan, 0.0]), 8: np.zeros(2)})
    assert used == 1  # NaN and the unknown id 8 skipped
    before = online.regions.radii.copy()
    used, reasons = online.observed(dt_ns, {1: np.array([5.0, 0.0])})
    assert used == 0 and 'repeated stamp' in reasons[0] and np.array_equal(online.regions.radii, before)
    used, reasons = online.observed(0, {1: np.zeros(2)})  # a bag looped
    assert used == 0 and 'time jumped back' in reasons[0] and online.pending == []
    online.forecasted(0, [1], np.zeros((1, STEPS, 2)), np.zeros((1, STEPS, 2, 2)))  # singular: no score
    assert online.observed(dt_ns, {1: np.ones(2)})[0] == 0 and np.array_equal(online.regions.radii, before)


def test_an_episode_with_the_nodes_adapt_regions_starts_from_the_card_and_scores_the_truth() -> None:
    from dynoslam_experiments.calibration_report import CalibrationResult, with_online
    from dynoslam_experiments.forecast_calibration import FULL_SENSING, episode_online
    from dynoslam_predictor.models import load_predictor

    card = load_predictor('gat_stochastic').regions
    episode = episode_online(6000, 'gat_stochastic', None, 8, 20, FULL_SENSING)
    assert episode.d2.shape[1] == 20 and episode.radii.shape == (len(episode.d2), 20, len(card.coverages))
    assert len(episode.d2) > 100 and np.isfinite(episode.d2[:, 0]).mean() > 0.9
    np.testing.assert_allclose(episode.radii[0], card.radii, rtol=1e-12)  # nothing matured at the first
    assert not np.allclose(episode.radii[-1, 9], card.radii[9])  # 1 s ahead: tracked on the estimates since
    np.testing.assert_allclose(episode.radii[-1, :9], card.radii[:9], rtol=1e-12)  # nearer: the card's
    assert np.all(np.diff(episode.radii, axis=2) >= 0.0)
    empty = CalibrationResult('x', 0, ())
    assert with_online(empty, episode.d2, episode.radii, card.coverages).horizons == ()


def test_the_calibrate_page_shows_the_rate_choice_and_decides_the_adaptive_verdict() -> None:
    from argparse import Namespace
    from dataclasses import replace

    from dynoslam_experiments.calibration_report import evaluate
    from dynoslam_predictor.adaptive_regions import RateChoice
    from dynoslam_predictor.calibration import fit_regions
    from dynoslam_tools.commands.calibrate import _adaptive

    rng = np.random.default_rng(8)
    other_scenes, scene = streams(rng, [1.0, 1.0], 1500), streams(rng, [2.0], 3000)
    regions = replace(fit_regions(other_scenes, other_scenes.covariances, False), adaptive_rate=0.1)
    steps = {'0.4s': 1, '0.8s': 2}
    good = evaluate('ETH', scene, None, steps, regions)
    slow = evaluate('ETH', scene, None, steps, replace(regions, adaptive_rate=1e-4))  # cannot catch up
    choice = RateChoice(0.1, {0.05: 0.21, 0.1: 0.2}, {0.05: 0.09, 0.1: 0.05}, 3)
    args = Namespace(adapt=False, rates={'ETH': choice})
    page = '\n'.join(_adaptive(args, [good]))
    assert '| ETH | 3 | 0.2100 (9.0) | **0.2000 (5.0)** |' in page
    assert page.rstrip().endswith('adaptive regions: **met**.')
    assert '| ETH | 0.1 | 0.4s |' in page  # the coverage table names the fold's rate
    assert _adaptive(args, [slow])[-2].endswith('adaptive regions: **not met**.')
    assert _adaptive(Namespace(adapt=False, rates={}), [good]) == []  # sim without --adapt: no section


def test_online_regions_leave_the_steps_before_the_first_alone() -> None:
    from dynoslam_experiments.calibration_report import step_coverage_table
    from dynoslam_predictor.adaptive_regions import OnlineRegions

    dt_ns = round(DT * 1e9)
    online = OnlineRegions(gaussian_regions(), rate=0.5, adapt_from=0.8)
    for tick in range(6):
        online.observed(tick * dt_ns, {1: np.array([9.0, 0.0])})  # far off: every level misses
        online.forecasted(tick * dt_ns, [1], np.zeros((1, STEPS, 2)), np.broadcast_to(np.eye(2), (1, STEPS, 2, 2)))
    assert np.allclose(online.regions.radii[0], GAUSSIAN_RADII, rtol=1e-12)  # step 1: the card's
    assert np.all(online.regions.radii[1] > GAUSSIAN_RADII) and online.tracker.matured.tolist() == [0, 4]
    assert len(online.pending) == 2  # the last two ticks' step 2 has not come due
    d2 = np.full((4, STEPS), 4.0)
    radii = np.broadcast_to(GAUSSIAN_RADII * 3.0, (4, STEPS, len(REGION_COVERAGES)))
    rows = step_coverage_table(d2, radii, gaussian_regions(), [1, 2])
    assert rows[2].startswith('| 1 (0.4 s) | 0.0 % → 100.0 % | 100.0 % → 100.0 % |')  # d = 2: outside 1 sigma only
