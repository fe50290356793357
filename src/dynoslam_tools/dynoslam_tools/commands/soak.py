"""``dynoslam soak``: the node graph at real time for ``--minutes``, bad input on 1 % of sweeps, a predictor and a
recorder killed; crashes, memory growth, real-time factor, forecast freshness, the killed recorder's bag."""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from dynoslam_common.readiness import DEFAULT_READY_TIMEOUT_S
from dynoslam_common.seeds import HELD_OUT_FIRST_SEED
from dynoslam_tools.arguments import invocation, non_negative_float, page_command, positive_float, probability
from dynoslam_tools.soak import INJECTION_PROBABILITY, WARM_UP_S, goals, render_page
from dynoslam_tools.soak_run import SAMPLE_PERIOD_S, Soak, SoakConfig


def _fraction(text: str) -> float:
    value = float(text)
    if not value < 1.0:
        raise argparse.ArgumentTypeError(f'a fraction of the run below 1 (negative: no kill), got {text}')
    return value


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument('--minutes', type=positive_float, default=30.0, help='soak duration (default 30)')
    parser.add_argument('--seed', type=int, default=HELD_OUT_FIRST_SEED,
                        help=f'first episode seed, then one more per episode (default {HELD_OUT_FIRST_SEED}: held out)')
    parser.add_argument('--model', choices=('cvm', 'mlp', 'gat', 'gat_stochastic'), default='gat_stochastic',
                        help="motion_predictor's model")
    parser.add_argument('--predictor-kill-at', type=_fraction, default=0.4, metavar='FRACTION',
                        help='SIGKILL the predictor (restarted at once) at this fraction of the run (default 0.4)')
    parser.add_argument('--recorder-kill-at', type=_fraction, default=0.6, metavar='FRACTION',
                        help='SIGKILL the recorder (a new one records the rest) at this fraction (default 0.6)')
    parser.add_argument('--inject', type=probability, default=INJECTION_PROBABILITY, metavar='P',
                        help=f'probability of a bad message after a sweep (default {INJECTION_PROBABILITY:g})')
    parser.add_argument('--sample-period', type=positive_float, default=SAMPLE_PERIOD_S, metavar='S',
                        help=f'memory sampling period (default {SAMPLE_PERIOD_S:g} s)')
    parser.add_argument('--warm-up', type=non_negative_float, default=WARM_UP_S, metavar='S',
                        help=f'memory growth counts from this long after each process start (default {WARM_UP_S:g})')
    parser.add_argument('--ready-timeout', type=positive_float, default=DEFAULT_READY_TIMEOUT_S, metavar='S')
    parser.add_argument('--out', type=Path, help='keep logs and bags here (default: a temporary directory)')
    parser.add_argument('--write', type=Path, dest='page', metavar='FILE.md', help='also write the result page')
    parser.add_argument('--json', action='store_true', help='print one JSON object (everything) as the last line')


def run(args: argparse.Namespace) -> dict[str, Any]:
    temporary = None if args.out else tempfile.TemporaryDirectory(prefix='soak_')
    directory = args.out or Path(temporary.name)
    config = SoakConfig(
        minutes=args.minutes, seed=args.seed, model=args.model, predictor_kill_at=args.predictor_kill_at,
        recorder_kill_at=args.recorder_kill_at, injection_probability=args.inject,
        sample_period_s=args.sample_period, warm_up_s=args.warm_up, ready_timeout_s=args.ready_timeout,
        directory=directory,
    )
    try:
        result = Soak(config).run()
    finally:
        if temporary is not None:
            temporary.cleanup()
    checks = goals(result)
    print('Goals:\n' + '\n'.join(f'- {c.describe()}' for c in checks), file=sys.stderr if args.json else sys.stdout,
          flush=True)
    if args.page:
        args.page.parent.mkdir(parents=True, exist_ok=True)
        args.page.write_text(render_page(result, checks, page_command(invocation()), time.strftime('%Y-%m-%d %H:%M')))
        args.page.with_suffix('.json').write_text(json.dumps(result.to_json(), indent=1, default=str) + '\n')
    summary = {
        'episodes': result.episode_counts(), 'crashes': [e.process for e in result.crashes],
        'real_time_factor': round(result.real_time_factor, 4), 'injected': sum(result.injected.values()),
        'goals': {c.name: c.verdict.value for c in checks},
    }
    return {**summary, 'result': result.to_json()} if args.json else summary
