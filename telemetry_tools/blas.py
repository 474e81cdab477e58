"""BLAS thread limits for small dense problems (a leaf module every layer may use)."""

from __future__ import annotations

import numpy as np


def eigh_one_thread(a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``numpy.linalg.eigh`` on one BLAS thread.

    Two OpenBLAS threads on a busy 2-core machine made this 40x slower (3.3 s vs 0.08 s).
    """
    from threadpoolctl import threadpool_limits

    with threadpool_limits(1):
        return np.linalg.eigh(a)
