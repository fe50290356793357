"""``MotionNet``'s autoregressive rollout for inference (ROS-free): in numpy (the deterministic forecast) and
in lean torch (the Monte-Carlo forecasts, :class:`TorchRollout`).

:class:`NumpyRollout` does the arithmetic of :func:`dynoslam_predictor.network.rollout` (features, attention,
head, state update; the layout of :mod:`dynoslam_predictor.features`), with the weights copied out of the
module once. Why: a forecast is ~20 steps x ~150 small tensor operations, and at these sizes the per-operation
overhead is what costs, not the arithmetic: torch's dispatch from Python costs several microseconds per
operation where numpy's costs one or two. :class:`TorchRollout` removes that overhead in torch instead (fewer
operations on buffers made once, run as TorchScript) and keeps torch's kernels, so it is bitwise
``network.rollout``. Training keeps the torch model (gradients); tests check that the rollouts agree.
"""

from __future__ import annotations

import itertools
import warnings
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import torch
from torch import Tensor, nn

from dynoslam_predictor.features import SceneState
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
    is bound by per-operation overhead more than by arithmetic: ``network.rollout`` dispatches ~200 torch
    operations and views per step from Python (features, frames, cats, fresh tensors), of which a handful
    touch the (P, J, G, A) pair tensor. :func:`lean_rollout` does a step in ~55 operations on buffers made once
    per forecast, and runs as TorchScript, whose interpreter dispatches an operation in ~1 us instead of
    Python's ~2.5 us (no fusion, no other arithmetic: the same ATen kernels). Measured on the 2-core machine,
    one thread, load average ~3.2 (medians of the rollout alone): 1 pedestrian x 1 copy: ``network.rollout``
    9.1 ms, the same steps in eager Python 4.1 ms, as TorchScript 2.1 ms; 15 pedestrians x 33 copies: 19.5,
    10.7 and 8.1 ms.

    If TorchScript is unavailable (it is deprecated in favour of ``torch.compile``, which would compile C++ at
    start-up), the same function runs in Python, with the same result (``scripted`` tells which).
    """

    def __init__(self, net: MotionNet, workers: int = 1) -> None:
        if workers < 1:
            raise ValueError(f'workers must be >= 1, got {workers}')
        self.config = net.config
        self.workers = workers  # threads the scene copies are shared among (parallel_chunks)
        self._pool = ThreadPoolExecutor(workers - 1, thread_name_prefix='rollout') if workers > 1 else None

        def layers(modules: list[nn.Module]) -> list[tuple[Tensor, Tensor]]:
            return [(m.weight.detach(), m.bias.detach()[:, None]) for m in modules if isinstance(m, nn.Linear)]

        self.encoder = layers(list(net.history_encoder))
        self.head = layers([*net.head, net.out])
        self.attention: list[Tensor] = []  # neighbour encoder, query weight and bias, score weight
        if net.config.attention:
            self.attention = [
                net.neighbour_encoder.weight.detach(), *layers([net.query])[0], net.score.weight.detach()
            ]
        self.function, self.scripted = _lean_function()

    def __call__(
        self, state: SceneState, horizon: int, dt: float, noise: Tensor | None = None, noise_scale: float = 1.0
    ) -> Tensor:
        """As ``network.rollout(net, state, horizon, dt, noise, noise_scale)``: positions (G, A, T, 2).

        With ``workers`` > 1 the groups (scene copies) are shared among that many threads (``parallel_chunks``),
        each a rollout of its own share: the same arithmetic per group, but a matrix product over fewer columns
        may round differently, so the result equals ``network.rollout`` to float32 rounding, not bitwise.
        """
        chunks = parallel_chunks(state.present.shape[0], self.workers)
        if len(chunks) == 1 or self._pool is None:
            return self._rollout(state, horizon, dt, noise, noise_scale)
        shares = [
            (state.groups(start, stop), None if noise is None else noise[:, start:stop]) for start, stop in chunks
        ]
        futures = [
            self._pool.submit(self._rollout_in_inference_mode, share, horizon, dt, share_noise, noise_scale)
            for share, share_noise in shares[1:]
        ]
        first = self._rollout(shares[0][0], horizon, dt, shares[0][1], noise_scale)
        return torch.cat([first, *(future.result() for future in futures)])

    def _rollout_in_inference_mode(
        self, state: SceneState, horizon: int, dt: float, noise: Tensor | None, noise_scale: float
    ) -> Tensor:
        with torch.inference_mode():  # thread-local: a pool thread does not inherit the caller's
            return self._rollout(state, horizon, dt, noise, noise_scale)

    def _rollout(self, state: SceneState, horizon: int, dt: float, noise: Tensor | None, noise_scale: float) -> Tensor:
        features = self.config.features
        with torch.jit.optimized_execution(False):  # the graph as written: no profiling runs, no specialising
            return self.function(
                self.encoder, self.head, self.attention, state.velocities, state.valid, state.positions,
                state.present, state.robot_position, state.robot_velocity, state.robot_present, horizon, dt, noise,
                noise_scale, features.ego_frame, features.relative_neighbours, features.radius, MAX_LOG_NOISE,
                NOISE_ROWS.start,
            )


MIN_GROUPS_PER_WORKER = 8  # a thread's share of the copies: below, handing it over costs more than it saves


def parallel_chunks(groups: int, workers: int) -> list[tuple[int, int]]:
    """Contiguous (start, stop) shares of ``groups`` scene copies for at most ``workers`` threads.

    Why threads help here although a second *intra-op* thread does not (docs/benchmarks/predictor.md): the
    forecast is ~1100 small operations, each too small to split, so an intra-op thread mostly waits; a whole
    rollout per thread is coarse work, and TorchScript's interpreter runs it without the GIL. Measured on the
    2-core machine at load average 0.5 (shipped GAT, 15 pedestrians, 20 steps, medians of the rollout alone):
    33 copies 8.8 ms on one thread, 7.1 ms as 16 + 17 on two; one copy costs ~3.0 ms (per-operation overhead)
    and each further one ~0.18 ms, so a share under ``MIN_GROUPS_PER_WORKER`` copies gains less than the
    hand-over (~1 ms) costs. Only on a machine with a core to spare: with the node graph running beside it the
    second share waits for a core and two threads are slower (``dynoslam bench predictor --with-graph``), so the
    node's ``forecast_workers`` is 1 by default.
    """
    count = max(1, min(workers, groups // MIN_GROUPS_PER_WORKER))
    bounds = [round(i * groups / count) for i in range(count + 1)]
    return list(itertools.pairwise(bounds))


_SCRIPTED: list = []  # the TorchScript form of lean_rollout, compiled once per process


def _lean_function() -> tuple[Callable[..., Tensor], bool]:
    """``lean_rollout`` as TorchScript, or itself (and False) where TorchScript cannot compile it."""
    if not _SCRIPTED:
        try:
            with warnings.catch_warnings():
                warnings.simplefilter('ignore', FutureWarning)  # "torch.jit.script is deprecated"
                _SCRIPTED.append((torch.jit.script(lean_rollout), True))
        except Exception:  # any failure to compile leaves the Python function: the same arithmetic
            _SCRIPTED.append((lean_rollout, False))
    return _SCRIPTED[0]


def lean_rollout(
    encoder: list[tuple[Tensor, Tensor]], head: list[tuple[Tensor, Tensor]], attention: list[Tensor],
    velocities: Tensor, valid_history: Tensor, positions: Tensor, present: Tensor, robot_position: Tensor,
    robot_velocity: Tensor, robot_present: Tensor, horizon: int, dt: float, noise: Tensor | None,
    noise_scale: float, ego_frame: bool, relative_neighbours: bool, radius: float, max_log_noise: float,
    noise_row: int,
) -> Tensor:
    """``network.rollout`` of a ``SceneState``'s fields with the layers' (weight, bias[:, None]) (TorchScript).

    What makes it fewer operations, all on buffers made before the first step:

    * the trajectory is one buffer (H + T, 4, G, A) of positions and velocities: the history window is a view
      (no per-step ``cat``) and each step writes its row in place;
    * cos and sin go once per step into [cos, -sin, sin, cos]: one ``mul, mul, add`` turns a whole stack of
      x and y components into the ego frame (the own history; the relative pairs) and one back to the world;
    * the pair features' constant rows (robot flag, 1) are written once; masks are 0/1 floats (their kernels
      are vectorised, ``where``'s and bool ones are not); the attention works in place.

    Why bitwise the same: only exact float operations are regrouped (products, a negation, sums of two terms,
    products with 0/1 masks); every transcendental (atan2, cos, sin, exp), matrix product and reduction runs on
    the same shapes and memory layouts as in ``network.rollout`` (the softmax's exp and its sum over the
    neighbours in the mask's layout, (G, J, A) in memory: it decides the order of the sum and which elements
    exp computes in vector lanes). test_inference.py checks it on the shipped weights.
    """
    history = velocities.shape[0]
    groups, agents = present.shape[0], present.shape[1]
    cells = groups * agents
    step_noise = torch.empty(0)
    if noise is not None:
        step_noise = (noise * (noise_scale * present[..., None])).permute(0, 3, 1, 2).contiguous()
    track = torch.empty(history + horizon, 4, groups, agents)  # x, y, vx, vy; row history - 1 is now
    track[:history, 2:] = velocities
    track[history - 1, :2] = positions
    track_position, track_velocity, track_x, track_y = track[:, :2], track[:, 2:], track[:, 2], track[:, 3]
    valid = torch.ones(history + horizon, groups, agents)
    valid[:history] = valid_history
    frames = torch.empty(4, groups, agents)  # cos, -sin, sin, cos of every agent's heading
    cos, minus_sin, sin, cos_again = frames[0], frames[1], frames[2], frames[3]
    if not ego_frame:  # world orientation: cos 1, sin 0 (and -sin -0, as -(0 x) is)
        frames.copy_(torch.tensor([1.0, -0.0, 0.0, 1.0])[:, None, None])
    angle = torch.empty(groups, agents)
    own = torch.empty(3 * history, groups, agents)  # the encoder's input: ego x, y of the history, validity
    own_xy, own_valid = own[: 2 * history].view(2, history, groups, agents), own[2 * history :]
    own_rotated = torch.empty(2, 2, history, groups, agents)
    hidden = encoder[-1][0].shape[0]
    width = attention[0].shape[0] if len(attention) > 0 else 0
    encoding = torch.empty(hidden + width, cells)  # the encoder's output, then the context
    encoder_out = [torch.empty(layer[0].shape[0], cells) for layer in encoder[:-1]] + [encoding[:hidden]]
    head_out = [torch.empty(layer[0].shape[0], cells) for layer in head]
    out = head_out[-1].view(-1, groups, agents)
    change, noise_log_std = out[:2], out[noise_row : noise_row + 2]
    noisy = torch.empty(2, groups, agents)
    world = torch.empty(2, 2, groups, agents)
    robot = torch.cat([robot_position, robot_velocity])  # (4, G)
    robot_now, robot_step = robot[:2], robot[2:]
    # the attention's buffers (J = A + 1 neighbours, the robot last)
    neighbours = agents + 1
    pairs = [neighbours, groups, agents]
    seen = torch.cat([present, robot_present[:, None]], dim=1).T  # as Pairs.of: its layout is the reference's
    not_self = ~torch.eye(agents + 1, agents, dtype=torch.bool)[:, None]
    layout = seen[:, :, None] & present[None] & not_self
    static_mask = layout.float().contiguous()
    relative = torch.empty(4, neighbours, groups, agents)  # x, y, vx, vy of every neighbour minus the agent's
    relative_agents, relative_robot = relative[:, :agents], relative[:, agents:]
    agents_as_neighbours, agents_as_centres = track.permute(0, 1, 3, 2)[..., None], track[:, :, None]
    robot_as_neighbour = robot[:, None, :, None]
    squares = torch.empty(2, neighbours, groups, agents)
    distance = torch.empty(pairs)  # squared, then (not relative) the distance
    pair = torch.empty(7 if relative_neighbours else 4, neighbours, groups, agents)  # as neighbour_features
    pair[-2:] = 1.0
    pair[-2, :-1] = 0.0  # the robot flag
    pair_flat = pair.view(pair.shape[0], -1)
    others = torch.empty(2, agents + 1, groups, 1)  # not relative: the neighbours' own velocities
    others[:, agents:] = robot[2:, None, :, None]
    velocities_as_neighbours = track[:, 2:].permute(0, 1, 3, 2)[..., None]
    if relative_neighbours:
        pair_rotated = torch.empty(2, 2, 2, neighbours, groups, agents)
        distance_out = pair[4]
        source_x, source_y = relative[0::2], relative[1::2]
        pair_ego_x, pair_ego_y = frames[0:2, None, None], frames[2:4, None, None]
        pair_target = pair[:4].view(2, 2, neighbours, groups, agents)
    else:
        pair_rotated = torch.empty(2, 2, neighbours, groups, agents)
        distance_out = distance
        source_x, source_y = others[0], others[1]
        pair_ego_x, pair_ego_y = frames[0:2, None], frames[2:4, None]
        pair_target = pair[:2].view(2, neighbours, groups, agents)
    radius_tensor = torch.tensor(radius)  # a float32 scalar: no conversion per step
    mask = torch.empty(pairs)
    mask_in_layout = torch.empty_like(layout, dtype=torch.float32)
    outside = torch.empty(pairs)
    embedding = torch.empty(width, neighbours, groups, agents)
    embedding_flat = embedding.view(width, neighbours * cells)
    query = torch.empty(width, groups, agents)
    query_flat, query_pairs = query.view(width, cells), query[:, None]
    score = torch.empty(pairs)
    score_flat = score.view(1, -1)
    weight = torch.empty(pairs)
    weight_in_layout = torch.empty_like(layout, dtype=torch.float32)
    top, total = torch.empty(groups, agents), torch.empty(groups, agents)
    context = encoding[hidden:].view(-1, groups, agents)
    for step in range(horizon):
        now = history - 1 + step
        if ego_frame:
            torch.atan2(track_y[now], track_x[now], out=angle)
            torch.cos(angle, out=cos)
            torch.sin(angle, out=sin)
            torch.neg(sin, out=minus_sin)
            cos_again.copy_(cos)
        torch.mul(track_x[step : now + 1], frames[0:2, None], out=own_rotated[0])  # cos vx, -sin vx
        torch.mul(track_y[step : now + 1], frames[2:4, None], out=own_rotated[1])  # sin vy, cos vy
        torch.add(own_rotated[0], own_rotated[1], out=own_xy)  # ego x, ego y
        if step <= history:  # afterwards the window is all valid, and so is the buffer
            own_valid.copy_(valid[step : now + 1])
        x = own.view(3 * history, cells)
        for i in range(len(encoder)):
            x = torch.addmm(encoder[i][1], encoder[i][0], x, out=encoder_out[i]).relu_()
        if width > 0:  # MotionNet.context
            centres = agents_as_centres[now]
            torch.sub(agents_as_neighbours[now], centres, out=relative_agents)
            torch.sub(robot_as_neighbour, centres, out=relative_robot)
            torch.mul(relative[:2], relative[:2], out=squares)
            torch.add(squares[0], squares[1], out=distance).clamp_min_(1e-12)
            torch.sqrt(distance, out=distance_out)
            if not relative_neighbours:
                others[:, :agents].copy_(velocities_as_neighbours[now])
            torch.mul(source_x, pair_ego_x, out=pair_rotated[0])
            torch.mul(source_y, pair_ego_y, out=pair_rotated[1])
            torch.add(pair_rotated[0], pair_rotated[1], out=pair_target)
            torch.lt(distance_out, radius_tensor, out=mask).mul_(static_mask)
            torch.mm(attention[0], pair_flat, out=embedding_flat)
            torch.addmm(attention[2], attention[1], encoding[:hidden], out=query_flat)
            embedding.add_(query_pairs).relu_()
            torch.mm(attention[3], embedding_flat, out=score_flat)
            # where(mask, score, -1e4) as score * mask + (mask - 1) 1e4: exact, as the mask is 0 or 1
            torch.addcmul(torch.sub(mask, 1.0, out=outside).mul_(1e4), score, mask, out=weight)
            weight.sub_(torch.amax(weight, dim=[0], out=top)).clamp_min_(-50.0)
            in_layout = weight_in_layout.copy_(weight).exp_().mul_(mask_in_layout.copy_(mask))
            in_layout.div_(torch.sum(in_layout, dim=[0], out=total).clamp_min_(1e-12))
            torch.sum(embedding.mul_(weight.copy_(in_layout)), dim=[1], out=context)
        x = encoding
        for i in range(len(head) - 1):
            x = torch.addmm(head[i][1], head[i][0], x, out=head_out[i]).relu_()
        torch.addmm(head[-1][1], head[-1][0], x, out=head_out[-1])
        step_change = change
        if noise is not None:
            torch.clamp(noise_log_std, max=max_log_noise, out=noisy).exp_().mul_(step_noise[step])
            step_change = noisy.add_(change)
        torch.mul(step_change[0], frames[0::2], out=world[0])  # cx cos, cx sin
        torch.mul(step_change[1], frames[1::2], out=world[1])  # -cy sin, cy cos
        velocity = torch.add(track_velocity[now], world[0].add_(world[1]), out=track_velocity[now + 1])
        torch.add(track_position[now], velocity, alpha=dt, out=track_position[now + 1])
        torch.add(robot_now, robot_step, alpha=dt, out=robot_now)
    return track_position[history:].permute(2, 3, 0, 1)
