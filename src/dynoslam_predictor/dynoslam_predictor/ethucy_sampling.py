"""How the per-fold ETH/UCY stochastic GATs draw their samples, chosen on the validation scenes (ROS-free).

The noise head is trained by the Gaussian NLL of independent per-step draws and the noise scale fitted to the
forecast's coverage. Best-of-20 scores twenty samples by the one nearest the truth: it wants samples that are
different plausible paths, and independent per-step draws mostly wiggle about one. Persistent draws (the
AR(1) ``Sampling.correlation`` near 1: a turn or a change of pace kept for the whole rollout, as Schöller's
sampled-heading CVM) at a smaller scale are such paths. Measured (Dec 24, shipped fold weights, 20 samples):
validation best-of-20 0.266 / 0.444 m with the trained sampling against 0.217 / 0.399 m with correlation 1 at
0.3 of the noise scale; the means do not change (the noise-free rollout).

:func:`tune` scores a grid of (correlation, scale factor) on every fold's validation scenes and chooses the one
with the smallest mean best-of-N ADE + FDE over the folds among those whose forecast Gaussian (mean and
covariance, what the node publishes) has a mean NLL over the predicted steps no worse than with the trained
sampling: samples better for best of N, not a worse summary. Unconstrained, the choice was correlation 1 at 0.3
(held-out best of 20 0.285 / 0.516 m) with a validation NLL of 1.61 against 0.47 nats as trained (5.38 against
1.17 on the held-out scenes). The test scenes are never looked at.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from dynoslam_common.models import ModelName
from dynoslam_predictor.ethucy import DT, FOLDS, evaluate_scenes, load_files, weights_dir
from dynoslam_predictor.models import SAMPLING_FIELD, LearnedPredictor, Sampling, load_predictor

CORRELATIONS = (0.0, 0.5, 0.8, 0.9, 0.95, 1.0)
"""AR(1) step-to-step correlations of the grid (0: the draws as trained)."""
SCALE_FACTORS = (0.2, 0.3, 0.4, 0.5, 0.6, 0.8, 1.0)
"""Factors on each card's trained noise scale."""
TRAINED = (0.0, 1.0)
"""(correlation, factor) of the trained sampling: in every grid, the bound on the NLL."""


@dataclass(frozen=True)
class SamplingScore:
    """Best-of-N of one sampling on some scenes of every fold, per fold and its mean over the folds [m]."""

    correlation: float
    scale_factor: float
    folds: dict[str, tuple[float, float]]  # fold -> (best-of-N ADE, FDE)
    nll: dict[str, float]  # fold -> mean Gaussian NLL [nats] over every predicted step (inf: a covariance not PD)

    @property
    def best_ade(self) -> float:
        return float(np.mean([ade for ade, _ in self.folds.values()]))

    @property
    def best_fde(self) -> float:
        return float(np.mean([fde for _, fde in self.folds.values()]))

    @property
    def mean_nll(self) -> float:
        return float(np.mean(list(self.nll.values())))

    @property
    def objective(self) -> float:
        """What :func:`tune` minimises: mean best-of-N ADE + FDE [m]."""
        return self.best_ade + self.best_fde


@dataclass(frozen=True)
class SamplingTuning:
    """The grid's validation scores and the chosen sampling."""

    model: str
    samples: int  # N of best-of-N
    seed: int  # the window at step t samples with seed + t
    scores: list[SamplingScore]

    @property
    def trained(self) -> SamplingScore:
        """The trained sampling (independent steps at the trained noise scale): the NLL bound."""
        return self.score(*TRAINED)

    @property
    def chosen(self) -> SamplingScore:
        """The smallest objective among the samplings whose mean NLL is no worse than the trained one's."""
        bound = self.trained.mean_nll
        return min((s for s in self.scores if s.mean_nll <= bound), key=lambda score: score.objective)

    def score(self, correlation: float, scale_factor: float) -> SamplingScore:
        return next(s for s in self.scores if (s.correlation, s.scale_factor) == (correlation, scale_factor))


def trained_noise_scale(model: str, fold: str, root: Path | None = None) -> float:
    """The noise scale in the fold's card, as trained (the factor applies to it)."""
    card = json.loads((weights_dir(fold, root) / f'{ModelName.parse(model).network}.json').read_text())
    return float(card['noise_scale'])


def with_sampling(predictor: LearnedPredictor, trained_scale: float, correlation: float, factor: float) -> None:
    """Set ``predictor`` to draw with ``correlation`` at ``factor`` times the trained noise scale."""
    predictor.noise_scale = trained_scale * factor
    predictor.noise_correlation = correlation


def score_samplings(
    model: str,
    points: Sequence[tuple[float, float]],
    folds: Sequence[str] = tuple(FOLDS),
    part: str = 'val',
    data_dir: Path | None = None,
    samples: int = 20,
    seed: int = 0,
    root: Path | None = None,
) -> list[SamplingScore]:
    """Best-of-``samples`` and NLL of every (correlation, factor) of ``points`` on each fold's ``part`` scenes
    ('val' or 'test'; shipped weights under ``root``, default the package's), in the order of ``points``."""
    if not ModelName.parse(model).stochastic:
        raise ValueError(f'{model} does not sample')
    best: dict[tuple[float, float], dict[str, tuple[float, float]]] = {point: {} for point in points}
    nll: dict[tuple[float, float], dict[str, float]] = {point: {} for point in points}
    for fold in folds:
        predictor = load_predictor(model, weights_dir(fold, root), dt=DT)
        trained = trained_noise_scale(model, fold, root)
        scenes = load_files(FOLDS[fold].val if part == 'val' else FOLDS[fold].test, data_dir)
        for point in points:
            with_sampling(predictor, trained, *point)
            metrics = evaluate_scenes(scenes, predictor, samples, seed)
            best[point][fold] = (metrics.best_ade, metrics.best_fde)
            nll[point][fold] = math.inf if metrics.calibration is None else metrics.calibration.nll
    return [SamplingScore(*point, best[point], nll[point]) for point in points]


def tune(
    model: str = 'gat_stochastic',
    folds: Sequence[str] = tuple(FOLDS),
    data_dir: Path | None = None,
    samples: int = 20,
    seed: int = 0,
    correlations: Sequence[float] = CORRELATIONS,
    factors: Sequence[float] = SCALE_FACTORS,
    root: Path | None = None,
) -> SamplingTuning:
    """Best-of-``samples`` of every (correlation, factor) on each fold's validation scenes (shipped weights under
    ``root``, default the package's)."""
    if TRAINED[0] not in correlations or TRAINED[1] not in factors:
        raise ValueError(f'the grid must hold the trained sampling {TRAINED}: it bounds the NLL')
    grid = [(correlation, factor) for correlation in correlations for factor in factors]
    return SamplingTuning(model, samples, seed, score_samplings(model, grid, folds, 'val', data_dir, samples, seed,
                                                                root))


def save(tuning: SamplingTuning, provenance: dict, root: Path | None = None) -> list[Path]:
    """Write the chosen sampling into each tuned fold's card (every other field unchanged); the cards written."""
    chosen = tuning.chosen
    written = []
    for fold in chosen.folds:
        path = weights_dir(fold, root) / f'{ModelName.parse(tuning.model).network}.json'
        card = json.loads(path.read_text())
        validation = {'best_ade': chosen.best_ade, 'best_fde': chosen.best_fde, 'nll': chosen.mean_nll,
                      'trained_nll': tuning.trained.mean_nll, 'samples': tuning.samples,
                      'fold': list(chosen.folds[fold])}
        sampling = Sampling(chosen.correlation, chosen.scale_factor, {**provenance, 'validation': validation})
        card[SAMPLING_FIELD] = sampling.to_dict()
        path.write_text(json.dumps(card, indent=1) + '\n')
        written.append(path)
    return written
