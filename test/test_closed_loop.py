"""The in-process closed loop: a short episode reaches its goal without collision; a learned forecaster gets
the perceived histories (never the future) and its obstacles steer the planner."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from dynoslam_common.forecasts import PedestrianForecast
from dynoslam_common.seeds import HELD_OUT_FIRST_SEED, TEST_SEEDS, TRAIN_SEEDS
from dynoslam_experiments.closed_loop import (
    HISTORY_LENGTH,
    ClosedLoopConfig,
    mean_jerk,
    path_length,
    run_episode,
    stalled_time,
    summarize,
    time_within,
)
from dynoslam_experiments.report_runs import ReportSettings
from dynoslam_experiments.runs import ClosedLoopExperiment
from dynoslam_sim.scenario import Reaction, ScenarioConfig, ScenarioFamily
from dynoslam_sim.simulation import Status

SEED = 1  # the robot reaches its goal in about 5 s


def test_ground_truth_episode_reaches_the_goal_and_summarises() -> None:
    result = run_episode(SEED, ClosedLoopConfig(perception='ground_truth', predictor='cvm'))
    assert result.success and not result.collision and result.status is Status.GOAL_REACHED
    assert result.perceived_goal_reached and result.min_distance > 0.65 and not result.timeout
    assert 0.0 < result.time_to_goal < 25.0 and result.path_length > 4.0
    summary = summarize([result])
    assert summary.success.mean == 1.0 and summary.success.n == 1 and summary.failed_seeds == []
    assert summary.timeout.mean == 0.0 and summary.planner_solve_ms.p95 > 0.0


def test_a_learned_forecaster_gets_the_perceived_histories() -> None:
    calls: list[tuple[list[int], np.ndarray, np.ndarray | None]] = []

    def forecaster(
        ids: list[int], histories: np.ndarray, robot: np.ndarray | None, horizon: int
    ) -> list[PedestrianForecast]:
        calls.append((ids, histories, robot))
        velocity = histories[:, -1] - histories[:, -2]  # constant velocity per step
        steps = np.arange(1, horizon + 1)[None, :, None]
        means = histories[:, -1][:, None] + steps * velocity[:, None]
        return [PedestrianForecast(0, 0.1, m, np.tile(0.01 * np.eye(2), (horizon, 1, 1))) for m in means]

    config = ClosedLoopConfig(perception='ground_truth', predictor='learned')
    result = run_episode(SEED, config, lambda: forecaster)
    assert result.success and not result.collision
    ids, histories, robot = calls[-1]
    assert histories.shape == (len(ids), HISTORY_LENGTH, 2) and np.isfinite(histories[:, -2:]).all()
    assert robot is not None and robot.shape == (HISTORY_LENGTH, 2)
    _, first, _ = calls[0]
    assert np.isnan(first[:, :-2]).all()  # the second tick: two positions known, nothing invented

    with pytest.raises(ValueError, match='learned'):
        run_episode(SEED, config)
    with pytest.raises(ValueError, match='learned'):
        run_episode(SEED, ClosedLoopConfig(perception='ground_truth', predictor='cvm'), lambda: forecaster)


DT = 0.1  # [s] the closed loop's tick


def test_path_length_and_jerk_of_hand_made_paths() -> None:
    square = np.array([[0.0, 0.0], [3.0, 0.0], [3.0, 4.0], [0.0, 4.0]])
    assert path_length(square) == pytest.approx(10.0) and path_length(square[:1]) == 0.0
    t = np.arange(30) * DT
    straight = np.column_stack([1.2 * t, np.zeros_like(t)])  # constant velocity: no jerk
    assert mean_jerk(straight, DT) == pytest.approx(0.0, abs=1e-9)
    cubic = np.column_stack([t**3, np.zeros_like(t)])  # x = t³: third derivative 6 m/s³ everywhere
    assert mean_jerk(cubic, DT) == pytest.approx(6.0)
    assert np.isnan(mean_jerk(straight[:3], DT))


def test_proxemic_times_and_stalled_time_of_hand_made_samples() -> None:
    gaps = np.array([2.0, 1.0, 0.5, 0.44, 0.2, -0.1, 0.45, 1.2, np.inf])  # body gaps per tick [m]
    intimate, personal = ClosedLoopConfig().intimate_space, ClosedLoopConfig().personal_space
    assert time_within(gaps, -np.inf, intimate, DT) == pytest.approx(0.3)  # 0.44, 0.2, -0.1 (overlap)
    assert time_within(gaps, intimate, personal, DT) == pytest.approx(0.3)  # 1.0, 0.5, 0.45; 1.2 is outside
    # 10 ticks: 4 at 1 m/s, 3 parked, 2 creeping at 0.05 m/s, 1 at 0.2 m/s
    speeds = [1.0] * 4 + [0.0] * 3 + [0.05] * 2 + [0.2]
    path = np.column_stack([np.concatenate([[0.0], np.cumsum(np.array(speeds) * DT)]), np.zeros(11)])
    assert stalled_time(path, DT, ClosedLoopConfig().stall_speed) == pytest.approx(0.5)


def test_episode_metrics_agree_with_its_trajectory() -> None:
    result = run_episode(SEED, ClosedLoopConfig(perception='ground_truth', predictor='cvm'), keep_trajectory=True)
    robot, crowd = result.trajectory.robot, result.trajectory.pedestrians
    assert result.path_length == pytest.approx(path_length(robot))
    assert result.jerk == pytest.approx(mean_jerk(robot, DT))
    gaps = np.linalg.norm(crowd - robot[:, None], axis=2).min(axis=1) - 0.3 - 0.35  # bodies: radii 0.3 and 0.35
    assert result.intimate_time == pytest.approx(time_within(gaps[:-1], -np.inf, 0.45, DT))
    assert result.personal_time == pytest.approx(time_within(gaps[:-1], 0.45, 1.2, DT))
    assert 0.0 < result.intimate_time + result.personal_time <= result.time_to_goal
    assert 0.0 <= result.stalled_time < result.time_to_goal and result.fallbacks >= 0
    summary = summarize([result])
    assert summary.intimate_time.mean == result.intimate_time and summary.jerk.mean == pytest.approx(result.jerk)
    assert summary.min_distance.mean == pytest.approx(result.min_distance) and summary.timeout_seeds == []


def test_summary_rates_have_wilson_intervals_and_list_the_failing_seeds() -> None:
    base = run_episode(SEED, ClosedLoopConfig(perception='ground_truth', predictor='cvm'))
    crashed = replace(base, seed=7, success=False, collision=True, status=Status.TIMEOUT, time_to_goal=float('nan'))
    summary = summarize([base, crashed, replace(base, seed=8)])
    assert summary.success.mean == pytest.approx(2 / 3) and 0.0 < summary.success.low < summary.success.high < 1.0
    assert summary.failed_seeds == [7] and summary.collision_seeds == [7] and summary.timeout_seeds == [7]
    assert summary.time_to_goal.n == 2  # over the successful episodes


def test_closed_loop_runs_on_held_out_seeds_by_default() -> None:
    assert HELD_OUT_FIRST_SEED == 6000 == TEST_SEEDS.stop and TRAIN_SEEDS.stop == TEST_SEEDS.start == 5500
    assert ClosedLoopExperiment().seed == HELD_OUT_FIRST_SEED
    assert ReportSettings(data=Path('data')).closed_loop_seed == HELD_OUT_FIRST_SEED
    from dynoslam_tools.cli import build_parser

    args = build_parser().parse_args(
        ['closed-loop', '--scenario', 'circle', '--pedestrians', '20', '--reaction', 'invisible']
    )
    assert args.seed == HELD_OUT_FIRST_SEED and (args.scenario, args.pedestrians, args.reaction) == (
        'circle',
        20,
        'invisible',
    )


def test_a_crowd_option_reaches_the_episode() -> None:
    config = ClosedLoopConfig(
        perception='ground_truth',
        predictor='cvm',
        pedestrians=4,
        max_duration=1.0,
        scenario=ScenarioConfig(family=ScenarioFamily.CIRCLE, reaction=Reaction.INVISIBLE),
    )
    result = run_episode(HELD_OUT_FIRST_SEED, config, keep_trajectory=True)
    assert result.pedestrians == 4 and result.timeout
    np.testing.assert_allclose(np.hypot(*result.trajectory.robot[0]), 4.0)  # the robot starts on the circle


def test_a_command_delay_holds_each_command_back_by_its_ticks() -> None:
    """command_delay_ticks models the graph's loop latency: the first planned command moves the robot a tick later."""
    from dynoslam_experiments.closed_loop import ClosedLoopConfig, run_episode

    moves = {}
    for delay in (0, 1):
        config = ClosedLoopConfig(
            perception='ground_truth', predictor='cvm', max_duration=0.3, command_delay_ticks=delay
        )
        path = run_episode(3, config, keep_trajectory=True).trajectory.robot
        moves[delay] = np.linalg.norm(np.diff(path[:3], axis=0), axis=1)
    assert moves[0][0] > 0.0 and moves[1][0] == 0.0  # the delayed loop stands still for its first tick
    assert moves[1][1] > 0.0


def test_slam_perception_without_ids_plans_around_the_backends_tracks_and_posts(monkeypatch) -> None:
    """association none: the sensor gives no ids, the backend's SweepTracker associates; the planner gets its
    track ids (from TRACK_ID_BASE) and the posts it found (from LANDMARK_ID_BASE), and the robot gets home."""
    from dynoslam_common.agent_ids import LANDMARK_ID_BASE, TRACK_ID_BASE, Association
    from dynoslam_planner.mpc import MpcPlanner

    seen: list[list[int]] = []
    plan = MpcPlanner.plan

    def recording_plan(self, pose, goal, obstacles, command):
        seen.append([o.pedestrian for o in obstacles])
        return plan(self, pose, goal, obstacles, command)

    monkeypatch.setattr(MpcPlanner, 'plan', recording_plan)
    config = ClosedLoopConfig(perception='slam', predictor='cvm', association=Association.NONE, max_duration=8.0)
    result = run_episode(SEED, config)
    assert result.success and not result.collision
    ids = {i for tick in seen for i in tick}
    assert {i for i in ids if i < LANDMARK_ID_BASE} and all(i >= TRACK_ID_BASE for i in ids)
    posts = [[i for i in tick if i >= LANDMARK_ID_BASE] for tick in seen]
    assert not posts[0] and len(posts[-1]) >= 4  # none at the start, found within the first second
    with pytest.raises(ValueError, match='needs the slam perception'):
        ClosedLoopConfig(perception='ground_truth', association=Association.NONE)


def test_success_gap_pairs_the_seeds_and_its_verdict_follows_the_numbers() -> None:
    from dynoslam_experiments.closed_loop import GapVerdict, success_gap

    reference = dict.fromkeys(range(100), True) | {92: False}
    one_worse = reference | {87: False}  # one more failure in 100: -1 point, interval about [-3, 1] points
    gap = success_gap(one_worse, reference)
    assert gap.difference.mean == pytest.approx(-0.01) and gap.difference.low < -0.01 < 0.0 < gap.difference.high
    assert (gap.seeds, gap.only_reference, gap.only_perception) == (100, [87], [])
    assert gap.verdict is GapVerdict.MET
    assert success_gap(one_worse | {3: False}, reference).verdict is GapVerdict.NOT_MET  # -2 points
    assert success_gap(reference, reference).verdict is GapVerdict.ESTABLISHED  # identical: [0, 0]
    assert success_gap(one_worse, reference, within=0.05).verdict is GapVerdict.ESTABLISHED
    with pytest.raises(ValueError, match='no seed in common'):
        success_gap({1: True}, {2: True})


def _written_run(tmp_path: Path, name: str, base, failed: set[int], **experiment) -> Path:
    """A ``closed-loop --write`` JSON of seeds 6000-6009 in which ``failed`` time out."""
    import json

    from dynoslam_common.records import to_json
    from dynoslam_experiments.run_results import ClosedLoopRun
    from dynoslam_experiments.runs import Machine

    seeds = range(HELD_OUT_FIRST_SEED, HELD_OUT_FIRST_SEED + 10)
    episodes = [
        replace(base, seed=s, success=False, status=Status.TIMEOUT, time_to_goal=float('nan'))
        if s in failed else replace(base, seed=s)
        for s in seeds
    ]
    run = ClosedLoopRun(
        ClosedLoopExperiment(episodes=10, **experiment), 0.39, (seeds[0], seeds[-1]), summarize(episodes),
        Machine.here(),
    )
    path = tmp_path / f'{name}.json'
    path.write_text(json.dumps(to_json(run), default=str))
    return path


def test_closed_loop_gap_pairs_two_written_runs_and_refuses_other_episodes(tmp_path, capsys) -> None:
    import json

    from dynoslam_tools.cli import main
    from dynoslam_tools.commands.closed_loop_gap import load_run

    written = tmp_path / 'one.md'  # closed-loop --write writes the run's JSON beside its page
    assert main(['closed-loop', '--seed', str(SEED), '--episodes', '1', '--perception', 'ground_truth',
                 '--write', str(written)]) == 0
    one = load_run(written.with_suffix('.json'))
    assert one.seeds == (SEED, SEED) and one.summary.success.mean == 1.0 and one.experiment.perception == 'ground_truth'
    capsys.readouterr()
    base = run_episode(SEED, ClosedLoopConfig(perception='ground_truth', predictor='cvm'))
    reference = _written_run(tmp_path, 'truth', base, {6003}, perception='ground_truth')
    slam = _written_run(tmp_path, 'slam', base, {6003, 6005, 6007}, perception='slam', association='none')
    page = tmp_path / 'gap.md'
    assert main(['closed-loop-gap', str(slam), '--reference', str(reference), '--write', str(page), '--json']) == 0
    result = json.loads(capsys.readouterr().out.splitlines()[-1])
    assert result['seeds in common'] == 10 and result['difference, paired per seed [points]'] == '-20.0'
    assert result['only the reference succeeded'] == [6005, 6007] and result['only the run succeeded'] == []
    assert result['verdict'] == 'not met' and '(slam without ids, cvm forecasts)' in result['run']
    text = page.read_text()
    assert '| verdict | not met |' in text and 'dynoslam closed-loop-gap' in text
    assert main(['closed-loop-gap', str(reference), '--reference', str(reference), '--json']) == 0
    assert json.loads(capsys.readouterr().out.splitlines()[-1])['verdict'] == 'met, established'  # [0, 0]

    other = _written_run(tmp_path, 'circle', base, set(), perception='slam', scenario=ScenarioFamily.CIRCLE)
    assert main(['closed-loop-gap', str(other), '--reference', str(reference)]) == 2
    assert 'the runs are not of the same episodes: scenario: circle vs random' in (
        capsys.readouterr().err)
    assert main(['closed-loop-gap', str(tmp_path / 'absent.json'), '--reference', str(reference)]) == 2
    assert 'absent.json: no such file (closed-loop --write FILE.md writes FILE.json beside)' in capsys.readouterr().err
    page.write_text('not json')
    assert main(['closed-loop-gap', str(page), '--reference', str(reference)]) == 2
    assert 'gap.md: not a closed-loop run (JSONDecodeError' in capsys.readouterr().err
