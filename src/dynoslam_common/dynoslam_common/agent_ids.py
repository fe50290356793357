"""The id ranges of what the sensor reports (one source for the simulator, the backend and the evaluation).

- pedestrians: 1, 2, ... (index + 1; the robot is 0);
- pedestrian tracks of the backend's own association (detections without ids): ``TRACK_ID_BASE``, +1, ...;
- static landmarks (posts): ``LANDMARK_ID_BASE`` + index;
- clutter (false detections): ``CLUTTER_ID_BASE``, +1, ..., a fresh id for every false detection.
"""

from __future__ import annotations

import enum

TRACK_ID_BASE = 100_000
LANDMARK_ID_BASE = 500_000
CLUTTER_ID_BASE = 1_000_000


class Association(enum.StrEnum):
    """What the sensor knows of the identity of what it detects (the simulator's sensor, the backend's input)."""

    IDS = 'ids'  # every detection carries its agent's id (the paper's sensor)
    NONE = 'none'  # no ids (all 0): the backend associates the detections itself (tracks from TRACK_ID_BASE)
