"""Diagnosis: the prewhitened score test is calibrated under H0, finds a
hidden effect, refits it to near the noise floor, says "none" without one,
and points to the signature of an effect outside the library."""

from typing import ClassVar

import jax.numpy as jnp
import numpy as np
import pytest
from scipy import stats
from scipy.signal import lfilter

import valvejax as vj
from valvejax._diagnose import diagnose as D
from valvejax import AbstractEffect
from valvejax._diagnose import statistics as _dstat
from valvejax._data import synthetic as _dsyn
from helpers import reference_log

R = pytest.importorskip("reference")  # the independent simulator (tests/reference.py)

FAST = ("Fc", "Fs")  # the fitted friction in the fast cases (the slow ones fit all of LuGre)


def _ar1(rng, n, phi):
    w = rng.normal(size=n)
    w[0] = 0.0  # x[0] = 0, x[k] = phi x[k-1] + w[k]
    return lfilter([1.0], [1.0, -phi], w)


def _binomial_band(alpha, trials, coverage=0.999):
    """The central `coverage` interval of the rejection rate of a test of
    size alpha over `trials` independent draws."""
    lo, hi = stats.binom.interval(coverage, trials, alpha)
    return lo / trials, hi / trials


def test_prewhitened_score_test_is_calibrated_and_naive_one_is_not():
    """Linear model with AR(1) noise (phi 0.8): the prewhitened LM statistic
    rejects at alpha (inside the 99.9 % binomial band around alpha over the
    draws: [0.034, 0.066] for 2000 draws; measured 0.0575 with this seed), the
    statistic that assumes white noise far more. Both sides of the band can
    fail: a statistic that is too small (e.g. over-whitened) rejects too
    rarely."""
    rng = np.random.default_rng(0)
    n, alpha, trials = 1500, 0.05, 2000
    t = np.linspace(0, 1, n)
    X = np.column_stack([np.ones(n), t])
    Z = np.sin(2 * np.pi * 3 * t)[:, None]  # a smooth candidate direction, not in the model
    crit = stats.chi2.isf(alpha, 1)
    Q, _ = np.linalg.qr(X)
    Zm = Z - Q @ (Q.T @ Z)
    rej_w = rej_naive = 0
    for _ in range(trials):
        y = _ar1(rng, n, 0.8)
        r = y - X @ np.linalg.lstsq(X, y, rcond=None)[0]
        rej_w += _dstat.lm_statistic(r, X, Z, [n]) > crit
        g = Zm.T @ r
        naive = float(g @ np.linalg.solve(Zm.T @ Zm, g)) / (r @ r / (n - 2))
        rej_naive += naive > crit
    lo, hi = _binomial_band(alpha, trials)
    assert lo <= rej_w / trials <= hi, (rej_w / trials, lo, hi)
    assert rej_naive / trials > 4 * alpha


def test_score_statistic_ignores_column_scale_and_survives_an_overflowed_jacobian():
    """The LM statistic does not depend on the scale of the nuisance columns; a column of 1e200 (a
    forward-mode Jacobian grown through many slips, seen on a reference log's baseline) gives the
    same statistic instead of 'SVD did not converge', and a non-finite column is left out."""
    rng = np.random.default_rng(3)
    n = 800
    t = np.linspace(0, 1, n)
    X = np.column_stack([np.ones(n), t, t ** 2])
    Z = np.sin(2 * np.pi * 3 * t)[:, None]
    y = _ar1(rng, n, 0.5) + 0.5 * Z[:, 0]
    r = y - X @ np.linalg.lstsq(X, y, rcond=None)[0]
    a = _dstat.lm_statistic(r, X, Z, [n])
    Xb = X * np.array([1.0, 1e200, 1e-30])
    assert a > 5.0
    np.testing.assert_allclose(_dstat.lm_statistic(r, Xb, Z, [n]), a, rtol=1e-8)
    Xn = np.column_stack([X[:, :2], np.full(n, np.inf)])
    np.testing.assert_allclose(_dstat.lm_statistic(r, Xn, Z, [n]), _dstat.lm_statistic(r, X[:, :2], Z, [n]), rtol=1e-10)


def _case(effect, seed, names=FAST, n_confirm=1, noise_pct=0.5, base_iter=30, max_iter=30, **kw):
    """The settings of experiments/diagnose_study.py are base_iter=60, max_iter=40."""
    lg = vj.hidden_effect_log(effect, seed=seed, noise_pct=noise_pct)
    base = D.refit(vj.thesis(), lg, names, max_iter=base_iter)
    dg = D.diagnose(base.valve, lg, names=names, baseline=base, n_confirm=n_confirm, max_iter=max_iter, **kw)
    return lg, dg


@pytest.mark.slow  # (the suite's 12 min) the default suite diagnoses a hidden flow force twice already: the CLI
# contract test (verdict, ranking, the error from > 3x to < 1.2x the floor) and notebook 03
def test_hidden_flow_force_is_found_and_the_error_falls_to_the_noise_floor():
    # no identification run of the leaders (the slow tests use it) to keep it short; two confirmations: at the least-squares
    # baseline (its friction absorbs the flow force, Fc 0.137 for 0.1) pwm_ripple's score statistic (83) is
    # above flow_force's (45)
    lg, dg = _case("flow_force", seed=5, n_confirm=2, full_fit=False)
    floor = _dsyn.hidden_noise_floor(lg, 0.5)
    assert dg.ranking[0]["effect"] == "flow_force"
    assert dg.verdict == "flow_force"
    # before naming it, every other testable candidate was refitted (`check_refit`) and fits worse
    assert all(r["nrmse_after"] is not None for r in dg.ranking if r["testable"])
    assert any("were refitted too before a verdict" in n for n in dg.notes), dg.notes
    assert dg.verdict_text.startswith("flow_force is supported:")
    assert dg.best_fit is dg.refits["flow_force"]
    assert [e.name for e in dg.best_fit.valve.effects] == ["flow_force"]
    assert dg.ranking[0]["nrmse_before"] > 3 * floor
    assert dg.ranking[0]["nrmse_after"] < 1.2 * floor
    kf = dg.refits["flow_force"].values["flow_force.Kf"]
    hidden = vj.EFFECTS["flow_force"].typical["Kf"]  # the hidden log's strength (typical), never a start here
    assert kf == pytest.approx(hidden, rel=0.15)
    d = dg.to_dict()
    for r in d["ranking"]:
        assert {"effect", "statistic", "p_value", "nrmse_before", "nrmse_after"} <= set(r)


def _row(effect, statistic, nrmse_after, lr=500.0, delta_bic=-400.0, nrmse_before=0.0269):
    return {"effect": effect, "statistic": statistic, "p_value": float(stats.chi2.sf(statistic, 1)),
            "nrmse_before": nrmse_before, "nrmse_after": nrmse_after, "lr": lr,
            "lr_p_value": float(stats.chi2.sf(lr, 1)), "delta_bic": delta_bic}


def test_verdict_is_the_best_refit_or_none():
    """The verdict is the best refit when it is significant (likelihood ratio, Delta BIC, a 10 % drop),
    clearly ahead of the runner-up, and at the floor; the score statistic is not required (the baseline's
    friction absorbs a missing stroke_force's signature: its statistic is below 6 while its refit reaches
    the floor). Two candidates the log cannot tell apart give no verdict and the separating experiment."""
    floor = 0.0120
    rows = [_row("pressure_friction", 4.8, 0.0128), dict(_row("sensor_lag", 32.7, 0.0241), lr_vs_leader=900.0)]
    v, kind, part, _, text = D._verdict(rows, 0.0269, 10, 0.01, 0.1, floor)
    assert v == "pressure_friction" and kind == "supported" and text.startswith("pressure_friction is supported")
    assert "next best sensor_lag" in text
    rows = [_row("force_saturation", 4.1, 0.0118), dict(_row("magnetic_hysteresis", 8.0, 0.0119), lr_vs_leader=3.0)]
    v, kind, part, _, text = D._verdict(rows, 0.0170, 10, 0.01, 0.1, floor)
    assert v is None and kind == "none" and part is None
    assert "cannot tell them apart" in text and D.SEPARATING_EXPERIMENT in text and "magnetic_hysteresis" in text
    rows[1]["lr_vs_leader"] = 20.0  # above chi2(1) at 0.01 / 10 (9.14), but both within the floor: a tie
    v, kind, part, _, text = D._verdict(rows, 0.0170, 10, 0.01, 0.1, floor)
    assert v is None and kind == "none" and "cannot tell them apart" in text and "both within the noise floor" in text
    rows[1]["nrmse_after"] = 0.0150  # the runner-up leaves an excess (0.56 of the floor's), the leader none
    assert D._verdict(rows, 0.0170, 10, 0.01, 0.1, floor)[0] == "force_saturation"
    rows = [_row("sensor_lag", 32.7, 0.0260)]  # significant, but less than 10 % better: weak only
    v, kind, part, _, text = D._verdict(rows, 0.0269, 10, 0.01, 0.1, floor)
    assert v is None and kind == "none" and "WEAK improvement only: sensor_lag" in text
    assert "NRMSE falls by less than 10 %" in text
    rows = [_row("sensor_lag", 32.7, 0.0128, lr=5.0, delta_bic=-2.0)]  # at the floor, but not significant
    v, kind, *_ = D._verdict(rows, 0.0269, 10, 0.01, 0.1, floor)
    assert v is None and kind == "none"


def test_a_leader_whose_runner_up_leaves_as_much_excess_error_is_a_tie():
    """The blind log force_saturation 1 (tests/reference.py, 6.3 s at 1 kHz, 0.43x typical) diagnosed with the
    baseline's local fit left out (2026-12-25): stroke_force 0.93 %, force_saturation 0.94 %, the estimated floor
    0.77 %, a whitened cost difference far above the critical value; the hidden force_saturation's refit had
    stopped at 1.25x the true floor. Its runner-up leaves 1.07x the leader's excess over the floor: a tie, not
    `supported` (it was a wrong verdict). The blind study's flow_force 0 (leader 1.010x, runner-up 1.048x the
    floor, ratio 4.7, its right verdict) stays `supported`."""
    f = 0.0077
    rows = [_row("stroke_force", 2024.9, 0.0093, lr=4444.8, delta_bic=-3353.9, nrmse_before=0.0277),
            dict(_row("force_saturation", 1500.0, 0.0094, nrmse_before=0.0277), lr_vs_leader=200.0)]
    v, kind, part, _, text = D._verdict(rows, 0.0277, 10, 0.01, 0.1, f)
    assert v is None and part is None and kind == "none", text
    assert "cannot tell them apart" in text and "1.07 x the leader's excess" in text, text
    f = 0.01613
    rows = [_row("flow_force", 300.0, 1.010 * f, nrmse_before=0.0268),
            dict(_row("coil_drift", 100.0, 1.048 * f, nrmse_before=0.0268), lr_vs_leader=200.0)]
    v, kind, *_ = D._verdict(rows, 0.0268, 10, 0.01, 0.1, f)
    assert v == "flow_force" and kind == "supported"
    assert D._clear_of(rows[0], rows[1], f)[1] == pytest.approx((1.048 ** 2 - 1) / (1.010 ** 2 - 1))


def test_a_leader_whose_twin_is_a_candidate_is_not_named():
    """A documented limit, tested as such (`AbstractEffect.twins`): position_friction and pressure_friction
    both scale the friction by a function of the spool position alone, so a refit cannot rank them. The blind
    study's pressure_friction 3 (tests/reference.py, 4.9 s at 500 Hz, 1.70x typical; diagnose_blind_8d2cc68.md):
    position_friction at 0.81 % (floor 0.80 %), the hidden pressure_friction's own search stopped at 1.09 %, a
    wrong `supported` verdict before this rule. Now `none`, saying what would tell them apart, either way round;
    a leader without a twin among the candidates is named as before."""
    assert vj.EFFECTS["position_friction"].twins.keys() == {"pressure_friction"}
    assert vj.EFFECTS["pressure_friction"].twins.keys() == {"position_friction"}
    f = 0.0080
    for lead, twin in (("position_friction", "pressure_friction"), ("pressure_friction", "position_friction")):
        rows = [_row(lead, 7.6, 0.0081, lr=1200.8, delta_bic=-968.2, nrmse_before=0.0112),
                dict(_row(twin, 3.0, 0.0109, nrmse_before=0.0112), lr_vs_leader=500.0),
                dict(_row("sensor_lag", 2.0, 0.0111, nrmse_before=0.0112), lr_vs_leader=600.0)]
        v, kind, part, _, text = D._verdict(rows, 0.0112, 10, 0.01, 0.1, f)
        assert v is None and part is None and kind == "none", text
        assert f"{lead} fits best" in text and f"{twin} is its twin" in text and "another load or supply pressure" in text
        rows[1]["nrmse_after"] = None  # the twin not refitted (no screen led with it): still a twin among the candidates
        v, kind, _, _, text = D._verdict(rows, 0.0112, 10, 0.01, 0.1, f)
        assert v is None and kind == "none" and f"{twin}: not refitted" in text
        rows[1]["nrmse_after"] = 0.0081  # a tie (the blind study's position_friction 1): the twin's advice, not
        # SEPARATING_EXPERIMENT's rates, reversals and holds, which change neither friction gain's shape in x
        v, kind, _, _, text = D._verdict(rows, 0.0112, 10, 0.01, 0.1, f)
        assert v is None and "cannot tell them apart" in text and f"{twin} is its twin" in text
        assert D.SEPARATING_EXPERIMENT not in text
        rows = [rows[0], rows[2]]  # no twin among the candidates (e.g. `candidates` left it out): named
        assert D._verdict(rows, 0.0112, 10, 0.01, 0.1, f)[:2] == (lead, "supported")


def test_a_significant_refit_above_the_floor_is_partial():
    """Issue 13's rule: significance is not enough. The force_saturation case of the slow test (the
    refit lowers the NRMSE from 7.58 % to 2.92 %, floor 1.17 %): `partial`, no verdict, with the share
    of the excess error explained; at the floor, or with a white residual, `supported`."""
    rows = [_row("force_saturation", 229.7, 0.0292, lr=1937.8, delta_bic=-1486.9, nrmse_before=0.0758),
            _row("flow_force", 710.8, 0.0438, nrmse_before=0.0758)]
    v, kind, part, expl, text = D._verdict(rows, 0.0758, 10, 0.01, 0.1, 0.0117)
    assert v is None and kind == "partial" and part == "force_saturation"
    assert expl == pytest.approx(100 * (0.0758 ** 2 - 0.0292 ** 2) / (0.0758 ** 2 - 0.0117 ** 2))
    assert text.startswith("partial: force_saturation explains 87 %")
    v, kind, *_ = D._verdict(rows, 0.0758, 10, 0.01, 0.1, 0.0117, {"force_saturation": True})
    assert v == "force_saturation" and kind == "supported"  # a white residual suffices
    v, kind, *_ = D._verdict(rows, 0.0758, 10, 0.01, 0.1, 0.0292 / 1.29)
    assert v == "force_saturation" and kind == "supported"  # within FLOOR_FACTOR x the floor


def test_screen_share_and_size_from_secants():
    """`_screen`: the residual along a secant gives its share of the residual's variance (per log centred)
    and the size it suggests (the secant's size times the least-squares coefficient, kept in 1/3..3);
    secants pointing the other way, or that are flat, are not chosen."""
    rng = np.random.default_rng(1)
    n = 4000
    z1, z2 = np.sin(np.linspace(0, 7, n)), np.linspace(-1, 1, n) ** 2
    r = 1.5 * z1 + 3.0 + 0.1 * rng.normal(size=n)  # 1.5 x the secant at size 0.8, plus an offset
    share, size = D._screen(r, [(0.8, z1), (2.5, -z2), (0.25, np.zeros(n))], [n])
    rc = r - r.mean()
    zc = z1 - z1.mean()
    assert share == pytest.approx((zc @ rc) ** 2 / (zc @ zc) / (rc @ rc), rel=1e-9) and share > 0.9
    assert size == pytest.approx(0.8 * (zc @ rc) / (zc @ zc), rel=1e-9)
    assert D._screen(-r, [(0.8, z1)], [n]) == (0.0, 0.0)  # the wrong sign: not this size
    assert D._screen(10 * r, [(0.8, z1)], [n])[1] == pytest.approx(0.8 * 3.0)  # the coefficient kept at 3


def test_noise_floor_nrmse_from_the_data():
    """The floor from the holds' spread over the clean output's spread, against the known noise."""
    lg = vj.hidden_effect_log(None, seed=4, noise_pct=0.5)
    y = np.asarray(lg.y)
    sig = 0.005 * float(np.ptp(y))  # hidden_effect_log: noise std noise_pct % of the span
    clean_var = float(np.var(y)) - sig ** 2
    assert D.noise_floor_nrmse(lg) == pytest.approx(sig / np.sqrt(clean_var), rel=0.1)


def test_no_hidden_effect_gives_no_verdict():
    """One seed here; the false-positive rate over 20 seeds is the slow test
    below. No verdict means: no effect is added (the best fit is the
    baseline), and every refitted candidate fails at least one of the
    criteria of a verdict, recomputed here from the ranking's numbers."""
    lg, dg = _case(None, seed=21, full_fit=False)  # the identification run's effect on the rate: the slow test
    assert dg.verdict is None, dg.verdict_text
    assert dg.best_fit is dg.baseline and len(dg.best_fit.valve.effects) == 0
    assert dg.ranking[0]["nrmse_before"] < 1.1 * _dsyn.hidden_noise_floor(lg, 0.5)
    m, alpha = len(dg.ranking), dg.alpha
    refitted = [r for r in dg.ranking if r["nrmse_after"] is not None]
    assert refitted, "the leaders are refitted even without an effect"
    for r in refitted:
        verdict_ok = (r["lr_p_value"] * m < alpha and r["delta_bic"] < -10
                      and r["nrmse_after"] <= 0.9 * r["nrmse_before"])
        assert not verdict_ok, r
        assert r["nrmse_after"] > 0.9 * r["nrmse_before"], r  # no refit takes 10 % off the noise
    assert " is supported:" not in dg.verdict_text
    assert dg.to_dict()["verdict"] is None


def _must_not_run(*a, **k):
    raise AssertionError("a search that the noise floor should have stopped ran")


def _floor_logs(tmp_path, effects, name):
    """A 6 s ramp at 500 Hz from the reference, Fc and Fs drawn away from the preset (seed [4, 0]), `effects` hidden.
    The rest of the friction is the reference's default, the preset's: these tests check when a search stops,
    which needs a baseline at the floor, and an Fc, Fs baseline reaches it only so (with all six parameters
    drawn, seed 4's reached 2.4x); the stop rule itself reads only the refit's error and residual."""
    rng = np.random.default_rng([4, 0])
    fc = R._loguniform(rng, 0.06, 0.16)
    fs = fc * float(rng.uniform(1.5, 2.5))
    case = R.DiagnosisCase(seed=0, params=R.full_params({"Fc": fc, "Fs": fs}), knots=R.thesis_exp_knots(6.0, 12.0),
                           protocol="fast_ramp", fs=500.0, drive="voltage", log_current=False, effects=effects,
                           noise_pct=0.5, noise_filter_hz=50.0, effect=next(iter(effects), None), strength=1.0)
    return reference_log(R, case, tmp_path / name)


def _null_at_floor(tmp_path):
    lg = _floor_logs(tmp_path, {}, "null.csv")
    base = D.baseline_fit(vj.thesis(), lg, FAST, max_iter=30)
    floor, nr0 = D.noise_floor_nrmse([lg]), D._total_nrmse(base, [lg])
    assert nr0 < floor / 0.9 and D._quiet(base, [lg]), (nr0, floor)  # the premise: at the floor, quiet
    return lg, base


def test_searches_stop_at_the_noise_floor(tmp_path, monkeypatch):
    """A null log from the reference (a 6 s ramp at 500 Hz, Fc and Fs drawn away from the preset, no
    effect): the baseline (`baseline_fit` of Fc, Fs from the preset) reaches the noise floor with a quiet
    residual, so a verdict would need the NRMSE 10 % below it; `diagnose` refits each leader from null only
    (the multi-start, continuation and identification runs never start) and says so in its notes."""
    lg, base = _null_at_floor(tmp_path)
    monkeypatch.setattr(D, "fit", _must_not_run)
    monkeypatch.setattr(D, "effect_start", _must_not_run)
    dg = D.diagnose(base.valve, lg, names=FAST, baseline=base, n_confirm=1, max_iter=30)
    assert dg.verdict is None and dg.verdict_kind == "none"
    assert any("refitted from null only" in n for n in dg.notes), dg.notes
    assert any(r["nrmse_after"] is not None for r in dg.ranking)  # the leaders were still refitted


@pytest.mark.slow  # (109 s with the test above in one; the suite's 12 min)
def test_a_confirmation_stops_at_the_floor_only_with_a_quiet_residual(tmp_path, monkeypatch):
    """On the null log above a confirmation whose from-null refit is within EARLY_STOP of the given floor
    stops there, with the friction refitted too. Where the residual is not quiet (the same log with a
    supply-pressure ripple, outside the library, on the output, which the floor's estimate on the holds
    takes for noise, so that the baseline sits below the estimated floor) the search goes on (`diagnose`
    tests the baseline's residual the same way)."""
    lg, base = _null_at_floor(tmp_path)
    monkeypatch.setattr(D, "fit", _must_not_run)
    monkeypatch.setattr(D, "effect_start", _must_not_run)
    rf = D.confirm_refit(base, [lg], FAST, "force_saturation", floor_nrmse=1.0, max_iter=30)
    assert set(rf.names) == set(FAST) | set(D.effect_names_of("force_saturation"))
    lr = _floor_logs(tmp_path, {"supply_ripple": R.effect_at("supply_ripple", 2.0)}, "ripple.csv")
    base_r = D.refit(base.valve, lr, FAST, max_iter=30)  # (from the friction fitted on the clean log)
    nr0_r, floor_r = D._total_nrmse(base_r, [lr]), D.noise_floor_nrmse([lr])
    assert 0.9 * nr0_r < floor_r, (nr0_r, floor_r)  # by the floor alone the searches would be skipped
    assert not D._quiet(base_r, [lr])
    monkeypatch.setattr(D, "CONFIRM_STARTS", ())  # (straight to the continuation run, then the sentinel)
    with pytest.raises(AssertionError, match="should have stopped"):
        D.confirm_refit(base_r, [lr], FAST, "force_saturation", floor_nrmse=floor_r, max_iter=30)


def test_effect_start_scans_past_the_screens_short_size(tmp_path):
    """A log valvejax did not make (`tests/reference.py`: a 6 s ramp at 500 Hz, Fc and Fs drawn away from the
    preset, force_saturation at a drawn strength): the baseline (Fc, Fs refitted from the preset) absorbs part of
    the effect, so the screen's linearised size falls short of it, and the confirmation's identification run
    would start there (the slow full-LuGre force_saturation case stopped at 1.9x the floor). `effect_start`
    (a grid of sizes, each with a start scan of Fc, Fs) picks a size nearer the truth: within a grid step of
    it here (measured: truth 2.03, screen 1.47, pick 1.96)."""
    rng = np.random.default_rng([21, 0])
    strength = R._loguniform(rng, 0.5, 3.0)  # never a grid point (EFFECT_SCAN holds 0.1-3 x typical)
    fc = R._loguniform(rng, 0.06, 0.16)
    fs = fc * float(rng.uniform(1.5, 2.5))
    case = R.DiagnosisCase(seed=0, params=R.full_params({"Fc": fc, "Fs": fs}), knots=R.thesis_exp_knots(6.0, 12.0),
                           protocol="fast_ramp", fs=500.0, drive="voltage", log_current=False,
                           effects={"force_saturation": R.effect_at("force_saturation", strength)}, noise_pct=0.5,
                           noise_filter_hz=50.0, effect="force_saturation", strength=strength)
    lg = reference_log(R, case, tmp_path / "force_saturation.csv")
    # the hidden size in valvejax's units (times its typical s), from the reference's own value
    strength = case.effects["force_saturation"]["s"] / float(vj.EFFECTS["force_saturation"].typical["s"])
    base = D.refit(vj.thesis(), lg, FAST, max_iter=30)
    size = {t.effect: t for t in D.score_tests(base, [lg], ["force_saturation"])[0]}["force_saturation"].size
    f0 = D.effect_start(base, [lg], FAST, "force_saturation", size)
    assert abs(np.log(f0 / strength)) < abs(np.log(size / strength)), (f0, size, strength)
    lo, hi, n = D.EFFECT_SCAN
    assert abs(np.log(f0 / strength)) < np.log(hi / lo) / (n - 1), (f0, strength)  # within one grid step


@pytest.mark.slow  # (292 s beside two study processes on 2 cores: a full-LuGre baseline and an identification run)
def test_identification_run_searches_the_friction_globally(tmp_path):
    """A blind study log (`random_diagnosis_case(1, "flow_force")`: a 7 s ramp at 500 Hz, all six friction
    parameters and the flow force's strength drawn; Fs/Fc 1.86, far from the preset): at 2f64ecb, where the
    baseline's fit and a confirmation's identification run had the local start only, the baseline stopped in
    another valley (Fs 0.39 for 0.60) and the refit with the flow force stayed there (4.4x the noise floor's NRMSE; the
    diagnosis said `partial`: coil_drift). With identification's global phase (`identification_refit`) it
    reaches the floor and the strength (measured: 1.02x the floor, Kf 11.76 for 11.81)."""
    case = R.random_diagnosis_case(1, "flow_force")
    lg = reference_log(R, case, tmp_path / "flow_force.csv")
    floor = D.noise_floor_nrmse([lg])
    base = D.baseline_fit(vj.thesis(), lg, D.LUGRE, floor_nrmse=floor)
    rf = D.identification_refit(base, [lg], D.LUGRE, "flow_force")
    assert D._total_nrmse(rf, [lg]) < D.FLOOR_FACTOR * floor, (D._total_nrmse(rf, [lg]), floor)
    kf = case.effects["flow_force"]["Kf"]  # (the reference's own value, N/(m bar), as valvejax's Kf)
    assert abs(rf.values["flow_force.Kf"] / kf - 1.0) < 0.15, (rf.values, kf)


@pytest.mark.slow  # (488 s on one core, a fresh compilation cache: a full-LuGre baseline, 4 confirmations, 6 checks)
def test_a_leader_is_checked_against_every_candidate_before_it_is_named(tmp_path):
    """The blind log flow_force 6 (`random_diagnosis_case(6, "flow_force")`: a 7.3 s ramp at 500 Hz, the flow force
    at 2.08x typical, the friction drawn): the baseline's friction absorbs the flow force so far that neither screen
    shortlists it (score statistic 0.8, share 2e-5, ranked 10th), and at f15b52d magnetic_hysteresis, refitted from
    the shortlist, was named `supported` (a wrong verdict; `diagnose_blind_f15b52d.md`). With every candidate outside
    the shortlist refitted (`check_refit`) the flow force reaches the floor as well, and the two cannot be told apart
    on this one ramp: no effect is named."""
    case = R.random_diagnosis_case(6, "flow_force")
    lg = reference_log(R, case, tmp_path / "flow_force.csv")
    dg = D.diagnose(vj.thesis(), [lg])
    note = [n for n in dg.notes if "were refitted too before a verdict" in n]
    assert note and "flow_force" in note[0], dg.notes  # outside the shortlist: checked, not confirmed
    floor = D.noise_floor_nrmse([lg])
    assert D._total_nrmse(dg.refits["flow_force"], [lg]) < D.FLOOR_FACTOR * floor
    assert dg.verdict_kind != "supported" or dg.verdict == "flow_force", dg.verdict_text


class FlowMeterCyclicError(AbstractEffect):
    """Outside the library: a turbine flow meter's cyclic error, y_m = y + a sin(2 pi y / P) (L/min)."""

    a: float
    P: float = 4.0
    name: ClassVar[str] = "test_cyclic_meter_error"

    @classmethod
    def null(cls):
        return cls(a=jnp.zeros(()))

    def output(self, y, ctx):
        return y + self.a * jnp.sin(2 * jnp.pi * y / self.P)


@pytest.mark.slow
def test_effect_outside_the_library_gives_none_or_weak_and_its_signature():
    lg, dg = _case(FlowMeterCyclicError(a=jnp.asarray(0.4)), seed=7)
    top = dg.ranking[0]
    assert dg.verdict is None and dg.verdict_kind in ("none", "partial"), dg.verdict_text  # never "supported"
    if dg.verdict_kind == "partial":  # a library effect soaks up part of it, far from the noise floor
        assert dg.ranking[0]["nrmse_after"] > 2 * _dsyn.hidden_noise_floor(lg, 0.5)
        assert dg.verdict_text.startswith("partial: ") and "something remains" in dg.verdict_text
    else:  # "none"
        assert "no candidate" in dg.verdict_text
    assert dg.signature["strongest"] in dg.verdict_text  # the text names what the residual correlates with
    assert dg.signature["strongest"] in ("position", "current level"), dg.signature
    assert top["nrmse_before"] > 3 * _dsyn.hidden_noise_floor(lg, 0.5)


def _short(reason):
    return pytest.mark.xfail(reason=reason, strict=False)


# The hidden effect at its typical strength on the thesis friction (seed 3), diagnosed as the CLI does:
# `diagnose(thesis, log)` with its defaults (baseline_fit, n_confirm 3, each leader refitted by the
# identification engine from a grid of strengths that does not hold 1 x typical). Criterion (issue 4): the
# hidden effect ranks first, is the verdict, and the NRMSE after < 1.3 x the noise floor.
@pytest.mark.slow
@pytest.mark.parametrize("effect", [
    pytest.param("flow_force", marks=pytest.mark.xfail(strict=True, reason=(
        "measured 2026-12-15: the identification baseline already absorbs it (NRMSE 2.78 %, floor 1.17 %), its "
        "refits stop at 2.5x the floor and magnetic_hysteresis leads as partial (2.40 %); passed with the plain "
        "refit as baseline and 1 x typical among the starts; still fails on commit f6f8962 and on b8e4acb (2026-12-21, "
        "effect_start): the baseline's Fs is 1.6 N for 0.2, the screen's statistic 0.9; the identification run "
        "from the scan's 0.1 x or the screen's 0.83 x typical ends at Kf 16.8 / 16.5 (17 hidden) but NRMSE "
        "2.40 % / 2.34 % against a 1.16 % floor, `suspect`: its friction stops in another valley"))),
    "coil_drift",
    "force_saturation",  # a strict xfail until effect_start (2026-12-21): see the README's slow tests
    "stroke_force",  # a strict xfail until effect_start (2026-12-21)
    "overlap", "pwm_ripple",
    pytest.param("magnetic_hysteresis", marks=_short("before the identification run of the leaders: ranks 2nd, "
                                                     "force_saturation's refit reaches 1.18 % (floor 1.19 %); with "
                                                     "it (commit f6f8962, a plain script): first at 0.98x the floor "
                                                     "but verdict none; still fails on commit 2ef46a8")),
    pytest.param("sensor_lag", marks=_short("ranks 2nd: pwm_ripple wins wrongly (before the identification run "
                                            "of the leaders: 1.30 % against 1.42 %, floor 1.19 %); still fails "
                                            "with it")),
])
def test_hidden_effect_ranks_first_full_lugre(effect):
    lg = vj.hidden_effect_log(effect, seed=3, noise_pct=0.5)
    dg = D.diagnose(vj.thesis(), lg, names=vj.LUGRE)
    assert dg.ranking[0]["effect"] == effect, dg.verdict_text
    assert dg.verdict == effect, dg.verdict_text
    assert dg.ranking[0]["nrmse_after"] < 1.3 * _dsyn.hidden_noise_floor(lg, 0.5)


@pytest.mark.slow
def test_false_positive_rate_over_seeds():
    """alpha = 0.01 family-wise (Bonferroni): expect at most a few in 20."""
    fp = sum(_case(None, seed=100 + s, base_iter=60, max_iter=40)[1].verdict is not None for s in range(20))
    assert fp <= 2


@pytest.mark.slow
def test_two_effects_in_turn():
    from valvejax import typical_effect

    vl = vj.thesis().with_effect(typical_effect("flow_force"))
    lg = vj.hidden_effect_log(typical_effect("coil_drift"), valve=vl, seed=9)
    base = D.refit(vj.thesis(), lg, FAST, max_iter=30)
    d1 = D.diagnose(base.valve, lg, names=FAST, baseline=base, n_confirm=2, max_iter=30)
    # with two effects one alone rarely reaches the floor: `partial` (issue 13); the greedy loop adds it
    first = d1.verdict or d1.partial
    assert first in ("flow_force", "coil_drift"), d1.verdict_text
    d2 = D.diagnose(d1.best_fit.valve, lg, names=FAST, n_confirm=2, max_iter=30)
    assert d2.verdict_kind == "supported", d2.verdict_text
    assert {first, d2.verdict} == {"flow_force", "coil_drift"}
    assert D._total_nrmse(d2.best_fit, [lg]) < 1.2 * _dsyn.hidden_noise_floor(lg, 0.5)
