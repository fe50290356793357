"""``dynoslam report``: docs/RESULTS.md, docs/figures/*.png and README's results block, from the experiments.

Every number on the page comes from a run made here (test split of the dataset, shipped weights) or from the
paper (its Table I) and its reference code. By job:
``report_references`` (the paper's numbers, the reference's cost, the goals), ``report_runs`` (running the
experiments, their typed results, results.json), ``report_page`` (the page and README's headline); this module
runs the sections and writes the files.
"""

from __future__ import annotations

import argparse
import json
import re
import time
from dataclasses import replace
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from dynoslam_common.parallel import add_engine_arguments, engine_config
from dynoslam_common.seeds import HELD_OUT_FIRST_SEED
from dynoslam_experiments.calibration_report import load_calibration_run
from dynoslam_experiments.report_forecasts import load_forecast_run
from dynoslam_experiments.report_page import headline, model_cards, render
from dynoslam_experiments.report_references import Method
from dynoslam_experiments.report_runs import (
    CLOSED_LOOP_CROWDS,
    CLOSED_LOOP_PERCEPTIONS,
    SECTIONS,
    TABLE_METHODS,
    ClosedLoopCrowd,
    ReportResults,
    ReportSettings,
    Section,
    backend_runs,
    closed_loop_runs,
    cost_runs,
    ethucy_runs,
    load_results,
    make_figures,
    merge_backend_runs,
    merge_closed_loop,
    save_results,
    timed,
)
from dynoslam_experiments.report_tracking import load_tracking_run
from dynoslam_experiments.runs import Machine

README_BEGIN, README_END = '<!-- results:begin -->', '<!-- results:end -->'


def run_report(settings: ReportSettings, reuse: ReportResults | None = None) -> ReportResults:
    """Run the chosen sections, write results.json, RESULTS.md, the figures and README's block.

    With ``reuse`` (an earlier results.json) the sections not chosen are taken from it, with the time each was
    run, so one section (say ETH/UCY after retraining its folds) is re-run without hours of the others; the page
    says which sections ran when.
    """
    times: dict[str, float] = {}
    started = time.monotonic()
    now = datetime.now(UTC).strftime('%Y-%m-%d %H:%M UTC')
    sections = settings.sections
    table1 = backend_runs(settings, False, times) if Section.TABLE1 in sections else None
    degraded = backend_runs(settings, True, times) if Section.DEGRADED in sections else None
    closed_loop = closed_loop_runs(settings, times) if Section.CLOSED_LOOP in sections else None
    cost = timed('cost', times, cost_runs) if Section.COST in sections else None
    figures = []
    if Section.FIGURES in sections:
        figures = timed('figures', times, lambda: make_figures(settings, table1, degraded))
    ethucy = ethucy_runs(times) if Section.ETHUCY in sections else None
    written = {section: now for section in sections}
    if reuse is not None:
        kept = [section for section in SECTIONS if section not in sections]
        table1 = reuse.table1 if Section.TABLE1 in kept else table1
        degraded = reuse.degraded if Section.DEGRADED in kept else degraded
        closed_loop = reuse.closed_loop if Section.CLOSED_LOOP in kept else closed_loop
        cost = reuse.cost if Section.COST in kept else cost
        figures = reuse.figures if Section.FIGURES in kept else figures
        ethucy = reuse.ethucy if Section.ETHUCY in kept else ethucy
        if set(settings.methods) != set(TABLE_METHODS):  # the other methods' rows of a re-run section: reused
            table1 = merge_backend_runs(reuse.table1, table1) if table1 is not None else table1
            degraded = merge_backend_runs(reuse.degraded, degraded) if degraded is not None else degraded
            closed_loop = merge_closed_loop(reuse.closed_loop, closed_loop) if closed_loop is not None else closed_loop
            names = ', '.join(settings.methods)
            for section in (Section.TABLE1, Section.DEGRADED, Section.CLOSED_LOOP):
                if section in sections and section in reuse.written:  # when the other rows ran, and these
                    written[section] = f'{reuse.written[section]}; {names} {now}'
        written = {**{s: t for s, t in reuse.written.items() if s in kept}, **written}
        times = {**{k: v for k, v in reuse.wall_time_s.items() if k != 'total'}, **times}
    results = ReportResults(
        settings=settings,
        machine=Machine.here(),
        table1=table1,
        degraded=degraded,
        closed_loop=closed_loop,
        cost=cost,
        ethucy=ethucy,
        graph_eval=None if settings.graph_eval is None else json.loads(settings.graph_eval.read_text()),
        tracking=[load_tracking_run(path) for path in settings.tracking_eval] or None,
        forecasts=[load_forecast_run(path) for path in settings.forecast_eval] or None,
        calibration=[load_calibration_run(path) for path in settings.calibration_eval] or None,
        wall_time_s={**times, 'total': sum(times.values()) if reuse is not None else time.monotonic() - started},
        figures=list(figures),
        written=written,
    )
    settings.out.mkdir(parents=True, exist_ok=True)
    save_results(settings.out / 'results.json', results)
    page = render(results, figures, model_cards(), now)
    (settings.out / 'RESULTS.md').write_text(page)
    if settings.readme is not None and settings.readme.is_file():
        update_readme(settings.readme, headline(results))
    return results


def update_readme(readme: Path, lines: list[str]) -> None:
    """Replace README's block between the results markers with ``lines``."""
    text = readme.read_text()
    if README_BEGIN not in text or README_END not in text:
        return
    block = '\n'.join([README_BEGIN, *lines, README_END])
    pattern = re.escape(README_BEGIN) + '.*?' + re.escape(README_END)
    readme.write_text(re.sub(pattern, lambda _: block, text, flags=re.S))


# -- command line -------------------------------------------------------------------------------------------


def add_report_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``dynoslam report``."""
    parser.add_argument('--data', type=Path, required=True, help='the generated dataset (its test split is used)')
    parser.add_argument('--out', type=Path, default=Path('docs'), help='where RESULTS.md and figures/ go')
    parser.add_argument('--readme', type=Path, default=Path('README.md'), help='README whose results block to update')
    parser.add_argument('--episodes', type=int, default=500, help='test episodes per backend method (default: all)')
    parser.add_argument('--closed-loop-episodes', type=int, default=20,
                        help='held-out episodes per forecaster, crowd and perception')
    parser.add_argument('--closed-loop-crowds', nargs='+', type=ClosedLoopCrowd.parse,
                        default=list(CLOSED_LOOP_CROWDS), metavar='FAMILY:REACTION:COUNT',
                        help='crowds of the closed-loop section, e.g. circle:invisible:20 flows:mixed:10 '
                        f'random:reactive:any (default: {" ".join(c.option for c in CLOSED_LOOP_CROWDS)})')
    parser.add_argument('--closed-loop-perceptions', nargs='+', choices=CLOSED_LOOP_PERCEPTIONS,
                        default=list(CLOSED_LOOP_PERCEPTIONS), help='the first gives the main tables')
    parser.add_argument('--closed-loop-seed', type=int, default=HELD_OUT_FIRST_SEED,
                        help='first closed-loop seed (default: the first held-out seed)')
    parser.add_argument('--workers', type=int, default=2)
    add_engine_arguments(parser)
    parser.add_argument('--graph-eval', type=Path, metavar='FILE.json',
                        help='section 4b from `dynoslam graph-eval --write FILE.md` (its FILE.json): the node graph '
                        'beside the in-process loop on the same seeds')
    parser.add_argument('--tracking-eval', type=Path, nargs='+', default=[], metavar='FILE.json',
                        help='section 2b from `dynoslam evaluate --association none --write FILE.md` (its FILE.json), '
                        'one per sensing: tracking without ids, CLEAR-MOT and the goals')
    parser.add_argument('--forecast-eval', type=Path, nargs='+', default=[], metavar='FILE.json',
                        help='section 1b from `dynoslam evaluate --prior cvm [--forecaster M] --protocol online '
                        '--write FILE.md` (its FILE.json), one per forecaster (CVM\'s too) and sensing: the forecasts '
                        'of the graph\'s default pipeline, every forecaster on the same estimates, and the goals')
    parser.add_argument('--calibration-eval', type=Path, nargs='+', default=[], metavar='FILE.json',
                        help='section 3c from `dynoslam calibrate --write FILE.md` (its FILE.json), one per model and '
                        'data: the coverage of the split-conformal regions on held-out forecasts, and their goals')
    parser.add_argument('--sections', nargs='*', choices=SECTIONS, default=list(SECTIONS),
                        help='the sections to run (none with --reuse: only re-render, e.g. after a new --graph-eval)')
    parser.add_argument('--reuse', type=Path, metavar='RESULTS.json',
                        help='an earlier run\'s results.json: the sections not in --sections come from it, and so do '
                        'its settings (episodes, crowds, seeds); the page says when each section ran')
    parser.add_argument('--methods', nargs='+', choices=[str(m) for m in TABLE_METHODS],
                        default=[str(m) for m in TABLE_METHODS],
                        help='the motion priors / forecasters the backend and closed-loop sections run (default: '
                        'all); with --reuse the other rows of those sections come from the earlier run')
    parser.add_argument('--json', action='store_true')


def run_report_command(args: argparse.Namespace) -> dict[str, Any]:
    """``dynoslam report``: the results (also written to OUT/results.json); the wall time per part."""
    reuse = None if args.reuse is None else load_results(args.reuse)
    if reuse is None and not args.sections:
        raise SystemExit('dynoslam report: --sections needs at least one section without --reuse')
    settings = ReportSettings(
        data=args.data,
        out=args.out,
        readme=args.readme,
        episodes=args.episodes,
        closed_loop_episodes=args.closed_loop_episodes,
        closed_loop_crowds=tuple(args.closed_loop_crowds),
        closed_loop_perceptions=tuple(args.closed_loop_perceptions),
        closed_loop_seed=args.closed_loop_seed,
        workers=args.workers,
        engine=engine_config(args),
        sections=tuple(Section(section) for section in args.sections),
        graph_eval=args.graph_eval,
        tracking_eval=tuple(args.tracking_eval),
        forecast_eval=tuple(args.forecast_eval),
        calibration_eval=tuple(args.calibration_eval),
        methods=tuple(Method(m) for m in args.methods),
    )
    if reuse is not None:  # the reused sections' settings; what this run decides: sections, inputs, outputs
        settings = replace(reuse.settings, out=settings.out, readme=settings.readme, data=settings.data,
                           workers=settings.workers, engine=settings.engine, sections=settings.sections,
                           graph_eval=settings.graph_eval, tracking_eval=settings.tracking_eval,
                           forecast_eval=settings.forecast_eval, calibration_eval=settings.calibration_eval,
                           methods=settings.methods)
    results = run_report(settings, reuse)
    print('\n'.join(headline(results)))
    return {'out': str(args.out / 'RESULTS.md'), 'wall_time_s': results.wall_time_s}
