"""``dynoslam``: the project's command line (launch, record, replay, bench).

Commands that report numbers take ``--json`` and then print one JSON object as the last stdout line.
Every command first prints what it runs with.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path
from typing import Any, Callable

from dynoslam_tools.launcher import timestamp

DEFAULT_BAG_DIR = Path('bags')


def _announce(command: str, args: argparse.Namespace) -> None:
    settings = {k: v for k, v in vars(args).items() if k not in ('handler', 'bench_handler', 'command', 'target')}
    print(f'[dynoslam {command}] ' + ', '.join(f'{k}={v}' for k, v in settings.items()), flush=True)


def _emit(result: dict[str, Any], as_json: bool) -> None:
    if as_json:
        print(json.dumps(result, sort_keys=True))
    else:
        for key, value in result.items():
            print(f'{key}: {value}')


def _parameter_overrides(items: list[str]) -> dict[str, dict[str, str]]:
    """``NODE.PARAM:=VALUE`` items -> {node: {param: value}}."""
    overrides: dict[str, dict[str, str]] = {}
    for item in items:
        key, sep, value = item.partition(':=')
        node, dot, name = key.partition('.')
        if not (sep and dot and node and name):
            raise SystemExit(f'error: parameter override {item!r} is not NODE.PARAM:=VALUE')
        overrides.setdefault(node, {})[name] = value
    return overrides


def cmd_launch(args: argparse.Namespace) -> int:
    """Run the node graph on one scenario, optionally recording every topic."""
    from dynoslam_tools.launcher import Launcher, ProcessSpec, node_command

    overrides = _parameter_overrides(args.param)
    run_name = args.name or f'dynoslam_{timestamp()}_seed{args.seed}'
    sim_parameters: dict[str, object] = {'seed': args.seed, 'real_time_factor': args.rate}
    bag = args.bag_dir / run_name if args.record else None
    if bag is not None and bag.exists():
        raise SystemExit(f'error: {bag} exists already; choose another --name or --bag-dir')
    if bag is not None:
        sim_parameters['start_after_subscribers'] = 1  # the recorder
    sim_parameters.update(overrides.pop('hsfm_sim', {}))
    if overrides:
        raise SystemExit(f'error: unknown node(s) in overrides: {sorted(overrides)} (known: hsfm_sim)')
    specs = [
        ProcessSpec('hsfm_sim', node_command('dynoslam_sim.hsfm_sim_node', sim_parameters, False), ends_launch=True)
    ]
    if bag is not None:
        specs.append(
            ProcessSpec(
                'recorder', [sys.executable, '-m', 'dynoslam_tools.cli', 'record', '-o', str(bag)], stop_order=1
            )
        )
    code = Launcher(specs, args.log_dir / run_name).run()
    result = {'exit_code': code, 'logs': str(args.log_dir / run_name), 'bag': str(bag) if bag else None}
    _emit(result, args.json)
    return code


def cmd_record(args: argparse.Namespace) -> int:
    """Record topics to a rosbag2/MCAP directory until SIGINT/SIGTERM."""
    from dynoslam_tools.node_runner import run_node
    from dynoslam_tools.recorder import BagRecorder

    output = args.output or DEFAULT_BAG_DIR / f'dynoslam_{timestamp()}'
    output.parent.mkdir(parents=True, exist_ok=True)
    recorders: list[BagRecorder] = []

    def make() -> BagRecorder:
        recorders.append(BagRecorder(output, args.topics))
        return recorders[0]

    code = run_node(make)
    counts = dict(sorted(recorders[0].counts.items())) if recorders else {}
    _emit({'bag': str(output), 'messages': counts, 'total': sum(counts.values())}, args.json)
    return code


def cmd_replay(args: argparse.Namespace) -> int:
    """Republish a bag with its timing."""
    from dynoslam_tools.node_runner import run_node
    from dynoslam_tools.replayer import BagPlayer

    players: list[BagPlayer] = []

    def make() -> BagPlayer:
        players.append(BagPlayer(args.bag, args.rate, args.loop, args.topics, args.wait_for_subscribers))
        return players[0]

    code = run_node(make)
    published = players[0].published if players else 0
    _emit({'bag': str(args.bag), 'published': published, 'loops': players[0].loops if players else 0}, args.json)
    return code


def cmd_bench_sim(args: argparse.Namespace) -> int:
    """Physics steps per second of the simulator core."""
    from dynoslam_sim.bench import benchmark

    result = {f'steps_per_s_{n}_pedestrians': round(benchmark(n, args.steps, args.seed)) for n in args.pedestrians}
    report = {'benchmark': 'sim', 'steps': args.steps, 'seed': args.seed, **result, **_machine()}
    if args.write:
        _write_report(args.write, 'Simulator throughput (physics steps/s, sensing every tick)', report)
    _emit(report, args.json)
    return 0


def _write_report(path: Path, title: str, report: dict[str, Any]) -> None:
    """A Markdown page of one result, with the command and the machine that produced it."""
    path.parent.mkdir(parents=True, exist_ok=True)
    rows = '\n'.join(f'| {key} | {value} |' for key, value in report.items())
    command = ' '.join(['dynoslam', *sys.argv[1:]])
    path.write_text(
        f'# {title}\n\nWritten by `{command}` on {time.strftime("%Y-%m-%d %H:%M")}; do not edit by hand.\n\n'
        f'| key | value |\n|---|---|\n{rows}\n'
    )


def _machine() -> dict[str, Any]:
    return {
        'machine': platform.machine(),
        'processor': _cpu_model(),
        'cpus': os.cpu_count(),
        'python': platform.python_version(),
    }


def _cpu_model() -> str:
    with open('/proc/cpuinfo') as cpuinfo:
        return next((line.split(':', 1)[1].strip() for line in cpuinfo if line.startswith('model name')), 'unknown')


def build_parser() -> argparse.ArgumentParser:
    """The ``dynoslam`` argument parser."""
    parser = argparse.ArgumentParser(prog='dynoslam', description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest='command', required=True)

    def command(name: str, handler: Callable[[argparse.Namespace], int], help_text: str) -> argparse.ArgumentParser:
        p = sub.add_parser(name, help=help_text, description=help_text)
        p.set_defaults(handler=handler)
        return p

    launch = command('launch', cmd_launch, 'run the node graph on one seeded scenario')
    launch.add_argument('--seed', type=int, default=0, help='scenario seed (default 0)')
    launch.add_argument('--rate', type=float, default=1.0, help='real-time factor of the simulation (default 1)')
    launch.add_argument('--record', action='store_true', help='record every topic to an MCAP bag')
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
    launch.add_argument('--json', action='store_true')

    record = command('record', cmd_record, 'record topics to a rosbag2 directory with MCAP storage')
    record.add_argument('-o', '--output', type=Path, help='bag directory to create (default bags/dynoslam_TIME)')
    record.add_argument('--topics', nargs='*', default=[], help='topics to record (default: all)')
    record.add_argument('--json', action='store_true')

    replay = command('replay', cmd_replay, 'republish a recorded bag with its timing')
    replay.add_argument('bag', type=Path)
    replay.add_argument('--rate', type=float, default=1.0, help='playback speed factor (default 1)')
    replay.add_argument('--loop', action='store_true', help='start over at the end (time jumps back)')
    replay.add_argument('--topics', nargs='*', default=[], help='topics to replay (default: all)')
    replay.add_argument(
        '--wait-for-subscribers',
        type=int,
        default=0,
        metavar='N',
        help='start once every topic has N subscribers (at most 10 s)',
    )
    replay.add_argument('--json', action='store_true')

    bench = command('bench', lambda a: a.bench_handler(a), 'benchmarks of the cores')
    bench_sub = bench.add_subparsers(dest='target', required=True)
    sim = bench_sub.add_parser('sim', help='simulator physics steps per second')
    sim.set_defaults(bench_handler=cmd_bench_sim)
    sim.add_argument('--pedestrians', type=int, nargs='+', default=[15, 100])
    sim.add_argument('--steps', type=int, default=5000, help='physics steps per measurement')
    sim.add_argument('--seed', type=int, default=0)
    sim.add_argument('--write', type=Path, metavar='FILE.md', help='also write the result as a Markdown page')
    sim.add_argument('--json', action='store_true')
    return parser


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``dynoslam``."""
    args = build_parser().parse_args(argv)
    _announce(args.command if args.command != 'bench' else f'bench {args.target}', args)
    return args.handler(args)


if __name__ == '__main__':
    raise SystemExit(main())
