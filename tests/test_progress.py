"""Progress: the core reports to an optional callback; the command line draws a tqdm bar on a
terminal only (or when forced), never with --quiet."""

from __future__ import annotations

import io
from pathlib import Path

import pytest

from telemetry_tools.cli import main
from telemetry_tools.progress import Bar, Progress, track


class Terminal(io.StringIO):
    def isatty(self) -> bool:
        return True


class Recorder:
    """A Reporter that remembers what it was told."""

    def __init__(self) -> None:
        self.starts: list[tuple[int, str, str]] = []
        self.updates: list[int] = []
        self.closed = 0

    def start(self, total: int, label: str, unit: str) -> None:
        self.starts.append((total, label, unit))

    def update(self, k: int) -> None:
        self.updates.append(k)

    def close(self) -> None:
        self.closed += 1


def _run(bar: Bar, total: int = 10) -> None:
    with track(bar, total, "work", "frames") as step:
        for _ in range(total):
            step.update(1)


def test_bar_draws_on_a_terminal_only_unless_forced_and_never_when_quiet(monkeypatch):
    monkeypatch.delenv("TT_PROGRESS", raising=False)
    pipe, tty = io.StringIO(), Terminal()
    _run(Bar(stream=pipe))
    _run(Bar(stream=tty))
    assert pipe.getvalue() == ""
    assert "work" in tty.getvalue() and "10/10" in tty.getvalue()
    forced = io.StringIO()
    _run(Bar(stream=forced, force=True))
    assert "10/10" in forced.getvalue()
    for stream in (io.StringIO(), Terminal()):
        _run(Bar(stream=stream, quiet=True, force=True))
        assert stream.getvalue() == ""
    monkeypatch.setenv("TT_PROGRESS", "1")
    env = io.StringIO()
    _run(Bar(stream=env))
    assert "10/10" in env.getvalue()
    monkeypatch.setenv("TT_PROGRESS", "0")
    never = Terminal()
    _run(Bar(stream=never))
    with Progress(5, "cli work", stream=never) as p:
        p.update(5)
    assert never.getvalue() == ""


def _small(tmp_path: Path) -> Path:
    toml = tmp_path / "s.toml"
    toml.write_text('name = "s"\nn_pix = 12\nframes = 400\nseed = 1\n[[layers]]\nr0 = 0.1\n')
    return toml


def test_cli_draws_nothing_when_stderr_is_not_a_terminal_and_with_quiet(tmp_path, capsys,
                                                                       monkeypatch):
    monkeypatch.delenv("TT_PROGRESS", raising=False)
    monkeypatch.chdir(tmp_path)  # replay writes replay.rrd here
    toml = _small(tmp_path)
    assert main(["ingest", str(toml), "-o", str(tmp_path / "a.mcap")]) == 0
    assert main(["replay", str(tmp_path / "a.mcap"), "--l", "200", "--n", "2"]) == 0
    cap = capsys.readouterr()
    assert cap.err == "" and "wrote" in cap.out        # captured stderr is not a terminal
    monkeypatch.setenv("TT_PROGRESS", "1")             # forced, but --quiet wins
    assert main(["replay", str(tmp_path / "a.mcap"), "--l", "200", "--n", "2", "-q", "--force"]) == 0
    assert capsys.readouterr().err == ""
    assert main(["replay", str(tmp_path / "a.mcap"), "--l", "200", "--n", "2", "--force"]) == 0
    err = capsys.readouterr().err
    assert "read /wfs/phase" in err and "400/400" in err and "train EOF" in err


def test_a_callback_passed_to_core_functions_receives_the_total_work(tmp_path, capsys):
    from telemetry_tools.importers.bench import ingest_bench
    from telemetry_tools.log.reader import LogReader
    from telemetry_tools.log.writer import LogWriter
    from telemetry_tools.playback.engine import replay
    from telemetry_tools.playback.telemetry import load

    toml = _small(tmp_path)
    assert main(["ingest", str(toml), "-o", str(tmp_path / "a.mcap"), "-q"]) == 0
    calls: list[int] = []
    rec = Recorder()
    with LogReader(tmp_path / "a.mcap") as r:
        tel = load(r, progress=calls.append)
        assert sum(calls) == 400 and all(k > 0 for k in calls)
        load(r, progress=rec)
    assert rec.starts == [(400, "read /wfs/phase", "frames")] and sum(rec.updates) == 400
    assert rec.closed == 1
    train = Recorder()
    replay(tel, l=200, n=2, progress=train)
    # the frames the EOF trains on: l predictions, each from n frames lag 2 before (200 + 2 + 1)
    assert train.starts == [(203, "train EOF", "frames")] and sum(train.updates) == 203

    frames: list[int] = []
    with open(tmp_path / "b.mcap", "wb") as fh, LogWriter(fh) as w:
        ingest_bench('type = "bench"\nframes = 700\n[dm]\nactuators = 8\nn_pix = 16\n'
                     '[wfs]\nsubapertures = 6\n[record]\nblock = 256\n', w,
                     progress=frames.append, estimate_frames=300)
    assert sum(frames) == 700 and frames == [256, 256, 188]
    with pytest.raises(TypeError, match="progress must be"):
        with track(3, 10):  # type: ignore[arg-type]
            pass
