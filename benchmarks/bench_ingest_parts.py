"""Two parts of the bench ingest, each cold in a fresh process, against the way they were.

1. The modal integrator's IIR routine: ``control._iir.lfilter`` (scipy's ``_linear_filter``
   loaded from its extension alone) against ``import scipy.signal`` for ``lfilter``, both up to
   the first filtered row; the outputs are compared bit for bit.
2. The latency scan on the ingest's size (20 000 frames, 632 slopes, 448 commands, float32
   input as the ingest holds it): ``estimate_latency`` now (per-block buffers) against the code
   of git revision ``--baseline-rev`` (default 31a370c: one whole-length float64 ``D c``), each
   the first call in its process (fresh memory is what differed): best and median wall, user
   and sys seconds, and the tracemalloc peak; the latency and cost are compared bit for bit.

Run ``python benchmarks/bench_ingest_parts.py [--baseline-rev REV] [--repeat 3]`` from the
repository; the machine is shared, so every figure comes from ``--repeat`` fresh processes.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

_IIR = """
import json, sys, time
t = time.perf_counter()
import numpy as np
t0 = time.perf_counter()
if sys.argv[1] == "new":
    from telemetry_tools.control._iir import lfilter
    y, zf = lfilter(np.array([0.2]), np.array([1.0, -1.0, 0.0, 0.18]), np.arange(4096.0),
                    np.zeros(3))
else:
    from scipy.signal import lfilter
    y, zf = lfilter(np.array([0.2]), np.array([1.0, -1.0, 0.0, 0.18]), np.arange(4096.0),
                    zi=np.zeros(3))
print(json.dumps({"s": time.perf_counter() - t0, "bits": y.tobytes().hex()[:64] + zf.tobytes().hex(),
                  "signal": "scipy.signal" in sys.modules}))
"""

_LAT = """
import importlib.util, json, resource, sys, time, tracemalloc
import numpy as np
spec = importlib.util.spec_from_file_location("latmod", sys.argv[1])
mod = importlib.util.module_from_spec(spec); sys.modules["latmod"] = mod; spec.loader.exec_module(mod)
rng = np.random.default_rng(0)
T, ns, m = 20_000, 632, 448
s = rng.standard_normal((T, ns), dtype=np.float32)
c = rng.standard_normal((T, m), dtype=np.float32)
R = rng.standard_normal((m, ns)); D = rng.standard_normal((ns, m))
u0, t = resource.getrusage(resource.RUSAGE_SELF), time.perf_counter()
e = mod.estimate_latency(s, c, R, interaction_matrix=D)
dt, u1 = time.perf_counter() - t, resource.getrusage(resource.RUSAGE_SELF)
tracemalloc.start()
mod.estimate_latency(s, c, R, interaction_matrix=D)
peak = tracemalloc.get_traced_memory()[1]
print(json.dumps({"s": dt, "bits": repr((e.latency, e.cost)), "peak_mb": peak / 1e6,
                  "user": u1.ru_utime - u0.ru_utime, "sys": u1.ru_stime - u0.ru_stime}))
"""


def _run(code: str, *argv: str) -> dict:
    out = subprocess.run([sys.executable, "-c", code, *argv], capture_output=True, text=True,
                         check=True, cwd=ROOT, env={**os.environ,
                                            "PYTHONPATH": str(ROOT)})
    return json.loads(out.stdout.strip().splitlines()[-1])


def _best(code: str, repeat: int, *argv: str) -> dict:
    """The least disturbed of ``repeat`` fresh processes, with the median of each figure (the
    first touch of fresh memory varies run to run by seconds per GB here: the best hides it)."""
    runs = [_run(code, *argv) for _ in range(repeat)]
    best = dict(min(runs, key=lambda r: r["s"]))
    assert all(r["bits"] == best["bits"] for r in runs)
    for key in ("s", "user", "sys"):
        if key in best:
            best["median_" + key] = statistics.median(r[key] for r in runs)
    return best


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--baseline-rev", default="31a370c",
                    help="git revision whose control/latency.py is the baseline (default 31a370c)")
    ap.add_argument("--repeat", type=int, default=3, help="fresh processes per row (best)")
    args = ap.parse_args()

    print(f"{'part':<44}{'new s':>8}{'old s':>8}{'old/new':>9}  same bits")
    new, old = _best(_IIR, args.repeat, "new"), _best(_IIR, args.repeat, "old")
    assert not new["signal"] and old["signal"]
    print(f"{'IIR routine: _iir vs import scipy.signal':<44}{new['s']:>8.3f}{old['s']:>8.3f}"
          f"{old['s'] / new['s']:>9.0f}  {'yes' if new['bits'] == old['bits'] else 'NO'}")

    src = subprocess.run(["git", "show", f"{args.baseline_rev}:telemetry_tools/control/latency.py"],
                         capture_output=True, text=True, check=True, cwd=ROOT).stdout
    with tempfile.TemporaryDirectory() as tmp:
        old_path = Path(tmp) / "latency_old.py"
        old_path.write_text(src)
        new = _best(_LAT, args.repeat, str(ROOT / "telemetry_tools/control/latency.py"))
        old = _best(_LAT, args.repeat, str(old_path))
    same = "yes" if new["bits"] == old["bits"] else "NO"
    for label, key in (("latency scan 20 000 x 632, first call: best", "s"),
                       ("  median wall", "median_s"), ("  median user", "median_user"),
                       ("  median sys (first touch)", "median_sys")):
        print(f"{label:<44}{new[key]:>8.3f}{old[key]:>8.3f}"
              f"{old[key] / max(new[key], 1e-3):>9.2f}  {same if key == 's' else ''}")
    print(f"{'latency scan peak (tracemalloc), MB':<44}{new['peak_mb']:>8.0f}{old['peak_mb']:>8.0f}"
          f"{old['peak_mb'] / new['peak_mb']:>9.1f}")


if __name__ == "__main__":
    main()
