"""What ``runs.run_backend`` and ``runs.run_closed_loop`` return beside the episodes: the run and its summary.

Apart from ``runs`` so that importing the experiment settings (the command line does) does not import the
experiments themselves (GTSAM, CasADi: about 1.2 s).
"""

from __future__ import annotations

from dataclasses import dataclass

from dynoslam_experiments.closed_loop import ClosedLoopSummary
from dynoslam_experiments.runs import BackendExperiment, ClosedLoopExperiment, Machine
from dynoslam_experiments.slam_evaluation import BackendSummary


@dataclass(frozen=True)
class BackendRun:
    """A ``BackendExperiment`` run: what ran, on which episodes and machine, and the summary of its episodes."""

    experiment: BackendExperiment
    episodes_from: str  # a dataset's split, or simulated
    seeds: tuple[int, int]  # first and last
    summary: BackendSummary
    machine: Machine


@dataclass(frozen=True)
class ClosedLoopRun:
    """A ``ClosedLoopExperiment`` run: what ran (with the planner's confidence), and the summary of its episodes."""

    experiment: ClosedLoopExperiment
    confidence: float  # the planner's chance-constraint confidence used
    seeds: tuple[int, int]
    summary: ClosedLoopSummary
    machine: Machine
