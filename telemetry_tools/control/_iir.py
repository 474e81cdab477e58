"""``scipy.signal.lfilter`` with initial conditions, without importing ``scipy.signal``.

``import scipy.signal`` took 0.40 s here (it pulls in ``scipy.stats``), paid by every
``tt ingest`` of a bench and every closed-loop check for one routine: the bench's modal
integrator runs a short IIR filter per mode. ``lfilter`` hands any filter with ``len(a) > 1``
to the C routine ``_linear_filter`` of the extension ``scipy/signal/_sigtools``, which loads on
its own in about 1 ms. :func:`lfilter` calls that routine exactly as ``lfilter`` does (the same
bits, tested), and falls back to ``scipy.signal.lfilter`` whenever the routine cannot be found,
loaded, or does not behave as expected on a small exact case (a scipy that moved or renamed
it), or the input is not the case it covers (1-d float64, ``len(a) > 1``).
"""

from __future__ import annotations

import importlib.machinery
import importlib.util
import sys
import threading
from collections.abc import Callable
from typing import Any

import numpy as np

_MODULE = "scipy.signal._sigtools"
_UNSET: Any = object()
_fast: Any = _UNSET                    # the routine, or None once it proved unusable
_lock = threading.Lock()               # the closed-loop check may filter on its own thread


def _behaves(fn: Callable[..., Any]) -> bool:
    """True if ``fn(b, a, x, axis, zi)`` returns ``(y, zf)`` of lfilter on an exact case.

    ``y = 0.5 x + 0.5 y[-1]`` from the state 0.25: every value is a power of two, so the
    expected outputs are exact whatever the order of the operations.
    """
    try:
        y, zf = fn(np.array([1.0]), np.array([2.0, -1.0]), np.array([2.0, 0.0, 0.0]), -1,
                   np.array([0.25]))
    except (TypeError, ValueError, AttributeError):
        return False
    return (isinstance(y, np.ndarray) and isinstance(zf, np.ndarray)
            and y.tolist() == [1.25, 0.625, 0.3125] and zf.tolist() == [0.15625])


def _load() -> Callable[..., Any] | None:
    """``_linear_filter`` from scipy's ``_sigtools`` extension, or None if unusable."""
    try:
        mod = sys.modules.get(_MODULE)
        if mod is None:
            # The package's folder without running scipy/signal/__init__.py (find_spec of a
            # submodule imports its parent, scipy, which loads its subpackages lazily).
            pkg = importlib.util.find_spec("scipy.signal")
            if pkg is None or not pkg.submodule_search_locations:
                return None
            spec = importlib.machinery.PathFinder.find_spec(
                _MODULE, list(pkg.submodule_search_locations))
            if spec is None or spec.loader is None or not isinstance(
                    spec.loader, importlib.machinery.ExtensionFileLoader):
                return None
            # A single-phase extension enters itself in sys.modules under this name at
            # load, so a later ``import scipy.signal`` reuses this very module.
            mod = importlib.util.module_from_spec(spec)
            spec.loader.exec_module(mod)
        fn = mod._linear_filter
    except (ImportError, AttributeError, OSError, ValueError):
        return None
    return fn if _behaves(fn) else None


def _linear_filter() -> Callable[..., Any] | None:
    """The routine, loaded once per process (None: use ``scipy.signal.lfilter``)."""
    global _fast
    if _fast is _UNSET:
        with _lock:
            if _fast is _UNSET:
                _fast = _load()
    return _fast


def lfilter(b: np.ndarray, a: np.ndarray, x: np.ndarray,
            zi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``scipy.signal.lfilter(b, a, x, zi=zi)`` for 1-d arrays: ``(y, zf)``, the same bits.

    Parameters
    ----------
    b, a : arrays (nb,), (na,)
        Numerator and denominator (``a[0]`` normalises, as in lfilter).
    x : array (k,)
        Input.
    zi : array (max(na, nb) − 1,)
        Initial state of the direct form II transposed filter.
    """
    fn = _linear_filter()
    b, a, x, zi = np.atleast_1d(b), np.atleast_1d(a), np.asarray(x), np.asarray(zi)
    if (fn is not None and a.ndim == 1 and a.size > 1 and b.ndim == 1 and b.size > 0
            and x.ndim == 1 and all(v.dtype == np.float64 for v in (a, b, x, zi))):
        # lfilter's own call for len(a) > 1: _linear_filter(b, a, x, axis, zi), no casts.
        return fn(b, a, x, -1, zi)
    from scipy.signal import lfilter as scipy_lfilter

    return scipy_lfilter(b, a, x, zi=zi)
