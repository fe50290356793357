"""Conversions between ROS messages and the backend core's inputs and estimates (no ROS graph needed)."""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from geometry_msgs.msg import Point, PoseWithCovarianceStamped, Vector3
from nav_msgs.msg import Odometry
from std_msgs.msg import ColorRGBA
from visualization_msgs.msg import Marker, MarkerArray

from dynoslam_backend.inputs import DetectionsInput, OdometryInput
from dynoslam_backend.landmarks import LandmarkEstimate
from dynoslam_backend.slam import PedestrianEstimate, StepEstimate, map_frame_covariance
from dynoslam_common.prediction_messages import map_header
from dynoslam_common.ros_geometry import yaw_quaternion
from dynoslam_msgs.msg import AgentState, AgentStateArray, RangeBearingArray

ROS_POSE_INDICES = (0, 1, 5)  # x, y, yaw in the 6x6 (x, y, z, roll, pitch, yaw) covariance


def _sigma(variance: float, fallback: float) -> float:
    """Square root of a variance; ``fallback`` when it is 0 (unknown), NaN when it is negative."""
    if variance == 0.0:
        return fallback
    return math.sqrt(variance) if variance > 0 else math.nan


def odometry_input(message: Odometry, fallback_speed_std: float, fallback_angular_speed_std: float) -> OdometryInput:
    """Measured (v, omega) with sigmas from the twist covariance (x and yaw diagonal entries)."""
    twist, covariance = message.twist.twist, message.twist.covariance
    return OdometryInput(
        speed=twist.linear.x,
        angular_speed=twist.angular.z,
        speed_std=_sigma(covariance[0], fallback_speed_std),
        angular_speed_std=_sigma(covariance[35], fallback_angular_speed_std),
    )


def detections_input(message: RangeBearingArray) -> DetectionsInput:
    """One sweep as arrays (validation is the core's)."""
    detections = message.detections
    return DetectionsInput(
        ids=np.array([d.id for d in detections], dtype=np.int64),
        ranges=np.array([d.range for d in detections], dtype=float),
        bearings=np.array([d.bearing for d in detections], dtype=float),
        range_stds=np.array([d.range_std for d in detections], dtype=float),
        bearing_stds=np.array([d.bearing_std for d in detections], dtype=float),
    )


def robot_pose_message(estimate: StepEstimate) -> PoseWithCovarianceStamped:
    """The robot pose in map; the 6x6 covariance holds the x, y, yaw blocks (z, roll, pitch: 0, planar)."""
    x, y, theta = (float(v) for v in estimate.robot_pose)
    message = PoseWithCovarianceStamped(header=map_header(estimate.time_ns))
    message.pose.pose.position = Point(x=x, y=y)
    message.pose.pose.orientation = yaw_quaternion(theta)
    planar = map_frame_covariance(estimate.robot_pose, estimate.robot_covariance)
    covariance = np.zeros((6, 6))
    covariance[np.ix_(ROS_POSE_INDICES, ROS_POSE_INDICES)] = planar
    message.pose.covariance = covariance.ravel().tolist()
    return message


def _agent_state(pedestrian: PedestrianEstimate) -> AgentState:
    velocity = np.zeros(2) if pedestrian.velocity is None else pedestrian.velocity
    heading = math.atan2(velocity[1], velocity[0]) if pedestrian.velocity is not None else 0.0
    return AgentState(
        id=int(pedestrian.pedestrian),
        position=Point(x=float(pedestrian.position[0]), y=float(pedestrian.position[1])),
        velocity=Vector3(x=float(velocity[0]), y=float(velocity[1])),
        heading=heading,
        covariance=np.asarray(pedestrian.position_covariance, dtype=float).ravel().tolist(),
    )


def pedestrians_message(time_ns: int, pedestrians: Sequence[PedestrianEstimate]) -> AgentStateArray:
    """Estimated pedestrians in map: position, velocity (0 if unknown), heading of the velocity, covariance."""
    return AgentStateArray(header=map_header(time_ns), agents=[_agent_state(p) for p in pedestrians])


def landmarks_message(time_ns: int, landmarks: Sequence[LandmarkEstimate]) -> AgentStateArray:
    """The static landmarks in map: position and its marginal covariance; velocity and heading 0 (static)."""
    return AgentStateArray(
        header=map_header(time_ns),
        agents=[
            AgentState(
                id=int(landmark.landmark),
                position=Point(x=float(landmark.position[0]), y=float(landmark.position[1])),
                covariance=np.asarray(landmark.covariance, dtype=float).ravel().tolist(),
            )
            for landmark in landmarks
        ],
    )


LANDMARK_MARKER_SIGMAS = 2.0  # the ellipse marker spans this many sigmas of a landmark's marginal


def landmark_markers(time_ns: int, landmarks: Sequence[LandmarkEstimate]) -> MarkerArray:
    """Clear the previous markers, then per landmark a post (0.2 m wide, 1 m tall) and its 2-sigma ellipse."""
    header = map_header(time_ns)
    markers = [Marker(header=header, action=Marker.DELETEALL)]
    for landmark in landmarks:
        position = Point(x=float(landmark.position[0]), y=float(landmark.position[1]))
        post = Marker(header=header, ns='landmarks', id=int(landmark.landmark), type=Marker.CYLINDER, action=Marker.ADD)
        post.pose.position, post.pose.orientation.w = Point(x=position.x, y=position.y, z=0.5), 1.0
        post.scale = Vector3(x=0.2, y=0.2, z=1.0)
        post.color = ColorRGBA(r=0.4, g=0.4, b=0.45, a=0.9)
        eigenvalues, eigenvectors = np.linalg.eigh(landmark.covariance)
        major, minor = (2.0 * LANDMARK_MARKER_SIGMAS * math.sqrt(max(float(v), 0.0)) for v in eigenvalues[::-1])
        ellipse = Marker(
            header=header, ns='landmark_ellipses', id=int(landmark.landmark), type=Marker.CYLINDER, action=Marker.ADD
        )
        ellipse.pose.position = position
        ellipse.pose.orientation = yaw_quaternion(math.atan2(eigenvectors[1, -1], eigenvectors[0, -1]))
        ellipse.scale = Vector3(x=major, y=minor, z=0.01)
        ellipse.color = ColorRGBA(r=0.2, g=0.5, b=0.9, a=0.4)
        markers += [post, ellipse]
    return MarkerArray(markers=markers)
