"""Estimator conventions: parameters, cloning, NotFittedError, and one integrator."""

from __future__ import annotations

import numpy as np
import pytest

from telemetry_tools.control.base import clone
from telemetry_tools.control.baselines import Hold, Integrator
from telemetry_tools.control.eof import EOF
from telemetry_tools.control.loop import ClosedLoop, IntegratorController
from telemetry_tools.control.rolling import RollingEOF
from telemetry_tools.errors import NotFittedError, TTError

ESTIMATORS = [
    (EOF, {"n": 3, "alpha": "1e-4rel", "lag": 1, "target": "increment", "chunk": 97}),
    (Hold, {"lag": 3}),
    (Integrator, {"gain": 0.35, "leak": 0.01, "lag": 1, "warmup": 40}),
    (RollingEOF, {"n": 2, "alpha": 0.5, "lag": 1, "l": 300, "every": 50, "blend": 0.25,
                  "target": "increment", "incremental": False}),
]


def data(T: int = 900, m: int = 6, seed: int = 3) -> np.ndarray:
    rng = np.random.default_rng(seed)
    # a stable AR(1) per point: predictable, so the filters are far from zero
    x = np.zeros((T, m))
    e = rng.standard_normal((T, m))
    for t in range(1, T):
        x[t] = 0.9 * x[t - 1] + e[t]
    return x


def test_tterror_is_a_value_error_and_not_fitted_is_both():
    assert isinstance(TTError("x"), ValueError)
    assert issubclass(NotFittedError, TTError)
    assert issubclass(NotFittedError, AttributeError)


@pytest.mark.parametrize(("cls", "params"), ESTIMATORS, ids=lambda v: getattr(v, "__name__", ""))
def test_get_params_set_params_round_trip(cls, params):
    default = cls()
    defaults = default.get_params()
    assert set(defaults) == set(params) | (set(defaults) - set(params))
    assert set(params) <= set(defaults)
    # parameters are stored as given, no conversion in __init__
    made = cls(**params)
    assert made.get_params() == {**defaults, **params}
    assert default.set_params(**params) is default
    assert default.get_params() == made.get_params()
    assert clone(made).get_params() == made.get_params()
    with pytest.raises(TTError, match="no parameter 'bogus'"):
        made.set_params(bogus=1)


def test_set_params_then_fit_equals_constructing_with_them():
    X = data()
    params = dict(ESTIMATORS[0][1])
    a = EOF().set_params(**params).fit(X)
    b = EOF(**params).fit(X)
    np.testing.assert_array_equal(a.filter_, b.filter_)
    np.testing.assert_array_equal(a.predict(X), b.predict(X))
    # refitting a clone of a fitted model is independent of the original's state
    c = clone(b).fit(X[:600])
    assert c.n_train_ != b.n_train_
    assert b.n_train_ == X.shape[0] - 3 + 1 - 1
    ra = RollingEOF().set_params(**ESTIMATORS[3][1]).residuals(X, 400, 700)
    rb = RollingEOF(**ESTIMATORS[3][1]).residuals(X, 400, 700)
    np.testing.assert_array_equal(ra, rb)
    ia = Integrator().set_params(gain=0.3, lag=1).fit(X).residuals(X, 10, 800)
    ib = Integrator(gain=0.3, lag=1).residuals(X, 10, 800)
    np.testing.assert_array_equal(ia, ib)


def test_fitted_attributes_exist_after_fit_and_not_before():
    X = data()
    model = EOF(n=2, alpha=0.1, lag=1)
    assert not hasattr(model, "filter_")
    with pytest.raises(NotFittedError, match="call fit"):
        model.predict(X)
    with pytest.raises(NotFittedError):
        model.rank_  # noqa: B018
    model.fit(X)
    # fit solved: the fitted attributes are plain instance attributes, no solve on access
    for name in ("filter_", "n_train_", "alpha_", "eigenvalues_", "rank_", "full_rank_",
                 "spectrum_", "method_", "n_features_in_"):
        assert name in vars(model), name
    assert model.filter_.shape == (6, 12)
    assert model.n_features_in_ == 6
    with pytest.raises(AttributeError):
        model.no_such_thing  # noqa: B018
    rolling = RollingEOF(n=2, l=300, lag=1)
    with pytest.raises(NotFittedError, match="not fitted"):
        rolling.filter_  # noqa: B018
    rolling.residuals(X, 400, 500)
    assert rolling.updates_ == [400] and rolling.filter_.shape == (6, 12)


def test_partial_fit_is_lazy_and_predict_solves():
    X = data()
    stream = EOF(n=2, alpha=0.1, lag=1)
    for s in range(0, X.shape[0], 250):
        stream.partial_fit(X[s:s + 250])
    assert "filter_" not in vars(stream)
    with pytest.raises(NotFittedError, match="finalize"):
        stream.filter_  # noqa: B018
    np.testing.assert_allclose(stream.predict(X), EOF(n=2, alpha=0.1, lag=1).fit(X).predict(X),
                               rtol=1e-10, atol=1e-12)
    assert "filter_" in vars(stream)


@pytest.mark.parametrize(("gain", "leak", "lag"), [(0.3, 0.0, 2), (0.5, 0.05, 1), (0.2, 0.0, 3)])
def test_replay_integrator_equals_the_closed_loop_integrator(gain, leak, lag):
    """The same input through the replay baseline and the closed-loop model (R D = I,
    latency = lag) gives the same residuals, bit for bit: one integrator, one timing."""
    X = data(T=400, m=5)
    t0, t1 = 7, 400 - lag
    replay = Integrator(gain=gain, leak=leak, lag=lag).residuals(X, t0, t1)
    eye = np.eye(X.shape[1])
    loop = ClosedLoop(eye, eye, latency=float(lag))
    r = np.empty_like(X)

    def keep(j: int, res: np.ndarray, c: np.ndarray) -> None:
        r[j] = res

    loop.run(X, IntegratorController(gain=gain, leak=leak), on_frame=keep)
    # replay row i is target frame t0 + i + lag
    np.testing.assert_array_equal(replay, r[t0 + lag:t1 + lag])
    # and it is a real closed loop: the residual differs from the input and from the hold
    assert np.abs(replay - X[t0 + lag:t1 + lag]).max() > 0.1
