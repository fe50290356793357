"""Training/evaluation windows cut from ``Trajectories`` and the forecast metrics (RMSE, ADE/FDE, coverage)."""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from dataclasses import dataclass

import numpy as np
import torch

from dynoslam_predictor.cvm import last_velocities
from dynoslam_predictor.features import SceneState, state_from_positions
from dynoslam_predictor.interface import Trajectories
from dynoslam_predictor.models import forecast_from_samples
from dynoslam_predictor.network import MotionNet, noise_with_silent_first, rollout

COVERAGE_LEVELS = {'1sigma': 1.0, '2sigma': 4.0}  # squared Mahalanobis radius of each ellipse
COVERAGE_TARGETS = {'1sigma': 1.0 - np.exp(-0.5), '2sigma': 1.0 - np.exp(-2.0)}  # 2-D Gaussian: 39.3 %, 86.5 %
CHUNK_OVERHEAD = 5000
"""Padded agent pairs the fixed cost of one more rollout call is worth, in ``padded_chunks``' cost model. Measured
on this machine (ETH fold, 12-step rollout with its backward, 32 windows, 1 thread): 33 ms with 1 agent per window,
56 ms with 10, 700 ms with 75, i.e. ~30 ms per call and ~4 us per padded pair. A 32-window training step took
386 ms as one padded batch, 238 / 213 / 193 ms chunked with an overhead of 500 / 2,000 / 8,000 pairs and
144 ms with 5,000 (measured later, quieter machine)."""
EVALUATION_PAIRS = 50_000
"""Padded agent pairs per evaluation rollout at most (all Monte-Carlo copies counted). Deterministic validation of
the ETH fold's 2,000 windows: 1.28 s at 200,000, 0.62 s at 50,000 and 20,000, 1.04 s at 5,000 (cache-sized tensors
against per-call overhead)."""


def padded_pairs(agents: int) -> int:
    """Agent pairs of one window of ``agents`` padded agents: each against the others and the robot."""
    return (agents + 1) * agents


def padded_chunks(sizes: np.ndarray, overhead: float = CHUNK_OVERHEAD) -> list[np.ndarray]:
    """Windows (indices into ``sizes``, their agent counts) split into chunks that minimise the padded cost
    sum(len(chunk) * (max + 1) * max + overhead) over the chunks (exact, by dynamic programming over the windows
    sorted by size; O(n^2), meant for a training batch).

    Why: the pair features are dense over the agents padded to a batch's largest window. ETH/UCY windows hold 6
    agents at the median and up to 75, so a random 32-window batch is padded to ~56 and 89 % of its pair
    computations are padding (measured on the five folds' training windows); a training step took 0.43 s.
    """
    order = np.argsort(-np.asarray(sizes), kind='stable')
    pairs = [padded_pairs(int(size)) for size in np.asarray(sizes)[order]]
    best = [0.0] + [np.inf] * len(order)  # best[j]: cost of the j largest windows
    start = [0] * (len(order) + 1)
    for stop in range(1, len(order) + 1):
        for first in range(stop):  # chunk = sorted windows first..stop-1, padded to the first (the largest)
            cost = best[first] + (stop - first) * pairs[first] + overhead
            if cost < best[stop]:
                best[stop], start[stop] = cost, first
    chunks, stop = [], len(order)
    while stop > 0:
        chunks.append(order[start[stop] : stop])
        stop = start[stop]
    return chunks[::-1]


@dataclass(frozen=True)
class Batch:
    """Windows of several scenes, agents padded to the largest window (NaN)."""

    past: np.ndarray  # (B, A, H + 1, 2)
    future: np.ndarray  # (B, A, T, 2)
    robot_past: np.ndarray  # (B, 2, 2), NaN without a robot
    dt: float

    def state(self) -> SceneState:
        """The rollout state at the windows' current step."""
        return state_from_positions(self.past, self.robot_past, self.dt)

    def target(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Future positions (B, A, T, 2) with NaN zeroed, and where they count (B, A, T): known and predicted."""
        future = torch.as_tensor(self.future, dtype=torch.float32)
        present = torch.isfinite(torch.as_tensor(self.past[:, :, -2:])).all(dim=(2, 3))
        known = torch.isfinite(future).all(dim=-1) & present[:, :, None]
        return torch.nan_to_num(future), known

    def rotated(self, angles: np.ndarray) -> Batch:
        """Every window turned about the origin by its angle (B,) [rad]: past, future and robot alike.

        Training augmentation. The ego-frame features make the network equivariant to a rotation of the whole
        scene for every agent that moves (test_training.py checks it), so the turn teaches only the agents whose
        last velocity is zero, whose frame is the world's.
        """
        cos, sin = np.cos(angles), np.sin(angles)
        rotation = np.stack([np.stack([cos, -sin], -1), np.stack([sin, cos], -1)], -2)  # (B, 2, 2)

        def turn(points: np.ndarray) -> np.ndarray:
            return np.einsum('bij,b...j->b...i', rotation, points)

        return Batch(turn(self.past), turn(self.future), turn(self.robot_past), self.dt)

    def sizes(self) -> np.ndarray:
        """(B,) agents of each window: its rows before the padding (all-NaN past rows at the end)."""
        filled = np.isfinite(self.past).any(axis=(2, 3))
        agents = filled.shape[1]
        return np.where(filled.any(axis=1), agents - np.argmax(filled[:, ::-1], axis=1), 0)

    def subset(self, windows: np.ndarray, agents: int) -> Batch:
        """The ``windows`` of the batch, padded only to ``agents`` (at least their largest size)."""
        agents = max(agents, 1)
        return Batch(self.past[windows, :agents], self.future[windows, :agents], self.robot_past[windows], self.dt)

    def chunks(self, overhead: float = CHUNK_OVERHEAD) -> list[Batch]:
        """The batch as sub-batches of similar window sizes, each padded to its own largest (``padded_chunks``).

        A loss summed over the chunks and divided by the total count equals the whole batch's mean: padding
        agents are masked out of every attention and every loss term.
        """
        sizes = self.sizes()
        return [self.subset(windows, int(sizes[windows].max())) for windows in padded_chunks(sizes, overhead)]


class WindowSource:
    """Training/evaluation windows: past (A, H + 1, 2), future (A, T, 2) and robot (2, 2) per row, in batches."""

    history: int
    horizon: int
    dt: float

    def __len__(self) -> int:
        raise NotImplementedError

    def window(self, row: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Past, future and robot positions of window ``row`` (NaN where unknown)."""
        raise NotImplementedError

    def batch(self, rows: np.ndarray) -> Batch:
        """The windows ``rows``, agents padded to the largest window."""
        cut = [self.window(row) for row in rows]
        agents = max(len(window[0]) for window in cut)
        past = np.full((len(cut), agents, self.history + 1, 2), np.nan)
        future = np.full((len(cut), agents, self.horizon, 2), np.nan)
        robot = np.full((len(cut), 2, 2), np.nan)
        for number, (window_past, window_future, window_robot) in enumerate(cut):
            past[number, : len(window_past)] = window_past
            future[number, : len(window_future)] = window_future
            robot[number] = window_robot
        return Batch(past, future, robot, self.dt)

    def sizes(self, rows: np.ndarray) -> np.ndarray:
        """(len(rows),) agents of each window."""
        return np.array([len(self.window(row)[0]) for row in rows], dtype=int)

    def batches(self, rows: np.ndarray, size: int, max_pairs: int = EVALUATION_PAIRS) -> Iterator[Batch]:
        """``rows`` in batches of at most ``size`` windows and ``max_pairs`` padded agent pairs (at least one
        window), the rows sorted by their number of agents so that a batch pads little (the metrics are sums over
        windows: their order does not matter, only which Monte-Carlo draws each window gets)."""
        rows = np.asarray(rows)
        sizes = self.sizes(rows)
        order = np.argsort(-sizes, kind='stable')
        start = 0
        while start < len(order):
            widest = int(sizes[order[start]])
            count = max(1, min(size, max_pairs // max(padded_pairs(widest), 1)))
            yield self.batch(rows[order[start : start + count]])
            start += count

    def spread(self, count: int) -> np.ndarray:
        """``count`` rows evenly spread over all windows (a fixed validation subset)."""
        return np.unique(np.linspace(0, len(self) - 1, min(count, len(self))).astype(int))


class Windows(WindowSource):
    """Every (scene, step) with at least one agent whose last two positions are known, cut from true tracks."""

    def __init__(self, scenes: Sequence[Trajectories], history: int, horizon: int) -> None:
        if not scenes:
            raise ValueError('no scenes')
        self.scenes, self.history, self.horizon = list(scenes), history, horizon
        self.dt = scenes[0].dt
        index = []
        self._finite = [np.isfinite(scene.positions).all(axis=2) for scene in scenes]  # (steps, agents) each
        for number, finite in enumerate(self._finite):
            steps = np.flatnonzero((finite[1:] & finite[:-1]).any(axis=1)[: len(finite) - 2]) + 1
            index.append(np.column_stack([np.full(len(steps), number), steps]))
        self.index = np.concatenate(index)

    def _present(self, row: int) -> np.ndarray:
        """(agents,) whether each agent of the row's scene is present at the step and the one before."""
        scene_number, step = self.index[row]
        finite = self._finite[scene_number]
        return finite[step - 1] & finite[step]

    def sizes(self, rows: np.ndarray) -> np.ndarray:
        """(len(rows),) agents of each window: present at its step and the one before."""
        return np.array([int(self._present(row).sum()) for row in rows], dtype=int)

    def __len__(self) -> int:
        return len(self.index)

    def window(self, row: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Past and future of the agents present at the step and the one before; robot (2, 2)."""
        scene_number, step = self.index[row]
        scene = self.scenes[scene_number]
        positions = scene.positions
        chosen = self._present(row)
        first = step - self.history
        past = _rows(positions[:, chosen], first, step + 1)
        future = _rows(positions[:, chosen], step + 1, step + 1 + self.horizon)
        robot = np.full((2, 2), np.nan) if scene.robot is None else _rows(scene.robot, step - 1, step + 1)
        return past.transpose(1, 0, 2), future.transpose(1, 0, 2), robot


def as_windows(data: Sequence[Trajectories] | WindowSource, history: int, horizon: int) -> WindowSource:
    """``data`` itself if it is a window source of that history and horizon, else the windows of its scenes."""
    if not isinstance(data, WindowSource):
        return Windows(data, history, horizon)
    if (data.history, data.horizon) != (history, horizon):
        raise ValueError(f'windows of history {data.history}, horizon {data.horizon}; need {history}, {horizon}')
    return data


def _rows(array: np.ndarray, start: int, stop: int) -> np.ndarray:
    """``array[start:stop]`` along axis 0, NaN-padded where the range leaves the array."""
    out = np.full((stop - start, *array.shape[1:]), np.nan)
    low, high = max(start, 0), min(stop, len(array))
    if high > low:
        out[low - start : high - start] = array[low:high]
    return out


def metric_steps(times: Sequence[float], dt: float, horizon: int) -> dict[str, int]:
    """Forecast steps of the metric times that fit in the horizon, labelled by their time ('1.0s')."""
    steps = {round(time / dt) for time in times} | {horizon}
    return {f'{step * dt:.1f}s': step for step in sorted(steps) if 1 <= step <= horizon}


def cvm_positions(batch: Batch) -> np.ndarray:
    """Constant-velocity forecast (B, A, T, 2) of a batch."""
    past = batch.past.reshape(-1, *batch.past.shape[2:])
    velocity = last_velocities(past, batch.dt).reshape(*batch.past.shape[:2], 1, 2)
    times = batch.dt * np.arange(1, batch.future.shape[2] + 1)[:, None]
    return batch.past[:, :, -1:] + velocity * times


class Accumulator:
    """Sums of squared/absolute errors and coverage hits per forecast step, over all windows seen."""

    def __init__(self, horizon: int) -> None:
        self.count = np.zeros(horizon)
        self.squared = np.zeros(horizon)
        self.distance = np.zeros(horizon)
        self.hits = {level: np.zeros(horizon) for level in COVERAGE_LEVELS}

    def add(self, means: np.ndarray, batch: Batch, covariances: np.ndarray | None = None) -> None:
        """Errors of ``means`` (B, A, T, 2) and, with ``covariances`` (B, A, T, 2, 2), coverage."""
        _, known = batch.target()
        known = known.numpy()
        error = np.where(known[..., None], means - np.nan_to_num(batch.future), 0.0)
        squared = (error**2).sum(-1)
        self.count += known.sum(axis=(0, 1))
        self.squared += squared.sum(axis=(0, 1))
        self.distance += np.sqrt(squared).sum(axis=(0, 1))
        if covariances is not None:
            regularised = covariances + 1e-9 * np.eye(2)
            mahalanobis = np.einsum('...i,...ij,...j->...', error, np.linalg.inv(regularised), error)
            for level, radius in COVERAGE_LEVELS.items():
                self.hits[level] += ((mahalanobis <= radius) & known).sum(axis=(0, 1))

    def metrics(self, steps: dict[str, int], prefix: str = '', coverage: bool = False) -> dict[str, float]:
        """ADE, FDE (last step), RMSE at ``steps`` and (if asked) coverage there."""
        count = np.maximum(self.count, 1)
        out = {
            f'{prefix}ade': float(self.distance.sum() / count.sum()),
            f'{prefix}fde': float(self.distance[-1] / count[-1]),
        }
        for label, step in steps.items():
            out[f'{prefix}rmse_{label}'] = float(np.sqrt(self.squared[step - 1] / count[step - 1]))
            if coverage:
                for level in COVERAGE_LEVELS:
                    out[f'{prefix}coverage_{level}_{label}'] = float(self.hits[level][step - 1] / count[step - 1])
        return out


def monte_carlo(
    net: MotionNet, batch: Batch, samples: int, noise_scale: float, generator: torch.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """Means (B, A, T, 2) and covariances (B, A, T, 2, 2) of the Monte-Carlo forecast with ``samples`` rollouts
    per window (the predictors' definition: ``forecast_from_samples``)."""
    windows, agents, horizon = batch.past.shape[0], batch.past.shape[1], batch.future.shape[2]
    noise = noise_with_silent_first(horizon, windows, samples + 1, agents, generator)
    positions = rollout(net, batch.state().repeated(samples + 1), horizon, batch.dt, noise, noise_scale)
    positions = positions.double().numpy().reshape(windows, samples + 1, agents, horizon, 2).swapaxes(0, 1)
    flat = positions.reshape(samples + 1, windows * agents, horizon, 2)
    forecast = forecast_from_samples(flat[1:], flat[0])
    return (
        forecast.means.reshape(windows, agents, horizon, 2),
        forecast.covariances.reshape(windows, agents, horizon, 2, 2),
    )


@torch.inference_mode()
def evaluate(
    net: MotionNet | None,
    windows: WindowSource,
    rows: np.ndarray,
    times: Sequence[float],
    samples: int = 0,
    noise_scale: float = 1.0,
    seed: int = 0,
    groups: int = 640,
) -> dict[str, float]:
    """Metrics of CVM (always, prefix 'cvm_') and of ``net`` (deterministic, or Monte-Carlo with ``samples``).

    Windows are rolled out ``groups`` // ``samples`` at a time (all samples of a window in one batch).
    """
    steps = metric_steps(times, windows.dt, windows.horizon)
    cvm, model = Accumulator(windows.horizon), Accumulator(windows.horizon)
    generator = torch.Generator().manual_seed(seed)
    copies = samples + 1 if samples else 1
    for batch in windows.batches(rows, max(1, groups // max(samples, 1)), EVALUATION_PAIRS // copies):
        cvm.add(cvm_positions(batch), batch)
        if net is None:
            continue
        if samples:
            means, covariances = monte_carlo(net, batch, samples, noise_scale, generator)
            model.add(means, batch, covariances)
        else:
            model.add(rollout(net, batch.state(), windows.horizon, windows.dt).double().numpy(), batch)
    out = cvm.metrics(steps, 'cvm_')
    if net is not None:
        out |= model.metrics(steps, coverage=samples > 0)
        out |= {f'ratio_{label}': out[f'rmse_{label}'] / out[f'cvm_rmse_{label}'] for label in steps}
    return out
