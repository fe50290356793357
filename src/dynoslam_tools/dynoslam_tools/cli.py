"""``dynoslam``: the project's command line (launch, record, replay, bench).

Commands that report numbers take ``--json`` and then print one JSON object as the last stdout line.
Every command first prints what it runs with. Arguments, parameter overrides and bags are checked before
anything starts: a bad one is one line on stderr and exit code 2; any other failure is one line and exit
code 1; ``--debug`` (anywhere on the line) shows the traceback instead.
"""

from __future__ import annotations

import argparse
import importlib
import json
import os
import sys
import time
from pathlib import Path
from typing import Any, Callable

from dynoslam_common.models import LEARNED_MODELS, MEASURED_MODELS
from dynoslam_common.parallel import EngineUnavailable, add_engine_arguments, engine_config
from dynoslam_common.readiness import DEFAULT_READY_TIMEOUT_S
from dynoslam_common.ros_env import Discovery
from dynoslam_common.seeds import HELD_OUT_FIRST_SEED, MAIN_JOB_SEED
from dynoslam_experiments.runs import machine
from dynoslam_sim.scenario import Reaction, ScenarioFamily
from dynoslam_tools.arguments import (
    domain_id,
    field_of_view,
    invocation,
    non_negative_float,
    non_negative_int,
    open_probability,
    positive_float,
    positive_int,
    probability,
    set_invocation,
)
from dynoslam_tools.launcher import timestamp
from dynoslam_tools.overrides import UsageError, parameter_overrides

DEFAULT_BAG_DIR = Path('bags')
USAGE_ERROR = 2  # exit code of a bad argument, override or bag (argparse's own)

# Commands whose options and handler live in a module of dynoslam_tools.commands (HELP, add_arguments, run);
# imported only when one of them runs, so torch and pyarrow do not slow every other command down.
PACKAGE_COMMANDS: dict[str, str] = {
    'generate': 'generate',
    'ethucy': 'ethucy',
    'ethucy-sampling': 'ethucy_sampling',
    'train': 'train',
    'card': 'card',
    'report': 'report',
    'bench predictor': 'bench_predictor',
    'graph-eval': 'graph_eval',
    'plot': 'plot',
    'calibrate': 'calibrate',
    'soak': 'soak',
    'compare': 'compare',
    'closed-loop-gap': 'closed_loop_gap',
}
PACKAGE_COMMAND_HELP = {
    'generate': 'generate the simulated pedestrian dataset (Parquet)',
    'ethucy': 'leave-one-scene-out forecasting on ETH/UCY',
    'ethucy-sampling': 'choose the ETH/UCY stochastic GAT sampling on the validation scenes (best of N), store it, '
    'score it',
    'train': 'train the MLP or GAT predictor (or the flow head on the GAT) on a generated dataset (CPU)',
    'card': 'check that a model card reproduces its weights (check), or recompute its metrics (metrics)',
    'report': "regenerate docs/RESULTS.md, docs/figures/*.png and README's results block (about 45 min)",
    'bench predictor': 'forecast latency of every model (stochastic GAT: samples x pedestrians x steps)',
    'graph-eval': 'the node graph (launch --record) over seeded episodes, scored from its bags, against in-process',
    'plot': 'draw a bag: true and estimated agents, forecasts with 2-sigma ellipses, commands (PNG and animation)',
    'calibrate': "fit the stochastic predictor's covariance calibration (model card) and score it on held-out data",
    'soak': 'the node graph at real time for --minutes: episodes, bad input, a predictor and a recorder killed',
    'compare': 'sampling predictors side by side on the test split: ADE/FDE, best of N, coverage, NLL, energy score',
    'closed-loop-gap': 'success of a closed-loop run against a reference on the same seeds, paired per seed, with the '
    'verdict',
}


def _command_module(name: str):
    return importlib.import_module(f'dynoslam_tools.commands.{PACKAGE_COMMANDS[name]}')


def _announce(command: str, args: argparse.Namespace) -> None:
    hidden = ('handler', 'bench_handler', 'bag_handler', 'command', 'target')
    settings = {k: v for k, v in vars(args).items() if k not in hidden}
    print(f'[dynoslam {command}] ' + ', '.join(f'{k}={v}' for k, v in settings.items()), flush=True)


def _emit(result: dict[str, Any], as_json: bool) -> None:
    if as_json:
        print(json.dumps(result, sort_keys=True))
    else:
        for key, value in result.items():
            print(f'{key}: {value}')


def cmd_launch(args: argparse.Namespace) -> int:
    """Run the node graph (simulator, backend, predictor, planner) on one scenario, optionally recorded."""
    from dynoslam_common.ros_env import DISCOVERY_SETTING
    from dynoslam_tools.bag import incomplete
    from dynoslam_tools.launcher import Launcher, ProcessSpec, node_command

    if args.discovery is not None:  # for the launcher's children (and the launcher's own report of it)
        os.environ[DISCOVERY_SETTING] = args.discovery
    if args.domain_id is not None:
        os.environ['ROS_DOMAIN_ID'] = str(args.domain_id)
    if not args.allow_shared_domain:
        from dynoslam_tools.domain_probe import other_graph, probe_timeout_s

        try:
            timeout_s = probe_timeout_s()
        except ValueError as error:
            raise UsageError(str(error)) from None
        if found := other_graph(timeout_s):
            domain = os.environ.get('ROS_DOMAIN_ID', '0') or '0'
            raise UsageError(
                f'another graph is running on ROS_DOMAIN_ID={domain} ({", ".join(found[:3])}): two graphs on one '
                'domain cross-talk; choose another domain with --domain-id N (or ROS_DOMAIN_ID=N), 0-101'
            )
    overrides = parameter_overrides(args.param)
    if not_started := sorted(set(overrides) - set(_nodes(args))):
        raise UsageError(f'override(s) for {not_started}, which this launch does not start (it starts {_nodes(args)})')
    run_name = args.name or f'dynoslam_{timestamp()}_seed{args.seed}'
    bag = args.bag_dir / run_name if args.record else None
    if bag is not None and bag.exists():
        raise UsageError(f'{bag} exists already; choose another --name or --bag-dir')
    recorders, backends = int(bag is not None), int(not args.no_backend)
    sim_parameters = _sim_parameters(args, recorders) | overrides.pop('hsfm_sim', {})
    if str(sim_parameters['wait_for_start']).lower() != 'true':
        raise SystemExit('error: hsfm_sim.wait_for_start is the launcher\'s: the clock starts when every node is ready')
    specs = [
        ProcessSpec(
            'hsfm_sim', node_command('dynoslam_sim.hsfm_sim_node', sim_parameters, False), ends_launch=True,
            ready='its topics matched to the awaited subscribers (recorder, dynamic_slam)', start_on_ready=True,
        )
    ]
    if backends:
        specs += _graph_specs(args, overrides, sim_parameters, recorders)
    if bag is not None:
        record = [sys.executable, '-m', 'dynoslam_tools.cli', 'record', '-o', str(bag), '--ready-after', *_nodes(args)]
        specs.append(
            ProcessSpec('recorder', record, stop_order=1, ready='recording every topic of ' + ', '.join(_nodes(args)))
        )
    launcher = Launcher(specs, args.log_dir / run_name, args.ready_timeout)
    code = launcher.run()
    if bag is not None and (problem := incomplete(bag)) is not None:
        print(f'[dynoslam launch] bag incomplete: {problem}; repair it with `dynoslam bag repair {bag}`', flush=True)
    result = {'exit_code': code, 'logs': str(args.log_dir / run_name), 'bag': str(bag) if bag else None}
    if launcher.error:
        result['error'] = launcher.error
    _emit(result, args.json)
    return code


def _sim_parameters(args: argparse.Namespace, recorders: int) -> dict[str, object]:
    """The simulator's parameters in ``launch``, before the ``-p`` overrides.

    With a planner the autopilot is off: the robot stands until the planner's first command, as the in-process
    loop's does (its first command is a stop). The autopilot drove it blind for the tick before that command
    arrived: on seed 6001 without ids the graph's robot was then 0.3 m further into a crowd the in-process one
    waited for (graph-eval, Dec 24).
    """
    return {
        'seed': args.seed,
        'real_time_factor': args.rate,
        'start_after_subscribers': recorders,  # every topic
        'start_after_sensor_subscribers': recorders + int(not args.no_backend),  # odom and detections
        'wait_for_start': True,  # the clock starts when every node is ready (the launcher's start signal)
        'association': args.association,
        'autopilot': 'mpc_planner' not in _nodes(args),
    }


def _nodes(args: argparse.Namespace) -> list[str]:
    """The nodes ``launch`` starts besides the recorder."""
    if args.no_backend:
        return ['hsfm_sim']
    return ['hsfm_sim', 'dynamic_slam'] + ([] if args.no_predictor else ['motion_predictor']) + (
        [] if args.no_planner else ['mpc_planner'])


def _backend_readers(args: argparse.Namespace, overrides: dict[str, dict[str, object]], recorders: int) -> int:
    """``launcher.backend_readers`` of this launch's nodes and planner overrides."""
    from dynoslam_tools.launcher import backend_readers

    return backend_readers(recorders, not args.no_predictor, not args.no_planner, overrides.get('mpc_planner', {}))


def _graph_specs(
    args: argparse.Namespace, overrides: dict[str, dict[str, object]], sim: dict[str, object], recorders: int
) -> list[Any]:
    """Backend, predictor and planner of ``launch`` (``overrides`` of theirs are consumed)."""
    from dynoslam_common.parameters import load_defaults
    from dynoslam_sim.scenario import generate_scenario
    from dynoslam_tools.launcher import ProcessSpec, node_command

    count = int(sim.get('num_pedestrians', -1))
    sensor = load_defaults('dynoslam_sim', 'hsfm_sim') | sim  # the simulator's parameters as it runs with them
    scenario = generate_scenario(int(sim['seed']), num_pedestrians=count if count >= 0 else None)
    slam_parameters: dict[str, object] = {
        'initial_pose': [float(v) for v in scenario.robot_start],  # the map frame is the simulator's
        'publish_after_subscribers': _backend_readers(args, overrides, recorders),
        'publish_timeout': args.ready_timeout,  # the subscribers are there before the clock starts, never sooner
        'publish_predictions': args.no_predictor,  # else motion_predictor publishes the forecasts
        'association': args.association,  # the sensor's ids, or the backend's own association
        # the sensor's view: without ids, a landmark in it and not seen leaves the map (a phantom post)
        'sensor_range': float(sensor['max_range']), 'sensor_field_of_view': float(sensor['field_of_view']),
        **overrides.pop('dynamic_slam', {}),
    }
    specs = [
        ProcessSpec(
            'dynamic_slam', node_command('dynoslam_backend.dynamic_slam_node', slam_parameters, True),
            ready='subscribed to odom and detections, matched to the simulator',
        )
    ]
    if not args.no_predictor:
        parameters = {
            'model': args.model, 'publish_after_subscribers': recorders, 'publish_timeout': args.ready_timeout,
            **overrides.pop('motion_predictor', {}),
        }
        specs.append(
            ProcessSpec(
                'motion_predictor', node_command('dynoslam_predictor.motion_predictor_node', parameters, True),
                ready=f'model {args.model} loaded and one forecast made; subscribed to the backend',
            )
        )
    if not args.no_planner:  # its first cmd_vel switches the simulator's autopilot off
        parameters = {'goal': [float(v) for v in scenario.robot_goal], **overrides.pop('mpc_planner', {})}
        specs.append(
            ProcessSpec(
                'mpc_planner', node_command('dynoslam_planner.mpc_planner_node', parameters, True),
                ready='NLP built and solved once; subscribed to slam/robot_pose and predictions',
            )
        )
    return specs


def cmd_record(args: argparse.Namespace) -> int:
    """Record topics to a rosbag2/MCAP directory until SIGINT/SIGTERM."""
    from dynoslam_common.node_runner import run_node
    from dynoslam_tools.recorder import BagRecorder

    output = args.output or DEFAULT_BAG_DIR / f'dynoslam_{timestamp()}'
    if output.exists():
        raise UsageError(f'{output} exists already; choose another -o')
    output.parent.mkdir(parents=True, exist_ok=True)
    recorders: list[BagRecorder] = []

    def make() -> BagRecorder:
        recorders.append(BagRecorder(output, args.topics, ready_after=args.ready_after))
        return recorders[0]

    code = run_node(make)
    counts = dict(sorted(recorders[0].counts.items())) if recorders else {}
    _emit({'bag': str(output), 'messages': counts, 'total': sum(counts.values())}, args.json)
    return code


def cmd_replay(args: argparse.Namespace) -> int:
    """Republish a bag with its timing."""
    from dynoslam_common.node_runner import run_node
    from dynoslam_tools.replayer import BagPlayer

    _check_bag(args.bag, args.topics)
    players: list[BagPlayer] = []

    def make() -> BagPlayer:
        players.append(BagPlayer(args.bag, args.rate, args.loop, args.topics, args.wait_for_subscribers))
        return players[0]

    code = run_node(make)
    published = players[0].published if players else 0
    _emit({'bag': str(args.bag), 'published': published, 'loops': players[0].loops if players else 0}, args.json)
    return code


def _check_bag(bag: Path, topics: list[str] | None = None) -> None:
    from dynoslam_tools.bag import BagError, check_bag

    try:
        check_bag(bag, [t if t.startswith('/') else f'/{t}' for t in topics or []])
    except BagError as error:
        raise UsageError(str(error)) from None


def cmd_bag_repair(args: argparse.Namespace) -> int:
    """Rebuild a bag whose recorder did not close it (killed): complete MCAP summary and metadata.yaml."""
    from dynoslam_tools.bag import BagError, repair_bag

    try:
        repaired = repair_bag(args.bag)
    except BagError as error:
        raise UsageError(str(error)) from None
    _check_bag(args.bag)
    result = {'bag': str(args.bag), 'messages': repaired.topics, 'total': repaired.messages,
              'was_closed': not repaired.unclosed, 'original': str(repaired.original)}
    _emit(result, args.json)
    return 0


def cmd_bench_sim(args: argparse.Namespace) -> int:
    """Physics steps per second of the simulator core."""
    from dynoslam_experiments.bench_sim import benchmark

    result = {f'steps_per_s_{n}_pedestrians': round(benchmark(n, args.steps, args.seed)) for n in args.pedestrians}
    report = {'benchmark': 'sim', 'steps': args.steps, 'seed': args.seed, **result, **machine()}
    if args.write:
        _write_report(args.write, 'Simulator throughput (physics steps/s, sensing every tick)', report)
    _emit(report, args.json)
    return 0


def _summary_rows(summary: dict[str, Any], prefix: str = '') -> list[str]:
    """Markdown rows ``| metric | mean | 95 % interval |`` of a stored summary (``records.to_json``), nested
    entries named by their path (``online.robot_rmse``)."""
    rows = []
    for key, value in summary.items():
        name = f'{prefix}{key}'
        if isinstance(value, dict) and 'mean' in value:
            rows.append(f'| {name} | {value["mean"]:.4f} | [{value["low"]:.4f}, {value["high"]:.4f}] |')
        elif isinstance(value, dict) and 'median' in value:
            rows.append(f'| {name} | median {value["median"]:.2f} | p95 {value["p95"]:.2f}, max {value["max"]:.2f} |')
        elif isinstance(value, dict):
            rows += _summary_rows(value, f'{name}.')
        elif isinstance(value, float):
            rows.append(f'| {name} | {value:.4f} | |')
        elif isinstance(value, str):  # a verdict computed from the numbers
            rows.append(f'| {name} | {value} | |')
        elif isinstance(value, list) and len(value) == 2 and all(isinstance(v, float) for v in value):
            rows.append(f'| {name} | | [{value[0]:.4f}, {value[1]:.4f}] |')
    return rows


def _run_settings(run: Any) -> dict[str, Any]:
    """What a ``runs`` result ran with: its experiment, seeds and machine, flat."""
    from dynoslam_common.records import to_json

    stored = to_json(run)
    experiment = stored['experiment'] | {'engine': run.experiment.engine.label}
    settings = {**experiment, **{k: v for k, v in stored.items() if not isinstance(v, dict)}}
    return settings | stored['machine']


def _backend_experiment(args: argparse.Namespace) -> Any:
    """``dynoslam evaluate``'s options as a ``BackendExperiment`` (ValueError on a bad combination)."""
    from dynoslam_experiments.runs import BackendExperiment

    return BackendExperiment(
        prior=args.prior, episodes=args.episodes, seed=args.seed, data=args.data, protocol=args.protocol,
        window=args.window, huber=args.huber, pedestrians=args.pedestrians, field_of_view=args.field_of_view,
        miss_probability=args.miss_probability, workers=args.workers, engine=engine_config(args),
        landmarks=args.landmarks, association=args.association, prior_covariance=args.prior_covariance,
        prior_gate=args.prior_gate, forecaster=args.forecaster, learned_prior_steps=args.learned_prior_steps,
        split=args.split, relinearize_steps=args.relinearize_steps,
    )


def cmd_evaluate(args: argparse.Namespace) -> int:
    """Backend accuracy, consistency, forecasts and timing over seeded episodes, in-process."""
    from dynoslam_experiments.runs import run_backend

    try:
        experiment = _backend_experiment(args)
    except ValueError as error:
        raise SystemExit(f'dynoslam evaluate: {error}') from None
    if experiment.forecasts in LEARNED_MODELS and args.protocol != 'online':
        print('[dynoslam evaluate] learned priors and forecasters: online protocol only (the windowed solver has no '
              'predictor)')
    from dynoslam_common.records import to_json

    _, run = run_backend(experiment)
    summary = {k: v for k, v in to_json(run.summary).items() if k != 'backend'}
    table = '| metric | mean | 95 % interval |\n|---|---|---|\n' + '\n'.join(_summary_rows(summary))
    print(table, file=sys.stderr if args.json else sys.stdout)
    if args.write:
        settings = _run_settings(run) | {'protocols': list(experiment.protocols)}
        forecasts = f', forecasts {args.forecaster}' if args.forecaster else ''
        title = f'Backend evaluation: prior {args.prior}{forecasts}, {args.episodes} episodes'
        _write_report(args.write, title, settings, table)
        _write_run(args.write, run)  # `dynoslam report --tracking-eval FILE.json` renders its tracking section
    if args.json:
        _emit(to_json(run), True)
    return 0


def cmd_bench_backend(args: argparse.Namespace) -> int:
    """Per-update latency for several crowd sizes and memory over a long run."""
    from dynoslam_backend.graph import BackendConfig, MotionPrior
    from dynoslam_experiments.bench_backend import run

    config = BackendConfig(motion_prior=MotionPrior(args.prior))
    report: dict[str, Any] = {'benchmark': 'backend', 'prior': args.prior, 'seed': args.seed}
    # The long run first: memory freed by a larger crowd is not returned to the system and would hide growth.
    report['long_run'] = {'pedestrians': 15, 'steps': args.long_steps, **run(15, args.long_steps, args.seed, config)}
    for count in args.pedestrians:
        report[f'{count}_pedestrians'] = run(count, args.steps, args.seed, config)
    report.update(machine())
    if args.write:
        _write_report(args.write, 'Backend update latency and memory', report)
    _emit(report, args.json)
    return 0


def cmd_closed_loop(args: argparse.Namespace) -> int:
    """Simulator, perception, forecasts and MPC in closed loop over seeded episodes, in-process."""
    from dynoslam_experiments.runs import ClosedLoopExperiment, run_closed_loop

    if args.association == 'none' and args.perception != 'slam':
        raise UsageError('--association none needs --perception slam (ground truth knows every id)')
    experiment = ClosedLoopExperiment(
        perception=args.perception, predictor=args.predictor, episodes=args.episodes, seed=args.seed,
        confidence=args.confidence, mean_only=args.mean_only, workers=args.workers, engine=engine_config(args),
        scenario=ScenarioFamily(args.scenario), reaction=Reaction(args.reaction), pedestrians=args.pedestrians,
        landmarks=args.landmarks, command_delay_ticks=args.command_delay_ticks, association=args.association,
    )
    from dynoslam_common.records import to_json

    _, run = run_closed_loop(experiment)
    table = '| metric | mean | 95 % interval |\n|---|---|---|\n' + '\n'.join(_summary_rows(to_json(run.summary)))
    summary = run.summary
    seeds = '\n'.join(f'{name}: {values or "none"}' for name, values in (
        ('failed seeds', summary.failed_seeds), ('collision seeds', summary.collision_seeds),
        ('timeout seeds', summary.timeout_seeds)))
    print(f'{table}\n\n{seeds}', file=sys.stderr if args.json else sys.stdout)
    if args.write:
        settings = _run_settings(run) | {k: v for k, v in to_json(run.summary).items() if not isinstance(v, dict)}
        forecasts = f'{args.predictor} forecasts' + (' (means only)' if args.mean_only else '')
        crowd = f'{args.scenario} scenario, {args.pedestrians or "1-15"} {args.reaction} pedestrians'
        perception = args.perception + (' (sensor without ids)' if args.association == 'none' else '')
        _write_report(args.write, f'Closed loop: {perception} perception, {forecasts}, {crowd}, '
                      f'{args.episodes} episodes from seed {args.seed}', settings, table)
        _write_run(args.write, run)  # `dynoslam closed-loop-gap RUN.json --reference OTHER.json` pairs two
    if args.json:
        _emit(to_json(run), True)
    return 0


def cmd_bench_planner(args: argparse.Namespace) -> int:
    """MPC solve latency for several crowd sizes."""
    from dynoslam_experiments.bench_planner import run
    from dynoslam_planner.mpc import PlannerConfig

    report: dict[str, Any] = {'benchmark': 'planner', 'seed': args.seed, 'solves': args.solves}
    for count in args.pedestrians:
        report[f'{count}_pedestrians'] = run(count, args.solves, args.seed, PlannerConfig())
    report.update(machine())
    if args.write:
        _write_report(args.write, 'MPC solve latency', report)
    _emit(report, args.json)
    return 0


def _write_report(path: Path, title: str, report: dict[str, Any], table: str = '') -> None:
    """A Markdown page of one result (settings as key/value rows, then ``table``), with its command."""
    path.parent.mkdir(parents=True, exist_ok=True)
    rows = '\n'.join(f'| {key} | {value} |' for key, value in report.items())
    command = ' '.join(['dynoslam', *invocation()])
    path.write_text(
        f'# {title}\n\nWritten by `{command}` on {time.strftime("%Y-%m-%d %H:%M")}; do not edit by hand.\n\n'
        f'| key | value |\n|---|---|\n{rows}\n' + (f'\n{table}\n' if table else '')
    )


def _write_run(page: Path, run: Any) -> None:
    """The whole run (``to_json``) as the JSON beside its page, for the commands that read runs back."""
    from dynoslam_common.records import to_json

    page.with_suffix('.json').write_text(json.dumps(to_json(run), indent=1, default=str) + '\n')


def _report_options(parser: argparse.ArgumentParser) -> None:
    parser.add_argument('--write', type=Path, metavar='FILE.md', help='also write the result as a Markdown page')
    parser.add_argument('--json', action='store_true')


def _episode_options(parser: argparse.ArgumentParser, episodes: int) -> None:
    parser.add_argument('--episodes', type=positive_int, default=episodes)
    parser.add_argument('--seed', type=non_negative_int, default=0,
                        help='first episode seed (episodes use seed, seed+1, ...)')
    parser.add_argument('--workers', type=positive_int, default=1, help='processes (in-process evaluation)')
    add_engine_arguments(parser)


def _run_package_command(args: argparse.Namespace) -> int:
    name = _command_name(args)
    result = _command_module(name).run(args)
    title = PACKAGE_COMMAND_HELP[name]
    if getattr(args, 'write', None):
        _write_report(args.write, title[0].upper() + title[1:], {**result, **machine()})
    _emit(result, getattr(args, 'json', False))
    return 0


def _command_name(args: argparse.Namespace) -> str:
    return args.command if args.command not in ('bench', 'bag') else f'{args.command} {args.target}'


def build_parser(selected: str | None = None) -> argparse.ArgumentParser:
    """The ``dynoslam`` argument parser; a package command gets its options only when ``selected``."""
    parser = argparse.ArgumentParser(prog='dynoslam', description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest='command', required=True)

    def command(name: str, handler: Callable[[argparse.Namespace], int], help_text: str) -> argparse.ArgumentParser:
        p = sub.add_parser(name, help=help_text, description=help_text)
        p.set_defaults(handler=handler)
        return p

    launch = command('launch', cmd_launch, 'run the node graph on one seeded scenario')
    launch.add_argument('--seed', type=int, default=MAIN_JOB_SEED,
                        help=f'scenario seed (default {MAIN_JOB_SEED}: held out, dynoslam_common.seeds.MAIN_JOB_SEED)')
    launch.add_argument(
        '--rate', type=positive_float, default=1.0, help='real-time factor of the simulation (default 1)'
    )
    launch.add_argument('--record', action='store_true', help='record every topic to an MCAP bag')
    launch.add_argument('--no-backend', action='store_true', help='run the simulator without dynamic_slam')
    launch.add_argument(
        '--no-planner', action='store_true', help='run without mpc_planner (the simulator autopilot drives)'
    )
    launch.add_argument(
        '--no-predictor', action='store_true', help='run without motion_predictor (the backend publishes CVM forecasts)'
    )
    launch.add_argument('--association', choices=['ids', 'none'], default='ids',
                        help='none: the simulator gives no ids and dynamic_slam associates the detections itself '
                        '(published ids are its track ids); the same as -p hsfm_sim.association:=none '
                        '-p dynamic_slam.association:=none')
    launch.add_argument('--model', choices=[str(m) for m in MEASURED_MODELS], default='gat_stochastic',
                        help="motion_predictor's model (default gat_stochastic, shipped weights)")
    launch.add_argument('--bag-dir', type=Path, default=DEFAULT_BAG_DIR, help='where bags go (default bags/)')
    launch.add_argument('--log-dir', type=Path, default=Path('log'), help='where node logs go (default log/)')
    launch.add_argument('--name', help='name of the run: bag and log directory (default dynoslam_TIME_seedS)')
    launch.add_argument(
        '-p',
        '--param',
        action='append',
        default=[],
        metavar='NODE.PARAM:=VALUE',
        help='override a node parameter, e.g. -p hsfm_sim.num_pedestrians:=10',
    )
    launch.add_argument(
        '--ready-timeout', type=float, default=DEFAULT_READY_TIMEOUT_S, metavar='S',
        help='seconds every node has to announce readiness before the clock starts, else the launch fails '
        f'(default {DEFAULT_READY_TIMEOUT_S:g})',
    )
    launch.add_argument(
        '--discovery', choices=[d.value for d in Discovery],
        help='DDS discovery range of the nodes (default: DYNOSLAM_DISCOVERY, else localhost); '
        'subnet lets nodes on other hosts of the network join (same ROS_DOMAIN_ID)',
    )
    launch.add_argument('--domain-id', type=domain_id, help='ROS_DOMAIN_ID of the graph (default: the environment\'s)')
    launch.add_argument('--allow-shared-domain', action='store_true',
                        help='start even if another graph\'s simulator streams are on this domain')
    launch.add_argument('--json', action='store_true')

    record = command('record', cmd_record, 'record topics to a rosbag2 directory with MCAP storage')
    record.add_argument('-o', '--output', type=Path, help='bag directory to create (default bags/dynoslam_TIME)')
    record.add_argument('--topics', nargs='*', default=[], help='topics to record (default: all)')
    record.add_argument('--ready-after', nargs='*', default=[], metavar='NODE',
                        help="print the launcher's readiness line once every topic of these nodes is recorded")
    record.add_argument('--json', action='store_true')

    replay = command('replay', cmd_replay, 'republish a recorded bag with its timing')
    replay.add_argument('bag', type=Path)
    replay.add_argument('--rate', type=positive_float, default=1.0, help='playback speed factor (default 1)')
    replay.add_argument('--loop', action='store_true', help='start over at the end (time jumps back)')
    replay.add_argument('--topics', nargs='*', default=[], help='topics to replay (default: all)')
    replay.add_argument(
        '--wait-for-subscribers',
        type=non_negative_int,
        default=0,
        metavar='N',
        help='start once every topic has N subscribers (at most 10 s)',
    )
    replay.add_argument('--json', action='store_true')

    bag_command = command('bag', lambda a: a.bag_handler(a), 'bag tools')
    bag_sub = bag_command.add_subparsers(dest='target', required=True)
    repair = bag_sub.add_parser('repair', help='rebuild a bag its recorder did not close (like ros2 bag reindex)')
    repair.set_defaults(bag_handler=cmd_bag_repair)
    repair.add_argument('bag', type=Path)
    repair.add_argument('--json', action='store_true')

    bench = command('bench', lambda a: a.bench_handler(a), 'benchmarks of the cores')
    bench_sub = bench.add_subparsers(dest='target', required=True)
    sim = bench_sub.add_parser('sim', help='simulator physics steps per second')
    sim.set_defaults(bench_handler=cmd_bench_sim)
    sim.add_argument('--pedestrians', type=non_negative_int, nargs='+', default=[15, 100])
    sim.add_argument('--steps', type=positive_int, default=5000, help='physics steps per measurement')
    sim.add_argument('--seed', type=int, default=0)
    _report_options(sim)
    backend = bench_sub.add_parser('backend', help='backend update latency and memory')
    backend.set_defaults(bench_handler=cmd_bench_backend)
    backend.add_argument('--pedestrians', type=non_negative_int, nargs='+', default=[1, 5, 15, 30, 60])
    backend.add_argument('--steps', type=positive_int, default=300, help='updates per crowd size')
    backend.add_argument(
        '--long-steps', type=positive_int, default=6000, help='updates of the long run (6000 = 10 minutes)'
    )
    backend.add_argument('--prior', choices=['none', 'cvm'], default='cvm')
    backend.add_argument('--seed', type=int, default=0)
    _report_options(backend)

    planner = bench_sub.add_parser('planner', help='MPC solve latency')
    planner.set_defaults(bench_handler=cmd_bench_planner)
    planner.add_argument('--pedestrians', type=non_negative_int, nargs='+', default=[0, 5, 15, 30])
    planner.add_argument('--solves', type=positive_int, default=300, help='solves per crowd size')
    planner.add_argument('--seed', type=int, default=0)
    _report_options(planner)

    closed = command('closed-loop', cmd_closed_loop, 'navigate seeded episodes in closed loop with the MPC')
    _episode_options(closed, episodes=200)
    closed.set_defaults(seed=HELD_OUT_FIRST_SEED)  # held out: no shipped model trained on these episodes
    closed.add_argument('--scenario', choices=[f.value for f in ScenarioFamily], default=ScenarioFamily.RANDOM.value,
                        help='random waypoints, circle crossing (radius 4 m) or two crossing flows')
    closed.add_argument('--pedestrians', type=int, help='crowd size (default: uniform 1-15)')
    closed.add_argument('--reaction', choices=[r.value for r in Reaction], default=Reaction.REACTIVE.value,
                        help='pedestrians react to the robot, ignore it (invisible), or half of them do (mixed)')
    closed.add_argument('--perception', choices=['ground_truth', 'slam'], default='slam')
    closed.add_argument('--predictor', choices=['none', 'cvm', *LEARNED_MODELS], default='cvm',
                        help='forecasts: none, the backend CVM, or a shipped model on the perceived histories')
    closed.add_argument('--confidence', type=open_probability,
                        help="probability mass of each forecast kept clear (default: the planner's, 1 sigma)")
    closed.add_argument('--mean-only', action='store_true',
                        help='learned predictors: plan around the forecast means only (zero covariance)')
    closed.add_argument('--command-delay-ticks', type=non_negative_int, default=1,
                        help='ticks between the state a command is planned from and its effect (default 1: the '
                        'node graph\'s, measured; 0: the idealised loop)')
    closed.add_argument('--landmarks', type=non_negative_int, help="static posts (default the scenario's 8; 0: none)")
    closed.add_argument('--association', choices=['ids', 'none'], default='ids',
                        help='none: detections without ids, associated by the backend (slam perception only)')
    _report_options(closed)

    evaluate = command('evaluate', cmd_evaluate, 'evaluate the backend on seeded simulated episodes')
    _episode_options(evaluate, episodes=100)
    evaluate.add_argument('--prior', choices=['none', 'cvm', *LEARNED_MODELS], default='cvm',
                          help='pedestrian motion prior (learned ones from the shipped weights)')
    evaluate.add_argument('--forecaster', choices=['cvm', *LEARNED_MODELS],
                          help="score this model's forecasts of the estimates instead of the prior's (with --prior "
                          'cvm: the node graph\'s default pipeline, the backend on its CVM prior and the motion '
                          'predictor forecasting its estimates; the estimates are those of --prior cvm alone)')
    evaluate.add_argument('--prior-covariance', choices=['forecast', 'fixed'], default='forecast',
                          help="a learned prior's covariance: a stochastic forecast's first step (forecast), or "
                          "the fixed learned velocity std for every model (fixed)")
    evaluate.add_argument('--prior-gate', type=non_negative_float, default=0.0,
                          help='innovation gate of a learned prior on detected steps (squared Mahalanobis; 0: off; '
                          'recommended: dynoslam_backend.graph.PRIOR_GATE, chi-square(2) 99.9 %%)')
    evaluate.add_argument('--learned-prior-steps', choices=['all', 'undetected'], default='undetected',
                          help='where a learned prior applies: only where the pedestrian is not detected (default; '
                          'detected steps get constant velocity), or every step (graph.LearnedPriorSteps)')
    evaluate.add_argument('--data', type=Path, help="episodes of this dataset's test split instead of simulating")
    evaluate.add_argument('--split', choices=['test', 'train'], default='test',
                          help="with --data: the split's episodes from --seed on (train: to tune the backend on "
                          'episodes no reported figure comes from)')
    evaluate.add_argument('--relinearize-steps', type=positive_int, default=1,
                          help='newest steps whose linearisation points may still move (BackendConfig)')
    evaluate.add_argument('--protocol', choices=['windowed', 'online', 'both'], default='both')
    evaluate.add_argument('--window', type=positive_int, default=20, help='window length in steps')
    evaluate.add_argument(
        '--huber', type=non_negative_float, default=0.0, help='Huber threshold for detections (0: off)'
    )
    evaluate.add_argument('--pedestrians', type=positive_int, help='fixed crowd size (default uniform 1..15)')
    evaluate.add_argument('--field-of-view', type=field_of_view, default=6.283185307179586,
                          help='sensor field of view [rad]')
    evaluate.add_argument('--miss-probability', type=probability, default=0.0)
    evaluate.add_argument('--landmarks', type=non_negative_int, help="static posts (default the scenario's 8; 0: none)")
    evaluate.add_argument('--association', choices=['ids', 'none'], default='ids',
                          help="none: detections without ids, associated by the backend (online protocol)")
    _report_options(evaluate)

    for name, help_text in PACKAGE_COMMAND_HELP.items():
        if name.startswith('bench '):
            package_command = bench_sub.add_parser(name.removeprefix('bench '), help=help_text)
            package_command.set_defaults(bench_handler=_run_package_command)
        else:
            package_command = command(name, _run_package_command, help_text)
        if name == selected:
            _command_module(name).add_arguments(package_command)
            if name.startswith('bench '):
                _report_options(package_command)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``dynoslam``: errors in one line (usage: exit code 2), tracebacks only with ``--debug``."""
    argv = sys.argv[1:] if argv is None else argv
    debug = '--debug' in argv
    argv = [a for a in argv if a != '--debug']
    set_invocation(argv)
    try:
        return _run(argv, debug)
    finally:
        set_invocation([])  # a page written after this command names its own, not this one


def _run(argv: list[str], debug: bool) -> int:
    """Parse ``argv`` and run its command; an error as one line and its exit code."""
    positional = [a for a in argv if not a.startswith('-')]
    args = build_parser(' '.join(positional[:2]) if positional[:1] == ['bench'] else next(iter(positional), None)
                        ).parse_args(argv)
    name = _command_name(args)
    try:
        _announce(name, args)
        return args.handler(args)
    except (UsageError, EngineUnavailable) as error:
        if debug:
            raise
        print(f'dynoslam {name}: error: {error}', file=sys.stderr)
        return USAGE_ERROR
    except Exception as error:  # one line for the user; --debug for the developer
        if debug:
            raise
        from dynoslam_common.throttle import one_line

        print(f'dynoslam {name}: error: {one_line(error)} (run with --debug for the traceback)', file=sys.stderr)
        return 1


if __name__ == '__main__':
    raise SystemExit(main())
