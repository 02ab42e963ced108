"""The lean Tsit5 loop (valvejax/_tsit5_loop.py) against diffrax's own
`diffeqsolve` with the same tableau, controller rule and tolerances."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import valvejax as vj
from valvejax._solve import tsit5 as L


def _both(drive, fs=1000.0, **kw):
    vl = vj.thesis()
    a = vj.simulate(vl, drive, fs=fs, method=vj.Adaptive(engine="lean", **kw))
    b = vj.simulate(vl, drive, fs=fs, method=vj.Adaptive(engine="diffeqsolve", **kw))
    return a, b


@pytest.mark.parametrize("fs", [1000.0, 250.0, 5000.0])
def test_lean_matches_diffeqsolve_on_a_ramp(fs):
    a, b = _both(vj.VoltageDrive(vj.thesis_sim(scale=0.1)), fs=fs)
    span = np.ptp(np.asarray(b.q))
    assert np.max(np.abs(np.asarray(a.q) - np.asarray(b.q))) < 1e-4 * span
    assert abs(int(a.n_steps) - int(b.n_steps)) < 0.1 * int(b.n_steps)


def test_lean_matches_diffeqsolve_across_command_jumps():
    # steps up and down: the vector field jumps at each corner
    cmd = vj.staircase([0.0, 4.0, 8.0, 2.0], hold=0.15)
    a, b = _both(vj.VoltageDrive(cmd), fs=2000.0)
    span = np.ptp(np.asarray(b.q))
    assert np.max(np.abs(np.asarray(a.q) - np.asarray(b.q))) < 1e-4 * span


def test_dense_output_is_diffrax_interpolation():
    f = lambda t, y: jnp.stack([y[1], -25.0 * y[0]])
    y0 = jnp.array([1.0, 0.0])
    y1, err, hk, f1 = L.tsit5_step(f, 0.0, y0, f(0.0, y0), 0.05)
    theta = jnp.linspace(0.0, 1.0, 7)
    ours = L.tsit5_dense(theta, y0, hk)
    import diffrax as dfx

    interp = dfx.Tsit5.interpolation_cls(t0=0.0, t1=0.05, y0=y0, y1=y1, k=hk)
    ref = jax.vmap(interp.evaluate)(theta * 0.05)
    np.testing.assert_allclose(np.asarray(ours), np.asarray(ref), rtol=1e-13, atol=1e-15)
    exact = np.stack([np.cos(5 * theta * 0.05), -5 * np.sin(5 * theta * 0.05)], 1)
    assert np.max(np.abs(np.asarray(ours) - exact)) < 2e-6  # 5th order, h omega = 0.25


def test_lean_reports_max_steps_and_nonfinite():
    vl = vj.thesis()
    drive = vj.VoltageDrive(vj.thesis_sim(scale=0.05))
    sol = vj.simulate(vl, drive, fs=500.0, method=vj.Adaptive(max_steps=10), throw=False)
    assert int(sol.status) == 1
    bad = vj.set_params(vl, {"m": -0.4})
    sol = vj.simulate(bad, drive, fs=500.0, throw=False)
    assert int(sol.status) != 0

# Forward-mode derivatives through the default (lean) engine are checked against
# finite differences of tight solves in tests/test_gradients.py.


def test_lean_writes_the_last_sample_when_its_time_rounds_past_the_end():
    # ts = arange(1901) / 1000: t0 + 1900 (t1 - t0) / 1900 is one ulp above t1 = 1.9, so the last sample
    # was never reached by the loop's steps and stayed 0 (an adaptive simulation of a log ended in a zero)
    ts = np.arange(1901) / 1000.0
    h = (ts[-1] - ts[0]) / (ts.shape[0] - 1)
    assert ts[0] + (ts.shape[0] - 1) * h > ts[-1]  # the case this test is about
    drive = vj.VoltageDrive(vj.PiecewiseLinear([0.0, 0.5, 3.0], [0.0, 0.0, 8.0]))
    vl = vj.thesis()
    a = vj.simulate(vl, drive, ts=ts, method=vj.Adaptive(engine="lean", rtol=1e-10, atol=1e-10))
    b = vj.simulate(vl, drive, ts=ts, method=vj.Adaptive(engine="diffeqsolve", rtol=1e-10, atol=1e-10))
    i_a, i_b = np.asarray(a.i), np.asarray(b.i)
    assert i_b[-1] > 0.02  # the coil carries current at t1
    np.testing.assert_allclose(i_a, i_b, rtol=0, atol=1e-9 * i_b[-1] + 1e-12)
