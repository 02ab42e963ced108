"""The honest end state of a fit (`_fit/status.py`): which evidence gives
`ok`, which `suspect` and with what reason, and the whiteness test; a fit
whose model is not finite ends `failed`."""

import numpy as np

import reference as R
import valvejax as vj
from valvejax._fit import status as S

GOOD = dict(converged=True, finite=True, at_bound=[], noise_ratio=1.1, white=False, start_costs=[10.0],
            reproducible=(0.01, 1e-5), values={"Fc": 0.1, "Fs": 0.2})


def test_ok_needs_every_piece_of_evidence():
    assert S.classify(**GOOD)[0] == "ok"
    assert S.classify(**dict(GOOD, noise_ratio=5.0, white=True))[0] == "ok"  # a white residual suffices
    cases = {
        "bound": dict(at_bound=["Fc"]),
        "ill-conditioned": dict(reproducible=(0.9, 1e-4)),
        "ill-conditioned ": dict(reproducible=(0.1, 0.05)),
        "moves Fs by 3": dict(reproducible=(0.1, 1e-4, 3.0, "Fs")),  # small output change, a large shift
        "did not stop": dict(converged=False),
        "misses something": dict(noise_ratio=4.0),
        "Fs = ": dict(values={"Fc": 0.3, "Fs": 0.29}),
    }
    for word, change in cases.items():
        st, why = S.classify(**dict(GOOD, **change))
        assert st == "suspect" and word.strip() in why, (word, why)
    assert S.classify(**dict(GOOD, finite=False))[0] == "failed"
    assert S.classify(**dict(GOOD, reproducible=(0.1, 1e-4, 0.5, "Fs")))[0] == "ok"  # a shift within the error


def test_solver_shift_is_the_least_squares_parameter_change():
    # an output change that a parameter change d explains exactly gives |d|, whatever the columns' scales
    from valvejax._fit.uncertainty import solver_shift

    rng = np.random.default_rng(3)
    J = rng.standard_normal((400, 4)) * np.array([1e6, 1.0, 1e-4, 30.0])
    d = np.array([2e-7, -0.3, 5e3, 1e-2])
    np.testing.assert_allclose(solver_shift(J, J @ d), np.abs(d), rtol=1e-8)
    # a change the columns cannot explain (orthogonal to them) moves nothing
    r = rng.standard_normal(400)
    r -= J @ np.linalg.lstsq(J, r, rcond=None)[0]
    assert np.all(solver_shift(J, r) <= 1e-8 * np.abs(d))
    assert np.all(np.isinf(solver_shift(np.where(np.eye(400, 4) > 0, np.nan, J), J @ d)))


def test_local_minimum_against_model_misses_something():
    st, why = S.classify(**dict(GOOD, noise_ratio=4.0, start_costs=[10.0, 13.0, 10.2]))
    assert st == "suspect" and why.startswith("local minimum")
    st, why = S.classify(**dict(GOOD, noise_ratio=4.0, start_costs=[10.0, 10.3, 10.1]))
    assert st == "suspect" and why.startswith("model misses something") and "valvejax diagnose" in why


def test_whiteness_separates_white_from_correlated_noise():
    rng = np.random.default_rng(0)
    w = rng.standard_normal(5000)
    assert S.whiteness(w)[0]
    ar = np.zeros_like(w)
    for k in range(1, len(w)):
        ar[k] = 0.7 * ar[k - 1] + w[k]
    white, share = S.whiteness(ar)
    assert not white and share > 0.1  # 0.7^k exceeds the 99 % bound up to lag 9 of 50


def test_advice_names_the_experiment():
    assert "without dither" in S.advice_for("Fc", dither=True, v_max=1e-3, vs=1e-4, base="x")
    assert "Stribeck" in S.advice_for("vs", dither=False, v_max=1e-4, vs=1e-3, base="x")
    assert S.advice_for("sigma1", dither=False, v_max=1e-2, vs=1e-4, base="base advice") == "base advice"


def test_covering_scale_spans_the_other_minimum_in_physical_units():
    """With Fc fitted as Fs / (Fs/Fc), the interval of Fc must reach the other minimum's Fc, computed
    from the physical covariance (by finite differences of `to_phys` here, independently of
    `dphys_dtheta`), not from the ratio coordinate's error."""
    import valvejax as vj
    from valvejax._fit.problem import make_transform
    from valvejax._fit.uncertainty import covering_scale, inv_psd

    tr, _ = make_transform(vj.thesis(), ("Fc", "Fs"))
    assert tr.coupled
    tb = np.asarray(tr.to_theta([0.10, 0.15]))
    ta = np.asarray(tr.to_theta([0.05, 0.148]))  # Fc 50 % lower, Fs about the same
    rng = np.random.default_rng(0)
    J = rng.normal(size=(400, 2)) * np.array([3.0, 40.0])
    s2 = 1e-4
    C = s2 * inv_psd(J.T @ J)
    h = 1e-6
    D = np.stack([(np.asarray(tr.to_phys(tb + h * e)) - np.asarray(tr.to_phys(tb - h * e))) / (2 * h)
                  for e in np.eye(2)], axis=1)  # row: value, column: coordinate
    se_phys = np.sqrt(np.diag(D @ C @ D.T))
    want = np.maximum(1.0, np.abs(np.array([0.05, 0.148]) - np.array([0.10, 0.15])) / se_phys)
    got = covering_scale(ta, tb, J, s2, 2, tr)
    assert np.allclose(got, want, rtol=1e-4)
    assert got[0] * se_phys[0] >= 0.05 * (1 - 1e-6)  # Fc's widened error reaches the other minimum


def test_covering_scale_is_never_nan_where_a_saturated_coordinate_has_infinite_variance():
    """Study seed 0 at commit cae6b5c: Fc at Fs/Fc = 1 (its ratio coordinate saturated, dphys/dtheta = 0)
    with a Jacobian column of zeros (infinite variance there) made 0 * inf = NaN of every standard error.
    The coordinate a value does not depend on must leave it alone; what cannot be computed is unknown
    (inf), never NaN."""
    import valvejax as vj
    from valvejax._fit.problem import make_transform
    from valvejax._fit.uncertainty import covering_scale, inv_psd

    tr, _ = make_transform(vj.thesis(), ("Fc", "Fs"))
    tb = np.asarray(tr.to_theta([0.05, 0.05 * 1.0001]))
    tb[0] = -845.0  # the ratio coordinate deep in its saturation (Fs/Fc = 1)
    ta = tb.copy()
    ta[1] += 0.3  # another minimum at a larger Fs
    rng = np.random.default_rng(1)
    J = rng.normal(size=(300, 2))
    J[:, 0] = 0.0  # the log does not see the ratio coordinate
    s2 = 1e-4
    C = s2 * inv_psd(J.T @ J)
    assert not np.isfinite(C[0, 0])
    got = covering_scale(ta, tb, J, s2, 2, tr)
    assert np.all(~np.isnan(got)) and np.all(got >= 1.0), got
    dfs = abs(float(tr.to_phys(ta)[1]) - float(tr.to_phys(tb)[1]))
    dfs_dth = float(np.asarray(tr.dphys_dtheta(tb))[1, 1]) if np.ndim(tr.dphys_dtheta(tb)) == 2 else \
        float(np.asarray(tr.dphys_dtheta(tb))[1])
    assert np.isclose(got[1], max(1.0, dfs / (abs(dfs_dth) * np.sqrt(C[1, 1]))), rtol=1e-6)


def test_a_start_whose_model_is_not_finite_ends_failed_not_raising(tmp_path):
    """Every start non-finite in the first stage (Fc, Fs; here sigma0 = 1e7 N/m with a 1 ms RK4 step, which
    is unstable): `fit` and `fit_many` end `failed` with the reason. (They raised an IndexError from the
    first stage's shorter state before.)"""
    case = R.LogCase(seed=0, params=R.full_params({"Fc": 0.1, "Fs": 0.2}), knots=R.triangle_knots(3.3),
                     protocol="triangle", fs=200.0, noise_pct=0.5)
    log = vj.read_log(R.write_csv(str(tmp_path / "log.csv"), R.make_log(case)))
    valve = vj.set_params(vj.thesis(), {"sigma0": 1e7})
    kw = dict(guess=False, scan=False, multistart=0, search=None, method=vj.FixedStep(1e-3))
    names = ("Fc", "Fs", "sigma0")
    for res in (vj.fit(valve, log, names, **kw), vj.fit_many(valve, [log], names, **kw)[0]):
        assert isinstance(res, vj.FitResult)
        assert res.status == "failed" and "not finite" in res.status_reason
        assert set(res.values) == {"Fc", "Fs", "sigma0"} and not np.isfinite(res.stderr["Fs"])
