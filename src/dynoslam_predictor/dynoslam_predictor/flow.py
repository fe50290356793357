"""A generative forecaster: a conditional flow-matching head on the frozen GAT encoder (``gat_flow``).

Per pedestrian, the condition is the GAT's embedding (``MotionNet.embedding``: the head's hidden layer on the
history encoding and the attention context over the neighbours and the robot, 64 wide) at the forecast instant,
and the target the whole future (T = 20 steps, 40 numbers) in the pedestrian's ego frame (origin at its current
position, x along its velocity: the GAT's frame), as the residual of a base trajectory: by default the GAT's own
noise-free rollout (``base='gat'``), or the constant-velocity extrapolation (``base='cvm'``). The residual is
standardised per number (``offset``, ``scale``: training means and stds) so that N(0, I) noise is on its scale.

A small MLP velocity field v(x_t, t, c) is trained by the rectified-flow / conditional flow matching loss
``|v(x_t, t, c) - (x1 - x0)|^2`` with ``x_t = (1 - t) x0 + t x1``, x0 ~ N(0, I), t ~ U(0, 1) (named random
streams ``STREAM_*``). A forecast integrates ``euler_steps`` Euler steps from N(0, I) draws (the samples) and
is summarised exactly as the stochastic GAT's (``models.forecast_from_samples``): the per-step covariance is the
samples' second moment about the forecast's centre. The centre is ``v(0, 0, c)``, one Euler step from x0 = 0:
at t = 0 the path point x_0 is independent of x1, so the loss's minimiser there is E[x1 | c] - x0 and the step
from 0 gives the learned conditional mean exactly (the analogue of the GAT's noise-free copy, but unbiased:
there is no attention feedback through which the noise could shift it).

Why the encoder is frozen (the shipped GAT's weights): the condition and the base rollout are then computed
once per training window, before training, and the field trains on those arrays alone (no rollout in the loop):
measured on this 2-core machine (1 thread, nice 19, load average 1.5-1.9 from a graph evaluation beside it),
the GAT's 20-step rollout of 2,000 windows takes 1.5 s, while the field (3 x 256) makes about 48 optimiser steps
of 512 agents per second (1,034 steps in 21.7 s), some 20,000 in a 7-minute budget. A joint training would roll
the GAT out with gradients at every step, which is what keeps the GAT's own training at a few thousand steps in
such a budget.
"""

from __future__ import annotations

import json
import math
import sys
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np
import torch
from torch import Tensor, nn
from tqdm import tqdm

from dynoslam_common.models import ModelName
from dynoslam_predictor.calibration import CoverageRegions
from dynoslam_predictor.evaluation import WindowSource
from dynoslam_predictor.features import Frames, Pairs, SceneState, state_from_positions
from dynoslam_predictor.interface import ForecastBatch, History
from dynoslam_predictor.models import (
    WEIGHTS_DIR,
    GatPredictor,
    check_dt,
    checked_regions,
    forecast_from_samples,
    history_past,
)
from dynoslam_predictor.network import MotionNet, NetConfig, rollout
from dynoslam_predictor.provenance import (
    deterministic_torch,
    git_state,
    outputs_of,
    stream_seed,
    training_provenance,
    weights_sha256,
)
from dynoslam_predictor.scoring import score
from dynoslam_predictor.training import EarlyStopping, fit_with_early_stopping

BASES = ('gat', 'cvm')
MIN_SCALE = 1e-3  # [m] floor of the residual's per-number std (the first steps of a GAT base barely vary)
# Named random streams of a flow training run (seeded by [seed, stream]; distinct from training.STREAM_*): the
# field's initial weights, the batches' rows, their x0 and t draws, the validation's fixed x0 and t draws.
STREAM_FLOW_INIT, STREAM_FLOW_ROWS, STREAM_FLOW_NOISE, STREAM_FLOW_VALIDATION = range(30, 34)
Field = Callable[[Tensor, Tensor, Tensor], Tensor]  # v(x (n, 2T), t (n,), condition (n, C)) -> (n, 2T)


@dataclass(frozen=True)
class FlowConfig:
    """Architecture and sampling of the flow head (stored in the model card)."""

    horizon: int = 20  # T: forecast steps the flow produces (beyond: each sample continues at its last velocity)
    hidden: int = 256  # width of the velocity field's layers
    layers: int = 3  # hidden layers of the velocity field
    time_frequencies: int = 8  # sin/cos features of t at frequencies pi * 1..F
    base: str = 'gat'  # the residual's base trajectory: the GAT's noise-free rollout, or constant velocity
    euler_steps: int = 3  # Euler steps of a sample (from t = 0 to 1)
    num_samples: int = 20  # samples of a forecast when none are asked for (as the stochastic GAT)
    temperature: float = 1.0  # x0 ~ N(0, temperature^2 I); fitted on validation windows (``calibrate_temperature``)

    def __post_init__(self) -> None:
        if self.base not in BASES:
            raise ValueError(f"base must be one of {BASES}, not '{self.base}'")
        if (min(self.horizon, self.hidden, self.layers, self.euler_steps) < 1 or self.time_frequencies < 0
                or not self.temperature > 0):
            raise ValueError(f'invalid flow configuration {self}')

    @property
    def size(self) -> int:
        """Numbers of one target: (x, y) per step."""
        return 2 * self.horizon

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict) -> FlowConfig:
        return cls(**data)


@dataclass(frozen=True)
class Conditioned:
    """What the frozen encoder gives about P agents (rows: every agent of every group) at the forecast instant."""

    condition: Tensor  # (P, C) the GAT embedding
    base: Tensor  # (P, T, 2) [m] base trajectory relative to the current position, ego frame
    frames: Frames  # ego frames, cos and sin (P,)
    now: Tensor  # (P, 2) [m] current positions, world frame

    def to_ego(self, positions: Tensor) -> Tensor:
        """World positions (P, T, 2) -> relative to now, ego frame (P, T, 2)."""
        relative = positions - self.now[:, None]
        x, y = Frames(self.frames.cos[:, None], self.frames.sin[:, None]).to_ego(relative[..., 0], relative[..., 1])
        return torch.stack([x, y], dim=-1)


class FlowNet(nn.Module):
    """The frozen GAT encoder and the velocity field v(x_t, t, c) over standardised ego-frame residuals."""

    def __init__(self, encoder: MotionNet, config: FlowConfig) -> None:
        super().__init__()
        if not encoder.config.attention:
            raise ValueError('the flow head sits on the GAT encoder (attention = True)')
        self.encoder = encoder.requires_grad_(False).eval()
        self.config = config
        self.register_buffer('offset', torch.zeros(config.size))
        self.register_buffer('scale', torch.ones(config.size))
        width = config.hidden
        layers: list[nn.Module] = [nn.Linear(config.size + 2 * config.time_frequencies + encoder.config.head_hidden,
                                             width), nn.SiLU()]
        for _ in range(config.layers - 1):
            layers += [nn.Linear(width, width), nn.SiLU()]
        layers.append(nn.Linear(width, config.size))
        self.field = nn.Sequential(*layers)
        self.register_buffer('frequencies', math.pi * torch.arange(1, config.time_frequencies + 1.0), persistent=False)

    def velocity(self, x: Tensor, t: Tensor, condition: Tensor) -> Tensor:
        """v (n, 2T) at standardised points ``x`` (n, 2T), times ``t`` (n,) in [0, 1], conditions (n, C)."""
        angles = t[:, None] * self.frequencies
        return self.field(torch.cat([x, torch.sin(angles), torch.cos(angles), condition], dim=1))

    def condition(self, state: SceneState, dt: float, base_positions: Tensor | None = None) -> Conditioned:
        """Condition and base trajectory of every agent of ``state``, rows group-major (G * A).

        ``base_positions`` (G * A, T, 2): the GAT's noise-free rollout when the caller has it (the predictor gets
        it from the numpy engine of the GAT's deterministic forecast, made for one scene); None: rolled out here
        with ``network.rollout`` (training: many windows in one batch).
        """
        pairs = Pairs.of(state)
        hidden, frames = self.encoder.embedding(state, pairs)  # (C, G, A)
        rows = state.present.numel()
        now = state.positions.flatten(1).T  # (G * A, 2)
        if self.config.base == 'gat':
            if base_positions is None:
                base_positions = rollout(self.encoder, state, self.config.horizon, dt).flatten(0, 1)
            relative = base_positions - now[:, None]
        else:
            steps = dt * torch.arange(1, self.config.horizon + 1.0)
            relative = state.velocities[-1].flatten(1).T[:, None] * steps[:, None]
        cos, sin = (torch.broadcast_to(part, state.present.shape).reshape(rows) for part in (frames.cos, frames.sin))
        x, y = Frames(cos[:, None], sin[:, None]).to_ego(relative[..., 0], relative[..., 1])
        return Conditioned(hidden.flatten(1).T, torch.stack([x, y], dim=-1), Frames(cos, sin), now)

    def standardise(self, positions: Tensor, conditioned: Conditioned) -> Tensor:
        """World future positions (P, T, 2) -> standardised residuals (P, 2T): the inverse of ``decode``."""
        return ((conditioned.to_ego(positions) - conditioned.base).flatten(1) - self.offset) / self.scale

    def decode(self, x: Tensor, conditioned: Conditioned) -> Tensor:
        """Standardised residuals (..., P, 2T) -> world positions (..., P, T, 2)."""
        ego = (x * self.scale + self.offset).unflatten(-1, (self.config.horizon, 2)) + conditioned.base
        cos, sin = conditioned.frames.cos[:, None], conditioned.frames.sin[:, None]
        world = torch.stack([cos * ego[..., 0] - sin * ego[..., 1], sin * ego[..., 0] + cos * ego[..., 1]], dim=-1)
        return conditioned.now[:, None] + world


def integrate(field: Field, x0: Tensor, condition: Tensor, steps: int) -> Tensor:
    """Euler integration of dx/dt = field(x, t, c) from t = 0 (``x0``, (n, 2T)) to t = 1 in ``steps`` steps."""
    x = x0
    for step in range(steps):
        t = torch.full((len(x),), step / steps)
        x = x + field(x, t, condition) / steps
    return x


def flow_matching_loss(field: Field, x1: Tensor, condition: Tensor, x0: Tensor, t: Tensor) -> Tensor:
    """Rectified-flow / CFM loss: mean over agents of |v(x_t, t, c) - (x1 - x0)|^2 / 2T, x_t on the straight path."""
    xt = (1.0 - t[:, None]) * x0 + t[:, None] * x1
    return (field(xt, t, condition) - (x1 - x0)).square().mean()


def extend(positions: Tensor, horizon: int) -> Tensor:
    """Positions (..., T, 2) continued to ``horizon`` steps at each trajectory's last step displacement."""
    extra = horizon - positions.shape[-2]
    if extra <= 0:
        return positions[..., :horizon, :]
    last = positions[..., -1:, :]
    step = last - (positions[..., -2:-1, :] if positions.shape[-2] > 1 else torch.zeros_like(last))
    return torch.cat([positions, last + step * torch.arange(1, extra + 1.0)[:, None]], dim=-2)


class FlowPredictor:
    """``FlowNet`` behind the ``Predictor`` protocol: ``num_samples`` flow samples, summarised like the stochastic
    GAT's (``forecast_from_samples`` about the conditional mean); with 0 samples the conditional mean alone."""

    name = ModelName.GAT_FLOW

    def __init__(self, net: FlowNet, dt: float, num_samples: int | None = None, euler_steps: int | None = None) -> None:
        self.net = net.eval()
        self.dt = dt
        self.num_samples = net.config.num_samples if num_samples is None else num_samples
        self.euler_steps = euler_steps or net.config.euler_steps
        self.temperature = net.config.temperature
        self.gat = GatPredictor(net.encoder, dt)  # the base rollout, in the GAT's fast numpy engine
        self.regions: CoverageRegions | None = None  # the card's conformal radii of the published covariance

    def _conditioned(self, history: History) -> Conditioned:
        past = history_past(history, self.net.encoder.config.features.history)[None]
        robot = None if history.robot is None else history.robot[None, -2:]
        base = None
        if self.net.config.base == 'gat':
            base = torch.as_tensor(self.gat.predict_mean(history, self.net.config.horizon), dtype=torch.float32)
        return self.net.condition(state_from_positions(past, robot, self.dt), self.dt, base)

    def predict(self, history: History, horizon: int, num_samples: int = 0, seed: int = 0) -> ForecastBatch:
        """Conditional mean and ``num_samples`` (else the default) samples of ``horizon`` steps, seeded by ``seed``."""
        check_dt(self.dt, history.dt, self.name)
        count = num_samples or self.num_samples
        agents = len(history.positions)
        if agents == 0:
            samples = np.zeros((count, 0, horizon, 2)) if count else None
            return ForecastBatch(np.zeros((0, horizon, 2)), np.zeros((0, horizon, 2, 2)), samples)
        with torch.inference_mode():
            conditioned = self._conditioned(history)
            center = self._center(conditioned, horizon)
            if count == 0:
                return ForecastBatch(center, np.zeros((*center.shape, 2)), None)
            generator = torch.Generator().manual_seed(seed)
            x0 = self.temperature * torch.randn((count, agents, self.net.config.size), generator=generator)
            condition = conditioned.condition.repeat(count, 1)
            x1 = integrate(self.net.velocity, x0.flatten(0, 1), condition, self.euler_steps)
            x1 = x1.unflatten(0, (count, agents))
            samples = extend(self.net.decode(x1, conditioned), horizon).double().numpy()
        return forecast_from_samples(samples, center)

    def _center(self, conditioned: Conditioned, horizon: int) -> np.ndarray:
        """The conditional mean (P, horizon, 2): one Euler step from x0 = 0."""
        zeros = torch.zeros(len(conditioned.now), self.net.config.size)
        mean = self.net.decode(self.net.velocity(zeros, zeros[:, 0], conditioned.condition), conditioned)
        return extend(mean, horizon).double().numpy()

    def predict_mean(self, history: History, horizon: int) -> np.ndarray:
        """Means (P, T, 2) alone (the centre of the sampled forecast, without the samples)."""
        check_dt(self.dt, history.dt, self.name)
        if len(history.positions) == 0:
            return np.zeros((0, horizon, 2))
        with torch.inference_mode():
            return self._center(self._conditioned(history), horizon)


# --- training ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class FlowTrainingConfig:
    """Hyper-parameters of a flow training run (stored in the model card)."""

    train_windows: int = 40_000  # training windows (evenly spread) whose agents are precomputed
    val_windows: int = 2000
    batch_size: int = 512  # agents per optimiser step
    learning_rate: float = 1e-3
    max_steps: int = 100_000
    max_minutes: float | None = 7.0  # wall-time budget of the field's optimisation; None: none
    eval_every: int = 500  # optimiser steps between validations
    patience: int = 6  # validations without improvement before stopping (learning rate halved after 2)
    metric_times: tuple[float, ...] = (1.0, 2.0)  # [s]
    calibrate: bool = True  # fit the temperature on validation windows (as the stochastic GAT's noise scale)
    calibration_windows: int = 400  # validation windows (evenly spread) the temperature is fitted on


TEMPERATURE_EXPONENTS = (-1.0, -0.5, 0.0, 0.5, 1.0, 1.5)  # temperatures 2^e tried first, then refined twice


def calibrate_temperature(predictor: FlowPredictor, val: WindowSource, rows: np.ndarray, times: tuple[float, ...],
                          seed: int) -> tuple[float, dict[float, float]]:
    """The temperature whose 2-sigma coverage at ``times`` is closest (squared error) to the Gaussian's 86.5 %,
    as the stochastic GAT's noise scale is fitted (``training.Trainer.calibrate``): powers of 2, the step halved
    twice around the best. Returns it and every temperature tried with its error.

    Why: few Euler steps of a flow-matching field pull the samples towards the mean (the learnt flow is not
    straight where the future is multimodal), so its spread is too narrow at K = 1-4 (measured: docs/results/
    flow_vs_gat.md, Euler-step table); one global factor on the prior widens it again.
    """
    target = 1.0 - math.exp(-2.0)
    default = predictor.temperature

    def error(exponent: float) -> float:
        predictor.temperature = 2.0**exponent
        result = score(predictor, val, rows, times, predictor.net.config.num_samples, seed)
        return sum((step.coverage[2] - target) ** 2 for step in result.steps.values())

    try:
        errors = {exponent: error(exponent) for exponent in TEMPERATURE_EXPONENTS}
        step = TEMPERATURE_EXPONENTS[1] - TEMPERATURE_EXPONENTS[0]
        for _ in range(2):
            step /= 2
            best = min(errors, key=errors.get)
            errors |= {exponent: error(exponent) for exponent in (best - step, best + step)}
    finally:
        predictor.temperature = default
    best = min(errors, key=errors.get)
    return 2.0**best, {2.0**exponent: value for exponent, value in sorted(errors.items())}


@dataclass(frozen=True)
class Targets:
    """Precomputed training pairs: per agent with a fully known future, the condition and the ego residual."""

    condition: Tensor  # (n, C)
    residual: Tensor  # (n, 2T) [m] ego-frame future minus base, not standardised


def targets(net: FlowNet, windows: WindowSource, rows: np.ndarray, progress: bool = False,
            batch_windows: int = 256) -> Targets:
    """The ``rows`` windows' agents whose last two positions and whole future are known, through the encoder
    (``batch_windows`` windows per encoder call)."""
    conditions, residuals = [], []
    horizon = net.config.horizon
    chunks = range(0, len(rows), batch_windows)
    for start in tqdm(chunks, desc='flow targets', file=sys.stderr, disable=not progress, mininterval=5.0):
        batch = windows.batch(rows[start : start + batch_windows])
        state = batch.state()
        future = batch.future[:, :, :horizon].reshape(-1, horizon, 2)
        keep = torch.as_tensor(np.isfinite(future).all(axis=(1, 2))) & state.present.reshape(-1)
        if not keep.any():
            continue
        with torch.inference_mode():
            conditioned = net.condition(state, windows.dt)
            relative = conditioned.to_ego(torch.as_tensor(np.nan_to_num(future), dtype=torch.float32))
            residual = (relative - conditioned.base).flatten(1)
        conditions.append(conditioned.condition[keep])
        residuals.append(residual[keep])
    if not conditions:
        raise ValueError('no window with a fully known future')
    return Targets(torch.cat(conditions), torch.cat(residuals))


def fit_standardisation(net: FlowNet, train: Targets) -> None:
    """Set the net's ``offset`` and ``scale`` to the training residuals' per-number mean and std."""
    net.offset.copy_(train.residual.mean(dim=0))
    net.scale.copy_(train.residual.std(dim=0).clamp_min(MIN_SCALE))


class FlowTrainer:
    """One run: Adam on the flow-matching loss over precomputed targets, early stopping on a fixed validation loss."""

    def __init__(self, net: FlowNet, train: Targets, val: Targets, seed: int, config: FlowTrainingConfig) -> None:
        self.net, self.config, self.seed = net, config, seed
        self.train, self.val = train, val
        self.rows = np.random.default_rng([seed, STREAM_FLOW_ROWS])
        self.noise = torch.Generator().manual_seed(stream_seed(seed, STREAM_FLOW_NOISE))
        validation = torch.Generator().manual_seed(stream_seed(seed, STREAM_FLOW_VALIDATION))
        self.val_x0 = torch.randn(val.residual.shape, generator=validation)
        self.val_t = torch.rand(len(val.residual), generator=validation)

    def validation_loss(self) -> float:
        """The loss on the validation targets with fixed x0 and t draws (deterministic between validations)."""
        with torch.inference_mode():
            x1 = (self.val.residual - self.net.offset) / self.net.scale
            return float(flow_matching_loss(self.net.velocity, x1, self.val.condition, self.val_x0, self.val_t))

    def fit(self, progress: bool = False) -> dict[str, float | int | str]:
        """Optimise the field; keep the state of the best validation loss. Stops by patience, steps or budget."""
        config, net = self.config, self.net
        parameters = list(net.field.parameters())
        optimiser = torch.optim.Adam(parameters, lr=config.learning_rate)
        stopping = EarlyStopping(net.field, optimiser, config.patience)
        bar = tqdm(total=config.max_steps, desc='train gat_flow', file=sys.stderr, disable=not progress,
                   mininterval=5.0)

        def step_loss() -> Tensor:
            rows = torch.as_tensor(self.rows.integers(len(self.train.residual), size=config.batch_size))
            x1 = (self.train.residual[rows] - net.offset) / net.scale
            x0 = torch.randn(x1.shape, generator=self.noise)
            t = torch.rand(len(x1), generator=self.noise)
            return flow_matching_loss(net.velocity, x1, self.train.condition[rows], x0, t)

        step, stopped_by, losses = fit_with_early_stopping(
            step_loss, parameters, optimiser, self.validation_loss, stopping,
            config.max_steps, config.eval_every, config.max_minutes, bar, 'val',
        )
        stopping.restore()
        return {
            'steps': step,
            'best_step': stopping.best_step,
            'stopped_by': stopped_by,
            'best_val_loss': float(stopping.best),
            'first_train_loss': float(np.mean(losses[:10])) if losses else None,
            'final_train_loss': float(np.mean(losses[-10:])) if losses else None,
        }


def new_flow_net(encoder_config: NetConfig, encoder_state: dict, config: FlowConfig, seed: int) -> FlowNet:
    """A flow net on a copy of the encoder weights, its field initialised from the seed's own stream."""
    encoder = MotionNet(encoder_config)
    encoder.load_state_dict(encoder_state)
    with torch.random.fork_rng():
        torch.manual_seed(stream_seed(seed, STREAM_FLOW_INIT))
        return FlowNet(encoder, config)


def trainable_parameters(net: FlowNet) -> int:
    """Parameters of the velocity field (the encoder is frozen)."""
    return sum(parameter.numel() for parameter in net.field.parameters())


def flow_predictor_from_state(card: dict, state_dict: dict) -> FlowPredictor:
    """Rebuild the flow predictor from its model card (``network``: the encoder, ``flow``: the head) and weights."""
    net = FlowNet(MotionNet(NetConfig.from_dict(card['network'])), FlowConfig.from_dict(card['flow']))
    net.load_state_dict(state_dict)
    predictor = FlowPredictor(net, card['dt'], card['num_samples'])
    predictor.regions = checked_regions(card)
    return predictor


ENCODER_STEM = 'gat'
"""The weights (``<init>/gat.pt`` and its card) the flow head's frozen encoder is copied from."""


def read_encoder(directory: Path) -> tuple[dict, dict]:
    """The card and weights (``torch.load(weights_only=True)``) of the GAT in ``directory`` a flow head trains on."""
    card = json.loads((directory / f'{ENCODER_STEM}.json').read_text())
    return card, torch.load(directory / f'{ENCODER_STEM}.pt', weights_only=True)
CARD_FORMAT = 2  # as training.CARD_FORMAT: with a ``provenance`` block


def train_flow(
    train: WindowSource,
    val: WindowSource,
    seed: int,
    encoder_card: dict,
    encoder_state: dict,
    config: FlowTrainingConfig | None = None,
    flow_config: FlowConfig | None = None,
    progress: bool = True,
    threads: int = 1,
) -> tuple[FlowPredictor, dict]:
    """Train the flow head on the frozen encoder (``encoder_card``, ``encoder_state``: a GAT card and its weights).

    ``train_windows`` windows evenly spread over ``train`` and ``val_windows`` over ``val`` are run through the
    encoder once; the field then trains on those pairs (``FlowTrainer``). The card's ``metrics.validation`` is the
    ``scoring.score`` of the predictor on the validation windows.
    """
    config, flow_config = config or FlowTrainingConfig(), flow_config or FlowConfig()
    if abs(train.dt - encoder_card['dt']) > 1e-6 or train.horizon < flow_config.horizon:
        raise ValueError(f'windows of dt {train.dt} s, horizon {train.horizon}: the encoder needs dt '
                         f'{encoder_card["dt"]} s and the flow {flow_config.horizon} steps')
    start, code = time.monotonic(), git_state(outputs=outputs_of(WEIGHTS_DIR))
    with deterministic_torch(threads):
        net = new_flow_net(NetConfig.from_dict(encoder_card['network']), encoder_state, flow_config, seed)
        train_rows, val_rows = train.spread(config.train_windows), val.spread(config.val_windows)
        train_targets = targets(net, train, train_rows, progress)
        val_targets = targets(net, val, val_rows, progress)
        fit_standardisation(net, train_targets)
        precompute_s = time.monotonic() - start
        log = FlowTrainer(net, train_targets, val_targets, seed, config).fit(progress)
        if config.calibrate:
            calibration_rows = val_rows[np.unique(np.linspace(0, len(val_rows) - 1,
                                                              config.calibration_windows).astype(int))]
            temperature, tried = calibrate_temperature(FlowPredictor(net, train.dt), val, calibration_rows,
                                                       config.metric_times, seed)
            log['temperatures_tried'] = {f'{key:.4f}': value for key, value in tried.items()}
            flow_config = replace(flow_config, temperature=temperature)
            net.config = flow_config
        predictor = FlowPredictor(net, train.dt)
        validation = score(predictor, val, val_rows, config.metric_times, flow_config.num_samples, seed)
    state = net.state_dict()
    card = {
        'format': CARD_FORMAT,
        'model': str(ModelName.GAT_FLOW),
        'dt': train.dt,
        'network': dict(encoder_card['network']),
        'flow': flow_config.to_dict(),
        'num_samples': flow_config.num_samples,
        'seed': seed,
        'commit': code.commit,
        'training': asdict(config),
        'data': {
            'train_windows': len(train_rows), 'val_windows': len(val_rows),
            'train_agents': len(train_targets.residual), 'val_agents': len(val_targets.residual),
        },
        'parameters': trainable_parameters(net),
        'encoder_parameters': sum(parameter.numel() for parameter in net.encoder.parameters()),
        'log': {**log, 'precompute_s': precompute_s},
        'metrics': {'validation': validation.to_dict()},
        'training_time_s': time.monotonic() - start,
        'provenance': {
            **training_provenance(code, threads, seed, log, state),
            'encoder_weights_sha256': weights_sha256(encoder_state),
        },
    }
    return predictor, card


def save_flow(predictor: FlowPredictor, card: dict, directory: Path) -> None:
    """``directory/gat_flow.pt`` (the state dict, encoder included) and ``directory/gat_flow.json`` (the card)."""
    directory.mkdir(parents=True, exist_ok=True)
    stem = ModelName.GAT_FLOW.network
    torch.save(predictor.net.state_dict(), directory / f'{stem}.pt')
    (directory / f'{stem}.json').write_text(json.dumps(card, indent=1) + '\n')
