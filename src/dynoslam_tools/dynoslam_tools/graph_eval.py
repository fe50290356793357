"""``dynoslam graph-eval``: the real node graph (separate processes, DDS, real time) over seeded episodes.

Each episode is ``dynoslam launch --seed S --record`` run as a subprocess, exactly as a user runs it, recorded to a
bag and scored from that bag alone (:mod:`dynoslam_experiments.graph_scoring`). The same seeds then run through the
in-process closed loop (SLAM perception, the same model), and both are printed side by side with the goals'
verdicts. Default seeds start at ``HELD_OUT_FIRST_SEED``: no shipped model has seen them.

CPU time per node: the launcher's children are this command's grandchildren, which it cannot ``wait4``; their
``/proc/<pid>/stat`` (user + system time) is sampled every ``CPU_SAMPLE_PERIOD_S`` until they exit, so a node's
figure misses at most its last sample period. ``total`` is exact: ``wait4`` of the launch, which has reaped them
all (launcher, nodes and recorder together).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import re
import signal
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import asdict, replace
from pathlib import Path
from typing import Any

from dynoslam_common.models import MEASURED_MODELS
from dynoslam_common.parameters import load_defaults
from dynoslam_common.seeds import HELD_OUT_FIRST_SEED
from dynoslam_experiments.bag_episode import read_bag
from dynoslam_experiments.graph_scoring import (
    EpisodeSpec,
    GraphEpisode,
    comparison_table,
    goals,
    in_process_episode_row,
    in_process_row,
    paired_gap,
    score_episode,
    summarize,
)
from dynoslam_experiments.runs import ClosedLoopExperiment, machine, run_closed_loop
from dynoslam_experiments.speed_probe import measure as measure_speed
from dynoslam_sim.scenario import generate_scenario
from dynoslam_tools.arguments import invocation, page_command
from dynoslam_tools.overrides import parameter_overrides

CPU_SAMPLE_PERIOD_S = 0.05
MODELS = tuple(str(m) for m in MEASURED_MODELS)
STARTED = re.compile(r'\[launch\] started (\S+) \(pid (\d+)\)')
ECHOED = ('[launch]', 'episode ended')  # launch output lines repeated on stderr (all of it goes to the log)


def add_graph_eval_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument('--episodes', type=int, default=20)
    parser.add_argument('--seed', type=int, default=HELD_OUT_FIRST_SEED,
                        help=f'first seed (default {HELD_OUT_FIRST_SEED}: held out from every shipped model)')
    parser.add_argument('--model', choices=MODELS, default='gat_stochastic', help="motion_predictor's model")
    parser.add_argument('--rate', type=float, default=1.0, help='real-time factor of the simulation (default 1)')
    parser.add_argument('--association', choices=['ids', 'none'], default='ids',
                        help="none: a sensor without ids, the backend associates (the launch's and the in-process "
                        "loop's; scored from ground truth, which needs no estimated id)")
    parser.add_argument('--out', type=Path, help='keep bags and logs here (default: a temporary directory)')
    parser.add_argument('-p', '--param', action='append', default=[], metavar='NODE.PARAM:=VALUE',
                        help='node parameter override passed to every launch (the in-process loop ignores them)')
    parser.add_argument('--no-in-process', action='store_true', help='skip the in-process comparison')
    parser.add_argument('--write', type=Path, dest='page', metavar='FILE.md',
                        help='also write the comparison as a Markdown page')
    parser.add_argument('--json', action='store_true', help='print one JSON object (everything) as the last line')


def _cpu_seconds(pid: int) -> float | None:
    """User + system CPU time of a running (or zombie) process, None once it is gone."""
    try:
        fields = Path(f'/proc/{pid}/stat').read_text().rsplit(')', 1)[1].split()
    except (OSError, IndexError):
        return None
    return (int(fields[11]) + int(fields[12])) / os.sysconf('SC_CLK_TCK')


class _LaunchWatcher:
    """Reads the launch's output into its log, learns the nodes' pids, samples their CPU time."""

    def __init__(self, process: subprocess.Popen, log: Path) -> None:
        self.process = process
        self.log = log
        self.pids: dict[str, int] = {}
        self.cpu_s: dict[str, float] = {}
        self.last_line = ''
        self.done = threading.Event()
        self.lock = threading.Lock()
        self.reader = threading.Thread(target=self._read, daemon=True)
        self.sampler = threading.Thread(target=self._sample, daemon=True)
        self.reader.start()
        self.sampler.start()

    def _read(self) -> None:
        with self.log.open('w') as log:
            for line in self.process.stdout:
                log.write(line)
                if match := STARTED.search(line):
                    with self.lock:
                        self.pids[match.group(1)] = int(match.group(2))
                if any(text in line for text in ECHOED):
                    print(line, end='', file=sys.stderr, flush=True)
                if line.strip():
                    self.last_line = line.strip()

    def _sample(self) -> None:
        while not self.done.wait(CPU_SAMPLE_PERIOD_S):
            with self.lock:
                pids = dict(self.pids)
            for name, pid in pids.items():
                seconds = _cpu_seconds(pid)
                if seconds is not None:
                    self.cpu_s[name] = max(seconds, self.cpu_s.get(name, 0.0))

    def finish(self) -> None:
        self.done.set()
        self.sampler.join()
        self.reader.join(timeout=5.0)


def launch_command(seed: int, args: argparse.Namespace, directory: Path) -> list[str]:
    """The ``dynoslam launch`` of one episode: recorded, bag and logs under ``directory``."""
    return [
        sys.executable, '-m', 'dynoslam_tools.cli', 'launch', '--seed', str(seed), '--record', '--rate',
        str(args.rate), '--model', args.model, '--association', args.association, '--bag-dir', str(directory / 'bags'),
        '--log-dir', str(directory / 'logs'), '--name', f'seed{seed}', '--json',
        *(a for item in args.param for a in ('-p', item)),
    ]


def node_parameters(package: str, node: str, overrides: dict[str, dict[str, str]]) -> dict[str, Any]:
    """A node's parameters in effect: its YAML defaults (the single source) with the launch's overrides."""
    return {**load_defaults(package, node), **overrides.get(node, {})}


def episode_spec(seed: int, overrides: dict[str, dict[str, str]]) -> EpisodeSpec:
    """Goal (the scenario's), goal radius (the simulator's) and forecast age bound (the planner's) of a seed."""
    sim = node_parameters('dynoslam_sim', 'hsfm_sim', overrides)
    planner = node_parameters('dynoslam_planner', 'mpc_planner', overrides)
    count = int(sim['num_pedestrians'])
    scenario = generate_scenario(seed, num_pedestrians=count if count >= 0 else None)
    goal = (float(scenario.robot_goal[0]), float(scenario.robot_goal[1]))
    return EpisodeSpec(seed, goal, float(sim['goal_radius']), float(planner['max_forecast_age']))


def run_graph_episode(seed: int, args: argparse.Namespace, directory: Path) -> GraphEpisode:
    """Launch, record and score one episode; CPU per node and wall time attached."""

    overrides = parameter_overrides(args.param)
    spec = episode_spec(seed, overrides)
    episode_s = float(node_parameters('dynoslam_sim', 'hsfm_sim', overrides)['max_duration'])
    (directory / 'logs').mkdir(parents=True, exist_ok=True)
    started = time.monotonic()
    process = subprocess.Popen(
        launch_command(seed, args, directory), stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
        stdin=subprocess.DEVNULL, text=True, env={**os.environ, 'PYTHONUNBUFFERED': '1'},
    )
    watcher = _LaunchWatcher(process, directory / 'logs' / f'seed{seed}.launch.log')
    # A hung launch is stopped (SIGINT: it stops its nodes, the bag is kept) after start-up and ten times the
    # episode's wall time; an episode without a time limit (max_duration <= 0) gets none.
    limit_s = 120.0 + 10.0 * episode_s / max(args.rate, 1e-3) if episode_s > 0 else math.inf
    timer = threading.Timer(limit_s, lambda: process.send_signal(signal.SIGINT))
    if math.isfinite(limit_s):
        timer.start()
    try:
        _, status, usage = os.wait4(process.pid, 0)
    finally:
        timer.cancel()
    process.returncode = os.waitstatus_to_exitcode(status)  # reaped here: Popen must not wait for it again
    wall_s = time.monotonic() - started
    watcher.finish()
    bag = directory / 'bags' / f'seed{seed}'
    if not (bag / 'metadata.yaml').is_file():
        raise RuntimeError(f'seed {seed}: the launch (exit {process.returncode}) left no bag; see {watcher.log}: '
                           f'{watcher.last_line}')
    cpu = {**watcher.cpu_s, 'total': usage.ru_utime + usage.ru_stime}
    return replace(score_episode(read_bag(bag), spec), cpu_s=cpu, wall_s=wall_s, exit_code=process.returncode)


def in_process_experiment(args: argparse.Namespace) -> ClosedLoopExperiment:
    """The in-process twin of graph-eval's episodes: SLAM perception, the launch's association, and the forecasts
    of the motion_predictor's model, also for CVM (the backend's own CVM forecast differs: velocity node against
    the last displacement)."""
    return ClosedLoopExperiment(
        perception='slam', predictor=args.model, episodes=args.episodes, seed=args.seed, association=args.association,
        predictor_node=True,
    )


def _in_process(args: argparse.Namespace) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    """The in-process closed loop on the same seeds (SLAM perception, the same model: the predictor node's, CVM
    too): its summary row and its episodes' rows."""
    episodes, run = run_closed_loop(in_process_experiment(args))
    return in_process_row(run.summary), [in_process_episode_row(e) for e in episodes]


def run_graph_eval(args: argparse.Namespace) -> dict[str, Any]:
    """Every episode through the graph, then in-process; the side-by-side table, the goals, the page."""
    if args.episodes < 1:
        raise SystemExit('error: --episodes must be >= 1')
    if args.param and not args.no_in_process:
        print('[graph-eval] note: the in-process loop runs without the -p overrides', file=sys.stderr)
    temporary = None if args.out else tempfile.TemporaryDirectory(prefix='graph_eval_')
    directory = args.out or Path(temporary.name)
    speed = {'machine speed before': measure_speed().describe()}  # real-time figures need the host's speed beside
    try:
        episodes = []
        for seed in range(args.seed, args.seed + args.episodes):
            print(f'[graph-eval] episode {len(episodes) + 1}/{args.episodes}: seed {seed}', file=sys.stderr,
                  flush=True)
            episodes.append(run_graph_episode(seed, args, directory))
            row = episodes[-1].as_row()
            print(f'[graph-eval] seed {seed}: ' + ', '.join(f'{k}={_short(row[k])}' for k in _HEADLINE),
                  file=sys.stderr, flush=True)
    finally:
        if temporary is not None:
            temporary.cleanup()
    speed['machine speed after'] = measure_speed().describe()
    graph = summarize(episodes)
    in_process, in_process_rows = (None, []) if args.no_in_process else _in_process(args)
    checks = goals(graph, in_process)
    table = comparison_table(graph, in_process)
    verdicts = '\n'.join(f'- {check.describe()}' for check in checks)
    rows = [e.as_row() for e in episodes]
    paired = None if in_process is None else paired_gap(rows, in_process_rows)
    by_seed = 'not run' if paired is None else '\n'.join(paired.describe())
    print(f'{table}\n\nGoals:\n{verdicts}\n\nSeed by seed:\n{by_seed}', file=sys.stderr if args.json else sys.stdout,
          flush=True)
    if args.page:
        _write_page(args, table, verdicts, by_seed, rows, speed)
    result: dict[str, Any] = {
        'episodes': args.episodes, 'seeds': [args.seed, args.seed + args.episodes - 1], 'model': args.model,
        'rate': args.rate, 'association': args.association, 'bags': str(args.out / 'bags') if args.out else None,
        'goals': {check.name: check.verdict.value for check in checks},
    }
    result['paired'] = None if paired is None else {**asdict(paired), 'systematic': paired.systematic}
    full = {**result, 'graph': graph, 'in_process': in_process, 'per_episode': rows,
            'in_process_per_episode': in_process_rows, **speed, **machine()}
    if args.page:  # beside the page, everything: `dynoslam report --graph-eval FILE.json` renders section 4b
        stored = {key: value for key, value in full.items() if key != 'bags'}  # no path of this machine in the repo
        args.page.with_suffix('.json').write_text(json.dumps(stored, indent=1, default=str) + '\n')
    return full if args.json else result


_HEADLINE = ('success', 'collision', 'min_distance', 'time_to_goal', 'planner_ticks', 'forecast_age_p95_ms',
             'stale_share', 'wall_s', 'exit_code')


def _short(value: object) -> str:
    return f'{value:.3g}' if isinstance(value, float) and math.isfinite(value) else str(value)


def _write_page(
    args: argparse.Namespace, table: str, verdicts: str, by_seed: str, rows: list[dict[str, Any]],
    speed: dict[str, str],
) -> None:
    columns = [k for k in rows[0] if k != 'cpu_s']
    nodes = sorted({n for r in rows for n in r['cpu_s']})
    header = '| ' + ' | '.join([*columns, *(f'CPU {n} [s]' for n in nodes)]) + ' |'
    lines = [header, '|' + '---|' * (len(columns) + len(nodes))]
    for row in rows:
        cells = [_short(row[k]) for k in columns] + [_short(row['cpu_s'].get(n, math.nan)) for n in nodes]
        lines.append('| ' + ' | '.join(cells) + ' |')
    settings = '\n'.join(f'| {k} | {v} |' for k, v in {
        'model': args.model, 'rate': args.rate, 'seeds': f'{args.seed}..{args.seed + args.episodes - 1}',
        'association': args.association, 'overrides': ' '.join(args.param) or 'none', **speed, **machine(),
    }.items())
    command = page_command(invocation())
    args.page.parent.mkdir(parents=True, exist_ok=True)
    args.page.write_text(
        f'# Node graph against the in-process closed loop ({args.model}, {args.episodes} episodes)\n\n'
        f'Written by `{command}` on {time.strftime("%Y-%m-%d %H:%M")}; do not edit by hand. Real-time figures '
        'depend on the machine and its load.\n\n| setting | value |\n|---|---|\n'
        f'{settings}\n\n{table}\n\n## Goals\n\n{verdicts}\n\n## Seed by seed\n\n{by_seed}\n\n## Episodes\n\n'
        + '\n'.join(lines) + '\n'
    )
