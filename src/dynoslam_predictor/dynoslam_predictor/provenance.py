"""Provenance of trained weights: the code (commit, modified tree), the libraries, the weights' hash, the torch
determinism of a run, and the comparison of a re-run with the card it should reproduce.

A model card (``training.train``) holds, under ``provenance``, everything to re-run its training and to tell
whether the re-run gave the same weights: ``dynoslam card check`` re-runs the card's ``reproduce`` command and
compares with ``compare_runs``. Bit-identical weights need the same code, data, seed, thread count and number of
optimiser steps; a wall-clock budget makes the step count depend on the machine's speed and load, so the
reproduce command always pins the steps that were run and switches the budget off.
"""

from __future__ import annotations

import contextlib
import enum
import hashlib
import platform
import subprocess
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

PACKAGE_DIR = Path(__file__).resolve().parent
DATA_PLACEHOLDER = '{data}'
"""Stands for the data directory in a card's commands: the directory is an argument of the re-run, not a path of
the machine that trained."""
MODIFIED_LISTED = 20  # modified files a card lists (the flag says whether there are any)
WEIGHT_TOLERANCE = 1e-6
"""Largest |difference| of any weight [-] for which a re-run counts as ``close`` (not bit-identical)."""
METRIC_TOLERANCE = 1e-6
"""Largest relative difference of any metric for which a re-run counts as ``close``."""


@dataclass(frozen=True)
class GitState:
    """The code a run used: HEAD and whether any tracked file differed from it (None outside a repository)."""

    commit: str | None
    dirty: bool | None  # ``git status --porcelain --untracked-files=no`` printed something
    modified: tuple[str, ...] = ()  # the tracked files it listed (repository-relative), at most MODIFIED_LISTED


def _git(directory: Path, *arguments: str) -> str | None:
    try:
        result = subprocess.run(['git', *arguments], cwd=directory, capture_output=True, text=True, check=True)
    except (OSError, subprocess.CalledProcessError):
        return None
    return result.stdout


def git_state(directory: Path | None = None, outputs: tuple[str, ...] = ()) -> GitState:
    """HEAD of the repository holding ``directory`` (default: this package's) and whether a tracked file is
    modified (read-only), not counting the files under ``outputs`` (path prefixes from the repository's root).

    ``outputs``: a training run passes the weights directory (``outputs_of(WEIGHTS_DIR)``). Weights and cards are what
    trainings write, not what they read (an ``--init``'s weights are recorded by hash), so another fold's freshly
    saved weights beside this run no longer mark its card as trained on a modified tree: they did (Dec 17, the
    ETH/UCY folds trained two at a time)."""
    directory = directory or PACKAGE_DIR
    commit = _git(directory, 'rev-parse', 'HEAD')
    if commit is None:
        return GitState(None, None)
    status = _git(directory, 'status', '--porcelain', '--untracked-files=no')
    if status is None:
        return GitState(commit.strip(), None)
    modified = tuple(
        line[3:] for line in status.splitlines() if line.strip() and not line[3:].startswith(outputs)
    )
    return GitState(commit.strip(), bool(modified), modified[:MODIFIED_LISTED])


def outputs_of(*directories: Path) -> tuple[str, ...]:
    """``git_state``'s ``outputs`` for ``directories``: their paths from the repository's root, with a slash (the
    directories outside the repository are left out: git does not report them)."""
    relative = (repository_relative(directory) for directory in directories)
    return tuple(f'{path.rstrip("/")}/' for path in relative if not Path(path).is_absolute())


def repository_root(directory: Path | None = None) -> Path | None:
    """The top directory of the repository holding ``directory`` (default: this package's; None outside one)."""
    top = _git(directory or PACKAGE_DIR, 'rev-parse', '--show-toplevel')
    return None if top is None else Path(top.strip())


def repository_relative(path: Path) -> str:
    """``path`` relative to the repository root if it is inside the repository, else as given."""
    root = repository_root()
    resolved = Path(path).resolve()
    if root is not None and resolved.is_relative_to(root):
        return str(resolved.relative_to(root))
    return str(path)


def resolve_repository_path(text: str) -> Path:
    """Inverse of ``repository_relative``: a relative path is taken from the repository root (if there is one)."""
    path = Path(text)
    root = repository_root()
    return root / path if not path.is_absolute() and root is not None else path


def library_versions() -> dict[str, str]:
    """Versions of what the numbers depend on: Python, torch, numpy."""
    return {'python': platform.python_version(), 'torch': torch.__version__, 'numpy': np.__version__}


def weights_sha256(state_dict: Mapping[str, torch.Tensor]) -> str:
    """SHA-256 of a state dict's names, dtypes, shapes and bytes, in key order (not of the ``.pt`` file, whose
    zip container may change with the torch version while the weights do not)."""
    digest = hashlib.sha256()
    for name, tensor in state_dict.items():
        array = tensor.detach().cpu().contiguous().numpy()
        digest.update(f'{name}:{array.dtype.str}:{array.shape};'.encode())
        digest.update(array.tobytes())
    return digest.hexdigest()


def training_provenance(
    code: GitState, threads: int, seed: int, log: Mapping[str, object], state: Mapping[str, torch.Tensor]
) -> dict[str, object]:
    """The ``provenance`` entries every trained card has: code, libraries, threads, seed, the fit's log, weights.

    Callers add what is particular to their model (an init's or an encoder's weights hash) after these keys.
    """
    return {
        'commit': code.commit,
        'dirty': code.dirty,
        'modified_files': list(code.modified),
        'versions': library_versions(),
        'threads': threads,
        'deterministic_algorithms': True,
        'seed': seed,
        'steps': log['steps'],
        'kept_step': log['best_step'],
        'stopped_by': log['stopped_by'],
        'weights_sha256': weights_sha256(state),
    }


def files_sha256(paths: Iterable[Path], root: Path) -> str:
    """SHA-256 of the files' paths relative to ``root`` and their bytes (a fingerprint of the data read)."""
    digest = hashlib.sha256()
    for path in paths:
        digest.update(f'{Path(path).relative_to(root).as_posix()}\n'.encode())
        digest.update(Path(path).read_bytes())
    return digest.hexdigest()


def stream_seed(seed: int, stream: int) -> int:
    """A 63-bit seed of the named random stream ``stream`` of run seed ``seed`` (for torch generators)."""
    return int(np.random.SeedSequence([seed, stream]).generate_state(2, np.uint64)[0] >> np.uint64(1))


def pin_steps(argv: list[str], steps: int, budget_flag: str, steps_flag: str = '--max-steps') -> list[str]:
    """``argv`` with ``steps_flag steps`` and ``budget_flag off``: the run's optimiser steps, whatever the machine.

    Early stopping decides at validations only, so a run that stopped by patience (or at its budget) at step S
    validates and stops at S again when S is its step limit: pinning the steps run reproduces the same run.
    """
    out = list(argv)
    for flag, value in ((steps_flag, str(steps)), (budget_flag, 'off')):
        if flag in out:
            out[out.index(flag) + 1] = value
        else:
            out += [flag, value]
    return out


def commands(argv: list[str], steps: int, budget_flag: str, output: str) -> dict[str, object]:
    """The card's ``provenance`` entries of a command-line run: as run, pinned (``reproduce``), output card."""
    return {'command': list(argv), 'reproduce': pin_steps(argv, steps, budget_flag), 'output': output}


@contextlib.contextmanager
def deterministic_torch(threads: int) -> Iterator[None]:
    """``threads`` intra-op threads and ``torch.use_deterministic_algorithms`` for the duration, then restored.

    On this CPU, with the same code, data, seed and steps, runs are bit-identical at a fixed thread count (checked
    by ``dynoslam card check`` and test/test_cards.py); the thread count is part of the reproduce command because
    a reduction split over other threads may sum in another order.
    """
    threads_before, deterministic_before = torch.get_num_threads(), torch.are_deterministic_algorithms_enabled()
    torch.set_num_threads(threads)
    torch.use_deterministic_algorithms(True)
    try:
        yield
    finally:
        torch.use_deterministic_algorithms(deterministic_before)
        torch.set_num_threads(threads_before)


class Verdict(enum.Enum):
    """How a re-run compares with the card it re-ran."""

    IDENTICAL = 'identical'  # bit-identical weights and equal metrics
    CLOSE = 'close'  # every weight within WEIGHT_TOLERANCE and every metric within METRIC_TOLERANCE
    DIFFERS = 'differs'


@dataclass(frozen=True)
class Comparison:
    """Weights and metrics of a re-run against the card's."""

    verdict: Verdict
    weights_identical: bool
    max_weight_difference: float | None  # max |a - b| over every weight; None if the tensors do not match up
    max_metric_difference: float | None  # max relative difference over the metrics both have; None if none
    differing_metrics: tuple[str, ...]  # metrics beyond METRIC_TOLERANCE, or present in one card only
    expected_sha256: str
    actual_sha256: str


def numeric_leaves(tree: object, prefix: str = '') -> dict[str, float]:
    """Every number of a nested dict as 'a.b.c' -> value (booleans and None skipped)."""
    if isinstance(tree, Mapping):
        out: dict[str, float] = {}
        for key, value in tree.items():
            out |= numeric_leaves(value, f'{prefix}{key}.')
        return out
    if isinstance(tree, int | float) and not isinstance(tree, bool):
        return {prefix.rstrip('.'): float(tree)}
    return {}


def _relative_difference(a: float, b: float) -> float:
    if a == b or (np.isnan(a) and np.isnan(b)):
        return 0.0
    return abs(a - b) / max(abs(a), abs(b), 1e-12)


def compare_runs(
    expected_metrics: Mapping,
    expected_state: Mapping[str, torch.Tensor],
    actual_metrics: Mapping,
    actual_state: Mapping[str, torch.Tensor],
) -> Comparison:
    """The verdict on a re-run: its weights against the card's (hash, max |difference|), then its metrics."""
    expected_sha, actual_sha = weights_sha256(expected_state), weights_sha256(actual_state)
    max_weight = None
    if list(expected_state) == list(actual_state) and all(
        expected_state[k].shape == actual_state[k].shape for k in expected_state
    ):
        max_weight = max(
            (float((expected_state[k].double() - actual_state[k].double()).abs().max()) for k in expected_state
             if expected_state[k].numel()),
            default=0.0,
        )
    expected, actual = numeric_leaves(expected_metrics), numeric_leaves(actual_metrics)
    shared = sorted(set(expected) & set(actual))
    differences = {key: _relative_difference(expected[key], actual[key]) for key in shared}
    beyond = {key for key, value in differences.items() if value > METRIC_TOLERANCE}
    differing = sorted(beyond | (set(expected) ^ set(actual)))
    max_metric = max(differences.values(), default=None)
    identical = expected_sha == actual_sha
    if identical and not differing and not any(differences.values()):
        verdict = Verdict.IDENTICAL
    elif max_weight is not None and max_weight <= WEIGHT_TOLERANCE and not differing:
        verdict = Verdict.CLOSE
    else:
        verdict = Verdict.DIFFERS
    return Comparison(verdict, identical, max_weight, max_metric, tuple(differing), expected_sha, actual_sha)
