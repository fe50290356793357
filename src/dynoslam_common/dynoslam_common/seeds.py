"""Which episode seeds are for what: the dataset's splits, and the held-out seeds of closed-loop evaluation.

The shipped dataset (``dynoslam generate``, 6000 episodes from seed 0) splits its seeds 11/12 : 1/12
(``dynoslam_experiments.dataset.split_ranges``): every shipped model is trained on ``TRAIN_SEEDS`` and
selected / scored offline on ``TEST_SEEDS``. A closed-loop figure on those seeds scores a model on the very
episodes (initial conditions, waypoints, sensor noise) it was fitted to, so every closed-loop experiment and
the report start at ``HELD_OUT_FIRST_SEED``: seeds no shipped model has seen.
"""

from __future__ import annotations

TRAIN_SEEDS = range(0, 5500)
"""Training split of the shipped dataset (seeds 0-5499)."""
TEST_SEEDS = range(5500, 6000)
"""Test split of the shipped dataset (seeds 5500-5999): offline scores, model selection."""
HELD_OUT_FIRST_SEED = 6000
"""First seed outside the dataset: closed-loop (and graph) evaluation uses seeds from here on."""
MAIN_JOB_SEED = 6004
"""The default scenario of ``dynoslam launch`` and so of ``make run``, the main job (random waypoints, 14
reactive pedestrians).

Why not seed 0, the default until 2026-12-16: seed 0 is a training episode of every shipped model, and its
outcome is chaotic. In-process (SLAM, stochastic GAT, the planner of commit 0a80b26) it reaches its goal with a
command delay of 0 or 1 tick (7.0 / 7.4 s) and times out with 2 or 3; the graph reached it in 1 of 3 runs at
d4c801f (7.3 s) and in 3 of 7 before. A single run of such an episode shows the timing jitter of the
machine, not the graph. The rule: the first held-out seed with a crowd (at least 10 pedestrians, two thirds
of the scenario's 15) that reaches its goal without a collision at command delays 0-3 with times to goal within
1 s of each other. Measured on seeds 6000-6019 at d4c801f: 6004 (14 pedestrians, 5.0 / 5.2 / 5.5 / 5.7 s; at
0a80b26 5.0 / 5.2 / 5.5 / 5.6 s, and `make run` reached it at 5.1 s in 3 of 3 runs); before it, 6000
and 6001 collide or fail at some delay, 6002 (9 pedestrians) varies from 8.0 to 15.9 s, 6003 has 6 pedestrians.
Re-checked on Dec 24, once the in-process loop planned around the node's pedestrians (``DynamicSlam.confirmed``):
6004 4.8 / 5.0 / 5.3 / 5.4 s, 6000 and 6001 still collide at some delay, 6002 varies from 6.8 to 15.6 s.
This is a choice of demonstration, not a figure: the rate over unselected held-out seeds is graph-eval's
(docs/results/graph_eval.md).
"""
