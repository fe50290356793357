"""Unicycle MPC that keeps the robot outside the predicted pedestrian distributions (ROS-free core).

The NLP is built once (CasADi, multiple shooting, solved by fatrop) and only its parameters change per solve:
the goal and, for each step k = 1..N and constraint slot, a predicted mean mu, the inverse A of the inflated
ellipse's shape matrix and a 0/1 mask. Each slot is the soft constraint

    mask * ((p_k - mu)^T A (p_k - mu) - 1) + s >= 0,   s >= 0,   cost slack_weight * s   (exact L1 penalty),

which keeps the robot centre p_k outside the chi^2_2(confidence) ellipse of the predicted covariance S grown
by the robot and pedestrian radii plus a safety margin, r. The growth is the trace-minimal outer ellipse of
the Minkowski sum of E(chi^2 S) and the disk of radius r: Q = (1 + 1/c) chi^2 S + (1 + c) r^2 I with
c = sqrt(chi^2 tr S / (2 r^2)). It contains the exact inflated set, is exact for a circular S and is the disk
of radius r for a zero covariance, so deterministic forecasts use the same code. A is computed in numpy per
solve: the NLP only sees a quadratic form. Where the initial guess is inside an ellipse, its slot holds the
tangent half-plane n . (p_k - mu) >= 1 at the guess's radial projection instead (a subset of the outside):
there the slack is active, its multiplier is the slack weight, and the quadratic's curvature would make the
Lagrangian strongly indefinite and the interior-point steps tiny (bench, 15 pedestrians: p95 iterations
31 -> 20, solver failures 15 -> 4 in 900 solves).

The slack keeps the NLP feasible when a pedestrian is already inside its ellipse. What is never executed is
checked on the result instead: a first step that ends within robot + pedestrian radius of a pedestrian's
predicted position, unless it gets out of that faster than braking. Then, and when the solver fails or
returns non-finite numbers, the planner brakes (v = 0) and turns away from the nearest pedestrian at full
angular speed, logs a warning and solves normally again at the next tick.

Slots are per step, not per pedestrian: at each step the ``constraints_per_step`` ellipses nearest to the
initial guess get one. The solution is checked against every pedestrian; if one without a slot is violated,
the slots are chosen again around the solution and the NLP re-solved (at most ``max_rescreens`` times).

The initial guess is the best, by the NLP's own cost, of the shifted previous solution, constant twists and a
go-to-goal rollout. The state is (x, y, theta, v_prev, omega_prev): carrying the previous command makes the
smoothness cost stage-wise (as fatrop needs) and lets the command being executed enter as a soft term only.
"""

from __future__ import annotations

import enum
import logging
import math
import time
from collections.abc import Sequence
from dataclasses import dataclass

import casadi as ca
import numpy as np

from dynoslam_common.forecasts import PedestrianForecast

LOG = logging.getLogger(__name__)

_NX, _NU = 5, 2  # state (x, y, theta, v_prev, omega_prev), control (v, omega)
_SLOT_FIELDS = 9  # mu_x, mu_y, A_xx, A_xy, A_yy, mask, quadratic (1) or half-plane (0), normal_x, normal_y
_HEAD = 3  # parameters before the slots: the goal (local frame) and whether the constraints relax at it


def chi2_quantile_2dof(confidence: float) -> float:
    """Quantile of the chi-square distribution with 2 degrees of freedom: -2 ln(1 - confidence)."""
    return -2.0 * math.log1p(-confidence)


@dataclass(frozen=True)
class PlannerConfig:
    """Horizon, limits, safety, cost weights and solver settings (defaults: README, "The planner")."""

    horizon: int = 20  # steps
    dt: float = 0.1  # [s]
    max_speed: float = 1.8  # [m/s]; the minimum is 0 (no reversing)
    max_angular_speed: float = math.radians(50)  # [rad/s]
    robot_radius: float = 0.35  # [m]
    pedestrian_radius: float = 0.3  # [m]
    confidence: float = 0.3935  # probability mass kept clear (chi^2, 2 dof): the 1-sigma ellipse (see README)
    max_position_std: float = math.inf  # [m] cap on each predicted std (eigenvalue clip) against freezing
    max_pedestrians: int = 30  # pedestrians considered per solve; beyond, the nearest over the horizon are kept
    constraints_per_step: int = 6  # most NLP constraint slots per step, given to the ellipses nearest the guess
    max_rescreens: int = 2  # re-solves when a pedestrian without a slot is violated by the solution
    safety_margin: float = 0.1  # [m] added to the radii in the NLP (sampling at 10 Hz, tracking errors)
    stop_radius: float = 0.1  # [m] within it of the goal (estimated pose) the plan is a stop: GOAL_REACHED
    relax_at_goal: bool = True  # constraints fade out at the goal (scale stop_radius): there the robot stops
    goal_weight: float = 1.0  # per step, on the pseudo-Huber distance to the goal
    terminal_weight: float = 20.0  # extra weight of the last step's goal distance
    goal_huber_radius: float = 0.5  # [m] pseudo-Huber scale: quadratic inside, linear outside
    heading_weight: float = 2.0  # on the last step's sqrt(d^2 + huber^2) - (goal - p) . (cos, sin)(theta)
    speed_change_weight: float = 0.5  # on (v_k - v_{k-1})^2; v_{-1} is the command being executed
    turn_change_weight: float = 0.5  # on (omega_k - omega_{k-1})^2
    turn_weight: float = 0.05  # on omega_k^2
    slack_weight: float = 1000.0  # L1 penalty on constraint slack; above the multipliers, the penalty is exact
    solver: str = 'fatrop'  # 'fatrop' (structure-exploiting interior point) or 'ipopt' (for comparison)
    max_iterations: int = 60  # per NLP solve; a solve that does not converge gives a fallback
    tolerance: float = 1e-4
    initial_barrier: float = 0.1  # interior-point mu_init


class PlanStatus(enum.StrEnum):
    """How a plan was made (a StrEnum: it compares equal to its text in logs and results)."""

    OPTIMAL = 'optimal'  # the NLP converged
    FALLBACK = 'fallback'  # failed, non-converged or non-finite solve: brake and turn away
    GOAL_REACHED = 'goal_reached'  # the pose is within ``stop_radius`` of the goal: stop


@dataclass(frozen=True)
class Plan:
    """The command to execute now and the plan behind it."""

    speed: float  # [m/s], always finite and within limits
    angular_speed: float  # [rad/s], always finite and within limits
    status: PlanStatus
    message: str  # how it was solved, or why the fallback was taken
    solve_time_s: float
    trajectory: np.ndarray  # (horizon + 1, 3) planned poses (x, y, theta); the braking rollout for a fallback


@dataclass(frozen=True)
class _Nlp:
    """The solver and its constant bounds."""

    solver: ca.Function
    lbx: np.ndarray
    ubx: np.ndarray
    lbg: np.ndarray
    ubg: np.ndarray


@dataclass(frozen=True)
class _Ellipses:
    """Inflated ellipses of the considered pedestrians, local frame (robot at the origin)."""

    means: np.ndarray  # (P, N, 2)
    inverse: np.ndarray  # (P, N, 3): A_xx, A_xy, A_yy
    max_radius: np.ndarray  # (P, N): largest semi-axis


@dataclass(frozen=True)
class _Slots:
    """NLP parameters of the constraint slots and which pedestrian got one."""

    params: np.ndarray  # (N, K, 9), fields as _SLOT_FIELDS
    assigned: np.ndarray  # (P, N)


@dataclass(frozen=True)
class _Solution:
    """An NLP result: controls (N, 2), or None with the reason; ``iterate`` is what a failed solve ended on."""

    controls: np.ndarray | None
    message: str
    iterate: np.ndarray | None = None
    iterations: int = 0


class MpcPlanner:
    """Receding-horizon planner; keeps its previous solution as the next warm start."""

    def __init__(self, config: PlannerConfig = PlannerConfig()) -> None:
        if config.horizon < 1 or config.dt <= 0.0 or config.constraints_per_step < 1:
            raise ValueError('horizon, dt and constraints_per_step must be positive')
        if not 0.0 < config.confidence < 1.0:
            raise ValueError('confidence must be in (0, 1)')
        self.config = config
        self._chi2 = chi2_quantile_2dof(config.confidence)
        self._nlp = _build_nlp(config)
        self._tracking = _tracking_cost(config)  # the same terms as the NLP, for the warm-start guesses
        self._tracking_maps: dict[int, ca.Function] = {}  # per number of guesses
        self._twists = _constant_twists(config)
        self._controls: np.ndarray | None = None  # (N, 2) previous solution, the next warm start

    def reset(self) -> None:
        """Forget the warm start (new episode)."""
        self._controls = None

    def plan(
        self,
        pose: tuple[float, float, float] | np.ndarray,
        goal: tuple[float, float],
        obstacles: Sequence[PedestrianForecast],
        current_command: tuple[float, float] = (0.0, 0.0),
    ) -> Plan:
        """The next command from ``pose`` (x, y, theta) towards ``goal`` around the predicted ``obstacles``.

        Bad numbers never raise: a non-finite pose, goal or forecast value gives a fallback (brake) that names
        it in ``message``; a non-finite ``current_command`` counts as zero. Wrong array shapes are programming
        errors and raise ValueError.
        """
        start = time.perf_counter()
        pose = np.asarray(pose, dtype=float).reshape(3)
        goal = np.asarray(goal, dtype=float).reshape(2)
        means, covariances = self._stack(obstacles)
        finite = np.isfinite(means).all(axis=(1, 2)) & np.isfinite(covariances).all(axis=(1, 2, 3))
        if not (np.isfinite(pose).all() and np.isfinite(goal).all()):
            return self._fallback(start, pose, means[finite], 'non-finite pose or goal')
        if not finite.all():
            bad = np.flatnonzero(~finite).tolist()
            return self._fallback(start, pose, means[finite], f'non-finite forecast of obstacles {bad}')
        if self.at_goal(pose, goal):
            return self._stop(start, pose, 'goal reached')
        command = self._clip(np.nan_to_num(np.asarray(current_command, dtype=float).reshape(2)))
        nearest = self._nearest(means - pose[:2])
        ellipses = self._ellipses(means[nearest] - pose[:2], covariances[nearest])
        solution = self._solve(np.array([0.0, 0.0, pose[2], *command]), goal - pose[:2], ellipses)
        if solution.controls is None:
            return self._fallback(start, pose, means, solution.message, solution.iterate)
        trajectory = _rollout(np.array([*pose, *command]), solution.controls, self.config.dt)[:, :3]
        unsafe = self._unsafe_first_step(pose[:2], trajectory[1, :2], means[:, 0])
        if unsafe is not None:
            return self._fallback(start, pose, means, unsafe)
        self._controls = solution.controls
        speed, angular_speed = self._clip(solution.controls[0])
        trajectory[:, 2] = _wrap(trajectory[:, 2])
        message = solution.message
        if len(nearest) < len(means):  # bounded work per solve: say what was left out
            message += f'; {len(means) - len(nearest)} farther of {len(means)} obstacles left out (max_pedestrians)'
        return Plan(speed, angular_speed, PlanStatus.OPTIMAL, message, time.perf_counter() - start, trajectory)

    def at_goal(self, pose: tuple[float, float, float] | np.ndarray, goal: tuple[float, float] | np.ndarray) -> bool:
        """The (estimated) pose is within ``stop_radius`` of the goal: the robot stops there."""
        return bool(
            np.hypot(*(np.asarray(goal, dtype=float)[:2] - np.asarray(pose, dtype=float)[:2]))
            <= self.config.stop_radius
        )

    def _stop(self, start: float, pose: np.ndarray, reason: str) -> Plan:
        """Zero command, the robot staying where it is.

        The stop radius is the planner's, not the simulator's success radius (0.3 m): the robot aims at the goal
        itself, so that the estimate's drift is less likely to leave the true robot outside the success radius.
        Both the node and the in-process closed loop stop here, so the two agree on when the robot stops.
        """
        self._controls = None
        trajectory = np.repeat(pose[None], self.config.horizon + 1, axis=0)
        return Plan(0.0, 0.0, PlanStatus.GOAL_REACHED, reason, time.perf_counter() - start, trajectory)

    # -- inputs ---------------------------------------------------------------------------------------------

    def _stack(self, obstacles: Sequence[PedestrianForecast]) -> tuple[np.ndarray, np.ndarray]:
        """(P, N, 2) means and (P, N, 2, 2) symmetrised covariances of the first horizon steps."""
        n = self.config.horizon
        means, covariances = [np.zeros((0, n, 2))], [np.zeros((0, n, 2, 2))]
        for index, obstacle in enumerate(obstacles):
            mean, cov = np.asarray(obstacle.means, dtype=float), np.asarray(obstacle.covariances, dtype=float)
            if mean.ndim != 2 or mean.shape[1] != 2 or mean.shape[0] < n or cov.shape != (mean.shape[0], 2, 2):
                raise ValueError(
                    f'obstacle {index}: need means (T, 2) and covariances (T, 2, 2) with T >= {n}, '
                    f'got {mean.shape} and {cov.shape}'
                )
            means.append(mean[None, :n])
            covariances.append(cov[None, :n])
        covariance = np.concatenate(covariances)
        return np.concatenate(means), 0.5 * (covariance + covariance.swapaxes(-1, -2))

    def _nearest(self, local_means: np.ndarray) -> np.ndarray:
        """Indices of the ``max_pedestrians`` pedestrians that come closest to the robot's position."""
        if len(local_means) <= self.config.max_pedestrians:
            return np.arange(len(local_means))
        closest = np.linalg.norm(local_means, axis=2).min(axis=1)
        return np.sort(np.argsort(closest, kind='stable')[: self.config.max_pedestrians])

    def _ellipses(self, means: np.ndarray, covariances: np.ndarray) -> _Ellipses:
        """The chi^2 ellipses grown by the radii (outer ellipse of the Minkowski sum), as inverse shapes."""
        cfg = self.config
        radius = cfg.robot_radius + cfg.pedestrian_radius + cfg.safety_margin
        values, vectors = np.linalg.eigh(covariances)  # a PSD spread, each std at most max_position_std
        values = np.clip(values, 0.0, cfg.max_position_std**2)
        spread = self._chi2 * (vectors * values[..., None, :]) @ vectors.swapaxes(-1, -2)
        c = np.sqrt((spread[..., 0, 0] + spread[..., 1, 1]) / (2.0 * radius**2))
        inverse_c = np.divide(1.0, c, out=np.zeros_like(c), where=c > 1e-12)
        shape = (1.0 + inverse_c)[..., None, None] * spread + ((1.0 + c) * radius**2)[..., None, None] * np.eye(2)
        a, b, d = shape[..., 0, 0], shape[..., 0, 1], shape[..., 1, 1]
        det = a * d - b * b
        half_trace = 0.5 * (a + d)
        max_radius = np.sqrt(half_trace + np.sqrt(np.maximum(half_trace**2 - det, 0.0)))
        return _Ellipses(means, np.stack([d / det, -b / det, a / det], axis=-1), max_radius)

    def _clip(self, command: np.ndarray | tuple[float, float]) -> tuple[float, float]:
        limit = self.config.max_angular_speed
        speed, angular_speed = float(command[0]), float(command[1])
        return min(max(speed, 0.0), self.config.max_speed), min(max(angular_speed, -limit), limit)

    # -- solve ----------------------------------------------------------------------------------------------

    def _solve(self, state: np.ndarray, goal: np.ndarray, ellipses: _Ellipses) -> _Solution:
        """Solve from ``state`` (local frame); re-choose the slots while a pedestrian without one is violated."""
        controls = self._initial_controls(state, goal, ellipses)
        messages = []
        for _ in range(self.config.max_rescreens + 1):
            positions = _rollout(state, controls, self.config.dt)[1:, :2]
            slots = self._slots(positions, ellipses)
            solution = self._solve_nlp(state, goal, controls, slots)
            if solution.controls is None and not messages:
                return solution
            if solution.controls is None:  # a re-screened solve failed: keep the last solution
                return _Solution(controls, ', '.join(messages) + f'; re-screen failed: {solution.message}')
            messages.append(solution.message)
            controls = solution.controls
            positions = _rollout(state, controls, self.config.dt)[1:, :2]
            violated = _violations(positions, ellipses, self._arrival_weights(positions, goal))
            if not (violated & ~slots.assigned).any():
                return _Solution(controls, ', '.join(messages))
        return _Solution(controls, ', '.join(messages) + '; pedestrians without a slot still violated')

    def _initial_controls(self, state: np.ndarray, goal: np.ndarray, ellipses: _Ellipses) -> np.ndarray:
        """The best guess by the NLP's cost: the shifted previous solution, constant twists or go-to-goal.

        The shifted previous solution comes first and wins ties; among the twists a left turn comes first,
        which breaks the symmetry of an obstacle dead ahead. A start deep inside ellipses costs iterations:
        there the slack multipliers are large and the interior-point steps short.
        """
        candidates = [self._twists, self._go_to_goal(state, goal)[None]]
        if self._controls is not None:
            shifted = np.vstack([self._controls[1:], self._controls[-1:]])
            limits = np.array([self.config.max_speed, self.config.max_angular_speed])
            candidates.insert(0, np.clip(shifted, [0.0, -limits[1]], limits)[None])
        candidates = np.concatenate(candidates)
        return candidates[int(np.argmin(self._guess_cost(state, goal, candidates, ellipses)))]

    def _go_to_goal(self, state: np.ndarray, goal: np.ndarray) -> np.ndarray:
        """Controls (N, 2) of a proportional heading controller at up to half speed.

        Near the goal the speed is three times the distance (per second): the guess is within half the stop
        radius 1 s after passing 1 m and waits there, the plan the goal's constraint relaxation is for.
        """
        cfg = self.config
        controls = np.zeros((cfg.horizon, _NU))
        x, y, theta = state[:3]
        for k in range(cfg.horizon):
            error = _wrap(math.atan2(goal[1] - y, goal[0] - x) - theta)
            distance = math.hypot(goal[0] - x, goal[1] - y)
            speed = max(0.0, math.cos(error)) * min(0.5 * cfg.max_speed, 3.0 * distance)
            controls[k] = self._clip((speed, 1.5 * error))
            x, y = x + controls[k, 0] * math.cos(theta) * cfg.dt, y + controls[k, 0] * math.sin(theta) * cfg.dt
            theta += controls[k, 1] * cfg.dt
        return controls

    def _guess_cost(
        self, state: np.ndarray, goal: np.ndarray, candidates: np.ndarray, ellipses: _Ellipses
    ) -> np.ndarray:
        """The NLP's cost of each candidate (C, N, 2) from ``state``, with every ellipse's violation as slack."""
        cfg = self.config
        positions, last_heading = _rollout_positions(state, candidates, cfg.dt)  # (C, N, 2), (C,)
        count, steps = candidates.shape[:2]
        previous = np.concatenate([np.broadcast_to(state[3:], (count, 1, _NU)), candidates[:, :-1]], axis=1)
        tracking = self._tracking_maps.get(count) or self._tracking_maps.setdefault(count, self._tracking.map(count))
        cost = np.array(
            tracking(
                positions.transpose(2, 0, 1).reshape(2, count * steps),
                last_heading[None, :],
                candidates.transpose(2, 0, 1).reshape(2, count * steps),
                previous.transpose(2, 0, 1).reshape(2, count * steps),
                np.repeat(goal[:, None], count, axis=1),
            )
        ).ravel()
        if len(ellipses.means):
            quadratic = _quadratic(positions[:, None], ellipses.means[None], ellipses.inverse[None])  # (C, P, N)
            weights = self._arrival_weights(positions, goal)[:, None]  # (C, 1, N)
            cost += cfg.slack_weight * np.maximum(0.0, weights * (1.0 - quadratic) - (1.0 - weights)).sum(axis=(1, 2))
        return cost

    def _relaxes(self, goal: np.ndarray) -> bool:
        """The constraints relax at the goal (``goal`` in the local frame) only when a plan can get there.

        "Can get there": within the horizon's distance at the go-to-goal guess's half speed (1.8 m). Farther,
        the NLP is the plain one, with no extra curvature to cost iterations.
        """
        cfg = self.config
        reach = 0.5 * cfg.max_speed * cfg.dt * cfg.horizon
        return cfg.relax_at_goal and float(np.hypot(*goal)) <= reach

    def _arrival_weights(self, positions: np.ndarray, goal: np.ndarray) -> np.ndarray:
        """The constraints' weight (...,) at ``positions`` (..., 2): 1, fading to 0 at the goal (``relax_at_goal``).

        Why: a plan ends where the robot stops, at the goal, and a stopped robot does not move away from anyone
        (``GOAL_REACHED`` is a zero command); constraints on the steps after its arrival describe nothing that
        is executed, yet kept whole they hold the robot off its goal whenever a pedestrian is forecast to pass
        within the inflated radius (0.75 m + 1 sigma) of it in the next 2 s. On seed 0 of the default scenario
        the robot stood 0.45 m from its goal for seconds that way. A step's constraint g >= 0 becomes
        w g + (1 - w) >= 0, blended towards a satisfied constant rather than scaled: a constraint identically 0
        at the goal is a pole of the interior point's log barrier and pushed plans off the goal (measured:
        solver failures and 30-40 iterations near it). The weight w (``_arrival_weight``) is 1/2 at half the
        stop radius, 0.97 at the simulator's success radius (0.3 m), so the steps before the arrival keep their
        constraints; the first step is checked in full (``_unsafe_first_step``).
        """
        if not self._relaxes(goal):
            return np.ones(positions.shape[:-1])
        return _arrival_weight(np.sum((positions - goal) ** 2, axis=-1), self.config.stop_radius)

    def _slots(self, positions: np.ndarray, ellipses: _Ellipses) -> _Slots:
        """Per step, the ``constraints_per_step`` ellipses with the smallest clearance bound from ``positions``."""
        n, k = self.config.horizon, self.config.constraints_per_step
        params = np.zeros((n, k, _SLOT_FIELDS))
        assigned = np.zeros((len(ellipses.means), n), dtype=bool)
        if len(ellipses.means):
            gap = np.linalg.norm(positions[None] - ellipses.means, axis=2) - ellipses.max_radius  # (P, N)
            chosen = np.argsort(gap, axis=0, kind='stable')[:k]  # (min(k, P), N)
            steps = np.broadcast_to(np.arange(n), chosen.shape)
            params[:, : len(chosen), :2] = ellipses.means[chosen, steps].swapaxes(0, 1)
            params[:, : len(chosen), 2:5] = ellipses.inverse[chosen, steps].swapaxes(0, 1)
            params[:, : len(chosen), 5] = 1.0
            params[:, : len(chosen), 6:] = _linearization(positions, params[:, : len(chosen)])
            assigned[chosen, steps] = True
        return _Slots(params, assigned)

    def _solve_nlp(self, state: np.ndarray, goal: np.ndarray, controls: np.ndarray, slots: _Slots) -> _Solution:
        """One NLP solve warm-started from the rollout of ``controls``."""
        cfg, nlp = self.config, self._nlp
        n, k = cfg.horizon, cfg.constraints_per_step
        states = _rollout(state, controls, cfg.dt)
        params = slots.params
        slack = np.maximum(0.0, -_slot_values(states[1:, :2], params)) + 1e-3  # (N, K): the guess satisfies g >= 0
        guess = np.concatenate([np.hstack([states[:-1], controls, slack]).ravel(), states[-1]])
        lbx, ubx = nlp.lbx.copy(), nlp.ubx.copy()
        lbx[:_NX] = ubx[:_NX] = state
        try:
            result = nlp.solver(
                x0=guess, p=np.concatenate([goal, [self._relaxes(goal)], params.ravel()]), lbx=lbx, ubx=ubx,
                lbg=nlp.lbg, ubg=nlp.ubg,
            )
            stats = nlp.solver.stats()
        except Exception as error:  # any solver error is a fallback, never an exception
            return _Solution(None, f'solver error: {str(error).strip().splitlines()[-1][:200]}')
        w = np.asarray(result['x'], dtype=float).ravel()
        stride = _NX + _NU + k
        solved = w[: n * stride].reshape(n, stride)[:, _NX : _NX + _NU] if w.size == len(guess) else None
        iterations = int(stats.get('iter_count', -1))
        if solved is None or not np.isfinite(solved).all():
            return _Solution(None, f'solver returned non-finite values after {iterations} iterations', None, iterations)
        if not stats.get('success', False):
            status = stats.get('return_status', 'unknown')
            message = f'solver failed after {iterations} iterations (status {status})'
            return _Solution(None, message, solved, iterations)
        return _Solution(solved, f'solved in {iterations} iterations', None, iterations)

    # -- safety ---------------------------------------------------------------------------------------------

    def _unsafe_first_step(self, position: np.ndarray, planned: np.ndarray, first_means: np.ndarray) -> str | None:
        """Why the first planned step must not be executed, or None.

        It must not end within robot + pedestrian radius of a pedestrian's predicted position, unless the
        robot is already that close and the step gets it further out than braking would.
        """
        if not len(first_means):
            return None
        clearance = self.config.robot_radius + self.config.pedestrian_radius
        distances = np.linalg.norm(first_means - planned, axis=1)
        closest = int(np.argmin(distances))
        if distances[closest] >= clearance:
            return None
        braking = float(np.linalg.norm(first_means - position, axis=1).min())
        if distances[closest] > braking + 1e-3:
            return None
        return f'no collision-free first step: obstacle {closest} predicted at {distances[closest]:.2f} m'

    def _fallback(
        self, start: float, pose: np.ndarray, means: np.ndarray, reason: str, iterate: np.ndarray | None = None
    ) -> Plan:
        """Brake (v = 0) and turn away from the nearest predicted pedestrian at full angular speed.

        A failed solve's last iterate stays as a candidate warm start for the next tick; otherwise it is reset.
        """
        self._controls = iterate
        cfg = self.config
        angular_speed = 0.0
        if len(means) and np.isfinite(pose).all():
            offsets = means[:, 0] - pose[:2]
            nearest = offsets[np.argmin(np.linalg.norm(offsets, axis=1))]
            bearing = float(_wrap(math.atan2(nearest[1], nearest[0]) - pose[2]))
            angular_speed = -cfg.max_angular_speed if bearing >= 0.0 else cfg.max_angular_speed
        steps = np.arange(cfg.horizon + 1)
        pose = np.nan_to_num(pose, nan=0.0, posinf=0.0, neginf=0.0)  # an unknown pose: zeros in the trajectory
        trajectory = np.column_stack(
            [
                np.full(len(steps), pose[0]),
                np.full(len(steps), pose[1]),
                _wrap(pose[2] + angular_speed * cfg.dt * steps),
            ]
        )
        LOG.debug('planner fallback: %s', reason)  # the Plan says so; its callers log or count it
        return Plan(0.0, angular_speed, PlanStatus.FALLBACK, reason, time.perf_counter() - start, trajectory)


def _arrival_weight(squared_distance: np.ndarray | ca.SX, stop_radius: float) -> np.ndarray | ca.SX:
    """d^2 / (d^2 + r^2) with r = stop_radius / 2: 0 at the goal, 1/2 at r, 0.97 at 0.3 m, 0.99 at 0.5 m.

    Rational and smooth (no square root, no kink): with the blend w g + (1 - w) >= 0 and g >= -1, a step within
    r of the goal satisfies every constraint, and the weight costs the interior point few iterations.
    """
    scale = (0.5 * stop_radius) ** 2
    return squared_distance / (squared_distance + scale)


def _wrap(angle: np.ndarray | float) -> np.ndarray | float:
    """Angle(s) in [-pi, pi)."""
    return (angle + math.pi) % (2.0 * math.pi) - math.pi


def _rollout(state: np.ndarray, controls: np.ndarray, dt: float) -> np.ndarray:
    """States (N + 1, 5) from ``state`` under ``controls`` (N, 2); the pose update uses the old heading."""
    states = np.empty((len(controls) + 1, _NX))
    states[0] = state
    states[1:, 3:] = controls
    headings = state[2] + dt * np.concatenate([[0.0], np.cumsum(controls[:, 1])])
    states[:, 2] = headings
    steps = dt * controls[:, :1] * np.column_stack([np.cos(headings[:-1]), np.sin(headings[:-1])])
    states[1:, :2] = state[:2] + np.cumsum(steps, axis=0)
    return states


def _rollout_positions(state: np.ndarray, controls: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Positions (C, N, 2) at steps 1..N and the last heading (C,) from ``state`` under ``controls`` (C, N, 2)."""
    turns = np.cumsum(controls[..., 1], axis=1)
    headings = state[2] + dt * np.concatenate([np.zeros((len(controls), 1)), turns[:, :-1]], axis=1)
    steps = dt * controls[..., :1] * np.stack([np.cos(headings), np.sin(headings)], axis=-1)
    return state[:2] + np.cumsum(steps, axis=1), state[2] + dt * turns[:, -1]


def _constant_twists(cfg: PlannerConfig) -> np.ndarray:
    """Guess candidates (C, N, 2): constant (v, omega) on a grid, left turns first."""
    speeds = cfg.max_speed * np.array([0.0, 0.15, 0.35, 0.6, 1.0])
    turns = cfg.max_angular_speed * np.array([1.0, -1.0, 0.5, -0.5, 0.2, -0.2, 0.0])
    grid = np.array([(v, w) for v in speeds for w in turns])
    return np.repeat(grid[:, None, :], cfg.horizon, axis=1)


def _quadratic(positions: np.ndarray, means: np.ndarray, inverse: np.ndarray) -> np.ndarray:
    """(p - mu)^T A (p - mu), broadcast over leading axes; ``inverse`` holds A_xx, A_xy, A_yy."""
    dx, dy = positions[..., 0] - means[..., 0], positions[..., 1] - means[..., 1]
    return inverse[..., 0] * dx**2 + 2.0 * inverse[..., 1] * dx * dy + inverse[..., 2] * dy**2


def _linearization(positions: np.ndarray, params: np.ndarray) -> np.ndarray:
    """(N, K, 3): 1 where ``positions`` (N, 2) are outside the slot's ellipse (keep the quadratic), else 0 and
    the normal n = A u / sqrt(u^T A u) of the tangent half-plane n . (p - mu) >= 1 at the radial projection of
    the position, u = p - mu. A position on the mean projects towards the robot (the local origin) instead.
    """
    means, a, b, d = params[..., :2], params[..., 2], params[..., 3], params[..., 4]
    offset = positions[:, None] - means
    inside = _quadratic(positions[:, None], means, params[..., 2:5]) < 1.0
    degenerate = np.linalg.norm(offset, axis=-1) < 1e-6
    offset = np.where(degenerate[..., None], -means, offset)
    offset[np.linalg.norm(offset, axis=-1) < 1e-6] = (1.0, 0.0)
    gradient = np.stack([a * offset[..., 0] + b * offset[..., 1], b * offset[..., 0] + d * offset[..., 1]], axis=-1)
    normal = gradient / np.sqrt(np.sum(gradient * offset, axis=-1))[..., None]
    return np.concatenate([(~inside)[..., None].astype(float), np.where(inside[..., None], normal, 0.0)], axis=-1)


def _slot_values(positions: np.ndarray, params: np.ndarray) -> np.ndarray:
    """The NLP's constraint values without slack, (N, K), at ``positions`` (N, 2)."""
    offset = positions[:, None] - params[..., :2]
    quadratic = _quadratic(positions[:, None], params[..., :2], params[..., 2:5])
    half_plane = np.sum(params[..., 7:9] * offset, axis=-1)
    return params[..., 5] * (params[..., 6] * (quadratic - 1.0) + (1.0 - params[..., 6]) * (half_plane - 1.0))


def _violations(
    positions: np.ndarray, ellipses: _Ellipses, weights: np.ndarray | float = 1.0, tolerance: float = 1e-3
) -> np.ndarray:
    """(P, N): the position (N, 2) of that step is inside that pedestrian's ellipse, by the constraint as weighted.

    ``weights`` (N,) are the arrival weights: the constraint is weight (q - 1) + (1 - weight) >= 0.
    """
    quadratic = _quadratic(positions[None], ellipses.means, ellipses.inverse)
    return weights * (quadratic - 1.0) + (1.0 - weights) < -tolerance


def _tracking_cost(cfg: PlannerConfig) -> ca.Function:
    """The goal, heading and smoothness terms of the cost, written once for the NLP and the warm-start guesses.

    Inputs: positions (2, N) at steps 1..N [m], the last step's heading [rad], controls (2, N) (v, omega), the
    command before each of them (2, N) (in the NLP the state's copy of the last command, which keeps every
    term within one stage for fatrop), the goal (2,). Per step a pseudo-Huber distance to the goal (``goal_weight``,
    plus ``terminal_weight`` on the last), on the last step a term that makes the robot face the goal, and
    penalties on command changes and on turning. Evaluated numerically through ``Function.map`` for the guesses
    (the slack of each guess is measured separately, against the ellipses themselves). Measured: 0.55 ms for
    8 guesses with 15 pedestrians, against 0.23 ms for the numpy copy of these terms it replaces -- the price of
    one definition, small beside a solve (median 6-10 ms here).
    """
    n, delta = cfg.horizon, cfg.goal_huber_radius
    positions, heading = ca.SX.sym('positions', 2, n), ca.SX.sym('heading')
    controls, previous, goal = ca.SX.sym('controls', _NU, n), ca.SX.sym('previous', _NU, n), ca.SX.sym('goal', 2)
    cost = 0
    for i in range(n):
        u, before = controls[:, i], previous[:, i]
        cost += cfg.speed_change_weight * (u[0] - before[0]) ** 2 + cfg.turn_change_weight * (u[1] - before[1]) ** 2
        cost += cfg.turn_weight * u[1] ** 2
        weight = cfg.goal_weight + (cfg.terminal_weight if i == n - 1 else 0.0)
        cost += weight * (ca.sqrt(ca.sumsqr(positions[:, i] - goal) + delta**2) - delta)
    to_goal = goal - positions[:, n - 1]
    facing = to_goal[0] * ca.cos(heading) + to_goal[1] * ca.sin(heading)
    cost += cfg.heading_weight * (ca.sqrt(ca.sumsqr(to_goal) + delta**2) - facing)
    return ca.Function('tracking', [positions, heading, controls, previous, goal], [cost])


def _build_nlp(cfg: PlannerConfig) -> _Nlp:
    """Multiple shooting, variables per stage [x_k, u_k, s_k] then x_N, constraints per stage (fatrop's order)."""
    n, k, dt = cfg.horizon, cfg.constraints_per_step, cfg.dt
    params = ca.SX.sym('p', _HEAD + n * k * _SLOT_FIELDS)
    goal, relax = params[:2], params[2]  # relax: 1 when the goal is within the horizon's reach, else 0
    states = [ca.SX.sym(f'x{i}', _NX) for i in range(n + 1)]
    variables, constraints, equality, cost, controls = [], [], [], 0, []
    for i in range(n):
        x, u, s = states[i], ca.SX.sym(f'u{i}', _NU), ca.SX.sym(f's{i}', k)
        following = ca.vertcat(x[0] + u[0] * ca.cos(x[2]) * dt, x[1] + u[0] * ca.sin(x[2]) * dt, x[2] + u[1] * dt, u)
        slot = ca.reshape(params[_HEAD + i * k * _SLOT_FIELDS : _HEAD + (i + 1) * k * _SLOT_FIELDS], _SLOT_FIELDS, k).T
        dx, dy = following[0] - slot[:, 0], following[1] - slot[:, 1]
        quadratic = slot[:, 2] * dx**2 + 2 * slot[:, 3] * dx * dy + slot[:, 4] * dy**2
        half_plane = slot[:, 7] * dx + slot[:, 8] * dy
        variables += [x, u, s]
        value = slot[:, 6] * (quadratic - 1) + (1 - slot[:, 6]) * (half_plane - 1)
        if cfg.relax_at_goal:  # blended with a satisfied constant, never identically 0 (a log barrier's pole)
            weight = _arrival_weight(ca.sumsqr(following[:2] - goal), cfg.stop_radius)
            value = value + relax * (1 - weight) * (1 - value)
        constraints += [states[i + 1] - following, slot[:, 5] * value + s]
        equality += [True] * _NX + [False] * k
        cost += cfg.slack_weight * ca.sum1(s)
        controls.append(u)
    positions = ca.horzcat(*(state[:2] for state in states[1:]))
    previous = ca.horzcat(*(state[3:] for state in states[:-1]))
    cost += _tracking_cost(cfg)(positions, states[n][2], ca.horzcat(*controls), previous, goal)
    variables.append(states[n])
    problem = {'x': ca.vertcat(*variables), 'f': cost, 'g': ca.vertcat(*constraints), 'p': params}
    solver = ca.nlpsol('mpc', cfg.solver, problem, _solver_options(cfg, equality))
    lbx, ubx = np.full(problem['x'].numel(), -np.inf), np.full(problem['x'].numel(), np.inf)
    stage = np.arange(n)[:, None] * (_NX + _NU + k)
    lbx[stage + _NX], ubx[stage + _NX] = 0.0, cfg.max_speed
    lbx[stage + _NX + 1], ubx[stage + _NX + 1] = -cfg.max_angular_speed, cfg.max_angular_speed
    lbx[(stage + _NX + _NU + np.arange(k)).ravel()] = 0.0
    return _Nlp(solver, lbx, ubx, np.zeros(len(equality)), np.where(equality, 0.0, np.inf))


def _solver_options(cfg: PlannerConfig, equality: list[bool]) -> dict:
    """Silent options; fatrop detects the stage structure from the variable and constraint order."""
    if cfg.solver == 'fatrop':
        settings = {
            'print_level': 0,
            'max_iter': cfg.max_iterations,
            'tol': cfg.tolerance,
            'mu_init': cfg.initial_barrier,
            'bound_push': 1e-4,  # warm starts sit on the speed bounds: move them inside only a little
            'bound_frac': 1e-4,
        }
        return {'structure_detection': 'auto', 'equality': equality, 'print_time': False, 'fatrop': settings}
    if cfg.solver == 'ipopt':
        settings = {
            'print_level': 0,
            'sb': 'yes',
            'max_iter': cfg.max_iterations,
            'tol': cfg.tolerance,
            'mu_init': cfg.initial_barrier,
            'mu_strategy': 'adaptive',
        }
        return {'print_time': False, 'ipopt': settings}
    raise ValueError(f"unknown solver {cfg.solver!r}: use 'fatrop' or 'ipopt'")
