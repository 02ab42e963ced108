"""Dither loss gradients, bounds, the optimiser against a grid, robust
settings, and the recommendation re-simulated independently."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import valvejax as vj
from valvejax import _metrics as metrics
from valvejax._optimise import optimise as O
from valvejax._optimise.loss import LossConfig, loss_terms, make_protocol
from valvejax._solve.methods import output_times

import reference as R
from helpers import central_difference

CFG = LossConfig(protocol_scale=0.2, n_phases=1)
CFG4 = LossConfig(protocol_scale=0.2, n_phases=4)
HYST_TOL = 1e-3  # % points: recommendation (FixedStep RK4) vs the SciPy oracle (measured 2.6e-5)
VIB_RTOL = 1e-3  # measured 1.4e-6


@pytest.fixture(scope="module")
def proto():
    return make_protocol(12.0, 0.2)


@pytest.fixture(scope="module")
def fns(proto):
    return _terms_fn(vj.thesis(), proto, CFG4)


def _terms_fn(valve, proto, cfg):
    def f(x):
        t = loss_terms(valve, proto, cfg, x[0], x[1])
        return jnp.stack([t["hysteresis"], t["vibration"], t["loss"]])
    return jax.jit(f), jax.jit(jax.jacfwd(f))


@pytest.mark.parametrize("point", [(2.0, 100.0), (5.0, 60.0), (6.0, 150.0)])
def test_gradient_matches_central_differences(fns, point):
    """AD (forward mode) of the 4-phase loss against central differences over
    1 Hz and 0.1 % of amplitude (1 Hz shifts the dither phase at the end of
    the 3 s run by 3 turns: the trend, not a local wiggle), for hysteresis,
    vibration and the loss."""
    f, J = fns
    x = jnp.asarray(point)
    j = np.asarray(J(x))
    fd = central_difference(f, point, (0.1, 1.0))  # [term, coordinate]
    for k in range(2):
        for term in range(3):
            assert j[term, k] == pytest.approx(fd[term, k], rel=0.1, abs=1e-3 if k == 0 else 2e-5), \
                (point, "amplitude" if k == 0 else "frequency", term, j[term, k], fd[term, k])


def test_frequency_gradient_is_smooth_at_three_scales(fns):
    """The loss has the same frequency slope over 1e-4 Hz, 0.1 Hz and 4 Hz."""
    f, J = fns
    x = jnp.asarray([2.0, 100.0])
    g = np.asarray(J(x))[:, 1]
    for h in (1e-4, 0.1, 4.0):
        fd = central_difference(lambda fr: f(jnp.asarray([2.0, fr[0]])), [100.0], h)[:, 0]
        assert np.allclose(g[:2], fd[:2], rtol=0.1, atol=2e-5), (h, g, fd)


def test_locked_loss_agrees_with_core_simulation(proto):
    """Hysteresis and vibration of the loss's locked integrator against the
    core `simulate` + `metrics` on the same protocol."""
    vl = vj.thesis()
    f, _ = _terms_fn(vl, proto, LossConfig(protocol_scale=0.2, n_phases=1, tau=0.02))
    for a, fr in [(2.0, 100.0), (6.0, 200.0)]:
        h, vib, _ = np.asarray(f(jnp.asarray([a, fr])))
        _, m = O.resimulate(vl, a, fr, cmd=vj.thesis_sim(scale=0.2), dt=5e-5)
        assert h == pytest.approx(m["hysteresis_pct"], abs=0.15)
        assert vib == pytest.approx(m["vibration_pct"], rel=0.1)


def test_bounds_by_reparametrisation():
    b = O.Bounds(amplitude=(1.0, 3.0), frequency=(80.0, 120.0))
    for th in ([-50.0, 50.0], [50.0, -50.0], [0.0, 0.0]):
        a, f = O.to_setting(jnp.asarray(th), b)
        assert 1.0 <= float(a) <= 3.0 and 80.0 <= float(f) <= 120.0
    th = O.to_theta((2.5, 90.0), b)
    a, f = O.to_setting(th, b)
    assert float(a) == pytest.approx(2.5) and float(f) == pytest.approx(90.0)
    with pytest.raises(ValueError, match="low < high"):
        O.Bounds(amplitude=(3.0, 1.0))


# A case whose optimum lies off the coarse map: amplitude at most 8 %, map cells at 4 and 7 % x 150 and 250 Hz.
# The loss falls with amplitude until the vibration barrier, so the optimum sits on the barrier's edge near
# (7.5-8 %, 125-130 Hz), between and outside the cells; the best cell (7 %, 150 Hz) is 11 % above the dense
# grid's best (measured 7.016 vs 6.238 on the grid below); the refinement reaches 6.31 (measured).
OFF_MAP_BOUNDS = O.Bounds(amplitude=(0.0, 8.0), frequency=(50.0, 350.0))
OFF_MAP = dict(map_amplitudes=[4.0, 7.0], map_frequencies=[150.0, 250.0], n_starts=1, lr=0.15, max_iter=16,
               patience=6)


@pytest.fixture(scope="module")
def grid_and_opt(proto):
    vl = vj.thesis()
    b = OFF_MAP_BOUNDS
    amps, freqs = np.arange(0.5, 8.01, 0.5), np.arange(50.0, 351.0, 15.0)  # the dense grid, over the bounds
    grid = O.dither_map(vl, amps, freqs, cfg=CFG, proto=proto)
    res = O.optimise(vl, bounds=b, cfg=CFG, proto=proto, **OFF_MAP)
    return grid, res, b


def test_gradient_refinement_beats_the_map_and_finds_the_dense_grid_optimum(grid_and_opt, proto):
    """The gradient refinement, not the map, finds the optimum: the result
    beats the best map cell by more than 7 %, is within 2 % of the dense
    grid's minimum (or below it) and near its setting, and its loss is the
    loss at the returned setting."""
    grid, res, b = grid_and_opt
    best_cell = float(np.min(res.map["objective"]))
    dense = grid["loss"]
    fi, ai = np.unravel_index(int(np.argmin(dense)), dense.shape)
    dense_min, a_opt, f_opt = float(dense[fi, ai]), grid["amplitude_pct"][ai], grid["frequency_hz"][fi]
    assert dense_min < 0.93 * best_cell, (dense_min, best_cell)  # the case: the optimum is off the map
    assert res.loss < 0.93 * best_cell, (res.loss, best_cell)
    assert res.loss <= 1.02 * dense_min, (res.loss, dense_min)
    assert abs(res.amplitude_pct - a_opt) <= 1.0 and abs(res.frequency_hz - f_opt) <= 15.0, \
        ((res.amplitude_pct, res.frequency_hz), (a_opt, f_opt))
    assert (res.amplitude_pct, res.frequency_hz) not in [(a, f) for a in OFF_MAP["map_amplitudes"]
                                                           for f in OFF_MAP["map_frequencies"]]
    # the loss at the returned setting, re-evaluated (a row of the dense grid's shape: no new compilation)
    again = float(O.dither_map(vj.thesis(), np.full(grid["amplitude_pct"].size, res.amplitude_pct),
                               [res.frequency_hz], cfg=CFG, proto=proto)["loss"][0, 0])
    assert res.loss == pytest.approx(again, rel=1e-6)
    assert res.n_map_evals + res.n_grad_evals < dense.size


def test_optimiser_paths_stay_in_bounds_and_stop(grid_and_opt):
    _, res, b = grid_and_opt
    for p in res.paths:
        assert np.all(p[:, 0] >= b.amplitude[0]) and np.all(p[:, 0] <= b.amplitude[1])
        assert np.all(p[:, 1] >= b.frequency[0]) and np.all(p[:, 1] <= b.frequency[1])
    assert all(("no relative improvement" in r) or ("max_iter" in r) for r in res.stop_reasons)
    # the best loss seen on each path is not above its start (best point kept)
    assert res.loss <= min(float(l[0]) for l in res.path_losses) + 1e-12


def test_robust_map_objective_is_worst_or_mean_over_valves(proto):
    v1 = vj.thesis()
    v2 = vj.set_params(v1, {"Fc": 0.15, "Fs": 0.3})
    kw = dict(cfg=CFG, proto=proto, map_amplitudes=[4.0, 8.0], map_frequencies=[100.0, 200.0], n_starts=0)
    worst = O.optimise([v1, v2], robust="worst", **kw)
    mean = O.optimise([v1, v2], robust="mean", **kw)
    m1 = O.dither_map(v1, [4.0, 8.0], [100.0, 200.0], cfg=CFG, proto=proto)["loss"]
    m2 = O.dither_map(v2, [4.0, 8.0], [100.0, 200.0], cfg=CFG, proto=proto)["loss"]
    assert np.allclose(worst.map["objective"], np.maximum(m1, m2))
    assert np.allclose(mean.map["objective"], (m1 + m2) / 2)
    assert worst.loss == pytest.approx(np.maximum(m1, m2).min())


@pytest.mark.slow
def test_robust_refinement_over_two_valves(proto):
    v1 = vj.thesis()
    v2 = vj.set_params(v1, {"Fc": 0.15, "Fs": 0.3})
    kw = dict(cfg=CFG, proto=proto, map_amplitudes=[4.0, 8.0], map_frequencies=[100.0, 200.0], n_starts=1,
              max_iter=3)
    for robust, agg in (("worst", max), ("mean", np.mean)):
        res = O.optimise([v1, v2], robust=robust, **kw)
        singles = [float(loss_terms(v, proto, CFG, res.amplitude_pct, res.frequency_hz)["loss"]) for v in (v1, v2)]
        assert res.loss == pytest.approx(agg(singles), rel=1e-6)
        assert res.loss <= float(res.map["objective"].min()) + 1e-12


def test_recommendation_resimulated_independently():
    """The recommended setting (quick) re-simulated by the independent SciPy
    oracle (tests/reference.py, DOP853, no valvejax code) on the same
    protocol: the recommendation's hysteresis, vibration and no-dither
    baseline agree with the metrics of the oracle's flow."""
    vl = vj.thesis()
    rec, res, extras = O.recommend(vl, quick=True)
    b = O.Bounds()
    assert b.amplitude[0] <= rec["amplitude_pct"] <= b.amplitude[1]
    assert b.frequency[0] <= rec["frequency_hz"] <= b.frequency[1]
    a, f = rec["amplitude_pct"], rec["frequency_hz"]
    assert a > 0
    ts = output_times(15.0 * 0.2, 4000.0)  # recommend(quick=True) evaluates on thesis-sim scale 0.2
    t, u, _, q = R.reference(R.thesis_sim_knots(0.2), ts, dither=(a, f))
    h = float(metrics.hysteresis_pct(t, u, q, 1.0 / f))
    vib = float(metrics.vibration_pct(t, u, q, 1.0 / f))
    assert rec["hysteresis_pct"] == pytest.approx(h, abs=HYST_TOL), (rec["hysteresis_pct"], h)
    assert rec["vibration_pct"] == pytest.approx(vib, rel=VIB_RTOL), (rec["vibration_pct"], vib)
    t0, u0, _, q0 = R.reference(R.thesis_sim_knots(0.2), ts)
    h0 = float(metrics.hysteresis_pct(t0, u0, q0, None))
    assert rec["baseline_hysteresis_pct"] == pytest.approx(h0, abs=HYST_TOL), (rec["baseline_hysteresis_pct"], h0)
    assert h < 0.5 * h0
    for key in ("amplitude_pct", "frequency_hz", "hysteresis_pct", "vibration_pct", "baseline_hysteresis_pct",
                "natural_frequency_hz", "cutoff_frequency_hz"):
        assert np.isfinite(rec[key])


# --- PWM branch (thesis 6.2: lower the PWM frequency, no external dither) ---

PCFG = O.pwm_config(protocol_scale=0.2)  # 4 carrier phases, 7 substeps (stable down to 50 Hz)


def _pwm_fd(valve, proto, fp, h):
    def terms(x):
        v = O.pwm_value_and_grad(valve, float(x[0]), cfg=PCFG, proto=proto)[0]
        return np.array([v[k] for k in ("hysteresis", "vibration", "loss")])
    return central_difference(terms, [fp], h)[:, 0]


@pytest.mark.parametrize("fp", [230.0])
def test_pwm_frequency_gradient_is_smooth_at_three_scales(proto, fp):
    """AD (one forward-mode jvp) of the 4-phase, PWM-locked loss in the PWM
    frequency against central differences over 0.01, 1 and 4 Hz, for
    hysteresis, vibration (ramp ripple) and the loss."""
    vl = vj.thesis()
    _, g, ok = O.pwm_value_and_grad(vl, fp, cfg=PCFG, proto=proto)
    assert ok
    ad = np.array([g[k] for k in ("hysteresis", "vibration", "loss")])
    for h in (0.01, 1.0, 4.0):
        fd = _pwm_fd(vl, proto, fp, h)
        assert np.allclose(ad, fd, rtol=0.15, atol=2e-3), (fp, h, ad, fd)


def test_pwm_bounds_and_config_checks():
    b = O.Bounds(pwm=(60.0, 300.0))
    for th in (-50.0, 50.0, 0.0):
        (fp,) = O.to_setting(jnp.asarray([th]), b, pwm=True)
        assert 60.0 <= float(fp) <= 300.0
    (fp,) = O.to_setting(O.to_theta((123.0,), b, pwm=True), b, pwm=True)
    assert float(fp) == pytest.approx(123.0)
    # a locked step too coarse for the lowest frequency is refused, not a silent NaN
    with pytest.raises(ValueError, match="exceeds"):
        O.optimise(vj.thesis(), pwm=True, cfg=LossConfig(lock="pwm", substeps=4), bounds=O.Bounds(pwm=(50.0, 400.0)))
    assert O.pwm_config((50.0, 400.0)).substeps * 16 * 50.0 * O.PWM_DT_MAX_S >= 1.0


@pytest.mark.slow
@pytest.mark.parametrize("fp", [80.0, 120.0, 360.0])
def test_pwm_frequency_gradient_more_frequencies(proto, fp):
    vl = vj.thesis()
    _, g, _ = O.pwm_value_and_grad(vl, fp, cfg=PCFG, proto=proto)
    ad = np.array([g[k] for k in ("hysteresis", "vibration", "loss")])
    for h in (0.01, 1.0, 4.0):
        assert np.allclose(ad, _pwm_fd(vl, proto, fp, h), rtol=0.15, atol=2e-3), (fp, h)


@pytest.mark.slow
def test_pwm_optimiser_matches_or_beats_dense_grid(proto):
    """Map (8 cell centres) + Adam against a dense 1-D grid (5 Hz steps) of
    the same loss; paths stay in the bounds; the documented stop reasons."""
    vl = vj.thesis()
    b = O.Bounds()
    res = O.optimise(vl, pwm=True, cfg=PCFG, proto=proto, n_starts=2, max_iter=12)
    grid = O.pwm_map(vl, np.arange(50.0, 400.01, 5.0), cfg=PCFG, proto=proto)
    assert res.mode == "pwm" and res.amplitude_pct == 0.0 and res.frequency_hz == res.pwm_frequency_hz
    assert res.loss <= 1.02 * float(np.min(grid["objective"]))
    assert res.n_map_evals + res.n_grad_evals < grid["objective"].size
    for p in res.paths:
        assert np.all(p[:, 0] >= b.pwm[0]) and np.all(p[:, 0] <= b.pwm[1])
    assert all(("no relative improvement" in r) or ("max_iter" in r) for r in res.stop_reasons)
    assert res.loss <= min(float(l[0]) for l in res.path_losses) + 1e-12
