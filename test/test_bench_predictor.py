"""``interleaved_latency``: settings compared in turns, so a changing load falls on each alike."""

from __future__ import annotations

import numpy as np

from dynoslam_experiments.bench_predictor import interleaved_latency, synthetic_history
from dynoslam_predictor.cvm import CvmPredictor
from dynoslam_predictor.interface import ForecastBatch, History


class Recording:
    """A CVM predictor that writes its name and seed into a shared log."""

    def __init__(self, name: str, log: list[tuple[str, int]]) -> None:
        self.name, self.log, self.cvm = name, log, CvmPredictor()

    def predict(self, history: History, horizon: int, num_samples: int = 0, seed: int = 0) -> ForecastBatch:
        self.log.append((self.name, seed))
        return self.cvm.predict(history, horizon)


def test_interleaved_latency_alternates_the_order_and_counts_every_setting_alike() -> None:
    log: list[tuple[str, int]] = []
    predictors = {'a': Recording('a', log), 'b': Recording('b', log)}
    result = interleaved_latency(predictors, synthetic_history(4, 5), 20, 8, seconds=0.05, period=0.0)
    warm_up, turns = log[:4], log[4:]
    assert warm_up == [('a', 0), ('a', 1), ('b', 0), ('b', 1)]
    assert len(turns) >= 4 and len(turns) % 2 == 0  # whole turns only
    order = [name for name, _ in turns]
    assert order[:4] == ['a', 'b', 'b', 'a']  # the first of a turn alternates
    assert [seed for _, seed in turns[:4]] == [0, 0, 1, 1]  # one seed per turn
    assert result['a']['forecasts'] == result['b']['forecasts'] == len(turns) // 2
    for timing in result.values():
        assert 0.0 < timing['median_ms'] <= timing['p95_ms'] <= timing['max_ms']
        assert np.isfinite(list(timing.values())).all()
