"""The machine's own limits, measured in the run that reports against them.

A benchmark's seconds on a shared 2-core machine move with its neighbours (the same code's
``pair6k_seconds`` read 50 s one day and 22 s another); the GEMM throughput measured beside them
says how fast the machine was at the time.
"""

from __future__ import annotations

import time

import torch

GEMM_SIZE = 2048
"""Side of the square matrices of the GEMM peak: large enough for the matrix units' peak."""
GEMM_SMALLEST = 128
"""Side the GEMM peak starts from: a precision without units of its own (bf16 on a CPU without
AVX-512 runs about 1 GFLOP/s, 25 s for one 2048-square product) is measured on the largest
doubling of it whose product takes at most an eighth of the time budget."""


def gemm_gflops(
    dtype: torch.dtype = torch.float32, seconds: float = 1.0, device: str = "cpu"
) -> float:
    """Throughput (GFLOP/s) of square matrix products in ``dtype`` over ``seconds``, after
    warm-up, on torch's current threads (or on ``device``'s GPU): GEMM_SIZE-square, or smaller
    where one product would take more than an eighth of ``seconds`` (``GEMM_SMALLEST``)."""
    generator = torch.Generator().manual_seed(0)
    size = GEMM_SMALLEST
    while True:
        a, b = (torch.randn(size, size, generator=generator).to(device, dtype) for _ in range(2))
        torch.mm(a, b)
        synchronize(device)
        started = time.perf_counter()
        torch.mm(a, b)
        synchronize(device)
        if size >= GEMM_SIZE or (time.perf_counter() - started) * 8 * 8 > seconds:
            break
        size *= 2
    products, started = 0, time.perf_counter()
    while (elapsed := time.perf_counter() - started) < seconds:
        torch.mm(a, b)
        products += 1
        if products % 16 == 0:
            synchronize(device)
    synchronize(device)
    elapsed = time.perf_counter() - started
    return 2 * size**3 * products / elapsed / 1e9


def synchronize(device: str | torch.device) -> None:
    """Wait for the work queued on ``device`` (a GPU's kernels run asynchronously)."""
    if torch.device(device).type == "cuda":
        torch.cuda.synchronize(device)
