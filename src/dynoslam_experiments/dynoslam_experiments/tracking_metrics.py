"""CLEAR-MOT (Bernardin and Stiefelhagen, 2008) of the backend's own tracks against the true pedestrians, and
the association's precision and recall per detection.

CLEAR-MOT, per step: the ground-truth objects are the pedestrians the sensor could see at the step (within its
range and field of view; a detection the sensor randomly missed is still an object, the tracker is expected to
bridge it), the hypotheses are the tracks the tracker reports. A true pedestrian's correspondence of the last
step is kept while within ``threshold``; the others are matched by the assignment minimising the summed
distances (``linear_sum_assignment``) within ``threshold`` (0.5 m, the CLEAR evaluations' distance for people
on the ground plane). A true pedestrian matched to another track than the last one it was matched to (also
after a gap) is an ID switch (mismatch). MOTA = 1 - (misses + false positives + ID switches) / objects, summed
over the steps; MOTP = mean distance of the matches. A false track is a track matched in fewer than half the
steps it was reported (clutter, or a ghost).

Start-up: the simulator's pedestrians stand still at t = 0 and need about 1 s to reach walking speed; until a
track has visibly moved it cannot be told from a post and is not reported. ``startup_steps`` splits the
counts there, so that the share of the errors made while the crowd starts is visible (``mota_after_startup``
scores the steps from then on; ``mota`` stays the whole episode's, the figure the goal is on).

Association precision / recall (``AssociationLinks``), per detection of a true pedestrian: a true link joins
a detection to the same pedestrian's previous detection (at any earlier step), a link the tracker made joins
a detection to the previous detection it gave the same id; recall = true links the tracker kept (same id) /
true links, precision = links the tracker made that join one pedestrian / links it made (either end a
pedestrian's). A track promoted to a landmark keeps its identity (its landmark id continues its track id).
"""

from __future__ import annotations

import math
from collections import defaultdict
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import linear_sum_assignment

from dynoslam_common.agent_ids import LANDMARK_ID_BASE

STARTUP_STEPS = 10  # 1 s at 10 Hz: the simulator's pedestrians start from rest


@dataclass(frozen=True)
class MotMetrics:
    """CLEAR-MOT of one episode."""

    mota: float  # NaN without any true object
    motp: float  # [m], NaN without any match
    id_switches: int
    false_tracks: int
    objects: int  # true object-steps
    matches: int
    misses: int
    false_positives: int
    startup_objects: int = 0  # of ``objects``, in the first ``STARTUP_STEPS`` steps
    startup_errors: int = 0  # misses + false positives + ID switches there
    mota_after_startup: float = math.nan  # MOTA of the steps after the start-up; NaN without an object there


@dataclass
class ClearMot:
    """Accumulates one episode step by step."""

    threshold: float = 0.5  # [m]
    startup_steps: int = STARTUP_STEPS
    steps: int = 0
    objects: int = 0
    matches: int = 0
    misses: int = 0
    false_positives: int = 0
    id_switches: int = 0
    distance: float = 0.0
    startup_objects: int = 0
    startup_errors: int = 0
    current: dict[int, int] = field(default_factory=dict)  # true id -> track id, last step
    last_track: dict[int, int] = field(default_factory=dict)  # true id -> track it was last matched to
    reported: dict[int, int] = field(default_factory=lambda: defaultdict(int))  # track -> steps reported
    matched: dict[int, int] = field(default_factory=lambda: defaultdict(int))  # track -> steps matched

    def add(self, truth: dict[int, np.ndarray], tracks: dict[int, np.ndarray]) -> None:
        """One step: true positions by true id, reported track positions by track id (both map frame)."""
        errors_before = self.misses + self.false_positives + self.id_switches
        self.objects += len(truth)
        for track in tracks:
            self.reported[track] += 1
        pairs = {
            t: h for t, h in self.current.items()
            if t in truth and h in tracks and np.linalg.norm(truth[t] - tracks[h]) < self.threshold
        }
        free_truth = [t for t in truth if t not in pairs]
        free_tracks = [h for h in tracks if h not in pairs.values()]
        if free_truth and free_tracks:
            cost = np.array([[np.linalg.norm(truth[t] - tracks[h]) for h in free_tracks] for t in free_truth])
            rows, columns = linear_sum_assignment(np.where(cost < self.threshold, cost, 1e9))
            pairs |= {free_truth[r]: free_tracks[c] for r, c in zip(rows, columns, strict=True)
                      if cost[r, c] < self.threshold}
        for true_id, track in pairs.items():
            if true_id in self.last_track and self.last_track[true_id] != track:
                self.id_switches += 1
            self.last_track[true_id] = track
            self.matched[track] += 1
            self.distance += float(np.linalg.norm(truth[true_id] - tracks[track]))
        self.matches += len(pairs)
        self.misses += len(truth) - len(pairs)
        self.false_positives += len(tracks) - len(pairs)
        self.current = pairs
        if self.steps < self.startup_steps:
            self.startup_objects += len(truth)
            self.startup_errors += self.misses + self.false_positives + self.id_switches - errors_before
        self.steps += 1

    def result(self) -> MotMetrics:
        errors = self.misses + self.false_positives + self.id_switches
        later_objects = self.objects - self.startup_objects
        return MotMetrics(
            mota=1.0 - errors / self.objects if self.objects else float('nan'),
            motp=self.distance / self.matches if self.matches else float('nan'),
            id_switches=self.id_switches,
            false_tracks=sum(1 for t, n in self.reported.items() if self.matched.get(t, 0) < 0.5 * n),
            objects=self.objects,
            matches=self.matches,
            misses=self.misses,
            false_positives=self.false_positives,
            startup_objects=self.startup_objects,
            startup_errors=self.startup_errors,
            mota_after_startup=1.0 - (errors - self.startup_errors) / later_objects if later_objects else math.nan,
        )


@dataclass(frozen=True)
class AssociationScore:
    """Association precision and recall of one episode (pedestrians' detections)."""

    precision: float  # NaN without a link made
    recall: float  # NaN without a true link
    true_links: int
    links_made: int


def is_pedestrian(agent: int) -> bool:
    """A true agent id of a pedestrian (not a post, not clutter, not unknown)."""
    return 0 < agent < LANDMARK_ID_BASE


@dataclass
class AssociationLinks:
    """Accumulates the links of one episode sweep by sweep (see the module's docstring)."""

    true_links: int = 0
    kept: int = 0
    links_made: int = 0
    correct: int = 0
    id_of: dict[int, int] = field(default_factory=dict)  # true agent -> the id its last detection got
    agent_of: dict[int, int] = field(default_factory=dict)  # id given -> the true agent of its last detection

    def add(self, agents: np.ndarray, ids: np.ndarray, promoted: dict[int, int] | None = None) -> None:
        """One sweep: the true agent of each detection and the id the tracker gave it (same order);
        ``promoted`` the tracks that became landmarks at this sweep (old id -> landmark id)."""
        for old, new in (promoted or {}).items():  # the landmark continues its track
            if old in self.agent_of:
                self.agent_of[new] = self.agent_of.pop(old)
            self.id_of = {agent: new if given == old else given for agent, given in self.id_of.items()}
        for agent, given in zip(np.asarray(agents).tolist(), np.asarray(ids).tolist(), strict=True):
            if is_pedestrian(agent) and agent in self.id_of:
                self.true_links += 1
                self.kept += self.id_of[agent] == given
            if given in self.agent_of and (is_pedestrian(agent) or is_pedestrian(self.agent_of[given])):
                self.links_made += 1
                self.correct += self.agent_of[given] == agent
            self.id_of[agent] = given
            self.agent_of[given] = agent

    def result(self) -> AssociationScore:
        return AssociationScore(
            precision=self.correct / self.links_made if self.links_made else math.nan,
            recall=self.kept / self.true_links if self.true_links else math.nan,
            true_links=self.true_links,
            links_made=self.links_made,
        )
