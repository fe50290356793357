"""``dynoslam report`` on one generated test episode: every table, the figures, results.json, README's block."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import pytest
import torch

from dynoslam_experiments.dataset import generate
from dynoslam_experiments.report import README_BEGIN, README_END, run_report
from dynoslam_experiments.report_page import goal_rows, headline
from dynoslam_experiments.report_references import PAPER_TABLE_I, Method
from dynoslam_experiments.report_runs import (
    ClosedLoopCrowd,
    ClosedLoopVariant,
    ReportResults,
    ReportSettings,
    Section,
    load_results,
)
from dynoslam_experiments.slam_evaluation import Horizon
from dynoslam_sim.scenario import Reaction, ScenarioFamily

torch.set_num_threads(1)
TEST_SEED = 111  # the test split of a 12-episode dataset starting at 100 is seed 111 alone
CROWD = ClosedLoopCrowd(ScenarioFamily.CIRCLE, Reaction.INVISIBLE, 3)  # small: both perceptions x 5 forecasters


@pytest.fixture(scope='module')
def report(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, ReportResults]:
    root = tmp_path_factory.mktemp('report')
    generate(root / 'data', 12, 100, workers=1, progress=False, seeds=[TEST_SEED])
    readme = root / 'README.md'
    readme.write_text(f'# Project\n\n{README_BEGIN}\nold numbers\n{README_END}\n\nmore text\n')
    settings = ReportSettings(
        data=root / 'data',
        out=root / 'docs',
        readme=readme,
        episodes=1,
        closed_loop_episodes=1,
        closed_loop_crowds=(CROWD,),
        workers=1,
        sections=(Section.TABLE1, Section.CLOSED_LOOP, Section.FIGURES),
    )
    return root, run_report(settings)


def test_page_has_every_method_beside_the_paper(report: tuple[Path, ReportResults]) -> None:
    root, results = report
    page = (root / 'docs' / 'RESULTS.md').read_text()
    assert page.startswith('# Results') and 'do not edit by hand' in page
    for method in Method:
        assert results.table1[method].summary.episodes == 1
    assert '| no kinematic factor — paper | 0.388 | 0.485 |' in page and '| flow-matching GAT (gat_flow) |' in page
    assert f'{PAPER_TABLE_I[Method.CVM].pred_rmse_2s:.3f}' in page
    windowed = results.table1[Method.CVM].summary.windowed.robot_rmse.mean
    assert f'| CVM | {windowed:.3f} [' in page
    assert '## 3. Forecast calibration' in page and '| stochastic GAT | full | 2 s |' in page
    assert '## 4. Closed loop on held-out seeds' in page and 'seeds 6000–6000' in page
    assert '### SLAM perception' in page and '### ground-truth perception' in page
    assert page.count(f'#### {CROWD.label}') == 2 and '| stochastic GAT, means only |' in page
    assert '## 3a. Filter consistency (NEES' in page and '| CVM | full |' in page
    assert [(t.perception, t.crowd) for t in results.closed_loop] == [('slam', CROWD), ('ground_truth', CROWD)]
    episode = results.closed_loop[0].runs[ClosedLoopVariant.CVM]
    assert episode.seeds == (6000, 6000) and episode.experiment.scenario is ScenarioFamily.CIRCLE
    assert 'Windowed protocol with learned priors: not run' in page


def test_results_json_and_wall_time(report: tuple[Path, ReportResults]) -> None:
    root, results = report
    stored = json.loads((root / 'docs' / 'results.json').read_text())
    assert stored['settings']['episodes'] == 1 and stored['machine']['cpus'] >= 1
    assert set(stored['closed_loop'][0]['runs']) == {
        'none', 'cvm', 'gat', 'gat_stochastic_mean_only', 'gat_stochastic', 'gat_flow'}
    distances = results.table1[Method.GAT_STOCHASTIC].squared_mahalanobis[Horizon.TWO_S]
    assert len(distances) > 10 and min(distances) >= 0.0
    assert len(results.table1[Method.GAT].squared_mahalanobis[Horizon.TWO_S]) == 0  # deterministic: no covariance
    assert 'squared_mahalanobis' not in stored['table1']['gat_stochastic']  # figure data only, not stored
    assert stored['table1']['gat_stochastic']['run']['summary']['episodes'] == 1
    assert results.wall_time_s['total'] >= sum(v for k, v in results.wall_time_s.items() if k != 'total') - 1


def test_results_json_rebuilds_the_same_results(report: tuple[Path, ReportResults]) -> None:
    """The loader gives back the typed results: the goal table and README's headline come out the same."""
    root, results = report
    loaded = load_results(root / 'docs' / 'results.json')
    assert loaded.settings == results.settings and loaded.machine == results.machine
    assert loaded.table1[Method.CVM].run == results.table1[Method.CVM].run
    assert loaded.closed_loop == results.closed_loop
    assert goal_rows(loaded) == goal_rows(results) and headline(loaded) == headline(results)


def test_figures_and_readme_block(report: tuple[Path, ReportResults]) -> None:
    root, _ = report
    figures = root / 'docs' / 'figures'
    for name in ('closed_loop.png', 'calibration.png'):
        assert (figures / name).read_bytes()[:4] == b'\x89PNG'
        assert f'](figures/{name})' in (root / 'docs' / 'RESULTS.md').read_text()
    readme = (root / 'README.md').read_text()
    assert 'old numbers' not in readme and readme.endswith('more text\n')
    block = readme.split(README_BEGIN)[1].split(README_END)[0]
    assert 'Windowed robot RMSE' in block and 'Closed loop' not in block  # its headline is the goal crowd's


def test_reuse_reruns_one_section_and_keeps_the_others(report: tuple[Path, ReportResults], tmp_path: Path) -> None:
    """``--reuse``: the cost section run alone; Table I, the closed loop and the figures come from results.json."""
    root, _ = report
    previous = load_results(root / 'docs' / 'results.json')
    written = {section: '2026-01-01 00:00 UTC' for section in previous.written}
    previous = replace(previous, written=written)
    settings = replace(previous.settings, out=tmp_path, readme=None, sections=(Section.COST,))
    again = run_report(settings, previous)
    assert again.table1 == previous.table1 and again.closed_loop == previous.closed_loop
    assert again.figures == previous.figures and len(again.figures) >= 2 and again.cost is not None
    assert set(again.written) == {Section.TABLE1, Section.CLOSED_LOOP, Section.FIGURES, Section.COST}
    assert again.written[Section.TABLE1] == '2026-01-01 00:00 UTC' != again.written[Section.COST]
    page = (tmp_path / 'RESULTS.md').read_text()
    assert 'Sections were run at different times' in page and '\n- table1: 2026-01-01 00:00 UTC\n' in page
    assert '## 6. Cost' in page and '## 4. Closed loop on held-out seeds' in page
    assert 'figures/closed_loop.png' in page
    assert again.wall_time_s['total'] == pytest.approx(sum(v for k, v in again.wall_time_s.items() if k != 'total'))
    assert load_results(tmp_path / 'results.json').written == again.written


def test_every_page_names_the_shipped_weights_it_used() -> None:
    """A page written before a retraining and one after differ in this line (digest and card commit)."""
    import hashlib

    from dynoslam_experiments.runs import machine
    from dynoslam_predictor.models import WEIGHTS_DIR

    weights = machine()['weights']
    digest = hashlib.sha256((WEIGHTS_DIR / 'gat.pt').read_bytes()).hexdigest()[:12]
    commit = json.loads((WEIGHTS_DIR / 'gat.json').read_text())['commit'][:7]
    assert f'gat.pt {digest} (card commit {commit})' in weights and 'mlp.pt ' in weights


def test_a_method_added_to_reused_sections_keeps_the_other_rows(report: tuple[Path, ReportResults]) -> None:
    """``--methods gat_flow --reuse``: the flow's rows are the new run's, every other row the earlier run's."""
    from dynoslam_experiments.report_runs import merge_backend_runs, merge_closed_loop

    _, results = report
    earlier = {m: r for m, r in results.table1.items() if m is not Method.GAT_FLOW}
    merged = merge_backend_runs(earlier, {Method.GAT_FLOW: results.table1[Method.GAT_FLOW]})
    assert list(merged) == list(Method) and all(merged[m] is results.table1[m] for m in Method)
    table = results.closed_loop[0]
    without = replace(table, runs={v: r for v, r in table.runs.items() if v is not ClosedLoopVariant.GAT_FLOW})
    other_crowd = replace(table, crowd=replace(CROWD, pedestrians=4))
    flow_only = replace(table, runs={ClosedLoopVariant.GAT_FLOW: table.runs[ClosedLoopVariant.GAT_FLOW]})
    tables = merge_closed_loop([without, other_crowd], [flow_only])
    assert len(tables) == 1 and list(tables[0].runs) == list(ClosedLoopVariant)
    assert tables[0].runs[ClosedLoopVariant.CVM] is table.runs[ClosedLoopVariant.CVM]
    settings = replace(results.settings, methods=(Method.GAT_FLOW,))
    assert [v for v in ClosedLoopVariant if settings.runs_variant(v)] == [ClosedLoopVariant.GAT_FLOW]


def test_the_flow_is_discussed_against_the_stochastic_gat(report: tuple[Path, ReportResults]) -> None:
    from dynoslam_experiments.report_page import flow_against_stochastic

    root, results = report
    runs = results.table1
    ratio = (runs[Method.GAT_FLOW].summary.online_forecasts.rmse[Horizon.TWO_S].mean
             / runs[Method.GAT_STOCHASTIC].summary.online_forecasts.rmse[Horizon.TWO_S].mean)
    text = flow_against_stochastic(runs)
    assert text.startswith(f'; against the stochastic GAT: Pred RMSE at 2 s {ratio:.2f} × (')
    word = text.split('(')[1].split(')')[0]
    assert word == ('better' if ratio < 0.97 else 'worse' if ratio > 1.03 else 'the same')
    assert flow_against_stochastic({m: r for m, r in runs.items() if m is not Method.GAT_FLOW}) == ''
    page = (root / 'docs' / 'RESULTS.md').read_text()
    assert '**flow-matching GAT (gat_flow), full sensing.**' in page and text in page


def test_report_with_methods_and_reuse_runs_only_those_rows(report: tuple[Path, ReportResults], tmp_path: Path) -> None:
    _, results = report
    settings = replace(results.settings, out=tmp_path, readme=None, sections=(Section.TABLE1,),
                       methods=(Method.GAT_FLOW,))
    again = run_report(settings, results)
    assert list(again.table1) == list(Method)
    assert all(again.table1[m] is results.table1[m] for m in Method if m is not Method.GAT_FLOW)
    assert again.table1[Method.GAT_FLOW] is not results.table1[Method.GAT_FLOW]
    assert again.written['table1'].startswith(results.written['table1'] + '; gat_flow ')
    assert again.closed_loop == results.closed_loop and 'closed loop slam' not in ' '.join(
        k for k in again.wall_time_s if k not in results.wall_time_s)
