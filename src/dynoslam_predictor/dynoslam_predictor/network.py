"""The learned motion model (one class for the MLP and the GAT) and its batched autoregressive rollout."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

import torch
from torch import Tensor, nn

from dynoslam_predictor.features import (
    FeatureConfig,
    Frames,
    Pairs,
    SceneState,
    neighbour_features,
    own_features,
)

INITIAL_NOISE = 0.05  # [m/s] velocity noise std before the noise output is trained
MAX_LOG_NOISE = 0.0  # the noise std is at most 1 m/s per step: unbounded, sampled rollouts can diverge
NOISE_ROWS = slice(2, 4)  # rows of ``MotionNet.out`` giving the noise log std


@dataclass(frozen=True)
class NetConfig:
    """Architecture: ``attention`` False is the single-agent MLP, True the GAT."""

    attention: bool = True
    hidden: int = 32  # width of the history encoder
    pair_hidden: int = 16  # width of the neighbour embeddings (attention values)
    head_hidden: int = 64  # width of the head
    features: FeatureConfig = field(default_factory=FeatureConfig)

    def to_dict(self) -> dict:
        """JSON-able form (model card)."""
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict) -> NetConfig:
        """Inverse of ``to_dict``."""
        return cls(**{**data, 'features': FeatureConfig(**data['features'])})


def dense(layer: nn.Linear, x: Tensor) -> Tensor:
    """``layer`` applied to feature-major ``x`` (in, ...) -> (out, ...)."""
    flat = x.reshape(x.shape[0], -1)
    out = layer.weight @ flat if layer.bias is None else torch.addmm(layer.bias[:, None], layer.weight, flat)
    return out.view(-1, *x.shape[1:])


def mlp(layers: nn.Sequential, x: Tensor) -> Tensor:
    """Linear/ReLU ``layers`` applied to feature-major ``x``."""
    for layer in layers:
        x = torch.relu(x) if isinstance(layer, nn.ReLU) else dense(layer, x)
    return x


class MotionNet(nn.Module):
    """Next velocity of every agent from its ego-centric history and (GAT) attention over its neighbours.

    History encoder -> h. GAT: neighbour embeddings e_ij = ReLU(W f_ij + U h_i) (GATv2-style: the agent's
    state enters before the nonlinearity), scores w . e_ij, masked softmax over the neighbours within the
    radius, context c_i = sum_j a_ij e_ij. The head maps [h, c] to a hidden layer, from which one output gives
    the velocity change in the ego frame and another the log std (along, across) of the Monte-Carlo noise.
    """

    def __init__(self, config: NetConfig) -> None:
        super().__init__()
        self.config = config
        width, head_input = config.hidden, config.hidden
        self.history_encoder = nn.Sequential(
            nn.Linear(config.features.own_size, width), nn.ReLU(), nn.Linear(width, width), nn.ReLU()
        )
        if config.attention:
            pair = config.pair_hidden
            self.neighbour_encoder = nn.Linear(config.features.neighbour_size, pair, bias=False)
            self.query = nn.Linear(width, pair)
            self.score = nn.Linear(pair, 1, bias=False)
            head_input += pair
        self.head = nn.Sequential(nn.Linear(head_input, config.head_hidden), nn.ReLU())
        self.out = nn.Linear(config.head_hidden, 4)  # velocity change (2), then noise log std (2)
        nn.init.zeros_(self.out.weight)  # start as a constant-velocity model
        nn.init.zeros_(self.out.bias)
        nn.init.constant_(self.out.bias[NOISE_ROWS], math.log(INITIAL_NOISE))

    def context(self, state: SceneState, frames: Frames, pairs: Pairs, encoding: Tensor) -> Tensor:
        """Attention over the neighbours: (P, G, A)."""
        features, mask = neighbour_features(state, frames, pairs, self.config.features)
        embedding = dense(self.neighbour_encoder, features) + dense(self.query, encoding)[:, None]
        embedding = torch.relu(embedding)  # (P, J, G, A)
        score = torch.where(mask, dense(self.score, embedding)[0], -1e4)
        weight = torch.exp((score - score.amax(dim=0)).clamp_min(-50.0)) * mask
        weight = weight / weight.sum(dim=0).clamp_min(1e-12)
        return (embedding * weight).sum(dim=1)

    def embedding(self, state: SceneState, pairs: Pairs) -> tuple[Tensor, Frames]:
        """Every agent's embedding (head_hidden, G, A): the head's hidden layer on [h, c], from which the output
        layer reads the velocity change; and the ego frames it is expressed in. The flow-matching head
        (``flow.py``) is conditioned on it."""
        frames = Frames.of(state.velocities[-1], self.config.features.ego_frame)
        encoding = mlp(self.history_encoder, own_features(state, frames))
        if self.config.attention:
            encoding = torch.cat([encoding, self.context(state, frames, pairs, encoding)])
        return mlp(self.head, encoding), frames

    def forward(self, state: SceneState, pairs: Pairs, noise: Tensor | None = None) -> Tensor:
        """Next world velocity (2, G, A) of every agent; ``pairs`` is ``Pairs.of(state)``.

        ``noise`` (2, G, A) standard normal draws perturb the velocity change in the ego frame by the predicted
        std (along, across the heading).
        """
        hidden, frames = self.embedding(state, pairs)
        out = dense(self.out, hidden)
        change = out[:2]
        if noise is not None:
            change = change + torch.exp(out[NOISE_ROWS].clamp(max=MAX_LOG_NOISE)) * noise
        return state.velocities[-1] + frames.to_world(change[0], change[1])


def rollout(
    net: MotionNet, state: SceneState, horizon: int, dt: float, noise: Tensor | None = None, noise_scale: float = 1.0
) -> Tensor:
    """Positions (G, A, T, 2) of a ``horizon``-step autoregressive rollout, attention recomputed every step.

    ``noise`` (T, G, A, 2) standard normal draws turn it into Monte-Carlo rollouts: each step's velocity is
    perturbed in the ego frame by ``noise_scale * exp(log std) * noise``; None is the deterministic rollout.
    Padding agents (not present) are not perturbed.
    """
    pairs = Pairs.of(state)
    if noise is not None:
        noise = (noise * (noise_scale * state.present[..., None])).permute(0, 3, 1, 2).contiguous()
    positions = []
    for step in range(horizon):
        state = state.advanced(net(state, pairs, None if noise is None else noise[step]), dt)
        positions.append(state.positions)
    return torch.stack(positions, dim=-1).permute(1, 2, 3, 0)


def noise_with_silent_first(
    horizon: int, groups: int, copies: int, agents: int, generator: torch.Generator, correlation: float = 0.0
) -> Tensor:
    """Standard normal draws (T, groups * copies, A, 2) for ``state.repeated(copies)``; the first copy of every group
    gets none: it is the noise-free rollout the Monte-Carlo forecast is centred on.

    ``correlation`` rho in [0, 1] makes each copy's draws an AR(1) sequence over the steps, n_t = rho n_(t-1) +
    sqrt(1 - rho^2) e_t, every n_t still standard normal: 0 is independent steps (the draws as they were), 1 one
    draw held for the whole rollout (a persistent turn or change of pace, as Schöller's sampled-heading CVM).
    """
    if not 0.0 <= correlation <= 1.0:
        raise ValueError(f'noise correlation must be in [0, 1], got {correlation}')
    noise = torch.randn((horizon, groups, copies, agents, 2), generator=generator)
    if correlation > 0.0:
        innovation = math.sqrt(1.0 - correlation * correlation)
        for step in range(1, horizon):
            noise[step] = correlation * noise[step - 1] + innovation * noise[step]
    noise[:, :, 0] = 0.0
    return noise.flatten(1, 2)
