"""How fast this machine is while a benchmark runs: a reference for its timings.

The machines the project runs on are virtual, and a core's speed moves with what else the
host runs. On the same kind of 2-core VM the Bayesian UNet's S = 10 update took 18–20 ms in
one session and 20–29 ms in the next, for the same code, and in the second a 1024² float32
matrix product ran at 52–74 GFLOP/s per core from one minute to the next. A latency is only
comparable across runs next to a reading of the machine taken beside it.
"""

from __future__ import annotations

import time

GEMM_SIZE = 512  # square float32 matrices: in cache-friendly blocks, compute-bound on any x86 core
GEMM_REPEATS = 4  # 1.1 GFLOP a run: about 10 ms on two cores


def gemm_gflops(size: int = GEMM_SIZE, repeats: int = GEMM_REPEATS) -> float:
    """Float32 matrix-product throughput [GFLOP/s] on torch's current threads, best of three.

    The best of three short runs rather than their mean, so that a moment of preemption by the
    host does not read as a slow machine.
    """
    import torch

    generator = torch.Generator().manual_seed(0)
    a = torch.rand(size, size, generator=generator)
    b = torch.rand(size, size, generator=generator)
    a @ b  # the first product allocates and picks its kernel
    best = float("inf")
    for _ in range(3):
        start = time.perf_counter()
        for _ in range(repeats):
            a @ b
        best = min(best, time.perf_counter() - start)
    return 2 * size**3 * repeats / best / 1e9
