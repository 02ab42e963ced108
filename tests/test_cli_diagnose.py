"""`valvejax compare` and `valvejax diagnose` end to end on shipped data,
and the demo step."""

import json
import os

import pytest

import valvejax as vj
from valvejax._cli.main import main

DATA = os.path.join(os.path.dirname(vj.__file__), "data")
LOG = os.path.join(DATA, "hidden_flow_force.csv")


@pytest.fixture(scope="module")
def valve_file(tmp_path_factory):
    p = tmp_path_factory.mktemp("v") / "thesis.valve.json"
    vj.save_valve(vj.thesis(), p)
    return str(p)


def test_compare_cli_writes_json_and_figures(tmp_path, valve_file, capsys):
    assert main(["compare", LOG, "--valve", valve_file, "--out", str(tmp_path)]) == 0
    c = json.load(open(tmp_path / "comparison.json"))
    r = c["logs"][0]
    for k in ("fit_pct", "measured", "model", "autocorrelation", "cross_correlation_u", "regimes", "spectrum_peak"):
        assert k in r
    assert r["autocorrelation"]["white"] is False
    assert (tmp_path / "hidden_flow_force_compare.png").stat().st_size > 10_000
    assert "fit" in capsys.readouterr().out


def test_diagnose_cli_contract_and_bad_log(tmp_path, valve_file, capsys):
    bad = tmp_path / "bad.csv"
    bad.write_text("t,u,q\n0,0,0\n0.1,1,nan\n")
    rc = main(["diagnose", LOG, str(bad), "--valve", valve_file, "--fit", "Fc,Fs", "--confirm", "1",
               "--candidates", "flow_force,overlap,sensor_lag", "--max-iter", "25", "--out", str(tmp_path)])
    err = capsys.readouterr().err
    assert rc == 1 and "skipped" in err and "bad.csv" in err
    d = json.load(open(tmp_path / "diagnosis.json"))
    assert d["verdict"] == "flow_force" and d["verdict_kind"] == "supported" and d["partial"] is None
    assert d["noise_floor_nrmse"] > 0 and "strongest" in d["remaining"]
    top = d["ranking"][0]  # the error falls from well above the noise floor to it
    assert top["nrmse_before"] > 3 * d["noise_floor_nrmse"] and top["nrmse_after"] < 1.2 * d["noise_floor_nrmse"]
    assert [r["effect"] for r in d["ranking"]][0] == "flow_force"
    for r in d["ranking"]:
        assert {"effect", "statistic", "p_value", "nrmse_before", "nrmse_after"} <= set(r)
    # the leaders by statistic and by share, then (a supported leader) the third candidate too (`check_refit`)
    assert all(r["nrmse_after"] is not None for r in d["ranking"])
    assert any("were refitted too before a verdict" in n for n in d["notes"]), d["notes"]
    vl = vj.load_valve(tmp_path / "diagnosed.valve.json")
    assert [e.name for e in vl.effects] == ["flow_force"]


def test_diagnose_cli_usage_errors(tmp_path, valve_file):
    assert main(["diagnose", LOG, "--valve", valve_file, "--alpha", "2", "--out", str(tmp_path)]) == 2
    with pytest.raises(SystemExit) as e:
        main(["diagnose", "--valve", valve_file])
    assert e.value.code == 2


@pytest.mark.slow  # `valvejax demo --quick` (the lead's demo test) runs it in the default suite
def test_demo_step_quick(tmp_path):
    from valvejax._cli.diagnose import demo_step

    ctx = {"quick": True}
    r = demo_step(str(tmp_path), ctx)
    answer = json.loads(open(os.path.join(DATA, "blind_answer.json"), encoding="utf-8").read())
    assert r["results"]["verdict"] == answer["effect"] and r["results"]["judged"] == "right"
    j = r["results"]["journal"]["versions"]
    assert j[-1]["nrmse"] < 0.6 * j[0]["nrmse"] and j[-1]["heldout_nrmse"] < 0.6 * j[0]["heldout_nrmse"]
    for f in r["figures"]:
        assert os.path.exists(os.path.join(tmp_path, f))
    assert "diagnosed_valve" in ctx
