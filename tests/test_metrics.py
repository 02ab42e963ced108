"""Metrics on signals with known answers, and the differentiable versions
against the exact ones."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from valvejax import _metrics as M

T = np.linspace(0, 15, 15001)
U = np.interp(T, [0, 5, 7.5, 12.5, 15], [0, 12, 12, 0, 0])


def _loop(gap):
    """Output = u shifted down by gap/2 rising and up falling (span 12 + gap)."""
    rising, falling, _ = M.segments(U)
    return U - gap / 2 * rising + gap / 2 * falling


def test_hysteresis_of_a_known_loop():
    y = _loop(1.2)  # 10 % of the 12 span
    assert float(M.hysteresis_pct(T, U, y)) == pytest.approx(1.2 / 13.2 * 100, rel=1e-3)
    assert float(M.mean_gap_pct(T, U, y)) == pytest.approx(1.2 / 13.2 * 100, rel=1e-3)


def test_dither_ripple_is_averaged_out_before_the_gap():
    y = _loop(1.2) + 0.5 * np.sin(2 * np.pi * 100 * T)
    h = float(M.hysteresis_pct(T, U, y, period=0.01))
    assert h == pytest.approx(1.2 / 13.2 * 100, rel=2e-2)


def test_period_average_removes_a_sine_for_any_period():
    for f in (100.0, 137.0):
        y = 3.0 + np.sin(2 * np.pi * f * T)
        ya = np.asarray(M.period_average(T, y, 1 / f))
        assert np.max(np.abs(ya[100:-100] - 3.0)) < 5e-3  # trapezoid error at 7 samples/period


def test_vibration_is_rms_ripple_in_holds_only():
    ripple = 0.12 * np.sin(2 * np.pi * 100 * T)
    y = U + np.where(M.segments(U)[2], ripple, 0.0)
    v = float(M.vibration_pct(T, U, y, period=0.01))
    assert v == pytest.approx(0.12 / np.sqrt(2) / 12.0 * 100, rel=2e-2)
    # slow creep in a hold is not vibration
    creep = U + 0.01 * T
    assert float(M.vibration_pct(T, U, creep, period=0.01)) < 1e-3


def test_smooth_hysteresis_converges_to_exact_and_is_differentiable():
    y = _loop(1.2) * (1 + 0.01 * np.sin(T))
    exact = float(M.hysteresis_pct(T, U, y))
    prev = None
    for tau in (1.0, 0.1, 0.01):
        s = float(M.hysteresis_smooth(T, U, y, tau=tau))
        assert s <= exact + 1e-3
        if prev is not None:
            assert abs(s - exact) <= abs(prev - exact) + 1e-9
        prev = s
    assert abs(prev - exact) < 0.01
    g = jax.grad(lambda yy: M.hysteresis_smooth(T, U, yy))(jnp.asarray(y))
    assert np.all(np.isfinite(np.asarray(g)))


def test_step_metrics_of_a_first_order_response():
    t = np.linspace(0, 1, 100001)
    tau = 0.05
    y = 2 * (1 - np.exp(-t / tau))
    m = M.step_metrics(t, y)
    assert m["rise_time_s"] == pytest.approx(np.log(9) * tau, rel=1e-3)
    assert m["settling_time_s"] == pytest.approx(np.log(50) * tau, rel=1e-3)
    assert m["overshoot_pct"] == pytest.approx(0.0, abs=1e-4)


def test_threshold_of_a_loop_with_dead_band():
    # after the top reversal the output stays until the command fell by 0.6 V (5 %)
    y = np.where(M.segments(U)[1], np.minimum(12.0, U + 0.6), U)
    assert M.threshold_pct(T, U, y) == pytest.approx(5.0 + 1.0, abs=0.2)  # + the 1 % output level


def test_no_falling_branch_is_a_clear_error():
    with pytest.raises(ValueError, match="rising and falling"):
        M.hysteresis_pct(T[:5000], U[:5000], U[:5000])


def test_branch_interpolation_equals_jnp_interp():
    """`metrics._branch` finds indices and weights in NumPy; it must equal jnp.interp of the
    branch sorted by command (ties and a noisy command included)."""
    import jax.numpy as jnp
    import numpy as np

    from valvejax import _metrics as metrics

    rng = np.random.default_rng(0)
    for noisy in (False, True):
        u = np.concatenate([np.linspace(0, 12, 500), np.full(50, 12.0), np.linspace(12, 0, 500)])
        u = u + (0.01 * rng.normal(size=u.size) if noisy else 0.0)
        y = np.cumsum(rng.normal(size=u.size))
        grid = np.linspace(-0.5, 12.5, 181)  # beyond both ends too
        for mask in metrics.segments(u)[:2]:
            idx = np.flatnonzero(mask)
            order = idx[np.argsort(u[idx], kind="stable")]
            ref = np.asarray(jnp.interp(jnp.asarray(grid), jnp.asarray(u[order]), jnp.asarray(y)[order]))
            np.testing.assert_allclose(np.asarray(metrics._branch(u, y, mask, grid)), ref, rtol=0, atol=1e-12)


def test_numpy_inputs_give_numpy_results_equal_to_jax():
    """NumPy in, NumPy out (no eager jnp dispatch), with the values of the jnp path."""
    y = _loop(1.2) + 0.5 * np.sin(2 * np.pi * 100 * T)
    for fn in (M.hysteresis_pct, M.mean_gap_pct):
        a = fn(T, U, y, 0.01)
        b = fn(T, U, jnp.asarray(y), 0.01)
        assert not isinstance(a, jax.Array) and isinstance(b, jax.Array)
        assert float(a) == pytest.approx(float(b), rel=1e-12)
    pa = M.period_average(T, y, 0.01)
    assert isinstance(pa, np.ndarray)
    np.testing.assert_allclose(pa, np.asarray(M.period_average(T, jnp.asarray(y), 0.01)), rtol=1e-12, atol=1e-10)  # cumsum order
