"""Block bootstrap of per-frame series: confidence intervals on medians and their differences.

Evaluation frames are correlated in time (a residual pattern drifts across the pupil for tens of
frames), so an i.i.d. bootstrap counts ``E`` correlated frames as ``E`` independent ones and its
intervals are too narrow. Resampling blocks of consecutive frames keeps the correlation inside
each block:

- moving-block bootstrap (Künsch 1989): blocks start anywhere a whole block fits;
- circular block bootstrap (Politis & Romano 1992): blocks wrap around the end of the series,
  so every frame is drawn equally often (the intervals below use it);
- block length from the data (:func:`block_length`): the rule of Politis & White (2004) for the
  circular bootstrap with the correction of Patton, Politis & White (2009), applied to the
  per-frame series itself.

Intervals are percentile intervals of the resampled statistic. Pure numpy; no files.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from telemetry_tools.errors import TTError

LEVEL = 0.95
DRAWS = 1000
SEED = 0
METHOD = "circular block bootstrap of the per-frame series, percentile interval"
BLOCK_RULE = ("Politis & White (2004) automatic block length for the circular block bootstrap "
              "(Patton, Politis & White 2009 correction) from the series' autocorrelation, "
              "capped at min(3 sqrt(E), E / 3)")
# Elements gathered per chunk of resamples: bounds the temporary copy (16 MB of float32).
_CHUNK = 4 * 2**20


def block_indices(length: int, block: int, draws: int, rng: np.random.Generator,
                  circular: bool = False) -> np.ndarray:
    """(draws, length) frame indices of block-bootstrap resamples of a series.

    ``circular``: blocks may start at any frame and wrap around the end (every frame equally
    likely); otherwise moving blocks that start where a whole block fits.
    """
    if length < 1:
        raise TTError("a bootstrap needs at least one evaluation frame")
    block = max(1, min(int(block), length))
    k = -(-length // block)  # blocks per resample (the last one cut)
    high = length if circular else length - block + 1
    starts = rng.integers(0, high, size=(int(draws), k))
    idx = (starts[:, :, None] + np.arange(block)[None, None, :]).reshape(int(draws), -1)
    idx = idx[:, :length]
    return idx % length if circular else idx


def bootstrap_difference(a: np.ndarray, b: np.ndarray, stat: Callable[..., Any],
                         paired: bool, block: int = 500, draws: int = 1000,
                         seed: int = 0) -> tuple[float, float]:
    """``stat(a) − stat(b)`` and its moving-block bootstrap standard error.

    ``paired``: ``a`` and ``b`` are per-frame series on the same frames (resampled together);
    otherwise they are resampled independently.
    """
    a = np.asarray(a, np.float64)
    b = np.asarray(b, np.float64)
    rng = np.random.default_rng(seed)
    ia = block_indices(len(a), block, draws, rng)
    ib = ia if paired and len(a) == len(b) else block_indices(len(b), block, draws, rng)
    diff = stat(a[ia], axis=1) - stat(b[ib], axis=1)
    return float(stat(a) - stat(b)), float(np.std(diff, ddof=1))


def _flat_top(t: np.ndarray) -> np.ndarray:
    """The trapezoidal flat-top lag window of Politis & Romano (1995)."""
    t = np.abs(t)
    return np.where(t <= 0.5, 1.0, np.where(t <= 1.0, 2.0 * (1.0 - t), 0.0))


def block_length(series: np.ndarray) -> int:
    """Block length (frames) for a circular block bootstrap of ``series``, from the data.

    Politis & White (2004), corrected by Patton, Politis & White (2009): the autocorrelation's
    bandwidth ``m̂`` is the first lag after which ``K_N = max(5, ⌈√log10 N⌉)`` autocorrelations
    in a row stay below ``2 √(log10 N / N)``; with ``M = 2 m̂`` and the flat-top window ``λ``,
    ``G = Σ λ(k/M) |k| R(k)``, ``g = Σ λ(k/M) R(k)`` and ``b = (2 G² / (4/3 g²))^(1/3)
    N^(1/3)``, rounded up and capped at ``min(3 √N, N / 3)``. An AR(1) series of coefficient
    ``φ`` gets ``b ≈ 6^(1/3) (φ / (1 − φ²))^(2/3) N^(1/3)``; white noise gets 1.
    """
    x = np.asarray(series, dtype=np.float64).ravel()
    N = x.size
    if N < 4:
        return 1
    x = x - x.mean()
    r0 = float(x @ x) / N
    if not r0 > 0:
        return 1  # a constant series: every resample has the same median
    k_n = max(5, math.ceil(math.sqrt(math.log10(N))))
    m_max = math.ceil(math.sqrt(N)) + k_n
    lags = min(N - 1, m_max + k_n)
    nfft = 1 << (2 * N - 1).bit_length()
    f = np.fft.rfft(x, nfft)
    acov = np.fft.irfft(f * np.conj(f), nfft)[: lags + 1] / N
    rho = acov / r0
    thr = 2.0 * math.sqrt(math.log10(N) / N)
    small = np.abs(rho[1:]) < thr  # small[j]: lag j + 1
    m_hat = m_max
    for m in range(0, max(0, lags - k_n) + 1):
        if small[m: m + k_n].all():
            m_hat = m
            break
    M = min(2 * m_hat, m_max, lags)
    if M < 1:
        return 1
    k = np.arange(1, M + 1)
    lam = _flat_top(k / M)
    G = 2.0 * float(np.sum(lam * k * acov[1: M + 1]))
    g = r0 + 2.0 * float(np.sum(lam * acov[1: M + 1]))
    D = 4.0 / 3.0 * g * g
    if not D > 0:
        return 1
    b = (2.0 * G * G / D) ** (1.0 / 3.0) * N ** (1.0 / 3.0)
    cap = max(1, math.ceil(min(3.0 * math.sqrt(N), N / 3.0)))
    return int(min(max(1, math.ceil(b)), cap))


def resampled_medians(series: Sequence[np.ndarray] | np.ndarray, block: int, draws: int,
                      rng: np.random.Generator) -> np.ndarray:
    """Medians of ``draws`` circular block-bootstrap resamples: ``(k, draws)`` for ``k``
    series of one length resampled with the same frames (paired), ``(draws,)`` for one."""
    one = isinstance(series, np.ndarray) and series.ndim == 1
    # float32 values: the medians' relative error (1e-7) is far below any interval's width.
    xs = [np.asarray(s, dtype=np.float32).ravel() for s in ([series] if one else series)]
    E = xs[0].size
    if any(x.size != E for x in xs):
        raise TTError("paired bootstrap series must have the same number of frames")
    out = np.empty((len(xs), int(draws)), dtype=np.float64)
    block = max(1, min(int(block), E))
    k = -(-E // block)  # blocks per resample (the last one cut)
    kth = [(E - 1) // 2, E // 2]
    # The resamples hold ranks, not values: the gather and the selection, the whole cost,
    # move int16 instead of float32 and select integers (no NaN ordering), and the order
    # statistic's value is the sorted series at its rank (the same float32 value, ties too:
    # equal values have equal values whatever their ranks), so the medians are bit-equal.
    rank_t = np.int16 if E <= np.iinfo(np.int16).max else np.int32
    sorted_xs, ranks = [], []
    for x in xs:
        order = np.argsort(x, kind="stable")
        r = np.empty(E, dtype=rank_t)
        r[order] = np.arange(E, dtype=rank_t)
        sorted_xs.append(x[order])
        ranks.append(r)
    # Blocks are rows of a sliding-window view of the series wrapped once: copying whole
    # rows is several times faster than gathering E single frames per resample.
    wins = [np.lib.stride_tricks.sliding_window_view(np.concatenate([r, r[:block - 1]]), block)
            for r in ranks]
    step = max(1, _CHUNK // max(1, k * block))
    for s in range(0, int(draws), step):
        d = min(step, int(draws) - s)
        starts = rng.integers(0, E, size=(d, k))
        for j, w in enumerate(wins):
            v = w[starts].reshape(d, k * block)[:, :E]
            v.partition(kth, axis=1)
            srt = sorted_xs[j]
            out[j, s:s + d] = 0.5 * (srt[v[:, kth[0]]].astype(np.float64) + srt[v[:, kth[1]]])
    return out[0] if one else out


def _quantiles(values: np.ndarray, level: float) -> tuple[float, float]:
    lo, hi = np.quantile(values, [(1.0 - level) / 2.0, (1.0 + level) / 2.0],
                         method="inverted_cdf")
    return float(lo), float(hi)


def order_stat_quantiles(series: np.ndarray, block: int, draws: int,
                         rng: np.random.Generator, probs: Sequence[float],
                         js: Sequence[int]) -> np.ndarray:
    """Quantiles ``probs`` of the ``j``-th smallest value (0-based, each ``j`` of ``js``) of
    circular block-bootstrap resamples of ``series``: ``(len(js), len(probs))``, exactly
    ``np.quantile(values, probs, method="inverted_cdf")`` of the resamples' order statistics,
    without sorting any resample.

    The ``j``-th smallest of a resample is below the ``q``-th smallest of the series exactly
    when the resample holds at least ``j + 1`` frames of rank ``< q``, and a block's count is a
    difference of one prefix sum over the series wrapped once: with ``A`` the sparse
    ``(draws, 2E + 1)`` matrix of +1 at each block's end and −1 at its start, the counts of
    every resample are ``A @ prefix``. A bisection over ``q`` finds each quantile, all of them
    side by side: about ``log2 E`` products instead of sorting ``draws`` resamples of ``E``.
    """
    from scipy import sparse

    x = np.asarray(series, dtype=np.float64).ravel()
    E = x.size
    block = max(1, min(int(block), E))
    k = -(-E // block)
    d = int(draws)
    starts = rng.integers(0, E, size=(d, k))
    lengths = np.full(k, block, dtype=np.int64)
    lengths[-1] = E - (k - 1) * block
    ends = starts + lengths  # < 2E: positions in the series wrapped once
    # Built from its CSR arrays directly: row r holds its 2k entries in draw order (unsorted,
    # repeated columns add up in the product), so nothing is sorted.
    cols = np.stack([ends, starts], axis=2).ravel().astype(np.int32)
    vals = np.tile(np.array([1.0, -1.0]), d * k)
    A = sparse.csr_matrix((vals, cols, np.arange(0, 2 * k * d + 1, 2 * k, dtype=np.int64)),
                          shape=(d, 2 * E + 1))
    order = np.argsort(x, kind="stable")
    rank = np.empty(E, dtype=np.int64)
    rank[order] = np.arange(E)
    rank2 = np.concatenate([rank, rank])
    need = np.array([j + 1 for j in js for _ in probs], dtype=np.float64)
    target = np.array([p for _ in js for p in probs], dtype=np.float64)
    lo = np.ones(need.size, dtype=np.int64)  # the smallest q with share >= p is in [lo, hi]
    hi = np.full(need.size, E, dtype=np.int64)
    prefix = np.zeros((2 * E + 1, need.size), dtype=np.float64)
    while np.any(lo < hi):
        mid = (lo + hi) // 2
        np.cumsum(rank2[:, None] < mid[None, :], axis=0, out=prefix[1:])
        share = np.mean(A @ prefix >= need[None, :], axis=0)
        ok = share >= target
        open_ = lo < hi
        hi = np.where(open_ & ok, mid, hi)
        lo = np.where(open_ & ~ok, mid + 1, lo)
    return x[order[lo - 1]].reshape(len(js), len(probs))


def check_level(level: float) -> float:
    """A confidence level strictly between 0 and 1."""
    if not 0.0 < float(level) < 1.0:
        raise TTError(f"confidence level must be between 0 and 1 (e.g. 0.95), got {level}")
    return float(level)


def check_draws(draws: int) -> int:
    """A number of bootstrap resamples: 0 (no intervals) or at least 100."""
    d = int(draws)
    if d != 0 and d < 100:
        raise TTError(f"ci_draws (bootstrap resamples) must be 0 for no confidence intervals "
                      f"or at least 100 for a 95 % interval, got {draws}", params=("ci_draws",))
    return d


@dataclass(frozen=True)
class MedianCI:
    """A median and its block-bootstrap confidence interval (same units as the series)."""

    median: float
    low: float
    high: float
    level: float
    block: int
    draws: int
    seed: Any

    @property
    def width(self) -> float:
        return self.high - self.low

    def as_dict(self) -> dict[str, Any]:
        return {"median": self.median, "low": self.low, "high": self.high,
                "level": self.level, "block_frames": self.block, "draws": self.draws,
                "seed": self.seed}


def median_ci(series: np.ndarray, level: float = LEVEL, draws: int = DRAWS,
              seed: Any = SEED, block: int | None = None,
              medians: np.ndarray | None = None) -> MedianCI:
    """The median of ``series`` and its circular-block-bootstrap percentile interval.

    Parameters
    ----------
    series : (E,) per-frame values in time order.
    level : coverage of the interval.
    draws, seed : resamples and the seed of ``numpy.random.default_rng`` (an int or a
        sequence of ints).
    block : block length in frames; default :func:`block_length` of ``series`` (1 = i.i.d.).
    medians : resampled medians already drawn (then ``draws`` and ``seed`` only describe them).
    """
    x = np.asarray(series, dtype=np.float64).ravel()
    if x.size == 0:
        raise TTError("no evaluation frames: nothing to put a confidence interval on")
    level = check_level(level)
    b = block_length(x) if block is None else max(1, int(block))
    k = -(-x.size // b)
    if medians is None and k > x.size / 8:
        # Blocks under 8 frames (many per resample): sorting each resample is the cheaper way
        # (measured, best of 3, E = 9 994, 1 000 resamples: 5-frame blocks sort 0.19 s, count
        # 0.26 s; 14 frames 0.16 / 0.09 s; 80 frames 0.21 / 0.04 s).
        medians = resampled_medians(x, b, draws, np.random.default_rng(seed))
    if medians is not None:
        lo, hi = _quantiles(medians, level)
    else:
        # The percentile points of the middle order statistic(s) of the resamples (averaged
        # for an even count, as np.median averages them: the two differ by one gap between
        # neighbouring values of the series, far inside the interval).
        probs = [(1.0 - level) / 2.0, (1.0 + level) / 2.0]
        qs = order_stat_quantiles(x, b, draws, np.random.default_rng(seed), probs,
                                  sorted({(x.size - 1) // 2, x.size // 2}))
        lo, hi = (float(v) for v in qs.mean(axis=0))
    med = float(np.median(x))
    # A percentile bound can sit a float32 rounding away from the median of a series whose
    # resamples all agree; the interval always contains its median.
    return MedianCI(med, min(lo, med), max(hi, med), level, b, int(draws), seed)


@dataclass(frozen=True)
class DifferenceCI:
    """``median(a) − median(b)`` with its bootstrap interval; ``paired`` when both series were
    resampled on the same frames."""

    difference: float
    low: float
    high: float
    paired: bool
    block: int

    @property
    def contains_zero(self) -> bool:
        return self.low <= 0.0 <= self.high


def median_difference(a: np.ndarray, b: np.ndarray, paired: bool, level: float = LEVEL,
                      draws: int = DRAWS, seed: Any = SEED, block: int | None = None,
                      medians_a: np.ndarray | None = None,
                      medians_b: np.ndarray | None = None) -> DifferenceCI:
    """Interval of ``median(a) − median(b)``.

    ``paired``: ``a`` and ``b`` are scored on the same frames and are resampled together (a
    fluctuation of the frames common to both cancels: much sharper than comparing two
    intervals); otherwise independently (``medians_a`` / ``medians_b`` may be given, drawn
    from independent streams). ``block`` defaults to the longer of the two series' rules.
    """
    a = np.asarray(a, dtype=np.float64).ravel()
    b = np.asarray(b, dtype=np.float64).ravel()
    level = check_level(level)
    blk = max(block_length(a), block_length(b)) if block is None else int(block)
    d = float(np.median(a) - np.median(b))
    if paired:
        if a.size != b.size:
            raise TTError("a paired bootstrap needs both series on the same frames")
        m = resampled_medians([a, b], blk, draws, np.random.default_rng(seed))
        diff = m[0] - m[1]
    else:
        rng = np.random.default_rng(seed)
        ma = resampled_medians(a, blk, draws, rng) if medians_a is None else medians_a
        mb = resampled_medians(b, blk, draws, rng) if medians_b is None else medians_b
        diff = ma - mb
    lo, hi = _quantiles(diff, level)
    return DifferenceCI(d, min(lo, d), max(hi, d), bool(paired), blk)
