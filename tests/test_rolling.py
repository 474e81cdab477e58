"""Rolling EOF: the retrain schedule equals plain fits, incremental sums equal refits, and a
rolling filter follows a change of wind that a fixed filter cannot."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from telemetry_tools.control.baselines import Hold
from telemetry_tools.control.eof import EOF
from telemetry_tools.control.metrics import rms
from telemetry_tools.control.rolling import RollingEOF
from telemetry_tools.errors import TTError

LAG = 2


def screen_flow(idx: np.ndarray, n_pix: int = 12, ny: int = 16, nx: int = 4096, q: int = 4,
                seed: int = 1) -> np.ndarray:
    """Frozen flow along x at 1/q pixel per unit of ``idx``: frame t sees the screen shifted by
    ``idx[t] / q`` pixels. The screen (ny × nx pixels, power-law spectrum k^-11/3, band-limited
    to the pixel Nyquist) is sampled q times finer along x, so sub-pixel shifts are exact.
    Returns (frames, m) float64, ~100 nm rms; m = 112 at 12 px.
    """
    rng = np.random.default_rng(seed)
    KX, KY = np.meshgrid(np.fft.fftfreq(nx * q, d=1.0 / q), np.fft.fftfreq(ny))
    amp = (KX**2 + KY**2 + (1.0 / ny) ** 2) ** (-11 / 12)
    amp[np.abs(KX) > 0.5] = 0.0
    field = np.fft.ifft2(amp * (rng.standard_normal(amp.shape)
                                + 1j * rng.standard_normal(amp.shape))).real
    y, x = np.mgrid[:n_pix, :n_pix] + 0.5 - n_pix / 2
    mask = np.hypot(x, y) <= n_pix / 2
    cols = np.asarray(idx)[:, None] + q * np.arange(n_pix)
    frames = field[:n_pix][:, cols].transpose(1, 0, 2)[:, mask]
    return frames * (100.0 / frames.std())


@pytest.fixture(scope="module")
def steady() -> np.ndarray:
    return screen_flow(np.arange(9000) + 20)   # 0.25 px per frame


def plain_fit(X, p, n, l, alpha=1.0, target="state"):  # noqa: E741
    """EOF trained on prediction times [p - l, p) (replay split with start = p - l)."""
    return EOF(n=n, alpha=alpha, lag=LAG, target=target).fit(X[p - l - n + 1:p + LAG])


def test_every_equals_l_is_a_sequence_of_plain_fits(steady):
    n, l = 1, 1500  # noqa: E741
    t0, t1 = l + 100, l + 100 + 2 * l + 400          # segments of l, l, 400 prediction times
    roll = RollingEOF(n=n, alpha=1.0, lag=LAG, l=l, every=l)
    segs = [(a, b, F.copy()) for a, b, F in roll.segments(steady, t0, t1)]
    assert [(a, b) for a, b, _ in segs] == [(t0, t0 + l), (t0 + l, t0 + 2 * l), (t0 + 2 * l, t1)]
    R = roll.residuals(steady, t0, t1)
    assert roll.updates_ == [t0, t0 + l, t0 + 2 * l]
    for a, b, F in segs:
        eof = plain_fit(steady, a, n, l)
        np.testing.assert_allclose(F, eof.filter_, rtol=0, atol=1e-12 * np.abs(F).max())
        ref = steady[a + LAG:b + LAG] - eof.predict(steady[a - n + 1:b])
        np.testing.assert_allclose(R[a - t0:b - t0], ref, rtol=0, atol=1e-9)
    # it predicts: far below the hold on frozen flow (~3x at n = 1 here)
    hold = np.median(rms(Hold(LAG).residuals(steady, t0, t1)))
    assert np.median(rms(R)) < hold / 2.5


@pytest.mark.filterwarnings("ignore:EOF. D Dᵀ is rank-deficient")
@pytest.mark.parametrize("n,target", [(1, "state"), (2, "state"), (2, "increment")])
def test_incremental_sums_equal_refitting_every_window(steady, n, target):
    l, every = 2400, 300  # noqa: E741
    t0, t1 = l + 50, l + 50 + 7 * every + 123
    kw = dict(n=n, alpha=1.0, lag=LAG, l=l, every=every, target=target)
    inc = RollingEOF(**kw, incremental=True).residuals(steady, t0, t1)
    ref = RollingEOF(**kw, incremental=False).residuals(steady, t0, t1)
    scale = np.median(rms(ref))
    assert np.abs(inc - ref).max() < 1e-6 * scale
    # the first window is the plain fit, by either path
    eof = plain_fit(steady, t0, n, l, target=target)
    first = steady[t0 + LAG:t0 + every + LAG] - eof.predict(steady[t0 - n + 1:t0 + every])
    assert np.abs(inc[:every] - first).max() < 1e-6 * scale


def test_blend_convention(steady):
    n, l, every, beta = 1, 1200, 600, 0.3  # noqa: E741
    t0 = l + 10
    roll = RollingEOF(n=n, alpha=1.0, lag=LAG, l=l, every=every, blend=beta)
    Fs = [F.copy() for _, _, F in roll.segments(steady, t0, t0 + 3 * every)]
    new = [plain_fit(steady, t0 + u * every, n, l).filter_ for u in range(3)]
    expected = new[0]
    for u in range(3):
        if u:
            expected = beta * expected + (1 - beta) * new[u]   # F <- b F_old + (1 - b) F_new
        np.testing.assert_allclose(Fs[u], expected, rtol=0, atol=1e-9 * np.abs(expected).max())
    np.testing.assert_array_equal(roll.filter_, Fs[-1])


def test_rolling_follows_a_wind_reversal_a_fixed_filter_does_not():
    T, half = 8_000, 4_000
    t = np.arange(T)
    X = screen_flow(np.where(t < half, t, 2 * half - t) + 20)   # +x, then -x from frame 4000
    n, l, every = 1, 1200, 400  # noqa: E741
    t0, t1 = 1500, T - LAG
    with warnings.catch_warnings():
        warnings.simplefilter("error")   # full-rank data, l > 10 m n: no warnings expected
        fixed_eof = plain_fit(X, t0, n, l)
        fixed = X[t0 + LAG:t1 + LAG] - fixed_eof.predict(X[t0 - n + 1:t1])
        rolling = RollingEOF(n=n, alpha=1.0, lag=LAG, l=l, every=every).residuals(X, t0, t1)
        blended = RollingEOF(n=n, alpha=1.0, lag=LAG, l=l, every=every,
                             blend=0.8).residuals(X, t0, t1)
    hold = Hold(LAG).residuals(X, t0, t1)
    before = slice(0, half - LAG - t0)                       # targets before the reversal
    after = slice(half + l + every - t0, t1 - t0)            # windows entirely after it
    med = {k: (np.median(rms(r[before])), np.median(rms(r[after])))
           for k, r in [("fixed", fixed), ("rolling", rolling), ("blended", blended),
                        ("hold", hold)]}
    # before: the same filter up to the retrain on the same statistics
    assert med["rolling"][0] == pytest.approx(med["fixed"][0], rel=0.1)
    assert med["rolling"][0] < med["hold"][0] / 2.5
    # after: the fixed filter extrapolates the wrong way (about twice the hold residual),
    # the rolling one has re-learnt the wind and is as good as before
    assert med["fixed"][1] > 1.5 * med["hold"][1]
    assert med["rolling"][1] < med["hold"][1] / 2.5
    assert med["rolling"][1] < med["fixed"][1] / 5
    assert med["rolling"][1] == pytest.approx(med["rolling"][0], rel=0.15)
    # blending 0.8 keeps 0.8^k of the stale filter after k retrains: slower to recover just
    # after the change, and still better than the fixed one once the window has turned over
    k = slice(half + l - t0, half + l + 2 * every - t0)
    assert np.median(rms(blended[k])) > 1.5 * np.median(rms(rolling[k]))
    assert med["blended"][1] < med["fixed"][1] / 2


@pytest.mark.parametrize("kw,t0,t1,match", [
    (dict(l=1000), 500, 900, "use t0 ≥ 1000"),
    (dict(l=1000), 1500, 1999, "use t1 ≤ 1998"),
    (dict(l=1000, every=0), 1500, 1600, "every"),
    (dict(l=1000, blend=1.5), 1500, 1600, "blend"),
    (dict(l=0), 1500, 1600, "training length"),
    (dict(l=1000, n=0), 1500, 1600, "history length"),
    (dict(l=1000, alpha=-1), 1500, 1600, "alpha"),
    (dict(l=1000, target="delta"), 1500, 1600, "target"),
    (dict(l=1000), 1500, 1500, "empty"),
])
def test_bad_input(kw, t0, t1, match):
    X = np.zeros((2000, 5))
    with pytest.raises(TTError, match=match) as info:
        RollingEOF(**{"n": 1, **kw}).residuals(X, t0, t1)
    assert "\n" not in str(info.value)
