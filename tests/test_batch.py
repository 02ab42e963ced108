"""Batched fitting (valvejax.batch): same answers as fitting log by log, and
one bad element does not stop the others."""

import jax.numpy as jnp
import numpy as np
import pytest

import valvejax as vj
from valvejax import batch, identify

NAMES = ("Fc", "Fs")
FS = 200.0


def _logs(n=3, scale=0.1, fs=FS):
    out = []
    for s in range(n):
        truth = vj.set_params(vj.thesis(), {"Fc": 0.11 + 0.01 * s, "Fs": 0.24 + 0.01 * s})
        out.append(vj.synthetic_log(truth, vj.thesis_exp(scale=scale), fs=fs, noise_i_A=2e-5, noise_y=0.03,
                                    seed=s, path=f"log{s}.csv"))
    return out


@pytest.fixture(scope="module")
def logs():
    return _logs()


def test_structure_key_groups_equal_length_logs(logs):
    v = vj.thesis()
    p = [identify.make_problem(v, [lg], NAMES) for lg in logs]
    other = identify.make_problem(v, [_logs(1, scale=0.12)[0]], NAMES)
    assert batch._structure_key(p[0]) == batch._structure_key(p[1]) == batch._structure_key(p[2])
    assert batch._structure_key(p[0]) != batch._structure_key(other)
    b, s = batch.stack_problems(p)
    assert b.ys[0].shape == (3,) + p[0].ys[0].shape  # the data differ: batched
    assert b.valve is None or all(x is None for x in __import__("jax").tree.leaves(b.valve))  # the valve is shared


def test_batched_fit_equals_one_by_one(logs):
    """A few LM iterations from the same start: the vmapped solve follows the
    same path as `fit` on each log (float rounding only)."""
    kw = dict(multistart=0, max_iter=4)
    many = batch.fit_many(vj.thesis(), logs, NAMES, **kw)
    assert all(isinstance(r, vj.FitResult) for r in many)
    for lg, rb in zip(logs, many):
        rs = vj.fit(vj.thesis(), lg, NAMES, **kw)
        assert rb.n_iter == rs.n_iter
        for n in NAMES:
            assert rb.values[n] == pytest.approx(rs.values[n], rel=1e-7)
            assert rb.stderr[n] == pytest.approx(rs.stderr[n], rel=1e-4)
        assert rb.cost == pytest.approx(rs.cost, rel=1e-7)
        assert rb.fit_pct[0] == pytest.approx(rs.fit_pct[0], abs=1e-6)
        assert rb.initial == rs.initial
    # the logs differ, so must the fits
    assert len({round(r.values["Fc"], 6) for r in many}) == 3


def test_bad_element_is_reported_and_the_others_finish(logs):
    """An element whose model blows up at its start (sigma0 = 1e9 makes the
    fixed-step RK4 of a dither log unstable) comes back with its own status
    (6, model failed at the start), the others as if solved alone; an
    unusable log comes back as its exception."""
    v = vj.thesis()
    dl = [vj.synthetic_log(vj.set_params(v, {"Fc": 0.12, "Fs": 0.25}), vj.thesis_exp(scale=0.1), fs=500.0,
                           noise_i_A=2e-5, noise_y=0.03, seed=s, dither=vj.SineDither(3.0, 50.0)) for s in range(3)]
    names = ("Fc", "Fs", "sigma0")
    probs = [identify.make_problem(v, [lg], names) for lg in dl]
    assert isinstance(vj.logs.log_method(dl[0]), vj.FixedStep)
    th0 = [np.concatenate([p.transform.to_theta([0.12, 0.25, s0]), [0.0]])
           for p, s0 in zip(probs, (1e5, 1e9, 1.2e5))]
    sts = batch._run_chunk(probs, th0, 2, 1e-6, 1e-8, 1e-10, ())
    assert int(sts[1].code) == 6 and not np.isfinite(float(sts[1].cost))
    for k in (0, 2):
        alone = identify._lm_solve(probs[k], jnp.asarray(th0[k]), 2, 1e-6, 1e-8, 1e-10)
        assert int(sts[k].code) == int(alone.code) and np.isfinite(float(alone.cost))
        np.testing.assert_allclose(np.asarray(sts[k].theta), np.asarray(alone.theta), rtol=1e-8)

    p_log = vj.log_from_arrays(logs[0].t, logs[0].u, logs[0].y, i=logs[0].i, output="p", path="pressure.csv")
    res = batch.fit_many(v, [logs[0], p_log, "not a log"], NAMES, multistart=0, max_iter=3)
    assert isinstance(res[0], vj.FitResult) and np.isfinite(res[0].cost)
    assert isinstance(res[1], ValueError) and "pressure.csv" in str(res[1])
    assert isinstance(res[2], TypeError)
    assert {1, 2} <= set(batch.failed(res))
