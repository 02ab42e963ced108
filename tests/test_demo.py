"""`valvejax demo --quick`: the main job end to end on shipped data. The
report's numbers are those of the result files, the figures are non-empty
PNGs, and the friction identified from the shipped log is near the
parameters its `#` metadata says it was generated with."""

import json
import pathlib
import re

import pytest

import valvejax as vj
from valvejax._cli.main import main

import helpers

PNG = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    out = tmp_path_factory.mktemp("demo")
    assert main(["demo", "--quick", "--out", str(out)]) == 0
    return out, (out / "report.md").read_text(), json.loads((out / "demo.json").read_text())


def _section(report, step):
    m = re.search(rf"^## {step} \(\d+\.\d s\)\n(.*?)(?=^## |\Z)", report, flags=re.S | re.M)
    assert m, f"no section for {step}"
    return m.group(1)


def _nums(text):
    return [float(x) for x in re.findall(r"[-+]?\d+\.\d+(?:e[-+]?\d+)?", text)]


def test_demo_report_sections_and_figures(demo):
    out, report, res = demo
    assert set(res) == {"simulate", "identify", "diagnose", "optimise"}
    figs = [line.split("(")[1].rstrip(")") for line in report.splitlines() if line.startswith("![")]
    assert len(figs) >= 4
    for step in ("simulate", "identify", "optimise"):
        assert any(f.startswith(step + "/") for f in figs), (step, figs)
    for fig in figs:
        data = (out / fig).read_bytes()
        assert data[:8] == PNG and len(data) > 5_000, (fig, len(data))


def test_demo_simulate_numbers_match_the_summary_files(demo):
    out, report, res = demo
    sec = _section(report, "simulate")
    for label, sub in (("no dither", "nodither"), ("2 % 100 Hz", "2pct100Hz")):
        s = json.loads((out / "simulate" / sub / "summary.json").read_text())
        assert s["hysteresis_pct"] == pytest.approx(res["simulate"][label]["hysteresis_pct"], rel=1e-12)
        assert f"hysteresis {s['hysteresis_pct']:.2f} % ({label})" in sec
    # the README's numbers for the thesis valve on thesis-sim: 17.4 % without, 5.0 % with 2 % 100 Hz dither
    assert res["simulate"]["no dither"]["hysteresis_pct"] == pytest.approx(17.4, abs=0.1)
    assert res["simulate"]["2 % 100 Hz"]["hysteresis_pct"] == pytest.approx(5.0, abs=0.1)


def test_demo_identified_friction_is_near_the_shipped_logs_parameters(demo):
    out, report, res = demo
    truth = helpers.shipped_params("ramp_valve_A.csv")
    assert {"Fc", "Fs"} <= set(truth), truth
    ident = res["identify"]
    assert ident["converged"]
    for n in ("Fc", "Fs"):
        v, se = ident["values"][n], ident["stderr"][n]
        assert v == pytest.approx(truth[n], rel=0.02), (n, v, truth[n])
        assert abs(v - truth[n]) <= 4 * se + 1e-3 * truth[n], (n, v, se, truth[n])
    sec = _section(report, "identify")
    for n in ("Fc", "Fs"):
        assert f"{n} = {ident['values'][n]:.4g} +- {ident['stderr'][n]:.2g}" in sec
    assert f"fit {ident['fit_pct'][0]:.2f} %" in sec
    saved = json.loads((out / "identify" / "ramp_valve_A.csv.valve.json").read_text())
    for n in ("Fc", "Fs"):
        assert saved["params"][n] == pytest.approx(ident["values"][n], rel=1e-9)


def test_demo_diagnosis_and_recommendation_match_their_files(demo):
    out, report, res = demo
    dg = json.loads((out / "diagnose" / "diagnosis.json").read_text())
    # the shipped blind log (independent simulator, effect and friction drawn at random): its answer is read here,
    # not by the diagnosis (the demo reads it only after its verdict)
    answer = json.loads((pathlib.Path(vj.__file__).parent / "data" / "blind_answer.json").read_text())
    assert dg["verdict"] == res["diagnose"]["verdict"] == answer["effect"] == res["diagnose"]["hidden"]
    assert dg["verdict_kind"] == "supported" and res["diagnose"]["judged"] == "right"
    sec = _section(report, "diagnose")
    assert dg["verdict_text"] in sec and "the verdict: right" in sec
    j = res["diagnose"]["journal"]["versions"]  # the error falls on the fit log and on the held-out log
    assert j[-1]["nrmse"] < 0.6 * j[0]["nrmse"] and j[-1]["heldout_nrmse"] < 0.6 * j[0]["heldout_nrmse"]
    rec = json.loads((out / "optimise" / "recommendation.json").read_text())
    o = res["optimise"]
    for k in ("amplitude_pct", "frequency_hz", "hysteresis_pct", "vibration_pct", "baseline_hysteresis_pct"):
        assert rec[k] == pytest.approx(o[k], rel=1e-12), k
    sec = _section(report, "optimise")
    assert f"recommended dither: {o['amplitude_pct']:.2f} % of Vmax at {o['frequency_hz']:.1f} Hz" in sec
    assert (f"hysteresis {o['hysteresis_pct']:.2f} % (no dither {o['baseline_hysteresis_pct']:.2f} %)") in sec
    assert o["hysteresis_pct"] < 0.5 * o["baseline_hysteresis_pct"]
    assert o["acceptable"] == (o["vibration_pct"] <= rec["vibration_limit_pct"])
