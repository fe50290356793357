"""How fast the machine is at the moment a benchmark runs: two fixed workloads timed beside its figures.

Why: this project's machines are virtual and share their host. The same stochastic forecast (shipped GAT, 15
pedestrians x 32 samples x 20 steps, one thread, idle machine) measured a median of 10.7 ms at 05:23 and 18.9 ms
at 10:45 on Dec 17 (``dynoslam bench predictor``), its CVM forecast 0.096 and 0.159 ms: the whole machine was
slower, not the code. A latency figure without the speed it was measured at cannot be compared with another one.
The forecast is bound by per-operation overhead (interpreter dispatch) and by small matrix products, so the
probe times one of each.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

PYTHON_LOOP = 50_000  # iterations of the interpreter workload (~10 ms on the 2-core machine, slow hour)
GEMM_SHAPE = (64, 48, 495)  # (out, in, columns): the GAT head's product for 33 scene copies x 15 pedestrians
GEMM_CALLS = 200  # products per timing


@dataclass(frozen=True)
class MachineSpeed:
    """Two fixed workloads, each the median of ``repeats`` timings; larger times mean a slower machine."""

    python_ms: float  # [ms] a fixed pure-Python loop (PYTHON_LOOP iterations): interpreter speed
    gemm_gflops: float  # [GFLOP/s] float32 torch products of GEMM_SHAPE on one thread
    repeats: int

    def describe(self) -> str:
        """One line for a page."""
        return (
            f'a fixed Python loop {self.python_ms:.1f} ms, float32 matrix products {self.gemm_gflops:.1f} GFLOP/s '
            f'(one thread; medians of {self.repeats})'
        )


def _python_loop(count: int) -> int:
    total = 0
    for i in range(count):
        total += i * i % 7
    return total


def measure(repeats: int = 9) -> MachineSpeed:
    """Time both workloads ``repeats`` times on the calling thread (torch limited to one thread meanwhile)."""
    import torch

    if repeats < 1:
        raise ValueError(f'repeats must be >= 1, got {repeats}')
    python_s = []
    for _ in range(repeats):
        start = time.perf_counter()
        _python_loop(PYTHON_LOOP)
        python_s.append(time.perf_counter() - start)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        rows, inner, columns = GEMM_SHAPE
        generator = torch.Generator().manual_seed(0)
        weight = torch.randn(rows, inner, generator=generator)
        inputs = torch.randn(inner, columns, generator=generator)
        out = torch.empty(rows, columns)
        torch.mm(weight, inputs, out=out)  # warm-up
        gemm_s = []
        for _ in range(repeats):
            start = time.perf_counter()
            for _ in range(GEMM_CALLS):
                torch.mm(weight, inputs, out=out)
            gemm_s.append((time.perf_counter() - start) / GEMM_CALLS)
    finally:
        torch.set_num_threads(threads)
    flops = 2.0 * rows * inner * columns
    return MachineSpeed(1e3 * float(np.median(python_s)), flops / float(np.median(gemm_s)) * 1e-9, repeats)
