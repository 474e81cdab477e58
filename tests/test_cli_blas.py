"""``tt ingest`` and ``tt replay`` let idle OpenBLAS threads sleep (set before numpy loads)."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

_PROBE = """
import os, sys
os.environ.pop("OPENBLAS_THREAD_TIMEOUT", None)
from telemetry_tools import cli
try:
    cli.main([{cmd!r}, "--help"])
except SystemExit:
    pass
print(os.environ.get("OPENBLAS_THREAD_TIMEOUT"), "numpy" in sys.modules)
"""


@pytest.mark.parametrize("cmd,want", [("replay", "4"), ("ingest", "4"), ("info", "None")])
def test_idle_blas_threads_sleep_for_the_heavy_commands(cmd, want):
    env = {k: v for k, v in os.environ.items() if k != "OPENBLAS_THREAD_TIMEOUT"}
    out = subprocess.run([sys.executable, "-c", _PROBE.format(cmd=cmd)], env=env,
                         capture_output=True, text=True, check=True).stdout.split()
    assert out[-2] == want


_HEAP_PROBE = """
import numpy as np
from telemetry_tools import cli
try:
    cli.main([{cmd!r}, "--help"])
except SystemExit:
    pass
import threading
def where(addr):
    for line in open("/proc/self/maps"):
        lo, hi = (int(v, 16) for v in line.split()[0].split("-"))
        if lo <= addr < hi:
            return line.split()[-1] if len(line.split()) > 5 else "anonymous"
a = np.ones(8 << 20)  # 64 MB: above glibc's largest mmap threshold
out = []  # and one from another thread (the closed-loop check's), alive while looked up
def other():
    b = np.ones(8 << 20)
    out.append(where(b.ctypes.data))
t = threading.Thread(target=other)
t.start(); t.join()
print(where(a.ctypes.data), out[0])
"""


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's mallopt, /proc maps")
@pytest.mark.parametrize("cmd,want", [("replay", "[heap]"), ("info", "anonymous")])
def test_replay_keeps_large_freed_blocks_on_the_heap(cmd, want):
    """``tt replay``: a large array, on the main thread or another one, comes from the heap
    (reused after a free), not from a mapping of its own (new pages the kernel zeroes, every
    time)."""
    out = subprocess.run([sys.executable, "-c", _HEAP_PROBE.format(cmd=cmd)],
                         capture_output=True, text=True, check=True).stdout.split()
    assert out[-2:] == [want, want]


_HUGE_PROBE = """
import os, sys
from telemetry_tools import cli
try:
    cli.main([{cmd!r}, "--help"])
except SystemExit:
    pass
import numpy as np
from numpy._core.multiarray import _get_madvise_hugepage
a = np.ones(8 << 20)  # 64 MB: numpy madvises arrays above 4 MB when the flag is on
print(os.environ.get("NUMPY_MADVISE_HUGEPAGE"), _get_madvise_hugepage())
"""


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="numpy madvises on Linux only")
@pytest.mark.parametrize("cmd,user,want", [("replay", None, "False"), ("ingest", None, "False"),
                                           ("info", None, "True"), ("replay", "1", "True")])
def test_heavy_commands_do_not_ask_for_huge_pages(cmd, user, want):
    """``tt replay`` / ``tt ingest``: numpy does not madvise its arrays for transparent huge
    pages (each first touch zeroed 2 MB: 7.7-8.5 s of sys time in a bench replay on the 2-core
    VM, 0.9-1.1 s without); a value the user set is kept, other commands are left alone."""
    env = {k: v for k, v in os.environ.items() if k != "NUMPY_MADVISE_HUGEPAGE"}
    if user is not None:
        env["NUMPY_MADVISE_HUGEPAGE"] = user
    out = subprocess.run([sys.executable, "-c", _HUGE_PROBE.format(cmd=cmd)], env=env,
                         capture_output=True, text=True, check=True).stdout.split()
    assert out[-1] == want
