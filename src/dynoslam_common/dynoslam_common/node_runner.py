"""The one way every DynoSLAM node process starts, spins and stops."""

from __future__ import annotations

import signal
import time
from typing import Any, Callable, Iterable, Sequence

import rclpy
from rclpy._rclpy_pybind11 import RCLError
from rclpy.duration import Duration
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.publisher import Publisher
from rclpy.task import Future

from dynoslam_common.ros_env import apply_discovery


class EpisodeNode(Node):
    """A node that may end its process by completing :attr:`finished` (for example at episode end)."""

    def __init__(self, name: str, **node_options: Any) -> None:
        super().__init__(name, **node_options)
        self.finished = Future()


def unacknowledged(publishers: Iterable[Publisher], timeout_s: float) -> list[str]:
    """Wait (at most ``timeout_s`` in all) until every subscriber acknowledged every publisher's samples.

    Publishing is asynchronous: a process that exits right after its last message can take unsent samples
    with it. Fast DDS readers acknowledge on the writer's periodic heartbeat (3 s), so this can take that
    long. Returns the topics still not acknowledged.
    """
    deadline = time.monotonic() + timeout_s
    missing = []
    for publisher in publishers:
        remaining = Duration(nanoseconds=max(int((deadline - time.monotonic()) * 1e9), 0))
        if not publisher.wait_for_all_acked(remaining):
            missing.append(publisher.topic_name)
    return missing


def spin_until_done(node: Node, finished: Future) -> None:
    """Spin ``node`` until ``finished`` is done or the context shuts down, in constant memory.

    rclpy's ``spin_until_future_complete`` (without a timeout) adds a wake-up callback to the future at every
    callback it executes and never removes them: 2001 callbacks on the future after 2000 timer ticks
    (measured), so every node's memory grew with the messages it handled (the soak: the planner +10 MiB and
    the recorder +13 MiB in 14 minutes). Here the wake-up is added once; ``spin_once`` raises
    ``ExternalShutdownException`` when a signal shuts the context down, as before.
    """
    executor = SingleThreadedExecutor(context=node.context)
    executor.add_node(node)
    finished.add_done_callback(lambda _: executor.wake())
    try:
        while node.context.ok() and not finished.done():
            executor.spin_once()
    finally:
        executor.remove_node(node)


def run_node(make_node: Callable[[], Node], args: Sequence[str] | None = None) -> int:
    """Init rclpy (discovery: :func:`apply_discovery`), spin the node until it finishes or a signal arrives, clean up.

    rclpy's signal handler shuts the context down on SIGINT and SIGTERM, and spin then raises
    ``ExternalShutdownException`` between callbacks. The Python-level SIGINT handler (which rclpy chains
    to) is replaced by a no-op first, so that no ``KeyboardInterrupt`` can land in the middle of a
    callback (half a message written to a bag). Either signal ends the node normally (exit code 0) after
    its ``destroy_node`` has run; a finished episode node exits with the integer its
    :attr:`EpisodeNode.finished` future holds.
    """
    apply_discovery()
    signal.signal(signal.SIGINT, lambda *_: None)
    rclpy.init(args=args)
    node = None
    finished = Future()
    try:
        node = make_node()
        if isinstance(node, EpisodeNode):
            finished = node.finished
        spin_until_done(node, finished)
    except (KeyboardInterrupt, ExternalShutdownException):  # KeyboardInterrupt: before rclpy.init
        pass
    except RCLError:
        # SIGTERM can shut the context down while the executor builds its wait set (rclpy 7.1 raises
        # RCLError instead of ExternalShutdownException then): a normal stop if the context is gone.
        if rclpy.ok():
            raise
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    return finished.result() if finished.done() else 0
