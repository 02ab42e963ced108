"""Batched fitting (valvejax.batch): same answers as fitting log by log, and
one bad element does not stop the others."""

import os

import jax.numpy as jnp
import numpy as np
import pytest

import valvejax as vj
from valvejax._fit import batch as _fbatch
from valvejax._fit import lm as _flm
from valvejax._fit import problem as _fproblem

NAMES = ("Fc", "Fs")
FS = 200.0


def _logs(n=3, scale=0.1, fs=FS, stretch=0.0):
    out = []
    for s in range(n):
        truth = vj.set_params(vj.thesis(), {"Fc": 0.11 + 0.01 * s, "Fs": 0.24 + 0.01 * s})
        out.append(vj.synthetic_log(truth, vj.thesis_exp(scale=scale * (1 + stretch * s)), fs=fs, noise_i_A=2e-5,
                                    noise_y=0.03, seed=s, path=f"log{s}.csv"))
    return out


@pytest.fixture(scope="module")
def logs():
    """Three logs of three lengths (601, 619, 637 samples) that pad to one (`bucket_length`: 640)."""
    return _logs(stretch=0.03)


KW = dict(multistart=0, max_iter=4)  # one set of LM settings: the tests share their compilations
LM = (4, 1e-6, 1e-8, 1e-10, 0.05)  # max_iter, ftol, xtol, gtol, se_tol as fit uses them with KW


def test_structure_key_groups_logs_of_one_padded_length(logs):
    """Logs of different lengths differ in structure; padded to their `bucket_length` they share it (and
    one batch), with the same residual, Jacobian and noise floor on their own samples and zero rows after."""
    v = vj.thesis()
    assert [lg.n for lg in logs] == [601, 619, 637]
    assert {_fproblem.bucket_length(lg.n) for lg in logs} == {640}
    p = [_fproblem.make_problem(v, [lg], NAMES) for lg in logs]
    q = [_fproblem.pad_problem(pr) for pr in p]
    assert len({_fproblem.structure_key(pr) for pr in p}) == 3
    assert _fproblem.structure_key(q[0]) == _fproblem.structure_key(q[1]) == _fproblem.structure_key(q[2])
    lg = logs[0]
    short = vj.log_from_arrays(lg.t[:-100], lg.u[:-100], lg.y[:-100], i=lg.i[:-100], path="short.csv")
    assert _fproblem.structure_key(_fproblem.pad_problem(_fproblem.make_problem(v, [short], NAMES))) != \
        _fproblem.structure_key(q[0])  # 501 samples: padded to 512
    b, _ = _fproblem.stack_problems(q)
    assert b.ys[0].shape == (3, 640)
    np.testing.assert_array_equal(np.asarray(b.ys[0][1])[:619], np.asarray(p[1].ys[0]))
    th = jnp.asarray(np.concatenate([p[2].transform.to_theta([0.12, 0.25]), [0.01]]))
    r, J = (np.asarray(x) for x in _fproblem.residual_and_jacobian(p[2], th))
    rq, Jq = (np.asarray(x) for x in _fproblem.residual_and_jacobian(q[2], th))
    rows = _fproblem.real_rows(q[2])
    assert rows.tolist() == list(range(637))
    np.testing.assert_array_equal(rq[rows], r)
    np.testing.assert_array_equal(Jq[rows], J)
    assert np.all(rq[637:] == 0) and np.all(Jq[637:] == 0)
    assert _fproblem.noise_floor(q[2]) == _fproblem.noise_floor(p[2]) > 0
    assert float(_fproblem.profiled_cost(q[2], th[:2])) == pytest.approx(float(_fproblem.profiled_cost(p[2], th[:2])),
                                                                         rel=1e-12)


def test_batched_fit_equals_one_by_one(logs, monkeypatch):
    """A few LM iterations from the same start: the vmapped solve of the three
    logs padded to one length follows the same path as the unbatched,
    unpadded one on each log, and as `fit` (float rounding only)."""
    sizes, run_chunk = [], _fbatch._run_chunk
    monkeypatch.setattr(_fbatch, "_run_chunk", lambda probs, *a, **k: sizes.append(len(probs)) or run_chunk(probs, *a, **k))
    many = vj.fit_many(vj.thesis(), logs, NAMES, **KW)
    assert sizes and set(sizes) == {3}  # every LM round: the three logs in one batch
    sizes.clear()
    ones = vj.fit_many(vj.thesis(), logs[:1], NAMES, batch=False, **KW)  # (each length compiles its own
    # unpadded programs: the log padded most in the batch, 601 samples to 640, is enough)
    assert set(sizes) == {1}
    assert all(isinstance(r, vj.FitResult) for r in many + ones)
    ref = vj.fit(vj.thesis(), logs[0], NAMES, pad=False, **KW)  # (the programs of ones[0])
    for rb, rs in [(many[0], ref), (many[0], ones[0])]:
        assert rb.n_iter == rs.n_iter
        for n in NAMES:
            assert rb.values[n] == pytest.approx(rs.values[n], rel=1e-7)
            assert rb.stderr[n] == pytest.approx(rs.stderr[n], rel=1e-4)
        assert rb.cost == pytest.approx(rs.cost, rel=1e-7)
        assert rb.fit_pct[0] == pytest.approx(rs.fit_pct[0], abs=1e-6)
        assert rb.initial == rs.initial
    assert len({round(r.values["Fc"], 6) for r in many}) == 3  # the logs differ, so must the fits


def test_bad_element_is_reported_and_the_others_finish(logs):
    """An element whose model blows up at its start (its valve has sigma0 =
    1e9, where the fixed-step RK4 of the fit is unstable) comes back with its
    own status (6, model failed at the start), the others as if solved
    alone; an unusable log comes back as its exception."""
    v = vj.thesis()
    probs = [_fproblem.pad_problem(_fproblem.make_problem(vj.set_params(v, {"sigma0": 1e9}) if k == 1 else v, [lg],
                                                          NAMES)) for k, lg in enumerate(logs)]
    assert isinstance(probs[0].methods[0], vj.FixedStep)
    th0 = [np.concatenate([p.transform.to_theta([0.12, 0.25]), [0.0]]) for p in probs]
    sts = _fbatch._run_chunk(probs, th0, *LM[:4], (), LM[4])
    assert int(sts[1].code) == 6 and not np.isfinite(float(sts[1].cost))
    for k in (0, 2):
        alone = _flm.lm_solve(_fproblem.dynamic(probs[k]), jnp.asarray(th0[k]), *LM)
        assert int(sts[k].code) == int(alone.code) and np.isfinite(float(alone.cost))
        np.testing.assert_allclose(np.asarray(sts[k].theta), np.asarray(alone.theta), rtol=1e-8)

    p_log = vj.log_from_arrays(logs[0].t, logs[0].u, logs[0].y, i=logs[0].i, output="p", path="pressure.csv")
    res = vj.fit_many(v, [logs[0], p_log, "not a log"], NAMES, **KW)
    assert isinstance(res[0], vj.FitResult) and np.isfinite(res[0].cost)
    assert isinstance(res[1], ValueError) and "pressure.csv" in str(res[1])
    assert isinstance(res[2], TypeError)
    assert {1, 2} <= set(_fbatch.failed(res))


def test_cli_identify_fits_equal_length_logs_as_a_batch(logs, tmp_path, capsys):
    """`valvejax identify` runs the good logs through fit_many (one batch of
    three), reports the bad one and writes every result."""
    import csv

    from valvejax._cli.main import main

    paths = []
    for k, lg in enumerate(logs):
        paths.append(str(tmp_path / f"log{k}.csv"))
        vj.write_log(paths[-1], lg)
    (tmp_path / "bad.csv").write_text("t,u,i,q\n0,0,0,0\n0.01,x,0,0\n")
    paths.insert(1, str(tmp_path / "bad.csv"))
    out = tmp_path / "out"
    rc = main(["identify", *paths, "--fit", "Fc,Fs", "--max-iter", "4", "--multistart", "0", "--out", str(out),
               "--quiet"])
    assert rc == 1
    assert "bad.csv: skipped" in capsys.readouterr().err
    with open(out / "summary.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert [os.path.basename(r["log"]) for r in rows] == ["log0.csv", "bad.csv", "log1.csv", "log2.csv"]
    assert rows[1]["status"] == "failed" and rows[1]["status_reason"] and not rows[1]["Fc"]
    direct = vj.fit_many(vj.thesis(), [vj.read_log(p) for p in paths[:1]], NAMES, **KW)[0]
    assert float(rows[0]["Fc"]) == pytest.approx(direct.values["Fc"], rel=1e-5)
    for p in (paths[0], paths[2], paths[3]):
        assert vj.load_valve(out / (os.path.basename(p) + ".valve.json")) is not None
