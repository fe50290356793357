"""ETH/UCY leave-one-scene-out evaluation (ROS-free): 8 observed and 12 predicted steps at 2.5 Hz.

Windows follow the Social-GAN / Social-STGCNN sequence protocol (every 20-step span, the pedestrians present in
all of it are evaluated), but what the predictor sees is cut at the last observed step: every pedestrian with
its last two positions there (neighbours included), and nothing of any later step. Not even who stays in the
scene: the evaluated pedestrians are not marked in the ``History``.
"""

from __future__ import annotations

import functools
import os
import sys
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import NamedTuple

import numpy as np

from dynoslam_common.metrics import Calibration, coverage_and_nll
from dynoslam_common.models import MEASURED_MODELS, ModelName
from dynoslam_predictor.cvm import CvmPredictor
from dynoslam_predictor.interface import WEIGHTS_DIR, ForecastBatch, History, Predictor, Trajectories

DT = 0.4  # [s] 2.5 Hz
FRAME_STEP = 10  # frame ids per step
OBSERVED, PREDICTED = 8, 12
DATA_ENV = 'DYNOSLAM_ETHUCY'
MODELS = tuple(m.value for m in MEASURED_MODELS)


@dataclass(frozen=True)
class EthUcyGoals:
    """Targets of a learned model: ratios to CVM on the same windows (deterministic) and best-of-20 [m]."""

    ade_vs_cvm: float = 0.9
    fde_vs_cvm: float = 0.9
    best_ade: float = 0.30
    best_fde: float = 0.55


GOALS = EthUcyGoals()

PredictorFactory = Callable[[str, list[Trajectories], list[Trajectories]], Predictor]


@dataclass(frozen=True)
class FoldSpec:
    """One leave-one-scene-out fold: its files, relative to the data directory."""

    test: tuple[str, ...]
    train: tuple[str, ...]
    val: tuple[str, ...]


SCENES = (
    'biwi_eth',
    'biwi_hotel',
    'crowds_zara01',
    'crowds_zara02',
    'crowds_zara03',
    'students001',
    'students003',
    'uni_examples',
)
_TEST_SCENES = {
    'ETH': ('biwi_eth',),
    'HOTEL': ('biwi_hotel',),
    'UNIV': ('students001', 'students003'),
    'ZARA1': ('crowds_zara01',),
    'ZARA2': ('crowds_zara02',),
}


def _fold(test_scenes: tuple[str, ...]) -> FoldSpec:
    """Test on the whole test scenes; train and validate on every other scene's parts."""
    others = [scene for scene in SCENES if scene not in test_scenes]
    return FoldSpec(
        test=tuple(f'all_data/{scene}.txt' for scene in test_scenes),
        train=tuple(f'train/{scene}_train.txt' for scene in others),
        val=tuple(f'val/{scene}_val.txt' for scene in others),
    )


FOLDS: dict[str, FoldSpec] = {name: _fold(scenes) for name, scenes in _TEST_SCENES.items()}


class Window(NamedTuple):
    """One evaluation instant: what the predictor gets and what it is scored on."""

    history: History  # every pedestrian with positions at steps t-1 and t, cut at t
    evaluated: np.ndarray  # (E,) rows of history.positions present over all observed and predicted steps
    future: np.ndarray  # (E, predicted, 2) their true positions at steps t+1..t+predicted
    step: int  # t, the row of the last observed position in the scene


class MissingWeightsError(FileNotFoundError):
    """No shipped per-fold weights for a model (train them with ``dynoslam ethucy --train --save``)."""


def default_data_dir() -> Path:
    """$DYNOSLAM_ETHUCY, else ``shared/data/ethucy`` beside the repository (``<repo>/../shared``).

    The data are never copied into the repository; a user with the data elsewhere sets the variable or
    passes ``--data``.
    """
    if os.environ.get(DATA_ENV):
        return Path(os.environ[DATA_ENV])
    return Path(__file__).resolve().parents[3].parent / 'shared' / 'data' / 'ethucy'


def load_scene(path: str | Path) -> Trajectories:
    """A ``frame ped_id x y`` file on the regular grid of its frames (row = (frame - first) / 10), ids sorted."""
    data = np.loadtxt(path, ndmin=2)
    offsets = (data[:, 0] - data[:, 0].min()) / FRAME_STEP
    rows = np.rint(offsets).astype(int)
    if not np.allclose(offsets, rows):
        raise ValueError(f'{path}: frame ids are not on a grid of {FRAME_STEP}')
    ids, columns = np.unique(data[:, 1], return_inverse=True)
    if len(np.unique(rows * len(ids) + columns)) < len(rows):
        raise ValueError(f'{path}: a pedestrian appears twice in one frame')
    positions = np.full((rows.max() + 1, len(ids), 2), np.nan)
    positions[rows, columns] = data[:, 2:4]
    return Trajectories(positions=positions, ids=ids.astype(np.int64), dt=DT)


def load_files(names: Sequence[str], data_dir: Path | None = None) -> list[Trajectories]:
    """The scenes of ``names`` (paths relative to the data directory)."""
    root = data_dir or default_data_dir()
    return [load_scene(root / name) for name in names]


def history_at(traj: Trajectories, step: int, observed: int = OBSERVED) -> tuple[History, np.ndarray]:
    """History of rows step-observed+1..step of each pedestrian finite at steps t-1 and t, and their columns."""
    if not 1 <= observed - 1 <= step < len(traj.positions):
        raise ValueError(f'step {step} needs {observed} >= 2 observed rows inside the scene')
    cut = traj.positions[step - observed + 1 : step + 1]
    agents = np.flatnonzero(np.isfinite(cut[-2:]).all(axis=(0, 2)))
    return History(positions=cut[:, agents].transpose(1, 0, 2).copy(), dt=traj.dt), agents


def windows(traj: Trajectories, observed: int = OBSERVED, predicted: int = PREDICTED) -> Iterator[Window]:
    """Every step t at which some pedestrian is present at all of t-observed+1..t+predicted, in scene order."""
    span = observed + predicted
    finite = np.isfinite(traj.positions).all(axis=2)
    counts = np.concatenate([np.zeros((1, finite.shape[1]), int), np.cumsum(finite, axis=0)])
    full = counts[span:] - counts[:-span] == span  # (starts, A): present over the whole span from that start
    for start in np.flatnonzero(full.any(axis=1)):
        step = int(start) + observed - 1
        history, agents = history_at(traj, step, observed)
        evaluated = np.flatnonzero(full[start, agents])
        future = traj.positions[step + 1 : step + predicted + 1, agents[evaluated]].transpose(1, 0, 2)
        yield Window(history, evaluated, future, step)


@dataclass(frozen=True)
class FoldMetrics:
    """A predictor's forecasts pooled over the windows of a fold (or averaged over folds) [m]."""

    windows: int
    pedestrians: int  # evaluated pedestrian-windows
    ade: float  # of the means
    fde: float
    best_ade: float | None  # best of the N samples; None unless every forecast has samples
    best_fde: float | None
    calibration: Calibration | None  # over every predicted step; None unless every covariance is positive definite
    final: Calibration | None  # at the last predicted step only


@dataclass(frozen=True)
class EthUcyResult:
    """Per-fold metrics and their mean over the folds."""

    folds: dict[str, FoldMetrics]
    average: FoldMetrics


@dataclass(frozen=True)
class DisplacementRatio:
    """ADE and FDE of a model divided by CVM's on the same windows."""

    ade: float
    fde: float


@dataclass(frozen=True)
class RelativeToCvm:
    """A model against CVM, per fold and averaged, and which ``GOALS`` the average meets."""

    folds: dict[str, DisplacementRatio]
    average: DisplacementRatio
    goals: EthUcyGoals
    vs_cvm_met: bool
    best_of_n_met: bool | None  # None: the model has no samples


@dataclass
class _Scores:
    """Per evaluated pedestrian, accumulated over windows."""

    errors: list[np.ndarray] = field(default_factory=list)  # (E, T) displacement of the mean
    best: list[np.ndarray] = field(default_factory=list)  # (E, 2) best-of-N ADE and FDE; NaN without samples
    means: list[np.ndarray] = field(default_factory=list)  # (E, T, 2)
    covariances: list[np.ndarray] = field(default_factory=list)  # (E, T, 2, 2)
    truths: list[np.ndarray] = field(default_factory=list)  # (E, T, 2)

    def add(self, forecast: ForecastBatch, window: Window) -> None:
        """Score one forecast on its window's evaluated pedestrians."""
        means, truth = forecast.means[window.evaluated], window.future
        self.errors.append(np.linalg.norm(means - truth, axis=2))
        self.means.append(means)
        self.covariances.append(forecast.covariances[window.evaluated])
        self.truths.append(truth)
        if forecast.samples is None:
            self.best.append(np.full((len(means), 2), np.nan))
            return
        sample_errors = np.linalg.norm(forecast.samples[:, window.evaluated] - truth, axis=3)  # (N, E, T)
        self.best.append(np.column_stack((sample_errors.mean(axis=2).min(axis=0), sample_errors[..., -1].min(axis=0))))

    def summary(self, windows: int) -> FoldMetrics:
        """ADE/FDE of the means, best-of-N ADE/FDE (None unless every forecast has samples) and calibration."""
        errors, best = np.concatenate(self.errors), np.concatenate(self.best).mean(axis=0)
        means, covariances, truths = (np.concatenate(a) for a in (self.means, self.covariances, self.truths))
        best_ade, best_fde = (None if np.isnan(v) else float(v) for v in best)
        return FoldMetrics(
            windows=windows,
            pedestrians=len(errors),
            ade=float(errors.mean()),
            fde=float(errors[:, -1].mean()),
            best_ade=best_ade,
            best_fde=best_fde,
            calibration=_calibration(means, covariances, truths),
            final=_calibration(means[:, -1:], covariances[:, -1:], truths[:, -1:]),
        )


def _calibration(means: np.ndarray, covariances: np.ndarray, truths: np.ndarray) -> Calibration | None:
    """k-sigma coverage (d² ≤ k²) and Gaussian NLL; None unless every covariance is positive definite."""
    flat_cov = covariances.reshape(-1, 2, 2)
    if not np.all(np.linalg.eigvalsh(flat_cov)[:, 0] > 0.0):
        return None
    return coverage_and_nll(means.reshape(-1, 2), flat_cov, truths.reshape(-1, 2))


def evaluate_scenes(
    scenes: Sequence[Trajectories], predictor: Predictor, num_samples: int = 20, seed: int = 0
) -> FoldMetrics:
    """Metrics pooled over every window of ``scenes``; the window at step t draws its samples with seed + t."""
    scores = _Scores()
    count = 0
    for traj in scenes:
        for window in windows(traj):
            scores.add(predictor.predict(window.history, PREDICTED, num_samples, seed + window.step), window)
            count += 1
    return scores.summary(count)


def evaluate_fold(
    fold: FoldSpec, predictor: Predictor, num_samples: int = 20, seed: int = 0, data_dir: Path | None = None
) -> FoldMetrics:
    """Metrics of ``predictor`` on the fold's test scenes (pooled: UNIV is students001 + students003)."""
    return evaluate_scenes(load_files(fold.test, data_dir), predictor, num_samples, seed)


def evaluate(
    predictor_factory: PredictorFactory,
    folds: Sequence[str] = tuple(FOLDS),
    num_samples: int = 20,
    seed: int = 0,
    data_dir: Path | None = None,
) -> EthUcyResult:
    """Per-fold metrics of the predictor the factory builds from each fold's train and val scenes, and their mean."""
    results = {}
    for name in folds:
        fold = FOLDS[name]
        predictor = predictor_factory(name, load_files(fold.train, data_dir), load_files(fold.val, data_dir))
        results[name] = evaluate_fold(fold, predictor, num_samples, seed, data_dir)
    return EthUcyResult(results, _average(list(results.values())))


def _mean(values: list[float | None]) -> float | None:
    """The mean, None if a value is missing."""
    return None if None in values else float(np.mean(values))


def _mean_calibration(values: list[Calibration | None]) -> Calibration | None:
    if any(v is None for v in values):
        return None
    levels = values[0].coverage
    return Calibration({k: float(np.mean([v.coverage[k] for v in values])) for k in levels},
                       float(np.mean([v.nll for v in values])))


def _average(results: list[FoldMetrics]) -> FoldMetrics:
    """Mean over folds of each metric (None if a fold lacks it); counts are summed."""
    return FoldMetrics(
        windows=sum(r.windows for r in results),
        pedestrians=sum(r.pedestrians for r in results),
        ade=float(np.mean([r.ade for r in results])),
        fde=float(np.mean([r.fde for r in results])),
        best_ade=_mean([r.best_ade for r in results]),
        best_fde=_mean([r.best_fde for r in results]),
        calibration=_mean_calibration([r.calibration for r in results]),
        final=_mean_calibration([r.final for r in results]),
    )


def weights_dir(fold: str, root: Path | None = None) -> Path:
    """Where the models trained on fold ``fold`` are (``<stem>.pt`` and ``<stem>.json`` per model): under ``root``,
    by default the shipped weights."""
    return (root or WEIGHTS_DIR) / f'ethucy_{fold.lower()}'


def cvm_factory(fold: str, train: list[Trajectories], val: list[Trajectories]) -> Predictor:
    """Schöller's CVM: the last observed displacement, extrapolated (needs no training)."""
    return CvmPredictor(velocity_steps=1)


@dataclass(frozen=True)
class FoldTraining:
    """How each fold's model is trained and where it goes."""

    minutes: float | None = 4.0  # wall-clock budget of the mean; None: none (the step count alone bounds it)
    max_steps: int | None = None  # None: ``TrainingConfig``'s
    noise_steps: int = 200
    rotation_augmentation: bool = True  # every window turned by a random angle (``TrainingConfig``)
    eval_every: int | None = None  # optimiser steps between validations; None: ``TrainingConfig``'s
    save_to: Path | None = None  # weights root the fold directories are written under; None: not saved
    command: tuple[str, ...] | None = None  # the run's ``dynoslam`` arguments, '{fold}' standing for the fold
    data_dir: Path | None = None  # for the fingerprint of the files read (default: ``default_data_dir()``)


def _with_fold_steps(config, training: FoldTraining, fold: str, model: str, scenes: int):
    """A training config (the mean's or the flow's) with the fold run's step limits, announced on stderr."""
    if training.max_steps is not None:
        config = replace(config, max_steps=training.max_steps)
    if training.eval_every is not None:
        config = replace(config, eval_every=training.eval_every)
    budget = 'no time budget' if training.minutes is None else f'at most {training.minutes} min'
    print(f'[ethucy] fold {fold}: training {model} on {scenes} scenes, {budget}', file=sys.stderr)
    return config


def _describe_fold(card: dict, fold: str, stem: str, training: FoldTraining) -> None:
    """The fold, its files and their fingerprint, and (with the run's command) the command pinned to the steps run."""
    from dynoslam_predictor.provenance import commands, files_sha256

    spec = FOLDS[fold]
    card['data'] |= {'fold': fold, 'train_files': list(spec.train), 'val_files': list(spec.val)}
    root = training.data_dir or default_data_dir()
    card['provenance']['data_sha256'] = files_sha256([root / name for name in (*spec.train, *spec.val)], root)
    if training.command is not None:
        argv = [fold if part == '{fold}' else part for part in training.command]
        output = f'{weights_dir(fold, Path()).as_posix()}/{stem}.json'
        card['provenance'] |= commands(argv, card['log']['steps'], '--minutes', output)


def train_fold(
    model: str, fold: str, train: list[Trajectories], val: list[Trajectories], seed: int, training: FoldTraining
) -> Predictor:
    """``model`` trained on one fold's scenes (8 observed, 12 predicted steps), within ``training``'s budget.

    With ``training.save_to`` the weights and card go to ``weights_dir(fold, save_to)``; the card's provenance
    (``training.train``) then also holds the fold's command, pinned to the steps run, and the data fingerprint.
    """
    from dynoslam_predictor.models import predictor_from_state
    from dynoslam_predictor.training import TrainingConfig, save
    from dynoslam_predictor.training import train as fit

    if ModelName.parse(model) is ModelName.GAT_FLOW:
        return _train_flow_fold(fold, train, val, seed, training)
    config = TrainingConfig(
        history=OBSERVED - 1,
        horizon=PREDICTED,
        metric_times=(DT * PREDICTED / 2, DT * PREDICTED),
        max_minutes=training.minutes,
        noise_steps=training.noise_steps,
        rotation_augmentation=training.rotation_augmentation,
    )
    config = _with_fold_steps(config, training, fold, model, len(train))
    stem = ModelName.parse(model).network
    predictor, card = fit(stem, train, val, seed, config)
    if training.save_to is not None:
        _describe_fold(card, fold, stem, training)
        save(predictor, card, weights_dir(fold, training.save_to), stem)
    return predictor_from_state(card, predictor.net.state_dict(), stochastic=ModelName.parse(model).stochastic)


def _train_flow_fold(
    fold: str, train: list[Trajectories], val: list[Trajectories], seed: int, training: FoldTraining
) -> Predictor:
    """The flow head on the fold's shipped GAT (frozen; its weights' SHA-256 in the card), trained
    as the simulated one (``flow.train_flow``) on the fold's windows: 12 steps, metrics at 2.4 and 4.8 s. No
    rotation augmentation: the encoder's features are in each agent's ego frame already (see ``train_fold``)."""
    from dynoslam_predictor.evaluation import Windows
    from dynoslam_predictor.flow import (
        ENCODER_STEM,
        FlowConfig,
        FlowTrainingConfig,
        read_encoder,
        save_flow,
        train_flow,
    )

    encoder_card, encoder_state = read_encoder(weights_dir(fold))
    history = encoder_card['network']['features']['history']
    config = FlowTrainingConfig(max_minutes=training.minutes, metric_times=(DT * PREDICTED / 2, DT * PREDICTED))
    config = _with_fold_steps(config, training, fold, 'gat_flow', len(train))
    predictor, card = train_flow(Windows(train, history, PREDICTED), Windows(val, history, PREDICTED), seed,
                                 encoder_card, encoder_state, config, FlowConfig(horizon=PREDICTED), progress=False)
    if training.save_to is not None:
        _describe_fold(card, fold, ModelName.GAT_FLOW.network, training)
        card['data']['encoder'] = f'{weights_dir(fold, Path()).as_posix()}/{ENCODER_STEM}.json'
        save_flow(predictor, card, weights_dir(fold, training.save_to))
    return predictor


def predictor_factory(
    model: str, train: bool, seed: int = 0, training: FoldTraining | None = None
) -> PredictorFactory:
    """CVM; a learned model trained per fold (``train``, with ``training``) or loaded from its shipped weights."""
    if model == 'cvm':
        return cvm_factory
    if train:
        return functools.partial(train_fold, model, seed=seed, training=training or FoldTraining())

    def shipped(fold: str, train_scenes: list[Trajectories], val_scenes: list[Trajectories]) -> Predictor:
        from dynoslam_predictor.models import load_predictor

        directory = weights_dir(fold)
        if not (directory / f'{ModelName.parse(model).network}.pt').is_file():
            raise MissingWeightsError(f'no shipped {model} weights in {directory}; train them with --train --save')
        return load_predictor(model, directory, dt=DT)

    return shipped


def _ratio(model: FoldMetrics, cvm: FoldMetrics) -> DisplacementRatio:
    return DisplacementRatio(model.ade / cvm.ade, model.fde / cvm.fde)


def relative_to_cvm(result: EthUcyResult, cvm: EthUcyResult) -> RelativeToCvm:
    """ADE/FDE ratios to CVM on the same windows, per fold and averaged, and which GOALS the average meets."""
    average = _ratio(result.average, cvm.average)
    best_ade, best_fde = result.average.best_ade, result.average.best_fde
    return RelativeToCvm(
        folds={name: _ratio(metrics, cvm.folds[name]) for name, metrics in result.folds.items()},
        average=average,
        goals=GOALS,
        vs_cvm_met=average.ade <= GOALS.ade_vs_cvm and average.fde <= GOALS.fde_vs_cvm,
        best_of_n_met=None
        if best_ade is None or best_fde is None
        else best_ade <= GOALS.best_ade and best_fde <= GOALS.best_fde,
    )


def _cell(value: float | int | None) -> str:
    return '-' if value is None else str(value) if isinstance(value, int) else f'{value:.3f}'


def format_table(result: EthUcyResult) -> str:
    """Markdown table: one row per fold and the average."""
    columns = ('windows', 'pedestrians', 'ade', 'fde', 'best_ade', 'best_fde', 'coverage_1sigma', 'coverage_2sigma')
    rows = [f'| fold | {" | ".join(columns)} |', '|---' * (len(columns) + 1) + '|']
    for name, m in (*result.folds.items(), ('average', result.average)):
        coverage = [None if m.calibration is None else m.calibration.coverage[k] for k in (1, 2)]
        cells = (m.windows, m.pedestrians, m.ade, m.fde, m.best_ade, m.best_fde, *coverage)
        rows.append(f'| {name} | {" | ".join(_cell(value) for value in cells)} |')
    return '\n'.join(rows)
