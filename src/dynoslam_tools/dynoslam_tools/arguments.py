"""Argument types of the command line: every number is checked by argparse, so a bad one is a one-line usage
error (exit code 2) before anything starts, never a traceback or a hang later (``--rate nan`` waited forever,
``--episodes 0`` failed at the end with an IndexError)."""

from __future__ import annotations

import argparse
import math
import sys
from typing import Callable


def _number(text: str, kind: Callable[[str], float | int]) -> float | int:
    try:
        value = kind(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f'{text!r} is not {"an integer" if kind is int else "a number"}') from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f'{text!r} is not a finite number')
    return value


def positive_float(text: str) -> float:
    """A finite number > 0 (rates, durations)."""
    value = _number(text, float)
    if value <= 0:
        raise argparse.ArgumentTypeError(f'{text} is not > 0')
    return value


def budget_minutes(text: str) -> float | None:
    """A wall-clock budget [min] > 0, or 'off' (None): no budget, the run is bounded by its step count alone."""
    if text.strip().lower() == 'off':
        return None
    return positive_float(text)


def non_negative_float(text: str) -> float:
    """A finite number >= 0."""
    value = _number(text, float)
    if value < 0:
        raise argparse.ArgumentTypeError(f'{text} is not >= 0')
    return value


def positive_int(text: str) -> int:
    """An integer >= 1 (episodes, steps, workers)."""
    value = _number(text, int)
    if value < 1:
        raise argparse.ArgumentTypeError(f'{text} is not >= 1')
    return value


def non_negative_int(text: str) -> int:
    """An integer >= 0 (counts that may be none)."""
    value = _number(text, int)
    if value < 0:
        raise argparse.ArgumentTypeError(f'{text} is not >= 0')
    return value


def open_probability(text: str) -> float:
    """A probability strictly between 0 and 1 (a confidence level)."""
    value = _number(text, float)
    if not 0.0 < value < 1.0:
        raise argparse.ArgumentTypeError(f'{text} is not a probability in (0, 1)')
    return value


def probability(text: str) -> float:
    """A probability in [0, 1)."""
    value = _number(text, float)
    if not 0.0 <= value < 1.0:
        raise argparse.ArgumentTypeError(f'{text} is not a probability in [0, 1)')
    return value


def field_of_view(text: str) -> float:
    """An angle in (0, 2 pi] [rad]."""
    value = _number(text, float)
    if not 0.0 < value <= 2 * math.pi + 1e-9:
        raise argparse.ArgumentTypeError(f'{text} is not an angle in (0, 2 pi] rad')
    return value


def domain_id(text: str) -> int:
    """A ROS domain id: 0-101 (Fast DDS's default port mapping fits 232, ROS 2 documents 0-101 as safe)."""
    value = int(_number(text, int))
    if not 0 <= value <= 101:
        raise argparse.ArgumentTypeError(f'must be a ROS domain id in 0..101, got {text}')
    return value


def without_option(argv: list[str], option: str) -> list[str]:
    """``argv`` without ``option VALUE`` / ``option=VALUE`` (a machine's path, say, that changes no result)."""
    kept, skip = [], False
    for arg in argv:
        if skip:
            skip = False
        elif arg == option:
            skip = True
        elif not arg.startswith(f'{option}='):
            kept.append(arg)
    return kept


_INVOCATION: list[str] = []  # the arguments ``cli.main`` runs: a caller's list, or the command line's


def set_invocation(argv: list[str]) -> None:
    """Record the arguments ``cli.main`` runs, for the pages it writes (``invocation``)."""
    _INVOCATION[:] = argv


def invocation() -> list[str]:
    """The arguments of the running ``dynoslam`` command: those ``cli.main`` was given (a test's, a script's), else
    ``sys.argv``'s. A page names the command that wrote it from these."""
    return list(_INVOCATION) if _INVOCATION else sys.argv[1:]


def page_command(argv: list[str]) -> str:
    """The ``dynoslam`` command line for a page in the repository: ``argv`` without ``--out DIR`` (a path of the
    machine it ran on)."""
    return ' '.join(['dynoslam', *without_option(argv, '--out')])


def seed_ranges(seeds: list[int]) -> str:
    """'0-940, 942-1000' for a sorted seed list."""
    ranges, start = [], None
    for previous, seed in zip([None, *seeds], [*seeds, None], strict=True):
        if start is None:
            start = seed
        elif seed is None or seed != previous + 1:
            ranges.append(f'{start}-{previous}' if previous != start else f'{start}')
            start = seed
    return ', '.join(ranges)


def parse_seed_ranges(text: str) -> list[int]:
    """Inverse of ``seed_ranges``: '0-940, 942' -> [0, ..., 940, 942]."""
    seeds: list[int] = []
    for part in filter(None, (piece.strip() for piece in text.split(','))):
        first, _, last = part.partition('-')
        seeds += range(int(first), int(last or first) + 1)
    return seeds
