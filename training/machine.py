"""The speed reference every timing is stated with: a 2048 x 2048 fp32 matmul, measured in the same run.

Machines differ by 2-3x, so a time in ms or a step rate holds only together with this number (DEVELOPERS.md).
"""
from __future__ import annotations

import time

import torch


def matmul_gflops(size: int = 2048, repeats: int = 10, threads: int | None = None) -> float:
    """Best-of-``repeats`` GFLOP/s of one ``size`` x ``size`` fp32 matmul on the CPU (2 size^3 flops each)."""
    previous = torch.get_num_threads()
    if threads:
        torch.set_num_threads(threads)
    try:
        a, b = torch.randn(size, size), torch.randn(size, size)
        a @ b  # warm-up: allocation and the BLAS thread pool
        best = float("inf")
        for _ in range(repeats):
            start = time.perf_counter()
            a @ b
            best = min(best, time.perf_counter() - start)
    finally:
        torch.set_num_threads(previous)
    return 2.0 * size ** 3 / best / 1e9
