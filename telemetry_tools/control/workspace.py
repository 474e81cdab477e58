"""Work arrays kept between calls (one dict per owner, one flat float64 array per name).

On the project's 2-core VM the first touch of fresh memory costs 5-13 s per GB, against
0.14 s per GB to rewrite memory already held, so block-by-block code (grid scoring, the bench
emulator's integrator, the streaming POL) rewrites the same arrays instead of allocating them.
"""

from __future__ import annotations

import numpy as np


def work_array(workspace: dict[str, np.ndarray] | None, name: str, rows: int,
               cols: int, dtype: type = np.float64) -> np.ndarray:
    """A C-ordered ``(rows, cols)`` array of ``dtype`` (default float64) on the memory of
    ``workspace[name]``.

    The leading ``rows · cols`` elements of a flat array kept in ``workspace`` (so any shape of
    that size or smaller reuses it), replaced by a larger one when too small or of another
    dtype (the old one freed first). ``workspace`` None: a new array. Never return one of
    these to a caller that keeps it: the next call rewrites it.
    """
    size = rows * cols
    if workspace is None:
        return np.empty((rows, cols), dtype=dtype)
    a = workspace.get(name)
    if a is None or a.size < size or a.dtype != dtype:
        workspace.pop(name, None)
        a = workspace[name] = np.empty(size, dtype=dtype)
    return a[:size].reshape(rows, cols)
