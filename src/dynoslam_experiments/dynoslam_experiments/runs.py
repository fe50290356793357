"""The in-process experiments behind ``dynoslam evaluate``, ``closed-loop`` and ``report`` (ROS-free).

Each takes a frozen settings object and returns the per-episode results and their summary, so the command
line and the report run exactly the same code.
"""

from __future__ import annotations

import math
import os
import platform
import sys
from collections.abc import Callable
from dataclasses import asdict, dataclass
from functools import partial
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:  # the experiments import GTSAM and CasADi: only when one runs (the command line imports this)
    from dynoslam_experiments.closed_loop import ClosedLoopEpisode
    from dynoslam_experiments.run_results import BackendRun, ClosedLoopRun
    from dynoslam_experiments.slam_evaluation import EpisodeMetrics

from dynoslam_common.models import LEARNED_MODELS
from dynoslam_common.parallel import LOCAL, EngineConfig, imap_episodes
from dynoslam_common.seeds import HELD_OUT_FIRST_SEED
from dynoslam_sim.scenario import Reaction, ScenarioConfig, ScenarioFamily

FULL_FIELD_OF_VIEW = 2.0 * math.pi
DEGRADED_SENSING = {'field_of_view': 2.0 * math.pi / 3.0, 'miss_probability': 0.3}  # 120°, 30 % misses


def scenario_config(landmarks: int | None, **fields: Any) -> ScenarioConfig:
    """A ``ScenarioConfig`` of ``fields``; ``landmarks`` None keeps the scenario's default number of posts."""
    return ScenarioConfig(**fields, **({} if landmarks is None else {'landmarks': landmarks}))


@dataclass(frozen=True)
class Machine:
    """Where a figure was measured."""

    machine: str  # architecture
    processor: str  # CPU model name
    cpus: int
    python: str

    @classmethod
    def here(cls) -> Machine:
        cpu = platform.processor() or platform.machine()
        try:
            with open('/proc/cpuinfo') as info:
                cpu = next((line.split(':', 1)[1].strip() for line in info if line.startswith('model name')), cpu)
        except OSError:
            pass
        return cls(platform.machine(), cpu, os.cpu_count() or 1, platform.python_version())


def shipped_weights() -> str:
    """Which shipped simulated weights a figure used: each ``<model>.pt``'s SHA-256 prefix and its card's commit.

    Pages written before and after a retraining look alike; this line tells them apart (found without importing
    torch: the command line reads it for every page).
    """
    import hashlib
    import importlib.util
    import json

    spec = importlib.util.find_spec('dynoslam_predictor')
    if spec is None or not spec.submodule_search_locations:
        return 'unknown'
    directory = Path(next(iter(spec.submodule_search_locations))) / 'weights'
    parts = []
    for network in sorted({model.network for model in LEARNED_MODELS}):  # one file per network, both rollouts
        weights, card = directory / f'{network}.pt', directory / f'{network}.json'
        if not weights.is_file():
            continue
        commit = json.loads(card.read_text()).get('commit', '?') if card.is_file() else '?'
        digest = hashlib.sha256(weights.read_bytes()).hexdigest()[:12]
        parts.append(f'{network}.pt {digest} (card commit {str(commit)[:7]})')
    return ', '.join(parts) or 'none'


def machine() -> dict[str, Any]:
    """``Machine.here()`` as a dict, and the shipped weights (``shipped_weights``), for the JSON reports and pages."""
    return asdict(Machine.here()) | {'weights': shipped_weights()}


def map_with_progress[T](
    function: Callable[[int], T], seeds: list[int], workers: int, label: str, engine: EngineConfig = LOCAL
) -> list[T]:
    """``function`` over the seeds, in order, on ``workers`` processes of ``engine``, with a progress bar on stderr."""
    from tqdm import tqdm

    episodes = imap_episodes(function, seeds, workers, engine)
    return list(tqdm(episodes, total=len(seeds), desc=label, unit='episode', file=sys.stderr))


@dataclass(frozen=True)
class BackendExperiment:
    """``dynoslam evaluate``: a motion prior over seeded episodes (simulated, or a dataset's test or train split)."""

    prior: str = 'cvm'
    episodes: int = 100
    seed: int = 0  # the first seed; with ``data``, the first of ``split``'s seeds from this one on
    data: Path | None = None
    split: str = 'test'  # with ``data``: 'test', or 'train' to tune on episodes no figure is reported from
    protocol: str = 'both'  # windowed, online or both (learned priors: online only)
    window: int = 20
    huber: float = 0.0
    pedestrians: int | None = None
    field_of_view: float = FULL_FIELD_OF_VIEW
    miss_probability: float = 0.0
    workers: int = 1
    engine: EngineConfig = LOCAL  # where the workers run (the results do not depend on it)
    landmarks: int | None = None  # static posts; None: the scenario's default (8), 0: none
    association: str = 'ids'  # ids: the sensor's; none: no ids, the backend associates (CLEAR-MOT scored)
    prior_covariance: str = 'forecast'  # a learned prior's covariance (``priors.PriorCovariance``)
    prior_gate: float = 0.0  # innovation gate of a learned prior (``BackendConfig.prior_gate``; 0: off)
    learned_prior_steps: str = 'undetected'  # where a learned prior applies (``graph.LearnedPriorSteps``)
    relinearize_steps: int = 1  # newest steps whose linearisation points may move (as BackendConfig's default)
    # the model whose forecasts of the estimates are scored, when it is not the prior: with prior 'cvm' this is the
    # node graph's default pipeline (the backend's own CVM prior, the motion predictor forecasting its estimates)
    forecaster: str | None = None

    def __post_init__(self) -> None:
        if self.forecaster is not None and self.prior in LEARNED_MODELS and self.forecaster != self.prior:
            raise ValueError(
                f'forecaster {self.forecaster!r} with the learned prior {self.prior!r}: a learned prior is its own '
                "forecaster (the forecasts' first step is the prior); choose prior 'cvm' or 'none'"
            )

    @property
    def forecasts(self) -> str:
        """The model whose forecasts are scored: ``forecaster``, else the prior's (CVM for 'none' and 'cvm')."""
        return self.forecaster or self.prior

    @property
    def protocols(self) -> tuple[str, ...]:
        protocols = ('windowed', 'online') if self.protocol == 'both' else (self.protocol,)
        # the windowed protocol has no predictor (a learned prior is its own forecaster) and no association
        online_only = self.forecasts in LEARNED_MODELS or self.association == 'none'
        return ('online',) if online_only else protocols


def run_backend(experiment: BackendExperiment) -> tuple[list[EpisodeMetrics], BackendRun]:
    """Per-episode results and their summary (settings, metrics with 95 % intervals, machine)."""
    from dynoslam_backend.graph import BackendConfig, LearnedPriorSteps, MotionPrior
    from dynoslam_experiments.run_results import BackendRun
    from dynoslam_experiments.slam_evaluation import EvaluationConfig, evaluate_episode, summarize
    from dynoslam_sim.sensors import Association, SensorConfig

    learned = experiment.prior in LEARNED_MODELS
    sensors = SensorConfig(
        field_of_view=experiment.field_of_view, miss_probability=experiment.miss_probability,
        association=Association(experiment.association),
    )
    prior = MotionPrior.LEARNED if learned else MotionPrior(experiment.prior)
    config = EvaluationConfig(
        backend=BackendConfig(motion_prior=prior, window_steps=experiment.window, huber_k=experiment.huber,
                              prior_gate=experiment.prior_gate,
                              learned_prior_steps=LearnedPriorSteps(experiment.learned_prior_steps),
                              relinearize_steps=experiment.relinearize_steps),
        sensors=sensors,
        num_pedestrians=experiment.pedestrians,
        protocols=experiment.protocols,
        scenario=scenario_config(experiment.landmarks),
    )
    seeds = list(range(experiment.seed, experiment.seed + experiment.episodes))
    load_recording, make_forecaster = None, None
    if experiment.data:
        from dynoslam_experiments.dataset import load_recording, split_seeds

        seeds = [seed for seed in split_seeds(experiment.data, experiment.split) if seed >= experiment.seed]
        seeds = seeds[: experiment.episodes]
        if not seeds:
            raise ValueError(f'{experiment.data}: no {experiment.split} episode from seed {experiment.seed} on')
        load_recording = partial(load_recording, experiment.data, sensors=sensors)
    if experiment.forecasts in LEARNED_MODELS:  # the learned prior, or a learned forecaster beside the CVM prior
        from dynoslam_backend.priors import PriorConfig, PriorCovariance
        from dynoslam_experiments.slam_priors import make_learned_forecaster

        priors = PriorConfig(covariance=PriorCovariance(experiment.prior_covariance))
        make_forecaster = partial(make_learned_forecaster, experiment.forecasts, priors=priors)
    episode = partial(evaluate_episode, config=config, make_forecaster=make_forecaster, load_recording=load_recording)
    label = f'evaluate {experiment.prior}' + (f', forecasts {experiment.forecaster}' if experiment.forecaster else '')
    results = map_with_progress(episode, seeds, experiment.workers, label, experiment.engine)
    source = 'simulated (go-to-goal robot)'
    if experiment.data:
        source = f'dataset {experiment.data} ({experiment.split} split)'
    return results, BackendRun(experiment, source, (seeds[0], seeds[-1]), summarize(results, config.backend),
                               Machine.here())


@dataclass(frozen=True)
class ClosedLoopExperiment:
    """``dynoslam closed-loop``: simulator, perception, forecasts and MPC over seeded episodes.

    Seeds start at ``HELD_OUT_FIRST_SEED`` (6000) by default: outside the dataset every shipped model was trained
    (0-5499) and selected (5500-5999) on.
    """

    perception: str = 'slam'
    predictor: str = 'cvm'  # none, cvm or a learned model
    episodes: int = 200
    seed: int = HELD_OUT_FIRST_SEED
    scenario: ScenarioFamily = ScenarioFamily.RANDOM
    reaction: Reaction = Reaction.REACTIVE
    pedestrians: int | None = None  # None: the scenario's uniform 1-15
    confidence: float | None = None  # None: the planner's default
    mean_only: bool = False  # learned forecasts without their covariance
    workers: int = 1
    engine: EngineConfig = LOCAL  # where the workers run (the results do not depend on it)
    landmarks: int | None = None  # static posts; None: the scenario's default (8), 0: none
    command_delay_ticks: int = 1  # ticks between the state a command is planned from and its effect (the graph's)
    association: str = 'ids'  # ids: the sensor's; none: no ids, the backend associates (slam perception only)
    predictor_node: bool = False
    """True: the forecasts are the motion_predictor node's model on the perceived histories, CVM's too (what the
    graph's planner gets: CVM from the last displacement, its covariance from the acceleration density alone);
    False: ``predictor`` 'cvm' is the backend's own CVM forecast (its velocity estimate and propagated covariance,
    what the graph publishes without a predictor). graph-eval compares the graph with True."""


def run_closed_loop(experiment: ClosedLoopExperiment) -> tuple[list[ClosedLoopEpisode], ClosedLoopRun]:
    """Per-episode outcomes and their summary."""
    from dynoslam_common.agent_ids import Association
    from dynoslam_experiments.closed_loop import ClosedLoopConfig, run_episode, summarize
    from dynoslam_experiments.run_results import ClosedLoopRun
    from dynoslam_planner.mpc import PlannerConfig

    planner = PlannerConfig() if experiment.confidence is None else PlannerConfig(confidence=experiment.confidence)
    learned = experiment.predictor in LEARNED_MODELS or (experiment.predictor_node and experiment.predictor == 'cvm')
    config = ClosedLoopConfig(
        perception=experiment.perception,
        predictor='learned' if learned else experiment.predictor,
        planner=planner,
        scenario=scenario_config(experiment.landmarks, family=experiment.scenario, reaction=experiment.reaction),
        command_delay_ticks=experiment.command_delay_ticks,
        pedestrians=experiment.pedestrians,
        association=Association(experiment.association),
    )
    make_forecaster = None
    if learned:
        from dynoslam_experiments.slam_priors import make_planner_forecaster

        make_forecaster = partial(make_planner_forecaster, experiment.predictor, mean_only=experiment.mean_only)
    seeds = list(range(experiment.seed, experiment.seed + experiment.episodes))
    episode = partial(run_episode, config=config, make_forecaster=make_forecaster)
    label = f'closed-loop {experiment.predictor} {experiment.perception} {experiment.scenario}/{experiment.reaction}'
    label += ' (no ids)' if config.association is Association.NONE else ''
    results = map_with_progress(episode, seeds, experiment.workers, label, experiment.engine)
    return results, ClosedLoopRun(experiment, planner.confidence, (seeds[0], seeds[-1]), summarize(results),
                                  Machine.here())
