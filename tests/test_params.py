"""Presets, flat parameter names and the valve file (contract.md)."""

import json

import pytest

import valvejax as vj

from helpers import tree_allclose


def test_thesis_preset_is_table_1():
    vl = vj.thesis()
    want = dict(m=0.4, R=100, L=0.1, alpha=20, k=17000, C=0.2, Kq=1e5, Fc=0.1, Fs=0.2, vs=1e-4,
                sigma0=1e5, sigma1=470, sigma2=0.2, Vmax=12)
    for k, v in want.items():
        assert float(vj.get_param(vl, k)) == v


def test_valve_file_roundtrip_with_effect(tmp_path):
    vl = vj.set_params(vj.thesis(), {"Fc": 0.12}).with_effect(vj.make_effect("sensor_lag", tau=0.01))
    p = tmp_path / "v.json"
    vj.save_valve(vl, p)
    d = json.loads(p.read_text())
    assert d["preset"] == "thesis" and d["params"]["Fc"] == 0.12 and d["effects"]["sensor_lag"]["tau"] == 0.01
    back = vj.load_valve(p)
    assert vj.param_names(back) == vj.param_names(vl)
    assert tree_allclose(back, vl, rtol=0.0)  # the whole valve: structure, static fields and every leaf
    assert not tree_allclose(vj.set_params(back, {"Fc": 0.13}), vl, rtol=1e-3)


def test_contract_example_valve_file_loads(tmp_path):
    p = tmp_path / "v.json"
    p.write_text('{"preset": "thesis", "params": {"m": 0.4, "R": 100, "L": 0.1, "alpha": 20, "k": 17000, '
                 '"C": 0.2, "Kq": 1e5, "Fc": 0.1, "Fs": 0.2, "vs": 1e-4, "sigma0": 1e5, "sigma1": 470, '
                 '"sigma2": 0.2, "Vmax": 12}, "effects": {}}')
    assert float(vj.get_param(vj.load_valve(p), "sigma1")) == 470.0


@pytest.mark.parametrize("text,match", [
    ('{"params": {"Fq": 1}}', "unknown parameter"),
    ('{"params": {"Fc": "abc"}}', "not a number"),
    ('{"preset": "nope"}', "unknown preset"),
    ('{"effects": {"warp_drive": {}}}', "unknown effect"),
    ('{"params": ', "not valid JSON"),
])
def test_bad_valve_files_name_the_file_and_the_problem(tmp_path, text, match):
    p = tmp_path / "bad.json"
    p.write_text(text)
    with pytest.raises(ValueError, match=match) as e:
        vj.load_valve(p)
    assert "bad.json" in str(e.value)


def test_pressure_output_preset():
    vl = vj.thesis(output=vj.PressureOutput())
    assert vl.output.name == "p" and vl.output.unit == "bar"
    x12 = 20 * 0.12 / 17000
    assert float(vl.output(x12)) == pytest.approx(350.0)


def test_string_options_are_deprecated_spellings():
    import warnings

    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        vl = vj.thesis("pressure")
    assert isinstance(vl.output, vj.PressureOutput)
    assert any(issubclass(x.category, DeprecationWarning) and x.filename == __file__ for x in w)
    assert float(vl.output.Kp) == float(vj.thesis(vj.PressureOutput()).output.Kp)
    with pytest.raises(ValueError, match="FlowOutput"):
        vj.thesis("volume")
    lg = vj.shipped_log()
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        d_old = vj.log_drive(lg, cutoff_hz="auto")
    assert any(issubclass(x.category, DeprecationWarning) and x.filename == __file__ for x in w)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        d_new = vj.log_drive(lg, cutoff_hz=vj.AutoCutoff())
    assert type(d_old) is type(d_new)
    with pytest.raises(ValueError, match="AutoCutoff"):
        vj.log_drive(lg, cutoff_hz="fast")
