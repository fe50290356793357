"""Position histories of the estimated pedestrians on the estimates' time grid (ROS-free).

The ``motion_predictor`` node feeds it every ``slam/pedestrians`` message. Bad input never raises: a
repeated or older stamp, a stamp off the grid, a non-finite position or a pedestrian that vanished are
handled here and reported as warnings the node logs.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Mapping

import numpy as np

from dynoslam_common.padding import padded
from dynoslam_predictor.interface import History


class HistoryBuffer:
    """The last ``length`` positions of every pedestrian (and of the robot) seen at consecutive steps of ``dt``."""

    def __init__(self, length: int, dt: float, grid_tolerance: float = 0.25) -> None:
        if length < 2 or dt <= 0.0:
            raise ValueError(f'need length >= 2 and dt > 0, got {length} and {dt}')
        self.length, self.dt_ns = length, round(dt * 1e9)
        self.tolerance_ns = round(grid_tolerance * dt * 1e9)
        self.tracks: dict[int, deque[np.ndarray]] = {}
        self.robot: deque[np.ndarray] = deque(maxlen=length)
        self.time_ns: int | None = None

    def clear(self) -> None:
        self.tracks.clear()
        self.robot.clear()
        self.time_ns = None

    def add(
        self, time_ns: int, positions: Mapping[int, np.ndarray], robot: np.ndarray | None
    ) -> tuple[bool, list[str]]:
        """Append one step: (False if it was ignored, warnings). Only the pedestrians present keep a history."""
        warnings = []
        if self.time_ns is not None:
            gap = time_ns - self.time_ns
            if gap == 0:
                return False, [f'repeated stamp {time_ns * 1e-9:.3f} s ignored']
            if gap < 0 or abs(gap - self.dt_ns) > self.tolerance_ns:
                what = 'time jumped back' if gap < 0 else f'a gap of {gap * 1e-9:.3f} s'
                warnings.append(f'{what} at {time_ns * 1e-9:.3f} s: histories restarted')
                self.clear()
        self.time_ns = time_ns
        tracks: dict[int, deque[np.ndarray]] = {}
        for pedestrian, position in positions.items():
            position = np.asarray(position, dtype=float)
            if position.shape != (2,) or not np.isfinite(position).all():
                warnings.append(f'pedestrian {pedestrian}: non-finite or malformed position, its history restarts')
                continue
            tracks[pedestrian] = self.tracks.get(pedestrian, deque(maxlen=self.length))
            tracks[pedestrian].append(position)
        self.tracks = tracks  # a vanished pedestrian's history is dropped
        if robot is not None and np.isfinite(robot).all():
            self.robot.append(np.asarray(robot, dtype=float))
        else:
            self.robot.clear()
        return True, warnings

    def history(self, dt: float) -> tuple[list[int], History | None]:
        """The pedestrians with at least two positions and their NaN-padded history (None if there are none)."""
        ids = sorted(p for p, track in self.tracks.items() if len(track) >= 2)
        if not ids:
            return [], None
        positions = padded([np.array(self.tracks[p]) for p in ids], self.length)
        robot = padded([np.array(self.robot)], self.length)[0] if len(self.robot) >= 2 else None
        return ids, History(positions, dt, robot)


def history_length(predictor: object) -> int:
    """Positions of history a predictor reads: a learned model's feature history H + 1 (the flow head's: that of
    the frozen GAT it is conditioned on); 2 for CVM."""
    net = getattr(predictor, 'net', None)
    if net is None:
        return 2
    encoder = getattr(net, 'encoder', net)  # ``flow.FlowNet`` holds its ``MotionNet`` as ``encoder``
    return encoder.config.features.history + 1
