"""EOF predictive filters: ``F = P Dᵀ (D Dᵀ + αI)⁻¹`` from streamed lag covariances.

Pure numpy/scipy; no files. Notation as in :mod:`telemetry_tools.control.covariance`: history
``h_t = [x_t; x_{t-1}; …; x_{t-n+1}]`` (newest first, ``N = m·n``), target ``x_{t+lag}``,
prediction ``F h_t`` made at ``t`` for frame ``t + lag``.

Public API
----------
- :class:`EOF` ``(n=5, alpha=1.0, lag=2, target="state")``: scikit-learn style estimator.
  ``fit(X)`` trains on every history of ``X (T, m)`` whose target is inside ``X`` (prediction
  times ``n-1 … T-lag-1``, ``l = T-n+1-lag``); ``partial_fit(block)`` streams the same frames in
  blocks of any size (identical result) and is lazy: it only accumulates, ``finalize()`` solves
  (``predict`` calls it; reading a fitted attribute before it raises :class:`NotFittedError`);
  ``fit`` solves before it returns. ``predict(X)`` returns the predictions made at
  ``t = n-1 … T-1``, shape ``(T-n+1, m)``. Fitted: ``filter_ (m, N)`` (columns grouped newest
  frame first), ``n_train_``, ``alpha_`` (absolute α used), ``eigenvalues_`` (min, max of
  ``D Dᵀ``; exact up to ``N = 2 000``, above it Rayleigh-quotient bounds from the factor,
  :func:`~telemetry_tools.control.linalg.eigenvalue_range`), ``rank_`` (effective rank, see below), ``full_rank_`` (``n`` × the numerical rank of
  one frame's covariance), ``spectrum_`` (eigenvalues of the lag-0 block ``Σ x_t x_tᵀ``,
  descending), ``method_`` (``"cholesky"`` or ``"eigh"``), ``n_features_in_`` (``m``).
  ``get_params`` / ``set_params`` as in scikit-learn (:class:`~telemetry_tools.control.base.ParamsMixin`).
- :func:`parse_alpha` ``(value) -> (float, relative)`` and :func:`resolve_alpha`
  ``(value, alpha_unit) -> float``: ``alpha`` is in data units squared (nm² for OPD); a string
  ``"1e-6rel"`` means that fraction of the mean eigenvalue per coordinate,
  ``trace(Σ_t x_t x_tᵀ)/m`` over the training prediction times (= ``trace(D Dᵀ)/N`` up to edge
  terms, but independent of ``n`` so one factorisation serves a grid's every ``n``).
- :class:`FactoredFilters` ``(equations, alpha)``: one Cholesky factor ``L`` of the ``n_max``
  system serves every ``n ≤ n_max`` (the factor of a leading block is the leading block of the
  factor; ``G = (P Dᵀ) L⁻ᵀ`` has leading columns equal to the smaller problem's).
  ``filter(n)``, ``rank(ns)``, ``residual_rms(frames, t0, E, ns)`` → ``{n: (E,)}``, the
  evaluation frames scored for every ``n`` in one pass over them, by whichever of two exact
  schemes costs less (:func:`score_costs`): a running sum over history blocks,
  ``F_n h = Σ_{b<n} G_b z_b`` with ``z = L⁻¹ h_{n_max}`` (``N²·E`` in a triangular solve plus
  ``2·m·N·E``), or explicit filters (``m·N_n²`` each) applied by one GEMM per ``n``
  (``2·m·N_n·E``) — the second wins for a few ``n`` (annealing, single cells) and for a whole
  grid when ``N ≪ E``.
- :class:`EigenFilters` ``(equations)``: one eigen-decomposition serves many α for one ``(l, n)``
  (``filter(alpha)``, ``residual_rms(frames, t0, E, alphas)``). It costs ≈ 7× a Cholesky solve
  once, then ``2·m·N²`` per filter (or ``2·m·N·E`` per scored α); it pays from ≈ 14 α values
  on (DESIGN.md, ``N = 5 412``; ``benchmarks/bench_eof.py`` measures it here).
- :func:`residual_rms` ``(frames, l, n, alpha, lag, start, eval_frames, target)``: per-frame
  residual RMS (nm, piston removed) of one cell, evaluation prediction times
  ``[start + l, start + l + E)``, as ``tt replay`` scores it.

Effective rank
--------------
``rank_`` is the ridge's degrees of freedom rounded, ``Σ λᵢ/(λᵢ + α) = N − α·tr((D Dᵀ + αI)⁻¹)``:
directions the data determine much better than the regulariser count 1, those α swamps count 0
(with ``α = 0``: the number of eigenvalues above ``N·ε·λmax``). Exact for ``N ≤ 4 000``, above
that a 64-probe Hutchinson estimate (± ≈ ``√(2(N − df)/64)``). Data with piston/tip/tilt removed
have ``3n`` null directions, so ``full_rank_`` (``n`` × the numerical rank of one frame's
covariance) is the rank such data can reach. :class:`EOF` warns when ``rank_ < 0.5·full_rank_``
(half the history directions are not determined by the training data). The ratio alone does not
tell a good filter from a bad one: on the default 24 px case (box-averaged screens, which are
smoother than interpolated ones, so the ridge rightly swamps more directions) ``n = 5`` reaches
0.59 at ``l = 20 000`` and 0.70 at ``l = 60 000`` (EOF 4.3 and 2.0 nm against 24 nm without
prediction), while ``n = 2, l = 10 000`` reaches 0.81 and is worse than no prediction (81 nm);
what separates them is the number of histories per unknown, hence the second warning, when
``n_train_ < 10·m·n`` (EOF needs ``l`` of tens of times ``m·n`` before it beats no prediction).
"""

from __future__ import annotations

import warnings
from typing import Any

import numpy as np

from telemetry_tools.control.base import ParamsMixin, not_fitted
from telemetry_tools.control.covariance import (
    LagCovariances,
    NormalEquations,
    _check_lag_n,
    _check_target,
    normal_equations,
)
from telemetry_tools.control.filters import (
    SPECTRUM_EXACT_MAX,
    FactoredFilters,
    parse_alpha,
    resolve_alpha,
)
from telemetry_tools.errors import TTError
from telemetry_tools.validation import check_points


def residual_rms(frames: np.ndarray, l: int, n: int, alpha: float | str = 1.0,  # noqa: E741
                 lag: int = 2, start: int | None = None, eval_frames: int | None = None,
                 target: str = "state") -> np.ndarray:
    """Per-frame residual RMS (nm, piston removed) of one EOF cell, as ``tt replay`` scores it.

    Training prediction times ``[start, start + l)`` (``start`` defaults to ``n - 1``), evaluation
    prediction times ``[start + l, start + l + E)`` with targets ``lag`` frames later; ``E``
    defaults to every frame left. Returns ``(E,)``.
    """
    n, lag = _check_lag_n(n, lag)
    _check_target(target)
    start = n - 1 if start is None else int(start)
    eq = normal_equations(frames, n, lag, start, l, target)
    ff = FactoredFilters(eq, alpha, overwrite=True)
    return ff.residual_rms(frames, start + int(l), eval_frames, [n])[n]


#: Warn when the effective rank is below this fraction of the rank the data can reach.
RANK_WARN = 0.5

class EOF(ParamsMixin):
    """EOF predictive filter ``F = P Dᵀ (D Dᵀ + αI)⁻¹`` (scikit-learn style).

    Parameters
    ----------
    n : int
        History length in frames (``≥ 1``).
    alpha : float or str
        Ridge regularisation in data units squared (nm² for OPD; 1 rad² at 500 nm ≈ 6 333 nm²),
        or a fraction of the mean eigenvalue per coordinate such as ``"1e-6rel"``.
    lag : int
        Frames between the newest history frame and the predicted one (``≥ 1``).
    target : str
        ``"state"`` fits ``x(t+lag)``; ``"increment"`` fits ``x(t+lag) − x(t)`` and predicts
        ``x(t) + F h_t``, so the regularisation shrinks toward "no prediction" instead of zero.
    chunk : int
        Frames per GEMM in the covariance pass.

    Attributes are listed in the module docstring. :meth:`fit` computes them; after
    :meth:`partial_fit` they exist once :meth:`finalize` (or :meth:`predict`, which calls it) has
    solved. Before that, reading one raises :class:`~telemetry_tools.errors.NotFittedError`.
    """

    _FITTED = ("filter_", "n_train_", "alpha_", "eigenvalues_", "rank_", "full_rank_",
               "spectrum_", "method_", "n_features_in_")

    def __init__(self, n: int = 5, alpha: float | str = 1.0, lag: int = 2,
                 target: str = "state", chunk: int = 2048) -> None:
        self.n = n
        self.alpha = alpha
        self.lag = lag
        self.target = target
        self.chunk = chunk
        self._acc: LagCovariances | None = None
        self._earlier: NormalEquations | None = None  # runs closed by break_run()
        self._released = False
        self._solved = False

    def __getattr__(self, name: str) -> Any:
        # Only reached when normal lookup fails: a fitted attribute that is not there yet.
        if name in EOF._FITTED:
            pending = self.__dict__.get("_acc") is not None or \
                self.__dict__.get("_earlier") is not None
            raise not_fitted(self, "finalize() after partial_fit" if pending else "fit")
        raise AttributeError(f"{type(self).__name__!r} object has no attribute {name!r}")

    def _clear_fitted(self) -> None:
        for name in EOF._FITTED:
            self.__dict__.pop(name, None)
        self._solved = False

    # -- training --------------------------------------------------------------------------
    def _validate(self) -> None:
        _check_lag_n(self.n, self.lag)
        _check_target(self.target)
        parse_alpha(self.alpha)

    def fit(self, X: np.ndarray) -> EOF:
        """Train on every history of ``X (T, m)`` whose target is inside ``X``."""
        self._validate()
        x = check_points(X)
        need = self.n + self.lag
        if x.shape[0] < need:
            raise TTError(f"EOF needs at least n + lag = {need} frames to train, got "
                          f"{x.shape[0]}")
        self._acc, self._earlier, self._released = None, None, False
        self._clear_fitted()
        for s in range(0, x.shape[0], max(self.chunk, 1)):
            self.partial_fit(x[s:s + self.chunk])
        self.finalize(release=True, _stacklevel=4)  # warnings point at the caller of fit
        return self

    def partial_fit(self, block: np.ndarray) -> EOF:
        """Add the next consecutive frames ``(k, m)`` (any ``k``); results equal :meth:`fit`."""
        if self._released:
            raise TTError("this EOF was trained with fit(), which releases its streaming state; "
                          "use partial_fit from the start to keep adding frames")
        x = check_points(block, "a block of frames")
        if self._acc is None:
            self._validate()
            self._acc = LagCovariances(x.shape[1], self.n, self.lag, chunk=self.chunk)
        self._acc.update(x)
        self._clear_fitted()
        return self

    def break_run(self) -> EOF:
        """The next :meth:`partial_fit` block does not follow the last one (dropped frames).

        No history spans the break: the frames so far form a run of their own, whose normal
        equations are added to those of the later runs (a run too short for one history adds
        nothing).
        """
        if self._acc is not None:
            if self._acc.l >= 1:
                eq = self._acc.sums(copy=False).equations(target=self.target)
                self._earlier = eq if self._earlier is None else self._earlier + eq
            self._acc = None
            self._clear_fitted()
        return self

    def finalize(self, release: bool = False, _stacklevel: int = 3) -> EOF:
        """Solve for the filter now (``release`` frees the streaming state)."""
        if not self._solved:
            eq = None
            if self._acc is not None and self._acc.l >= 1:
                # Without release the accumulator may go on, so its sums are copied.
                sums = self._acc.sums(copy=not release)
                eq = sums.equations(target=self.target)
                del sums  # the lag covariances are not needed for the solve: free them first
            if self._earlier is not None:
                eq = self._earlier if eq is None else self._earlier + eq
            if eq is None:
                if self._acc is not None:
                    self._acc.sums()  # raises the "not enough frames" error
                raise not_fitted(self, "fit or partial_fit")
            if release:
                self._acc, self._earlier, self._released = None, None, True
            self.__dict__.update(self._solve(eq, _stacklevel))
            self._solved = True
        return self

    def _solve(self, eq: NormalEquations, stacklevel: int = 3) -> dict[str, Any]:
        from scipy.linalg import eigvalsh
        from threadpoolctl import threadpool_limits

        from telemetry_tools.control.linalg import (
            eigenvalue_range,
            ridge_df,
            ridge_df_from_factor,
            solve_ridge,
        )

        m, n, N = eq.m, eq.n, eq.N
        alpha = resolve_alpha(self.alpha, eq.alpha_unit)
        # Tridiagonalisation is memory-bound level-2 BLAS: a second thread barely helps when
        # idle and, with the other core busy, made it 4-20x slower (m = 1 804: 0.7 s on one
        # thread, 3-15 s on two, measured under load).
        with threadpool_limits(limits=1, user_api="blas"):
            spectrum = eigvalsh(np.array(eq.gram[:m, :m]), overwrite_a=True,
                                check_finite=False)[::-1].copy()
        s_tol = m * np.finfo(float).eps * max(float(spectrum[0]), 0.0)
        full_rank = n * int(np.count_nonzero(spectrum > s_tol))
        lam = None
        if N <= SPECTRUM_EXACT_MAX:
            with threadpool_limits(limits=1, user_api="blas"):
                lam = eigvalsh(np.array(eq.gram), overwrite_a=True, check_finite=False)
            ev = (float(lam[0]), float(lam[-1]))
        # (above it the range comes from the factor: no N × N work array anywhere in the solve;
        # the frame spectrum beside the range in a second thread gained nothing idle: 1.76 s
        # against 1.69 s one after the other at N = 9 020, measured)
        sol = solve_ridge(eq.gram, eq.cross, alpha, overwrite=True)
        if sol.method == "eigh":
            lam = sol.eigenvalues
            ev = (float(lam[0]), float(lam[-1]))
        if lam is not None:
            df = ridge_df(lam, alpha)
        else:
            L = sol.factor
            df = ridge_df_from_factor(L, alpha)[0]
            ev = eigenvalue_range(L, alpha)
        rank = int(round(df))
        fitted = {"filter_": sol.filter, "n_train_": eq.l, "alpha_": alpha,
                  "eigenvalues_": ev, "rank_": rank, "full_rank_": full_rank,
                  "spectrum_": spectrum, "method_": sol.method, "n_features_in_": m}
        if rank < RANK_WARN * full_rank:
            warnings.warn(
                f"EOF: D Dᵀ is rank-deficient: effective rank {rank} of m·n = {N} (m = {m}, "
                f"n = {n}; these data reach at most {full_rank}) at α = {alpha:.4g}; the filter "
                f"is under-determined: use a longer training window (l = {eq.l}), a smaller n, a "
                "larger alpha or target='increment'", RuntimeWarning, stacklevel=stacklevel)
        if eq.l < 10 * N:
            warnings.warn(
                f"EOF: {eq.l} training histories is less than 10·m·n = {10 * N}; EOF needs l of "
                "tens of times m·n before it beats no prediction (use a longer l, a smaller n, "
                "or target='increment')", RuntimeWarning, stacklevel=stacklevel)
        return fitted

    # -- prediction ------------------------------------------------------------------------
    def predict(self, X: np.ndarray, chunk: int = 4096) -> np.ndarray:
        """Predictions made at ``t = n-1 … T-1`` (for frames ``t + lag``), ``(T-n+1, m)``."""
        self.finalize(_stacklevel=4)  # solves what partial_fit accumulated (fit has already)
        F = self.filter_
        m, n = self.n_features_in_, int(self.n)
        x = np.asarray(X)
        if x.ndim != 2 or x.shape[1] != m:
            raise TTError(f"frames must have shape (frames, {m}) like the training data; got "
                          f"{x.shape}")
        T = x.shape[0]
        if T < n:
            raise TTError(f"prediction needs at least n = {n} frames, got {T}")
        out = np.empty((T - n + 1, m))
        # Two work arrays for every chunk (the float64 frames and their product): fresh ones
        # per term were new pages each time.
        rows = min(chunk, T - n + 1)
        cast = None if x.dtype == np.float64 else np.empty((rows, m))
        prod = np.empty((rows, m))
        for c0 in range(n - 1, T, chunk):
            c1 = min(c0 + chunk, T)
            o = out[c0 - n + 1:c1 - n + 1]
            o[...] = x[c0:c1] if self.target == "increment" else 0.0
            p = prod[:c1 - c0]
            for b in range(n):
                xb = x[c0 - b:c1 - b]
                if cast is not None:
                    xb = cast[:c1 - c0]
                    xb[...] = x[c0 - b:c1 - b]
                np.matmul(xb, F[:, b * m:(b + 1) * m].T, out=p)
                o += p
        return out
