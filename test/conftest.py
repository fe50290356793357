"""Fixtures for tests that touch ROS: loopback discovery, a domain id of their own, logs in a temp dir."""

from __future__ import annotations

import itertools
import os
from pathlib import Path
from typing import Callable, Iterator

import pytest

from dynoslam_common.ros_env import confine_to_localhost

REPO = Path(__file__).resolve().parents[1]
confine_to_localhost(os.environ)  # the test process itself, before anything imports rclpy; tests never opt in
# Two test runs on one machine (two checkouts) must not share domains: DYNOSLAM_TEST_DOMAIN_BASE moves the
# domains this run uses and DYNOSLAM_TEST_DOMAIN_COUNT says how many (default 1..100; Fast DDS's port mapping
# allows ids up to 232).
_DOMAIN_BASE = int(os.environ.get('DYNOSLAM_TEST_DOMAIN_BASE', '1'))
_DOMAIN_COUNT = max(2, int(os.environ.get('DYNOSLAM_TEST_DOMAIN_COUNT', '100')))
_DOMAINS_PER_WORKER = _DOMAIN_COUNT // 2
_domain_counter = itertools.count()


def _next_domain_id() -> int:
    """A domain id no other running test of this run uses: the run's range, split between two xdist workers."""
    worker = os.environ.get('PYTEST_XDIST_WORKER', 'gw0')
    index = int(worker[2:]) if worker[2:].isdigit() else 0
    return _DOMAIN_BASE + (index * _DOMAINS_PER_WORKER + next(_domain_counter) % _DOMAINS_PER_WORKER) % _DOMAIN_COUNT


@pytest.fixture
def ros_env(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> dict[str, str]:
    """This test's ROS environment, applied to the test process and returned for subprocesses."""
    monkeypatch.setenv('ROS_DOMAIN_ID', str(_next_domain_id()))
    monkeypatch.setenv('ROS_LOG_DIR', str(tmp_path / 'ros_log'))
    monkeypatch.setenv('PYTHONUNBUFFERED', '1')
    confine_to_localhost(os.environ)
    return dict(os.environ)


@pytest.fixture
def ros_context(ros_env: dict[str, str]) -> Iterator[object]:
    """A fresh rclpy context on this test's domain."""
    import rclpy

    context = rclpy.Context()
    rclpy.init(context=context, domain_id=int(ros_env['ROS_DOMAIN_ID']))
    try:
        yield context
    finally:
        rclpy.try_shutdown(context=context)


@pytest.fixture
def spin_until(ros_context: object) -> Iterator[Callable[..., bool]]:
    """``spin_until(nodes, predicate, timeout_s)``: spin the nodes until the predicate holds; False on timeout."""
    import time

    from rclpy.executors import SingleThreadedExecutor

    executor = SingleThreadedExecutor(context=ros_context)

    def spin(nodes: list, predicate: Callable[[], bool], timeout_s: float = 15.0) -> bool:
        for node in nodes:
            executor.add_node(node)
        deadline = time.monotonic() + timeout_s
        while not predicate():
            if time.monotonic() > deadline:
                return False
            executor.spin_once(timeout_sec=0.05)
        return True

    yield spin
    executor.shutdown()


@pytest.fixture(autouse=True)
def _no_surviving_processes():
    """After every test, kill what its CliProcess instances left running (a failed test must not leak them)."""
    yield
    from cli_process import end_survivors

    end_survivors()
