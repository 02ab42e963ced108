"""Smoothed friction models: convergence to the non-smooth laws as the
smoothing scale eps_v -> 0, and LuGre's steady state = the Stribeck curve."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import valvejax as vj
from valvejax._model.smooth import smooth_abs, smooth_sign
from valvejax._solve.methods import output_times
from helpers import thesis_valve

V = np.concatenate([-np.logspace(-7, -2, 60), np.logspace(-7, -2, 60)])


def _exact_stribeck(v, Fc, Fs, vs, s2):
    return (Fc + (Fs - Fc) * np.exp(-((v / vs) ** 2))) * np.sign(v) + s2 * v


@pytest.mark.parametrize("make,exact", [
    (lambda e: vj.Coulomb(Fc=jnp.asarray(0.1), eps_v=e), lambda v: 0.1 * np.sign(v)),
    (lambda e: vj.CoulombViscous(Fc=jnp.asarray(0.1), sigma2=jnp.asarray(0.2), eps_v=e),
     lambda v: 0.1 * np.sign(v) + 0.2 * v),
    (lambda e: vj.Stribeck(Fc=jnp.asarray(0.1), Fs=jnp.asarray(0.2), vs=jnp.asarray(1e-4),
                           sigma2=jnp.asarray(0.2), eps_v=e),
     lambda v: _exact_stribeck(v, 0.1, 0.2, 1e-4, 0.2)),
])
def test_static_models_converge_to_nonsmooth(make, exact):
    """Away from v = 0 (|v| >= 1e-6 m/s) the error falls with eps_v."""
    mask = np.abs(V) >= 1e-6
    errs = []
    for eps in (1e-6, 1e-7, 1e-8, 1e-9):
        fr = make(eps)
        F = np.asarray(jax.vmap(lambda v: fr.force(v, jnp.zeros(0)))(jnp.asarray(V)))
        errs.append(np.max(np.abs(F - exact(V))[mask]))
    assert all(b < a for a, b in zip(errs[:-1], errs[1:]))
    assert errs[-1] < 1e-4 * 0.1


def test_smooth_abs_sign_are_nan_safe_at_zero():
    for f in (smooth_abs, smooth_sign):
        g = jax.grad(f)(0.0, 1e-9)
        h = jax.grad(jax.grad(f))(0.0, 1e-9)
        assert np.isfinite(g) and np.isfinite(h)
    assert float(smooth_abs(0.0, 1e-9)) == 0.0
    assert abs(float(smooth_abs(-3e-3, 1e-9)) - 3e-3) <= 1e-9


def test_lugre_steady_state_is_the_stribeck_curve():
    """At constant v, dz/dt = 0 gives z = g(v) sign(v)/sigma0 and F = the
    Stribeck law (eq. 4 from eq. 5-7)."""
    p = dict(Fc=0.1, Fs=0.2, vs=1e-4, sigma0=1e5, sigma1=470.0, sigma2=0.2)
    fr = vj.LuGre(**{k: jnp.asarray(v) for k, v in p.items()})
    for v in (-3e-4, -5e-5, 2e-5, 1e-4, 1e-3):
        g = p["Fc"] + (p["Fs"] - p["Fc"]) * np.exp(-((v / p["vs"]) ** 2))
        z = jnp.asarray([g * np.sign(v) / p["sigma0"]])
        assert abs(float(fr.state_rhs(v, z)[0])) <= 1.01 * fr.eps_v  # the smoothing error of |v|
        F = float(fr.force(v, z))
        assert abs(F - _exact_stribeck(v, 0.1, 0.2, 1e-4, 0.2)) < 1e-6


def test_lugre_valve_trajectory_converges_as_eps_to_zero():
    """The valve's ramp response with the smoothed |v| converges as eps_v -> 0."""
    ts = output_times(3.0, 500.0)
    drive = vj.VoltageDrive(vj.thesis_sim(scale=0.2))
    base = vj.thesis().friction
    qs = []
    for eps in (1e-6, 1e-7, 1e-8, 1e-9, 1e-10):
        fr = vj.LuGre(Fc=base.Fc, Fs=base.Fs, vs=base.vs, sigma0=base.sigma0, sigma1=base.sigma1,
                      sigma2=base.sigma2, eps_v=eps)
        qs.append(np.asarray(vj.simulate(thesis_valve(friction=fr), drive, ts=ts).q))
    span = np.ptp(qs[-1])
    d = [np.max(np.abs(a - qs[-1])) / span for a in qs[:-1]]
    assert d[0] > d[-1]
    assert d[-1] < 1e-3  # eps 1e-9 (the default) vs 1e-10
