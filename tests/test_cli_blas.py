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
