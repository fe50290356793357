"""``dynoslam graph-eval``: bag scoring on a synthetic bag, summary and goals, and one real episode of the graph."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from bag_helpers import GOAL, STATUS_ROWS, write_episode_bag
from cli_process import CliProcess
from rosbags.highlevel import AnyReader

from dynoslam_common.seeds import HELD_OUT_FIRST_SEED
from dynoslam_experiments.bag_episode import read_bag, sim_time_of
from dynoslam_experiments.closed_loop import ClosedLoopConfig
from dynoslam_experiments.graph_scoring import (
    MIN_FRESH_SHARE,
    AgeSource,
    EpisodeSpec,
    Verdict,
    comparison_table,
    goals,
    score_episode,
    summarize,
)

SPEC = EpisodeSpec(seed=7, goal=GOAL, goal_radius=0.35, fresh_bound=0.5)


@pytest.fixture(scope='module')
def bags(tmp_path_factory: pytest.TempPathFactory) -> dict[bool, Path]:
    """The synthetic episode with and without planner/status."""
    root = tmp_path_factory.mktemp('bags')
    return {status: write_episode_bag(root / f'status_{status}', status) for status in (True, False)}


def test_sim_time_of_a_log_time_is_the_last_clock_before_it() -> None:
    times = sim_time_of(np.array([5, 10, 15, 30]), np.array([10, 20]), np.array([1.0, 2.0]))
    assert np.isnan(times[0]) and times[1:].tolist() == [1.0, 1.0, 2.0]


def test_outcome_and_distances_come_from_the_true_robot(bags) -> None:
    episode = score_episode(read_bag(bags[True]), SPEC)
    assert episode.success and episode.time_to_goal == pytest.approx(0.7)  # 1 - 0.7 m within 0.35 m
    assert episode.min_distance == pytest.approx(0.6)  # pedestrian 1 when the robot passes x = 0.5
    config = ClosedLoopConfig()
    assert config.near_miss_distance > config.collision_distance > 0.6  # so both count
    assert episode.collision and episode.near_miss
    assert episode.pedestrians == 2 and episode.duration == pytest.approx(1.0)
    assert episode.path_length == pytest.approx(1.0) and episode.perceived_goal_reached


def test_a_far_goal_is_a_failure_without_time_to_goal(bags) -> None:
    far = EpisodeSpec(seed=7, goal=(5.0, 0.0), goal_radius=0.35, fresh_bound=0.5)
    episode = score_episode(read_bag(bags[True]), far)
    assert not episode.success and math.isnan(episode.time_to_goal) and episode.perceived_goal_reached is False


def test_planner_view_from_planner_status(bags) -> None:
    episode = score_episode(read_bag(bags[True]), SPEC)
    assert episode.forecast_age_source is AgeSource.PLANNER_STATUS
    assert episode.planner_ticks == len(STATUS_ROWS) == 10
    assert episode.fallbacks == 1 and episode.stops == 1
    assert episode.stale_share == pytest.approx(0.1)  # the first tick had no forecast
    assert episode.first_fresh == pytest.approx(0.2)
    ages = [row[1] for row in STATUS_ROWS]
    np.testing.assert_allclose(episode.forecast_ages, ages)
    np.testing.assert_allclose(episode.solve_times, [row[3] for row in STATUS_ROWS])


def test_planner_view_without_planner_status_from_the_stamps(bags) -> None:
    """Forecast k reaches the recorder after cmd_vel k but after clock k too: tick k planned from forecast k-1."""
    episode = score_episode(read_bag(bags[False]), SPEC)
    assert episode.forecast_age_source is AgeSource.BAG_STAMPS
    assert episode.planner_ticks == 10
    np.testing.assert_allclose(episode.forecast_ages, 0.1)
    assert episode.stale_share == 0.0
    assert episode.fallbacks is None and episode.stops is None and len(episode.solve_times) == 0
    strict = EpisodeSpec(seed=7, goal=GOAL, goal_radius=0.35, fresh_bound=0.05)
    assert score_episode(read_bag(bags[False]), strict).stale_share == 1.0


def test_summary_pools_ticks_and_marks_what_is_unavailable(bags) -> None:
    with_status = score_episode(read_bag(bags[True]), SPEC)
    without = score_episode(read_bag(bags[False]), EpisodeSpec(8, (5.0, 0.0), 0.35, 0.5))
    summary = summarize([with_status, without])
    assert summary['episodes'] == 2 and summary['seeds'] == [7, 8]
    assert summary['success']['mean'] == 0.5 and summary['failed_seeds'] == [8]
    assert summary['collision']['mean'] == 1.0 and summary['collision_seeds'] == [7, 8]
    assert summary['planner_ticks'] == 20 and summary['fresh_share'] == pytest.approx(19 / 20)
    assert summary['fresh_share_after_start'] == 1.0  # the stale tick was the first one
    assert summary['first_fresh_s']['mean'] == pytest.approx((0.2 + 0.1) / 2)
    pooled = np.concatenate([with_status.forecast_ages, without.forecast_ages])
    assert summary['forecast_age_ms']['p95'] == pytest.approx(1e3 * np.nanpercentile(pooled, 95))
    assert summary['fallbacks'] == 'unavailable'  # one bag has no planner/status
    assert summarize([with_status])['fallbacks']['mean'] == 1.0


def test_goals_against_the_in_process_loop(bags) -> None:
    episode = score_episode(read_bag(bags[True]), SPEC)
    graph = summarize([episode])
    in_process = {'success': {'mean': 1.0, 'ci95': [1.0, 1.0]}, 'collision': {'mean': 1.0, 'ci95': [1.0, 1.0]}}
    verdicts = [check.verdict for check in goals(graph, in_process)]
    # success 1 >= 0.97, 1 collision <= 1, p95 of ages 0.2 s > 0.15 s, 90 % fresh < 99 %
    assert verdicts == [Verdict.MET, Verdict.MET, Verdict.NOT_MET, Verdict.NOT_MET]
    worse = {'success': {'mean': 1.0, 'ci95': [1.0, 1.0]}, 'collision': {'mean': 0.0, 'ci95': [0.0, 0.0]}}
    assert goals({**graph, 'success': {'mean': 0.96}}, worse)[0].verdict is Verdict.NOT_MET
    assert goals(graph, worse)[1].verdict is Verdict.NOT_MET
    assert [c.verdict for c in goals(graph, None)][:2] == [Verdict.UNAVAILABLE] * 2
    assert MIN_FRESH_SHARE == 0.99
    table = comparison_table(graph, in_process)
    assert '| success rate | 1.000 [0.207, 1.000] | 1.000 [1.000, 1.000] | +0.000 |' in table  # Wilson over 1 episode


def test_held_out_seeds_follow_the_dataset_split() -> None:
    from dynoslam_experiments.dataset import split_ranges

    split = split_ranges(0, 6000)
    assert split['train'][-1] == 5499 and split['test'] == list(range(5500, 6000))
    assert split['test'][-1] + 1 == HELD_OUT_FIRST_SEED


def _bag_counts(bag: Path) -> tuple[dict[str, int], float, float]:
    """Messages per topic, last ground-truth stamp [s] and the smallest robot-pedestrian distance, read directly."""
    with AnyReader([bag]) as reader:
        counts = {c.topic: c.msgcount for c in reader.connections}
        truth = [c for c in reader.connections if c.topic == '/ground_truth']
        last, closest = 0.0, math.inf
        for connection, _, raw in reader.messages(connections=truth):
            message = reader.deserialize(raw, connection.msgtype)
            last = message.header.stamp.sec + 1e-9 * message.header.stamp.nanosec
            robot = message.agents[0].position
            for agent in message.agents[1:]:
                closest = min(closest, math.hypot(agent.position.x - robot.x, agent.position.y - robot.y))
    return counts, last, closest


def test_one_short_episode_of_the_real_graph(ros_env, tmp_path) -> None:
    seed = HELD_OUT_FIRST_SEED
    run = CliProcess(
        ['graph-eval', '--episodes', '1', '--model', 'cvm', '--no-in-process', '--out', str(tmp_path), '--json',
         '-p', 'hsfm_sim.num_pedestrians:=2', '-p', 'hsfm_sim.max_duration:=3.0'],
        ros_env,
    )
    assert run.finish(timeout_s=300) == 0, run.output()
    result = run.json_result()
    assert result['seeds'] == [seed, seed] and result['bags'] == str(tmp_path / 'bags')
    row = result['per_episode'][0]
    counts, last, closest = _bag_counts(tmp_path / 'bags' / f'seed{seed}')
    assert row['exit_code'] == 0 and row['pedestrians'] == 2
    assert row['duration'] == pytest.approx(last) and last == pytest.approx(3.0)  # the time limit, or the goal
    assert row['min_distance'] == pytest.approx(closest)
    status = '/planner/status' in counts
    assert row['planner_ticks'] == counts['/planner/status' if status else '/cmd_vel']
    assert row['forecast_age_source'] == (AgeSource.PLANNER_STATUS if status else AgeSource.BAG_STAMPS).value
    assert (row['fallbacks'] is None) == (not status)
    assert set(row['cpu_s']) == {'hsfm_sim', 'dynamic_slam', 'motion_predictor', 'mpc_planner', 'recorder', 'total'}
    nodes = sum(v for k, v in row['cpu_s'].items() if k != 'total')
    assert 0.0 < nodes <= row['cpu_s']['total'] + 0.1  # sampled nodes within the exact total of the launch
    assert row['cpu_s']['total'] > 0.0 and row['wall_s'] > 3.0
    assert result['graph']['episodes'] == 1 and result['in_process'] is None
    assert result['goals']['success rate (graph >= in-process - 3 points)'] == 'unavailable'
    for moment in ('before', 'after'):  # the host's speed, beside the real-time figures
        speed = result[f'machine speed {moment}']
        assert 'a fixed Python loop' in speed and 'GFLOP/s' in speed


def test_episode_spec_takes_goal_and_radius_from_the_scenario_and_the_simulator_defaults() -> None:
    from dynoslam_common.parameters import load_defaults
    from dynoslam_sim.scenario import generate_scenario
    from dynoslam_tools.graph_eval import episode_spec

    spec = episode_spec(6001, {'hsfm_sim': {'num_pedestrians': '2'}})
    assert spec.goal == pytest.approx(tuple(generate_scenario(6001, num_pedestrians=2).robot_goal))
    assert spec.goal_radius == load_defaults('dynoslam_sim', 'hsfm_sim')['goal_radius']
    assert spec.fresh_bound == load_defaults('dynoslam_planner', 'mpc_planner')['max_forecast_age']
    assert episode_spec(6001, {'hsfm_sim': {'goal_radius': '0.5'}}).goal_radius == 0.5


def test_scoring_needs_no_estimated_id_so_track_ids_score_the_same(bags) -> None:
    """With ``association: none`` the estimates carry the backend's track ids: the outcome, distances and
    planner view come from ground truth, the goal and the planner's ticks alone, never from an estimate's id."""
    from dataclasses import replace

    from dynoslam_common.agent_ids import TRACK_ID_BASE

    bag = read_bag(bags[True])
    frames = len(bag.pedestrian_estimate_times)
    estimated = np.full((frames, len(bag.pedestrian_ids) + 1, 2), np.nan)
    estimated[:, -1] = 1.0  # one pedestrian seen by the backend under its track id only
    relabelled = replace(
        bag,
        pedestrian_ids=np.r_[bag.pedestrian_ids, TRACK_ID_BASE],
        pedestrians_true=np.concatenate((bag.pedestrians_true, np.full((len(bag.truth_times), 1, 2), np.nan)), 1),
        pedestrians_estimated=estimated,
    )
    by_id, by_track = score_episode(bag, SPEC), score_episode(relabelled, SPEC)
    assert by_track.as_row() == by_id.as_row()


def test_the_in_process_twin_forecasts_with_the_predictor_node_s_model_cvm_too(monkeypatch) -> None:
    """graph-eval's in-process loop takes the motion_predictor's model, also CVM (last displacement, covariance
    from the acceleration density), not the backend's own CVM forecast the graph does not plan with."""
    from argparse import Namespace

    from dynoslam_experiments import runs, slam_priors
    from dynoslam_tools.graph_eval import in_process_experiment

    made: list[str] = []
    original = slam_priors.make_planner_forecaster

    def recording(model: str, **options: object):
        made.append(model)
        return original(model, **options)

    monkeypatch.setattr(slam_priors, 'make_planner_forecaster', recording)
    experiment = in_process_experiment(Namespace(model='cvm', episodes=1, seed=1, association='ids'))
    assert experiment.predictor_node and experiment.perception == 'slam'
    episodes, _ = runs.run_closed_loop(experiment)
    assert made == ['cvm'] and episodes[0].success
    made.clear()
    runs.run_closed_loop(runs.ClosedLoopExperiment(predictor='cvm', episodes=1, seed=1))
    assert made == []  # without it, 'cvm' is the backend's forecast


def test_seed_by_seed_pairs_outcomes_and_times_and_tests_the_sign_of_the_time_gap() -> None:
    from dynoslam_experiments.graph_scoring import paired_gap, sign_test

    assert sign_test(0, 0) == 1.0 and sign_test(3, 3) == 1.0
    assert sign_test(5, 0) == pytest.approx(2 / 32) and sign_test(0, 6) == pytest.approx(2 / 64)

    def row(seed: int, success: bool, time: float, collision: bool = False) -> dict[str, object]:
        return {'seed': seed, 'success': success, 'collision': collision, 'time_to_goal': time}

    graph = [row(1, True, 5.0), row(2, True, 6.1), row(3, False, math.nan), row(4, True, 7.0, True), row(9, True, 1.0)]
    in_process = [row(1, True, 5.0), row(2, True, 6.0), row(3, True, 4.0), row(4, True, 7.5), row(5, True, 3.0)]
    gap = paired_gap(graph, in_process)
    assert gap.seeds == 4  # 9 and 5 ran in one loop only
    assert gap.success_only_in_process == [3] and gap.success_only_graph == []
    assert gap.collision_only_graph == [4] and gap.collision_only_in_process == []
    assert (gap.later, gap.earlier, gap.same) == (1, 1, 1)
    assert gap.time_to_goal_median == pytest.approx(0.0) and gap.time_to_goal_mean == pytest.approx(-0.4 / 3)
    assert gap.sign_p == 1.0 and not gap.systematic
    lines = gap.describe()
    assert 'only in-process: 3' in lines[1] and 'no systematic gap' in lines[-1] and 'median +0.00 s' in lines[3]

    later = paired_gap([row(s, True, 6.0) for s in range(8)], [row(s, True, 5.0) for s in range(8)])
    assert later.later == 8 and later.sign_p == pytest.approx(2 / 256) and later.systematic
    assert 'a systematic gap' in later.describe()[-1]
