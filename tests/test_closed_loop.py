"""Closed-loop records (issue 14, contract "Closed-loop records"): the EMPS
axis simulated in closed loop against the independent NumPy simulator of
tests/reference.py, derivatives against finite differences, fits of
reference-made records with random parameters (never started at the truth)
and of the real record against the published estimates, diagnosis of a
hidden effect the reference implements on its own, and the CLI."""

import json
import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import reference as R
from helpers import central_difference

import valvejax as vj

REC = R.read_emps()
DT = 1e-3


def _segment(a, b):
    k = slice(int(round(a / DT)), int(round(b / DT)))
    return {c: REC[c][k] for c in REC}


def _start(d):
    return dict(q0=float(d["q"][0]), v0=float((d["q"][1] - d["q"][0]) / DT))


def _idim_axis():
    return vj.set_params(vj.valve_from_dict({"preset": "emps", "friction": "coulomb"}),
                         {k: R.EMPS_IDIM[k] for k in ("M", "Fv", "Fc", "offset", "gtau")})


def _synthetic(params, seg, seed, noise_u=0.02, pulse=None):
    """A record the reference makes: its closed loop from the real q_ref of `seg`, measured with
    encoder quantisation (5e-8 m) and white noise on u (V)."""
    d = _segment(*seg)
    sim = R.emps_closed_loop(params, d["t"], d["q_ref"], pulse_V=pulse, **_start(d))
    rng = np.random.default_rng(seed)
    q = np.round(sim.q / 5e-8) * 5e-8
    u = sim.u + noise_u * rng.standard_normal(sim.u.shape)
    return vj.closed_loop_log_from_arrays(d["t"], d["q_ref"], q, u, pulse, path=f"<reference seed {seed}>")


def test_closed_loop_matches_the_reference_and_the_published_errors():
    d = _segment(0.0, 8.0)
    ref = R.emps_closed_loop(None, d["t"], d["q_ref"], **_start(d))
    sol = vj.simulate_closed_loop(_idim_axis(), d["t"], d["q_ref"], **_start(d))
    assert int(sol.status) == 0
    assert R.relerr_pct(ref.u, np.asarray(sol.u)) < 0.1  # measured 0.046 % on the full record
    assert R.relerr_pct(ref.q, np.asarray(sol.q)) < 1e-4
    # both near the published closed-loop errors of these parameters (position 0.0138 %, force 5.85 %)
    assert R.relerr_pct(d["q"], np.asarray(sol.q)) < 0.0138
    assert 3.0 < R.relerr_pct(d["u"], np.asarray(sol.u)) < 5.85


def test_lugre_closed_loop_matches_the_reference():
    d = _segment(2.0, 4.0)
    p = {**R.EMPS_IDIM, "Fs": 25.0, "vs": 0.005, "sigma0": 3e5, "sigma1": 2e3}
    ref = R.emps_closed_loop(p, d["t"], d["q_ref"], friction="lugre", **_start(d))
    ax = vj.set_params(vj.valve_from_dict({"preset": "emps", "friction": "lugre"}),
                       {k: p[k] for k in ("M", "Fv", "Fc", "offset", "Fs", "vs", "sigma0", "sigma1")})
    sol = vj.simulate_closed_loop(ax, d["t"], d["q_ref"], **_start(d))
    assert R.relerr_pct(ref.u, np.asarray(sol.u)) < 0.05
    assert R.relerr_pct(ref.q, np.asarray(sol.q)) < 1e-4


def test_closed_loop_forward_derivative_matches_finite_differences():
    d = _segment(5.0, 6.5)
    ax = vj.valve_from_dict({"preset": "emps", "friction": "lugre"})
    names = ("M", "Fv", "Fc", "sigma1")

    def f(p):
        a = vj.set_params(ax, dict(zip(names, p)))
        return jnp.sum(vj.simulate_closed_loop(a, d["t"], d["q_ref"], **_start(d)).u ** 2)

    p0 = jnp.array([vj.get_param(ax, n) for n in names], dtype=float)
    g = jax.jacfwd(f)(p0)
    fd = central_difference(f, p0, 1e-5 * p0)
    assert np.allclose(g, fd, rtol=2e-4), (g, fd)
    assert np.allclose(jax.grad(f)(p0), g, rtol=1e-8)  # reverse mode through the checkpointed scan


@pytest.mark.parametrize("seed", [0, 1])
def test_fit_recovers_random_parameters_of_a_reference_record(seed):
    rng = np.random.default_rng([14, seed])
    truth = dict(M=float(rng.uniform(60, 140)), Fv=float(rng.uniform(100, 300)), Fc=float(rng.uniform(10, 30)),
                 offset=float(rng.uniform(-5, 5)))
    a = float(rng.uniform(0.0, 14.0))
    rec = _synthetic(truth, (a, a + 6.0), seed)
    ax0 = vj.valve_from_dict({"preset": "emps", "friction": "coulomb"})  # the rough preset: never the truth
    assert all(abs(float(vj.get_param(ax0, k)) - v) > 0.05 * abs(v) for k, v in truth.items() if k != "offset")
    res = vj.fit_closed_loop(ax0, rec)
    for k, v in truth.items():
        assert abs(res.values[k] - v) <= max(3 * res.stderr[k], 0.02 * abs(v)), (k, res.values[k], v, res.stderr[k])
        assert abs(res.values[k] - v) <= 0.05 * max(abs(v), 5.0), (k, res.values[k], v)
    assert res.status == "ok", res.status_reason  # the model is right: cost at the noise floor


def test_fit_of_the_real_record_lands_near_the_published_estimates():
    """The real record (first 8 s) from the rough preset: output error and the benchmark's inverse-dynamics
    least squares are different estimators, so only closeness is expected; the model is known to miss
    something (status suspect, pointing to diagnose)."""
    d = _segment(0.0, 8.0)
    rec = vj.closed_loop_log_from_arrays(d["t"], d["q_ref"], d["q"], d["u"], path="emps[0:8 s]")
    res = vj.fit_closed_loop(vj.valve_from_dict({"preset": "emps", "friction": "coulomb"}), rec)
    assert abs(res.values["M"] - R.EMPS_IDIM["M"]) < 0.03 * R.EMPS_IDIM["M"]
    assert abs(res.values["Fc"] - R.EMPS_IDIM["Fc"]) < 0.1 * R.EMPS_IDIM["Fc"]
    assert abs(res.values["Fv"] - R.EMPS_IDIM["Fv"]) < 0.15 * R.EMPS_IDIM["Fv"]
    assert res.relerr_pct[0]["u"] < 4.6  # the published parameters: 4.46 % on this part
    assert res.status == "suspect" and "diagnose" in res.status_reason


def test_diagnosis_names_a_hidden_directional_viscous_and_nothing_on_a_null_record():
    """The reference's own direction-dependent viscous friction (Fv +- dFv, exact sticking Coulomb law), at a
    random strength; and a record without it. The diagnosis starts from the Coulomb + viscous fit."""
    rng = np.random.default_rng(1414)
    truth = dict(M=float(rng.uniform(80, 120)), Fv=float(rng.uniform(150, 250)), Fc=float(rng.uniform(15, 25)),
                 offset=float(rng.uniform(-4, 4)))
    dfv = float(rng.uniform(20, 50)) * rng.choice([-1, 1])
    ax0 = vj.valve_from_dict({"preset": "emps", "friction": "coulomb"})
    hidden = _synthetic({**truth, "dFv": dfv}, (0.0, 5.0), 7)
    dg = vj.diagnose_closed_loop(vj.fit_closed_loop(ax0, hidden), hidden)
    assert dg.verdict == "directional_viscous", dg.ranking
    assert dg.verdict_kind == "supported", dg.remaining
    got = dg.ranking[0]["values"]["directional_viscous.dFv"]
    assert abs(got - dfv) < 0.1 * abs(dfv), (got, dfv)
    null = _synthetic(truth, (0.0, 5.0), 8)
    dn = vj.diagnose_closed_loop(vj.fit_closed_loop(ax0, null), null)
    assert dn.verdict is None and dn.verdict_kind == "none", dn.ranking


def _run(*args):
    return subprocess.run([sys.executable, "-m", "valvejax", *args], capture_output=True, text=True, timeout=600)


def test_cli_identify_then_compare_a_record_with_a_pulse(tmp_path):
    """The contract's commands: identify a record with the emps valve file (nothing else set), then compare
    another record, one with a pulse_V column, with the fitted file; the relative errors in comparison.json
    are those of an independent computation."""
    d = _segment(0.0, 5.0)
    log = tmp_path / "emps_part.csv"
    np.savetxt(log, np.column_stack([d["t"], d["q_ref"], d["q"], d["u"]]), delimiter=",", header="t,q_ref,q,u",
               comments="", fmt="%.10g")
    vf = tmp_path / "emps.json"
    vf.write_text(json.dumps({"preset": "emps", "friction": "coulomb", "params": {},
                              "controller": {"kind": "pd_velocity", "kp": 160.18, "kv": 243.45, "u_max": 10.0,
                                             "dt": 0.001, "position_filter": [0.5, 0.5]}}))
    p = _run("identify", str(log), "--valve", str(vf), "--out", str(tmp_path / "id"))
    assert p.returncode == 0, p.stderr[-2000:]
    fitted = tmp_path / "id" / "emps_part.csv.valve.json"
    doc = json.loads(fitted.read_text())
    assert doc["preset"] == "emps" and set(doc["identification"]["fitted"]) == {"M", "Fv", "offset", "Fc"}
    summary = (tmp_path / "id" / "summary.csv").read_text()
    assert "relerr_u_pct" in summary and ",suspect," in summary
    # another record, with a pulse on the controller output, made by the reference from the fitted values
    e = _segment(10.0, 14.0)
    pulse = np.where((e["t"] > 11.0) & (e["t"] < 11.2), 1.5, 0.0)
    pars = {k: doc["params"][k] for k in ("M", "Fv", "Fc", "offset", "gtau")}
    sim = R.emps_closed_loop(pars, e["t"], e["q_ref"], pulse_V=pulse, **_start(e))
    other = tmp_path / "other.csv"
    np.savetxt(other, np.column_stack([e["t"], e["q_ref"], e["q"], e["u"], pulse]), delimiter=",",
               header="t,q_ref,q,u,pulse_V", comments="", fmt="%.10g")
    p = _run("compare", str(other), "--valve", str(fitted), "--out", str(tmp_path / "cmp"))
    assert p.returncode == 0, p.stderr[-2000:]
    c = json.loads((tmp_path / "cmp" / "comparison.json").read_text())
    assert abs(c["relerr_pct"]["u"] - R.relerr_pct(e["u"], sim.u)) < 0.01 * R.relerr_pct(e["u"], sim.u) + 0.05
    assert abs(c["relerr_pct"]["q"] - R.relerr_pct(e["q"], sim.q)) < 0.05 * R.relerr_pct(e["q"], sim.q) + 1e-4


def test_bad_closed_loop_inputs_name_the_file_row_and_key(tmp_path):
    t = np.arange(50) * DT
    t[20] += 0.3 * DT
    log = tmp_path / "uneven.csv"
    np.savetxt(log, np.column_stack([t, 0 * t, 0 * t, 0 * t]), delimiter=",", header="t,q_ref,q,u", comments="")
    with pytest.raises(vj.LogError, match=r"uneven.csv: column 't', row 2[01]"):
        vj.read_log(log)
    with pytest.raises(vj.ValveFileError, match="controller: 'kp'"):
        vj.valve_from_dict({"preset": "emps", "controller": {"kp": -1}}, source="bad.json")
    with pytest.raises(vj.ValveFileError, match="controller.*unknown key"):
        vj.valve_from_dict({"preset": "emps", "controller": {"kd": 1}}, source="bad.json")
    rec = vj.closed_loop_log_from_arrays(np.arange(100) * 2e-3, np.zeros(100), np.zeros(100), np.ones(100))
    with pytest.raises(vj.ValvejaxError, match="sampled every 0.002 s but the controller runs every dt = 0.001"):
        vj.fit_closed_loop(vj.emps("coulomb"), rec)


@pytest.mark.slow  # ~1 min: four closed-loop fits in a fresh process
def test_cli_diagnose_on_the_real_record_names_the_direction_dependent_viscous_friction(tmp_path):
    d = _segment(0.0, 8.0)
    log = tmp_path / "emps8.csv"
    np.savetxt(log, np.column_stack([d["t"], d["q_ref"], d["q"], d["u"]]), delimiter=",", header="t,q_ref,q,u",
               comments="", fmt="%.10g")
    vf = tmp_path / "cv.json"
    vf.write_text(json.dumps({"preset": "emps", "friction": "coulomb"}))
    assert _run("identify", str(log), "--valve", str(vf), "--out", str(tmp_path / "id")).returncode == 0
    p = _run("diagnose", str(log), "--valve", str(tmp_path / "id" / "emps8.csv.valve.json"), "--out",
             str(tmp_path / "dg"))
    assert p.returncode == 0, p.stderr[-2000:]
    dg = json.loads((tmp_path / "dg" / "diagnosis.json").read_text())
    assert dg["verdict"] == "directional_viscous" and dg["verdict_kind"] in ("partial", "supported")
    assert dg["ranking"][0]["nrmse_after"] < dg["ranking"][0]["nrmse_before"]
    fitted = json.loads((tmp_path / "dg" / "diagnosed.valve.json").read_text())
    assert "directional_viscous" in fitted["effects"]
