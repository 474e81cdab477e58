"""Reading only what is used: a replay of a window reads the chunks of its frames, and its
numbers are bit-equal to those of a replay of the fully read log."""

from __future__ import annotations

import numpy as np
import pytest
from test_replay import frozen_field

import telemetry_tools as tt
from telemetry_tools.log.reader import LogReader
from telemetry_tools.log.writer import write_log
from telemetry_tools.playback.telemetry import load

T, SIDE = 7000, 8
DROPPED = (500, 10)  # frames 500-509 are missing: positions and frame numbers differ after them


@pytest.fixture(scope="module")
def window_log(tmp_path_factory):
    path = tmp_path_factory.mktemp("range") / "long.mcap"
    X = frozen_field(T + DROPPED[1], side=SIDE, seed=3).reshape(-1, SIDE, SIDE)
    fr = np.arange(T + DROPPED[1], dtype=np.int64)
    keep = (fr < DROPPED[0]) | (fr >= DROPPED[0] + DROPPED[1])
    yy, xx = np.mgrid[:SIDE, :SIDE] - (SIDE - 1) / 2
    mask = np.hypot(yy, xx) <= SIDE / 2
    # small chunks (64 kB, ~250 frames each), so a prefix can be a small part of the file
    with write_log(path, chunk_size=1 << 16) as w:
        w.add_metadata("telemetry_tools", {"rate_hz": "1000", "units": "nm", "lag_frames": "2"})
        w.add_array_attachment("pupil_mask.npy", mask)
        w.add_image_channel("/wfs/phase", SIDE, SIDE, units="nm")
        w.write("/wfs/phase", fr[keep], fr[keep] * 10**6, X[keep] * mask)
    return path


def test_load_of_a_prefix_reads_only_its_chunks(window_log):
    stop = 1304
    with LogReader(window_log) as r:
        tel = load(r, stop=stop)
        part = r.bytes_read
    with LogReader(window_log) as r:
        full = load(r)
        everything = r.bytes_read
    assert len(tel.X) == stop and len(full.X) == T
    assert np.array_equal(tel.X, full.X[:stop]) and np.array_equal(tel.frames, full.frames[:stop])
    assert tel.frames[-1] == stop - 1 + DROPPED[1]  # positions, not frame numbers
    size = window_log.stat().st_size
    assert everything >= 0.99 * size
    # 1304 of 7000 frames is 19 %; the chunk holding the last one adds < 1 %
    assert part <= 0.21 * size, (part, size)


def test_replay_of_a_window_reads_its_prefix_and_equals_the_full_read(window_log):
    kw = dict(l=1000, n=3, eval_frames=300, focal=False, rrd=None)
    part = tt.replay(window_log, **kw)
    full = tt.replay(tt.load(window_log), **kw)
    # the leading frames up to the last evaluated target: start + l + eval + lag
    assert len(part.frames) == 2 + 1000 + 300 + 2
    assert len(full.frames) == T
    for name, c in full.controllers.items():
        assert np.array_equal(part.controllers[name].rms_nm, c.rms_nm), name
        assert part.controllers[name].summary == c.summary
    assert part.eof_info == full.eof_info
    a, b = part.to_dict(), full.to_dict()
    for d in (a, b):
        d.pop("timings_s")
    assert a == b


def test_a_window_that_does_not_fit_is_the_same_one_line_error(window_log):
    with pytest.raises(tt.TTError) as exc:
        tt.replay(window_log, l=6900, n=3, eval_frames=300, focal=False, rrd=None)
    with pytest.raises(tt.TTError) as ref:
        tt.replay(tt.load(window_log), l=6900, n=3, eval_frames=300, focal=False, rrd=None)
    assert str(exc.value) == str(ref.value)
