"""``dynoslam soak``: its verdicts on numbers, its injector's messages, and one short real soak."""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import replace

import numpy as np
from cli_process import CliProcess

from dynoslam_common.ros_time import from_stamp
from dynoslam_experiments.graph_scoring import Verdict
from dynoslam_tools.soak import (
    MAX_MEMORY_GROWTH,
    WARM_UP_S,
    BadMessage,
    Episode,
    InjectionSchedule,
    MemoryFigure,
    PlannerView,
    PredictorOutage,
    ProcessExit,
    RecorderKill,
    SoakResult,
    goals,
    memory_figure,
    render_page,
)

MIB = 1024**2


def healthy() -> SoakResult:
    """A soak that meets every goal."""
    return SoakResult(
        minutes=30.0, wall_s=1800.0, seeds=(6000, 6059),
        episodes=[Episode(6000, 'goal_reached', 8.0, 8.1, 1.2, False), Episode(6001, 'timeout', 25.0, 25.3, 0.5, True)],
        exits=[ProcessExit('hsfm_sim', 0, False, True), ProcessExit('motion_predictor', -9, True, False)],
        memory=[MemoryFigure('dynamic_slam', 1800.0, 180, 150.0, 160.0, 170.0),
                MemoryFigure('hsfm_sim (60 episode processes)', 20.0, 120, math.nan, 60.0, 70.0)],
        real_time_factor=0.99, planner=PlannerView(17000, 0.99, 0.1, 3, 0),
        predictor=PredictorOutage(720.0, 720.1, 11.0, 110, 100, 0),
        recorder=RecorderKill(1080.0, 90000, True, 10000, 0, 0.4),
        injected={'NAN_RANGES': 9}, sweeps=17000, warnings={'dynamic_slam': 40}, machine={'cpus': 2},
        load={'before': '2.0 2.0 2.0', 'after': '2.1 2.0 2.0'},
    )


def verdicts(result: SoakResult) -> dict[str, Verdict]:
    return {check.name: check.verdict for check in goals(result)}


def test_a_healthy_soak_meets_every_goal_and_the_simulator_has_no_growth_goal() -> None:
    checks = verdicts(healthy())
    assert set(checks.values()) == {Verdict.MET}
    assert not any('hsfm_sim' in name for name in checks)  # one process per episode
    assert healthy().episode_counts() == {'run': 2, 'goal_reached': 1, 'timeout': 1, 'diverged': 0, 'collisions': 1}


def test_a_crash_a_leak_or_a_lost_message_is_not_met_on_the_page() -> None:
    result = replace(
        healthy(),
        exits=[*healthy().exits, ProcessExit('mpc_planner', -11, False, False),
               ProcessExit('hsfm_sim#2', 1, False, True)],
        memory=[MemoryFigure('dynamic_slam', 1800.0, 180, 150.0, 150.0 * (1 + MAX_MEMORY_GROWTH) + 1.0, 200.0)],
        recorder=replace(healthy().recorder, missing=2),
        predictor=replace(healthy().predictor, stopped_ticks=5),
    )
    assert [e.process for e in result.crashes] == ['mpc_planner', 'hsfm_sim#2']  # a diverged episode exits 1
    checks = goals(result)
    assert [c.verdict for c in checks] == [Verdict.NOT_MET] * 3 + [Verdict.MET, Verdict.NOT_MET]
    assert checks[0].describe() == 'crashes (processes that ended without the soak ending them): 2 <= 0: not met'
    page = render_page(result, checks, 'dynoslam soak', 'today')
    assert page.count(': not met') == 4 and '| crashes | mpc_planner, hsfm_sim#2 |' in page


def test_growth_within_the_bound_is_met_and_an_unreadable_bag_or_a_short_life_is_unavailable() -> None:
    grown = 100.0 * (1 + MAX_MEMORY_GROWTH)
    within = replace(healthy(), memory=[MemoryFigure('recorder', 1800.0, 180, 100.0, grown, 110.0)])
    assert set(verdicts(within).values()) == {Verdict.MET}
    broken = replace(healthy(), recorder=replace(healthy().recorder, error='BagError: not an MCAP file'),
                     memory=[MemoryFigure('recorder', 50.0, 5, math.nan, 90.0, 95.0)])
    unavailable = [name for name, verdict in verdicts(broken).items() if verdict is Verdict.UNAVAILABLE]
    assert len(unavailable) == 2 and any('repaired bag' in name for name in unavailable)


def test_memory_growth_is_the_last_samples_against_the_first_after_the_warm_up() -> None:
    start = [(t, 300 * MIB) for t in range(0, 60, 10)]  # the warm-up: not the baseline
    steady = [(60 + 10 * k, (100 + k) * MIB) for k in range(12)]  # +1 MiB per sample
    figure = memory_figure('dynamic_slam', start + steady, WARM_UP_S)
    assert figure.baseline_mb == 101.0 and figure.final_mb == 110.0 and figure.max_mb == 300.0
    assert math.isclose(figure.growth, 110.0 / 101.0 - 1.0)
    assert math.isnan(memory_figure('short', steady[:5], WARM_UP_S).growth)  # too few samples after the warm-up
    assert math.isnan(memory_figure('none', [], WARM_UP_S).growth)


def test_the_injector_hits_one_sweep_in_a_hundred_with_every_kind_in_turn_from_its_seed() -> None:
    schedule = InjectionSchedule(seed=6000)
    kinds = [schedule.on_sweep() for _ in range(20000)]
    hits = [k for k in kinds if k is not None]
    assert 150 <= len(hits) <= 250 and schedule.sweeps == 20000
    assert hits[: len(BadMessage)] == list(BadMessage) and set(Counter(hits).values()) <= {len(hits) // 10,
                                                                                         len(hits) // 10 + 1}
    again = InjectionSchedule(seed=6000)
    assert [again.on_sweep() for _ in range(20000)] == kinds


def test_every_bad_message_is_as_hostile_as_it_says() -> None:
    from dynoslam_tools.soak_node import UNKNOWN_ID, bad_message

    now, rng = 12_300_000_000, np.random.default_rng(0)
    messages = {kind: bad_message(kind, now, rng) for kind in BadMessage}
    assert all(math.isnan(d.range) for d in messages[BadMessage.NAN_RANGES].detections)
    assert all(d.range < 0 for d in messages[BadMessage.NEGATIVE_RANGES].detections)
    assert len(messages[BadMessage.OVERSIZED].detections) == 5000
    assert from_stamp(messages[BadMessage.ZERO_STAMP].header.stamp) == 0
    assert from_stamp(messages[BadMessage.BACKWARD_STAMP].header.stamp) == now - 5_000_000_000
    assert from_stamp(messages[BadMessage.FORWARD_STAMP].header.stamp) == now + 1_000_000_000_000
    assert min(d.id for d in messages[BadMessage.UNKNOWN_IDS].detections) == UNKNOWN_ID
    assert not messages[BadMessage.EMPTY_DETECTIONS].detections
    assert from_stamp(messages[BadMessage.EMPTY_ODOMETRY].header.stamp) == 0
    assert math.isnan(messages[BadMessage.NAN_ODOMETRY].twist.twist.linear.x)


def test_spinning_a_node_until_it_finishes_keeps_one_callback_on_its_future(ros_context) -> None:
    """rclpy's spin_until_future_complete left one callback per executed callback on the future (a leak the
    soak found in every node); the project's spin must not."""
    from rclpy.node import Node
    from rclpy.task import Future

    from dynoslam_common.node_runner import spin_until_done

    node, finished, ticks = Node('ticker', context=ros_context), Future(), []

    def tick() -> None:
        ticks.append(len(finished._callbacks))
        if len(ticks) == 300:
            finished.set_result(0)

    node.create_timer(0.001, tick)
    spin_until_done(node, finished)
    assert len(ticks) == 300 and max(ticks) == 1


def test_a_short_real_soak_has_no_crash_and_the_killed_recorders_bag_holds_what_came_before(ros_env, tmp_path) -> None:
    """About a minute (40 s idle, 62 s beside 14 busy loops on 2 cores: start-up, 45 s of soak, the stop, the bag
    repair): the one test that runs the soak for real, with both kills scaled into it and a CVM predictor (the
    torch-free restart). The predictor dies 4.5 s in, during the first episode, and has 40 s to forecast again: a
    30-s soak that killed it at 6 s saw no forecast before its end on a loaded CI host (a restart that misses the
    first episode waits for the next one: 8.9 s beside 14 busy loops when it imported torch; 2.8 s now)."""
    soak = CliProcess(['soak', '--minutes', '0.75', '--model', 'cvm', '--warm-up', '5', '--sample-period', '2',
                       '--predictor-kill-at', '0.1', '--recorder-kill-at', '0.6', '--out', str(tmp_path / 'soak'),
                       '--write', str(tmp_path / 'soak.md'), '--json'], ros_env)
    assert soak.finish(timeout_s=240.0) == 0, soak.output()
    result = soak.json_result()['result']
    assert result['crashes'] == [], soak.output()
    recorder = result['recorder']
    assert recorder['was_unclosed'] and not recorder['error'], recorder
    assert recorder['expected'] > 20 and recorder['missing'] == 0, recorder  # (no message between episodes)
    restarted_log = tmp_path / 'soak' / 'logs' / 'motion_predictor_2.log'
    assert math.isfinite(result['predictor']['resumed_after_s']), (
        result['predictor'], result['warnings'], restarted_log.read_text()[-3000:], soak.output()[-3000:])
    assert result['episode_counts']['run'] >= 1 and result['planner']['ticks'] > 0
    assert 'crashes (processes that ended without the soak ending them): 0 <= 0: met' in (
        tmp_path / 'soak.md').read_text()
