"""Faults on real ``tt`` processes (harness in ``faults.py``): signals at random moments, a full
disk, a file created while a run writes it.

The contract, whatever the moment: no temporary file is left, nothing appears under a final name
unless complete (a grid's outputs all or none), a previous file stays intact; SIGTERM exits 143
and SIGINT 130 with one line on stderr; a full disk is one line and exit 1.
"""

from __future__ import annotations

import shutil
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from faults import (
    ENV,
    partials,
    run_tt,
    signal_at,
    small_tmpfs,
    time_to_ready_and_end,
)

SENTINEL = b"a previous file that must survive\n"
GRID_OUTS = ("g.csv", "g.parquet", "g.png", "g.rrd")
GRID_ARGS = ("--l", "500:1500:3", "--n", "1:3", "-o", "g", "-q")
CODES = {signal.SIGTERM: (143, "terminated (SIGTERM)"), signal.SIGINT: (130, "interrupted")}


def scenario(n_pix: int, frames: int) -> str:
    return (f'name = "faults"\nn_pix = {n_pix}\nframes = {frames}\nseed = 3\nlag = 2\n'
            "[[layers]]\nr0 = 0.1\nspeed = 10.0\n")


def closed_loop_log(path: Path, frames: int = 400) -> None:
    """A log with /wfs/slopes and /dm/commands, for tt export."""
    from telemetry_tools.log.writer import write_log

    rng = np.random.default_rng(0)
    fr = np.arange(frames, dtype=np.int64)
    with write_log(path) as w:
        w.add_metadata("telemetry_tools", {"schema_version": "1", "rate_hz": "1000",
                                           "units": "nm", "lag_frames": "2", "loop": "closed",
                                           "source": "test"})
        w.add_vector_channel("/wfs/slopes", 64)
        w.add_vector_channel("/dm/commands", 32)
        w.write("/wfs/slopes", fr, fr * 1_000_000,
                rng.normal(size=(frames, 64)).astype(np.float32))
        w.write("/dm/commands", fr, fr * 1_000_000,
                rng.normal(size=(frames, 32)).astype(np.float32))


@pytest.fixture(scope="module")
def work(tmp_path_factory):
    """A folder with a short scenario, its log, a longer scenario and reference outputs (also
    warming matplotlib's font cache in MPLCONFIGDIR before any file-size limit applies)."""
    d = tmp_path_factory.mktemp("faults")
    env = dict(ENV, MPLCONFIGDIR=str(d / "mpl"))
    (d / "s.toml").write_text(scenario(16, 2500))
    (d / "long.toml").write_text(scenario(32, 8000))
    r = run_tt("ingest", "s.toml", "-o", "L.mcap", "-q", cwd=d, env=env)
    assert r.returncode == 0, r.stderr
    closed_loop_log(d / "CL.mcap")
    ref = d / "ref"
    ref.mkdir()
    ingest_s, r = time_to_ready_and_end(["ingest", "../long.toml", "-o", "long.mcap", "-q"],
                                        cwd=ref, env=env)
    assert r.returncode == 0, r.stderr
    grid_s, r = time_to_ready_and_end(["grid", "../L.mcap", *GRID_ARGS], cwd=ref, env=env)
    assert r.returncode == 0, r.stderr
    return {"dir": d, "env": env, "ingest_s": ingest_s, "grid_s": grid_s,
            "long": (ref / "long.mcap").read_bytes(),
            "sizes": {n: (ref / n).stat().st_size for n in GRID_OUTS}}


def one_line(r, command: str, needle: str) -> str:
    assert "Traceback" not in r.stderr, r.stderr
    assert len(r.lines) == 1, r.stderr
    assert r.lines[0].startswith(f"tt {command}: ") and needle in r.lines[0], r.stderr
    return r.lines[0]


def fresh(work, name: str) -> Path:
    d = work["dir"] / name
    if d.exists():
        shutil.rmtree(d)
    d.mkdir()
    return d


def grid_complete(d: Path, work) -> bool:
    """All four grid outputs are new and complete (False: all four are the previous files)."""
    from telemetry_tools.sinks.tables import read_table

    new = [(d / n).read_bytes() != SENTINEL for n in GRID_OUTS]
    assert all(new) or not any(new), f"half a set of outputs: {dict(zip(GRID_OUTS, new, strict=True))}"
    if not new[0]:
        return False
    assert len(read_table(d / "g.csv")[0]) == 9 and len(read_table(d / "g.parquet")[0]) == 9
    png = (d / "g.png").read_bytes()
    assert png.startswith(b"\x89PNG\r\n\x1a\n") and png[-12:-4] == b"\0\0\0\0IEND"
    rrd = (d / "g.rrd").read_bytes()
    assert rrd.startswith(b"RRF2")
    rerun = shutil.which("rerun") or shutil.which("rerun", path=str(Path(sys.executable).parent))
    if rerun:  # (the viewer's own check, where the rerun CLI is installed)
        v = subprocess.run([rerun, "rrd", "verify", str(d / "g.rrd")], capture_output=True,
                           text=True, env=ENV, timeout=120)
        assert v.returncode == 0, v.stderr
    return True


# -- signals ---------------------------------------------------------------------------------------

def _check_signalled(r, sig: int, command: str) -> None:
    code, word = CODES[sig]
    if not r.ready and r.returncode == -sig:
        return  # (tt had not started yet under heavy load: killed, and the files are checked)
    if r.returncode != 0:  # (0: the run was over before the signal came)
        assert r.returncode == code, r.stderr
        one_line(r, command, word)


def test_ingest_signalled_at_random_moments(work):
    """SIGTERM / SIGINT at seeded random moments of a real ``tt ingest --force`` over a previous
    log: afterwards the previous log or the complete new one, never a part, no temporary."""
    rng = np.random.default_rng(8)
    d = fresh(work, "sig_ingest")
    out = d / "out.mcap"
    seen = set()
    for i, delay in enumerate(rng.uniform(0.0, 1.1 * work["ingest_s"], size=6)):
        sig = (signal.SIGTERM, signal.SIGINT)[i % 2]
        out.write_bytes(SENTINEL)
        r = signal_at(["ingest", "../long.toml", "-o", "out.mcap", "--force", "-q"], d, sig,
                      delay, env=work["env"])
        _check_signalled(r, sig, "ingest")
        assert partials(d) == [], (delay, r.stderr)
        body = out.read_bytes()
        assert body == SENTINEL or body == work["long"]
        if r.returncode == 0:
            assert body == work["long"]
        seen.add(r.returncode)
    # the same with no previous log: nothing under the final name unless complete
    out.unlink()
    r = signal_at(["ingest", "../long.toml", "-o", "out.mcap", "-q"], d, signal.SIGTERM,
                  0.5 * work["ingest_s"], env=work["env"])
    _check_signalled(r, signal.SIGTERM, "ingest")
    assert partials(d) == []
    assert not out.exists() or out.read_bytes() == work["long"]
    assert seen & {130, 143}, f"no run was interrupted ({seen}): the moments missed the run"


def test_grid_signalled_at_random_moments(work):
    """The same for ``tt grid``, which writes four files: all four new and complete, or the four
    previous ones."""
    rng = np.random.default_rng(9)
    d = fresh(work, "sig_grid")
    seen = set()
    for i, delay in enumerate(rng.uniform(0.0, 1.1 * work["grid_s"], size=4)):
        sig = (signal.SIGTERM, signal.SIGINT)[i % 2]
        for n in GRID_OUTS:
            (d / n).write_bytes(SENTINEL)
        r = signal_at(["grid", "../L.mcap", *GRID_ARGS, "--force"], d, sig, delay,
                      env=work["env"])
        _check_signalled(r, sig, "grid")
        assert partials(d) == [], (delay, r.stderr)
        complete = grid_complete(d, work)
        if r.returncode == 0:
            assert complete
        seen.add(r.returncode)
    assert seen & {130, 143}, f"no run was interrupted ({seen})"


def test_ctrl_c_while_the_command_line_loads_is_one_line(work):
    """Ctrl-C in the first fraction of a second, while ``tt`` imports its command modules (numpy
    is being loaded): one line and exit 130, not a KeyboardInterrupt traceback."""
    if not Path("/proc/self/maps").exists():
        pytest.skip("needs /proc to see when numpy is being loaded")
    rng = np.random.default_rng(11)
    d = fresh(work, "sig_load")
    for delay in rng.uniform(0.0, 0.02, size=3):
        r = signal_at(["ingest", "../s.toml", "-o", "out.mcap", "-q"], d, signal.SIGINT,
                      delay, after_library="_multiarray_umath", env=work["env"])
        assert r.ready, "numpy was never loaded"
        assert r.returncode == 130, r.stderr
        one_line(r, "ingest", "interrupted")
        assert list(d.iterdir()) == []


def test_signals_before_tt_starts_leave_nothing(work):
    """Signals in the first few tens of milliseconds, while Python itself starts (before any tt
    code can handle them): the process may die of the signal, but leaves no file."""
    rng = np.random.default_rng(10)
    d = fresh(work, "sig_early")
    out = d / "out.mcap"
    for i, delay in enumerate(rng.uniform(0.0, 0.08, size=4)):
        sig = (signal.SIGTERM, signal.SIGINT)[i % 2]
        out.write_bytes(SENTINEL)
        r = signal_at(["ingest", "../long.toml", "-o", "out.mcap", "--force", "-q"], d, sig,
                      delay, ready=False, env=work["env"])
        assert r.returncode != 0
        assert partials(d) == [] and out.read_bytes() == SENTINEL


# -- a file created while the run writes ----------------------------------------------------------

def test_a_file_created_during_the_run_is_not_replaced(work):
    """Another process creates the output while ``tt ingest`` (no --force) writes it: the check
    at the start passed, but the publication must not replace that file."""
    import time

    from faults import tt_command

    d = fresh(work, "race")
    out = d / "out.mcap"
    p = subprocess.Popen(tt_command("ingest", "../long.toml", "-o", "out.mcap", "-q"), cwd=d,
                         env=work["env"], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                         text=True)
    try:
        t0 = time.monotonic()
        while time.monotonic() - t0 < 60 and p.poll() is None:
            if any(q.stat().st_size > 0 for q in d.iterdir() if ".part" in q.name):
                break
            time.sleep(0.002)
        assert p.poll() is None, "the ingest ended before it could be raced"
        out.write_bytes(SENTINEL)   # the other process's file
        _, err = p.communicate(timeout=120)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    assert p.returncode == 1, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "appeared while this run was writing it" in lines[0], err
    assert out.read_bytes() == SENTINEL and partials(d) == []


# -- a full disk -----------------------------------------------------------------------------------

def _limits(sizes: dict[str, int]) -> dict[str, int]:
    """A file-size limit that the k-th grid output crosses and every earlier one stays under
    (the grid writes them in this order)."""
    s = [sizes[n] for n in GRID_OUTS]
    assert s == sorted(s) and len(set(s)) == 4, f"sizes not increasing: {sizes}"
    return {n: (prev + cur) // 2 for n, prev, cur in zip(GRID_OUTS, [40, *s[:-1]], s,
                                                         strict=True)}


@pytest.mark.parametrize("target", GRID_OUTS)
def test_grid_on_a_full_disk_leaves_no_half_set(work, target):
    """RLIMIT_FSIZE stops the write of each of the grid's outputs in turn (CSV, Parquet, PNG,
    rrd): one line naming it, exit 1, the previous four files intact, no temporary."""
    d = fresh(work, f"full_{target}")
    for n in GRID_OUTS:
        (d / n).write_bytes(SENTINEL)
    limit = _limits(work["sizes"])[target]
    r = run_tt("grid", "../L.mcap", *GRID_ARGS, "--force", cwd=d, env=work["env"], fsize=limit)
    assert r.returncode == 1, r.stderr
    line = one_line(r, "grid", "File too large")
    assert f"cannot write {target}" in line
    assert all((d / n).read_bytes() == SENTINEL for n in GRID_OUTS)
    assert partials(d) == []
    if target == "g.rrd":  # without previous files: none of the four appears
        for n in GRID_OUTS:
            (d / n).unlink()
        r = run_tt("grid", "../L.mcap", *GRID_ARGS, cwd=d, env=work["env"], fsize=limit)
        assert r.returncode == 1 and "cannot write g.rrd" in one_line(r, "grid", "too large")
        assert sorted(p.name for p in d.iterdir()) == []


@pytest.mark.parametrize("args, output, limit", [
    (["ingest", "../s.toml", "-o", "out.mcap", "--force", "-q"], "out.mcap", 500_000),
    (["recover", "../L.mcap", "-o", "out.mcap", "--force", "-q"], "out.mcap", 500_000),
    (["replay", "../L.mcap", "--l", "1500", "--n", "2", "--rrd", "out.rrd", "--force", "-q"],
     "out.rrd", 50_000),
    (["export", "../CL.mcap", "-o", "out.fits", "--force", "-q"], "out.fits", 50_000),
])
def test_log_and_recording_on_a_full_disk(work, args, output, limit):
    """A log (ingest, recover), a recording (replay) and an AOT file (export) that outgrow the
    limit: one line, exit 1, the previous file intact, no temporary."""
    d = fresh(work, f"full_{args[0]}")
    (d / output).write_bytes(SENTINEL)
    r = run_tt(*args, cwd=d, env=work["env"], fsize=limit)
    assert r.returncode == 1, r.stderr
    assert f"cannot write {output}" in one_line(r, args[0], "File too large")
    assert (d / output).read_bytes() == SENTINEL and partials(d) == []


@pytest.mark.parametrize("command", ["ingest", "grid"])
def test_a_really_full_tmpfs(work, command):
    """ENOSPC from a small tmpfs (where this test may mount one): one line, exit 1, nothing
    left on it."""
    with small_tmpfs("96k") as mnt:
        if mnt is None:
            pytest.skip("cannot mount a tmpfs here (the RLIMIT_FSIZE tests cover the writers)")
        src = work["dir"]
        if command == "ingest":
            args = ["ingest", src / "s.toml", "-o", mnt / "out.mcap", "-q"]
        else:
            args = ["grid", src / "L.mcap", "--l", "500:1500:3", "--n", "1:3", "-o", mnt / "g",
                    "-q"]
        r = run_tt(*args, cwd=src, env=work["env"])
        assert r.returncode == 1, r.stderr
        # ingest estimates the log's size first and may refuse before writing (naming the free
        # space); a write that still runs out is ENOSPC. Either way: one line, nothing left.
        needle = "No space left on device"
        if command == "ingest" and "is free on" in r.stderr:
            needle = "is free on"
        one_line(r, command, needle)
        assert list(mnt.iterdir()) == []


def test_read_only_output_folder(work):
    """A read-only file system: refused before any work, one line."""
    with small_tmpfs("64k", read_only=True) as mnt:
        if mnt is None:
            pytest.skip("cannot mount a read-only tmpfs here")
        r = run_tt("ingest", work["dir"] / "s.toml", "-o", mnt / "out.mcap", "-q",
                   cwd=work["dir"], env=work["env"])
        assert r.returncode == 1
        one_line(r, "ingest", "read-only file system")
