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
