"""The speed reference every timing is stated with: a 2048 x 2048 fp32 matmul, measured in the same run.

Machines differ by 2-3x, so a time in ms or a step rate holds only together with this number (DEVELOPERS.md).
"""
from __future__ import annotations

import statistics
import time

import torch


def matmul_gflops(size: int = 2048, repeats: int = 10, threads: int | None = None, statistic: str = "best",
                  warmups: int = 1) -> float:
    """GFLOP/s of one ``size`` x ``size`` fp32 matmul on the CPU (2 size^3 flops each), over ``repeats`` timings.

    ``statistic`` "best" (the quick start's plan: the machine's speed when nothing else runs) or "median" (the
    benchmark's reference: the speed its rows actually shared the machine at).
    """
    if statistic not in ("best", "median"):
        raise ValueError(f"statistic must be 'best' or 'median', not {statistic!r}")
    previous = torch.get_num_threads()
    if threads:
        torch.set_num_threads(threads)
    try:
        generator = torch.Generator().manual_seed(0)  # draws nothing from the global RNG: a training run can measure
        a, b = torch.randn(size, size, generator=generator), torch.randn(size, size, generator=generator)
        for _ in range(warmups):  # allocation and the BLAS thread pool
            a @ b
        times = []
        for _ in range(repeats):
            start = time.perf_counter()
            a @ b
            times.append(time.perf_counter() - start)
    finally:
        torch.set_num_threads(previous)
    seconds = min(times) if statistic == "best" else statistics.median(times)
    return 2.0 * size ** 3 / seconds / 1e9
