"""``MotionNet``'s autoregressive rollout for inference, in numpy (ROS-free): the node's forecast path.

The same arithmetic as :func:`dynoslam_predictor.network.rollout` (features, attention, head, state update;
the layout of :mod:`dynoslam_predictor.features`), with the weights copied out of the module once. Why:
a forecast is ~20 steps x ~150 small tensor operations, and at these sizes the per-operation overhead is what
costs, not the arithmetic: torch's dispatch costs several microseconds per operation where numpy's costs one
or two. Training keeps the torch model (gradients); tests check that both rollouts agree.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor, nn

from dynoslam_predictor.features import Pairs, SceneState
from dynoslam_predictor.network import MAX_LOG_NOISE, NOISE_ROWS, MotionNet

Layer = tuple[np.ndarray, np.ndarray | None]  # weight (out, in), bias (out,) or None


def _layer(linear: nn.Linear, dtype: type) -> Layer:
    weight = linear.weight.detach().cpu().numpy().astype(dtype)
    bias = None if linear.bias is None else linear.bias.detach().cpu().numpy().astype(dtype)
    return weight, bias


def _dense(layer: Layer, x: np.ndarray) -> np.ndarray:
    """``layer`` applied to feature-major ``x`` (in, ...) -> (out, ...)."""
    weight, bias = layer
    out = weight @ x.reshape(x.shape[0], -1)
    if bias is not None:
        out += bias[:, None]
    return out.reshape(-1, *x.shape[1:])


def _relu(x: np.ndarray) -> np.ndarray:
    return np.maximum(x, 0.0, out=x)


class NumpyRollout:
    """Inference-only rollout of a trained ``MotionNet`` (weights frozen at construction)."""

    def __init__(self, net: MotionNet, dtype: type = np.float32) -> None:
        self.config = net.config
        self.dtype = dtype
        encoder = [m for m in net.history_encoder if isinstance(m, nn.Linear)]
        self.encoder = [_layer(m, dtype) for m in encoder]
        self.attention = net.config.attention
        if self.attention:
            self.neighbour = _layer(net.neighbour_encoder, dtype)
            self.query = _layer(net.query, dtype)
            self.score = _layer(net.score, dtype)
        self.head = [_layer(m, dtype) for m in net.head if isinstance(m, nn.Linear)]
        self.out = _layer(net.out, dtype)

    def state(self, past: np.ndarray, robot_past: np.ndarray | None, dt: float) -> dict[str, np.ndarray]:
        """As :func:`features.state_from_positions`: past (G, A, H + 1, 2) NaN where unknown, robot (G, >= 2, 2)."""
        positions = np.transpose(np.asarray(past, dtype=self.dtype), (2, 3, 0, 1))  # (H + 1, 2, G, A)
        steps = np.diff(positions, axis=0) / dt
        valid = np.isfinite(steps).all(axis=1)  # (H, G, A)
        present = valid[-1]
        if robot_past is None:
            robot_past = np.full((past.shape[0], 2, 2), np.nan)
        robot = np.transpose(np.asarray(robot_past[:, -2:], dtype=self.dtype), (1, 2, 0))  # (2, 2, G)
        robot_velocity = (robot[1] - robot[0]) / dt
        robot_present = np.isfinite(robot_velocity).all(axis=0)
        return {
            'velocities': np.where(valid[:, None], steps, 0.0).astype(self.dtype),
            'valid': valid.astype(self.dtype),
            'positions': np.where(present, positions[-1], 0.0).astype(self.dtype),
            'present': present,
            'robot_position': np.where(robot_present, robot[1], 0.0).astype(self.dtype),
            'robot_velocity': np.where(robot_present, robot_velocity, 0.0).astype(self.dtype),
            'robot_present': robot_present,
        }

    def __call__(
        self, state: dict[str, np.ndarray], horizon: int, dt: float, noise: np.ndarray | None = None,
        noise_scale: float = 1.0,
    ) -> np.ndarray:
        """Positions (G, A, T, 2); ``noise`` (T, G, A, 2) standard normal draws, None: noise-free."""
        velocities, valid = state['velocities'], state['valid']
        positions, present = state['positions'], state['present']
        robot_position, robot_velocity = state['robot_position'], state['robot_velocity']
        groups, agents = present.shape
        features = self.config.features
        # constants of the rollout: who sees whom (j = A is the robot), robot flag and the embedding's 1
        seen = np.concatenate([present, state['robot_present'][:, None]], axis=1).T  # (J, G)
        not_self = ~np.eye(agents + 1, agents, dtype=bool)[:, None]
        pair_mask = seen[:, :, None] & present[None] & not_self  # (J, G, A)
        constant = np.ones((2, agents + 1, groups, agents), dtype=self.dtype)
        constant[0, :-1] = 0.0
        if noise is not None:
            scaled = np.asarray(noise, dtype=self.dtype) * (noise_scale * present[..., None])
            noise = np.ascontiguousarray(np.transpose(scaled, (0, 3, 1, 2)))  # (T, 2, G, A)
        history = np.array(velocities)  # (H, 2, G, A), rolled in place
        valid = np.array(valid)
        positions = np.array(positions)
        robot_position = np.array(robot_position)
        out_positions = np.empty((horizon, 2, groups, agents), dtype=self.dtype)
        for step in range(horizon):
            last = history[-1]
            if features.ego_frame:
                angle = np.arctan2(last[1], last[0])
                cos, sin = np.cos(angle), np.sin(angle)
            else:
                cos, sin = np.ones((groups, agents), self.dtype), np.zeros((groups, agents), self.dtype)
            vx, vy = history[:, 0], history[:, 1]
            own = np.concatenate([cos * vx + sin * vy, cos * vy - sin * vx, valid])
            encoding = own
            for layer in self.encoder:
                encoding = _relu(_dense(layer, encoding))
            if self.attention:
                context = self._context(
                    positions, last, robot_position, robot_velocity, cos, sin, pair_mask, constant, encoding
                )
                encoding = np.concatenate([encoding, context])
            hidden = encoding
            for layer in self.head:
                hidden = _relu(_dense(layer, hidden))
            out = _dense(self.out, hidden)
            change_x, change_y = out[0], out[1]
            if noise is not None:
                std = np.exp(np.minimum(out[NOISE_ROWS], MAX_LOG_NOISE))
                change_x, change_y = change_x + std[0] * noise[step, 0], change_y + std[1] * noise[step, 1]
            velocity = last + np.stack([cos * change_x - sin * change_y, sin * change_x + cos * change_y])
            history[:-1] = history[1:]
            history[-1] = velocity
            valid[:-1] = valid[1:]
            valid[-1] = 1.0
            positions += dt * velocity
            robot_position += dt * robot_velocity
            out_positions[step] = positions
        return np.transpose(out_positions, (2, 3, 0, 1))

    def _context(
        self, positions: np.ndarray, velocity: np.ndarray, robot_position: np.ndarray, robot_velocity: np.ndarray,
        cos: np.ndarray, sin: np.ndarray, pair_mask: np.ndarray, constant: np.ndarray, encoding: np.ndarray,
    ) -> np.ndarray:
        """Attention over the neighbours (P, G, A), as ``MotionNet.context``."""
        features = self.config.features
        own = np.concatenate([positions, velocity])  # (4, G, A)
        robot = np.concatenate([robot_position, robot_velocity])[..., None]  # (4, G, 1)
        others = np.swapaxes(np.concatenate([own, robot], axis=2), 1, 2)[..., None]  # (4, J, G, 1)
        relative = others - own[:, None]  # (4, J, G, A)
        distance = np.sqrt(np.maximum(relative[0] ** 2 + relative[1] ** 2, 1e-12))
        if features.relative_neighbours:
            x, y = relative[0::2], relative[1::2]
            pair = np.concatenate([cos * x + sin * y, cos * y - sin * x, distance[None], constant])
        else:
            x, y = others[2], others[3]
            ego_x = np.broadcast_to(cos * x + sin * y, distance.shape)
            ego_y = np.broadcast_to(cos * y - sin * x, distance.shape)
            pair = np.concatenate([ego_x[None], ego_y[None], constant])
        mask = pair_mask & (distance < features.radius)
        embedding = _relu(_dense(self.neighbour, pair) + _dense(self.query, encoding)[:, None])  # (P, J, G, A)
        score = np.where(mask, _dense(self.score, embedding)[0], -1e4)
        weight = np.exp(np.maximum(score - score.max(axis=0), -50.0)) * mask
        weight /= np.maximum(weight.sum(axis=0), 1e-12)
        return np.einsum('pjga,jga->pga', embedding, weight)


class TorchRollout:
    """Inference-only torch rollout of a ``MotionNet``: bitwise :func:`network.rollout`, in fewer operations.

    Why: the default forecast (33 scene copies: the noise-free one and 32 samples, 15 pedestrians, 20 steps)
    is bound by per-operation overhead, not arithmetic: ``network.rollout`` dispatches ~200 torch operations
    and views per step (features, frames, cats, fresh tensors), of which only a handful touch the (P, J, G, A)
    pair tensor. Here a step is ~50 operations and ~12 views on buffers and views made once per forecast:

    * the trajectory is one buffer (H + T, 4, G, A) of positions and velocities: the history window is a view
      (no per-step ``cat``) and each step writes its row in place;
    * cos and sin go once per step into [cos, -sin, sin, cos]: one ``mul, mul, add`` turns a whole stack of
      x and y components into the ego frame (the own history; the relative pairs) and one back to the world;
    * the pair features' constant rows (robot flag, 1) are written once; the attention works in place.

    Only exact float operations are regrouped (products, a negation, sums of two terms); every transcendental
    (atan2, cos, sin, exp), matrix product and reduction runs on the same shapes and memory layouts as in
    ``network.rollout``, so the positions are bitwise the same (test_inference.py checks it on the shipped
    weights). Measured (15 pedestrians, 33 copies, 20 steps, one thread): see ``models.LearnedPredictor``.
    """

    def __init__(self, net: MotionNet) -> None:
        self.config = net.config

        def layers(sequence: nn.Sequential) -> list[tuple[Tensor, Tensor]]:
            return [(m.weight.detach(), m.bias.detach()[:, None]) for m in sequence if isinstance(m, nn.Linear)]

        self.encoder = layers(net.history_encoder)
        self.head = [*layers(net.head), (net.out.weight.detach(), net.out.bias.detach()[:, None])]
        if net.config.attention:
            self.neighbour = net.neighbour_encoder.weight.detach()
            self.query = (net.query.weight.detach(), net.query.bias.detach()[:, None])
            self.score = net.score.weight.detach()

    def __call__(
        self, state: SceneState, horizon: int, dt: float, noise: Tensor | None = None, noise_scale: float = 1.0
    ) -> Tensor:
        """As ``network.rollout(net, state, horizon, dt, noise, noise_scale)``: positions (G, A, T, 2)."""
        history = state.velocities.shape[0]
        groups, agents = state.present.shape
        cells = groups * agents
        if noise is not None:
            noise = (noise * (noise_scale * state.present[..., None])).permute(0, 3, 1, 2).contiguous()
        track = torch.empty(history + horizon, 4, groups, agents)  # x, y, vx, vy; row history - 1 is now
        track[:history, 2:] = state.velocities
        track[history - 1, :2] = state.positions
        track_position, track_velocity = track[:, :2], track[:, 2:]
        track_x, track_y = track[:, 2], track[:, 3]
        valid = torch.ones(history + horizon, groups, agents)
        valid[:history] = state.valid
        frames = torch.empty(4, groups, agents)  # cos, -sin, sin, cos of every agent's heading
        cos, minus_sin, sin, cos_again = frames
        ego_frame = self.config.features.ego_frame
        if not ego_frame:  # world orientation: cos 1, sin 0 (and -sin -0, as -(0 x) is)
            frames.copy_(torch.tensor([1.0, -0.0, 0.0, 1.0])[:, None, None])
        angle = torch.empty(groups, agents)
        own = torch.empty(3 * history, groups, agents)  # the encoder's input: ego x, y of the history, valid
        own_xy, own_valid, own_flat = own[: 2 * history].view(2, history, groups, agents), own[2 * history :], own.view(
            3 * history, cells
        )
        rotated = torch.empty(2, 2, history, groups, agents)
        to_ego = (frames[0:2, None], frames[2:4, None], rotated[0], rotated[1])  # [cos, -sin], [sin, cos]
        widths = [w.shape[0] for w, _ in self.encoder]
        pair_width = self.neighbour.shape[0] if self.config.attention else 0
        encoding = torch.empty(widths[-1] + pair_width, cells)
        encoder = [(w, b, t) for (w, b), t in zip(self.encoder, [*(torch.empty(n, cells) for n in widths[:-1]),
                                                                    encoding[: widths[-1]]], strict=True)]
        head = [(w, b, torch.empty(w.shape[0], cells)) for w, b in self.head]
        out = head[-1][2].view(-1, groups, agents)
        change, noise_log_std = out[:2], out[NOISE_ROWS]
        noisy = torch.empty(2, groups, agents)
        world = torch.empty(2, 2, groups, agents)
        to_world = (frames[0::2], frames[1::2], world[0], world[1])  # [cos, sin], [-sin, cos]
        robot = torch.cat([state.robot_position, state.robot_velocity])  # (4, G)
        robot_position, robot_velocity = robot[:2], robot[2:]
        attention = _Attention(self, state, track, robot, frames, encoding, widths[-1]) if pair_width else None
        for step in range(horizon):
            now = history - 1 + step
            last = track_velocity[now]
            if ego_frame:
                torch.atan2(track_y[now], track_x[now], out=angle)
                torch.cos(angle, out=cos)
                torch.sin(angle, out=sin)
                torch.neg(sin, out=minus_sin)
                cos_again.copy_(cos)
            torch.mul(track_x[step : now + 1], to_ego[0], out=to_ego[2])  # cos vx, -sin vx
            torch.mul(track_y[step : now + 1], to_ego[1], out=to_ego[3])  # sin vy, cos vy
            torch.add(to_ego[2], to_ego[3], out=own_xy)  # ego x, ego y
            if step <= history:  # afterwards the window is all valid, and so is the buffer
                own_valid.copy_(valid[step : now + 1])
            x = own_flat
            for weight, bias, target in encoder:
                x = torch.addmm(bias, weight, x, out=target).relu_()
            if attention is not None:
                attention(now)
            x = encoding
            for weight, bias, target in head[:-1]:
                x = torch.addmm(bias, weight, x, out=target).relu_()
            weight, bias, target = head[-1]
            torch.addmm(bias, weight, x, out=target)
            step_change = change
            if noise is not None:
                torch.clamp(noise_log_std, max=MAX_LOG_NOISE, out=noisy).exp_().mul_(noise[step])
                step_change = noisy.add_(change)
            torch.mul(step_change[0], to_world[0], out=to_world[2])  # cx cos, cx sin
            torch.mul(step_change[1], to_world[1], out=to_world[3])  # -cy sin, cy cos
            torch.add(to_world[2], to_world[3], out=to_world[2])
            velocity = torch.add(last, to_world[2], out=track_velocity[now + 1])
            torch.add(track_position[now], velocity, alpha=dt, out=track_position[now + 1])
            torch.add(robot_position, robot_velocity, alpha=dt, out=robot_position)
        return track_position[history:].permute(2, 3, 0, 1)


class _Attention:
    """``MotionNet.context`` for one :class:`TorchRollout` call: its buffers and views, then one call per step."""

    def __init__(
        self, engine: TorchRollout, state: SceneState, track: Tensor, robot: Tensor, frames: Tensor,
        encoding: Tensor, hidden: int,
    ) -> None:
        features = engine.config.features
        self.radius = features.radius
        self.neighbour, self.score_weight = engine.neighbour, engine.score
        self.query_weight, self.query_bias = engine.query
        groups, agents = state.present.shape
        shape = (agents + 1, groups, agents)
        pairs = Pairs.of(state)
        self.static_mask = pairs.mask.contiguous()
        self.encoding, self.context = encoding[:hidden], encoding[hidden:].view(-1, groups, agents)
        # the neighbours (agents as j, then the robot) and the agents, broadcast to (4, J, G, A)
        self.agents_as_neighbours = track.permute(0, 1, 3, 2)[..., None]  # [now]: (4, A, G, 1)
        self.agents_as_centres = track[:, :, None]  # [now]: (4, 1, G, A)
        self.robot = robot[:, None, :, None]  # (4, 1, G, 1)
        relative = torch.empty(4, *shape)  # x, y, vx, vy of every neighbour minus the agent's
        self.relative_agents, self.relative_robot = relative[:, :agents], relative[:, agents:]
        self.squares = torch.empty(2, *shape)
        self.relative_xy = relative[:2]
        self.distance = torch.empty(shape)  # squared, then the distance (relative: in the pair features)
        self.pair = torch.empty(features.neighbour_size, *shape)  # as neighbour_features
        self.pair[-2:] = pairs.constant
        self.pair_flat = self.pair.view(self.pair.shape[0], -1)
        if features.relative_neighbours:
            rotated = torch.empty(2, 2, 2, *shape)
            self.distance_out = self.pair[4]
            sources = (relative[0::2], relative[1::2], frames[0:2, None, None], frames[2:4, None, None])
            self.others = None
            target = self.pair[:4].view(2, 2, *shape)
        else:  # the neighbours' velocities, not relative ones
            rotated = torch.empty(2, 2, *shape)
            self.distance_out = self.distance
            self.others = torch.empty(2, *shape[:2], 1)
            self.others[:, agents:] = robot[2:, None, :, None]
            self.others_agents = self.others[:, :agents]
            self.velocities_as_neighbours = track[:, 2:].permute(0, 1, 3, 2)[..., None]
            sources = (self.others[0], self.others[1], frames[0:2, None], frames[2:4, None])
            target = self.pair[:2].view(2, *shape)
        self.rotation = (*sources, rotated[0], rotated[1], target)
        self.radius = torch.tensor(features.radius)  # a float32 scalar: no conversion per step
        self.embedding = torch.empty(self.neighbour.shape[0], *shape)
        self.embedding_flat = self.embedding.view(self.embedding.shape[0], -1)
        self.query = torch.empty(self.neighbour.shape[0], groups, agents)
        self.query_flat, self.query_pairs = self.query.view(self.query.shape[0], -1), self.query[:, None]
        self.score = torch.empty(shape)
        self.score_flat = self.score.view(1, -1)
        self.masked = torch.tensor(-1e4)  # the score of a pair outside the mask (MotionNet.context)
        self.zero = torch.tensor(0.0)
        # MotionNet.context's mask and weights have the mask's memory layout ((G, J, A)), which decides the
        # order of its sum over the neighbours and which elements exp computes in vector lanes: so exp and
        # that sum run in this layout too, everything else in the contiguous one (mixed layouts are slow)
        self.mask = torch.empty(shape, dtype=torch.bool)
        self.mask_strided = torch.empty_like(pairs.mask)
        self.weight = torch.empty(shape)
        self.weight_strided = torch.empty_like(pairs.mask, dtype=torch.float32)
        self.top = torch.empty(groups, agents)
        self.total = torch.empty(groups, agents)

    def __call__(self, now: int) -> None:
        """The context of step ``now`` (a row of the track) into the encoding's last rows."""
        centres = self.agents_as_centres[now]
        torch.sub(self.agents_as_neighbours[now], centres, out=self.relative_agents)
        torch.sub(self.robot, centres, out=self.relative_robot)
        torch.mul(self.relative_xy, self.relative_xy, out=self.squares)
        torch.add(self.squares[0], self.squares[1], out=self.distance).clamp_min_(1e-12)
        distance = torch.sqrt(self.distance, out=self.distance_out)
        if self.others is not None:
            self.others_agents.copy_(self.velocities_as_neighbours[now])
        source_x, source_y, ego_x, ego_y, rotated_x, rotated_y, target = self.rotation
        torch.mul(source_x, ego_x, out=rotated_x)
        torch.mul(source_y, ego_y, out=rotated_y)
        torch.add(rotated_x, rotated_y, out=target)
        mask = torch.lt(distance, self.radius, out=self.mask).bitwise_and_(self.static_mask)
        torch.mm(self.neighbour, self.pair_flat, out=self.embedding_flat)
        torch.addmm(self.query_bias, self.query_weight, self.encoding, out=self.query_flat)
        embedding = self.embedding.add_(self.query_pairs).relu_()
        torch.mm(self.score_weight, self.embedding_flat, out=self.score_flat)
        score = torch.where(mask, self.score, self.masked, out=self.weight)
        score.sub_(torch.amax(score, dim=0, out=self.top)).clamp_min_(-50.0)
        weight = self.weight_strided.copy_(score).exp_()
        weight = torch.where(self.mask_strided.copy_(mask), weight, self.zero, out=weight)  # * mask, as >= 0
        weight.div_(torch.sum(weight, dim=0, out=self.total).clamp_min_(1e-12))
        torch.sum(embedding.mul_(self.weight.copy_(weight)), dim=1, out=self.context)
