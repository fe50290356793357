"""``dynoslam bench predictor``: forecast latency of every model on a synthetic crowd (CPU)."""

from __future__ import annotations

import time

import numpy as np

from dynoslam_predictor.interface import History, Predictor

LATENCY_GOAL_MS = 10.0  # p95 of the stochastic GAT forecast (15 pedestrians x 32 samples x 20 steps)
MODELS = ('gat_stochastic', 'gat_flow', 'gat', 'mlp', 'cvm')  # gat_flow: measured beside the stochastic GAT


def synthetic_history(pedestrians: int, history: int, dt: float = 0.1, seed: int = 0) -> History:
    """Pedestrians walking straight at 0.8-1.5 m/s in [-3, 3]^2 and a robot crossing; a third start late."""
    rng = np.random.default_rng(seed)
    start = rng.uniform(-3.0, 3.0, (pedestrians, 1, 2))
    angle = rng.uniform(-np.pi, np.pi, pedestrians)
    velocity = (
        rng.uniform(0.8, 1.5, (pedestrians, 1))[..., None] * np.stack([np.cos(angle), np.sin(angle)], -1)[:, None]
    )
    times = dt * np.arange(history + 1)[None, :, None]
    positions = start + velocity * times
    positions[: pedestrians // 3, : history // 2] = np.nan
    robot = np.array([-3.0, 0.0]) + np.array([1.0, 0.0]) * times[0]
    return History(positions, dt, robot)


def latency(predictor: Predictor, history: History, steps: int, samples: int, repeats: int) -> dict[str, float]:
    """Median, p95 and max wall time [ms] of ``repeats`` forecasts (after two warm-up calls)."""
    for seed in range(2):
        predictor.predict(history, steps, samples, seed)
    times = []
    for seed in range(repeats):
        start = time.perf_counter()
        predictor.predict(history, steps, samples, seed)
        times.append(1e3 * (time.perf_counter() - start))
    return {
        'median_ms': float(np.median(times)),
        'p95_ms': float(np.percentile(times, 95)),
        'max_ms': float(np.max(times)),
    }


def interleaved_latency(
    predictors: dict[str, Predictor], history: History, steps: int, samples: int, seconds: float,
    period: float = 0.1,
) -> dict[str, dict[str, float]]:
    """Median, p95 and max wall time [ms] of each predictor's forecasts, taken in turns for ``seconds``.

    For comparing settings under a load that changes (a node graph starting, driving, stopping): one forecast of
    each per ``period`` (the node's 10 Hz), their order alternating, so every setting sees the same load.
    """
    names = list(predictors)
    for name in names:  # warm-up, as ``latency``
        for seed in range(2):
            predictors[name].predict(history, steps, samples, seed)
    times: dict[str, list[float]] = {name: [] for name in names}
    end, turn = time.monotonic() + seconds, 0
    while time.monotonic() < end:
        started_turn = time.monotonic()
        for name in names if turn % 2 == 0 else names[::-1]:
            start = time.perf_counter()
            predictors[name].predict(history, steps, samples, turn)
            times[name].append(1e3 * (time.perf_counter() - start))
        turn += 1
        time.sleep(max(0.0, period - (time.monotonic() - started_turn)))
    return {
        name: {
            'median_ms': float(np.median(t)), 'p95_ms': float(np.percentile(t, 95)), 'max_ms': float(np.max(t)),
            'forecasts': len(t),
        }
        for name, t in times.items()
    }
