"""``control._iir.lfilter``: scipy's IIR routine without ``import scipy.signal``, the same bits."""

from __future__ import annotations

import importlib.machinery
import subprocess
import sys
import textwrap

import numpy as np
import pytest
from scipy.signal import lfilter as scipy_lfilter

from telemetry_tools.control import _iir


def _loop_filter(d: int, f: float, leak: float, g: float, mu: float) -> np.ndarray:
    """The modal integrator's denominator, as ``ClosedLoop._integrator_modal`` builds it:
    ``1 − (1 − leak) z⁻¹ + gμ(1 − f) z⁻ᵈ + gμf z⁻ᵈ⁻¹`` (length d + 1, or d + 2 when f > 0)."""
    a = np.zeros((d + 1 if f else d) + 1)
    a[0] = 1.0
    a[1] -= 1.0 - leak
    a[d] += g * mu * (1.0 - f)
    if f:
        a[d + 1] += g * mu * f
    return a


@pytest.mark.parametrize("d, f", [(1, 0.0), (2, 0.0), (2, 0.3), (3, 0.75), (1, 0.5)])
@pytest.mark.parametrize("leak", [0.0, 0.01])
def test_lfilter_is_bit_identical_to_scipy_on_the_loop_filters(d, f, leak):
    # The fast path must really run here (a test of the fallback against scipy would be moot),
    # and give lfilter's own bits: outputs and final state, from a non-zero state.
    assert _iir._linear_filter() is not None
    rng = np.random.default_rng(7)
    a = _loop_filter(d, f, leak, g=0.2, mu=rng.uniform(0.5, 1.5))
    assert a.size == (d + 2 if f else d + 1)
    b = np.array([0.2])
    x = rng.standard_normal(3000).cumsum()
    zi = rng.standard_normal(a.size - 1)
    y, zf = _iir.lfilter(b, a, x, zi)
    y0, zf0 = scipy_lfilter(b, a, x, zi=zi)
    assert y.tobytes() == y0.tobytes() and zf.tobytes() == zf0.tobytes()
    assert y.dtype == np.float64 and y.shape == x.shape
    # an unnormalised a[0] and a longer b go through the same routine
    y, zf = _iir.lfilter(np.array([0.1, 0.3]), 2.0 * a, x, zi)
    y0, zf0 = scipy_lfilter(np.array([0.1, 0.3]), 2.0 * a, x, zi=zi)
    assert y.tobytes() == y0.tobytes() and zf.tobytes() == zf0.tobytes()


def test_the_fallback_gives_the_same_bits(monkeypatch):
    rng = np.random.default_rng(3)
    a = _loop_filter(2, 0.3, 0.01, g=0.2, mu=0.9)
    b, x, zi = np.array([0.2]), rng.standard_normal(500), rng.standard_normal(a.size - 1)
    fast = _iir.lfilter(b, a, x, zi)
    monkeypatch.setattr(_iir, "_fast", None)          # the routine proved unusable
    slow = _iir.lfilter(b, a, x, zi)
    ref = scipy_lfilter(b, a, x, zi=zi)
    for u, v, w in zip(fast, slow, ref, strict=True):
        assert u.tobytes() == v.tobytes() == w.tobytes()
    # inputs outside the fast path's case (float32, 2-d, len(a) == 1) are lfilter's own
    monkeypatch.setattr(_iir, "_fast", _iir._UNSET)
    x32 = x.astype(np.float32)
    for args, kw in (((b, a.astype(np.float32), x32), {"zi": zi.astype(np.float32)}),
                     ((b, np.array([2.0]), x), {"zi": np.zeros(0)})):
        y, zf = _iir.lfilter(*args, kw["zi"])
        y0, zf0 = scipy_lfilter(*args, **kw)
        assert y.dtype == y0.dtype and y.tobytes() == y0.tobytes()
        assert zf.tobytes() == zf0.tobytes()


def test_a_missing_or_changed_routine_means_the_fallback(monkeypatch):
    # not found: no extension of that name in scipy/signal (a scipy that moved it)
    monkeypatch.delitem(sys.modules, _iir._MODULE, raising=False)
    monkeypatch.setattr(importlib.machinery.PathFinder, "find_spec",
                        classmethod(lambda cls, *a, **k: None))
    assert _iir._load() is None
    monkeypatch.undo()
    # found but with another signature, or other numbers: refused by the exact-case check
    assert not _iir._behaves(lambda b, a, x, axis: x)
    assert not _iir._behaves(lambda b, a, x, axis, zi: (x, zi))
    assert _iir._behaves(_iir._load())


def test_bench_integrator_and_ingest_never_import_scipy_signal(tmp_path):
    # In a fresh interpreter: the bench's modal integrator, a whole `tt ingest` of a short bench
    # scenario (latency scan, POL and all) and the closed-loop check on it leave scipy.signal
    # (and scipy.stats) unloaded: only the extension holding lfilter's routine.
    toml = tmp_path / "s.toml"
    toml.write_text('type = "bench"\nseed = 1\nframes = 1200\n[[atmosphere.layers]]\n'
                    'speed = 10.0\n[control]\nlatency = 2.3\n')
    code = textwrap.dedent(f"""
        import sys
        import numpy as np
        from telemetry_tools.control.loop import ClosedLoop, IntegratorController
        from telemetry_tools.scenarios.bench import default_bench_path, load_bench_scenario
        from telemetry_tools.sim.bench import Bench
        b = Bench(load_bench_scenario(default_bench_path()))
        loop = ClosedLoop(b.interaction_matrix, b.control_matrix, 2.3)
        rng = np.random.default_rng(0)
        blk = loop.run_disturbance(rng.standard_normal((50, b.m)),
                                   rng.standard_normal((50, b.n_slopes)),
                                   IntegratorController(0.2))
        assert np.isfinite(blk.commands).all()
        from telemetry_tools.cli import main
        assert main(["ingest", {str(toml)!r}, "-o", {str(tmp_path / "s.mcap")!r}, "-q"]) == 0
        import warnings
        from telemetry_tools.experiments.closed_loop import closed_loop_check_for_scenario
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")       # a short, under-determined EOF is fine here
            chk = closed_loop_check_for_scenario({str(toml)!r}, l=1000, n=1, alpha=6333.0,
                                                 lag=2, eval_frames=200)
        assert chk is not None
        print(sorted(k for k in sys.modules if k.startswith(("scipy.signal", "scipy.stats"))))
    """)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True).stdout
    assert out.strip().splitlines()[-1] == "['scipy.signal._sigtools']"
