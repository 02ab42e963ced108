"""Protocols, dither and PWM."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import valvejax as vj
from helpers import thesis_valve


def test_thesis_protocols_follow_contract():
    s = vj.thesis_sim()
    assert s.t1 == 15.0 and s.corners == (5.0, 7.5, 12.5)
    assert [float(s(t)) for t in (0.0, 2.5, 5.0, 6.0, 10.0, 14.0)] == [0.0, 6.0, 12.0, 12.0, 6.0, 0.0]
    e = vj.thesis_exp()
    assert e.t1 == 30.0 and e.corners == (5.0, 10.0, 20.0, 25.0)
    assert [float(e(t)) for t in (2.0, 7.5, 15.0, 22.5, 27.0)] == [0.0, 6.0, 12.0, 6.0, 0.0]


def test_step_is_a_declared_jump():
    st = vj.step(2.0, 0.01, 0.1)
    assert st.corners == (0.01,)
    assert float(st(0.00999)) == 0.0 and float(st(0.01)) == 2.0


def test_protocol_parser():
    assert vj.protocol("step:4").t1 == 0.1
    assert float(vj.protocol("sine:6:1:10:2")(0.025)) == pytest.approx(7.0)
    assert vj.protocol("staircase:0,2,4:0.1").t1 == pytest.approx(0.3)
    with pytest.raises(ValueError, match="unknown protocol"):
        vj.protocol("ramp")
    with pytest.raises(ValueError, match="bad protocol"):
        vj.protocol("sine:1:2")


def test_dither_units():
    d = vj.SineDither(5.0, 100.0)
    assert float(d(1 / 400.0)) == pytest.approx(0.6)  # 5 % of 12 V at the crest


def test_fourier_pwm_mean_is_duty_times_supply():
    p = vj.FourierPWM(frequency_hz=200.0)
    t = jnp.linspace(0, 1 / 200.0, 2001)[:-1]
    for u in (1.5, 6.0, 10.0):
        m = float(jnp.mean(jax.vmap(lambda tt: p(tt, u))(t)))
        assert m == pytest.approx(u, rel=1e-6)


def test_switched_pwm_current_ripple_matches_rl_formula_and_falls_with_frequency():
    """Coil current ripple under a switched PWM vs the RL formula (thesis 5.1)."""
    vl = thesis_valve(friction=vj.NoFriction())
    vl = vj.set_params(vl, {"alpha": 1e-3})  # decouple the back-EMF
    ripples = []
    for f in (100.0, 200.0, 400.0):
        drive = vj.VoltageDrive(vj.PiecewiseLinear((0.0, 0.1), jnp.asarray([3.0, 3.0])),
                                pwm=vj.SwitchedPWM(frequency_hz=f))
        sol = vj.simulate(vl, drive, fs=20000.0, method=vj.FixedStep(1e-6))
        i = np.asarray(sol.i)[np.asarray(sol.ts) > 0.06]
        pp = i.max() - i.min()
        ref = float(vj.pwm_ripple_amplitude(0.25, f, 100.0, 0.1))
        assert pp == pytest.approx(ref, rel=0.05)
        ripples.append(pp)
    assert ripples[0] > ripples[1] > ripples[2]


def test_fourier_pwm_reproduces_switched_ripple():
    vl = vj.set_params(thesis_valve(friction=vj.NoFriction()), {"alpha": 1e-3})
    cmd = vj.PiecewiseLinear((0.0, 0.1), jnp.asarray([6.0, 6.0]))
    out = []
    for pwm, m in ((vj.SwitchedPWM(frequency_hz=150.0), vj.FixedStep(1e-6)),
                   (vj.FourierPWM(frequency_hz=150.0, n_harmonics=24), vj.FixedStep(1e-5))):
        sol = vj.simulate(vl, vj.VoltageDrive(cmd, pwm=pwm), fs=20000.0, method=m)
        i = np.asarray(sol.i)[np.asarray(sol.ts) > 0.06]
        out.append(i.max() - i.min())
    assert out[1] == pytest.approx(out[0], rel=0.05)


@pytest.mark.parametrize("kind", ["uniform", "short_last", "uneven"])
def test_sampled_interval_lookup_matches_numpy_interp(kind):
    from valvejax._signals import interp_linear, is_gridded

    rng = np.random.default_rng(1)
    ts = {"uniform": np.arange(200) / 100.0,
          "short_last": np.append(np.arange(199) / 100.0, 1.9837),
          "uneven": np.sort(rng.uniform(0.0, 2.0, 200))}[kind]
    ys = rng.normal(size=len(ts))
    assert is_gridded(ts) == (kind != "uneven")
    tq = np.linspace(-0.5, 2.5, 4001)
    got = jax.vmap(lambda t: vj.Sampled(ts, ys)(t))(jnp.asarray(tq))
    np.testing.assert_allclose(np.asarray(got), np.interp(tq, ts, ys), rtol=0, atol=1e-12)
    both = [jax.vmap(lambda t: interp_linear(jnp.asarray(ts), jnp.asarray(ys), t, g))(jnp.asarray(tq))
            for g in (False, is_gridded(ts))]
    np.testing.assert_allclose(np.asarray(both[0]), np.asarray(both[1]), rtol=0, atol=1e-12)


def test_log_spline_lookup_matches_scipy():
    from scipy.interpolate import CubicSpline

    from valvejax import Spline

    ts = np.append(np.arange(0, 2.0, 0.05), 2.013)  # a log's knots with its last sample appended
    ys = np.sin(3 * ts)
    sp = Spline.through(ts, ys)
    assert sp.gridded
    tq = np.linspace(0.0, 2.013, 3001)
    got = np.asarray(jax.vmap(sp)(jnp.asarray(tq)))
    np.testing.assert_allclose(got, CubicSpline(ts, ys)(tq), rtol=0, atol=1e-12)


def test_padded_signals_keep_their_values_and_hold_the_last_one():
    """`LogSignal.padded` / `Spline.padded` (the batched fit's length padding): the same values up to the
    last knot (against SciPy's spline and NumPy's interp), the last value held on the added knots."""
    from scipy.interpolate import CubicSpline

    from valvejax import LogSignal, Spline

    ts = np.arange(0, 2.0, 0.05)
    ys = np.sin(3 * ts)
    tq = np.linspace(0.0, ts[-1], 2001)
    tail = np.linspace(ts[-1], ts[-1] + 10 * 0.05, 50)
    sp = Spline.through(ts, ys).padded(50, 2.45)
    lsig = LogSignal.of(ts, ys).padded(50, 2.45)
    assert sp.ts.shape == (50,) and sp.coef.shape == (4, 49) and lsig.ts.shape == (50,)
    assert sp.gridded and lsig.gridded and sp.t1 == lsig.t1 == 2.45
    np.testing.assert_allclose(np.asarray(jax.vmap(sp)(jnp.asarray(tq))), CubicSpline(ts, ys)(tq), rtol=0, atol=1e-12)
    np.testing.assert_allclose(np.asarray(jax.vmap(lsig)(jnp.asarray(tq))), np.interp(tq, ts, ys), rtol=0, atol=1e-14)
    np.testing.assert_allclose(np.asarray(jax.vmap(sp)(jnp.asarray(tail))), ys[-1], rtol=0, atol=1e-12)
    np.testing.assert_array_equal(np.asarray(jax.vmap(lsig)(jnp.asarray(tail))), ys[-1])
    with pytest.raises(ValueError, match="cannot pad"):
        LogSignal.of(ts, ys).padded(10, 1.0)
