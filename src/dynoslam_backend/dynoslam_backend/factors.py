"""The factors of the dynamic graph, all GTSAM built-ins (no Python callbacks).

- robot: ``PriorFactorPose2`` on the first pose, ``BetweenFactorPose2`` per odometry interval;
- detections: ``BearingRangeFactor2D`` (optionally Huber-robust);
- CVM prior: velocity nodes with ``BetweenFactorPoint2(v_{i-1}, v_i, 0, sigma_a dt)`` and the linear
  kinematic relation p_i = p_{i-1} + v_i dt as a ``JacobianFactor`` in a ``LinearContainerFactor`` (exact
  for a linear relation; evaluated in C++);
- learned prior: the predicted correction to constant velocity, p_i - 2 p_{i-1} + p_{i-2} ~ N(mu dt - d, Sigma dt^2)
  with d the estimated displacement p_{i-1} - p_{i-2} the forecast started from, a linear ``JacobianFactor``
  in a ``LinearContainerFactor`` (the second difference stays a relation between variables: a prior frozen
  to the estimates, p_i - p_{i-1} ~ N(mu dt, .), would feed the estimates back as measurements and drift);
  for a track's second position, ``BetweenFactorPoint2(p_{i-1}, p_i, mu dt, Sigma dt^2)``;
- the marginal of the steps before the online window: ``GaussianConditional`` factors in
  ``LinearContainerFactor`` (:func:`star_marginal`).
"""

from __future__ import annotations

import gtsam
import numpy as np

from dynoslam_backend.inputs import OdometryInput
from dynoslam_backend.keys import dimension

_ZERO2 = np.zeros(2)
CHI2_2DOF_999 = 13.8155  # 99.9 % quantile of chi-square with 2 dof (the association's and the prior's gates)


def pose_prior(key: int, pose: gtsam.Pose2, covariance: np.ndarray) -> gtsam.PriorFactorPose2:
    """Anchor a robot pose (covariance in Pose2 tangent coordinates x, y, theta)."""
    return gtsam.PriorFactorPose2(key, pose, gtsam.noiseModel.Gaussian.Covariance(covariance))


def odometry_increment(odometry: OdometryInput, dt: float) -> gtsam.Pose2:
    """Relative motion of a unicycle holding (v, omega) for ``dt``: the exponential of the twist."""
    return gtsam.Pose2.Expmap(np.array([odometry.speed * dt, 0.0, odometry.angular_speed * dt]))


def odometry_covariance(odometry: OdometryInput, dt: float, lateral_std: float, inflation: float = 1.0) -> np.ndarray:
    """Covariance (3, 3) of the odometry increment's error in its tangent frame (x, y, theta).

    The sensor adds white noise to the speed and the turn rate it reports (``dynoslam_sim.sensors``), so the
    increment Exp(xi dt) of the measured twist xi differs from the true one by Exp(J n dt), J the right
    Jacobian of Pose2's exponential at xi dt and n the twist noise: the covariance is J diag(sv^2, 0, sw^2)
    J^T dt^2, whose lateral part (about v dt sw dt / 2, correlated with the heading) is the turn-rate noise
    acting during the step. ``lateral_std`` is added on the lateral axis for what the unicycle model leaves
    out (the simulator's Euler steps put the robot v w dt h / 2 to the side of the arc, h its 0.01 s physics
    step: up to 4.4e-4 m at 1 m/s and the full 50 deg/s); ``inflation`` scales every sigma.
    """
    twist = np.array([odometry.speed * dt, 0.0, odometry.angular_speed * dt])
    jacobian = gtsam.Pose2.ExpmapDerivative(twist)
    noise = np.diag([(odometry.speed_std * dt) ** 2, 0.0, (odometry.angular_speed_std * dt) ** 2])
    covariance = jacobian @ noise @ jacobian.T + np.diag([0.0, lateral_std**2, 0.0])
    return inflation**2 * 0.5 * (covariance + covariance.T)


def odometry_factor(
    previous: int, current: int, odometry: OdometryInput, dt: float, lateral_std: float, inflation: float = 1.0
) -> gtsam.BetweenFactorPose2:
    """Odometry between consecutive poses with the twist noise mapped to the increment
    (:func:`odometry_covariance`)."""
    covariance = odometry_covariance(odometry, dt, lateral_std, inflation)
    return gtsam.BetweenFactorPose2(
        previous, current, odometry_increment(odometry, dt), gtsam.noiseModel.Gaussian.Covariance(covariance)
    )


def detection_factor(
    pose: int, point: int, range_: float, bearing: float, range_std: float, bearing_std: float, huber_k: float
) -> gtsam.BearingRangeFactor2D:
    """One range-bearing detection of a pedestrian position."""
    noise = gtsam.noiseModel.Diagonal.Sigmas(np.array([bearing_std, range_std]))
    if huber_k > 0:
        noise = gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Huber.Create(huber_k), noise)
    return gtsam.BearingRangeFactor2D(pose, point, gtsam.Rot2(bearing), range_, noise)


def kinematic_factor(
    previous_position: int, position: int, velocity: int, dt: float, std: float
) -> gtsam.LinearContainerFactor:
    """p_i - p_{i-1} - v_i dt = 0 with ``std`` (linear, so linearised at zero it is exact everywhere)."""
    eye = np.eye(2)
    jacobian = gtsam.JacobianFactor(
        previous_position, -eye, position, eye, velocity, -dt * eye, _ZERO2, gtsam.noiseModel.Isotropic.Sigma(2, std)
    )
    origin = gtsam.Values()
    for key in (previous_position, position, velocity):
        origin.insert(key, _ZERO2)
    return gtsam.LinearContainerFactor(jacobian, origin)


def velocity_random_walk(previous: int, current: int, std: float) -> gtsam.BetweenFactorPoint2:
    """Constant velocity up to a white-noise acceleration: v_i - v_{i-1} ~ N(0, std^2 I)."""
    return gtsam.BetweenFactorPoint2(previous, current, _ZERO2, gtsam.noiseModel.Isotropic.Sigma(2, std))


def second_difference_factor(
    before: int, previous: int, current: int, correction: np.ndarray, covariance: np.ndarray
) -> gtsam.LinearContainerFactor:
    """p_i - 2 p_{i-1} + p_{i-2} ~ N(correction, covariance): a learned deviation from constant velocity.

    The full covariance is whitened into the Jacobian (GTSAM's three-key JacobianFactor takes a diagonal
    noise model only): W = L^-1 with covariance = L L^T, unit noise.
    """
    whiten = np.linalg.inv(np.linalg.cholesky(np.asarray(covariance, dtype=float)))
    jacobian = gtsam.JacobianFactor(
        before, whiten, previous, -2.0 * whiten, current, whiten, whiten @ np.asarray(correction, dtype=float),
        gtsam.noiseModel.Unit.Create(2),
    )
    origin = gtsam.Values()
    for key in (before, previous, current):
        origin.insert(key, _ZERO2)
    return gtsam.LinearContainerFactor(jacobian, origin)


def displacement_factor(
    previous: int, current: int, velocity_mean: np.ndarray, velocity_covariance: np.ndarray, dt: float
) -> gtsam.BetweenFactorPoint2:
    """Learned prior: p_i - p_{i-1} ~ N(mu dt, Sigma dt^2)."""
    return gtsam.BetweenFactorPoint2(
        previous,
        current,
        np.asarray(velocity_mean) * dt,
        gtsam.noiseModel.Gaussian.Covariance(np.asarray(velocity_covariance) * dt * dt),
    )


def star_marginal(
    marginal: gtsam.GaussianFactorGraph, centre: list[int], leaves: list[list[int]], linearization: gtsam.Values
) -> gtsam.NonlinearFactorGraph:
    """The Gaussian ``marginal`` as a star: p(centre) times p(leaf | centre) for each leaf, as linear factors.

    ``centre`` and ``leaves`` (disjoint key lists) must cover the keys of ``marginal``. The centre's marginal
    and each leaf's joint with the centre are exact; only the correlation of two leaves that the centre does
    not explain is dropped (the Chow-Liu tree, the KL-closest approximation with that structure). With the
    robot pose as centre and one leaf per pedestrian, the marginal links no two pedestrians, so they stay
    in separate cliques of the Bayes tree (the exact marginal is dense over all of them).
    The factors are ``GaussianConditional`` (upper-triangular R, unit noise), linearised at ``linearization``.
    """
    ordering, blocks, offset = gtsam.Ordering(), {}, 0
    for key in centre + [key for leaf in leaves for key in leaf]:
        ordering.push_back(key)
        blocks[key] = np.arange(offset, offset + dimension(key))
        offset += dimension(key)
    augmented = marginal.augmentedHessian(ordering)
    information, vector = augmented[:offset, :offset], augmented[:offset, offset]
    covariance = np.linalg.inv(information)
    covariance = 0.5 * (covariance + covariance.T)
    mean = covariance @ vector
    graph = gtsam.NonlinearFactorGraph()
    c = np.concatenate([blocks[key] for key in centre]) if centre else np.zeros(0, dtype=int)
    centre_covariance = covariance[np.ix_(c, c)]
    if centre:
        graph.add(_conditional(centre, [], centre_covariance, np.zeros((len(c), 0)), mean[c], linearization))
    for leaf in leaves:
        y = np.concatenate([blocks[key] for key in leaf])
        gain = np.linalg.solve(centre_covariance, covariance[np.ix_(c, y)]).T if centre else np.zeros((len(y), 0))
        conditional = covariance[np.ix_(y, y)] - gain @ covariance[np.ix_(c, y)]
        graph.add(_conditional(leaf, centre, conditional, gain, mean[y] - gain @ mean[c], linearization))
    return graph


def _conditional(
    frontals: list[int],
    parents: list[int],
    covariance: np.ndarray,
    gain: np.ndarray,
    offset: np.ndarray,
    linearization: gtsam.Values,
) -> gtsam.LinearContainerFactor:
    """y = gain @ parents + offset + N(0, covariance) as R (y - gain @ parents) = R offset, R^T R = covariance^-1."""
    upper = np.linalg.cholesky(np.linalg.inv(0.5 * (covariance + covariance.T))).T
    terms, column = [], 0
    for key in frontals:
        terms.append((key, upper[:, column : column + dimension(key)]))
        column += dimension(key)
    column = 0
    for key in parents:
        terms.append((key, -upper @ gain[:, column : column + dimension(key)]))
        column += dimension(key)
    factor = gtsam.GaussianConditional(terms, len(frontals), upper @ offset, gtsam.noiseModel.Unit.Create(len(offset)))
    return gtsam.LinearContainerFactor(factor, linearization)
