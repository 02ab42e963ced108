"""Friction identification on synthetic logs from known parameters."""

import numpy as np
import pytest

import valvejax as vj
from valvejax import identify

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


def test_initial_guess_from_geometry_is_close():
    g = identify.initial_guess(vj.thesis(), [_log(seed=2, scale=0.2, fs=500.0)], identify.LUGRE)
    assert abs(g["Fc"] / TRUTH["Fc"] - 1) < 0.25 and abs(g["Fs"] / TRUTH["Fs"] - 1) < 0.25


def test_unknown_parameter_is_a_clear_error():
    with pytest.raises(ValueError, match="cannot fit unknown parameter"):
        vj.fit(vj.thesis(), _log(scale=0.2, fs=500.0), ("Fc", "sensor_lag.tau"))


def test_wrong_output_kind_is_a_clear_error():
    lg = _log(scale=0.2, fs=500.0)
    with pytest.raises(ValueError, match="output"):
        vj.fit(vj.thesis("pressure"), lg, ("Fc",))


def test_transform_roundtrip_respects_bounds():
    tr, _ = identify.make_transform(vj.thesis(), identify.LUGRE)
    p = np.array([0.12, 0.25, 1e-4, 1e5, 470.0, 0.2])
    np.testing.assert_allclose(np.asarray(tr.to_phys(tr.to_theta(p))), p, rtol=1e-9)
    big = np.asarray(tr.to_phys(np.full(6, 50.0)))
    assert np.all(big <= np.array([vj.params.BOUNDS[n][1] for n in identify.LUGRE]) * (1 + 1e-12))


@pytest.mark.slow
def test_seeded_coverage_slow():
    """The truth lies within 3 standard errors in >= 90 % of 10 seeded cases."""
    hits, n = 0, 0
    for seed in range(10):
        res = vj.fit(vj.thesis(), _log(seed=100 + seed), ("Fc", "Fs"), multistart=0, max_iter=30)
        for k, v in TRUTH.items():
            hits += abs(res.values[k] - v) <= 3 * res.stderr[k]
            n += 1
    assert hits / n >= 0.9


@pytest.mark.slow
def test_seeded_coverage_fast():
    """The fast version: 2 seeds, both parameters within 3 standard errors."""
    for seed in (11, 12):
        res = vj.fit(vj.thesis(), _log(seed=seed), ("Fc", "Fs"), multistart=0, max_iter=30)
        for k, v in TRUTH.items():
            assert abs(res.values[k] - v) <= 3 * res.stderr[k], (seed, k, res.values[k], res.stderr[k])


@pytest.mark.slow
def test_four_parameters_and_identifiability_slow():
    res = vj.fit(vj.thesis(), _log(seed=3, scale=0.5, fs=1000.0), ("Fc", "Fs", "vs", "sigma0", "sigma1"),
                 multistart=0, max_iter=40)
    assert abs(res.values["Fc"] / 0.12 - 1) < 0.05 and abs(res.values["Fs"] / 0.25 - 1) < 0.05
    assert 1 / 1.5 < res.values["vs"] / 1e-4 < 1.5
    if not res.identifiable["sigma1"]:
        assert any("sigma1" in a and "dither" in a for a in res.advice)


@pytest.mark.slow
def test_joint_fit_with_offsets_slow():
    a = _log(seed=4, offset=0.1)
    b = _log(seed=5, offset=-0.05, current=False)
    res = vj.fit(vj.thesis(), [a, b], ("Fc", "Fs"), multistart=0, max_iter=30)
    assert abs(res.values["Fc"] / 0.12 - 1) < 0.05
    assert abs(res.offsets[0] - 0.1) < 0.03 and abs(res.offsets[1] + 0.05) < 0.03
