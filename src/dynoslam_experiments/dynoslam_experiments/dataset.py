"""Simulated pedestrian dataset: the reference scenario with the robot driven by the project's MPC (ROS-free).

Every episode is one seed: the scenario seed, hence the episode's id; ``generate_episode(seed)`` regenerates it
alone, bit-identically. The robot sees the true states of the pedestrians within 10 m and plans around their
constant-velocity forecasts, as ``closed_loop.run_episode`` with ground-truth perception does. A dataset is
a directory of Parquet files, one per episode and table, so a finished episode is never rewritten and a run
resumes by skipping the episodes whose files exist:

- ``agents/episode_SSSSS.parquet``: one row per (step, agent), the robot as agent 0 first; episode, step,
  agent_id (int32), time [s], x, y [m], vx, vy [m/s], heading [rad] (float64), and the robot-only
  command_speed, command_angular_speed (issued at this step, held until the next one) and odometry_speed,
  odometry_angular_speed (measured over the interval ending at this step), NaN where undefined.
- ``detections/episode_SSSSS.parquet``: episode, step, agent_id (int32), time [s], range [m], bearing [rad,
  robot frame] (float64): what the sensor reported at each step.
- ``manifest.json``: format version, seed range, the train/test split, the generator's settings and each
  finished episode's status and robot goal.

docs/dataset.md describes the format, the split and how to read it with pandas or numpy.
"""

from __future__ import annotations

import functools
import json
import logging
import os
import time
from collections import Counter
from collections.abc import Sequence
from dataclasses import asdict
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from dynoslam_backend.inputs import DetectionsInput, OdometryInput, StepInput
from dynoslam_common.parallel import LOCAL, EngineConfig, imap_episodes
from dynoslam_experiments.closed_loop import ClosedLoopConfig, planner_obstacles, true_pedestrians
from dynoslam_experiments.slam_evaluation import Recording
from dynoslam_planner.mpc import MpcPlanner, PlannerConfig
from dynoslam_predictor.interface import Trajectories
from dynoslam_sim.scenario import ScenarioConfig, generate_scenario
from dynoslam_sim.sensors import SensorConfig
from dynoslam_sim.simulation import GroundTruth, Observation, Simulation, SimulationConfig, Status

LOG = logging.getLogger(__name__)

FORMAT_VERSION = 1
TABLES = ('agents', 'detections')
SPLITS = ('train', 'test')
METADATA_KEY = b'dynoslam.episode'
STREAM_DEGRADED = 101  # random stream of the detections dropped by load_recording's degraded sensing
"""Parquet key-value metadata of an agents file: JSON with the episode's seed, status and robot goal."""

CONFIG = ClosedLoopConfig(  # the generator the shipped models were trained on: no posts, no loop latency
    perception='ground_truth', predictor='cvm', scenario=ScenarioConfig(landmarks=0), command_delay_ticks=0
)
"""The dataset is the scenario without static posts (pedestrian motion for the predictors; the shipped models
were trained on it), so its detections hold pedestrians only."""
_MANIFEST_PERIOD = 30.0  # [s] between manifest rewrites during a run

_STATE_COLUMNS = ('x', 'y', 'vx', 'vy', 'heading')
_ROBOT_COLUMNS = ('command_speed', 'command_angular_speed', 'odometry_speed', 'odometry_angular_speed')
_KEYS = [('episode', pa.int32()), ('step', pa.int32()), ('time', pa.float64()), ('agent_id', pa.int32())]
AGENTS_SCHEMA = pa.schema(_KEYS + [(name, pa.float64()) for name in _STATE_COLUMNS + _ROBOT_COLUMNS])
DETECTIONS_SCHEMA = pa.schema([*_KEYS, ('range', pa.float64()), ('bearing', pa.float64())])


# -- one episode ---------------------------------------------------------------------------------------------


@functools.cache
def _planner(config: PlannerConfig) -> MpcPlanner:
    """One planner per process and configuration (the NLP is built once); reset before each episode."""
    return MpcPlanner(config)


def generate_episode(seed: int) -> tuple[pa.Table, pa.Table]:
    """Run episode ``seed`` in closed loop; its agents and detections tables (status in the agents' metadata)."""
    scenario = generate_scenario(seed, CONFIG.scenario)
    sim = Simulation(scenario, SimulationConfig(max_duration=CONFIG.max_duration))
    planner = _planner(CONFIG.planner)
    planner.reset()
    dt = sim.tick_period_ns * 1e-9
    observations = [sim.observe()]
    commands, odometry = [], [(np.nan, np.nan)]
    command = (0.0, 0.0)
    while sim.status is Status.RUNNING:
        truth = observations[-1].ground_truth
        obstacles = planner_obstacles(true_pedestrians(truth, CONFIG.sensor_range), CONFIG, dt)
        plan = planner.plan(np.array(truth.robot_pose), scenario.robot_goal, obstacles, command)
        command = (plan.speed, plan.angular_speed)
        measured = sim.advance(*command)
        commands.append(command)
        odometry.append((measured.speed, measured.angular_speed))
        observations.append(sim.observe())
    commands.append((np.nan, np.nan))
    info = {'seed': seed, 'status': sim.status.value, 'robot_goal': list(scenario.robot_goal)}
    agents = _agents_table(seed, observations, np.array(commands), np.array(odometry))
    return agents.replace_schema_metadata({METADATA_KEY: json.dumps(info)}), _detections_table(seed, observations)


def _agents_table(seed: int, observations: list[Observation], commands: np.ndarray, odometry: np.ndarray) -> pa.Table:
    """Rows step-major, the robot (agent 0) first, then the pedestrians by id."""
    truths = [o.ground_truth for o in observations]
    steps, agents = len(truths), len(truths[0].ids) + 1
    states = np.stack([_states(t) for t in truths]).reshape(-1, len(_STATE_COLUMNS))
    robot_only = np.full((steps, agents, len(_ROBOT_COLUMNS)), np.nan)
    robot_only[:, 0] = np.column_stack((commands, odometry))
    robot_only = robot_only.reshape(-1, len(_ROBOT_COLUMNS))
    columns = {
        **_keys(seed, observations, np.full(steps, agents)),
        'agent_id': np.tile(np.concatenate(([0], truths[0].ids)).astype(np.int32), steps),
        **{name: states[:, i] for i, name in enumerate(_STATE_COLUMNS)},
        **{name: robot_only[:, i] for i, name in enumerate(_ROBOT_COLUMNS)},
    }
    return pa.table(columns, schema=AGENTS_SCHEMA)


def _states(truth: GroundTruth) -> np.ndarray:
    """(1 + N, 5) x, y, vx, vy, heading of the robot then the pedestrians."""
    x, y, heading = truth.robot_pose
    robot = np.array([[x, y, truth.robot_velocity[0], truth.robot_velocity[1], heading]])
    return np.vstack((robot, np.column_stack((truth.positions, truth.velocities, truth.headings))))


def _detections_table(seed: int, observations: list[Observation]) -> pa.Table:
    """One row per detection, step-major, in the sensor's order."""
    detections = [o.detections for o in observations]
    columns = {
        **_keys(seed, observations, np.array([len(d.ids) for d in detections])),
        'agent_id': np.concatenate([d.ids for d in detections]).astype(np.int32),
        'range': np.concatenate([d.ranges for d in detections]).astype(np.float64),
        'bearing': np.concatenate([d.bearings for d in detections]).astype(np.float64),
    }
    return pa.table(columns, schema=DETECTIONS_SCHEMA)


def _keys(seed: int, observations: list[Observation], rows_per_step: np.ndarray) -> dict[str, np.ndarray]:
    """Episode, step and time columns for ``rows_per_step[k]`` rows at step k."""
    times = np.array([o.time_ns for o in observations]) / 1e9
    return {
        'episode': np.full(int(rows_per_step.sum()), seed, dtype=np.int32),
        'step': np.repeat(np.arange(len(observations), dtype=np.int32), rows_per_step),
        'time': np.repeat(times, rows_per_step),
    }


def episode_info(agents: pa.Table) -> dict[str, object]:
    """Seed, status and robot goal of an episode, from its agents table's metadata."""
    return json.loads(agents.schema.metadata[METADATA_KEY])


# -- the dataset directory -----------------------------------------------------------------------------------


def episode_path(directory: Path, table: str, seed: int) -> Path:
    """Where episode ``seed``'s ``table`` ('agents' or 'detections') is stored."""
    return Path(directory) / table / f'episode_{seed:05d}.parquet'


def _is_done(directory: Path, seed: int) -> bool:
    return all(episode_path(directory, table, seed).exists() for table in TABLES)


def _write_atomically(table: pa.Table, path: Path) -> None:
    """Hidden temporary name (readers of the directory skip it), then an atomic rename."""
    temporary = path.with_name(f'.{path.name}.tmp')
    pq.write_table(table, temporary, compression='zstd')
    os.replace(temporary, path)


def _write_episode(seed: int, out: Path) -> dict[str, object]:
    """Generate and store one episode (detections first: the agents file marks it finished); its info."""
    logging.getLogger('dynoslam_planner').setLevel(logging.ERROR)  # fallbacks are part of the data, not news
    agents, detections = generate_episode(seed)
    _write_atomically(detections, episode_path(out, 'detections', seed))
    _write_atomically(agents, episode_path(out, 'agents', seed))
    return episode_info(agents)


def split_ranges(first_seed: int, episodes: int) -> dict[str, list[int]]:
    """Train: the first 11/12 of the seeds, test: the last 1/12 (rounded half up, at least 1 if episodes > 1)."""
    test = max(1, int(episodes / 12 + 0.5)) if episodes > 1 else 0
    seeds = list(range(first_seed, first_seed + episodes))
    return {'train': seeds[: episodes - test], 'test': seeds[episodes - test :]}


def generator_settings() -> dict[str, object]:
    """Everything that decides an episode besides its seed (JSON-normalised)."""
    settings = {
        'scenario': asdict(CONFIG.scenario),
        'simulation': asdict(SimulationConfig(max_duration=CONFIG.max_duration)),
        'perception': CONFIG.perception,
        'sensor_range': CONFIG.sensor_range,
        'predictor': CONFIG.predictor,
        'forecast_acceleration_density': CONFIG.backend.forecast_acceleration_density,
        'planner': asdict(CONFIG.planner),
    }
    return json.loads(json.dumps(settings))


def _new_manifest(first_seed: int, episodes: int) -> dict[str, object]:
    train, test = split_ranges(first_seed, episodes).values()
    simulation = SimulationConfig()
    return {
        'format_version': FORMAT_VERSION,
        'first_seed': first_seed,
        'episodes': episodes,
        'tick_period': round(simulation.physics_dt * 1e9) * simulation.steps_per_tick / 1e9,  # [s]
        'split': {
            'train': {'first_seed': first_seed, 'count': len(train)},
            'test': {'first_seed': first_seed + len(train), 'count': len(test)},
        },
        'generator': generator_settings(),
        'status': {},
        'robot_goal': {},
    }


def _open_manifest(out: Path, first_seed: int, episodes: int) -> dict[str, object]:
    """The manifest of ``out`` with the finished episodes' statuses; refuses a directory of another dataset."""
    manifest = _new_manifest(first_seed, episodes)
    path = out / 'manifest.json'
    if path.exists():
        old = json.loads(path.read_text())
        changed = [k for k in ('format_version', 'first_seed', 'episodes', 'generator') if old.get(k) != manifest[k]]
        if changed:
            raise ValueError(f'{out} holds another dataset (different {", ".join(changed)}): use another --out')
    for table in TABLES:
        (out / table).mkdir(parents=True, exist_ok=True)
        for stale in (out / table).glob('.episode_*.tmp'):
            stale.unlink()
    for seed in range(first_seed, first_seed + episodes):
        if _is_done(out, seed):
            metadata = pq.read_schema(episode_path(out, 'agents', seed)).metadata
            _record(manifest, json.loads(metadata[METADATA_KEY]))
    return manifest


def _record(manifest: dict, info: dict[str, object]) -> None:
    manifest['status'][str(info['seed'])] = info['status']
    manifest['robot_goal'][str(info['seed'])] = info['robot_goal']


def _write_manifest(out: Path, manifest: dict) -> None:
    for key in ('status', 'robot_goal'):
        manifest[key] = dict(sorted(manifest[key].items(), key=lambda item: int(item[0])))
    temporary = out / '.manifest.json.tmp'
    temporary.write_text(json.dumps(manifest, indent=1) + '\n')
    os.replace(temporary, out / 'manifest.json')


def _read_manifest(directory: Path) -> dict:
    return json.loads((Path(directory) / 'manifest.json').read_text())


def generate(
    out: Path, episodes: int, seed: int, workers: int, progress: bool = True, seeds: list[int] | None = None,
    engine: EngineConfig = LOCAL,
) -> dict[str, object]:
    """Generate the dataset of seeds ``[seed, seed + episodes)`` into ``out``, resuming; counts and throughput.

    ``seeds`` restricts this run to part of the range (e.g. the test split); finished episodes are skipped.
    The episodes run on ``workers`` processes of ``engine``; each writes its own files, so with Ray on a cluster
    ``out`` must be on a file system every node mounts.
    """
    from tqdm import tqdm

    start = time.perf_counter()
    out = Path(out)
    everything = range(seed, seed + episodes)
    wanted = list(everything) if seeds is None else sorted(set(seeds))
    if any(s not in everything for s in wanted):
        raise ValueError(f'seeds must lie in [{seed}, {seed + episodes})')
    manifest = _open_manifest(out, seed, episodes)
    todo = [s for s in wanted if str(s) not in manifest['status']]
    _write_manifest(out, manifest)
    written, last_write = 0, time.perf_counter()
    bar = tqdm(
        total=len(wanted), initial=len(wanted) - len(todo), desc='generate', unit='episode', disable=not progress
    )
    try:
        for info in imap_episodes(functools.partial(_write_episode, out=out), todo, workers, engine):
            _record(manifest, info)
            written += 1
            bar.update()
            if time.perf_counter() - last_write > _MANIFEST_PERIOD:
                _write_manifest(out, manifest)
                last_write = time.perf_counter()
    finally:
        bar.close()
        _write_manifest(out, manifest)
    elapsed = time.perf_counter() - start
    return {
        'out': str(out),
        'requested': len(wanted),
        'generated': written,
        'skipped': len(wanted) - len(todo),
        'finished_in_dataset': len(manifest['status']),
        'status_counts': dict(Counter(manifest['status'].values())),
        'workers': workers,
        'engine': engine.label,
        'wall_time_s': elapsed,
        'episodes_per_second': written / elapsed,
    }


# -- reading -------------------------------------------------------------------------------------------------


def split_seeds(directory: Path, split: str) -> list[int]:
    """The seeds of ``split`` ('train' or 'test') as the manifest defines them, generated or not."""
    if split not in SPLITS:
        raise ValueError(f'split must be one of {SPLITS}')
    entry = _read_manifest(directory)['split'][split]
    return list(range(entry['first_seed'], entry['first_seed'] + entry['count']))


def load_trajectories(directory: Path, split: str, limit: int | None = None) -> list[Trajectories]:
    """One ``Trajectories`` per generated episode of ``split``, in seed order (at most ``limit``)."""
    seeds = split_seeds(directory, split)
    present = [s for s in seeds if _is_done(directory, s)]
    if len(present) < len(seeds):
        LOG.warning(
            '%s: %d of the %d %s episodes are not generated', directory, len(seeds) - len(present), len(seeds), split
        )
    return load_episodes(directory, present[:limit])


def load_episodes(directory: Path, seeds: Sequence[int]) -> list[Trajectories]:
    """One ``Trajectories`` per episode of ``seeds`` (generated ones), in that order."""
    dt = _read_manifest(directory)['tick_period']
    columns = ['step', 'agent_id', 'x', 'y']
    return [_trajectories(pq.read_table(episode_path(directory, 'agents', s), columns=columns), dt) for s in seeds]


def _trajectories(table: pa.Table, dt: float) -> Trajectories:
    """Pedestrians (S, A, 2) by id, NaN where absent, and the robot's (S, 2) positions."""
    step, agent = table['step'].to_numpy(), table['agent_id'].to_numpy()
    xy = np.column_stack((table['x'].to_numpy(), table['y'].to_numpy()))
    steps, robot = int(step.max()) + 1, agent == 0
    ids = np.unique(agent[~robot])
    positions = np.full((steps, len(ids), 2), np.nan)
    positions[step[~robot], np.searchsorted(ids, agent[~robot])] = xy[~robot]
    robot_positions = np.full((steps, 2), np.nan)
    robot_positions[step[robot]] = xy[robot]
    return Trajectories(positions, ids, dt, robot_positions)


def load_recording(directory: Path, seed: int, sensors: SensorConfig | None = None) -> Recording:
    """Episode ``seed`` as the backend evaluation's input and truth.

    A narrower ``sensors.field_of_view`` or a ``miss_probability`` > 0 drops recorded detections (seeded by
    the episode), which degrades the recorded full sensing the way the simulator's sensor would.
    """
    sensors = sensors or SensorConfig()
    table = pq.read_table(episode_path(directory, 'agents', seed))
    detections = pq.read_table(episode_path(directory, 'detections', seed))
    columns = {name: table[name].to_numpy() for name in table.column_names}
    found = {name: detections[name].to_numpy() for name in ('step', 'agent_id', 'range', 'bearing')}
    keep = np.abs(found['bearing']) <= 0.5 * sensors.field_of_view + 1e-12
    keep &= np.random.default_rng([seed, STREAM_DEGRADED]).random(len(keep)) >= sensors.miss_probability
    inputs, truth, turn = [], [], 0.0
    for step in range(int(columns['step'].max()) + 1):
        rows = np.flatnonzero(columns['step'] == step)
        robot, pedestrians = rows[columns['agent_id'][rows] == 0][0], rows[columns['agent_id'][rows] != 0]
        odometry = None
        if step > 0:
            odometry = OdometryInput(
                float(columns['odometry_speed'][robot]), float(columns['odometry_angular_speed'][robot]),
                sensors.speed_std, sensors.angular_speed_std,
            )
        seen = np.flatnonzero((found['step'] == step) & keep)
        count = len(seen)
        inputs.append(StepInput(
            round(float(columns['time'][robot]) * 1e9), odometry,
            DetectionsInput(found['agent_id'][seen].astype(np.int64), found['range'][seen], found['bearing'][seen],
                            np.full(count, sensors.range_std), np.full(count, sensors.bearing_std)),
        ))
        truth.append(GroundTruth(
            (float(columns['x'][robot]), float(columns['y'][robot]), float(columns['heading'][robot])),
            (float(columns['vx'][robot]), float(columns['vy'][robot]), turn),
            columns['agent_id'][pedestrians].astype(np.int64),
            np.column_stack((columns['x'][pedestrians], columns['y'][pedestrians])),
            np.column_stack((columns['vx'][pedestrians], columns['vy'][pedestrians])),
            columns['heading'][pedestrians],
        ))
        turn = float(np.nan_to_num(columns['command_angular_speed'][robot]))  # applied until the next step
    return Recording(seed, inputs, truth)
