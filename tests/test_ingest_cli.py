"""The command-line contract of ``tt ingest`` / ``tt info`` / ``tt recover`` on real files.

Bad input gives one line and exit 1 with nothing overwritten; ``--json`` prints one JSON object;
array files (.npy, .npz, FITS, HDF5) round trip bit-exact through ``tt ingest`` and the reader;
a killed ingest leaves the previous log intact; the simulated frames follow the scenario (seeds,
piston / tip / tilt removal, metadata) and ``rerun mcap convert`` turns them into images.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from telemetry_tools.cli import main
from telemetry_tools.log.reader import LogReader
from telemetry_tools.optics import pupil
from telemetry_tools.scenarios.frozen_flow import load_scenario

SENTINEL = b"a previous log that must survive\n"
SAMPLE_DATA = Path(__file__).resolve().parents[1] / "sample_data"
ENV = dict(os.environ, RERUN_ANALYTICS="off")


def small_toml(frames: int = 300, seed: int = 3, n_pix: int = 16, extra: str = "",
               layer: str = "r0 = 0.1\nspeed = 10.0\n") -> str:
    return (f'name = "small"\nn_pix = {n_pix}\nframes = {frames}\nseed = {seed}\nlag = 2\n'
            f"{extra}\n[[layers]]\n{layer}")


def tt(capsys, *args: object) -> tuple[int, str, str]:
    """Run ``tt ARGS`` in this process (the same ``main`` as the console script)."""
    capsys.readouterr()
    code = main([str(a) for a in args])
    out = capsys.readouterr()
    return code, out.out, out.err


def tt_process(*args: object, cwd: Path, **kw) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "telemetry_tools", *map(str, args)], cwd=cwd,
                          capture_output=True, text=True, env=ENV, **kw)


def one_error_line(err: str, command: str = "ingest") -> str:
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith(f"tt {command}: error: "), err
    assert "Traceback" not in err
    return lines[0]


def leftovers(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir() if p.name.endswith(".part"))


def read_frames(path: Path, topic: str = "/wfs/phase"):
    with LogReader(path, validate_crcs=True) as r:
        return r.read(topic), r.metadata, r.channels[topic]


# -- bad input: one line, exit 1, nothing overwritten ---------------------------------------------

def _write_arrays(d: Path) -> None:
    rng = np.random.default_rng(5)
    np.save(d / "rank1.npy", rng.standard_normal(100).astype(np.float32))
    np.save(d / "rank4.npy", np.zeros((3, 4, 5, 6), np.float32))
    np.save(d / "empty.npy", np.zeros((0, 8, 8), np.float32))
    np.save(d / "complex.npy", np.zeros((5, 8, 8), np.complex64))
    maps = rng.standard_normal((6000, 6, 6)).astype(np.float32)
    maps[5003, 2, 4] = np.nan          # in the second 4096-frame block: some frames were written
    np.save(d / "nan.npy", maps)
    inf = rng.standard_normal((40, 12)).astype(np.float64)
    inf[31, 7] = np.inf
    np.save(d / "inf.npy", inf)
    big = np.ones((10, 5)) * 1e39          # finite in float64, not in float32
    np.save(d / "big.npy", big)
    (d / "garbage.npy").write_bytes(b"not numpy at all\n" * 20)
    (d / "garbage.npz").write_bytes(b"not a zip\n" * 20)
    (d / "garbage.h5").write_bytes(b"not hdf5\n" * 20)
    (d / "garbage.fits").write_bytes(b"not fits\n" * 400)
    full = np.lib.format  # a valid header followed by too few bytes
    np.save(d / "whole.npy", rng.standard_normal((50, 8, 8)).astype(np.float32))
    (d / "truncated.npy").write_bytes((d / "whole.npy").read_bytes()[:3000])
    del full
    from astropy.io import fits

    fits.writeto(d / "whole.fits", rng.standard_normal((50, 8, 8)).astype(np.float32))
    (d / "truncated.fits").write_bytes((d / "whole.fits").read_bytes()[:6000])
    nanf = rng.standard_normal((30, 8, 8)).astype(">f4")
    nanf[12, 0, 0] = np.nan
    fits.writeto(d / "nan.fits", nanf)
    import h5py

    with h5py.File(d / "nan.h5", "w") as f:
        a = rng.standard_normal((20, 9)).astype(np.float32)
        a[19, 8] = np.nan
        f["x"] = a
    with h5py.File(d / "two.h5", "w") as f:
        f["a"] = np.zeros((4, 3))
        f["b"] = np.zeros((4, 3))
    np.savez(d / "two.npz", a=np.zeros((4, 3)), b=np.zeros((4, 3)))
    (d / "folder.npy").mkdir()
    (d / "folder.toml").mkdir()
    with h5py.File(d / "rate_word.h5", "w") as f:
        f["x"] = np.ones((20, 8, 8), np.float32)
        f["x"].attrs["rate_hz"] = "fast"
    with h5py.File(d / "rad_units.h5", "w") as f:
        f["x"] = np.ones((20, 8, 8), np.float32)
        f["x"].attrs["rate_hz"], f["x"].attrs["units"] = 1000.0, "rad"
    hdr = fits.Header()
    hdr["RATE_HZ"] = "unknown"
    fits.writeto(d / "rate_word.fits", np.ones((20, 8, 8), np.float32), hdr)
    (d / "text.txt").write_text("hello")
    np.save(d / "ok.npy", rng.standard_normal((20, 8, 8)).astype(np.float32))
    np.save(d / "mask_bad_shape.npy", np.ones((7, 7), bool))
    np.save(d / "mask_values.npy", np.full((8, 8), 2))
    scen = {
        "unknown_top.toml": small_toml(extra="wind = 3"),
        "unknown_layer.toml": small_toml(layer="r0 = 0.1\nspeeed = 10.0\n"),
        "neg_r0.toml": small_toml(layer="r0 = -0.1\nspeed = 10.0\n"),
        "neg_total_r0.toml": small_toml(extra="r0 = -0.2", layer="weight = 1.0\n"),
        "zero_r0.toml": small_toml(layer="r0 = 0\nspeed = 10.0\n"),
        "neg_rate.toml": small_toml(extra="rate = -1000.0"),
        "neg_frames.toml": small_toml(frames=-5),
        "zero_frames.toml": small_toml(frames=0),
        "neg_speed.toml": small_toml(layer="r0 = 0.1\nspeed = -3.0\n"),
        "bad_toml.toml": "n_pix = = 3\n",
        "no_layers.toml": 'name = "x"\nframes = 10\n',
        "bad_type.toml": small_toml(extra='diameter = "ten"'),
        "tiny_r0.toml": small_toml(layer="r0 = 1e-300\nspeed = 10.0\n"),
        "tiny_total_r0.toml": small_toml(extra="r0 = 1e-300", layer="weight = 1.0\n"),
        "fast.toml": small_toml(layer="r0 = 0.1\nspeed = 1e30\n"),
        "slow_rate.toml": small_toml(extra="rate = 1e-300"),
        "fast_rate.toml": small_toml(extra="rate = 1e308"),
        # 200 000² pixels: ~60 TB of working memory (was a MemoryError)
        "huge_pixels.toml": small_toml(n_pix=200_000, frames=10),
    }
    for name, text in scen.items():
        (d / name).write_text(text)


BAD_INPUT = [
    # (arguments, words the message must contain)
    (["unknown_top.toml"], ["unknown key 'wind'", "top level"]),
    (["unknown_layer.toml"], ["unknown key 'speeed'", "[[layers]] #1", "did you mean 'speed'"]),
    (["neg_r0.toml"], ["r0", "-0.1"]),
    (["neg_total_r0.toml"], ["r0", "-0.2"]),
    (["zero_r0.toml"], ["r0", "> 0"]),
    (["neg_rate.toml"], ["rate", "-1000"]),
    (["neg_frames.toml"], ["frames", "-5"]),
    (["zero_frames.toml"], ["frames", ">= 1"]),
    (["neg_speed.toml"], ["speed", "-3"]),
    (["bad_toml.toml"], ["not valid TOML"]),
    (["no_layers.toml"], ["[[layers]]"]),
    (["bad_type.toml"], ["diameter", "number"]),
    (["missing.toml"], ["missing.toml", "does not exist"]),
    (["rank1.npy", "--rate", "1000"], ["rank 1", "(frames, ny, nx)"]),
    (["rank4.npy", "--rate", "1000"], ["rank 4", "(3, 4, 5, 6)"]),
    (["empty.npy", "--rate", "1000"], ["no frames"]),
    (["complex.npy", "--rate", "1000"], ["complex64", "real numbers"]),
    (["nan.npy", "--rate", "1000"], ["frame 5003", "NaN"]),
    (["inf.npy", "--rate", "1000"], ["frame 31", "inf"]),
    (["big.npy", "--rate", "1000"], ["frame 0", "too large for float32"]),
    (["nan.fits", "--rate", "1000"], ["frame 12", "NaN"]),
    (["nan.h5", "--rate", "1000"], ["frame 19", "NaN"]),
    (["ok.npy", "--rate", "-5"], ["--rate", "positive", "-5"]),
    (["ok.npy", "--rate", "0"], ["--rate", "positive"]),
    (["ok.npy"], ["frame rate", "--rate"]),
    (["ok.npy", "--rate", "1000", "--mask", "mask_bad_shape.npy"], ["mask", "(7, 7)", "(8, 8)"]),
    (["ok.npy", "--rate", "1000", "--mask", "mask_values.npy"], ["mask", "0 and 1"]),
    (["ok.npy", "--rate", "1000", "--mask", "nomask.npy"], ["mask", "does not exist"]),
    (["unknown_top.toml", "--rate", "1000"], ["--rate", "array files only"]),
    (["garbage.npy", "--rate", "1000"], ["cannot read", "garbage.npy", ".npy"]),
    (["garbage.npz", "--rate", "1000"], ["cannot read", "garbage.npz", ".npz"]),
    (["garbage.h5", "--rate", "1000"], ["cannot read", "garbage.h5", "HDF5"]),
    (["garbage.fits", "--rate", "1000"], ["cannot read", "garbage.fits", "FITS"]),
    (["truncated.npy", "--rate", "1000"], ["cannot read", "truncated.npy"]),
    (["truncated.fits", "--rate", "1000"], ["cannot read", "truncated.fits", "truncated"]),
    (["two.h5", "--rate", "1000"], ["2 datasets", "/a", "/b", "two.h5:/PATH"]),
    (["two.h5:/c", "--rate", "1000"], ["no dataset", "/c"]),
    (["two.npz", "--rate", "1000"], ["2 arrays", "two.npz:NAME"]),
    (["folder.npy", "--rate", "1000"], ["folder"]),
    (["missing.npy", "--rate", "1000"], ["missing.npy", "does not exist"]),
    (["text.txt"], ["cannot tell what", "text.txt"]),
    # issue 8: these were tracebacks (or ran on with a wrong result)
    (["folder.toml"], ["folder.toml", "is a directory"]),
    (["tiny_r0.toml"], ["[[layers]] #1", "layer r0", "between 0.0001 and 1000 m", "1e-300"]),
    (["tiny_total_r0.toml"], ["r0", "between 0.0001 and 1000 m", "1e-300"]),
    (["fast.toml"], ["[[layers]] #1", "layer speed", "<= 1000 m/s", "1e+30"]),
    (["slow_rate.toml"], ["rate", "between 1e-06 and 1e+09", "1e-300"]),
    (["fast_rate.toml"], ["rate", "between 1e-06 and 1e+09", "1e+308"]),
    (["huge_pixels.toml"], ["n_pix = 200000", "TB of memory", "available", "lower n_pix"]),
    (["ok.npy", "--rate", "1e-300"], ["--rate", "between 1e-06 and 1e+09", "1e-300"]),
    (["ok.npy", "--rate", "1e308"], ["--rate", "between 1e-06 and 1e+09", "1e+308"]),
    (["rate_word.h5"], ["rate_hz of", "rate_word.h5", "'fast'", "not a number", "--rate"]),
    (["rate_word.fits"], ["RATE_HZ of", "rate_word.fits", "'unknown'", "--rate"]),
    (["ok.npy", "--rate", "1000", "--units", "furlongs"],
     ["unknown units 'furlongs'", "accepted: nm, um", "rad@", "counts", "adu", "V"]),
    (["ok.npy", "--rate", "1000", "--units", "rad"], ["'rad' need a wavelength", "rad@1650nm"]),
    (["rad_units.h5"], ["'rad' need a wavelength", "--wavelength"]),  # the file's unit
    (["ok.npy", "--rate", "1000", "--units", "rad@-3nm"], ["wavelength", "positive"]),
    (["ok.npy", "--rate", "1000", "--units", "V", "--wavelength", "1650"],
     ["--wavelength", "rad only"]),
    (["unknown_top.toml", "--units", "um"], ["--units", "array files only"]),
]


@pytest.fixture(scope="module")
def bad_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("bad")
    _write_arrays(d)
    return d


@pytest.mark.parametrize(("args", "words"), BAD_INPUT, ids=[" ".join(a) for a, _ in BAD_INPUT])
def test_bad_input_is_one_line_exit_1_and_the_previous_log_survives(bad_dir, capsys, args,
                                                                     words):
    out = bad_dir / "previous.mcap"
    out.write_bytes(SENTINEL)
    src, *rest = args
    code, stdout, err = tt(capsys, "ingest", bad_dir / src, *[
        bad_dir / a if a.endswith(".npy") else a for a in rest], "-o", out, "--force", "-q")
    assert code == 1
    assert stdout == ""
    line = one_error_line(err)
    for w in words:
        assert w in line, line
    assert out.read_bytes() == SENTINEL         # even with --force a failed ingest keeps it
    assert leftovers(bad_dir) == []             # and cleans its temporary file


def test_existing_output_needs_force_and_is_checked_before_any_work(tmp_path, capsys,
                                                                   monkeypatch):
    out = tmp_path / "telemetry.mcap"
    out.write_bytes(SENTINEL)
    huge = tmp_path / "huge.toml"
    huge.write_text(small_toml(frames=5_000_000))      # minutes of work if it were started
    t0 = time.perf_counter()
    code, stdout, err = tt(capsys, "ingest", huge, "-o", out)
    assert code == 1 and stdout == ""
    line = one_error_line(err)
    assert str(out) in line and "already exists" in line and "--force" in line
    assert out.read_bytes() == SENTINEL
    assert time.perf_counter() - t0 < 2.0
    # the default output name in the working directory is protected the same way
    monkeypatch.chdir(tmp_path)
    code, _, err = tt(capsys, "ingest", "-q")
    assert code == 1 and "telemetry.mcap already exists" in one_error_line(err)
    assert out.read_bytes() == SENTINEL
    # with --force it is replaced by a complete log
    toml = tmp_path / "s.toml"
    toml.write_text(small_toml(frames=50))
    code, _, err = tt(capsys, "ingest", toml, "-o", out, "--force", "-q")
    assert code == 0, err
    assert read_frames(out)[0].frames.tolist() == list(range(50))
    # and the scenario itself is never the output
    code, _, err = tt(capsys, "ingest", toml, "-o", toml, "--force", "-q")
    assert code == 1 and "is the input" in one_error_line(err)
    assert toml.read_text() == small_toml(frames=50)


@pytest.mark.skipif(hasattr(os, "geteuid") and os.geteuid() == 0,
                    reason="root reads files whatever their permissions")
def test_unreadable_permissions(tmp_path, capsys):
    src = tmp_path / "secret.npy"
    np.save(src, np.ones((5, 4, 4), np.float32))
    src.chmod(0)
    toml = tmp_path / "secret.toml"
    toml.write_text(small_toml())
    toml.chmod(0)
    try:
        for s in (src, toml):
            code, _, err = tt(capsys, "ingest", s, "--rate", "10", "-o", tmp_path / "o.mcap")
            assert code == 1 and "cannot read" in one_error_line(err)
    finally:
        src.chmod(0o600)
        toml.chmod(0o600)


def test_info_and_recover_bad_input(tmp_path, capsys):
    (tmp_path / "x.mcap").write_bytes(b"PK\x03\x04 not a log" * 10)
    for args, cmd, words in [
        (["info", tmp_path / "missing.mcap"], "info", ["cannot open", "missing.mcap"]),
        (["info", tmp_path / "x.mcap"], "info", ["not an MCAP log"]),
        (["info", tmp_path], "info", ["cannot open"]),
        (["recover", tmp_path / "missing.mcap"], "recover", ["does not exist"]),
        (["recover", tmp_path / "x.mcap", "-o", tmp_path / "y.mcap"], "recover",
         ["nothing to recover"]),
        (["recover", tmp_path / "x.mcap", "-o", tmp_path / "x.mcap", "--force"], "recover",
         ["is the input"]),
    ]:
        code, stdout, err = tt(capsys, *args, "-q")
        assert code == 1 and stdout == "", err
        line = one_error_line(err, cmd)
        for w in words:
            assert w in line, line
    assert not (tmp_path / "y.mcap").exists() and leftovers(tmp_path) == []
    assert (tmp_path / "x.mcap").read_bytes() == b"PK\x03\x04 not a log" * 10


def test_subprocess_exit_codes_and_no_traceback(bad_dir, tmp_path):
    """The console entry point itself: exit 1 with one stderr line, exit 2 for usage errors."""
    p = tt_process("ingest", bad_dir / "nan.npy", "--rate", "1000", "-o", tmp_path / "o.mcap",
                   "-q", cwd=tmp_path)
    assert p.returncode == 1 and p.stdout == ""
    assert "frame 5003" in one_error_line(p.stderr)
    # without --quiet the progress bar may stand above the error, which is still the last line
    p = tt_process("ingest", bad_dir / "nan.npy", "--rate", "1000", "-o", tmp_path / "o.mcap",
                   cwd=tmp_path)
    assert p.returncode == 1 and "Traceback" not in p.stderr
    assert p.stderr.strip().splitlines()[-1].startswith("tt ingest: error: ")
    assert not (tmp_path / "o.mcap").exists() and leftovers(tmp_path) == []
    p = tt_process("ingest", bad_dir / "unknown_layer.toml", cwd=tmp_path)
    assert p.returncode == 1 and "'speeed'" in one_error_line(p.stderr)
    assert not (tmp_path / "telemetry.mcap").exists()
    p = tt_process("ingest", "--compression", "brotli", cwd=tmp_path)
    assert p.returncode == 2 and "invalid choice" in p.stderr and "Traceback" not in p.stderr


# -- --json ----------------------------------------------------------------------------------------

def test_json_is_one_object_for_ingest_info_and_recover(tmp_path, capsys, monkeypatch):
    toml = tmp_path / "s.toml"
    toml.write_text(small_toml(frames=2500, n_pix=12))
    log = tmp_path / "s.mcap"
    code, out, _ = tt(capsys, "ingest", toml, "-o", log, "--json", "-q")
    assert code == 0
    d = json.loads(out)                       # exactly one JSON document
    assert out.count("\n") == 1
    assert d["output"] == str(log) and d["bytes"] == log.stat().st_size
    assert d["frames"] == {"/wfs/phase": 2500} and d["compression"] == "zstd"
    assert d["source"] == "simulate" and d["source_file"] == "s.toml"
    assert float(d["rate_hz"]) == 1000.0

    code, out, _ = tt(capsys, "info", log, "--json", "-q")
    assert code == 0 and out.count("\n") == 1
    info = json.loads(out)
    assert info["verified"] is True and info["frames"] == 2500 and info["rate_hz"] == 1000.0
    assert info["duration_s"] == pytest.approx(2.5)
    ch = info["channels"]["/wfs/phase"]
    assert ch["kind"] == "image" and ch["shape"] == [12, 12] and ch["units"] == "nm"
    assert ch["first_frame"] == 0 and ch["last_frame"] == 2499 and ch["gaps"] == []
    assert info["provenance"]["seed"] == "3" and info["provenance"]["source"] == "simulate"
    assert info["provenance"]["source_sha256"] == hashlib.sha256(toml.read_bytes()).hexdigest()
    assert info["parameters"]["lag_frames"] == "2" and info["parameters"]["n_pix"] == "12"
    assert info["scenario_toml"] == toml.read_text()
    assert "pupil_mask.npy" in info["attachments"]

    # a log cut short: info names the damage, recover --json says what was kept and lost
    raw = log.read_bytes()
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(raw[: len(raw) * 2 // 3])
    code, out, err = tt(capsys, "info", bad, "--json", "-q")
    assert code == 1 and out == "" and "tt recover" in one_error_line(err, "info")
    code, out, _ = tt(capsys, "recover", bad, "-o", tmp_path / "good.mcap", "--json", "-q")
    assert code == 0 and out.count("\n") == 1
    rec = json.loads(out)
    assert rec["output"] == str(tmp_path / "good.mcap")
    block, _, _ = read_frames(tmp_path / "good.mcap")
    full, _, _ = read_frames(log)
    assert 0 < len(block) < 2500
    assert np.array_equal(block.data.view(np.uint32), full.data[block.frames].view(np.uint32))

    # the readable forms say the same things
    code, out, _ = tt(capsys, "info", log, "-q")
    assert code == 0
    assert "/wfs/phase" in out and "2,500" in out and "1000 Hz" in out and "seed 3" in out
    assert "all chunks and CRCs verified" in out and "lag 2 frames" in out
    code, out, err = tt(capsys, "ingest", toml, "-o", tmp_path / "t.mcap", "-q")
    assert code == 0 and out.startswith(f"wrote {tmp_path / 't.mcap'}: 2,500 frames of /wfs/phase")
    assert out.count("\n") == 1 and err == ""
    # without --quiet the work shows a progress bar on stderr, never on stdout: on a terminal,
    # or when forced with TT_PROGRESS=1 (stderr is captured here, not a terminal)
    code, out, err = tt(capsys, "ingest", toml, "-o", tmp_path / "t.mcap", "--force", "--json")
    assert code == 0 and json.loads(out)["frames"] == {"/wfs/phase": 2500} and err == ""
    monkeypatch.setenv("TT_PROGRESS", "1")
    code, out, err = tt(capsys, "ingest", toml, "-o", tmp_path / "t.mcap", "--force", "--json")
    assert code == 0 and json.loads(out)["frames"] == {"/wfs/phase": 2500}
    assert "simulate s.toml" in err and "100%" in err and "2500/2500" in err
    code, out, err = tt(capsys, "info", log, "--json")
    assert code == 0 and json.loads(out)["frames"] == 2500 and "verify" in err


# -- array import round trips -----------------------------------------------------------------------

def _maps(k=300, ny=10, nx=12, seed=0, dtype=np.float32):
    rng = np.random.default_rng(seed)
    a = (rng.standard_normal((k, ny, nx)) * 50).astype(dtype)
    yy, xx = np.mgrid[:ny, :nx]
    mask = (yy - (ny - 1) / 2) ** 2 + (xx - (nx - 1) / 2) ** 2 <= (min(ny, nx) / 2) ** 2
    a[:, ~mask] = 0
    return a, mask


def _assert_bit_exact(block, ref):
    want = np.ascontiguousarray(ref, dtype=np.float32).reshape(len(ref), -1)
    assert block.data.dtype == np.float32 and block.data.shape == want.shape
    assert np.array_equal(block.data.view(np.uint32), want.view(np.uint32))
    assert block.frames.tolist() == list(range(len(ref)))


def test_npy_maps_round_trip_bit_exact_with_metadata(tmp_path, capsys):
    a, mask = _maps(k=9000)                  # several reader blocks and chunks
    a[17] = -0.0                              # signed zeros and subnormals survive too
    a[18, 3, 3] = np.float32(1e-42)
    src = tmp_path / "maps.npy"
    np.save(src, a)
    log = tmp_path / "maps.mcap"
    code, _, err = tt(capsys, "ingest", src, "--rate", "2000", "-o", log, "-q")
    assert code == 0, err
    block, meta, ch = read_frames(log)
    _assert_bit_exact(block, a)
    np.testing.assert_array_equal(block.times_ns, np.arange(9000) * 500_000)
    tt_meta = meta["telemetry_tools"]
    assert float(tt_meta["rate_hz"]) == 2000.0 and tt_meta["units"] == "nm"
    assert tt_meta["source"] == "array" and tt_meta["source_file"] == "maps.npy"
    assert tt_meta["source_sha256"] == hashlib.sha256(src.read_bytes()).hexdigest()
    assert ch.kind == "image" and ch.shape == (10, 12) and ch.count == 9000
    with LogReader(log) as r:
        # no --mask: the pupil is where the maps are ever non-zero
        np.testing.assert_array_equal(r.array_attachment("pupil_mask.npy"), mask)
        # seeking a range through the chunk index returns exactly those frames
        part = r.read("/wfs/phase", 4321, 4421)
    _assert_bit_exact_range(part, a, 4321, 4421)


def _assert_bit_exact_range(block, ref, start, stop):
    assert block.frames.tolist() == list(range(start, stop))
    want = ref[start:stop].reshape(stop - start, -1)
    assert np.array_equal(block.data.view(np.uint32), want.view(np.uint32))


def test_npz_vectors_and_named_member(tmp_path, capsys):
    rng = np.random.default_rng(2)
    slopes = rng.standard_normal((700, 37))            # float64: stored as its float32 cast
    commands = rng.integers(-3000, 3000, (700, 21)).astype(np.int16)
    src = tmp_path / "bench.npz"
    np.savez(src, slopes=slopes, commands=commands)
    log = tmp_path / "v.mcap"
    code, _, err = tt(capsys, "ingest", f"{src}:commands", "--rate", "500", "--units", "DN",
                      "--topic", "/dm/commands", "-o", log, "-q")
    assert code == 0, err
    block, meta, ch = read_frames(log, "/dm/commands")
    _assert_bit_exact(block, commands.astype(np.float32))
    assert ch.kind == "vector" and ch.shape == (21,) and ch.units == "DN"
    assert meta["telemetry_tools"]["units"] == "DN"
    assert meta["telemetry_tools"]["source_dtype"] == "int16"
    one = tmp_path / "one.npz"
    np.savez_compressed(one, slopes=slopes)
    code, _, err = tt(capsys, "ingest", one, "--rate", "500", "-o", tmp_path / "s.mcap", "-q")
    assert code == 0, err
    block, _, ch = read_frames(tmp_path / "s.mcap", "/pol/commands")
    _assert_bit_exact(block, slopes.astype(np.float32))


def test_fits_cube_round_trip_with_rate_and_units_from_the_header(tmp_path, capsys):
    from astropy.io import fits

    a, mask = _maps(k=500, ny=8, nx=8, seed=4)
    src = tmp_path / "cube.fits"
    hdu = fits.PrimaryHDU(a.astype(">f4"))            # FITS is big-endian on disk
    hdu.header["RATE_HZ"] = 1500.0
    hdu.header["BUNIT"] = "um"
    fits.HDUList([hdu, fits.ImageHDU(a[:10] * 2, name="SECOND")]).writeto(src)
    log = tmp_path / "cube.mcap"
    code, _, err = tt(capsys, "ingest", src, "-o", log, "-q")
    assert code == 0, err
    block, meta, ch = read_frames(log)
    # BUNIT um is a length: converted to nm at ingest, and the log says from what
    _assert_bit_exact(block, (a * np.float64(1000.0)).astype(np.float32))
    assert float(meta["telemetry_tools"]["rate_hz"]) == 1500.0 and ch.units == "nm"
    assert meta["telemetry_tools"]["units_converted_from"].startswith("um (")
    assert float(meta["telemetry_tools"]["units_scale_to_nm"]) == 1000.0
    # a named HDU, with the rate given on the command line
    code, _, err = tt(capsys, "ingest", f"{src}:SECOND", "--rate", "10", "-o",
                      tmp_path / "second.mcap", "-q")
    assert code == 0, err
    block, meta, _ = read_frames(tmp_path / "second.mcap")
    _assert_bit_exact(block, a[:10] * 2)
    assert float(meta["telemetry_tools"]["rate_hz"]) == 10.0


def test_hdf5_dataset_with_rate_units_and_mask(tmp_path, capsys):
    import h5py

    a, mask = _maps(k=1200, ny=14, nx=14, seed=6, dtype=np.float64)
    a[:, 0, 0] = 0.0
    own_mask = mask.copy()
    own_mask[7, 7] = False                    # a mask that is not the non-zero pixels
    src = tmp_path / "run.h5"
    with h5py.File(src, "w") as f:
        f.create_dataset("/wfs/opd", data=a, chunks=(100, 14, 14))
        f["/wfs/other"] = np.zeros((3, 2))
    with h5py.File(tmp_path / "pupil.h5", "w") as f:
        f["/pupil"] = own_mask.astype(np.uint8)
    log = tmp_path / "h5.mcap"
    code, _, err = tt(capsys, "ingest", f"{src}:/wfs/opd", "--rate", "1000", "--units", "rad",
                      "--wavelength", "1650", "--mask", f"{tmp_path / 'pupil.h5'}:/pupil", "-o",
                      log, "-q")
    assert code == 0, err
    block, meta, ch = read_frames(log)
    # phase in rad at 1650 nm becomes OPD in nm: x λ / 2π
    _assert_bit_exact(block, (a.astype(np.float32) * np.float64(1650 / (2 * np.pi))).astype(
        np.float32))
    assert ch.units == "nm" and meta["telemetry_tools"]["units"] == "nm"
    assert "rad of phase at 1650 nm" in meta["telemetry_tools"]["units_converted_from"]
    assert float(meta["telemetry_tools"]["wavelength_nm"]) == 1650.0
    assert meta["telemetry_tools"]["source_file"] == "run.h5:/wfs/opd"
    with LogReader(log) as r:
        got = r.array_attachment("pupil_mask.npy")
    assert got.dtype == bool
    np.testing.assert_array_equal(got, own_mask)


@pytest.mark.parametrize("compression, free, refused", [
    ("none", 300_000, True), ("none", 400_000, False), ("zstd", 150_000, True),
    ("zstd", 160_000, False)])
def test_a_log_that_cannot_fit_on_the_disk_is_refused_before_any_work(tmp_path, capsys,
                                                                    monkeypatch, compression,
                                                                    free, refused):
    """300 frames of 16² float32 maps are 307 200 bytes (half that compressed, at best): refused
    in one line with the figures when the disk has less free space; written when it has more.
    (A small log and a reported free space stand in for a huge scenario on a full disk, which
    the code before ran until the disk filled up.)"""
    import shutil

    real = shutil.disk_usage
    monkeypatch.setattr(shutil, "disk_usage",
                        lambda p: real(p)._replace(free=free))
    (tmp_path / "s.toml").write_text(small_toml(frames=300, n_pix=16))
    out = tmp_path / "s.mcap"
    out.write_bytes(SENTINEL)
    code, _, err = tt(capsys, "ingest", tmp_path / "s.toml", "-o", out, "--force", "-q",
                      "--compression", compression)
    if refused:
        assert code == 1
        line = one_error_line(err)
        assert "300 frames × 16² pixels × 4 bytes = 307,200 bytes" in line
        assert f"{free:,} bytes is free" in line
        assert out.read_bytes() == SENTINEL and leftovers(tmp_path) == []
    else:
        assert code == 0, err
        assert read_frames(out)[0].data.shape == (300, 256)


def test_scaled_uint16_fits_cube_is_read_with_its_bscale_bzero(tmp_path, capsys):
    """Standard unsigned 16-bit FITS (int16 on disk, BZERO = 32768) and a BSCALE cube were
    refused with astropy's "Set memmap=False"; they are read as the values they stand for."""
    from astropy.io import fits

    rng = np.random.default_rng(8)
    counts = rng.integers(0, 65536, size=(300, 6, 6), dtype=np.uint16)  # both halves of int16
    src = tmp_path / "camera.fits"
    fits.writeto(src, counts)
    hdr = fits.getheader(src)
    assert hdr["BITPIX"] == 16 and hdr["BZERO"] == 32768  # astropy stores uint16 this way
    log = tmp_path / "camera.mcap"
    code, _, err = tt(capsys, "ingest", src, "--rate", "500", "--units", "counts", "-o", log,
                      "-q")
    assert code == 0, err
    block, meta, ch = read_frames(log)
    _assert_bit_exact(block, counts.astype(np.float32))
    assert meta["telemetry_tools"]["source_dtype"] == "uint16" and ch.units == "counts"
    # BSCALE / BZERO on int16 data: physical = BZERO + BSCALE × stored
    raw = rng.integers(-1000, 1000, size=(40, 5, 5), dtype=np.int16)
    hdu = fits.PrimaryHDU(raw)
    hdu.header["BSCALE"], hdu.header["BZERO"] = 0.25, 10.0
    hdu.writeto(tmp_path / "scaled.fits", output_verify="silentfix")
    code, _, err = tt(capsys, "ingest", tmp_path / "scaled.fits", "--rate", "500", "-o",
                      tmp_path / "scaled.mcap", "-q")
    assert code == 0, err
    block, _, _ = read_frames(tmp_path / "scaled.mcap")
    _assert_bit_exact(block, (raw * 0.25 + 10.0).astype(np.float32))


@pytest.mark.parametrize("stored", ["1000", b"1000", "1000 Hz", np.bytes_(b"1000")])
def test_a_frame_rate_stored_as_text_is_parsed(tmp_path, capsys, stored):
    import h5py

    src = tmp_path / "r.h5"
    with h5py.File(src, "w") as f:
        f["x"] = np.ones((30, 4), np.float32)
        f["x"].attrs["rate_hz"] = stored
    code, _, err = tt(capsys, "ingest", src, "-o", tmp_path / "r.mcap", "-q")
    assert code == 0, err
    block, meta, _ = read_frames(tmp_path / "r.mcap", "/pol/commands")
    assert float(meta["telemetry_tools"]["rate_hz"]) == 1000.0
    np.testing.assert_array_equal(block.times_ns, np.arange(30) * 1_000_000)


def test_units_convert_to_nm_or_label_every_output(tmp_path, capsys):
    """Lengths and phase become nm (the same replay numbers as the nm file); V stays V and the
    replay table, JSON, grid table and info say V instead of nm."""
    a, _ = _maps(k=900, ny=6, nx=6, seed=9)
    a = (a / 1000.0).astype(np.float32)                    # the same OPD in um
    np.save(tmp_path / "um.npy", a)
    np.save(tmp_path / "nm.npy", (a * np.float64(1000.0)).astype(np.float32))
    for name, units in (("um", "um"), ("nm", "nm"), ("v", "V")):
        src = tmp_path / ("nm.npy" if name == "nm" else "um.npy")
        code, _, err = tt(capsys, "ingest", src, "--rate", "1000", "--units", units, "-o",
                          tmp_path / f"{name}.mcap", "-q")
        assert code == 0, err
    b_um, m_um, _ = read_frames(tmp_path / "um.mcap")
    b_nm, _, _ = read_frames(tmp_path / "nm.mcap")
    np.testing.assert_array_equal(b_um.data, b_nm.data)   # converted at ingest, recorded
    assert m_um["telemetry_tools"]["units"] == "nm"
    assert m_um["telemetry_tools"]["units_converted_from"] == "um (um of optical path)"
    code, out, _ = tt(capsys, "info", tmp_path / "um.mcap")
    assert "units nm (converted from um" in out
    code, out, _ = tt(capsys, "info", tmp_path / "v.mcap")
    assert "units V" in out
    replay = ["--l", "300", "--n", "1", "--eval", "200", "--alpha", "1e-6rel", "--rrd", "", "-q"]
    code, out, err = tt(capsys, "replay", tmp_path / "v.mcap", *replay)
    assert code == 0, err
    head = next(ln for ln in out.splitlines() if ln.startswith("controller"))
    assert "median V" in head and "mean V" in head and "p90 V" in head and " nm" not in head
    code, out, err = tt(capsys, "replay", tmp_path / "v.mcap", *replay, "--json")
    assert code == 0, err
    j = json.loads(out)
    assert j["units"] == "V" and j["rms_units"] == "V"
    code, out, err = tt(capsys, "grid", tmp_path / "v.mcap", "--l", "200,300", "--n", "1",
                        "--eval", "200", "--alpha", "1", "-o", tmp_path / "g", "--png", "",
                        "--rrd", "", "-q")
    assert code == 0, err
    assert "median residual RMS (V)" in out and "alpha = 1 V²" in out
    assert " nm" not in out.split("optimum:")[1].splitlines()[0]
    code, out, err = tt(capsys, "anneal", tmp_path / "v.mcap", "--l", "200,300", "--n", "1:2",
                        "--eval", "200", "--alpha", "1", "--steps", "3", "-o", tmp_path / "a",
                        "--png", "", "--rrd", "", "-q")
    assert code == 0, err
    best = next(ln for ln in out.splitlines() if ln.startswith("run seed"))
    assert re.search(r"\d V[ ,]", best) and " nm" not in best, best


def test_a_log_that_records_its_own_units_is_labelled_with_them(tmp_path, capsys):
    """A file (or an AOT log) whose values are in V: no --units, the label follows the file."""
    import h5py

    a, _ = _maps(k=700, ny=6, nx=6, seed=2)
    with h5py.File(tmp_path / "volts.h5", "w") as f:
        f["x"] = a
        f["x"].attrs["units"] = "V"
        f["x"].attrs["rate_hz"] = 1000.0
    code, _, err = tt(capsys, "ingest", tmp_path / "volts.h5", "-o", tmp_path / "v.mcap", "-q")
    assert code == 0, err
    _, meta, ch = read_frames(tmp_path / "v.mcap")
    assert ch.units == "V" and meta["telemetry_tools"]["units"] == "V"
    code, out, err = tt(capsys, "replay", tmp_path / "v.mcap", "--l", "300", "--n", "1",
                        "--eval", "200", "--rrd", "", "-q")
    assert code == 0, err
    assert "median V" in out and "median nm" not in out
    # a file in rad: --wavelength alone states the wavelength of the file's unit
    with h5py.File(tmp_path / "phase.h5", "w") as f:
        f["x"] = a
        f["x"].attrs["units"] = "rad"
        f["x"].attrs["rate_hz"] = 1000.0
    code, _, err = tt(capsys, "ingest", tmp_path / "phase.h5", "--wavelength", "2200", "-o",
                      tmp_path / "p.mcap", "-q")
    assert code == 0, err
    block, meta, ch = read_frames(tmp_path / "p.mcap")
    _assert_bit_exact(block, (a * np.float64(2200 / (2 * np.pi))).astype(np.float32))
    assert ch.units == "nm" and "at 2200 nm" in meta["telemetry_tools"]["units_converted_from"]


@settings(max_examples=12, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
@given(dtype=st.sampled_from(["<f4", ">f4", "<f8", ">f8", "<f2", "<i2", ">i4", "|u1"]),
       k=st.integers(1, 5000), shape=st.sampled_from([(3, 5), (1, 1), (17,), (1,)]),
       seed=st.integers(0, 2**16))
def test_any_dtype_and_shape_round_trips_as_its_float32_cast(tmp_path, capsys, dtype, k, shape,
                                                             seed):
    rng = np.random.default_rng(seed)
    raw = rng.standard_normal((k, *shape)) * 100
    a = (np.abs(raw) if dtype.endswith("u1") else raw).astype(dtype)
    src = tmp_path / "x.npy"
    np.save(src, a)
    log = tmp_path / "x.mcap"
    code, _, err = tt(capsys, "ingest", src, "--rate", "100", "-o", log, "--force", "-q")
    assert code == 0, err
    topic = "/wfs/phase" if len(shape) == 2 else "/pol/commands"
    block, _, ch = read_frames(log, topic)
    assert ch.shape == shape and ch.count == k
    _assert_bit_exact(block, a.astype(np.float32))


# -- a killed ingest ------------------------------------------------------------------------------

def test_sigkill_part_way_leaves_the_previous_log_intact(tmp_path):
    toml = tmp_path / "long.toml"
    toml.write_text(small_toml(frames=400_000, n_pix=48))   # ~ a minute of work, killed early
    out = tmp_path / "telemetry.mcap"
    out.write_bytes(SENTINEL)
    proc = subprocess.Popen([sys.executable, "-m", "telemetry_tools", "ingest", str(toml), "-o",
                             str(out), "--force", "-q"], cwd=tmp_path, env=ENV,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 60
        grown = False
        while time.monotonic() < deadline and proc.poll() is None:
            parts = [p for p in tmp_path.iterdir() if p.name.endswith(".part")]
            if parts and parts[0].stat().st_size > 4_000_000:     # chunks are being written
                grown = True
                break
            time.sleep(0.005)
        assert grown, "the ingest did not start writing"
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == -signal.SIGKILL
    assert out.read_bytes() == SENTINEL           # the previous file under the final name
    names = {p.name for p in tmp_path.iterdir()}
    # nothing else appeared under a real name: only the hidden temporary file a SIGKILL leaves
    assert {n for n in names if not n.startswith(".")} == {"long.toml", "telemetry.mcap"}
    # the same with no previous file: nothing appears under the final name at all
    out.unlink()
    proc = subprocess.Popen([sys.executable, "-m", "telemetry_tools", "ingest", str(toml), "-o",
                             str(out), "-q"], cwd=tmp_path, env=ENV,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    time.sleep(1.0)
    proc.kill()
    proc.wait(timeout=10)
    assert proc.returncode == -signal.SIGKILL
    assert not out.exists()


# -- simulated frames through the command ---------------------------------------------------------

def test_same_seed_same_bytes_different_seed_different_screens(tmp_path, capsys):
    for name, seed in (("a", 7), ("b", 7), ("c", 8)):
        d = tmp_path / name
        d.mkdir()
        (d / "s.toml").write_text(small_toml(frames=1500, seed=seed, n_pix=20))
        code, _, err = tt(capsys, "ingest", d / "s.toml", "-o", d / "s.mcap", "-q")
        assert code == 0, err
    a, b, c = (read_frames(tmp_path / n / "s.mcap")[0].data for n in "abc")
    assert a.tobytes() == b.tobytes()
    # the whole file is reproducible, not only the frames
    assert (tmp_path / "a" / "s.mcap").read_bytes() == (tmp_path / "b" / "s.mcap").read_bytes()
    assert not np.allclose(a, c)
    mask = pupil.circular_mask(20).ravel()
    assert abs(np.corrcoef(a[:, mask].ravel(), c[:, mask].ravel())[0, 1]) < 0.5


def test_simulated_log_is_masked_ptt_free_and_records_the_scenario(tmp_path, capsys):
    toml = tmp_path / "two.toml"
    text = small_toml(frames=3000, n_pix=24, extra="obstruction = 0.2\nr0 = 0.12",
                      layer="weight = 0.7\nspeed = 11.0\n\n[[layers]]\nweight = 0.3\n"
                            "speed = 20.0\ndirection = 50.0\nL0 = 30.0\naltitude = 5000.0\n")
    toml.write_text(text)
    log = tmp_path / "two.mcap"
    code, _, err = tt(capsys, "ingest", toml, "-o", log, "-q")
    assert code == 0, err
    block, meta, ch = read_frames(log)
    mask = pupil.circular_mask(24, 0.2)
    x = block.data.reshape(-1, 24, 24)
    assert ch.shape == (24, 24) and ch.units == "nm" and block.data.dtype == np.float32
    assert np.all(x[:, ~mask] == 0)
    v = x[:, mask].astype(np.float64)
    rms = np.sqrt(np.mean(v ** 2, axis=1))
    coef = v @ pupil.mode_basis(mask) / np.sqrt(mask.sum())      # mode amplitude, nm RMS
    assert np.abs(coef).max(axis=1).max() < 1e-6 * rms.min()
    # the amplitude of r0 = 12 cm on 10 m after PTT removal: Noll's 0.134 (D/r0)^(5/3) rad^2
    # (less for the L0 = 30 m layer; 3 s of 11 m/s wind is a few independent pupils)
    noll = np.sqrt(0.134 * (10.0 / 0.12) ** (5 / 3)) * 500 / (2 * np.pi)
    assert 0.3 * noll < np.sqrt(np.mean(rms ** 2)) < 1.5 * noll
    np.testing.assert_array_equal(block.times_ns, np.arange(3000) * 1_000_000)
    m = meta["telemetry_tools"]
    assert m["scenario_toml"] == text and m["seed"] == "3" and m["lag_frames"] == "2"
    assert float(m["diameter_m"]) == 10.0 and m["n_pix"] == "24"
    assert float(m["obstruction"]) == 0.2 and float(m["wavelength_nm"]) == 500.0
    assert m["source_sha256"] == hashlib.sha256(text.encode()).hexdigest()
    assert m["schema_version"] and m["created_by"].startswith("telemetry_tools")
    with LogReader(log) as r:
        np.testing.assert_array_equal(r.array_attachment("pupil_mask.npy"), mask)


def test_default_ingest_builds_the_shipped_scenario(tmp_path):
    p = tt_process("ingest", "--json", "-q", cwd=tmp_path, timeout=120)
    assert p.returncode == 0, p.stderr
    d = json.loads(p.stdout)
    assert d["frames"] == {"/wfs/phase": 70_000} and p.stderr == ""
    with LogReader(tmp_path / "telemetry.mcap") as r:
        m = r.metadata["telemetry_tools"]
        ch = r.channels["/wfs/phase"]
        first = r.read("/wfs/phase", 0, 10)
        rate = r.rate_hz
    assert ch.shape == (24, 24) and ch.count == 70_000 and rate == 1000.0
    assert m["lag_frames"] == "2" and m["source_file"] == "default.toml"
    assert float(m["r0_m"]) == pytest.approx(0.1)          # D / r0 = 100
    # the same frames as the library's simulator, frame for frame
    from telemetry_tools.scenarios.frozen_flow import default_scenario_path
    from telemetry_tools.sim.frozen_flow import simulate

    sc = load_scenario(default_scenario_path())
    ref = next(simulate(sc.replace(frames=10)))
    assert np.array_equal(first.data, ref.reshape(10, -1))


PAPER = {  # file: (r0 m, wind m/s), all 48 px, 10 m, 1 kHz, lag 2
    "paper_r0-10cm_v11.toml": (0.10, 11.0), "paper_r0-15cm_v11.toml": (0.15, 11.0),
    "paper_r0-20cm_v11.toml": (0.20, 11.0), "paper_r0-15cm_v7.toml": (0.15, 7.0),
    "paper_r0-15cm_v14.toml": (0.15, 14.0),
}


def test_shipped_scenarios_say_what_the_paper_and_the_bench_use():
    files = {p.name for p in SAMPLE_DATA.glob("paper_*.toml")}
    assert files == set(PAPER)    # five files: r0 = 15 cm at 11 m/s is in both of the paper's sets
    seeds = set()
    for name, (r0, v) in PAPER.items():
        sc = load_scenario(SAMPLE_DATA / name)
        assert (sc.n_pix, sc.diameter, sc.rate, sc.lag) == (48, 10.0, 1000.0, 2)
        assert len(sc.layers) == 1 and sc.layers[0].speed == v
        assert sc.r0_total == pytest.approx(r0) and np.isinf(sc.layers[0].L0)
        assert sc.remove_modes == ("piston", "tip", "tilt") and sc.obstruction == 0.0
        assert sc.frames >= 70_000
        seeds.add(sc.seed)
    assert len(seeds) == len(PAPER)
    d = load_scenario(SAMPLE_DATA / "default.toml")
    assert d.diameter / d.r0_total == pytest.approx(100)
    assert (d.n_pix, d.rate, d.lag, d.frames, len(d.layers), d.layers[0].speed) == \
        (24, 1000.0, 2, 70_000, 1, 10.0)


def test_a_paper_scenario_ingests_at_48_px(tmp_path, capsys):
    text = (SAMPLE_DATA / "paper_r0-15cm_v11.toml").read_text().replace("frames = 70100",
                                                                        "frames = 3000")
    assert "frames = 3000" in text
    toml = tmp_path / "p.toml"
    toml.write_text(text)
    code, _, err = tt(capsys, "ingest", toml, "-o", tmp_path / "p.mcap", "-q")
    assert code == 0, err
    block, meta, ch = read_frames(tmp_path / "p.mcap")
    mask = pupil.circular_mask(48)
    assert ch.shape == (48, 48) and mask.sum() == 1804
    v = block.data[:, mask.ravel()].astype(np.float64)
    # frozen flow at 11 m/s, 1 kHz, 0.208 m pixels: a frame is nearly the one before it
    step = np.sqrt(np.mean((v[1:] - v[:-1]) ** 2))
    assert step < 0.05 * np.sqrt(np.mean(v ** 2))     # measured 0.013


# -- standard tools read the log ------------------------------------------------------------------

def _rerun_cli() -> str:
    exe = Path(sys.executable).parent / "rerun"
    found = str(exe) if exe.exists() else shutil.which("rerun")
    assert found, "the rerun CLI (installed by rerun-sdk) is missing"
    return found


def test_rerun_mcap_convert_turns_phase_maps_into_f32_images(tmp_path, capsys):
    toml = tmp_path / "s.toml"
    toml.write_text(small_toml(frames=40, n_pix=16))
    log = tmp_path / "s.mcap"
    assert tt(capsys, "ingest", toml, "-o", log, "-q")[0] == 0
    rrd = tmp_path / "s.rrd"
    rerun = _rerun_cli()
    p = subprocess.run([rerun, "mcap", "convert", str(log), "-o", str(rrd)], capture_output=True,
                       text=True, env=ENV, timeout=120)
    assert p.returncode == 0, p.stderr
    assert rrd.stat().st_size > 40 * 16 * 16 * 4
    p = subprocess.run([rerun, "rrd", "verify", str(rrd)], capture_output=True, text=True,
                       env=ENV, timeout=120)
    assert p.returncode == 0, p.stderr
    import rerun as rr
    from rerun.chunk import RrdReader

    buffers, formats = [], []
    for c in RrdReader(rrd).stream().to_chunks():
        if c.entity_path == "/wfs/phase" and "Image:buffer" in c.to_record_batch().schema.names:
            rb = c.to_record_batch()
            buffers += [row[0] for row in rb.column("Image:buffer").to_pylist()]
            formats += [row[0] for row in rb.column("Image:format").to_pylist()]
    assert len(buffers) == 40
    assert all(f["width"] == 16 and f["height"] == 16 for f in formats)
    assert all(f["channel_datatype"] == rr.ChannelDatatype.F32.value for f in formats)
    frames = read_frames(log)[0].data
    got = np.array([np.frombuffer(bytes(b), "<f4") for b in buffers])
    assert np.array_equal(got, frames)            # the same numbers, in frame order


# -- the built package ----------------------------------------------------------------------------

def test_built_package_holds_every_module_the_schemas_and_the_scenarios(tmp_path):
    """Build the package as a wheel would (setuptools build_py from a copy of the sources) and
    run ``tt ingest`` + ``tt info`` from the build alone: every subpackage, the schema texts and
    the scenario files must be inside it (an editable install would hide a missing one)."""
    pytest.importorskip("setuptools")
    repo = Path(__file__).resolve().parents[1]
    src = tmp_path / "src"
    src.mkdir()
    for name in ("telemetry_tools", "schemas", "sample_data"):
        shutil.copytree(repo / name, src / name,
                        ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
    for name in ("pyproject.toml", "README.md"):
        shutil.copy(repo / name, src / name)
    lib = tmp_path / "lib"
    p = subprocess.run([sys.executable, "-c", "from setuptools import setup; setup()", "-q",
                        "build_py", "--build-lib", str(lib)], cwd=src, capture_output=True,
                       text=True, env=ENV, timeout=300)
    assert p.returncode == 0, p.stderr
    built = {q.relative_to(lib).as_posix() for q in lib.rglob("*") if q.is_file()}
    wanted = {q.relative_to(repo).as_posix() for q in (repo / "telemetry_tools").rglob("*.py")}
    assert wanted <= built, sorted(wanted - built)
    for q in (repo / "schemas").iterdir():
        if q.suffix in (".proto", ".json"):
            assert f"telemetry_tools/schemas/{q.name}" in built
    for q in SAMPLE_DATA.glob("*.toml"):
        assert f"telemetry_tools/sample_data/{q.name}" in built
    toml = tmp_path / "s.toml"
    toml.write_text(small_toml(frames=30, n_pix=8))
    code = ("import sys; sys.path.insert(0, sys.argv[1]);"
            "import telemetry_tools, telemetry_tools.log.schemas as s;"
            "assert telemetry_tools.__file__.startswith(sys.argv[1]), telemetry_tools.__file__;"
            "assert str(s._schema_dir()).startswith(sys.argv[1]), s._schema_dir();"
            "from telemetry_tools.cli import main;"
            "sys.exit(main(['ingest', sys.argv[2], '-o', sys.argv[3], '-q']) or "
            "main(['info', sys.argv[3], '--json', '-q']))")
    work = tmp_path / "work"
    work.mkdir()
    p = subprocess.run([sys.executable, "-c", code, str(lib), str(toml), str(work / "s.mcap")],
                       cwd=work, capture_output=True, text=True, env=ENV, timeout=120)
    assert p.returncode == 0, p.stderr
    info = json.loads(p.stdout.strip().splitlines()[-1])
    assert info["frames"] == 30 and info["verified"] is True
