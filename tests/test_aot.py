"""AOT FITS (ESO AO telemetry) in and out: real files written and read by aotpy, real MCAP logs."""

from __future__ import annotations

import hashlib
import json
import subprocess
import sys

import numpy as np
import pytest

aotpy = pytest.importorskip("aotpy")
fits = pytest.importorskip("astropy.io.fits")

from telemetry_tools.cli import main  # noqa: E402
from telemetry_tools.io.aot_common import ns_to_seconds, seconds_to_ns  # noqa: E402
from telemetry_tools.io.aot_read import is_aot  # noqa: E402
from telemetry_tools.log.reader import LogReader  # noqa: E402

T0_UNIX = 1_765_000_000.0  # a Unix time in late 2025


def make_system(slopes: np.ndarray, commands: np.ndarray, *, frames=None, timestamps=True,
                rate: float | None = 1000.0, delay: float | None = 2.3, cm=None, im=None,
                ifs=None, sub_mask=None, n_valid_actuators=None, n_valid_subapertures=None,
                separate_times: bool = False, atmosphere: bool = True):
    """An SCAO AOSystem (one SH WFS, one DM, one control loop) around the given streams."""
    T = commands.shape[0]
    sv = slopes.shape[-1] // 2 if slopes.ndim == 2 else slopes.shape[2]
    a = commands.shape[1]
    system = aotpy.AOSystem(ao_mode="SCAO", name="test bench")
    system.main_telescope = aotpy.MainTelescope("bench telescope", enclosing_diameter=10.0)
    dm = aotpy.DeformableMirror("MEMS", telescope=system.main_telescope,
                                n_valid_actuators=a if n_valid_actuators is None
                                else n_valid_actuators)
    if ifs is not None:
        dm.influence_function = aotpy.Image("IF", ifs)
    ngs = aotpy.NaturalGuideStar("NGS")
    fr = np.arange(T) if frames is None else np.asarray(frames)
    kw = {"frame_numbers": fr.tolist()} if frames is not False else {}
    if timestamps:
        kw["timestamps"] = (T0_UNIX + np.arange(T) / 1000.0 if frames is False
                            else T0_UNIX + fr / 1000.0).tolist()
    loop_time = aotpy.Time("loop time", **kw)
    meas_time = aotpy.Time("wfs time", **kw) if separate_times else None
    wfs = aotpy.ShackHartmann(
        "SH", source=ngs, n_valid_subapertures=sv if n_valid_subapertures is None
        else n_valid_subapertures,
        measurements=aotpy.Image("SLOPES", slopes, unit="nm", time=meas_time))
    if sub_mask is not None:
        wfs.subaperture_mask = aotpy.Image("SUBAP MASK", sub_mask)
    loop = aotpy.ControlLoop("HO loop", input_sensor=wfs, commanded_corrector=dm,
                             commands=aotpy.Image("COMMANDS", commands, unit="nm"),
                             time=loop_time, framerate=rate, delay=delay)
    if cm is not None:
        loop.control_matrix = aotpy.Image("CM", cm)
    if im is not None:
        loop.interaction_matrix = aotpy.Image("IM", im)
    system.sources = [ngs]
    system.wavefront_sensors = [wfs]
    system.wavefront_correctors = [dm]
    system.loops = [loop]
    if atmosphere:
        system.atmosphere_params = [aotpy.AtmosphericParameters(
            "site", wavelength=500e-9, r0=[0.1], seeing=[1.01],
            layers_l0=aotpy.Image("L0", np.array([[25.0]])),
            layers_wind_speed=aotpy.Image("WIND", np.array([[10.0]])))]
    return system


def random_streams(T: int = 300, sv: int = 12, a: int = 20, seed: int = 0):
    rng = np.random.default_rng(seed)
    return (rng.standard_normal((T, 2, sv)).astype(np.float32),
            rng.standard_normal((T, a)).astype(np.float32))


def bits(a: np.ndarray) -> np.ndarray:
    """The float32 bit patterns of ``a`` (any byte order), to compare values bit for bit."""
    a = np.asarray(a)
    assert a.dtype.kind == "f" and a.dtype.itemsize == 4, a.dtype
    return a.astype("<f4").view("<u4")


def run_cli(argv: list[str], capsys) -> tuple[int, str, str]:
    code = main(argv)
    out, err = capsys.readouterr()
    return code, out, err


def assert_one_line_error(code: int, err: str, cmd: str, *needles: str) -> None:
    assert code == 1
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1, err
    assert lines[0].startswith(f"tt {cmd}: error: ")
    assert "Traceback" not in err
    for n in needles:
        assert n in lines[0], lines[0]


# ------------------------------------------------------------------------- emulator round trip


@pytest.fixture(scope="module")
def emulator_aot(tmp_path_factory):
    """2 000 frames of the bench emulator's closed loop written by aotpy as an AOT file."""
    from telemetry_tools.scenarios.bench import default_bench_path, load_bench_scenario
    from telemetry_tools.sim.bench import Bench

    sc = load_bench_scenario(default_bench_path()).replace(frames=2000, latency=2.3)
    bench = Bench(sc)
    blk = bench.step(2000)
    sv = bench.wfs.n_valid
    m = bench.m
    slopes = blk.slopes.astype(np.float32).reshape(2000, 2, sv)      # x slopes, then y slopes
    commands = blk.commands.astype(np.float32)
    D = bench.interaction_matrix.astype(np.float32)                  # (2 sv, m)
    R = bench.control_matrix.astype(np.float32)                      # (m, 2 sv)
    ifs = bench.influence_functions().astype(np.float32)
    sub = np.full(bench.wfs.subaperture_mask_.shape, -1, dtype=np.int16)
    sub[bench.wfs.subaperture_mask_] = np.arange(sv)
    frames = np.arange(2000) + 2**31 + 7     # beyond float32's exact integers
    system = make_system(slopes, commands, frames=frames, delay=2.3,
                         cm=R.reshape(m, 2, sv),
                         im=np.ascontiguousarray(np.transpose(D.reshape(2, sv, m), (1, 0, 2))),
                         ifs=ifs, sub_mask=sub)
    path = tmp_path_factory.mktemp("aot") / "emulator.fits"
    system.write_to_file(path)
    return {"path": path, "slopes": slopes, "commands": commands, "D": D, "R": R, "ifs": ifs,
            "frames": frames, "sub": bench.wfs.subaperture_mask_, "sv": sv, "m": m,
            "truth": blk.truth, "applied": blk.applied, "noise_nm": sc.noise_nm}


def test_is_aot_tells_aot_from_plain_fits(emulator_aot, tmp_path):
    cube = tmp_path / "cube.fits"
    fits.PrimaryHDU(np.zeros((5, 4, 4), np.float32)).writeto(cube)
    text = tmp_path / "notes.fits"
    text.write_text("not a FITS file at all\n" * 200)
    assert is_aot(emulator_aot["path"])
    assert not is_aot(cube)
    assert not is_aot(text)
    assert not is_aot(tmp_path / "missing.fits")


def test_plain_fits_cube_still_goes_to_the_array_importer(tmp_path, capsys):
    rng = np.random.default_rng(3)
    cube = tmp_path / "cube.fits"
    fits.PrimaryHDU(rng.standard_normal((40, 6, 6)).astype(np.float32)).writeto(cube)
    code, out, err = run_cli(["ingest", str(cube), "-o", str(tmp_path / "c.mcap"), "--rate",
                              "500", "-q"], capsys)
    assert code == 0, err
    with LogReader(tmp_path / "c.mcap") as r:
        assert r.metadata["telemetry_tools"]["source"] != "aot"
        assert "/wfs/slopes" not in r.channels


def test_emulator_aot_ingest_export_round_trip(emulator_aot, tmp_path, capsys):
    e = emulator_aot
    log = tmp_path / "bench.mcap"
    code, out, err = run_cli(["ingest", str(e["path"]), "-o", str(log), "-q"], capsys)
    assert code == 0, err
    with LogReader(log) as r:
        top = r.metadata["telemetry_tools"]
        assert top["source"] == "aot"
        assert top["source_file"] == "emulator.fits"
        assert top["source_sha256"] == hashlib.sha256(e["path"].read_bytes()).hexdigest()
        assert float(top["rate_hz"]) == 1000.0
        assert top["lag_frames"] == "2"
        assert float(r.metadata["aot"]["loop_delay_frames"]) == 2.3
        atm = r.metadata["atmosphere"]
        assert json.loads(atm["r0_m"]) == [0.1] and json.loads(atm["L0_m"]) == [[25.0]]
        assert json.loads(atm["wind_speed_ms"]) == [[10.0]]
        s, c = r.read("/wfs/slopes"), r.read("/dm/commands")
        # the log holds the emulator's float32 values bit for bit, with its frame numbers
        assert np.array_equal(bits(s.data), bits(e["slopes"].reshape(2000, -1)))
        assert np.array_equal(bits(c.data), bits(e["commands"]))
        assert s.frames.tolist() == e["frames"].tolist() == c.frames.tolist()
        # log times are the AOT Unix time stamps to the ns
        assert np.array_equal(c.times_ns, seconds_to_ns(T0_UNIX + e["frames"] / 1000.0))
        assert np.array_equal(r.array_attachment("interaction_matrix.npy"), e["D"])
        assert np.array_equal(r.array_attachment("control_matrix.npy"), e["R"])
        assert np.array_equal(r.array_attachment("influence_functions.npy"), e["ifs"])
        assert np.array_equal(r.array_attachment("subaperture_mask.npy"), e["sub"])
        assert "subaperture_index.npy" not in r.attachments   # row-major numbering
        assert r.gaps("/wfs/slopes") == []

    out_fits = tmp_path / "back.fits"
    code, out, err = run_cli(["export", str(log), "-o", str(out_fits), "-q", "--json"], capsys)
    assert code == 0, err
    rep = json.loads(out)
    assert rep["frames"] == {"/wfs/slopes": 2000, "/dm/commands": 2000}
    back = aotpy.AOSystem.read_from_file(out_fits)
    orig = aotpy.AOSystem.read_from_file(e["path"])
    lb, lo = back.loops[0], orig.loops[0]
    mb = lb.input_sensor.measurements.data
    assert mb.shape == (2000, 2, e["sv"])
    assert np.array_equal(bits(mb), bits(e["slopes"]))
    assert np.array_equal(bits(lb.commands.data), bits(e["commands"]))
    fb = np.asarray(lb.time.frame_numbers)      # float64 in aotpy
    assert fb.dtype == np.float64 and fb.astype(np.int64).tolist() == e["frames"].tolist()
    assert np.asarray(lb.time.timestamps).tolist() == np.asarray(lo.time.timestamps).tolist()
    assert lb.framerate == lo.framerate == 1000.0 and lb.delay == lo.delay == 2.3
    assert lb.closed is True
    assert np.array_equal(lb.control_matrix.data, lo.control_matrix.data)
    assert np.array_equal(lb.interaction_matrix.data, lo.interaction_matrix.data)
    assert lb.interaction_matrix.data.shape == (e["sv"], 2, e["m"])
    assert np.array_equal(lb.commanded_corrector.influence_function.data, e["ifs"])
    assert np.array_equal(lb.input_sensor.subaperture_mask.data,
                          lo.input_sensor.subaperture_mask.data)
    assert back.atmosphere_params[0].r0 == [0.1]
    assert np.array_equal(back.atmosphere_params[0].layers_l0.data, [[25.0]])
    assert back.main_telescope.enclosing_diameter == 10.0
    assert lb.uid == "HO loop" and lb.input_sensor.uid == "SH"
    assert back.date_beginning is not None and \
        abs(back.date_beginning.timestamp() - (T0_UNIX + float(e["frames"][0]) / 1000)) < 1e-5
    keys = {md.key: md.value for md in back.metadata}
    assert keys["TTSRC"] == "bench.mcap"
    assert keys["TTSHA256"] == hashlib.sha256(e["path"].read_bytes()).hexdigest()

    # a second ingest of the exported file gives the same streams again
    log2 = tmp_path / "again.mcap"
    assert main(["ingest", str(out_fits), "-o", str(log2), "-q"]) == 0
    with LogReader(log) as r1, LogReader(log2) as r2:
        for topic in ("/wfs/slopes", "/dm/commands"):
            b1, b2 = r1.read(topic), r2.read(topic)
            assert np.array_equal(b1.data, b2.data)
            assert np.array_equal(b1.frames, b2.frames)
            assert np.array_equal(b1.times_ns, b2.times_ns)


def test_pol_from_an_emulator_aot_file_recovers_the_turbulence(emulator_aot, tmp_path):
    """/pol/commands = R s(t) + mirror shape at the recorded 2.3-frame delay ~ the true
    turbulence on the DM, to within the slope noise propagated through R."""
    from telemetry_tools.control import pol as polmod

    e = emulator_aot
    log = tmp_path / "pol.mcap"
    assert main(["ingest", str(e["path"]), "-o", str(log), "-q"]) == 0
    with LogReader(log) as r:
        rec = r.metadata["pol"]
        assert float(rec["latency_frames"]) == 2.3 and rec["latency_source"].startswith("recorded")
        # the scan (a check here) finds the simulated fractional latency from the data
        assert abs(float(rec["estimated_latency_frames"]) - 2.3) < 0.1
        p = r.read("/pol/commands")
        assert r.metadata["telemetry_tools"]["pol_latency_frames"] == "2.3"
    # 2.3 frames needs the commands 2 and 3 frames back: the first 3 frames have no POL
    assert p.frames.tolist() == e["frames"][3:].tolist()
    R = e["R"].astype(np.float64)
    f, ref = polmod.reconstruct(e["slopes"].reshape(2000, -1), e["commands"], R, 2.3,
                                frames=e["frames"])
    assert np.array_equal(f, p.frames)
    np.testing.assert_allclose(p.data, ref, rtol=1e-5, atol=1e-4)
    x = e["truth"][3:]
    err = np.sqrt(np.mean((p.data - x) ** 2))
    noise = e["noise_nm"] * np.sqrt(np.sum(R ** 2) / e["m"])   # per-actuator RMS of R n
    mirror = np.sqrt(np.mean((e["applied"][3:] - x) ** 2))     # the closed-loop shape alone
    assert err < 2.0 * noise and err < mirror / 1.5
    assert err < 0.03 * np.sqrt(np.mean(x ** 2))


def test_pol_latency_comes_from_the_scan_when_the_file_records_no_delay(emulator_aot,
                                                                         tmp_path):
    e = emulator_aot
    system = aotpy.AOSystem.read_from_file(e["path"])
    system.loops[0].delay = None
    system.write_to_file(tmp_path / "nodelay.fits")
    assert main(["ingest", str(tmp_path / "nodelay.fits"), "-o", str(tmp_path / "nd.mcap"),
                 "-q"]) == 0
    with LogReader(tmp_path / "nd.mcap") as r:
        rec = r.metadata["pol"]
        assert rec["latency_source"].startswith("estimated")
        assert abs(float(rec["latency_frames"]) - 2.3) < 0.1
        assert "lag_frames" not in r.metadata["telemetry_tools"]
        assert "/pol/commands" in r.channels


def test_export_of_a_bench_log(tmp_path, capsys):
    """A log written by the bench emulator exports to AOT with its own streams and matrices."""
    from telemetry_tools.scenarios.bench import default_bench_path

    text = default_bench_path().read_text(encoding="utf-8")
    text = text.replace("frames = 70000", "frames = 1500").replace(
        "truth_phase = true", "truth_phase = false")
    toml = tmp_path / "small_bench.toml"
    toml.write_text(text, encoding="utf-8")
    log = tmp_path / "bench.mcap"
    assert main(["ingest", str(toml), "-o", str(log), "-q"]) == 0
    out_fits = tmp_path / "bench.fits"
    code, out, err = run_cli(["export", str(log), "-o", str(out_fits), "-q"], capsys)
    assert code == 0, err
    back = aotpy.AOSystem.read_from_file(out_fits)
    loop = back.loops[0]
    with LogReader(log) as r:
        s, c = r.read("/wfs/slopes"), r.read("/dm/commands")
        n_s = s.data.shape[1]
        assert np.array_equal(loop.input_sensor.measurements.data.reshape(len(s), n_s), s.data)
        assert np.array_equal(loop.commands.data, c.data)
        assert np.asarray(loop.time.frame_numbers).astype(np.int64).tolist() == s.frames.tolist()
        assert loop.time.timestamps == []          # bench times are not Unix times
        assert loop.delay == float(r.metadata["bench"]["latency_frames"])
        assert np.array_equal(loop.control_matrix.data.reshape(c.data.shape[1], n_s),
                              r.array_attachment("control_matrix.npy"))
        mask = loop.input_sensor.subaperture_mask.data
        assert np.array_equal(mask != -1, r.array_attachment("subaperture_mask.npy"))
        assert back.atmosphere_params[0].r0 == [float(r.metadata["bench"]["r0_m"])]


# ------------------------------------------------------------------------- aotpy pitfalls


def test_unreferenced_image_hdu_is_left_out(tmp_path, capsys):
    s, c = random_streams(seed=4)
    path = tmp_path / "extra.fits"
    make_system(s, c).write_to_file(path)
    with fits.open(path) as hdul:
        hdul.append(fits.ImageHDU(np.ones((4, 4), np.float32), name="STRAY"))
        hdul.writeto(tmp_path / "stray.fits")
    with pytest.raises(ValueError, match="HDUList can only append an HDU"):
        aotpy.AOSystem.read_from_file(tmp_path / "stray.fits")   # aotpy alone fails on it
    code, _, err = run_cli(["ingest", str(tmp_path / "stray.fits"), "-o",
                            str(tmp_path / "s.mcap")], capsys)
    assert code == 0, err
    assert "STRAY" in err                       # said once, on stderr
    with LogReader(tmp_path / "s.mcap") as r:
        assert np.array_equal(r.read("/dm/commands").data, c)
        assert any("STRAY" in n for n in json.loads(r.metadata["aot"]["notes"]))


def test_export_frame_numbers_are_exact_integers(tmp_path):
    s, c = random_streams(T=50)
    frames = np.arange(50) * 3 + (2**32 - 200)         # gaps, near the top of uint32
    make_system(s, c, frames=frames, timestamps=False).write_to_file(tmp_path / "a.fits")
    assert main(["ingest", str(tmp_path / "a.fits"), "-o", str(tmp_path / "a.mcap"), "-q"]) == 0
    assert main(["export", str(tmp_path / "a.mcap"), "-o", str(tmp_path / "b.fits"), "-q"]) == 0
    back = aotpy.AOSystem.read_from_file(tmp_path / "b.fits").loops[0]
    assert [int(f) for f in back.time.frame_numbers] == frames.tolist()
    assert back.time.timestamps == []


# ------------------------------------------------------------------------- bad input


def _no_loop(s, c):
    system = make_system(s, c)
    system.loops = []
    return system


def _no_commands(s, c):
    system = make_system(s, c)
    system.loops[0].commands = None
    return system


def _fractional_frame(s, c):
    """aotpy hands frame numbers back as float64: a non-whole one must be refused."""
    frames = np.arange(300, dtype=np.float64)
    frames[17] += 0.5
    return make_system(s, c, frames=frames)


# aotpy's own writer warns when it writes a file without loops (the point of that case)
@pytest.mark.filterwarnings("ignore:.*contains no data")
@pytest.mark.parametrize("build, needles", [
    (_no_loop, ("no control loop",)),
    (_no_commands, ("has no commands",)),
    (lambda s, c: make_system(s, c, n_valid_actuators=21), ("20 values per frame", "21 valid")),
    (lambda s, c: make_system(s, c[:-1]), ("300 frames", "299")),
    (lambda s, c: make_system(s, c, n_valid_subapertures=13), ("2 dimensions x 13",)),
    (lambda s, c: make_system(s, c, cm=np.zeros((20, 2, 11), np.float32)),
     ("control matrix", "20x2x11")),
    (lambda s, c: make_system(s, c, im=np.zeros((24, 21), np.float32)),
     ("interaction matrix",)),
    (lambda s, c: make_system(s, c, rate=None, timestamps=False), ("no frame rate",)),
    (_fractional_frame, ("fractional frame number", "row 17")),
], ids=["no-loop", "no-commands", "actuators", "frames", "subapertures", "cm", "im", "rate",
        "fractional-frames"])
def test_bad_aot_is_one_line_and_exit_1(build, needles, tmp_path, capsys):
    s, c = random_streams()
    path = tmp_path / "bad.fits"
    build(s, c).write_to_file(path)
    out = tmp_path / "bad.mcap"
    out.write_bytes(b"previous")
    code, _, err = run_cli(["ingest", str(path), "-o", str(out), "--force"], capsys)
    assert_one_line_error(code, err, "ingest", *needles)
    assert out.read_bytes() == b"previous"      # nothing overwritten


@pytest.mark.filterwarnings("ignore:.*contains no data")
def test_missing_loop_in_a_real_process(tmp_path):
    s, c = random_streams()
    _no_loop(s, c).write_to_file(tmp_path / "noloop.fits")
    proc = subprocess.run([sys.executable, "-m", "telemetry_tools", "ingest",
                           str(tmp_path / "noloop.fits"), "-o", str(tmp_path / "n.mcap")],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 1
    assert proc.stderr.strip().count("\n") == 0 and "no control loop" in proc.stderr
    assert not (tmp_path / "n.mcap").exists()


def test_export_refuses_to_overwrite_without_force(tmp_path, capsys):
    s, c = random_streams()
    make_system(s, c).write_to_file(tmp_path / "a.fits")
    assert main(["ingest", str(tmp_path / "a.fits"), "-o", str(tmp_path / "a.mcap"), "-q"]) == 0
    target = tmp_path / "out.fits"
    target.write_bytes(b"keep me")
    code, _, err = run_cli(["export", str(tmp_path / "a.mcap"), "-o", str(target)], capsys)
    assert_one_line_error(code, err, "export", "already exists", "--force")
    assert target.read_bytes() == b"keep me"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.fits", "a.mcap", "out.fits"]
    code, _, err = run_cli(["export", str(tmp_path / "a.mcap"), "-o", str(target), "--force",
                            "-q"], capsys)
    assert code == 0, err
    assert np.array_equal(aotpy.AOSystem.read_from_file(target).loops[0].commands.data, c)


def test_export_needs_slopes_and_commands(tmp_path, capsys):
    rng = np.random.default_rng(5)
    np.save(tmp_path / "pol.npy", rng.standard_normal((30, 8)).astype(np.float32))
    assert main(["ingest", str(tmp_path / "pol.npy"), "-o", str(tmp_path / "p.mcap"),
                 "--rate", "1000", "-q"]) == 0
    code, _, err = run_cli(["export", str(tmp_path / "p.mcap"), "-o",
                            str(tmp_path / "p.fits")], capsys)
    assert_one_line_error(code, err, "export", "/wfs/slopes", "/dm/commands")
    assert not (tmp_path / "p.fits").exists()


# ------------------------------------------------------------------------- dropped frames


def test_dropped_frames_from_frame_numbers_show_in_info(tmp_path, capsys):
    s, c = random_streams(T=300)
    frames = np.delete(np.arange(305), [40, 41, 42, 200, 250])
    make_system(s, c, frames=frames).write_to_file(tmp_path / "gaps.fits")
    assert main(["ingest", str(tmp_path / "gaps.fits"), "-o", str(tmp_path / "g.mcap"),
                 "-q"]) == 0
    capsys.readouterr()
    code, out, err = run_cli(["info", str(tmp_path / "g.mcap"), "--json", "-q"], capsys)
    assert code == 0, err
    info = json.loads(out)
    for topic in ("/wfs/slopes", "/dm/commands"):
        assert info["channels"][topic]["gaps"] == [[40, 3], [200, 1], [250, 1]]
        assert info["channels"][topic]["missing_frames"] == 5
    code, out, _ = run_cli(["info", str(tmp_path / "g.mcap"), "-q"], capsys)
    assert "5 missing in 3 (40-42, 200, 250)" in out


def test_dropped_frames_from_time_stamps_only(tmp_path, capsys):
    """Without frame numbers, frames come from the time stamps on the frame-rate grid."""
    s, c = random_streams(T=100)
    system = make_system(s, c, frames=False)
    ts = np.asarray(system.loops[0].time.timestamps)
    ts[60:] += 0.002                                  # two frames missing before row 60
    system.loops[0].time.timestamps = ts.tolist()
    system.write_to_file(tmp_path / "ts.fits")
    assert main(["ingest", str(tmp_path / "ts.fits"), "-o", str(tmp_path / "t.mcap"),
                 "-q"]) == 0
    with LogReader(tmp_path / "t.mcap") as r:
        assert r.gaps("/dm/commands") == [(60, 2)]
        b = r.read("/wfs/slopes")
        assert b.frames[-1] == 101
        assert np.array_equal(b.times_ns, seconds_to_ns(ts))


def test_unix_seconds_ns_conversion_round_trips():
    rng = np.random.default_rng(11)
    ts = T0_UNIX + np.sort(rng.uniform(0, 86_400, 10_000))
    ns = seconds_to_ns(ts)
    assert np.array_equal(ns_to_seconds(ns), ts)
    assert np.all(np.abs(ns - ts * 1e9) < 1024)   # float64 product is only good to ~256 ns
    assert seconds_to_ns(np.array([1.5]))[0] == 1_500_000_000


def test_separate_time_axes_for_slopes_and_commands(tmp_path):
    s, c = random_streams(T=80)
    make_system(s, c, frames=np.arange(80) + 10, separate_times=True).write_to_file(
        tmp_path / "sep.fits")
    assert main(["ingest", str(tmp_path / "sep.fits"), "-o", str(tmp_path / "sep.mcap"),
                 "-q"]) == 0
    with LogReader(tmp_path / "sep.mcap") as r:
        assert r.read("/wfs/slopes").frames.tolist() == list(range(10, 90))
    assert main(["export", str(tmp_path / "sep.mcap"), "-o", str(tmp_path / "o.fits"),
                 "-q"]) == 0
    back = aotpy.AOSystem.read_from_file(tmp_path / "o.fits").loops[0]
    assert np.array_equal(back.input_sensor.measurements.data, s)


def test_time_axes_are_written_as_lists(tmp_path):
    """aotpy's writer fails on numpy arrays in ``Time`` (``if time.timestamps``); export hands
    it lists, so a log whose frames come from numpy arrays still exports."""
    s, c = random_streams(T=40)
    system = make_system(s, c)
    system.loops[0].time = aotpy.Time("array time", frame_numbers=np.arange(40),
                                      timestamps=T0_UNIX + np.arange(40) / 1000.0)
    with pytest.raises(ValueError, match="truth value of an array"):
        system.write_to_file(tmp_path / "arrays.fits")
    make_system(s, c).write_to_file(tmp_path / "lists.fits")
    assert main(["ingest", str(tmp_path / "lists.fits"), "-o", str(tmp_path / "l.mcap"),
                 "-q"]) == 0
    assert main(["export", str(tmp_path / "l.mcap"), "-o", str(tmp_path / "o.fits"), "-q"]) == 0
    back = aotpy.AOSystem.read_from_file(tmp_path / "o.fits").loops[0]
    assert back.time.frame_numbers == list(range(40))


def test_the_loop_with_the_most_actuators_is_used(tmp_path, capsys):
    s, c = random_streams(T=60, sv=12, a=20)
    system = make_system(s, c)
    ttm = aotpy.TipTiltMirror("TTM", telescope=system.main_telescope)
    tt_loop = aotpy.ControlLoop(
        "TT loop", input_sensor=system.wavefront_sensors[0], commanded_corrector=ttm,
        commands=aotpy.Image("TT COMMANDS", np.zeros((60, 2), np.float32)),
        time=system.loops[0].time, framerate=1000.0, closed=False)
    system.wavefront_correctors.append(ttm)
    system.loops.insert(0, tt_loop)
    system.write_to_file(tmp_path / "two.fits")
    code, _, err = run_cli(["ingest", str(tmp_path / "two.fits"), "-o",
                            str(tmp_path / "two.mcap")], capsys)
    assert code == 0, err
    assert "used loop 'HO loop'" in err and "TT loop" in err
    with LogReader(tmp_path / "two.mcap") as r:
        assert r.channels["/dm/commands"].shape == (20,)
        assert r.metadata["aot"]["loop_uid"] == "HO loop"
        assert np.array_equal(r.read("/dm/commands").data, c)


def test_open_loop_or_no_control_matrix_gives_no_pol(tmp_path):
    s, c = random_streams(T=60)
    R = np.zeros((20, 2, 12), np.float32)
    make_system(s, c, cm=R).write_to_file(tmp_path / "closed.fits")
    system = make_system(s, c, cm=R)
    system.loops[0].closed = False
    system.write_to_file(tmp_path / "open.fits")
    make_system(s, c).write_to_file(tmp_path / "nocm.fits")
    for name, has_pol in (("closed", True), ("open", False), ("nocm", False)):
        assert main(["ingest", str(tmp_path / f"{name}.fits"), "-o",
                     str(tmp_path / f"{name}.mcap"), "-q"]) == 0
        with LogReader(tmp_path / f"{name}.mcap") as r:
            assert ("/pol/commands" in r.channels) is has_pol
            assert r.metadata["telemetry_tools"]["loop"] == ("open" if name == "open"
                                                             else "closed")
            if has_pol:    # R = 0: POL is the mirror shape, 0.7 c(t-2) + 0.3 c(t-3)
                p = r.read("/pol/commands")
                np.testing.assert_allclose(p.data, 0.7 * c[1:-2] + 0.3 * c[:-3], rtol=1e-6,
                                           atol=1e-6)
            else:
                notes = json.loads(r.metadata["aot"]["notes"])
                assert any("no /pol/commands" in n for n in notes)


@pytest.mark.parametrize("keep_bytes", [5_000, 40_000])
def test_truncated_aot_file_is_one_line(keep_bytes, tmp_path, capsys):
    s, c = random_streams()
    make_system(s, c).write_to_file(tmp_path / "whole.fits")
    data = (tmp_path / "whole.fits").read_bytes()
    assert len(data) > keep_bytes
    (tmp_path / "cut.fits").write_bytes(data[:keep_bytes])
    code, _, err = run_cli(["ingest", str(tmp_path / "cut.fits"), "-o",
                            str(tmp_path / "cut.mcap")], capsys)
    assert_one_line_error(code, err, "ingest", "cut.fits")
    assert not (tmp_path / "cut.mcap").exists()


def test_replay_labels_follow_the_units_of_an_aot_log(tmp_path, capsys):
    """Commands in V and slopes in pixels (the file's units): every replay table and JSON says
    V or pix, the unit of the channel replayed, never nm."""
    s, c = random_streams(T=900)
    system = make_system(s, c)
    system.loops[0].commands.unit = "V"
    system.wavefront_sensors[0].measurements.unit = "pix"
    system.write_to_file(tmp_path / "volts.fits")
    assert main(["ingest", str(tmp_path / "volts.fits"), "-o", str(tmp_path / "v.mcap"),
                 "-q"]) == 0
    args = ["--l", "300", "--n", "1", "--eval", "200", "--alpha", "1e-6rel", "--rrd", "", "-q"]
    for channel, unit in (("/dm/commands", "V"), ("/wfs/slopes", "pix")):
        code, out, err = run_cli(["replay", str(tmp_path / "v.mcap"), "--channel", channel,
                                  *args], capsys)
        assert code == 0, err
        head = next(ln for ln in out.splitlines() if ln.startswith("controller"))
        assert f"median {unit}" in head and "nm" not in head
        code, out, err = run_cli(["replay", str(tmp_path / "v.mcap"), "--channel", channel,
                                  *args, "--json"], capsys)
        assert code == 0, err
        assert json.loads(out)["rms_units"] == unit
