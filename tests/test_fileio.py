"""Output files: refused without force, renamed into place only when complete, umask modes."""

from __future__ import annotations

import os
import stat

import pytest

from telemetry_tools.errors import TTError
from telemetry_tools.fileio import atomic_output, atomic_path


@pytest.mark.parametrize("umask", [0o022, 0o077, 0o002])
def test_outputs_get_the_mode_the_umask_gives(tmp_path, umask):
    old = os.umask(umask)
    try:
        with atomic_output(tmp_path / "a.bin") as fh:
            fh.write(b"x")
        with atomic_path(tmp_path / "b.csv") as p:
            p.write_text("y")
    finally:
        os.umask(old)
    for name in ("a.bin", "b.csv"):
        assert stat.S_IMODE((tmp_path / name).stat().st_mode) == 0o666 & ~umask


@pytest.mark.parametrize("opener", [atomic_output, atomic_path])
def test_existing_output_is_refused_and_a_failed_write_keeps_it(tmp_path, opener):
    target = tmp_path / "out"
    target.write_bytes(b"old")
    with pytest.raises(TTError, match="already exists; pass --force"):
        with opener(target):
            pass
    with pytest.raises(RuntimeError):
        with opener(target, force=True) as out:
            if isinstance(out, os.PathLike):
                out.write_bytes(b"new, half written")
            else:
                out.write(b"new, half written")
            raise RuntimeError("killed half-way")
    assert target.read_bytes() == b"old"
    assert [p.name for p in tmp_path.iterdir()] == ["out"]  # no temporary left behind


def test_missing_folder_and_directory_target(tmp_path):
    with pytest.raises(TTError, match="does not exist"):
        with atomic_output(tmp_path / "nope" / "x.mcap"):
            pass
    with pytest.raises(TTError, match="is a directory"):
        with atomic_output(tmp_path, force=True):
            pass


# -- no output is an input ----------------------------------------------------------------------

def _links(tmp_path, target):
    """The same file under three names: itself, a symbolic link and a hard link."""
    sym = tmp_path / f"sym_{target.name}"
    hard = tmp_path / f"hard_{target.name}"
    sym.symlink_to(target.name)
    os.link(target, hard)
    return [target, sym, hard]


@pytest.mark.parametrize("force", [False, True])
def test_an_output_that_is_an_input_is_refused_links_included(tmp_path, force):
    from telemetry_tools.fileio import check_output, protect_inputs

    src = tmp_path / "in.mcap"
    src.write_bytes(b"input")
    for name in _links(tmp_path, src):
        with pytest.raises(TTError, match="is the input"):
            check_output(name, force, inputs=[src])
        with pytest.raises(TTError, match="is the input"), protect_inputs([src]):
            with atomic_output(name, force):
                pass
    assert src.read_bytes() == b"input" and not [p for p in os.listdir(tmp_path) if "part" in p]
    check_output(tmp_path / "other.mcap", force, inputs=[src, tmp_path / "missing"])


# -- publishing without replacing -----------------------------------------------------------------

@pytest.mark.parametrize("opener", [atomic_output, atomic_path])
def test_a_file_that_appears_while_writing_is_not_replaced(tmp_path, opener):
    """The check at the start passes; another writer creates the file before the rename."""
    target = tmp_path / "out"
    with pytest.raises(TTError, match="appeared while this run was writing it"):
        with opener(target) as out:
            (out.write_bytes if isinstance(out, os.PathLike) else out.write)(b"ours")
            target.write_bytes(b"theirs")
    assert target.read_bytes() == b"theirs"
    assert [p.name for p in tmp_path.iterdir()] == ["out"]
    with opener(target, force=True) as out:  # --force replaces it
        (out.write_bytes if isinstance(out, os.PathLike) else out.write)(b"ours")
    assert target.read_bytes() == b"ours"


@pytest.mark.parametrize("method", ["rename_noreplace_renameat2", "rename_noreplace_link",
                                    "rename_noreplace_exclusive"])
def test_each_way_of_publishing_refuses_an_existing_file(tmp_path, method):
    """Each fallback on its own, on real files: moves onto a free name, refuses a taken one."""
    from telemetry_tools import fileio

    fn = getattr(fileio, method)
    src, dst = tmp_path / "src", tmp_path / "dst"
    src.write_bytes(b"new")
    if not fn(src, dst):
        pytest.skip(f"{method} is not available here")
    assert dst.read_bytes() == b"new" and not src.exists()
    src.write_bytes(b"newer")
    with pytest.raises(FileExistsError):
        fn(src, dst)
    assert dst.read_bytes() == b"new" and src.read_bytes() == b"newer"


# -- output sets ----------------------------------------------------------------------------------

def test_an_output_set_publishes_all_or_none(tmp_path):
    from telemetry_tools.fileio import output_set

    a, b, c = (tmp_path / n for n in ("a.csv", "b.png", "c.rrd"))
    with pytest.raises(RuntimeError), output_set():
        with atomic_output(a) as fh:
            fh.write(b"a")
        with atomic_path(b) as p:
            p.write_bytes(b"b")
        assert not a.exists() and not b.exists()   # staged, not yet published
        raise RuntimeError("the third output failed")
    assert sorted(os.listdir(tmp_path)) == []
    # a name taken while the set was being written: the ones already published go again
    with pytest.raises(TTError, match="appeared while"), output_set():
        for q in (a, b, c):
            with atomic_output(q) as fh:
                fh.write(b"ours")
        c.write_bytes(b"theirs")
    assert sorted(os.listdir(tmp_path)) == ["c.rrd"] and c.read_bytes() == b"theirs"
    # with --force, a failure half-way through the publication restores the replaced files
    a.write_bytes(b"old a")
    with pytest.raises(TTError, match="cannot write"), output_set():
        for q in (a, b):
            with atomic_output(q, force=True) as fh:
                fh.write(b"new")
        b.mkdir()                      # the rename onto b now fails
        (b / "x").write_bytes(b"")
    assert a.read_bytes() == b"old a" and sorted(os.listdir(tmp_path)) == ["a.csv", "b.png",
                                                                           "c.rrd"]
    (b / "x").unlink()
    b.rmdir()
    with output_set():
        for q in (a, b):
            with atomic_output(q, force=True) as fh:
                fh.write(b"new")
    assert a.read_bytes() == b.read_bytes() == b"new"
    assert sorted(os.listdir(tmp_path)) == ["a.csv", "b.png", "c.rrd"]


# -- output folders -------------------------------------------------------------------------------

def test_parent_that_is_a_file(tmp_path):
    (tmp_path / "somefile").write_bytes(b"x")
    for name in ("somefile/x.mcap", "somefile/deeper/x.mcap"):
        with pytest.raises(TTError, match="somefile is a file, not a folder"):
            with atomic_output(tmp_path / name):
                pass


# -- signals --------------------------------------------------------------------------------------

def test_sigterm_raises_terminated_and_waits_out_a_deferred_block():
    import signal

    from telemetry_tools.fileio import Terminated, deferred_signals, signals_as_exceptions

    before = signal.getsignal(signal.SIGTERM)
    steps = []
    with signals_as_exceptions():
        with pytest.raises(Terminated):
            os.kill(os.getpid(), signal.SIGTERM)
            for _ in range(1000):  # the handler runs at the next bytecode boundary
                pass
        with pytest.raises(KeyboardInterrupt):
            with deferred_signals():
                os.kill(os.getpid(), signal.SIGINT)
                for _ in range(1000):
                    pass
                steps.append("the block ran to its end")
    assert steps == ["the block ran to its end"]
    assert signal.getsignal(signal.SIGTERM) is before


def test_a_second_signal_while_the_interruption_is_reported(tmp_path, monkeypatch):
    """Ctrl-C, then another while ``tt`` prints its one-line message: the second must not escape
    ``main`` as a KeyboardInterrupt (the program would die of SIGINT after the message, exit -2
    instead of 130, as a loaded CI run of test_faults once did). Deterministic: the first signal
    is sent from inside the run, the second by the write of the message itself."""
    import io
    import signal

    from telemetry_tools import cli

    def interrupted(args):  # the run: Ctrl-C lands in it
        os.kill(os.getpid(), signal.SIGINT)
        for _ in range(1000):  # the handler runs at the next bytecode boundary
            pass
        return ()

    class Stderr(io.StringIO):
        def write(self, text):
            n = super().write(text)
            if not getattr(self, "sent", False):
                self.sent = True
                os.kill(os.getpid(), signal.SIGINT)  # the second Ctrl-C, mid-message
                for _ in range(1000):
                    pass
            return n

    err = Stderr()
    monkeypatch.setattr(cli, "input_paths", interrupted)
    monkeypatch.setattr("sys.stderr", err)
    before = signal.getsignal(signal.SIGINT)
    try:
        code = cli.main(["info", str(tmp_path / "x.mcap")])
    except KeyboardInterrupt:
        pytest.fail("the second SIGINT escaped main() after the message: " + err.getvalue())
    assert code == 130
    assert err.getvalue().splitlines() == ["tt info: interrupted; no partial output was kept"]
    assert signal.getsignal(signal.SIGINT) is before
    # and the next command in this process handles signals as before (nothing left held)
    from telemetry_tools.fileio import signals_as_exceptions

    with signals_as_exceptions(), pytest.raises(KeyboardInterrupt):
        os.kill(os.getpid(), signal.SIGINT)
        for _ in range(1000):
            pass


# -- the same rules through every command ---------------------------------------------------------

@pytest.fixture(scope="module")
def inputs(tmp_path_factory):
    """Valid inputs for every command (so that on the code before the fix each run would go
    through and overwrite): a small phase log, a closed-loop log, array files, a mask, a grid
    table, some also under a symbolic and a hard link."""
    import h5py
    import numpy as np

    from telemetry_tools.cli import main
    from telemetry_tools.log.writer import write_log

    d = tmp_path_factory.mktemp("inputs")
    (d / "s.toml").write_text('name = "s"\nn_pix = 8\nframes = 300\nseed = 1\nlag = 2\n'
                              "[[layers]]\nr0 = 0.1\nspeed = 10.0\n")
    assert main(["ingest", str(d / "s.toml"), "-o", str(d / "L.mcap"), "-q"]) == 0
    assert main(["grid", str(d / "L.mcap"), "--l", "100:150:2", "--n", "1:2", "-o",
                 str(d / "t"), "--png", "", "--rrd", "", "-q"]) == 0
    (d / "t.parquet").unlink()
    rng = np.random.default_rng(0)
    fr = np.arange(50, dtype=np.int64)
    with write_log(d / "CL.mcap") as w:  # closed-loop streams, for tt export
        w.add_metadata("telemetry_tools", {"schema_version": "1", "rate_hz": "1000",
                                           "units": "nm", "lag_frames": "2", "loop": "closed",
                                           "source": "test"})
        w.add_vector_channel("/wfs/slopes", 8)
        w.add_vector_channel("/dm/commands", 4)
        w.write("/wfs/slopes", fr, fr * 1_000_000, rng.normal(size=(50, 8)).astype(np.float32))
        w.write("/dm/commands", fr, fr * 1_000_000, rng.normal(size=(50, 4)).astype(np.float32))
    frames = rng.normal(size=(50, 4, 4)).astype(np.float32)
    np.save(d / "g.npy", frames)
    np.save(d / "m.npy", np.ones((4, 4), bool))
    with h5py.File(d / "g.h5", "w") as f:
        f["x"] = frames
    for name in ("L.mcap", "g.npy", "CL.mcap"):
        (d / f"sym_{name}").symlink_to(name)
        os.link(d / name, d / f"hard_{name}")
    (d / "pre.csv").symlink_to("L.mcap")
    return d


def _digest(folder):
    import hashlib

    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.iterdir()) if p.is_file()}


GRID = "--l 100:150:2 --n 1:2"


@pytest.mark.parametrize("args", [
    "ingest g.npy --rate 1000 -o g.npy --force",
    "ingest g.npy --rate 1000 -o sym_g.npy --force",
    "ingest sym_g.npy --rate 1000 -o hard_g.npy --force",
    "ingest g.h5:/x --rate 1000 -o g.h5 --force",
    "ingest g.npy --rate 1000 --mask m.npy -o m.npy --force",
    "ingest s.toml -o s.toml --force",
    "replay L.mcap --l 150 --n 2 --rrd L.mcap --force",
    "replay L.mcap --l 150 --n 2 --rrd sym_L.mcap --force",
    "replay L.mcap --l 150 --n 2 --rrd hard_L.mcap --force",
    f"grid L.mcap {GRID} --png L.mcap --force",
    f"grid L.mcap {GRID} --rrd hard_L.mcap --force",
    f"grid L.mcap {GRID} -o pre --force",
    f"anneal L.mcap {GRID} --steps 3 --rrd L.mcap --force",
    "anneal --grid t.csv --steps 3 --png t.csv --force",
    "recover L.mcap -o hard_L.mcap --force",
    "export CL.mcap -o sym_CL.mcap --force",
])
def test_no_command_writes_onto_its_input(inputs, args, capsys, monkeypatch):
    """``--force`` replaces outputs, never an input: the same name, a symbolic or a hard link."""
    from telemetry_tools.cli import main

    monkeypatch.chdir(inputs)
    before = _digest(inputs)
    code = main([*args.split(), "-q"])
    err = capsys.readouterr().err
    cmd = args.split()[0]
    assert code == 1, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"tt {cmd}: error: output "), err
    assert "is the input" in lines[0] and "--force never replaces an input" in lines[0]
    assert _digest(inputs) == before
    assert not [p for p in os.listdir(inputs) if ".part" in p]


@pytest.mark.parametrize("args", [
    "ingest s.toml -o t.csv/x.mcap",
    f"grid L.mcap {GRID} -o t.csv/g",
    "replay L.mcap --l 150 --n 2 --rrd t.csv/x.rrd",
    "recover L.mcap -o t.csv/x.mcap",
])
def test_an_output_under_a_file_is_one_line(inputs, args, capsys, monkeypatch):
    from telemetry_tools.cli import main

    monkeypatch.chdir(inputs)
    code = main([*args.split(), "-q"])
    err = capsys.readouterr().err
    assert code == 1 and err.count("\n") == 1, err
    assert "t.csv is a file, not a folder" in err and "Traceback" not in err


def test_a_signal_surfacing_outside_the_report_does_not_escape_main(monkeypatch, capsys):
    """A KeyboardInterrupt that surfaces in ``main`` itself, after the command returned its code
    (while the handlers are taken down) or before ``_main`` could report: ``main`` returns a
    code, never raises (escaping, Python would die of SIGINT: exit -2 after tt's one line, as a
    CI run of test_faults did twice)."""
    from telemetry_tools import cli, fileio

    def late(code):
        raise KeyboardInterrupt  # the signal's handler ran here

    monkeypatch.setattr(cli, "_main", lambda argv: 0)
    monkeypatch.setattr(fileio, "command_finished", late)
    assert cli.main(["info"]) == 0  # the command had finished: its own code
    assert capsys.readouterr().err == ""

    def early(argv):
        raise fileio.Terminated("terminated (SIGTERM)")  # before _main's own try

    monkeypatch.setattr(cli, "_main", early)
    assert cli.main(["info"]) == 143
    assert capsys.readouterr().err.splitlines() == [
        "tt ?: terminated (SIGTERM); no partial output was kept"]
