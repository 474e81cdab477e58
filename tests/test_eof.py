"""EOF against the dense formula, shared-work filters against separate fits, physics of targets."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
import scipy.linalg as sl
from threadpoolctl import threadpool_limits

from telemetry_tools.control.covariance import GridCovariance, normal_equations
from telemetry_tools.control.eof import EOF, residual_rms
from telemetry_tools.control.filters import EigenFilters, FactoredFilters, parse_alpha
from telemetry_tools.control.linalg import (
    RANGE_ACCURACY,
    blas_guard,
    ridge_df,
    ridge_df_from_factor,
    solve_ridge,
)
from telemetry_tools.control.metrics import rms
from telemetry_tools.errors import NotFittedError, TTError


def dense_fit(X, n, lag, alpha, start, l, target="state"):  # noqa: E741
    """F = P Dᵀ (D Dᵀ + αI)⁻¹ with D built history by history."""
    x = np.asarray(X, dtype=np.float64)
    D = np.array([np.concatenate([x[t - b] for b in range(n)])
                  for t in range(start, start + l)]).T
    P = x[start + lag:start + l + lag].T
    if target == "increment":
        P = P - x[start:start + l].T
    G = D @ D.T
    return P @ D.T @ np.linalg.inv(G + alpha * np.eye(len(G))), G


def dense_predict(F, X, n, target="state"):
    x = np.asarray(X, dtype=np.float64)
    H = np.array([np.concatenate([x[t - b] for b in range(n)]) for t in range(n - 1, len(x))])
    return H @ F.T + (x[n - 1:] if target == "increment" else 0.0)


def rel(a, b):
    return float(np.abs(a - b).max() / np.abs(b).max())


def frozen_flow(T: int, side: int = 6, speed: float = 0.3, seed: int = 0) -> np.ndarray:
    """A smooth random field (Kolmogorov-like spectrum) translated ``speed`` px per frame."""
    rng = np.random.default_rng(seed)
    L = side + int(np.ceil(speed * T)) + 4
    ny, nx = 4 * side, 2 * L
    k = np.hypot(np.fft.fftfreq(nx)[None, :], np.fft.fftfreq(ny)[:, None])
    k[0, 0] = np.inf
    noise = rng.standard_normal((ny, nx)) + 1j * rng.standard_normal((ny, nx))
    f = np.fft.ifft2(k ** (-11 / 6) * noise).real[:side]
    f *= 100.0 / f.std()
    pos = np.arange(side)[None, :] + speed * np.arange(T)[:, None]
    i0 = np.floor(pos).astype(int)
    w = (pos - i0)[:, None, :]
    rows = np.arange(side)[None, :, None]
    out = (1 - w) * f[rows, i0[:, None, :]] + w * f[rows, i0[:, None, :] + 1]
    return out.reshape(T, side * side)


@pytest.mark.parametrize("n,lag,alpha,target,block", [
    (1, 1, 0.5, "state", 37),
    (2, 2, 1e-2, "state", 1000),
    (3, 2, 3.0, "increment", 29),
    (4, 3, "1e-3rel", "state", 5),
    (5, 1, "0.01rel", "increment", 64),
])
def test_eof_equals_the_dense_formula(n, lag, alpha, target, block):
    rng = np.random.default_rng(n + 10 * lag)
    T, m = 380, 6
    X = rng.standard_normal((T, m)) + 0.2
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a well-posed case warns about nothing
        model = EOF(n=n, alpha=alpha, lag=lag, target=target).fit(X)
    l = T - n + 1 - lag  # noqa: E741
    a, rel_ = parse_alpha(alpha)
    F0, G0 = dense_fit(X, n, lag, 0.0, n - 1, l, target)  # for the relative unit only
    alpha_abs = a * np.trace(G0[:m, :m]) / m if rel_ else a
    assert model.alpha_ == pytest.approx(alpha_abs, rel=1e-12)
    F0, G0 = dense_fit(X, n, lag, alpha_abs, n - 1, l, target)
    assert model.filter_.shape == (m, m * n)
    assert rel(model.filter_, F0) < 1e-8
    assert model.n_train_ == l
    lam = np.linalg.eigvalsh(G0)
    assert model.eigenvalues_ == pytest.approx((lam[0], lam[-1]), rel=1e-8)
    assert model.rank_ == round(float(np.sum(lam / (lam + alpha_abs))))
    Xe = rng.standard_normal((50, m))
    assert rel(model.predict(Xe), dense_predict(F0, Xe, n, target)) < 1e-8
    assert model.predict(Xe).shape == (50 - n + 1, m)
    # streaming in blocks that do not divide l gives the same filter
    stream = EOF(n=n, alpha=alpha, lag=lag, target=target)
    for s in range(0, T, block):
        stream.partial_fit(X[s:s + block])
    with pytest.raises(NotFittedError, match="finalize"):
        stream.filter_  # noqa: B018 - partial_fit only accumulates; finalize() solves
    assert rel(stream.finalize().filter_, F0) < 1e-8
    assert stream.n_train_ == l


def test_partial_fit_can_continue_after_reading_attributes():
    rng = np.random.default_rng(5)
    X = rng.standard_normal((500, 4))
    model = EOF(n=2, alpha=0.1, lag=2).partial_fit(X[:200])
    F_half, _ = dense_fit(X[:200], 2, 2, 0.1, 1, 197)
    assert rel(model.finalize().filter_, F_half) < 1e-8
    model.partial_fit(X[200:])
    assert not hasattr(model, "filter_")  # the half-data filter is gone, not served stale
    F_all, _ = dense_fit(X, 2, 2, 0.1, 1, 497)
    assert rel(model.finalize().filter_, F_all) < 1e-8
    with pytest.raises(TTError, match="partial_fit from the start"):
        EOF(n=2).fit(X).partial_fit(X)


def test_every_n_from_one_factor_equals_separate_fits():
    X = frozen_flow(1400, side=5, speed=0.27)
    n_max, lag, start, l = 4, 2, 3, 900  # noqa: E741
    eq = normal_equations(X, n_max, lag, start, l)
    alpha = 1e-6 * eq.alpha_unit  # frozen flow is ill-conditioned: keep the dense inverse exact
    ff = FactoredFilters(eq, alpha)
    t0, E = start + l, 300
    scores = ff.residual_rms(X, t0, E)
    ranks = ff.rank([1, 2, 3, 4])
    for n in range(1, n_max + 1):
        F_sep, G = dense_fit(X, n, lag, alpha, start, l)
        assert rel(ff.filter(n), F_sep) < 1e-8, n
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # frozen flow is rank-deficient for n > 1
            model = EOF(n=n, alpha=alpha, lag=lag).fit(X[start - n + 1:start + l + lag])
        assert rel(model.filter_, F_sep) < 1e-8, n
        pred = model.predict(X[t0 - n + 1:t0 + E])[:E]
        direct = rms(X[t0 + lag:t0 + lag + E] - pred)
        np.testing.assert_allclose(scores[n], direct, rtol=1e-6)
        lam = np.linalg.eigvalsh(G)
        assert ranks[n] == pytest.approx(np.sum(lam / (lam + alpha)), rel=1e-9)
    # the running-sum scoring really differs between n (prediction improves with history)
    assert np.median(scores[2]) < 0.95 * np.median(scores[1])
    # both scoring schemes (running sums over z = L⁻¹h, explicit filters) agree, for all n,
    # for a subset of n, and for the increment target
    for ns in (None, [2, 4], [3]):
        a = ff.residual_rms(X, t0, E, ns, chunk=128, scheme="running")
        b = ff.residual_rms(X, t0, E, ns, chunk=97, scheme="filters")
        assert sorted(a) == sorted(b) == sorted(ns or range(1, n_max + 1))
        for n in a:
            np.testing.assert_allclose(b[n], a[n], rtol=1e-9)
            np.testing.assert_allclose(b[n], scores[n], rtol=1e-9)
    inc = FactoredFilters(normal_equations(X, n_max, lag, start, l, "increment"), alpha)
    a = inc.residual_rms(X, t0, E, scheme="running")
    b = inc.residual_rms(X, t0, E, scheme="filters")
    for n in a:
        np.testing.assert_allclose(b[n], a[n], rtol=1e-9)
    with pytest.raises(TTError, match="scheme"):
        ff.residual_rms(X, t0, E, scheme="fast")


def test_residual_rms_equals_a_single_fit_on_frozen_flow():
    X = frozen_flow(2500, side=6, speed=0.3, seed=4)
    l, n, lag, start, E, alpha = 1500, 3, 2, 6, 400, "1e-6rel"  # noqa: E741
    for target in ("state", "increment"):
        series = residual_rms(X, l, n, alpha, lag, start, E, target)
        model = EOF(n=n, alpha=alpha, lag=lag, target=target)
        for s in range(start - n + 1, start + l + lag, 333):
            model.partial_fit(X[s:min(s + 333, start + l + lag)])
        t0 = start + l
        pred = model.predict(X[t0 - n + 1:t0 + E])[:E]
        direct = rms(X[t0 + lag:t0 + lag + E] - pred)
        assert series.shape == (E,)
        np.testing.assert_allclose(series, direct, rtol=1e-6)
        grid = GridCovariance(n, lag, start, [l]).fit(X).score(X, l, [n], alpha, E, target)
        np.testing.assert_allclose(grid[n], direct, rtol=1e-6)


def test_eigen_path_serves_many_alphas():
    rng = np.random.default_rng(7)
    X = rng.standard_normal((600, 5))
    n, lag, start, l = 3, 2, 2, 450  # noqa: E741
    eq = normal_equations(X, n, lag, start, l)
    ef = EigenFilters(eq)
    alphas = [0.01, 1.0, 30.0, "0.05rel"]
    scores = ef.residual_rms(X, start + l, 100, alphas)
    for a in alphas:
        ff = FactoredFilters(eq, a)
        assert rel(ef.filter(a), ff.filter(n)) < 1e-8
        np.testing.assert_allclose(scores[a], ff.residual_rms(X, start + l, 100, [n])[n],
                                   rtol=1e-6)
    assert not np.allclose(scores[0.01], scores[30.0])


def test_not_positive_definite_falls_back_with_a_warning():
    # 3 of 6 points are copies of others: D Dᵀ is singular, and α = 0 leaves it so.
    rng = np.random.default_rng(8)
    base = rng.standard_normal((300, 3))
    X = np.concatenate([base, base @ rng.standard_normal((3, 3))], axis=1)
    with pytest.warns(RuntimeWarning, match=r"not positive definite.*eigenvalues of D Dᵀ from"):
        model = EOF(n=2, alpha=0.0, lag=1).fit(X)
    assert model.method_ == "eigh"
    D = np.array([np.concatenate([X[t], X[t - 1]]) for t in range(1, 299)]).T
    P = X[2:300].T
    F_pinv = P @ np.linalg.pinv(D)  # the minimum-norm solution
    assert rel(model.filter_, F_pinv) < 1e-6
    assert model.rank_ == 6 and model.full_rank_ == 6
    assert model.eigenvalues_[0] == pytest.approx(0.0, abs=1e-9 * model.eigenvalues_[1])


def test_rank_deficiency_warns_when_l_is_below_mn():
    rng = np.random.default_rng(9)
    m, n = 10, 4
    X = rng.standard_normal((15 + n - 1 + 2, m))  # l = 15 < m·n / 2 = 20
    with pytest.warns(RuntimeWarning) as rec:
        model = EOF(n=n, alpha=1e-6, lag=2).fit(X)
    msgs = [str(w.message) for w in rec]
    assert any("rank-deficient" in s and "effective rank 15 of m·n = 40" in s for s in msgs), msgs
    assert any("less than 10·m·n = 400" in s for s in msgs), msgs
    assert model.rank_ == 15


def test_increment_target_shrinks_to_no_prediction_and_matches_state_for_long_l():
    X = frozen_flow(6000, side=6, speed=0.3, seed=1)
    lag, n, E = 2, 2, 800
    start = n - 1

    def median(l, alpha, target):  # noqa: E741
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            return float(np.median(residual_rms(X, l, n, alpha, lag, start, E, target)))

    def hold(l):  # noqa: E741
        t0 = start + l
        return float(np.median(rms(X[t0 + lag:t0 + lag + E] - X[t0:t0 + E])))

    # long training: the two targets agree
    s, i = median(5000, 1e-3, "state"), median(5000, 1e-3, "increment")
    assert abs(s - i) < 0.01 * s
    assert s < 0.3 * hold(5000)
    # short training (l < m·n): they differ, and strong regularisation takes increment to the
    # hold and state to "predict zero" (the signal itself)
    assert abs(median(40, 1e-3, "state") - median(40, 1e-3, "increment")) > 0.2 * hold(40)
    assert median(40, "1e6rel", "increment") == pytest.approx(hold(40), rel=1e-3)
    assert median(40, "1e6rel", "state") > 5 * hold(40)


def test_parse_alpha_and_bad_input():
    assert parse_alpha(2) == (2.0, False)
    assert parse_alpha("6333") == (6333.0, False)
    assert parse_alpha("1e-6rel") == (1e-6, True)
    assert parse_alpha(" 2.5 REL") == (2.5, True)
    for bad in ("abc", -1.0, "nan", "-1rel", True, None, "inf"):
        with pytest.raises(TTError):
            parse_alpha(bad)
    X = np.random.default_rng(0).standard_normal((40, 3))
    for kw in ({"n": 0}, {"lag": 0}, {"alpha": -2.0}, {"target": "delta"}, {"alpha": "x"}):
        with pytest.raises(TTError):
            EOF(**kw).fit(X)
    with pytest.raises(TTError, match="at least n \\+ lag = 7"):
        EOF(n=5, lag=2).fit(X[:6])
    model = EOF(n=2, lag=1).fit(X)
    with pytest.raises(TTError, match=r"shape \(frames, 3\)"):
        model.predict(np.zeros((10, 4)))
    with pytest.raises(AttributeError):
        EOF().filter_  # noqa: B018


def test_hutchinson_rank_estimate_and_blas_guard():
    from threadpoolctl import threadpool_info

    rng = np.random.default_rng(11)
    M = rng.standard_normal((300, 200))
    lam_true = np.concatenate([np.full(100, 1e3), np.full(100, 1e-3)])
    Q, _ = np.linalg.qr(M)
    G = np.asfortranarray((Q[:200, :200] * lam_true) @ Q[:200, :200].T)
    sol = solve_ridge(G, np.ones((2, 200)), 1.0)
    exact = ridge_df(np.linalg.eigvalsh(G), 1.0)
    est = ridge_df_from_factor(sol.factor, 1.0, probes=256, exact_max=0)[0]
    assert exact == pytest.approx(100.0, abs=0.5)
    assert est == pytest.approx(exact, abs=4 * np.sqrt(2 * 100 / 256))
    assert ridge_df_from_factor(sol.factor, 1.0)[0] == pytest.approx(exact, rel=1e-9)
    with blas_guard(13_000):
        assert all(p["num_threads"] == 1 for p in threadpool_info() if p["user_api"] == "blas")


def test_large_n_estimates_agree_with_the_exact_spectrum():
    # N = 2 100 > SPECTRUM_EXACT_MAX: eigenvalue extremes are estimated, rank exact (≤ 4 000)
    rng = np.random.default_rng(12)
    m, n = 300, 7
    X = rng.standard_normal((2600, m)) * np.linspace(0.5, 2.0, m)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        model = EOF(n=n, alpha=10.0, lag=1).fit(X)
    eq = normal_equations(X, n, 1)
    G = eq.gram
    lam = np.linalg.eigvalsh(G)
    # the filter solves the ridge system; the frame spectrum is the one-thread eigvalsh of the
    # lag-0 block: bit-equal
    want = np.linalg.solve(G + 10.0 * np.eye(n * m), eq.cross.T).T
    assert np.abs(model.filter_ - want).max() <= 1e-10 * np.abs(want).max()
    with threadpool_limits(limits=1, user_api="blas"):
        frame = sl.eigvalsh(np.array(G[:m, :m]), overwrite_a=True, check_finite=False)[::-1]
    assert np.array_equal(model.spectrum_, frame)
    # the stated accuracy of the diagnostic (random data: its slowest case), as bounds
    acc = RANGE_ACCURACY
    assert lam[-1] * (1 - acc) <= model.eigenvalues_[1] <= lam[-1] * (1 + 1e-12)
    assert 0 <= model.eigenvalues_[0] - lam[0] <= acc * (lam[0] + 10.0)
    assert model.rank_ == round(ridge_df(lam, 10.0))


@pytest.mark.slow
def test_one_solve_above_the_thread_guard():
    # N = 12 500 > 12 000: runs on one BLAS thread (OpenBLAS crashed with 2 above ~15 000).
    N, m = 12_500, 4
    rng = np.random.default_rng(13)
    G = np.asfortranarray(rng.standard_normal((N, N)) * 1e-3)
    G += G.T
    G[np.arange(N), np.arange(N)] += 2.0
    C = rng.standard_normal((m, N))
    x_probe = rng.standard_normal(N)
    Gx = G @ x_probe
    sol = solve_ridge(G, C.copy(), 0.5, overwrite=True)
    assert sol.method == "cholesky"
    # F (G + 0.5 I) = C  ⇔  (G + 0.5 I) Fᵀ = Cᵀ: check through the probe
    lhs = sol.filter @ (Gx + 0.5 * x_probe)
    np.testing.assert_allclose(lhs, C @ x_probe, rtol=1e-8)
