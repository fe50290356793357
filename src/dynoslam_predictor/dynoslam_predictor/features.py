"""Rollout state and input features of the learned models (torch, batched over groups of agents).

A group is one scene (training) or one Monte-Carlo sample (inference): G groups of A agents, neighbours are
looked up within a group only. The robot, when present, is one extra neighbour with a type flag. Features are
expressed in each agent's ego-centric frame: origin at its current position, x axis along its velocity.

Tensors are feature-major with the agents last, e.g. positions (2, G, A) and pair features (F, J, G, A) for the
J = A + 1 candidate neighbours: elementwise ops and reductions over neighbours then run over long contiguous
rows and every layer is one matrix product ``W @ x`` (small trailing dimensions make CPU kernels an order of
magnitude slower; the forecast latency goal depends on this layout).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor


@dataclass(frozen=True)
class FeatureConfig:
    """What the models see."""

    history: int = 5  # H: number of past velocities (H + 1 positions)
    radius: float = 5.0  # [m] neighbours within this distance enter the attention
    ego_frame: bool = True  # rotate everything by the agent's heading (False: world orientation)
    relative_neighbours: bool = True  # neighbour relative position and velocity (False: its velocity only)

    @property
    def own_size(self) -> int:
        """Length of an agent's own feature vector."""
        return 3 * self.history

    @property
    def neighbour_size(self) -> int:
        """Length of one neighbour's feature vector (the last two: robot flag, constant 1)."""
        return 7 if self.relative_neighbours else 4


@dataclass(frozen=True)
class SceneState:
    """G groups of A agents and an optional robot, world frame, at one instant of a rollout."""

    velocities: Tensor  # (H, 2, G, A) [m/s] oldest first, 0 where unknown
    valid: Tensor  # (H, G, A) float, 1 where the velocity is known
    positions: Tensor  # (2, G, A) [m] now
    present: Tensor  # (G, A) bool: the agent exists (predicted and seen by the others)
    robot_position: Tensor  # (2, G) [m]
    robot_velocity: Tensor  # (2, G) [m/s], constant during a rollout
    robot_present: Tensor  # (G,) bool

    def advanced(self, velocity: Tensor, dt: float) -> SceneState:
        """The state one step later: agents moved with ``velocity`` (2, G, A), the robot at constant velocity."""
        return SceneState(
            velocities=torch.cat([self.velocities[1:], velocity[None]]),
            valid=torch.cat([self.valid[1:], torch.ones_like(self.valid[:1])]),
            positions=torch.add(self.positions, velocity, alpha=dt),
            present=self.present,
            robot_position=torch.add(self.robot_position, self.robot_velocity, alpha=dt),
            robot_velocity=self.robot_velocity,
            robot_present=self.robot_present,
        )

    def groups(self, start: int, stop: int) -> SceneState:
        """Groups ``start`` to ``stop`` (exclusive) alone: a share of the Monte-Carlo copies for another thread."""
        return SceneState(
            velocities=self.velocities[:, :, start:stop],
            valid=self.valid[:, start:stop],
            positions=self.positions[:, start:stop],
            present=self.present[start:stop],
            robot_position=self.robot_position[:, start:stop],
            robot_velocity=self.robot_velocity[:, start:stop],
            robot_present=self.robot_present[start:stop],
        )

    def repeated(self, count: int) -> SceneState:
        """``count`` copies of every group (Monte-Carlo samples), group-major."""

        def repeat(tensor: Tensor, dim: int) -> Tensor:
            return tensor.repeat_interleave(count, dim=dim)

        return SceneState(
            velocities=repeat(self.velocities, 2),
            valid=repeat(self.valid, 1),
            positions=repeat(self.positions, 1),
            present=repeat(self.present, 0),
            robot_position=repeat(self.robot_position, 1),
            robot_velocity=repeat(self.robot_velocity, 1),
            robot_present=repeat(self.robot_present, 0),
        )


def state_from_positions(past: np.ndarray, robot_past: np.ndarray | None, dt: float) -> SceneState:
    """State from past positions (G, A, H + 1, 2), NaN where unknown, and robot positions (G, >= 2, 2) or None.

    An agent is present when its last two positions are known; the robot likewise.
    """
    positions = torch.as_tensor(past, dtype=torch.float32).permute(2, 3, 0, 1)  # (H + 1, 2, G, A)
    steps = torch.diff(positions, dim=0) / dt
    valid = torch.isfinite(steps).all(dim=1)
    present = valid[-1]
    if robot_past is None:
        robot_past = np.full((past.shape[0], 2, 2), np.nan)
    robot = torch.as_tensor(robot_past[:, -2:], dtype=torch.float32).permute(1, 2, 0)  # (2, 2, G)
    robot_velocity = (robot[1] - robot[0]) / dt
    robot_present = torch.isfinite(robot_velocity).all(dim=0)
    return SceneState(
        velocities=torch.where(valid[:, None], steps, 0.0).contiguous(),
        valid=valid.float(),
        positions=torch.where(present, positions[-1], 0.0).contiguous(),
        present=present,
        robot_position=torch.where(robot_present, robot[1], 0.0).contiguous(),
        robot_velocity=torch.where(robot_present, robot_velocity, 0.0).contiguous(),
        robot_present=robot_present,
    )


@dataclass(frozen=True)
class Pairs:
    """Constants of the neighbour lookup during one rollout (who exists does not change)."""

    mask: Tensor  # (J, G, A) bool: which other agents and robot (j = A) each agent can see, radius aside
    constant: Tensor  # (2, J, G, A): robot flag, 1 (the bias of the neighbour embedding)

    @classmethod
    def of(cls, state: SceneState) -> Pairs:
        """The pairs of ``state``'s groups."""
        groups, agents = state.present.shape
        present = torch.cat([state.present, state.robot_present[:, None]], dim=1).T  # (J, G)
        not_self = ~torch.eye(agents + 1, agents, dtype=torch.bool)[:, None]
        mask = present[:, :, None] & state.present[None] & not_self
        constant = torch.ones(2, agents + 1, groups, agents)
        constant[0, :-1] = 0.0
        return cls(mask, constant)


@dataclass(frozen=True)
class Frames:
    """Each agent's ego frame: cos and sin (G, A) of its heading."""

    cos: Tensor
    sin: Tensor

    @classmethod
    def of(cls, velocity: Tensor, ego_frame: bool) -> Frames:
        """Frames along ``velocity`` (2, G, A), without gradient (world orientation when still or not ego)."""
        if not ego_frame:
            return cls(torch.ones(()), torch.zeros(()))
        angle = torch.atan2(velocity[1].detach(), velocity[0].detach())
        return cls(torch.cos(angle), torch.sin(angle))

    def to_ego(self, x: Tensor, y: Tensor) -> tuple[Tensor, Tensor]:
        """World components broadcastable against (G, A) (trailing dims after A need a reshaped frame)."""
        return self.cos * x + self.sin * y, self.cos * y - self.sin * x

    def to_world(self, x: Tensor, y: Tensor) -> Tensor:
        """Ego components (G, A) of every agent's vector as a world vector (2, G, A)."""
        return torch.stack([self.cos * x - self.sin * y, self.sin * x + self.cos * y])


def own_features(state: SceneState, frames: Frames) -> Tensor:
    """(3H, G, A): the agent's past velocities in its frame (x then y), then their validity flags."""
    x, y = frames.to_ego(state.velocities[:, 0], state.velocities[:, 1])
    return torch.cat([x, y, state.valid])


def neighbour_features(state: SceneState, frames: Frames, pairs: Pairs, config: FeatureConfig) -> tuple[Tensor, Tensor]:
    """Features (F, J, G, A) of every other agent and the robot (j = A) seen from each agent, and the mask.

    Relative: position and velocity relative to the agent in its frame (x, x, y, y), distance; otherwise the
    neighbour's velocity in the agent's frame (the reference's choice, no geometry). Then the robot flag and 1.
    The mask is ``pairs.mask`` without the neighbours beyond the radius.
    """
    own = torch.cat([state.positions, state.velocities[-1]])  # (4, G, A): x, y, vx, vy
    robot = torch.cat([state.robot_position, state.robot_velocity])[..., None]
    others = torch.cat([own, robot], dim=2).transpose(1, 2)[..., None]  # (4, J, G, 1)
    relative = others - own[:, None]  # (4, J, G, A)
    distance = (relative[0].square() + relative[1].square()).clamp_min(1e-12).sqrt()  # finite gradient at 0
    if config.relative_neighbours:
        x, y = frames.to_ego(relative[0::2], relative[1::2])
        features = torch.cat([x, y, distance[None], pairs.constant])
    else:
        x, y = frames.to_ego(others[2], others[3])
        features = torch.cat([x[None], y[None], pairs.constant])  # (x, y) broadcast to (J, G, A)
    return features, pairs.mask & (distance < config.radius)
