"""Gradients through the solver against central finite differences of
converged solves, in forward mode (jacfwd) and reverse mode (checkpointed)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import valvejax as vj
from valvejax._solve.methods import output_times

from helpers import central_difference

TS = output_times(0.6, 1000.0)
CMD = vj.thesis_sim(scale=0.04)  # 0.6 s ramp up/down


def _loss_model(theta, adjoint="forward", method="auto"):
    """Mean square flow over a short ramp, as a function of (Fc, k, sigma1)."""
    vl = vj.set_params(vj.thesis(), {"Fc": theta[0], "k": theta[1], "sigma1": theta[2]})
    sol = vj.simulate(vl, vj.VoltageDrive(CMD), ts=TS, adjoint=adjoint, method=method, throw=False)
    return jnp.mean(sol.q ** 2)


TS_D = output_times(0.4, 1000.0)
CMD_D = vj.PiecewiseLinear((0.0, 0.4), jnp.asarray([3.0, 9.0]))


def _loss_dither(theta, adjoint="forward", method="auto"):
    """Mean square flow on a dithered 3->9 V ramp, in (amplitude %, frequency Hz).

    A ramp without holds and a small dither: the spool keeps sliding. With
    larger dither (5 %) or holds it sits at the edge of sticking every period
    and the frequency derivative of a sampled loss varies by tens of % with
    the step size (measured: -0.006 .. -0.039 for dt 2.5e-4 .. 2.5e-5 s); issue
    5's loss averages over the dither phase for that reason."""
    d = vj.SineDither(theta[0], theta[1])
    sol = vj.simulate(vj.thesis(), vj.VoltageDrive(CMD_D, d), ts=TS_D, adjoint=adjoint,
                      method=method, throw=False)
    return jnp.mean(sol.q ** 2)


def _fd(f, theta, rel=1e-5):
    """Central differences with a step of `rel` times each coordinate."""
    return central_difference(lambda th: float(f(th)), theta, rel * np.abs(theta))


THETA_M = np.array([0.1, 17000.0, 470.0])
THETA_D = np.array([1.0, 100.0])


def test_model_parameter_gradient_forward_mode_matches_fd():
    """Adaptive Tsit5 + ForwardMode: jacfwd vs FD of tight-tolerance solves."""
    g_ad = np.asarray(jax.jacfwd(lambda th: _loss_model(th))(jnp.asarray(THETA_M)))
    fd_method = vj.Adaptive(rtol=1e-11, atol=1e-11)
    g_fd = _fd(lambda th: _loss_model(jnp.asarray(th), method=fd_method), THETA_M)
    np.testing.assert_allclose(g_ad, g_fd, rtol=2e-3)


def test_dither_gradient_forward_and_reverse_match_fd():
    f = jax.jit(lambda th: _loss_dither(th))
    g_fwd = np.asarray(jax.jacfwd(f)(jnp.asarray(THETA_D)))
    g_rev = np.asarray(jax.grad(lambda th: _loss_dither(th, "reverse"))(jnp.asarray(THETA_D)))
    g_fd = _fd(lambda th: f(jnp.asarray(th)), THETA_D, rel=1e-7)
    np.testing.assert_allclose(g_fwd, g_rev, rtol=1e-8)
    np.testing.assert_allclose(g_fwd, g_fd, rtol=2e-3)
    # and the discrete gradient has converged in the step size
    fine = jax.jit(lambda th: _loss_dither(th, method=vj.FixedStep(5e-5)))
    g_fine = np.asarray(jax.jacfwd(fine)(jnp.asarray(THETA_D)))
    np.testing.assert_allclose(g_fwd[0], g_fine[0], rtol=2e-3)
    np.testing.assert_allclose(g_fwd[1], g_fine[1], rtol=0.15)


@pytest.mark.slow
def test_model_parameter_gradient_reverse_mode_matches_fd():
    """RecursiveCheckpointAdjoint does not differentiate the step-size
    choice, ForwardMode does: both agree with FD to 1e-3."""
    g_r = np.asarray(jax.grad(lambda th: _loss_model(th, "reverse"))(jnp.asarray(THETA_M)))
    fd_method = vj.Adaptive(rtol=1e-11, atol=1e-11)
    g_fd = _fd(lambda th: _loss_model(jnp.asarray(th), method=fd_method), THETA_M)
    np.testing.assert_allclose(g_r, g_fd, rtol=2e-3)


def test_forward_mode_jacobian_through_stick_slip_stays_finite():
    """Regression: while the spool sticks, Tsit5's steps used to grow past its
    stability limit; the state did not notice but the forward-mode tangents
    blew up (1e25+). `stable_dtmax` bounds the step: jacfwd of the flow on
    thesis-exp (with stick-slip events) now matches central differences."""
    drive = vj.VoltageDrive(vj.thesis_exp(scale=0.2))

    def q(Fc, method=vj.Adaptive()):
        vl = vj.set_params(vj.thesis(), {"Fc": Fc})
        return vj.simulate(vl, drive, fs=500.0, method=method, throw=False).q

    J = np.asarray(jax.jacfwd(q)(0.1))
    tight = vj.Adaptive(rtol=1e-10, atol=1e-10)
    fd = central_difference(lambda x: q(float(x[0]), tight), [0.1], 1e-7)[:, 0]
    assert np.all(np.isfinite(J))
    assert np.max(np.abs(J - fd)) < 0.02 * np.max(np.abs(fd))
