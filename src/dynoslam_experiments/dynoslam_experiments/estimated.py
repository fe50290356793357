"""Training windows whose histories are the backend's own estimates, as the SLAM forecaster sees them (ROS-free).

A model trained on true tracks sees clean velocities; at run time it gets the sliding window's estimates
(filtered at the newest step, noisy velocities, tracks that start late, clutter). Here every dataset episode is
run through the backend (CVM prior, online) and at every ``stride``-th step the forecaster's input is cut exactly
as :class:`dynoslam_experiments.slam_priors.LearnedForecaster` cuts it (``track_histories``), paired with the
true future of each track (NaN for clutter and after the episode). A seeded share of the episodes is run with
degraded sensing so the model also learns from gappy tracks.

The windows of a run are cached in one ``.npz`` (arrays only, read with ``allow_pickle=False``).
"""

from __future__ import annotations

import functools
import hashlib
import json
import sys
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
from tqdm import tqdm

from dynoslam_backend.graph import BackendConfig
from dynoslam_backend.priors import track_histories
from dynoslam_backend.slam import DynamicSlam
from dynoslam_common.parallel import LOCAL, EngineConfig, imap_episodes
from dynoslam_experiments.slam_evaluation import Recording, true_future
from dynoslam_predictor.evaluation import WindowSource
from dynoslam_sim.sensors import SensorConfig

STREAM_SENSING = 11  # random stream of the per-episode choice of degraded sensing


@dataclass(frozen=True)
class ExtractionConfig:
    """How estimated-history windows are cut."""

    history: int = 5  # H past velocities (H + 1 positions)
    horizon: int = 20
    stride: int = 2  # steps between windows of one episode
    dt: float = 0.1  # [s]
    degraded_fraction: float = 0.5  # share of episodes estimated with degraded sensing
    degraded: SensorConfig = field(
        default_factory=lambda: SensorConfig(field_of_view=2 * np.pi / 3, miss_probability=0.3)
    )

    def sensors(self, seed: int) -> SensorConfig:
        """Full sensing, or the degraded one for a seeded ``degraded_fraction`` of the episodes."""
        degraded = np.random.default_rng([seed, STREAM_SENSING]).random() < self.degraded_fraction
        return self.degraded if degraded else SensorConfig()


class HistoryWindows(WindowSource):
    """Windows kept as flat arrays: agent rows of every window concatenated, ``offsets`` delimiting them."""

    def __init__(
        self, past: np.ndarray, future: np.ndarray, robot: np.ndarray, offsets: np.ndarray, dt: float
    ) -> None:
        self.past, self.future, self.robot, self.offsets, self.dt = past, future, robot, offsets, dt
        self.history, self.horizon = past.shape[1] - 1, future.shape[1]

    def __len__(self) -> int:
        return len(self.offsets) - 1

    def sizes(self, rows: np.ndarray) -> np.ndarray:
        return np.diff(self.offsets)[np.asarray(rows, dtype=int)]

    def window(self, row: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        rows = slice(self.offsets[row], self.offsets[row + 1])
        return self.past[rows], self.future[rows], self.robot[row]

    @classmethod
    def concatenate(cls, parts: Sequence[tuple[np.ndarray, np.ndarray, np.ndarray]], dt: float) -> HistoryWindows:
        """From per-window (past, future, robot) triples."""
        if not parts:
            raise ValueError('no windows')
        sizes = [len(past) for past, _, _ in parts]
        return cls(
            np.concatenate([p for p, _, _ in parts]).astype(np.float32),
            np.concatenate([f for _, f, _ in parts]).astype(np.float32),
            np.stack([r for _, _, r in parts]).astype(np.float32),
            np.concatenate([[0], np.cumsum(sizes)]),
            dt,
        )

    def save(self, path: Path) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        partial = path.with_suffix('.partial.npz')
        np.savez(partial, past=self.past, future=self.future, robot=self.robot, offsets=self.offsets, dt=self.dt)
        partial.replace(path)

    @classmethod
    def load(cls, path: Path) -> HistoryWindows:
        with np.load(path, allow_pickle=False) as data:
            return cls(data['past'], data['future'], data['robot'], data['offsets'], float(data['dt']))


def episode_windows(
    recording: Recording, config: ExtractionConfig, backend: BackendConfig | None = None
) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """The forecaster's input at every ``stride``-th step of one online backend run, with the true futures."""
    slam = DynamicSlam(backend or BackendConfig(), recording.truth[0].robot_pose)
    windows = []
    for step, step_input in enumerate(recording.inputs):
        estimate = slam.update(step_input)
        if step % config.stride or step + 1 >= len(recording.truth):
            continue
        tracks = track_histories(slam, estimate, config.history + 1)
        if tracks is None:
            continue
        future = np.array([true_future(recording, step, pedestrian, config.horizon) for pedestrian in tracks.ids])
        windows.append((tracks.positions, future, tracks.robot[-2:]))
    return windows


def _extract_episode(seed: int, data_dir: Path, config: ExtractionConfig) -> list:
    from dynoslam_experiments.dataset import load_recording

    return episode_windows(load_recording(data_dir, seed, config.sensors(seed)), config)


def code_fingerprint() -> str:
    """SHA-256 of the code that decides the windows: the backend package (its defaults included), this module and
    the dataset's reader. Part of the cache key, so windows estimated by an older backend are not reused: they were
    before, and the backend's estimates did change between two runs of the same command (Dec 16-17)."""
    import dynoslam_backend
    from dynoslam_experiments import dataset

    files = [*sorted(Path(dynoslam_backend.__file__).parent.glob('*.py')), Path(__file__), Path(dataset.__file__)]
    digest = hashlib.sha256()
    for path in files:
        digest.update(path.name.encode())
        digest.update(path.read_bytes())
    return digest.hexdigest()


def cache_path(data_dir: Path, seeds: Sequence[int], config: ExtractionConfig) -> Path:
    """Where the windows of ``seeds`` under ``config`` are cached: inside the dataset directory, keyed by the seeds,
    the config and the ``code_fingerprint``."""
    key = json.dumps({'seeds': list(seeds), **asdict(config), 'code': code_fingerprint()}, sort_keys=True,
                     default=str)
    return data_dir / 'estimated_histories' / f'{hashlib.sha256(key.encode()).hexdigest()[:16]}.npz'


def extract(
    data_dir: Path, seeds: Sequence[int], config: ExtractionConfig, workers: int = 1, engine: EngineConfig = LOCAL
) -> HistoryWindows:
    """Estimated-history windows of the dataset episodes ``seeds`` (cached; progress bar on stderr), on ``workers``
    processes of ``engine`` (Ray on a cluster: ``data_dir`` must be on a file system every node mounts)."""
    path = cache_path(data_dir, seeds, config)
    if path.is_file():
        print(f'[estimated] {len(seeds)} episodes from the cache {path}', file=sys.stderr)
        return HistoryWindows.load(path)
    job = functools.partial(_extract_episode, data_dir=data_dir, config=config)
    bar = tqdm(total=len(seeds), desc='estimate histories', unit='episode', file=sys.stderr)
    parts: list = []
    for windows in imap_episodes(job, seeds, workers, engine):
        parts.extend(windows)
        bar.update()
    bar.close()
    windows = HistoryWindows.concatenate(parts, config.dt)
    windows.save(path)
    return windows
