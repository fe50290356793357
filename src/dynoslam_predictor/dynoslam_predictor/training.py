"""Training of the MLP and GAT motion models: multi-step rollout loss, early stopping, noise calibration.

1. Mean: teacher-free rollouts of ``train_horizon`` steps from random (scene, step) windows, MSE of the
   positions, Adam, early stopping on the validation ADE (or, ``selection``, the RMSE at the horizon).
2. Noise: the noise head alone, by the Gaussian NLL of the true positions under the per-step mean and
   covariance of ``noise_samples`` Monte-Carlo rollouts (reparameterised, so gradients pass the samples).
3. Calibration: one global scale of the noise so the validation coverage of the 2-sigma ellipses (by default;
   ``calibration_levels``) at the metric times is as close as possible to 86.5 %. The errors are heavier-tailed
   than a Gaussian (unpredictable waypoint switches, a 20-sample covariance), so 1 sigma and 2 sigma cannot
   both be met by one scale: docs/predictor.md.
"""

from __future__ import annotations

import copy
import enum
import json
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from dynoslam_predictor.evaluation import (
    COVERAGE_TARGETS,
    Batch,
    WindowSource,
    as_windows,
    evaluate,
    metric_steps,
)
from dynoslam_predictor.features import FeatureConfig
from dynoslam_predictor.interface import Trajectories
from dynoslam_predictor.models import WEIGHTS_DIR, LearnedPredictor, predictor_from_state
from dynoslam_predictor.network import NOISE_ROWS, MotionNet, NetConfig, noise_with_silent_first, rollout
from dynoslam_predictor.provenance import (
    deterministic_torch,
    git_state,
    outputs_of,
    stream_seed,
    training_provenance,
    weights_sha256,
)

CARD_FORMAT = 2  # 2: a ``provenance`` block (code, libraries, determinism, steps, commands; docs/predictor.md)
MODELS = ('mlp', 'gat')
CALIBRATION_EXPONENTS = (-2.0, -1.5, -1.0, -0.5, 0.0, 0.5, 1.0, 1.5, 2.0)  # noise scales 2^e tried first
COVARIANCE_JITTER = 1e-4  # [m^2] added to sample covariances in the NLL
TrainingData = Sequence[Trajectories] | WindowSource  # true tracks, or ready windows (estimated histories)
# Named random streams of a training run (seeded by [seed, stream]): the initial weights, the windows of the mean's
# and of the noise head's batches, the Monte-Carlo noise of the NLL. The evaluation draws from its own ``seed``.
STREAM_INIT, STREAM_MEAN_WINDOWS, STREAM_NOISE_WINDOWS, STREAM_NLL_NOISE, STREAM_ROTATION = range(5)


class Selection(enum.StrEnum):
    """The validation score early stopping keeps the best state by."""

    ADE = 'ade'  # mean displacement over the horizon
    RMSE_HORIZON = 'rmse_horizon'
    """RMSE at the horizon (2 s), the SLAM forecaster's goal. Measured (issue 14, Dec 17): the shipped GAT
    fine-tuned further on the estimated histories of train seeds 0-4949 at learning rate 2e-4, kept by it on
    4950-5499, reached a test 2-s ratio to CVM of 0.747 on the estimated histories of 5500-5999 (the shipped
    one: 0.755, kept by the ADE); its ADE did not move (0.456 against 0.457)."""


@dataclass(frozen=True)
class TrainingConfig:
    """Hyper-parameters of one training run (all stored in the model card)."""

    history: int = 5  # H past velocities
    horizon: int = 20  # forecast steps of the validation metrics
    train_horizon: int | None = None  # rollout steps of the training loss; None: ``horizon``; 1: one-step
    radius: float = 5.0  # [m]
    ego_frame: bool = True
    relative_neighbours: bool = True
    hidden: int = 32
    pair_hidden: int = 16
    head_hidden: int = 64
    batch_size: int = 32  # windows per optimiser step
    learning_rate: float = 2e-3
    max_steps: int = 20_000
    max_minutes: float | None = 20.0  # wall-time budget of the mean's training; None: none (steps reproducible)
    eval_every: int = 250  # optimiser steps between validations
    patience: int = 6  # validations without improvement before stopping (learning rate halved after 2)
    val_windows: int = 2000
    calibration_windows: int = 600  # validation windows (evenly spread) the noise scale is fitted on
    noise_steps: int = 500  # optimiser steps of the noise head (0: keep its initial constant std)
    noise_samples: int = 8
    calibrate: bool = True
    calibration_levels: tuple[str, ...] = ('2sigma',)  # coverage levels the noise scale is fitted to
    num_samples: int = 20  # Monte-Carlo samples of the stochastic forecast (its default, and the calibration's)
    metric_times: tuple[float, ...] = (1.0, 2.0)  # [s]
    rotation_augmentation: bool = False  # turn each training window by a uniform random angle (own stream)
    selection: Selection = Selection.ADE  # the validation score of early stopping

    def network(self, model: str) -> NetConfig:
        """The architecture of ``model`` ('mlp' or 'gat')."""
        if model not in MODELS:
            raise ValueError(f"model must be one of {MODELS}, not '{model}'")
        features = FeatureConfig(self.history, self.radius, self.ego_frame, self.relative_neighbours)
        return NetConfig(model == 'gat', self.hidden, self.pair_hidden, self.head_hidden, features=features)


def chunked_mean(batch: Batch, terms: Callable[[Batch], tuple[torch.Tensor, torch.Tensor]]) -> torch.Tensor:
    """Mean of ``terms(chunk)``'s values where its mask is True, over the batch rolled out in chunks of similar
    window sizes (``Batch.chunks``): the same mean as one padded batch, in half the time on ETH/UCY batches
    (``evaluation.CHUNK_OVERHEAD``). NaN when no value counts."""
    total, count = torch.zeros(()), 0
    for part in batch.chunks():
        values, known = terms(part)
        total = total + values[known].sum()
        count += int(known.sum())
    return total / count if count else total * np.nan


def rollout_loss(net: MotionNet, batch: Batch) -> torch.Tensor:
    """Mean squared position error of a teacher-free rollout over the batch's future."""

    def squared_errors(part: Batch) -> tuple[torch.Tensor, torch.Tensor]:
        future, known = part.target()
        positions = rollout(net, part.state(), future.shape[2], part.dt)
        return ((positions - future) ** 2).sum(-1), known

    return chunked_mean(batch, squared_errors)


def gaussian_nll(net: MotionNet, batch: Batch, samples: int, generator: torch.Generator) -> torch.Tensor:
    """NLL of the true positions under the Monte-Carlo forecast of ``samples`` rollouts: centred on the noise-free
    rollout, covariance the samples' second moment about it (``forecast_from_samples``)."""

    def nll(part: Batch) -> tuple[torch.Tensor, torch.Tensor]:
        future, known = part.target()
        windows, agents, horizon = future.shape[0], future.shape[1], future.shape[2]
        noise = noise_with_silent_first(horizon, windows, samples + 1, agents, generator)
        positions = rollout(net, part.state().repeated(samples + 1), horizon, part.dt, noise)
        positions = positions.unflatten(0, (windows, samples + 1))
        center = positions[:, 0]
        centred = positions[:, 1:] - center[:, None]
        cov = torch.einsum('bnati,bnatj->batij', centred, centred) / samples + COVARIANCE_JITTER * torch.eye(2)
        error = torch.where(known[..., None], future - center, 0.0)  # no NaN gradients from padding
        det = torch.where(known, cov[..., 0, 0] * cov[..., 1, 1] - cov[..., 0, 1] ** 2, 1.0)
        quadratic = (
            cov[..., 1, 1] * error[..., 0] ** 2
            - 2 * cov[..., 0, 1] * error[..., 0] * error[..., 1]
            + cov[..., 0, 0] * error[..., 1] ** 2
        ) / det
        return 0.5 * (torch.log(det) + quadratic), known

    return chunked_mean(batch, nll)


class EarlyStopping:
    """Validation-based early stopping: the best state, and the learning rate halved every second stale check.

    One rule for every trained network (the GAT/MLP mean and the flow head): ``check`` after each validation.
    """

    def __init__(self, module: torch.nn.Module, optimiser: torch.optim.Optimizer, patience: int) -> None:
        self.module, self.optimiser, self.patience = module, optimiser, patience
        self.best, self.best_state, self.best_step, self.stale = np.inf, copy.deepcopy(module.state_dict()), 0, 0

    def check(self, score: float, step: int) -> bool:
        """Record the validation ``score`` of ``step``; True once ``patience`` checks in a row did not improve."""
        if score < self.best:
            self.best, self.best_step, self.stale = score, step, 0
            self.best_state = copy.deepcopy(self.module.state_dict())
        else:
            self.stale += 1
            if self.stale % 2 == 0:
                for group in self.optimiser.param_groups:
                    group['lr'] /= 2
        return self.stale >= self.patience

    def restore(self) -> None:
        """Load the best state back into the module."""
        self.module.load_state_dict(self.best_state)


def fit_with_early_stopping(
    step_loss: Callable[[], torch.Tensor],
    parameters: list[torch.nn.Parameter],
    optimiser: torch.optim.Optimizer,
    validate: Callable[[], float],
    stopping: EarlyStopping,
    max_steps: int,
    eval_every: int,
    max_minutes: float | None,
    bar: tqdm,
    score_name: str,
) -> tuple[int, str, list[float]]:
    """The training loop both trained networks share: a step of ``step_loss`` (gradient clipped at 1), and every
    ``eval_every`` steps, at the last one or at the wall-clock budget a ``validate`` checked by ``stopping``.

    Returns the steps taken, why it stopped ('patience', 'max_steps' or 'time_budget') and the training losses;
    the caller restores the best state (``stopping.restore``).
    """
    deadline = np.inf if max_minutes is None else time.monotonic() + 60.0 * max_minutes
    stopped_by, step, losses = 'max_steps', 0, []
    for step in range(1, max_steps + 1):
        loss = step_loss()
        optimiser.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(parameters, 1.0)
        optimiser.step()
        losses.append(loss.item())
        bar.update()
        if step % eval_every and step < max_steps and time.monotonic() < deadline:
            continue
        score = validate()
        patience_out = stopping.check(score, step)
        bar.set_postfix(loss=f'{np.mean(losses[-eval_every:]):.4f}', **{score_name: f'{score:.4f}'})
        if patience_out or time.monotonic() >= deadline:
            stopped_by = 'patience' if patience_out else 'time_budget'
            break
    bar.close()
    return step, stopped_by, losses


class Trainer:
    """One training run: the network, the data windows, the random streams and the progress bar."""

    def __init__(
        self,
        model: str,
        train: TrainingData,
        val: TrainingData,
        seed: int,
        config: TrainingConfig,
        progress: bool,
        initial_state: dict[str, torch.Tensor] | None = None,
    ) -> None:
        self.model, self.config, self.seed = model, config, seed
        self.mean_windows = np.random.default_rng([seed, STREAM_MEAN_WINDOWS])
        self.noise_windows = np.random.default_rng([seed, STREAM_NOISE_WINDOWS])
        self.generator = torch.Generator().manual_seed(stream_seed(seed, STREAM_NLL_NOISE))
        self.rotations = np.random.default_rng([seed, STREAM_ROTATION])
        with torch.random.fork_rng():  # the initial weights from their own stream, the global one untouched
            torch.manual_seed(stream_seed(seed, STREAM_INIT))
            self.net = MotionNet(config.network(model))
        if initial_state is not None:
            self.net.load_state_dict(initial_state)
        self.train = as_windows(train, config.history, config.train_horizon or config.horizon)
        self.val = as_windows(val, config.history, config.horizon)
        self.val_rows = self.val.spread(config.val_windows)
        self.progress = progress

    def _random_batch(self, windows: np.random.Generator, size: int) -> Batch:
        """``size`` random training windows; turned by random angles with ``rotation_augmentation``."""
        batch = self.train.batch(windows.integers(len(self.train), size=size))
        if not self.config.rotation_augmentation:
            return batch
        return batch.rotated(self.rotations.uniform(-np.pi, np.pi, size))

    def _validate(self) -> float:
        metrics = evaluate(self.net, self.val, self.val_rows, self.config.metric_times)
        if self.config.selection is Selection.ADE:
            return metrics['ade']
        horizon = list(metric_steps(self.config.metric_times, self.val.dt, self.val.horizon))[-1]  # the last
        return metrics[f'rmse_{horizon}']

    def fit_mean(self) -> dict[str, float | int | str]:
        """Optimise the velocity head and encoders with early stopping; restore the best validation state.

        Stops after ``patience`` validations without improvement ('patience'), at ``max_steps`` ('max_steps') or
        at the wall-clock budget ('time_budget': how many steps that is depends on the machine's speed and load).
        """
        config = self.config
        parameters = list(self.net.parameters())
        optimiser = torch.optim.Adam(parameters, lr=config.learning_rate)
        stopping = EarlyStopping(self.net, optimiser, config.patience)
        bar = tqdm(total=config.max_steps, desc=f'train {self.model}', file=sys.stderr, disable=not self.progress)
        step, stopped_by, losses = fit_with_early_stopping(
            lambda: rollout_loss(self.net, self._random_batch(self.mean_windows, config.batch_size)),
            parameters, optimiser, self._validate, stopping,
            config.max_steps, config.eval_every, config.max_minutes, bar, f'val_{config.selection}',
        )
        stopping.restore()
        return {
            'steps': step,
            'best_step': stopping.best_step,
            'stopped_by': stopped_by,
            f'best_val_{config.selection}': float(stopping.best),
            'first_train_loss': float(np.mean(losses[:10])),
            'final_train_loss': float(np.mean(losses[-10:])),
        }

    def fit_noise(self) -> dict[str, float]:
        """Train the noise rows of the output layer alone by the Monte-Carlo Gaussian NLL."""
        config, out = self.config, self.net.out
        self.net.requires_grad_(False)
        out.requires_grad_(True)
        rows = torch.zeros(len(out.bias), 1)
        rows[NOISE_ROWS] = 1.0
        hooks = [
            out.weight.register_hook(lambda grad: grad * rows),
            out.bias.register_hook(lambda grad: grad * rows[:, 0]),
        ]
        optimiser = torch.optim.Adam(out.parameters(), lr=3e-3)
        losses = []
        for _ in tqdm(range(config.noise_steps), desc='noise', file=sys.stderr, disable=not self.progress):
            batch = self._random_batch(self.noise_windows, max(1, config.batch_size // 4))
            loss = gaussian_nll(self.net, batch, config.noise_samples, self.generator)
            optimiser.zero_grad()
            loss.backward()
            optimiser.step()
            losses.append(loss.item())
        for hook in hooks:
            hook.remove()
        self.net.requires_grad_(True)
        return {'noise_steps': config.noise_steps, 'final_nll': float(np.mean(losses[-50:])) if losses else None}

    def stochastic_metrics(self, scale: float, rows: np.ndarray | None = None) -> dict[str, float]:
        """Validation metrics of the Monte-Carlo forecast with noise ``scale`` (on ``rows``, default all)."""
        config = self.config
        rows = self.val_rows if rows is None else rows
        return evaluate(self.net, self.val, rows, config.metric_times, config.num_samples, scale, self.seed)

    def calibration_error(self, scale: float) -> float:
        """Squared distance of the validation coverage (calibration levels, metric times) from the Gaussian's."""
        steps = metric_steps(self.config.metric_times, self.val.dt, self.val.horizon)
        rows = self.val_rows[np.linspace(0, len(self.val_rows) - 1, self.config.calibration_windows).astype(int)]
        metrics = self.stochastic_metrics(scale, np.unique(rows))
        return sum(
            (metrics[f'coverage_{level}_{label}'] - COVERAGE_TARGETS[level]) ** 2
            for level in self.config.calibration_levels
            for label in steps
        )

    def calibrate(self) -> float:
        """The global noise scale closest to calibration: a grid of powers of 2, then two halvings of the step."""
        errors = {exponent: self.calibration_error(2.0**exponent) for exponent in CALIBRATION_EXPONENTS}
        step = CALIBRATION_EXPONENTS[1] - CALIBRATION_EXPONENTS[0]
        for _ in range(2):
            step /= 2
            best = min(errors, key=errors.get)
            errors |= {exponent: self.calibration_error(2.0**exponent) for exponent in (best - step, best + step)}
        return 2.0 ** min(errors, key=errors.get)


def validation_metrics(net: MotionNet, val: WindowSource, config: TrainingConfig, scale: float, seed: int) -> dict:
    """Deterministic and Monte-Carlo metrics on the ``val_windows`` spread over ``val`` (the card's ``validation``
    and ``validation_stochastic``; ``card metrics`` recomputes them with this same function)."""
    rows, times = val.spread(config.val_windows), config.metric_times
    return {
        'validation': evaluate(net, val, rows, times),
        'validation_stochastic': evaluate(net, val, rows, times, config.num_samples, scale, seed),
    }


def train(
    model: str,
    train: TrainingData,
    val: TrainingData,
    seed: int,
    config: TrainingConfig | None = None,
    progress: bool = True,
    initial_state: dict[str, torch.Tensor] | None = None,
    threads: int = 1,
) -> tuple[LearnedPredictor, dict]:
    """Train ``model`` ('mlp' or 'gat'), from scratch or fine-tuned from ``initial_state``; predictor and card.

    The card holds everything to rebuild it (``predictor_from_state``); its stochastic variant samples with the
    calibrated ``noise_scale``. Training runs on ``threads`` torch threads with deterministic algorithms
    (``deterministic_torch``); the card's ``provenance`` says with which code, libraries and steps. The caller
    adds the command lines (``provenance.command``/``reproduce``) it knows.
    """
    config = config or TrainingConfig()
    start = time.monotonic()
    code = git_state(outputs=outputs_of(WEIGHTS_DIR))  # other runs' fresh weights are not this run's code
    with deterministic_torch(threads):
        trainer = Trainer(model, train, val, seed, config, progress, initial_state)
        log = trainer.fit_mean()
        if config.noise_steps:
            log |= trainer.fit_noise()
        scale = trainer.calibrate() if config.calibrate else 1.0
        metrics = validation_metrics(trainer.net, trainer.val, config, scale, seed)
    state = trainer.net.state_dict()
    card = {
        'format': CARD_FORMAT,
        'model': model,
        'dt': trainer.train.dt,
        'network': trainer.net.config.to_dict(),
        'num_samples': config.num_samples,
        'noise_scale': scale,
        'seed': seed,
        'commit': code.commit,
        'training': asdict(config),
        'data': {'train_windows': len(trainer.train), 'val_windows': len(trainer.val_rows)},
        'parameters': sum(parameter.numel() for parameter in trainer.net.parameters()),
        'log': log,
        'metrics': metrics,
        'training_time_s': time.monotonic() - start,
        'provenance': {
            **training_provenance(code, threads, seed, log, state),
            'initial_weights_sha256': None if initial_state is None else weights_sha256(initial_state),
        },
    }
    return predictor_from_state(card, state), card


def save(predictor: LearnedPredictor, card: dict, directory: Path, stem: str) -> None:
    """``directory/stem.pt`` (the state dict) and ``directory/stem.json`` (the model card)."""
    directory.mkdir(parents=True, exist_ok=True)
    torch.save(predictor.net.state_dict(), directory / f'{stem}.pt')
    (directory / f'{stem}.json').write_text(json.dumps(card, indent=1) + '\n')


def card_config(card: dict) -> TrainingConfig:
    """The training configuration stored in a model card."""
    stored = card['training']
    tuples = {key: tuple(stored[key]) for key in ('metric_times', 'calibration_levels') if key in stored}
    selection = {'selection': Selection(stored.get('selection', Selection.ADE))}  # cards before it: the ADE
    return TrainingConfig(**{**stored, **tuples, **selection})


def card_validation_metrics(predictor: LearnedPredictor, card: dict, val: TrainingData) -> dict:
    """A card's ``validation`` and ``validation_stochastic`` metrics, recomputed from its weights on ``val``."""
    config = card_config(card)
    windows = as_windows(val, config.history, config.horizon)
    return validation_metrics(predictor.net, windows, config, card['noise_scale'], card['seed'])


def test_metrics(predictor: LearnedPredictor, card: dict, data: TrainingData, count: int) -> dict:
    """Deterministic and Monte-Carlo metrics of a trained predictor on held-out data (same rules as validation)."""
    config = card_config(card)
    windows = as_windows(data, config.history, config.horizon)
    rows = windows.spread(count)
    net, times = predictor.net, config.metric_times
    return {
        'windows': len(rows),
        'deterministic': evaluate(net, windows, rows, times),
        'stochastic': evaluate(net, windows, rows, times, config.num_samples, card['noise_scale'], card['seed']),
    }
