"""The simulated dataset: schema, robot rows, detections against ground truth, determinism, resume, split, loader."""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq
import pytest

from dynoslam_experiments import dataset
from dynoslam_experiments.closed_loop import run_episode
from dynoslam_experiments.dataset import (
    AGENTS_SCHEMA,
    DETECTIONS_SCHEMA,
    episode_info,
    episode_path,
    generate,
    generate_episode,
    load_trajectories,
    split_seeds,
)
from dynoslam_tools.commands import generate as generate_command

SEEDS = [1, 11]  # short episodes (the robot reaches its goal in a few seconds)
EPISODES = 24  # the dataset's range: seeds 0..23, train 0..21, test 22..23; only SEEDS are generated


@pytest.fixture(scope='module')
def directory(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A dataset of which only SEEDS are generated."""
    out = tmp_path_factory.mktemp('dataset')
    summary = generate(out, EPISODES, 0, workers=1, progress=False, seeds=SEEDS)
    assert summary['generated'] == len(SEEDS) and summary['skipped'] == 0
    return out


def read(directory: Path, table: str, seed: int) -> pa.Table:
    return pq.read_table(episode_path(directory, table, seed))


def assert_bit_identical(a: pa.Table, b: pa.Table) -> None:
    """Same schema and metadata, same bytes in every column (NaN included)."""
    assert a.schema.equals(b.schema, check_metadata=True)
    for name in a.column_names:
        assert a[name].to_numpy().tobytes() == b[name].to_numpy().tobytes(), name


def test_schema_and_dtypes(directory: Path) -> None:
    for seed in SEEDS:
        agents, detections = read(directory, 'agents', seed), read(directory, 'detections', seed)
        assert agents.schema.equals(AGENTS_SCHEMA) and detections.schema.equals(DETECTIONS_SCHEMA)
        assert agents['agent_id'].type == pa.int32() and agents['x'].type == pa.float64()
        assert pc.all(pc.equal(agents['episode'], seed)).as_py()
        assert episode_info(agents)['status'] == 'goal_reached'


def test_one_robot_row_first_in_every_step(directory: Path) -> None:
    agents = read(directory, 'agents', SEEDS[0]).to_pydict()
    step, agent = np.array(agents['step']), np.array(agents['agent_id'])
    steps = step.max() + 1
    pedestrians = len(np.unique(agent)) - 1
    assert len(step) == steps * (pedestrians + 1)
    np.testing.assert_array_equal(agent.reshape(steps, -1), np.tile(np.arange(pedestrians + 1), (steps, 1)))
    np.testing.assert_allclose(np.array(agents['time']), 0.1 * step, atol=1e-12)
    robot = agent == 0
    command, odometry = np.array(agents['command_speed']), np.array(agents['odometry_speed'])
    assert np.isnan(command[~robot]).all() and np.isnan(odometry[~robot]).all()
    assert np.isfinite(command[robot][:-1]).all() and np.isnan(command[robot][-1])  # none after the end
    assert np.isnan(odometry[robot][0]) and np.isfinite(odometry[robot][1:]).all()  # none before the start
    assert np.abs(odometry[robot][1:] - command[robot][:-1]).max() < 5 * 0.05  # noise sigma 0.05 m/s


def test_detections_match_ground_truth(directory: Path) -> None:
    agents, detections = read(directory, 'agents', SEEDS[0]), read(directory, 'detections', SEEDS[0])
    robot = agents.filter(pc.equal(agents['agent_id'], 0)).to_pydict()
    pose = np.column_stack((robot['x'], robot['y'], robot['heading']))
    truth = agents.filter(pc.not_equal(agents['agent_id'], 0))
    truth = truth.join(detections.select(['step', 'agent_id', 'range', 'bearing']), ['step', 'agent_id'])
    truth = truth.sort_by([('step', 'ascending'), ('agent_id', 'ascending')]).to_pydict()
    step = np.array(truth['step'])
    offset = np.column_stack((truth['x'], truth['y'])) - pose[step, :2]
    true_range = np.hypot(*offset.T)
    seen = ~np.isnan(np.array(truth['range'], dtype=float))
    np.testing.assert_array_equal(seen, true_range <= 10.0)  # 360 deg, 10 m, no misses
    assert detections.num_rows == seen.sum()  # no clutter
    assert np.abs(np.array(truth['range'])[seen] - true_range[seen]).max() < 5 * 0.05
    true_bearing = np.arctan2(offset[:, 1], offset[:, 0]) - pose[step, 2]
    error = np.angle(np.exp(1j * (np.array(truth['bearing'])[seen] - true_bearing[seen])))
    assert np.abs(error).max() < 5 * 0.02


def test_episode_is_deterministic_and_matches_the_closed_loop(directory: Path) -> None:
    first = generate_episode(SEEDS[0])
    generate_episode(SEEDS[1])  # the cached planner must not carry anything over
    again = generate_episode(SEEDS[0])
    for table, a, b in zip(dataset.TABLES, first, again, strict=True):
        assert_bit_identical(a, b)
        assert_bit_identical(read(directory, table, SEEDS[0]), a)
    result = run_episode(SEEDS[0], dataset.CONFIG)  # the dataset's scenario: no posts
    robot = first[0].filter(pc.equal(first[0]['agent_id'], 0))
    path = np.column_stack((robot['x'].to_numpy(), robot['y'].to_numpy()))
    assert episode_info(first[0])['status'] == result.status.value
    assert np.linalg.norm(np.diff(path, axis=0), axis=1).sum() == pytest.approx(result.path_length, abs=1e-12)


def test_resume_writes_nothing_new(directory: Path) -> None:
    files = sorted(directory.rglob('*.parquet'))
    before = [f.stat().st_mtime_ns for f in files]
    summary = generate(directory, EPISODES, 0, workers=1, progress=False, seeds=SEEDS)
    assert summary['generated'] == 0 and summary['skipped'] == len(SEEDS)
    assert summary['status_counts'] == {'goal_reached': len(SEEDS)}
    assert sorted(directory.rglob('*.parquet')) == files
    assert [f.stat().st_mtime_ns for f in files] == before


def test_refuses_another_dataset_and_foreign_seeds(directory: Path) -> None:
    with pytest.raises(ValueError, match='another dataset'):
        generate(directory, EPISODES + 1, 0, workers=1, progress=False, seeds=[])
    with pytest.raises(ValueError, match='seeds must lie'):
        generate(directory, EPISODES, 0, workers=1, progress=False, seeds=[EPISODES])


def test_split_sizes(directory: Path) -> None:
    assert split_seeds(directory, 'train') == list(range(22))
    assert split_seeds(directory, 'test') == [22, 23]
    split = dataset.split_ranges(100, 6000)
    assert (len(split['train']), len(split['test'])) == (5500, 500)
    assert split['train'][0] == 100 and split['test'] == list(range(5600, 6100))
    assert [len(s) for s in dataset.split_ranges(0, 2).values()] == [1, 1]
    with pytest.raises(ValueError):
        split_seeds(directory, 'validation')


def test_the_directory_is_the_table(directory: Path) -> None:
    agents = pq.read_table(directory / 'agents')
    assert sorted(pc.unique(agents['episode']).to_pylist()) == SEEDS
    assert agents.num_rows == sum(read(directory, 'agents', s).num_rows for s in SEEDS)
    assert pq.read_table(directory / 'detections').schema.equals(DETECTIONS_SCHEMA)


def test_load_trajectories(directory: Path, caplog: pytest.LogCaptureFixture) -> None:
    with caplog.at_level(logging.WARNING):
        trajectories = load_trajectories(directory, 'train')
    assert '20 of the 22 train episodes are not generated' in caplog.text
    assert len(trajectories) == len(SEEDS) and len(load_trajectories(directory, 'train', limit=1)) == 1
    assert load_trajectories(directory, 'test') == []
    agents = read(directory, 'agents', SEEDS[0]).to_pydict()
    scene = trajectories[0]
    steps = max(agents['step']) + 1
    assert scene.dt == pytest.approx(0.1) and scene.robot.shape == (steps, 2)
    np.testing.assert_array_equal(scene.ids, np.arange(1, len(scene.ids) + 1))
    assert scene.positions.shape == (steps, len(scene.ids), 2) and np.isfinite(scene.positions).all()
    xy = np.column_stack((agents['x'], agents['y'])).reshape(steps, -1, 2)
    np.testing.assert_array_equal(scene.robot, xy[:, 0])
    np.testing.assert_array_equal(scene.positions, xy[:, 1:])


def test_trajectories_have_nan_where_absent() -> None:
    table = pa.table({'step': [0, 0, 1, 1], 'agent_id': [0, 5, 0, 7], 'x': [0.0, 1.0, 2.0, 3.0], 'y': [0.0] * 4})
    scene = dataset._trajectories(table, 0.1)
    np.testing.assert_array_equal(scene.ids, [5, 7])
    assert np.isnan(scene.positions[1, 0]).all() and np.isnan(scene.positions[0, 1]).all()
    np.testing.assert_array_equal(scene.positions[0, 0], [1.0, 0.0])


def test_command_line_generates_one_split(tmp_path: Path) -> None:
    parser = argparse.ArgumentParser()
    generate_command.add_arguments(parser)
    args = parser.parse_args(
        ['--out', str(tmp_path), '--seed', '10', '--episodes', '2', '--split', 'test', '--no-progress']
    )
    summary = generate_command.run(args)
    assert summary['generated'] == 1 and (args.workers, summary['requested']) == (1, 1)
    assert episode_path(tmp_path, 'agents', 11).exists() and not episode_path(tmp_path, 'agents', 10).exists()


def test_recording_replays_the_episode_into_the_backend_with_a_learned_forecaster(directory: Path) -> None:
    """The recorded inputs are the simulator's; the online protocol runs on them with a forecaster's priors."""
    from dynoslam_backend.graph import BackendConfig, MotionPrior
    from dynoslam_experiments.dataset import load_recording
    from dynoslam_experiments.slam_evaluation import EvaluationConfig, evaluate_online
    from dynoslam_experiments.slam_priors import LearnedForecaster
    from dynoslam_predictor.cvm import CvmPredictor
    from dynoslam_sim.sensors import SensorConfig

    recording = load_recording(directory, SEEDS[0])
    agents = read(directory, 'agents', SEEDS[0])
    assert len(recording.inputs) == len(recording.truth) == int(pc.max(agents['step']).as_py()) + 1
    detections = read(directory, 'detections', SEEDS[0])
    assert sum(len(s.detections.ids) for s in recording.inputs) == detections.num_rows
    assert recording.inputs[0].odometry is None and recording.inputs[1].odometry is not None
    assert [s.time_ns for s in recording.inputs[:3]] == [0, 100_000_000, 200_000_000]

    degraded = load_recording(directory, SEEDS[0], SensorConfig(field_of_view=np.radians(120), miss_probability=0.3))
    kept = [b for s in degraded.inputs for b in s.detections.bearings]
    assert 0 < len(kept) < 0.7 * detections.num_rows and np.abs(kept).max() <= np.radians(60)

    config = EvaluationConfig(backend=BackendConfig(motion_prior=MotionPrior.LEARNED), protocols=('online',))
    result = evaluate_online(recording, config, LearnedForecaster(CvmPredictor()))
    assert result.filtered.robot_rmse < 0.1 and result.filtered.lm_rmse < 0.3
    assert result.forecasts.errors.rmse[10] > 0.0 and len(result.forecast_latencies_s) == len(recording.inputs)


def test_estimated_histories_are_the_forecasters_input_with_true_futures(directory: Path) -> None:
    """Windows cut from an online backend run: estimated pasts near the truth, true futures, cached arrays."""
    from dynoslam_experiments.dataset import load_recording
    from dynoslam_experiments.estimated import ExtractionConfig, HistoryWindows, episode_windows, extract

    config = ExtractionConfig(history=3, horizon=5, stride=3, degraded_fraction=0.0)
    recording = load_recording(directory, SEEDS[0])
    windows = episode_windows(recording, config)
    assert 0 < len(windows) <= len(recording.inputs) // 3 + 1
    past, future, robot = windows[-1]
    assert past.shape[1:] == (4, 2) and future.shape[1:] == (5, 2) and robot.shape == (2, 2)
    now = past[:, -1]
    finite = np.isfinite(future[:, 0]).all(axis=1)
    assert finite.any() and np.all(np.linalg.norm(future[finite, 0] - now[finite], axis=1) < 0.5)
    truth_positions = {tuple(np.round(p, 6)) for t in recording.truth for p in t.positions}
    assert tuple(np.round(now[0], 6)) not in truth_positions  # an estimate, not a copy of the truth

    extracted = extract(directory, SEEDS, config)
    again = extract(directory, SEEDS, config)  # from the cache
    assert len(extracted) > len(windows) and (extracted.history, extracted.horizon) == (3, 5)
    np.testing.assert_array_equal(extracted.past, again.past)
    np.testing.assert_array_equal(extracted.window(len(windows) - 1)[0], past.astype(np.float32))
    batch = HistoryWindows.load(next((directory / 'estimated_histories').glob('*.npz'))).batch(np.array([0, 1]))
    assert batch.past.shape[0] == 2 and batch.past.shape[2:] == (4, 2)


def test_the_estimated_histories_cache_is_keyed_by_the_backend_code(monkeypatch: pytest.MonkeyPatch) -> None:
    """Windows cut by another backend are not reused: the key changes with the code, not between two calls."""
    from dynoslam_experiments import estimated

    config = estimated.ExtractionConfig()
    first = estimated.cache_path(Path('/data'), [1, 2], config)
    assert estimated.cache_path(Path('/data'), [1, 2], config) == first
    assert estimated.cache_path(Path('/data'), [1, 3], config) != first
    monkeypatch.setattr(estimated, 'code_fingerprint', lambda: 'another backend')
    assert estimated.cache_path(Path('/data'), [1, 2], config) != first


def test_train_command_fine_tunes_on_estimated_histories(directory: Path, tmp_path: Path) -> None:
    """``dynoslam train --histories estimated --init DIR``: the init card's configuration, estimated windows."""
    import json

    from dynoslam_experiments.estimated import HistoryWindows
    from dynoslam_predictor.training import Selection, TrainingConfig, save, train
    from dynoslam_tools.commands.train import run as run_train

    small = TrainingConfig(
        horizon=5, max_steps=4, eval_every=2, batch_size=4, val_windows=20, noise_steps=2, noise_samples=4,
        num_samples=4, calibration_windows=10,
    )
    predictor, card = train('gat', load_trajectories(directory, 'train'), load_trajectories(directory, 'train'), 0,
                            small, progress=False)
    save(predictor, card, tmp_path / 'init', 'gat')
    args = argparse.Namespace(
        model='gat', data=directory, seed=1, out=tmp_path / 'tuned', limit=None, val_fraction=0.5, test_windows=0,
        max_minutes=1.0, max_steps=3, threads=1, no_progress=True, histories='estimated', init=tmp_path / 'init',
        learning_rate=1e-4, workers=1, engine='local', ray_address=None, select=Selection.RMSE_HORIZON,
    )
    tuned = run_train(args)
    assert tuned['training']['horizon'] == 5 and tuned['training']['learning_rate'] == 1e-4
    assert tuned['training']['selection'] == 'rmse_horizon' and 'best_val_rmse_horizon' in tuned['log']
    assert tuned['provenance']['command'][-4:-2] == ['--select', 'rmse_horizon']  # its reproduce command too
    assert tuned['data']['histories'] == 'estimated' and tuned['data']['train_seeds'] == '1'
    assert tuned['data']['initialised_from']['card'].endswith('init/gat.json')
    assert tuned['log']['steps'] == 3
    assert json.loads((tmp_path / 'tuned' / 'gat.json').read_text())['data'] == tuned['data']
    cached = list((directory / 'estimated_histories').glob('*.npz'))
    assert cached and all(len(HistoryWindows.load(path)) > 0 for path in cached)


def test_evaluate_on_the_train_split_takes_its_episodes_from_the_seed_on(directory: Path) -> None:
    """``dynoslam evaluate --data DIR --split train --seed S``: tuning on episodes no reported figure comes from."""
    from dynoslam_experiments.runs import BackendExperiment, run_backend

    experiment = BackendExperiment(prior='cvm', data=directory, split='train', seed=11, episodes=1, protocol='online',
                                   relinearize_steps=3)
    results, run = run_backend(experiment)
    assert run.seeds == (11, 11) and [r.seed for r in results] == [11] and run.episodes_from.endswith('(train split)')
    assert run.summary.backend.relinearize_steps == 3
    with pytest.raises(ValueError, match='no train episode from seed 22 on'):
        run_backend(BackendExperiment(prior='cvm', data=directory, split='train', seed=22, episodes=1))
