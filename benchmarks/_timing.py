"""Timing shared by the benchmark scripts (run as ``python benchmarks/NAME.py``)."""

from __future__ import annotations

import hashlib
import time
from collections.abc import Callable
from typing import Any


def timed(fn: Callable[[], Any], repeat: int = 1) -> tuple[float, Any]:
    """Best wall time of ``repeat`` calls of ``fn`` and the last call's result.

    The best, not the mean: on a shared machine the minimum is the least disturbed run.
    """
    best, out = float("inf"), None
    for _ in range(repeat):
        t = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t)
    return best, out


def best(fn: Callable[[], Any], repeat: int = 3) -> float:
    """Best wall time of ``repeat`` calls of ``fn``."""
    return timed(fn, repeat)[0]


def gemm_seconds(size: int, repeat: int = 3) -> float:
    """Best time of one float64 ``size × size`` GEMM (the reference rate every stage is set
    against: ``2·size³ / seconds`` flop/s)."""
    import numpy as np

    rng = np.random.default_rng(0)
    a, b = rng.standard_normal((size, size)), rng.standard_normal((size, size))
    return best(lambda: a @ b, repeat)


def file_sha256(path: Any) -> str:
    """SHA-256 of a file's bytes, read 16 MB at a time."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        while piece := fh.read(1 << 24):
            h.update(piece)
    return h.hexdigest()
