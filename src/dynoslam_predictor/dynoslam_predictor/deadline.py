"""How many Monte-Carlo samples a forecast can afford before its deadline (ROS-free, no clock inside).

The node's forecast of step k must be out within ``deadline`` of the estimate it starts from, on a machine
whose speed the node does not control (2 cores shared with the whole graph and other processes: the same
forecast took 20 ms alone and 5x that under load). So the node measures, and this policy decides:

* ``record(samples, seconds)`` after every forecast: its handling time (forecast, messages, publishing).
* ``choose(age)`` before the next one, ``age`` being how old the estimate already is when handling starts
  (transport and queueing): the largest sample count of the ladder ``full_samples``, /2, /4, ... down to
  ``min_samples`` whose predicted time fits into ``deadline - reserve - age``; if none fits (or the age alone
  is past the deadline) 0 samples: the mean-only forecast (the noise-free rollout, which is the sampled
  forecast's mean anyway, with the CVM-propagated covariance instead of the samples' spread).

Why the ladder stops at 16 by default: fewer samples make a worse covariance than the mean-only one. The
online protocol of ``dynoslam evaluate`` (20 simulated episodes, the backend's priors from the default
forecast in every run, only the reported forecast changed; same means, so RMSE 1.074 m at 2 s in all):

    samples        NLL at 2 s   2-sigma coverage   1-sigma coverage
    32 (default)   2.310        0.891              0.559
    16             2.354        0.874              0.544
    8              2.537        0.834              0.501
    4              4.530        0.736              0.419
    mean-only      2.344        0.904              0.593   (noise-free rollout + CVM covariance, q = 0.3)

Cost model: one batched rollout of ``n + 1`` copies of the scene (the noise-free one and ``n`` samples) costs
``scale * (fixed_share + (1 - fixed_share) * (n + 1) / (full_samples + 1))``; the mean-only forecast is one
copy. ``fixed_share`` is the part of the full forecast that does not grow with the samples (per-step operator
overhead): the shipped GAT, 15 pedestrians, 20 steps, one thread, ``LearnedPredictor.predict`` with the lean
torch rollout (models.py; 2-core machine at load average 4.3, medians): mean-only (numpy) 4.1 ms, 4 samples
4.1 ms, 8 samples 4.8 ms, 16 samples 6.2 ms, 32 samples 9.0 ms, which t = a + b (n + 1) fits with a = 3.2 ms,
b = 0.175 ms, so about 0.35. ``scale`` is a high quantile of the recent measurements,
each divided by its own shape factor, so a forecast measured at 8 samples also tells what 32 would cost, and
the policy goes back up by itself once the machine is fast again.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class DeadlineConfig:
    """The latency goal and the allowed degradation."""

    deadline: float = 0.1  # [s] from the estimate's stamp to the published forecast
    reserve: float = 0.02  # [s] kept for delivery after publishing and for scheduling jitter on a loaded machine
    full_samples: int = 32  # the forecast's sample count when there is time
    min_samples: int = 16  # fewest samples of a sampled forecast; below it, mean-only (see the module doc)
    fixed_share: float = 0.35  # share of the full forecast's time independent of the sample count
    window: int = 10  # recent handling times the scale is estimated from (1 s at 10 Hz)
    quantile: float = 1.0  # of the normalised recent times: the scale (their max: a spike degrades for 1 s)

    def __post_init__(self) -> None:
        if not (self.deadline > 0.0 and 0.0 <= self.reserve < self.deadline):
            raise ValueError(f'need deadline > 0 and 0 <= reserve < deadline, got {self.deadline}, {self.reserve}')
        if not 1 <= self.min_samples <= self.full_samples:
            raise ValueError(f'need 1 <= min_samples <= full_samples, got {self.min_samples}, {self.full_samples}')
        if not (0.0 <= self.fixed_share <= 1.0 and self.window >= 1 and 0.0 < self.quantile <= 1.0):
            raise ValueError('need fixed_share in [0, 1], window >= 1 and quantile in (0, 1]')

    @property
    def ladder(self) -> tuple[int, ...]:
        """Sample counts tried, largest first: full, halved down to min_samples."""
        counts, n = [], self.full_samples
        while n >= self.min_samples:
            counts.append(n)
            n //= 2
        return tuple(counts)


class SamplePolicy:
    """Chooses each forecast's sample count from the measured handling times; 0 means mean-only."""

    def __init__(self, config: DeadlineConfig = DeadlineConfig()) -> None:
        self.config = config
        self.normalised: deque[float] = deque(maxlen=config.window)  # [s] handling time / shape factor

    def shape(self, samples: int) -> float:
        """Relative cost of a forecast with ``samples`` (0: mean-only, one copy); 1 at full_samples."""
        c = self.config
        return c.fixed_share + (1.0 - c.fixed_share) * (samples + 1) / (c.full_samples + 1)

    def record(self, samples: int, seconds: float) -> None:
        """One forecast's handling time [s] with ``samples`` (0: mean-only)."""
        if np.isfinite(seconds) and seconds >= 0.0:
            self.normalised.append(seconds / self.shape(samples))

    def predicted(self, samples: int) -> float:
        """Expected handling time [s] with ``samples``; 0 before any measurement."""
        if not self.normalised:
            return 0.0
        return float(np.quantile(np.asarray(self.normalised), self.config.quantile)) * self.shape(samples)

    def choose(self, age: float) -> int:
        """Samples for a forecast whose estimate is ``age`` s old now: the most that fit, else 0 (mean-only)."""
        budget = self.config.deadline - self.config.reserve - age
        if budget <= 0.0:
            return 0
        for samples in self.config.ladder:
            if self.predicted(samples) <= budget:
                return samples
        return 0


def skip_stale(lag_s: float, max_lag_s: float, published_ns: int, busy_until_ns: int) -> bool:
    """Whether an estimate only extends the histories instead of being forecast.

    Skipped: an estimate more than ``max_lag_s`` behind (``lag_s``: behind the node clock or since its
    publication, whichever is more) that was published before the node's previous estimate callback ended
    (``busy_until_ns``, wall): it waited behind this node's own work, and a newer estimate is queued or due, so
    forecasting it would only delay that one (a burst held back at start-up drains with one forecast). Forecast:
    a late estimate that arrived while the node was idle, the backend or the transport being behind, for the
    next one will be as late; skipping it would leave the planner without forecasts at all (Dec 24: the old rule
    skipped every estimate while the backend lagged the clock by more than ``max_lag_s``). ``max_lag_s`` 0 or
    less: every estimate is forecast.
    """
    return 0.0 < max_lag_s < lag_s and published_ns < busy_until_ns
