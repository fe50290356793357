"""Section 1b of the report (the forecasts of the graph's default pipeline) from hand-made evaluate runs: the
ratios, the same-estimates check and every goal's verdict follow the numbers."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import pytest
from test_report_page import CVM_LM, CVM_PRED, MACHINE, interval, results, summary

from dynoslam_common.metrics import IDEAL_COVERAGE
from dynoslam_common.records import to_json
from dynoslam_experiments.report_forecasts import (
    by_sensing,
    forecast_goal_checks,
    forecast_headline,
    forecasts_section,
    load_forecast_run,
    same_estimates,
)
from dynoslam_experiments.report_page import goal_checks, headline
from dynoslam_experiments.report_references import Method
from dynoslam_experiments.run_results import BackendRun
from dynoslam_experiments.runs import DEGRADED_SENSING, BackendExperiment
from dynoslam_experiments.slam_evaluation import Horizon


def run(forecaster: str | None, pred_scale: float, coverage_off: float = 0.0, robot: float = 0.07,
        prior: str = 'cvm', degraded: bool = False) -> BackendRun:
    """An evaluate run of ``forecaster`` beside the CVM prior: Pred RMSE ``pred_scale`` x CVM's."""
    pred = {h: pred_scale * v for h, v in CVM_PRED.items()}
    coverage = {k: v + coverage_off for k, v in IDEAL_COVERAGE.items()}
    backend = summary(pred, interval(CVM_LM), coverage)
    backend = replace(backend, online=replace(backend.online, robot_rmse=interval(robot)))
    sensing = DEGRADED_SENSING if degraded else {}
    experiment = BackendExperiment(prior=prior, forecaster=forecaster, protocol='online', **sensing)
    return BackendRun(experiment, 'hand-made', (5500, 5509), backend, MACHINE)


def runs(meets: bool) -> list[BackendRun]:
    stochastic = 0.7 if meets else 0.8
    return [
        run(None, 1.0),
        run('gat', stochastic if meets else 0.78),  # the deterministic GAT: better than the stochastic one's mean
        run('gat_stochastic', stochastic, 0.0 if meets else 0.1),
        run(None, 1.0, degraded=True),
        run('gat_stochastic', 0.9, degraded=True),
    ]


@pytest.mark.parametrize('meets', [True, False])
def test_every_forecast_goal_follows_the_numbers(meets: bool) -> None:
    checks = forecast_goal_checks(runs(meets))
    assert len(checks) == 2 + 1 + 6  # two horizons, the mean against the deterministic GAT, 3 levels x 2 horizons
    assert all(check.met is meets for check in checks), [c for c in checks if c.met is not meets]
    assert checks[1].measured == ('0.700 ×' if meets else '0.800 ×')  # 2 s, from the full-sensing runs only
    assert checks[2].measured == ('0.980 vs 0.980 m (bound 0.980)' if meets else '1.120 vs 1.092 m (bound 1.092)')
    expected = ['39.3 %', '39.3 %', '86.5 %', '86.5 %', '98.9 %', '98.9 %'] if meets else \
        ['49.3 %', '49.3 %', '96.5 %', '96.5 %', '108.9 %', '108.9 %']
    assert [c.measured for c in checks[3:]] == expected
    assert "(online, the graph's default backend: CVM prior)" in checks[0].goal


def test_forecasts_of_different_estimates_decide_nothing() -> None:
    """A forecaster run whose backend estimated other states (another robot RMSE: not the CVM prior's estimates)
    makes the section say so and leaves every goal unrun."""
    mixed = runs(True)
    mixed[2] = run('gat_stochastic', 0.7, robot=0.09)
    full = by_sensing(mixed)['full']
    assert not same_estimates(full) and same_estimates(by_sensing(mixed)['degraded'])
    assert all(check.met is None and check.measured == 'not run' for check in forecast_goal_checks(mixed))
    page = '\n'.join(forecasts_section(mixed))
    assert 'Same estimates in every row: **no: the rows forecast different estimates**.' in page
    assert 'Same estimates in every row: yes.' in page  # the degraded table


def test_the_section_tables_each_sensing_with_ratios_to_cvm() -> None:
    page = '\n'.join(forecasts_section(runs(True)))
    assert '### Full sensing: 10 episodes, seeds 5500–5509' in page
    assert '### Degraded sensing: 10 episodes, seeds 5500–5509' in page
    rows = [line for line in page.splitlines() if line.startswith('| stochastic GAT |')]
    assert len(rows) == 2
    cells = [c.strip() for c in rows[0].strip('|').split('|')]
    assert cells[3:5] == ['0.700', '0.700'] and cells[5] == '39.3 / 86.5 / 98.9 %'
    assert [c.strip() for c in rows[1].strip('|').split('|')][3:5] == ['0.900', '0.900']
    assert '| CVM |' in page and '| deterministic GAT |' in page


def test_a_run_not_on_the_cvm_prior_is_refused(tmp_path: Path) -> None:
    good, bad = tmp_path / 'good.json', tmp_path / 'bad.json'
    good.write_text(json.dumps(to_json(run('gat_stochastic', 0.7))))
    bad.write_text(json.dumps(to_json(run(None, 0.7, prior='gat_stochastic'))))
    assert load_forecast_run(good).experiment.forecaster == 'gat_stochastic'
    with pytest.raises(ValueError, match="not the graph's default 'cvm'"):
        load_forecast_run(bad)
    with pytest.raises(ValueError, match='a learned prior is its own forecaster'):
        BackendExperiment(prior='gat', forecaster='gat_stochastic')
    assert BackendExperiment(prior='cvm', forecaster='gat').protocols == ('online',)
    assert BackendExperiment(prior='cvm').forecasts == 'cvm'


def test_the_experiments_and_the_command_line_default_to_the_backends_learned_prior_steps() -> None:
    from dynoslam_backend.graph import BackendConfig
    from dynoslam_tools.cli import build_parser

    default = BackendConfig().learned_prior_steps.value
    assert BackendExperiment().learned_prior_steps == default
    assert build_parser().parse_args(['evaluate']).learned_prior_steps == default
    relinearize = BackendConfig().relinearize_steps  # the light module cannot import it: the same literal
    assert BackendExperiment().relinearize_steps == relinearize
    assert build_parser().parse_args(['evaluate']).relinearize_steps == relinearize
    assert build_parser().parse_args(['evaluate']).split == BackendExperiment().split == 'test'


def test_the_report_adds_the_section_goals_to_its_goal_table() -> None:
    base = results(True)
    with_forecasts = replace(base, forecasts=runs(False))
    added = goal_checks(with_forecasts)[len(goal_checks(base)):]
    assert len(added) == 9 and all(check.met is False for check in added)
    assert Method.GAT_STOCHASTIC.label in added[0].goal and Horizon.ONE_S.label in added[0].goal


@pytest.mark.parametrize('meets', [True, False])
def test_the_readme_headline_quotes_the_graphs_forecasts_with_their_verdicts(meets: bool) -> None:
    line = forecast_headline(runs(meets))
    verdict = 'yes' if meets else 'no'
    assert f'stochastic GAT {0.7 * 1.4 if meets else 0.8 * 1.4:.3f} m, {0.7 if meets else 0.8:.3f} × CVM' in line
    assert f'(goal ≤ 0.75 × CVM: {verdict})' in line and f'(ideal 86.5 ± 3 %: {verdict})' in line
    assert line in headline(replace(results(True), forecasts=runs(meets)))
    mixed = runs(True)
    mixed[2] = run('gat_stochastic', 0.7, robot=0.09)  # other estimates: no line
    assert forecast_headline(mixed) is None and forecast_headline([]) is None


def test_the_page_names_the_inputs_its_sections_were_rendered_from() -> None:
    from dynoslam_experiments.report_page import render

    base = results(True)
    settings = replace(base.settings, graph_eval=Path('g.json'), forecast_eval=(Path('a.json'), Path('b.json')))
    page = render(replace(base, settings=settings, forecasts=runs(True)), [], [], '2026-01-01 00:00 UTC')
    written = page.splitlines()[2]
    assert written.startswith('Written by `dynoslam report --data /data/sim')
    assert '--graph-eval g.json --forecast-eval a.json b.json`' in written and '--tracking-eval' not in written
    assert "## 1b. Forecasts of the graph's default pipeline" in page
