"""The report's verdicts from small hand-made typed results (no experiment runs): every goal row, the discussion
and README's headline print 'yes' for a result that meets its goal and 'no' for one that misses it."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import pytest

from dynoslam_backend.graph import BackendConfig
from dynoslam_common.metrics import IDEAL_COVERAGE, Calibration, MeanInterval, Percentiles
from dynoslam_common.records import from_json, to_json
from dynoslam_experiments.closed_loop import ClosedLoopSummary
from dynoslam_experiments.report_page import discussion, goal_checks, goal_rows, headline, render
from dynoslam_experiments.report_references import GOALS, PAPER_TABLE_I, Method
from dynoslam_experiments.report_runs import (
    COST_CROWDS,
    GOAL_CROWD,
    ClosedLoopTable,
    ClosedLoopVariant,
    CostResults,
    CrowdCost,
    EthUcyRun,
    MethodRun,
    ReportResults,
    ReportSettings,
    load_results,
    save_results,
)
from dynoslam_experiments.run_results import BackendRun, ClosedLoopRun
from dynoslam_experiments.runs import BackendExperiment, ClosedLoopExperiment, Machine
from dynoslam_experiments.slam_evaluation import (
    AccuracySummary,
    BackendSummary,
    CalibrationSummary,
    ForecastSummary,
    Horizon,
    NeesSummary,
)
from dynoslam_predictor.ethucy import EthUcyResult, FoldMetrics

MACHINE = Machine('x86_64', 'test CPU', 2, '3.12')
CVM_PRED = {Horizon.ONE_S: 0.6, Horizon.TWO_S: 1.4}  # [m]
CVM_LM = 0.12  # [m], upper 95 % bound 0.13


def interval(mean: float, low: float | None = None, high: float | None = None) -> MeanInterval:
    return MeanInterval(mean, mean if low is None else low, mean if high is None else high, 10)


def accuracy(robot: MeanInterval, lm: MeanInterval) -> AccuracySummary:
    return AccuracySummary(robot, lm, interval(0.01), interval(0.005), interval(0.02), lm_rmse_undetected=lm)


def summary(
    pred: dict[Horizon, float], lm: MeanInterval, coverage: dict[int, float] | None = None,
    robot: MeanInterval | None = None,
) -> BackendSummary:
    """A backend summary with the figures the goals read."""
    forecasts = ForecastSummary({h: interval(v) for h, v in pred.items()}, interval(0.5), interval(1.1))
    calibration = {}
    if coverage is not None:
        calibration = {
            h: CalibrationSummary({k: interval(c) for k, c in coverage.items()}, interval(1.0)) for h in Horizon
        }
    online = accuracy(interval(0.07), lm)
    windowed = None if robot is None else accuracy(robot, interval(0.065))
    return BackendSummary(
        episodes=10, backend=BackendConfig(), windowed=windowed, online=online, smoothed=online,
        online_forecasts=forecasts, calibration=calibration,
        robot_nees=NeesSummary(interval(9.0), 9.0, (2.9, 3.1), 3000),
        pedestrian_nees=NeesSummary(interval(2.0), 2.0, (1.9, 2.1), 2000),
        update_latency_ms=Percentiles(5.0, 8.0, 20.0), forecast_latency_ms=Percentiles(10.0, 14.0, 30.0),
    )


def method_run(method: Method, backend: BackendSummary) -> MethodRun:
    return MethodRun(BackendRun(BackendExperiment(prior=method.value), 'hand-made', (0, 9), backend, MACHINE))


def closed_loop(success: float, collision: MeanInterval, intimate: MeanInterval) -> ClosedLoopRun:
    loop = ClosedLoopSummary(
        episodes=10, success=interval(success), perceived_goal_reached=interval(success), collision=collision,
        near_miss=interval(0.3), timeout=interval(1.0 - success), time_to_goal=interval(7.0),
        path_length=interval(8.0), fallbacks=interval(0.1), min_distance_median=0.85, min_distance_worst=0.7,
        failed_seeds=[6003] if success < 1 else [], collision_seeds=[], planner_solve_ms=Percentiles(5.0, 9.0, 40.0),
        min_distance=interval(0.9), jerk=interval(3.0), intimate_time=intimate, personal_time=interval(4.0),
        stalled_time=interval(0.5), timeout_seeds=[],
    )
    return ClosedLoopRun(ClosedLoopExperiment(), 0.3935, (6000, 6009), loop, MACHINE)


def closed_loop_tables(meets: bool) -> list[ClosedLoopTable]:
    """The goal crowd with SLAM: the stochastic GAT apart from CVM and static (``meets``) or overlapping them."""
    others = closed_loop(0.95, interval(0.3, 0.15, 0.5), interval(2.0, 1.5, 2.5))
    runs = {variant: others for variant in ClosedLoopVariant}
    runs[ClosedLoopVariant.GAT_STOCHASTIC] = (
        closed_loop(1.0, interval(0.0, 0.0, 0.1), interval(0.2, 0.1, 0.3)) if meets
        else closed_loop(0.9, interval(0.1, 0.02, 0.3), interval(1.8, 1.4, 2.2))
    )
    return [ClosedLoopTable('slam', GOAL_CROWD, runs), ClosedLoopTable('ground_truth', GOAL_CROWD, dict(runs))]


def fold(ade: float, fde: float, best: tuple[float | None, float | None] = (None, None)) -> FoldMetrics:
    calibration = Calibration({1: 0.4, 2: 0.86}, 1.0) if best[0] is not None else None
    return FoldMetrics(100, 300, ade, fde, *best, calibration, calibration)


def ethucy(ratio: float, best: tuple[float, float]) -> dict[Method, EthUcyRun]:
    def result(ade: float, fde: float, best_of: tuple[float | None, float | None] = (None, None)) -> EthUcyRun:
        folds = {name: fold(ade, fde, best_of) for name in ('ETH', 'HOTEL', 'UNIV', 'ZARA1', 'ZARA2')}
        return EthUcyRun(EthUcyResult(folds, fold(ade, fde, best_of)))

    return {
        Method.CVM: result(0.5, 1.0),
        Method.MLP: EthUcyRun(error='error: no shipped mlp weights'),
        Method.GAT: result(0.5 * ratio, 1.0 * ratio),
        Method.GAT_STOCHASTIC: result(0.45, 0.95, best),
    }


def cost(p95: float) -> CostResults:
    latency = Percentiles(3.0, 4.0, 9.0)
    crowds = {n: CrowdCost(latency, Percentiles(p95 - 1.0, p95, p95 + 1.0), latency, latency, 500, 800.0, 0.0)
              for n in COST_CROWDS}
    return CostResults(0.5, crowds, 70.0)


def results(meets: bool) -> ReportResults:
    """Every section hand-made: each figure meets its goal (``meets``) or misses it."""
    off = 0.0 if meets else 0.1  # 10 points of coverage off the Gaussian ideal
    stochastic = {h: (0.7 if meets else 0.9) * v for h, v in CVM_PRED.items()}
    gat = {h: (0.8 if meets else 0.95) * v for h, v in CVM_PRED.items()}
    lm = interval(CVM_LM * (0.9 if meets else 1.2))
    cvm = summary(CVM_PRED, interval(CVM_LM, 0.11, 0.13), {k: 0.9 * v for k, v in IDEAL_COVERAGE.items()},
                  robot=interval(0.019, 0.018, 0.020))
    table1 = {
        Method.NONE: method_run(Method.NONE, summary({h: 2 * v for h, v in CVM_PRED.items()}, interval(0.15))),
        Method.CVM: method_run(Method.CVM, cvm),
        Method.MLP: method_run(Method.MLP, summary(CVM_PRED, interval(CVM_LM))),
        Method.GAT: method_run(Method.GAT, summary(gat, lm)),
        Method.GAT_STOCHASTIC: method_run(
            Method.GAT_STOCHASTIC, summary(stochastic, lm, {k: v - off for k, v in IDEAL_COVERAGE.items()})
        ),
    }
    degraded = {m: replace(r) for m, r in table1.items()}
    degraded[Method.CVM] = method_run(Method.CVM, summary(CVM_PRED, interval(0.2)))
    degraded[Method.GAT_STOCHASTIC] = method_run(
        Method.GAT_STOCHASTIC, summary(stochastic, interval(0.2 * (0.8 if meets else 1.0)))
    )
    return ReportResults(
        settings=ReportSettings(data=Path('/data/sim'), episodes=10, closed_loop_episodes=10,
                                closed_loop_crowds=(GOAL_CROWD,)),
        machine=MACHINE,
        table1=table1,
        degraded=degraded,
        closed_loop=closed_loop_tables(meets),
        cost=cost(8.0 if meets else 12.0),
        ethucy=ethucy(0.8 if meets else 0.95, (0.25, 0.5) if meets else (0.35, 0.6)),
        wall_time_s={'backend cvm': 60.0, 'total': 120.0},
    )


@pytest.mark.parametrize('meets', [True, False])
def test_every_goal_row_follows_the_numbers(meets: bool) -> None:
    checks = goal_checks(results(meets))
    assert len(checks) == 23 and all(check.met is meets for check in checks), [c for c in checks if c.met != meets]
    rows = goal_rows(results(meets))
    assert {row[2] for row in rows} == ({'yes'} if meets else {'**no**'})
    assert ["stochastic GAT Pred RMSE 2 s ≤ 0.75 × CVM (online, as the SLAM's prior)", '0.70 ×' if meets else '0.90 ×',
            'yes' if meets else '**no**'] in rows
    assert ["stochastic GAT 1σ coverage 1 s = 39.3 ± 3 % (as the SLAM's prior)", '39.3 %' if meets else '29.3 %',
            'yes' if meets else '**no**'] in rows


def test_goal_bounds_come_from_the_goals() -> None:
    rows = [row[0] for row in goal_rows(results(True))]
    assert f'stochastic GAT LM RMSE, degraded sensing, ≤ {GOALS.degraded_lm_vs_cvm} × CVM' in rows
    assert f'ETH/UCY best of 20 FDE ≤ {GOALS.ethucy.best_fde} m' in rows


def test_a_section_not_run_is_neither_met_nor_missed() -> None:
    partial = replace(results(True), degraded=None, cost=None, ethucy=None, closed_loop=None)
    rows = goal_rows(partial)
    assert ['stochastic GAT LM RMSE, degraded sensing, ≤ 0.9 × CVM', 'not run', '–'] in rows
    assert ['stochastic GAT LM RMSE of tracked, undetected pedestrians, degraded sensing, ≤ 0.9 × CVM', 'not run',
            '–'] in rows
    assert len(rows) == 14 and not any('ETH/UCY' in row[0] or 'closed loop' in row[0] for row in rows)


def test_headline_says_yes_or_no_and_quotes_the_paper() -> None:
    met, missed = headline(results(True)), headline(results(False))
    paper = PAPER_TABLE_I[Method.CVM]
    assert met[0] == (f'- Windowed robot RMSE 0.019 m with CVM (paper {paper.robot_rmse:.3f} m), LM RMSE 0.065 m '
                      f'(paper {paper.lm_rmse:.3f} m).')
    assert '0.70 × CVM (goal ≤ 0.75 × CVM: yes)' in met[1] and '(ideal 86.5 ± 3 %: yes)' in met[1]
    assert '0.90 × CVM (goal ≤ 0.75 × CVM: no)' in missed[1] and '(ideal 86.5 ± 3 %: no)' in missed[1]
    assert met[2] == ('- ETH/UCY, leave one scene out: deterministic GAT ADE 0.80 × CVM (goal ≤ 0.9 ×: yes); '
                      'stochastic GAT best of 20 0.250 / 0.500 m (goal ≤ 0.3 / 0.55 m: yes).')
    assert 'ADE 0.95 × CVM (goal ≤ 0.9 ×: no)' in missed[2] and '0.350 / 0.600 m (goal ≤ 0.3 / 0.55 m: no)' in missed[2]
    flow = replace(results(True), ethucy={**ethucy(0.8, (0.25, 0.5)), Method.GAT_FLOW: ethucy(0.8, (0.27, 0.52))[
        Method.GAT_STOCHASTIC]})
    assert headline(flow)[2].endswith('(goal ≤ 0.3 / 0.55 m: yes), flow-matching GAT 0.270 / 0.520 m.')
    assert met[3].startswith('- Closed loop, circle crossing (radius 4 m), 20 pedestrians ignoring the robot')
    assert met[3].endswith('closed-loop goals met: 4 of 4.') and missed[3].endswith('closed-loop goals met: 0 of 4.')
    assert '(goal ≤ 10 ms: yes)' in met[4] and '(goal ≤ 10 ms: no)' in missed[4]


def test_discussion_computes_its_verdicts() -> None:
    met, missed = discussion(results(True)), discussion(results(False))
    assert met[0].startswith('- **Estimation accuracy (beat the paper).**') and 'Adam steps' in met[0]
    assert '0.70 × CVM (better than CVM; goal ≤ 0.75 × CVM: yes)' in met[2]
    assert '0.90 × CVM (better than CVM; goal ≤ 0.75 × CVM: no)' in missed[2]
    assert 'calibrated (within ±3 points) at every level' in met[-2]
    assert all(f'{k}σ' in missed[-2] for k in (1, 2, 3)) and 'at no level' in missed[-2]
    assert 'overconfident' in missed[-2] and 'underconfident' not in missed[-2]
    nees = [line for line in met if line.startswith('- **Filter consistency, CVM prior, full sensing.**')]
    assert nees and 'robot 9.00 = 3.0 × its 3 dof (overconfident' in nees[0]
    assert 'pedestrian 2.00 = 1.0 × its 2 dof (consistent' in nees[0]


def test_accuracy_no_better_than_the_paper_is_not_called_beat() -> None:
    paper = PAPER_TABLE_I[Method.CVM].robot_rmse
    base = results(True)
    for robot, verdict in ((interval(paper, paper - 0.01, paper + 0.01), 'matched'),
                           (interval(paper + 0.1, paper + 0.05, paper + 0.15), 'worse than')):
        cvm = base.table1[Method.CVM]
        windowed = replace(cvm.summary.windowed, robot_rmse=robot)
        run = replace(cvm.run, summary=replace(cvm.summary, windowed=windowed))
        lines = discussion(replace(base, table1={**base.table1, Method.CVM: MethodRun(run)}))
        assert lines[0].startswith(f'- **Estimation accuracy ({verdict} the paper).**') and 'Adam' not in lines[0]


def test_calibration_names_the_calibrated_levels() -> None:
    base = results(True)
    run = base.table1[Method.GAT_STOCHASTIC]
    shares = {1: IDEAL_COVERAGE[1] + 0.1, 2: IDEAL_COVERAGE[2] + 0.02, 3: IDEAL_COVERAGE[3] - 0.001}
    calibration = {h: CalibrationSummary({k: interval(v) for k, v in shares.items()}, interval(1.0)) for h in Horizon}
    changed = MethodRun(replace(run.run, summary=replace(run.summary, calibration=calibration)))
    lines = discussion(replace(base, table1={**base.table1, Method.GAT_STOCHASTIC: changed}))
    assert '1σ 49.3 % (ideal 39.3 %, underconfident)' in lines[-2] and 'at 2σ and 3σ only' in lines[-2]


def test_page_renders_every_section_and_labels_the_re_run(tmp_path: Path) -> None:
    page = render(results(True), [], [], '2026-01-01 00:00 UTC')
    rerun = '| CVM (re-run on these files, leave-one-scene-out) | – | – | – | – | – | 0.53 / 1.15 | – | – |'
    assert rerun in page
    assert '| Social-STGCNN, best of 20 (published) |' in page
    assert '| stochastic GAT | 0.45 / 0.95 |' in page and '0.450 / 0.950 | 0.25 / 0.50 | 40 % / 86 % |' in page
    assert '| MLP | – | – | – | – | – | – | – | error: no shipped mlp weights |' in page
    backend = '| backend update (CVM prior) | 3.0 / 4.0 | 3.0 / 4.0 | 3.0 / 4.0 | 113.0 (backend, per window (CV)) |'
    assert backend in page
    assert '| stochastic GAT, means only | 95 % [95, 95] | 30 % [15, 50] | 5 % [5, 5] | 7.0 [7.0, 7.0] |' in page
    assert '| stochastic GAT | 100 % [100, 100] | 0 % [0, 10] |' in page and '| 0.90 [0.90, 0.90] / 0.70 |' in page
    assert page.count('#### circle crossing (radius 4 m), 20 pedestrians ignoring the robot') == 2
    assert '### SLAM perception' in page and '### ground-truth perception' in page
    assert '`HELD_OUT_FIRST_SEED` = 6000' in page and 'trained on seeds 0–5499' in page
    assert '| 6003 |' in page  # the failing episode's seed
    assert '(beat)' not in page and '0.388' in page
    nees = ('| CVM | full | 9.00 (3000 values) | [2.900, 3.100] | overconfident, 3.0 × dof | 2.00 (2000 values) | '
            '[1.900, 2.100] | consistent |')
    assert '## 3a. Filter consistency (NEES' in page and nees in page
    assert 'Machine speed at the start' not in page  # cost runs from before the probe: no line


def test_the_cost_section_names_the_machine_speed_it_was_measured_at() -> None:
    from dynoslam_experiments.speed_probe import MachineSpeed

    timed = replace(results(True), cost=replace(cost(8.0), speed=MachineSpeed(12.34, 21.5, 9)))
    page = render(timed, [], [], '2026-01-01 00:00 UTC')
    assert ('Machine speed at the start: a fixed Python loop 12.3 ms, float32 matrix products 21.5 GFLOP/s (one '
            'thread; medians of 9)') in page
    section = page[page.index('## 6. Cost'):]
    assert section.index('Machine speed at the start') < section.index('| what |')
    from dynoslam_experiments.report_page import forecast_cost_goal

    untimed = '\n'.join(headline(results(True)))
    assert 'MPC solve p95' in untimed and 'on a host' not in untimed  # no probe: no host clause
    assert 'on a host whose fixed Python loop took 12.3 ms' in '\n'.join(headline(timed))
    check = forecast_cost_goal(timed)  # a host-dependent verdict carries the host's speed
    assert check.measured.endswith('ms (host: Python loop 12.3 ms, 22 GFLOP/s)')
    assert forecast_cost_goal(results(True)).measured.endswith(' ms')  # no probe: the figure alone


def test_results_json_round_trip(tmp_path: Path) -> None:
    original = results(False)
    save_results(tmp_path / 'results.json', original)
    loaded = load_results(tmp_path / 'results.json')
    assert loaded == original
    assert goal_rows(loaded) == goal_rows(original) and headline(loaded) == headline(original)
    stored = json.loads((tmp_path / 'results.json').read_text())
    assert stored['table1']['cvm']['run']['summary']['calibration']['20']['coverage']['2']['mean'] == pytest.approx(
        0.9 * IDEAL_COVERAGE[2])
    assert from_json(MeanInterval, to_json(interval(1.0, 0.5, 1.5))) == interval(1.0, 0.5, 1.5)


def test_the_graph_section_shows_both_sides_and_the_computed_verdicts() -> None:
    from dynoslam_experiments.report_page import graph_section

    graph = {'success': {'mean': 0.9, 'ci95': [0.8, 0.95]}, 'collision': {'mean': 0.02, 'ci95': [0.0, 0.1]},
             'forecast_age_ms': {'median': 100.0, 'p95': 120.0, 'max': 300.0}, 'fresh_share': 0.995}
    in_process = {'success': {'mean': 0.96, 'ci95': [0.9, 0.99]}, 'collision': {'mean': 0.0, 'ci95': [0.0, 0.07]}}
    result = {'episodes': 50, 'seeds': [6000, 6049], 'model': 'gat_stochastic', 'rate': 1.0, 'graph': graph,
              'in_process': in_process, 'goals': {'success rate (graph >= in-process - 3 points)': 'not met'}}
    text = '\n'.join(graph_section(result))
    assert '6000–6049' in text and '| success rate | 0.900 [0.800, 0.950] | 0.960 [0.900, 0.990] | -0.060 |' in text
    assert '- success rate (graph >= in-process - 3 points): **not met**' in text and 'Seed by seed' not in text
    result['per_episode'] = [{'seed': 6000, 'success': True, 'collision': False, 'time_to_goal': 7.0}]
    result['in_process_per_episode'] = [{'seed': 6000, 'success': True, 'collision': False, 'time_to_goal': 6.5}]
    text = '\n'.join(graph_section(result))
    assert 'Seed by seed' in text and 'the graph later on 1, earlier on 0' in text


def tracking_run(mota: float, id_switches: float, rmse: float, degraded: bool = False) -> BackendRun:
    """A hand-made ``evaluate --association none`` run: robot RMSE ``rmse`` without ids, 0.020 m with."""
    from dynoslam_experiments.runs import DEGRADED_SENSING
    from dynoslam_experiments.slam_evaluation import TrackingSummary

    tracking = TrackingSummary(
        mota=interval(mota, mota - 0.01, mota + 0.01), motp=interval(0.07), id_switches=interval(id_switches),
        false_tracks=interval(0.1), misses=interval(60.0), false_positives=interval(2.0),
        mota_after_startup=interval(0.99), startup_error_share=0.9, mota_pooled=mota,
        association_precision=interval(0.999), association_recall=interval(0.998), robot_rmse=interval(rmse),
        robot_rmse_with_ids=interval(0.020), robot_rmse_difference=interval(rmse - 0.020),
    )
    smoothed = replace(tracking, mota=interval(0.995), association_precision=None, association_recall=None,
                       robot_rmse=None, robot_rmse_with_ids=None, robot_rmse_difference=None)
    backend = replace(summary(CVM_PRED, interval(CVM_LM)), tracking=tracking, smoothed_tracking=smoothed)
    sensing = DEGRADED_SENSING if degraded else {}
    experiment = BackendExperiment(episodes=100, seed=6000, protocol='online', association='none', **sensing)
    return BackendRun(experiment, 'simulated (go-to-goal robot)', (6000, 6099), backend, MACHINE)


@pytest.mark.parametrize('meets', [True, False])
def test_tracking_goals_follow_the_numbers_of_full_sensing(meets: bool) -> None:
    from dynoslam_experiments.report_tracking import goal_line, tracking_goal_checks

    full = tracking_run(0.96, 0.5, 0.021) if meets else tracking_run(0.90, 1.5, 0.023)
    degraded = tracking_run(0.10, 9.0, 0.5, degraded=True)  # decides nothing
    checks = tracking_goal_checks([degraded, full])
    assert [check.met for check in checks] == [meets] * 3
    assert checks[0].goal == f'MOTA without ids, full sensing, online ≥ {GOALS.tracking_mota_min}'
    assert checks[2].measured == ('1.050 ×' if meets else '1.150 ×')
    lines = [goal_line(check) for check in checks]
    assert all(line.endswith('**met**' if meets else '**not met**') for line in lines)
    assert tracking_goal_checks([degraded])[0].met is None  # no full-sensing run: not run, neither met nor missed


def test_tracking_section_renders_from_evaluate_json(tmp_path: Path) -> None:
    from dynoslam_experiments.report_tracking import load_tracking_run, tracking_section

    paths = []
    for name, run in (('full', tracking_run(0.88, 0.3, 0.021)), ('degraded', tracking_run(0.6, 4.0, 0.03, True))):
        paths.append(tmp_path / f'tracking_{name}.json')
        paths[-1].write_text(json.dumps(to_json(run)))  # what `evaluate --write` puts beside its page
    runs = [load_tracking_run(path) for path in paths]
    text = '\n'.join(tracking_section(runs))
    assert '### Full sensing: 10 episodes, seeds 6000–6099' in text and '### Degraded sensing' in text
    assert '| MOTA | 0.880 [0.870, 0.890] | 0.995 [0.995, 0.995] |' in text
    assert '| association precision (detection links) | 0.999 [0.999, 0.999] | – |' in text
    assert '| robot RMSE ratio, without / with ids | 1.050 | – |' in text
    assert '- MOTA without ids, full sensing, online ≥ 0.95: 0.880 [0.870, 0.890]: **not met**' in text
    assert '- ID switches per episode, full sensing ≤ 1: 0.30 [0.30, 0.30]: **met**' in text
    with_ids = tmp_path / 'with_ids.json'
    with_ids.write_text(json.dumps(to_json(method_run(Method.CVM, summary(CVM_PRED, interval(CVM_LM))).run)))
    with pytest.raises(ValueError, match='association none'):
        load_tracking_run(with_ids)
    save_results(tmp_path / 'results.json', replace(results(True), tracking=runs))
    assert load_results(tmp_path / 'results.json').tracking == runs
    page = render(replace(results(True), tracking=runs), [], [], '2026-01-01 00:00 UTC')
    assert '## 2b. Tracking without ids' in page
    rows = goal_rows(replace(results(True), tracking=runs))
    assert ['MOTA without ids, full sensing, online ≥ 0.95', '0.880 [0.870, 0.890]', '**no**'] in rows


def test_a_cost_run_with_its_machine_speed_round_trips_and_an_older_one_loads_without(tmp_path: Path) -> None:
    from dynoslam_experiments.speed_probe import MachineSpeed

    timed = replace(results(False), cost=replace(cost(12.0), speed=MachineSpeed(12.0, 20.0, 9)))
    save_results(tmp_path / 'results.json', timed)
    assert load_results(tmp_path / 'results.json') == timed
    stored = json.loads((tmp_path / 'results.json').read_text())
    del stored['cost']['speed']  # results.json written before the probe
    (tmp_path / 'results.json').write_text(json.dumps(stored))
    assert load_results(tmp_path / 'results.json').cost.speed is None


def test_the_speed_probe_times_both_workloads() -> None:
    from dynoslam_experiments.speed_probe import measure

    speed = measure(repeats=2)
    assert speed.repeats == 2 and 0.0 < speed.python_ms < 1e4 and 0.1 < speed.gemm_gflops < 1e4
    assert f'{speed.python_ms:.1f} ms' in speed.describe() and 'GFLOP/s' in speed.describe()
    with pytest.raises(ValueError, match='repeats must be >= 1'):
        measure(repeats=0)
