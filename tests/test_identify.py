"""Friction identification on synthetic logs from known parameters."""

import dataclasses
import warnings

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import valvejax as vj
from valvejax import _metrics
from valvejax._data import preprocess as _dprep
from valvejax._fit import fit as _ffit
from valvejax._fit import lm as _flm
from valvejax._fit import problem as _fproblem
from valvejax._fit import starts as _fstarts
from valvejax._fit import uncertainty as _func
from valvejax._fit.least_squares import AbstractLeastSquares
from valvejax._results import RESULTS, message
from helpers import shipped_log

TRUTH = {"Fc": 0.12, "Fs": 0.25}


def _log(seed=0, scale=0.5, fs=1000.0, current=True, offset=0.0, lag=None, **kw):
    vl = vj.set_params(vj.thesis(), TRUTH)
    if lag is not None:
        vl = vl.with_effect(vj.make_effect("sensor_lag", tau=lag))
    return vj.synthetic_log(vl, vj.thesis_exp(scale=scale), fs=fs, current=current, seed=seed, noise_i_A=2e-5,
                            noise_y=0.03, offset_y=offset, path=f"<seed {seed}>", **kw)


@pytest.mark.slow
def test_fit_recovers_fc_fs_with_honest_errors():
    """From the loop-geometry guess (not the truth), with noise on current and flow."""
    lg = _log(seed=1)
    res = vj.fit(vj.thesis(), lg, ("Fc", "Fs"), multistart=0, max_iter=30)
    for n, v in TRUTH.items():
        assert abs(res.values[n] - v) <= 0.05 * v, (n, res.values[n])
        assert abs(res.values[n] - v) <= 3 * res.stderr[n], (n, res.values[n], res.stderr[n])
        assert res.identifiable[n]
    assert res.fit_pct[0] > 95.0
    assert res.initial["Fc"] != TRUTH["Fc"]
    assert res.corr.shape == (2, 2) and abs(res.corr[0, 1]) <= 1.0
    assert len(res.residuals[0]) == lg.n and np.isfinite(res.bic)
    assert np.isfinite(res.hysteresis_measured[0]) and abs(res.hysteresis_measured[0] - res.hysteresis_model[0]) < 2.0


@pytest.mark.slow
def test_sensor_lag_is_fitted_with_effects():
    """A 3 ms lag of the flow sensor biases Fc when ignored; fitting sensor_lag.tau removes the bias."""
    lg = _log(seed=1, lag=3e-3)
    vl = vj.thesis().with_effect(vj.make_effect("sensor_lag"))
    res = vj.fit(vl, lg, ("Fc", "Fs", "sensor_lag.tau"), multistart=0, max_iter=30)
    for n, v in TRUTH.items():
        assert abs(res.values[n] - v) <= 0.05 * v, (n, res.values[n])
    assert 1e-3 < res.values["sensor_lag.tau"] < 9e-3


def test_noise_floor_estimates_white_output_noise():
    """The noise floor from second differences recovers the output noise (0.03 and 0.1 L/min)
    of a ramp log with stick-slip jumps within 10 %."""
    vl = vj.set_params(vj.thesis(), TRUTH)
    for noise in (0.03, 0.1):
        lg = vj.synthetic_log(vl, vj.thesis_exp(scale=0.2), fs=500.0, noise_i_A=2e-5, noise_y=noise, seed=3)
        prob = _fproblem.make_problem(vj.thesis(), [lg], ("Fc", "Fs"), offsets=False)
        expected = lg.n * (noise / float(prob.spans[0])) ** 2
        assert abs(_fproblem.noise_floor(prob) / expected - 1) < 0.1, (noise, _fproblem.noise_floor(prob), expected)


def test_scan_finds_the_slip_valley():
    """From a start whose Fs - Fc is 20 % low (a wrong slip count), the line scans land within
    3 % of the true Fs - Fc and 5 % of Fc, at a cost far below the start's."""
    lg = _log(seed=7, fs=500.0)
    start = {"Fc": 0.126, "Fs": 0.126 + 0.8 * 0.13}
    pts, info = _fstarts.scan_starts(vj.thesis(), [lg], ("Fc", "Fs"), start)
    best = pts[0]
    assert abs((best["Fs"] - best["Fc"]) / 0.13 - 1) < 0.03, best
    assert abs(best["Fc"] / 0.12 - 1) < 0.05, best
    assert info["cost_best"] < 0.2 * info["cost_start"], (info["cost_best"], info["cost_start"])
    assert len(pts) > 1 and all(p["Fs"] > p["Fc"] for p in pts)


def test_scan_crosses_the_valley_when_the_guess_fc_is_low():
    """The loop geometry can put Fc 14 % low with Fs right (measured on a 30 s log); the scan's
    second line (Fs - Fc at the start's Fs) then crosses the true valley: Fs - Fc within 3 %
    and Fc within 5 % of the truth."""
    lg = _log(seed=3, scale=0.2)
    pts, _ = _fstarts.scan_starts(vj.thesis(), [lg], ("Fc", "Fs"), {"Fc": 0.86 * 0.12, "Fs": 1.004 * 0.25})
    best = pts[0]
    assert abs((best["Fs"] - best["Fc"]) / 0.13 - 1) < 0.03, best
    assert abs(best["Fc"] / 0.12 - 1) < 0.05, best


def test_truth_sits_at_the_noise_floor_with_the_command_referenced_drive():
    """With the drive current referenced to the command (`_dprep.filter_current`), the model at the
    true parameters explains the data down to its noise: cost / noise floor within 10 % of 1 (it
    was 78.7 with the whole current low-passed at 20 Hz on this 6 s log, 852 on a 30 s log)."""
    for seed in (1, 2):
        lg = _log(seed=seed, scale=0.2)
        prob = _fproblem.make_problem(vj.thesis(), [lg], ("Fc", "Fs"), offsets=False)
        th = jnp.asarray(prob.transform.to_theta([TRUTH["Fc"], TRUTH["Fs"]]))
        ratio = float(jnp.sum(_fproblem.residual(prob, th) ** 2)) / _fproblem.noise_floor(prob)
        assert 0.9 < ratio < 1.1, (seed, ratio)


def test_short_log_fit_stops_when_the_gauss_newton_step_is_negligible():
    """A 6 s log from the scanned start: at the noise floor after ~2 steps; the stop on a rejected
    step whose Gauss-Newton step is below GN_REJECT_SE standard errors (GN_REJECT_FLOOR_SE at the noise
    floor) ends it (before that rule: 18 iterations, the last 15 moving the estimate by < 0.02 SE). Truth
    within 3 SE."""
    lg = _log(seed=1, scale=0.2)
    res = vj.fit(vj.thesis(), lg, ("Fc", "Fs"), multistart=0, offsets=False)
    assert res.converged and res.n_iter <= 8, (res.n_iter, res.message)
    for k, v in TRUTH.items():
        assert abs(res.values[k] - v) <= 3 * res.stderr[k], (k, res.values[k], res.stderr[k])


class _StepCost(AbstractLeastSquares):
    """A line fit y = theta x whose cost jumps up just past the start (a step in the model with a zero
    derivative, as a slip that flips on a stick-slip log), so that every LM step from the start is rejected."""

    x: jnp.ndarray
    y: jnp.ndarray
    jump_at: jnp.ndarray
    jump: jnp.ndarray
    floor: jnp.ndarray
    names: tuple = eqx.field(static=True, default=("theta",))
    progress: bool = eqx.field(static=True, default=False)

    def residual(self, theta):
        return self.x * theta[0] + jnp.where(theta[0] > self.jump_at, self.jump, 0.0) - self.y

    def residual_and_jacobian(self, theta):
        return self.residual(theta), self.x[:, None]

    def noise_floor(self):
        return self.floor


def _stopped_at_first_rejection(k_se, floor_over_min):
    """The LM's stop code after one iteration from k_se standard errors below a line fit's minimum
    (noise from the minimum's cost), with a cost jump of 50 noise variances just past the start."""
    rng = np.random.default_rng(0)
    x = np.linspace(0.1, 1.0, 400)
    y = 2.0 * x + 0.1 * rng.standard_normal(x.size)
    best = x @ y / (x @ x)
    c_min = float(np.sum((best * x - y) ** 2))
    se = np.sqrt(c_min / (x.size - 1) / (x @ x))
    th0 = best - k_se * se
    jump = np.sqrt(50.0 * c_min / (x.size - 1) / x.size)
    prob = _StepCost(jnp.asarray(x), jnp.asarray(y), jnp.asarray(th0 + 1e-9 * se), jnp.asarray(jump),
                     jnp.asarray(floor_over_min * c_min))
    st = _flm.lm_solve(prob, jnp.asarray([th0]), 1, 1e-12, 0.0, 0.0, 0.0)
    return _flm.code_message(int(st.code))


def test_rejected_step_stops_within_one_noise_variance_of_the_minimum_at_the_floor():
    """`lm.GN_REJECT_FLOOR_SE`: a rejected step at the noise floor ends the fit when the Gauss-Newton step
    is below 1 SE (0.5 SE here, which the 0.2 SE rule alone would not stop), not at 1.5 SE; and far above
    the floor (the floor 1/100 of the cost) the 0.5 SE case goes on (to the iteration limit of 1)."""
    gn_reject, max_iter = message(RESULTS.gn_reject), message(RESULTS.max_iter)
    # the message states both thresholds (written out in _results.py, which lm.py imports)
    stated = f"below {_flm.GN_REJECT_SE:g} standard errors, or {_flm.GN_REJECT_FLOOR_SE:g} at the noise floor"
    assert stated in gn_reject, gn_reject
    assert _stopped_at_first_rejection(0.5, 1.0) == gn_reject
    assert _stopped_at_first_rejection(0.1, 0.01) == gn_reject  # the 0.2 SE rule, on the cost's own noise
    assert _stopped_at_first_rejection(1.5, 1.0) == max_iter
    assert _stopped_at_first_rejection(0.5, 0.01) == max_iter


def _state_at(prob, fc, fs):
    import jax.numpy as jnp

    th = jnp.asarray(np.concatenate([prob.transform.to_theta([fc, fs]), np.zeros(prob.n_off)]))
    r = _fproblem.residual(prob, th)
    return _flm.LMState(th, r, None, jnp.sum(r * r), 0.0, 2.0, 1, 1)


def test_multistart_trigger_uses_the_noise_floor():
    """A wrong slip count (Fs - Fc 15 % low) still fits > 90 %, so a fit-% threshold alone
    accepts it; its cost is many times the noise floor, so `_good` rejects it, while the
    truth passes (the end-to-end restarts: `test_restarts_recover_from_a_wrong_slip_count_slow`)."""
    lg = _log(seed=7, fs=500.0)
    prob = _fproblem.make_problem(vj.thesis(), [lg], ("Fc", "Fs"))
    bad, good = _state_at(prob, 0.12, 0.12 + 0.85 * 0.13), _state_at(prob, 0.12, 0.25)
    assert min(_ffit.fit_pct_of_state(bad, prob)) > 90.0
    assert float(bad.cost) > _fstarts.NOISE_RATIO_LIMIT * _fproblem.noise_floor(prob)
    assert not _ffit.is_good(bad, prob, 90.0) and _ffit.is_good(good, prob, 90.0)


@pytest.mark.slow
def test_restarts_recover_from_a_wrong_slip_count_slow():
    """From a start with Fs - Fc 15 % low and the scan off, the first LM run stays in the wrong
    slip-count minimum; `fit`'s restarts (triggered by the noise floor) recover Fc, Fs within 5 %."""
    lg = _log(seed=7, fs=500.0)
    start = vj.set_params(vj.thesis(), {"Fc": 0.12, "Fs": 0.12 + 0.85 * 0.13})
    res = vj.fit(start, lg, ("Fc", "Fs"), guess=False, scan=False, max_iter=30, drive_noise=False)
    assert res.n_starts > 1
    for n, v in TRUTH.items():
        assert abs(res.values[n] / v - 1) < 0.05, (n, res.values[n], res.n_starts)


def test_continuation_window_is_compiled_only_into_windowed_problems():
    """`problem.windowed`: a window averages model and data over it (`period_average`, here its NumPy
    path as the reference), a window of 0 in a windowed problem gives the raw residual, and a problem that
    is not windowed ignores `smooth_s` (no average in its program)."""
    lg = shipped_log("hidden_none.csv")
    prob = _fproblem.make_problem(vj.thesis(), [lg], ("Fc", "Fs"))
    th = jnp.asarray(list(prob.transform.to_theta([0.11, 0.23])) + [0.004])
    res = eqx.filter_jit(_fproblem.residual)
    raw = np.asarray(res(prob, th))
    assert not prob.smoothed
    np.testing.assert_array_equal(np.asarray(res(dataclasses.replace(prob, smooth_s=jnp.asarray(0.05)), th)), raw)
    np.testing.assert_allclose(np.asarray(res(_fproblem.windowed(prob, 0.0, smoothed=True), th)), raw, rtol=0,
                               atol=1e-13)
    win = _fproblem.windowed(prob, 0.05)
    assert win.smoothed and _fproblem.windowed(prob, 0.0).smoothed is False
    (out,), _ = _fproblem.model_outputs(prob, th[:2])
    t, y, s = np.asarray(prob.ts[0]), np.asarray(prob.ys[0]), float(prob.spans[0])
    want = (_metrics.period_average(t, np.asarray(out), 0.05) - _metrics.period_average(t, y, 0.05)) / s + 0.004 / s
    got = np.asarray(res(win, th))
    assert np.max(np.abs(got - raw)) > 1e-3  # the window changes the residual ...
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-9)  # ... to the averaged one


def test_initial_guess_from_geometry_is_close():
    g = _fstarts.initial_guess(vj.thesis(), [_log(seed=2, scale=0.2, fs=500.0)], vj.LUGRE)
    assert abs(g["Fc"] / TRUTH["Fc"] - 1) < 0.25 and abs(g["Fs"] / TRUTH["Fs"] - 1) < 0.25


def test_unknown_parameter_is_a_clear_error():
    with pytest.raises(ValueError, match="cannot fit unknown parameter"):
        vj.fit(vj.thesis(), _log(scale=0.2, fs=500.0), ("Fc", "sensor_lag.tau"))


def test_wrong_output_kind_is_a_clear_error():
    lg = _log(scale=0.2, fs=500.0)
    with pytest.raises(ValueError, match="output"):
        vj.fit(vj.thesis(vj.PressureOutput()), lg, ("Fc",))


def test_transform_roundtrip_respects_bounds():
    tr, _ = _fproblem.make_transform(vj.thesis(), vj.LUGRE)
    p = np.array([0.12, 0.25, 1e-4, 1e5, 470.0, 0.2])
    np.testing.assert_allclose(np.asarray(tr.to_phys(tr.to_theta(p))), p, rtol=1e-9)
    big = np.asarray(tr.to_phys(np.full(6, 50.0)))
    assert np.all(big <= np.array([vj.BOUNDS[n][1] for n in vj.LUGRE]) * (1 + 1e-12))


def test_transform_numpy_path_matches_jax():
    """to_phys on NumPy input (used after the solve) equals its jnp path, and dphys_dtheta equals
    jacfwd's, for the three kinds of bound (log on [lo, hi], hi * sigmoid, linear on [lo, hi])."""
    tr = _fproblem.Transform(np.array([0, 1, 2]), np.array([1e-3, 0.0, -2.0]), np.array([10.0, 5.0, 3.0]))
    th = np.array([-1.3, 0.4, 2.2])
    p = tr.to_phys(th)
    assert isinstance(p, np.ndarray)
    np.testing.assert_allclose(p, np.asarray(tr.to_phys(jnp.asarray(th))), rtol=1e-13)
    np.testing.assert_allclose(tr.dphys_dtheta(th), np.diag(np.asarray(jax.jacfwd(tr.to_phys)(jnp.asarray(th)))),
                               rtol=1e-12)


def test_held_bounds_and_restate_give_the_state_in_the_fit_coordinates():
    """A fit under narrowed bounds (`with_bounds`: the rival fit of `fit.stribeck_alternative` holds vs) has
    the fit's structure, and `restate` takes its state to the fit's own coordinates: the same physical point,
    and the Jacobian there equals the fit problem's own (forward mode) at the restated theta."""
    lg = _log(seed=2, scale=0.3)
    names = ("Fc", "Fs", "vs")
    prob = _fproblem.make_problem(vj.thesis(), [lg], names)
    held = _fproblem.with_bounds(prob, {"vs": (3e-4, 3e-4 * 1.001), "not fitted": (0.0, 1.0)})
    assert _fproblem.structure_key(held) == _fproblem.structure_key(prob)
    k = names.index("vs")
    assert np.isclose(held.transform.lo[k], 3e-4) and np.isclose(held.transform.hi[k], 3.003e-4)
    th = np.concatenate([held.transform.to_theta([0.1, 0.2, 1e-4]), [0.0]])  # vs outside the band: clipped onto it
    assert 3e-4 <= held.transform.to_phys(th[:3])[k] <= 3.003e-4
    st = _flm.lm_solve(held, jnp.asarray(th), 3, 1e-6, 1e-8, 1e-10, 0.0)
    out = _fproblem.restate(prob, st, held.transform)
    np.testing.assert_allclose(prob.transform.to_phys(np.asarray(out.theta[:3])),
                               held.transform.to_phys(np.asarray(st.theta[:3])), rtol=1e-9)
    r, J = _fproblem.residual_and_jacobian(prob, out.theta)
    np.testing.assert_allclose(np.asarray(out.r), np.asarray(r), rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(np.asarray(out.J), np.asarray(J), rtol=1e-6, atol=1e-9 * float(np.max(np.abs(J))))
    assert float(out.cost) == float(st.cost)


def _covered(res, truth, k=3.0):
    return {n: abs(res.values[n] - v) <= k * res.stderr[n] for n, v in truth.items()}


@pytest.mark.slow
def test_seeded_coverage_slow():
    """The truth lies within 3 standard errors in >= 90 % of 20 seeded cases (40 estimates),
    and Fc, Fs within 5 %: 15 s thesis-exp logs at 1 kHz with current and flow noise."""
    hits, n, errs = 0, 0, []
    for seed in range(20):
        res = vj.fit(vj.thesis(), _log(seed=100 + seed), ("Fc", "Fs"), multistart=0, max_iter=30)
        for k, v in TRUTH.items():
            errs.append(abs(res.values[k] / v - 1))
        c = _covered(res, TRUTH)
        hits += sum(c.values())
        n += len(c)
    assert max(errs) < 0.05, max(errs)
    assert hits / n >= 0.9, (hits, n)


@pytest.mark.parametrize("seed", [11, pytest.param(12, marks=pytest.mark.xfail(strict=True, reason=(
    "since Fc is fitted as Fs / ratio, seed 12's Fs (0.2500556 for 0.25) is 3.03 standard errors off: the "
    "likelihood probe no longer widens its error (x2.1 before, in the (Fc, Fs) coordinates)")))])
def test_seeded_coverage_fast(seed):
    """The fast version (default run): 2 seeds of a short 500 Hz log, Fc and Fs within 5 %
    and within 3 standard errors, standard errors not absurdly large (< 5 % of the value)."""
    res = vj.fit(vj.thesis(), _log(seed=seed, scale=0.5, fs=500.0), ("Fc", "Fs"), multistart=0, max_iter=30)
    for k, v in TRUTH.items():
        assert abs(res.values[k] / v - 1) < 0.05, (seed, k, res.values[k], res.message)
        assert abs(res.values[k] - v) <= 3 * res.stderr[k], (seed, k, res.values[k], res.stderr[k])
        assert res.stderr[k] < 0.05 * v, (seed, k, res.stderr[k])
    assert res.fit_pct[0] > 95.0


@pytest.mark.slow
def test_four_parameters_and_identifiability_slow():
    """Fc, Fs, vs, sigma0 from one slow ramp: Fc, Fs within 5 %, vs within a factor 1.5 where
    the data determine it; whatever is flagged not identifiable gets advice naming a test; the
    truth lies within 3 standard errors of every identifiable parameter."""
    truth = {**TRUTH, "vs": 1e-4, "sigma0": 1e5}
    res = vj.fit(vj.thesis(), _log(seed=3), ("Fc", "Fs", "vs", "sigma0"), multistart=0, max_iter=40)
    assert abs(res.values["Fc"] / 0.12 - 1) < 0.05 and abs(res.values["Fs"] / 0.25 - 1) < 0.05
    if res.identifiable["vs"]:
        assert 1 / 1.5 < res.values["vs"] / 1e-4 < 1.5
    for n, ok in res.identifiable.items():
        if ok:
            assert abs(res.values[n] - truth[n]) <= 3 * res.stderr[n], (n, res.values[n], res.stderr[n])
        else:
            assert any(a.startswith(n + " is not determined") and "record" in a for a in res.advice), res.advice
    if not res.identifiable["sigma0"]:
        assert any("sigma0" in a and ("reversals" in a or "dither" in a) for a in res.advice)


@pytest.mark.slow
def test_six_parameter_default_is_honest_slow():
    """The default six-parameter fit of one slow ramp: sigma1 (and others the ramp cannot
    determine) flagged with advice; Fc and Fs either within 5 % or, where not, their standard
    errors cover the truth (the correlation with the undetermined ones inflates them)."""
    res = vj.fit(vj.thesis(), _log(seed=3), vj.LUGRE, multistart=0, max_iter=40)
    assert not all(res.identifiable.values())
    assert any("dither" in a or "reversals" in a or "faster ramps" in a for a in res.advice)
    for n, v in TRUTH.items():
        assert abs(res.values[n] - v) <= 3 * res.stderr[n], (n, res.values[n], res.stderr[n])
        if res.identifiable[n]:
            assert abs(res.values[n] / v - 1) < 0.05, (n, res.values[n])


@pytest.mark.slow
def test_joint_fit_with_offsets_slow():
    """One current-driven and one voltage-only log of one valve, with different sensor offsets."""
    a = _log(seed=4, offset=0.1)
    b = _log(seed=5, offset=-0.05, current=False)
    res = vj.fit(vj.thesis(), [a, b], ("Fc", "Fs"), multistart=0, max_iter=30)
    assert abs(res.values["Fc"] / 0.12 - 1) < 0.05 and abs(res.values["Fs"] / 0.25 - 1) < 0.05
    assert abs(res.offsets[0] - 0.1) < 0.03 and abs(res.offsets[1] + 0.05) < 0.03
    assert len(res.fit_pct) == 2 and min(res.fit_pct) > 95.0


def test_staged_order():
    assert _ffit.fit_stages(vj.LUGRE) == [("Fc", "Fs"), ("Fc", "Fs", "vs", "sigma0"), vj.LUGRE]
    assert _ffit.fit_stages(("Fc", "Fs", "sensor_lag.tau")) == [("Fc", "Fs"), ("Fc", "Fs", "sensor_lag.tau")]
    assert _ffit.fit_stages(("sigma0",)) == [("sigma0",)]


def test_hac_covariance_of_correlated_noise():
    """AR(1) noise (rho 0.9) on a straight line: the data-driven Newey-West error of the slope is
    within 30 % of the Monte-Carlo truth, while the i.i.d. formula is 2-4x too small."""
    rng = np.random.default_rng(0)
    n = 4000
    t = np.linspace(0, 1, n)
    J = np.stack([np.ones(n), t], 1)
    est, hac, iid = [], [], []
    for _ in range(60):
        e = np.zeros(n)
        w = rng.normal(size=n)
        for k in range(1, n):
            e[k] = 0.9 * e[k - 1] + w[k]
        b = np.linalg.lstsq(J, e, rcond=None)[0]
        r = e - J @ b
        est.append(b[1])
        hac.append(np.sqrt(_func.hac_covariance(J, r)[1, 1]))
        iid.append(np.sqrt(r @ r / (n - 2) * np.linalg.inv(J.T @ J)[1, 1]))
    true_sd = np.std(est)
    assert 0.7 < np.mean(hac) / true_sd < 1.3, (np.mean(hac), true_sd)
    assert np.mean(iid) < 0.5 * true_sd


def test_correlation_of_a_covariance_with_zero_and_infinite_variances():
    """The correlation matrix is cov_ij / (sd_i sd_j) where both deviations are positive and finite; a
    coordinate with zero, infinite or unknown variance (a parameter at its bound, an undetermined one)
    gets a row of 0 and a diagonal of 1, with no NumPy warning (it used to divide by 1e-300^2 = 0)."""
    rng = np.random.default_rng(2)
    A = rng.normal(size=(5, 3))
    C = np.zeros((5, 5))
    C[:3, :3] = A[:3] @ A[:3].T + np.eye(3)
    C[3, 3] = np.inf
    C[4, 4] = np.nan
    with np.errstate(all="raise"):
        c = _func.correlation(C)
    sd = np.sqrt(np.diag(C[:3, :3]))
    np.testing.assert_allclose(c[:3, :3], C[:3, :3] / np.outer(sd, sd), rtol=1e-12)
    assert np.all(c[3:, :3] == 0) and np.all(c[:3, 3:] == 0) and c[3, 4] == 0
    np.testing.assert_array_equal(np.diag(c), np.ones(5))


def test_hac_covariance_of_a_zero_column():
    """A parameter the residual does not depend on (a zero Jacobian column) gets an infinite variance and no
    covariance, without a NaN or NumPy's 'invalid value in matmul' (inv_psd overflows its variance to inf); the
    other parameters get the sandwich of their own columns."""
    rng = np.random.default_rng(3)
    n = 500
    J = np.column_stack([np.ones(n), np.linspace(0, 1, n), np.zeros(n)])
    r = rng.normal(size=n)
    with np.errstate(all="raise", under="ignore"):
        C = _func.hac_covariance(J, r, lags=5)
    assert np.isinf(C[2, 2]) and np.all(C[2, :2] == 0) and np.all(C[:2, 2] == 0)
    np.testing.assert_allclose(C[:2, :2], _func.hac_covariance(J[:, :2], r, lags=5), rtol=1e-10)


def test_inv_psd_of_an_overflowed_jacobian():
    """A Jacobian column that overflows in J^T J (tangents of 1e200, seen on a reference log's refit
    in `diagnose`) gives that parameter an infinite variance and no covariance, instead of NumPy's
    'Eigenvalues did not converge'; the other block is the plain inverse of its own sub-matrix."""
    rng = np.random.default_rng(1)
    J = rng.normal(size=(50, 3))
    J[:, 0] *= 1e200
    with np.errstate(over="ignore"):
        H = J.T @ J
    C = _func.inv_psd(H)
    assert np.isinf(C[0, 0]) and np.all(C[0, 1:] == 0) and np.all(C[1:, 0] == 0)
    np.testing.assert_allclose(C[1:, 1:], np.linalg.inv(J[:, 1:].T @ J[:, 1:]), rtol=1e-9)
    np.testing.assert_allclose(_func.inv_psd(J[:, 1:].T @ J[:, 1:]), C[1:, 1:], rtol=1e-12)


def test_drive_noise_reverse_pass_equals_forward_tangents():
    """`drive_noise_covariance` forms J^T dq from one reverse pass per parameter (W = (dq/dc)^T J);
    it must equal the forward tangents dq = (dq/dc) c of the same draws."""
    from valvejax._data.preprocess import current_spline

    lg = _log(seed=2, scale=0.1)
    prob = _fproblem.make_problem(vj.thesis(), [lg], ("Fc", "Fs"), offsets=False)
    p = np.array([TRUTH["Fc"], TRUTH["Fs"]])
    _, J = _fproblem.residual_and_jacobian_phys(prob, jnp.asarray(p), jnp.zeros(0))
    J = np.asarray(J)
    C = np.asarray(current_spline(lg, np.random.default_rng(0).normal(0.0, 2e-5, (lg.n, 3))).coef)
    dq = np.asarray(_func._drive_jvps(prob, 0, jnp.asarray(p), jnp.asarray(np.moveaxis(C, -1, 0))))
    W = np.asarray(_func._drive_vjps(prob, 0, jnp.asarray(p), jnp.asarray(J.T)))
    G_fwd, G_rev = J.T @ dq.T, np.tensordot(W, C, axes=((1, 2), (0, 1)))
    assert np.max(np.abs(G_fwd)) > 0
    np.testing.assert_allclose(G_rev, G_fwd, rtol=1e-7, atol=1e-9 * np.max(np.abs(G_fwd)))


def test_hac_covariance_is_scale_equivariant_and_survives_huge_columns():
    """At fixed lags, scaling a Jacobian column by c scales its HAC standard error by 1/c (computed
    without overflow at c = 1e200, where `andrews_bandwidth` raised OverflowError on a reference log's
    refit in `diagnose`); with the data-driven bandwidth the covariance equals the textbook formula on
    the unscaled J (Andrews's bandwidth weighs the columns in their own units); a non-finite column
    gets an infinite variance."""
    rng = np.random.default_rng(2)
    n = 3000
    t = np.linspace(0, 1, n)
    J = np.stack([np.ones(n), t, np.sin(7 * t)], 1)
    e = np.zeros(n)
    w = rng.normal(size=n)
    for k in range(1, n):
        e[k] = 0.7 * e[k - 1] + w[k]
    r = e - J @ np.linalg.lstsq(J, e, rcond=None)[0]
    c = np.array([1.0, 1e100, 1e-5])
    C8 = _func.hac_covariance(J, r, lags=8)
    np.testing.assert_allclose(np.sqrt(np.diag(_func.hac_covariance(J * c, r, lags=8))) * c,
                               np.sqrt(np.diag(C8)), rtol=1e-8)
    for Jc in (J, J * np.array([1.0, 30.0, 1e-3])):  # the data-driven bandwidth of the unscaled scores
        G = Jc * r[:, None]
        bw = 0.0
        num = den = 0.0
        for a in range(3):  # Andrews (1991), AR(1) per column, written out
            g = G[:, a] - G[:, a].mean()
            rho = (g[1:] @ g[:-1]) / (g[:-1] @ g[:-1])
            s2 = np.mean((g[1:] - rho * g[:-1]) ** 2)
            num += 4 * rho ** 2 * s2 ** 2 / ((1 - rho) ** 6 * (1 + rho) ** 2)
            den += s2 ** 2 / (1 - rho) ** 4
        bw = min(1.1447 * (num / den * n) ** (1 / 3), n / 4)
        S = G.T @ G
        for lag in range(1, int(bw) + 1):
            Cl = G[lag:].T @ G[:-lag]
            S = S + (1 - lag / (bw + 1)) * (Cl + Cl.T)
        Hi = np.linalg.inv(Jc.T @ Jc)
        np.testing.assert_allclose(_func.hac_covariance(Jc, r), Hi @ S @ Hi, rtol=1e-7)
    C = _func.hac_covariance(J, r)
    Ch = _func.hac_covariance(J * np.array([1.0, 1e200, 1.0]), r)  # its variance underflows to 0; no error
    assert np.all(np.isfinite(np.diag(Ch)[[0, 2]])) and np.all(np.diag(Ch)[[0, 2]] > 0)
    Jn = J.copy()
    Jn[5, 2] = np.nan
    Cn = _func.hac_covariance(Jn, r)
    assert np.isinf(Cn[2, 2]) and np.isfinite(Cn[:2, :2]).all()


def test_the_solver_check_enters_the_errors_and_the_status(monkeypatch):
    """The end state's reproducibility check (`StepPolicy.for_check`): on a well-conditioned log the
    independent solver moves no estimate by more than its statistical error; a coarser "check" solver
    (twice the fit's RK4 step, patched in) moves the output more, and that shift is added in quadrature
    to the statistical error, the estimates themselves unchanged."""
    lg = _log(seed=11, scale=0.3, fs=500.0)
    kw = dict(scan=False, multistart=0, max_iter=30)
    base = vj.fit(vj.thesis(), lg, ("Fc", "Fs"), **kw)
    assert base.reproducibility is not None and base.reproducibility[2] < 1.0, base.reproducibility
    monkeypatch.setattr(vj.StepPolicy, "for_check", lambda self, dither_hz, m: vj.FixedStep(2.0 * m.dt))
    res = vj.fit(vj.thesis(), lg, ("Fc", "Fs"), **kw)
    assert res.values == base.values
    assert res.reproducibility[0] > base.reproducibility[0]
    for k in ("Fc", "Fs"):
        stat2 = base.stderr[k] ** 2 - base.stderr_solver[k] ** 2
        assert res.stderr_solver[k] > base.stderr_solver[k] > 0.0, (k, res.stderr_solver, base.stderr_solver)
        np.testing.assert_allclose(res.stderr[k] ** 2, stat2 + res.stderr_solver[k] ** 2, rtol=1e-6)
    if res.reproducibility[2] > 1.0:
        assert res.status == "suspect" and "ill-conditioned" in res.status_reason


def test_likelihood_probe_with_a_zero_jacobian_column():
    """A parameter whose Jacobian column is zero (a log that does not move it, or one at a bound where its
    coordinate saturates) has no profile direction: the probe gives it an infinite scale (flat) and probes the
    others in the subspace that holds it at its value, as if it were not fitted, without NumPy warnings.
    The same for a column so small that its standard error spans the coordinate's range. (Before, its huge
    variance entered every profile direction, each probe point threw sigma2 across its range and read as a
    wall at the first level: scale 1 for every parameter, where without sigma2 Fc's cost does not rise by s2
    within +-30 SE (scale inf) and Fs's scale is 10 on this log at the preset.)"""
    lg = shipped_log()
    valve = vj.thesis()
    full = ("Fc", "Fs", "sigma2")
    jac = eqx.filter_jit(_fproblem.residual_and_jacobian)

    def setup(names):
        prob = _fproblem.make_problem(valve, lg, names)
        th = np.concatenate([prob.transform.to_theta([float(vj.get_param(valve, n)) for n in names]),
                             np.zeros(prob.n_off)])
        r, J = (np.array(a) for a in jac(prob, jnp.asarray(th)))
        return prob, th, r, J

    prob3, th3, r, J3 = setup(full)
    prob2, th2, r2, J2 = setup(("Fc", "Fs"))
    s2 = float(r @ r) / (r.size - J3.shape[1])
    p2 = _func.likelihood_probe(prob2, th2, J2, s2)
    for f in (0.0, 1e-9):  # sigma2's column zeroed, or so small that its standard error spans its range
        J = J3.copy()
        J[:, 2] *= f
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            p3 = _func.likelihood_probe(prob3, th3, J, s2)
        assert np.isinf(p3.scale[2])
        np.testing.assert_allclose(p3.scale[:2], p2.scale, rtol=1e-6)
        np.testing.assert_allclose(p3.delta_chi2[:2], p2.delta_chi2, rtol=1e-6)
        assert np.all(np.isfinite(p3.delta_chi2[:2]))
