"""Scenario files as typed models: one field list, one place for defaults, aliases, one-line errors."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from telemetry_tools.errors import TTError
from telemetry_tools.optics.turbulence import Layer
from telemetry_tools.scenarios.bench import BenchScenario, load_bench_scenario
from telemetry_tools.scenarios.frozen_flow import Scenario, load_scenario

SAMPLE_DATA = Path(__file__).resolve().parents[1] / "sample_data"
SMALL = 'name = "s"\nn_pix = 16\nframes = 300\n{extra}\n[[layers]]\nr0 = 0.1\n'


def one_line(exc: pytest.ExceptionInfo) -> str:
    msg = str(exc.value)
    assert "\n" not in msg and "ValidationError" not in msg and "pydantic" not in msg, msg
    return msg


@pytest.mark.parametrize(("text", "words"), [
    (SMALL.format(extra="n_pixx = 3"), ["unknown key 'n_pixx'", "top level",
                                         "did you mean 'n_pix'"]),
    (SMALL.format(extra="ratee = 3.0"), ["unknown key 'ratee'", "did you mean 'rate'"]),
    (SMALL.format(extra="diameter = true"), ["diameter must be a number > 0 (m)", "True"]),
    (SMALL.format(extra="obstruction = 1.0"), ["obstruction", "in [0, 1)", "1.0"]),
    (SMALL.format(extra="lag = 1.5"), ["lag must be a whole number >= 1 (frames)", "1.5"]),
    (SMALL.format(extra='name = 3\ndescription = "x"').replace('name = "s"\n', ""),
     ["name must be a string", "3"]),
    (SMALL.format(extra="rate = 500.0\nrate_hz = 500.0"), ["given twice", "'rate'",
                                                            "'rate_hz'"]),
])
def test_frozen_flow_errors_name_the_key_the_range_and_the_value(text, words):
    with pytest.raises(TTError) as e:
        load_scenario(text)
    msg = one_line(e)
    assert msg.startswith("scenario: ")
    for w in words:
        assert w in msg, msg


@pytest.mark.parametrize(("text", "words"), [
    ("[control]\nlatency = 0.5", ["bench scenario key control.latency", "in [1, 20]",
                                  "(frames)", "0.5"]),
    ("[dm]\ncoupling = 0", ["dm.coupling", "in (0, 1)", "MEMS", "got 0"]),
    ("[record]\ndrop_rate = 1.0", ["record.drop_rate", "in [0, 1)"]),
    ("[wfs]\nsubapertures = 2.5", ["wfs.subapertures must be a whole number >= 2"]),
    ("[record]\ntruth_phase = 1", ["record.truth_phase must be true or false", "got 1"]),
    ("[dm]\nn_pix = 10", ["dm.n_pix (10) must be >= dm.actuators (24)"]),
    ("[dmm]\nactuators = 3", ["unknown table [dmm]", "did you mean [dm]"]),
    ("[wfs]\nnoise = 1.0", ["unknown key 'noise' in [wfs]", "did you mean 'noise_nm'"]),
    ("[[atmosphere.layers]]\nspede = 3.0", ["[[atmosphere.layers]] #1",
                                            "did you mean 'speed'"]),
    ("[[atmosphere.layers]]\nspeed = -3.0", ["[[atmosphere.layers]] #1", "layer speed", "-3"]),
])
def test_bench_errors_name_the_table_key_range_and_value(text, words):
    with pytest.raises(TTError) as e:
        load_bench_scenario('type = "bench"\n' + text + "\n")
    msg = one_line(e)
    for w in words:
        assert w in msg, msg


def test_one_spelling_per_quantity_and_the_other_accepted_as_an_alias():
    fl = load_scenario(SMALL.format(extra="rate_hz = 500.0").replace("n_pix", "pupil_pixels"))
    assert fl.rate == 500.0 and fl.n_pix == 16
    assert fl == load_scenario(SMALL.format(extra="rate = 500.0"))
    old = load_bench_scenario('type = "bench"\nrate_hz = 500.0\n[dm]\npupil_pixels = 30\n')
    new = load_bench_scenario('type = "bench"\nrate = 500.0\n[dm]\nn_pix = 30\n')
    assert old.rate == new.rate == 500.0 and old.n_pix == new.n_pix == 30
    assert old.replace(toml_text="") == new.replace(toml_text="")
    # the two kinds spell the shared quantities the same way
    shared = set(Scenario.model_fields) & set(BenchScenario.model_fields)
    assert {"rate", "n_pix", "frames", "seed", "diameter", "r0", "layers"} <= shared
    assert not {"rate_hz", "pupil_pixels"} & (set(Scenario.model_fields)
                                              | set(BenchScenario.model_fields))
    # and the Python keywords take the aliases too
    assert BenchScenario(pupil_pixels=32).n_pix == 32 and BenchScenario(rate_hz=250.0).rate == 250.0


def test_shipped_scenarios_use_the_chosen_spelling_and_load():
    files = sorted(SAMPLE_DATA.glob("*.toml"))
    assert len(files) >= 7
    for path in files:
        text = path.read_text()
        keys = {line.split("=")[0].strip() for line in text.splitlines()
                if "=" in line and not line.lstrip().startswith("#")}
        assert not {"rate_hz", "pupil_pixels"} & keys, path.name
        sc = load_bench_scenario(path) if 'type = "bench"' in text else load_scenario(path)
        assert sc.rate == 1000.0


def test_defaults_live_in_the_model_only():
    """A table left out of the file takes the model's default, and the model is the only place
    that says it: an empty bench file equals ``BenchScenario()`` field by field."""
    empty = load_bench_scenario('type = "bench"\n')
    default = BenchScenario()
    for name, info in BenchScenario.model_fields.items():
        if name in ("toml_text", "source_file"):
            continue
        assert getattr(empty, name) == getattr(default, name) == info.get_default(
            call_default_factory=True), name
    assert empty.layers == (Layer(),)  # one layer taking the whole atmosphere.r0
    fl = load_scenario('[[layers]]\nr0 = 0.1\n')
    assert fl == Scenario(layers=(Layer(r0=0.1),))
    assert (fl.n_pix, fl.rate, fl.frames, fl.lag) == tuple(
        Scenario.model_fields[k].default for k in ("n_pix", "rate", "frames", "lag"))


def test_models_are_immutable_checked_on_replace_and_raise_tterror_from_python():
    sc = load_bench_scenario('type = "bench"\n')
    with pytest.raises(TTError, match=r"control\.latency must be a number in \[1, 20\]"):
        sc.replace(latency=30.0)
    with pytest.raises(TTError, match=r"unknown key 'latncy' in the arguments \(did you mean "
                                      r"'latency'\?\)"):
        sc.replace(latncy=3.0)
    with pytest.raises(Exception):  # noqa: B017 - pydantic's frozen-instance error
        sc.latency = 3.0
    fl = Scenario(layers=(Layer(r0=0.1),), n_pix=16, frames=10)
    with pytest.raises(TTError, match="frames must be a whole number >= 1"):
        fl.replace(frames=0)
    # provenance is not part of equality; to_toml reads back to an equal scenario
    again = load_scenario(fl.to_toml())
    assert again == fl and again.source_text is not None and fl.source_text is None


def test_import_telemetry_tools_does_not_import_pydantic():
    code = ("import sys, telemetry_tools, telemetry_tools.cli, telemetry_tools.progress; "
            "bad = [m for m in ('pydantic', 'tqdm') if m in sys.modules]; "
            "assert not bad, bad")
    subprocess.run([sys.executable, "-c", code], check=True)
