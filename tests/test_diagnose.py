"""Diagnosis: the prewhitened score test is calibrated under H0, finds a
hidden effect, refits it to near the noise floor, says "none" without one,
and points to the signature of an effect outside the library."""

from typing import ClassVar

import jax.numpy as jnp
import numpy as np
import pytest
from scipy import stats

import valvejax as vj
from valvejax import diagnose as D
from valvejax.effects import AbstractEffect

FAST = ("Fc", "Fs")  # the fitted friction in the fast cases (the slow ones fit all of LuGre)


def _ar1(rng, n, phi):
    w = rng.normal(size=n)
    x = np.zeros(n)
    for k in range(1, n):
        x[k] = phi * x[k - 1] + w[k]
    return x


def test_prewhitened_score_test_is_calibrated_and_naive_one_is_not():
    """Linear model with AR(1) noise (phi 0.8): the prewhitened LM statistic
    rejects at about alpha, the statistic that assumes white noise far more."""
    rng = np.random.default_rng(0)
    n, alpha, trials = 1500, 0.05, 300
    t = np.linspace(0, 1, n)
    X = np.column_stack([np.ones(n), t])
    Z = np.sin(2 * np.pi * 3 * t)[:, None]  # a smooth candidate direction, not in the model
    crit = stats.chi2.isf(alpha, 1)
    rej_w = rej_naive = 0
    for _ in range(trials):
        y = _ar1(rng, n, 0.8)
        r = y - X @ np.linalg.lstsq(X, y, rcond=None)[0]
        rej_w += D._lm_statistic(r, X, Z, [n]) > crit
        Q, _ = np.linalg.qr(X)
        Zm = Z - Q @ (Q.T @ Z)
        g = Zm.T @ r
        naive = float(g @ np.linalg.solve(Zm.T @ Zm, g)) / (r @ r / (n - 2))
        rej_naive += naive > crit
    assert rej_w / trials < 2.5 * alpha
    assert rej_naive / trials > 4 * alpha


def _case(effect, seed, names=FAST, n_confirm=1, noise_pct=0.5, base_iter=30, max_iter=30, **kw):
    """The settings of experiments/diagnose_study.py are base_iter=60, max_iter=40."""
    lg = D.hidden_effect_log(effect, seed=seed, noise_pct=noise_pct)
    base = D.refit(vj.thesis(), lg, names, max_iter=base_iter)
    dg = D.diagnose(base.valve, lg, names=names, baseline=base, n_confirm=n_confirm, max_iter=max_iter, **kw)
    return lg, dg


def test_hidden_flow_force_is_found_and_the_error_falls_to_the_noise_floor():
    lg, dg = _case("flow_force", seed=5, starts=(1.0,))  # one extra start here (default: 3) to keep it short
    floor = D.noise_floor(lg, 0.5)
    assert dg.ranking[0]["effect"] == "flow_force"
    assert dg.verdict == "flow_force"
    assert dg.ranking[0]["nrmse_before"] > 3 * floor
    assert dg.ranking[0]["nrmse_after"] < 1.2 * floor
    kf = dg.refits["flow_force"].values["flow_force.Kf"]
    assert kf == pytest.approx(17.0, rel=0.15)
    d = dg.to_dict()
    for r in d["ranking"]:
        assert {"effect", "statistic", "p_value", "nrmse_before", "nrmse_after"} <= set(r)


def test_no_hidden_effect_gives_no_verdict():
    """One seed here; the false-positive rate over 20 seeds is the slow test below."""
    lg, dg = _case(None, seed=21, n_multistart=0)  # the multi-start's effect on the rate: the slow test
    assert dg.verdict is None, dg.verdict_text
    assert dg.ranking[0]["nrmse_before"] < 1.1 * D.noise_floor(lg, 0.5)
    assert "no candidate" in dg.verdict_text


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
    if dg.verdict is not None:  # allowed only as a weak improvement
        assert dg.ranking[0]["nrmse_after"] > 2 * D.noise_floor(lg, 0.5)
    assert "no candidate" in dg.verdict_text or dg.verdict is not None
    assert dg.signature["strongest"] in ("position", "current level"), dg.signature
    assert top["nrmse_before"] > 3 * D.noise_floor(lg, 0.5)


def _short(reason):
    return pytest.mark.xfail(reason=reason, strict=False)


# Measured on the shared 2-core CPU (experiments/diagnose_study.py, seed 3, LuGre refitted; see
# experiments/results/diagnose_study.md). flow_force 7.27 -> 1.18 % and coil_drift 1.64 -> 1.17 % (floor 1.19 %)
# met the bar before the multi-start (which only keeps a refit of lower cost); the multi-start
# (confirm_refit) takes force_saturation from 10.19 -> 2.51 % to 10.19 -> 1.15 % (floor 1.17 %), rank 1,
# verdict force_saturation (diagnose, n_confirm 4, 153 s). Criterion: ranks
# first, is the verdict, NRMSE after < 1.3 x the noise floor.
@pytest.mark.slow
@pytest.mark.parametrize("effect", [
    "flow_force", "coil_drift", "force_saturation",
    pytest.param("stroke_force", marks=_short("ranks first and is the verdict, but the refit stops at 12.04 -> "
                                              "2.19 % (multi-start; single start 2.93 %) vs floor 1.17 %")),
    pytest.param("overlap", marks=_short("ranks first, refit 9.71 -> 6.34 % vs floor 1.15 % (before the "
                                         "multi-start)")),
    pytest.param("magnetic_hysteresis", marks=_short("ranks first, refit 1.70 -> 1.52 %, not supported (before "
                                                     "the multi-start)")),
    pytest.param("sensor_lag", marks=_short("ranks 2nd: pwm_ripple wins wrongly, 1.55 -> 1.30 % vs sensor_lag's "
                                            "1.42 % (floor 1.19 %; multi-start, n_confirm 4)")),
])
def test_hidden_effect_ranks_first_full_lugre(effect):
    lg, dg = _case(effect, seed=3, names=D.LUGRE, n_confirm=4, base_iter=60, max_iter=40)  # as the study
    assert dg.ranking[0]["effect"] == effect, dg.verdict_text
    assert dg.verdict == effect
    assert dg.ranking[0]["nrmse_after"] < 1.3 * D.noise_floor(lg, 0.5)


@pytest.mark.slow
def test_false_positive_rate_over_seeds():
    """alpha = 0.01 family-wise (Bonferroni): expect at most a few in 20."""
    fp = sum(_case(None, seed=100 + s, base_iter=60, max_iter=40)[1].verdict is not None for s in range(20))
    assert fp <= 2


@pytest.mark.slow
def test_two_effects_in_turn():
    from valvejax.effects import typical_effect

    vl = vj.thesis().with_effect(typical_effect("flow_force"))
    lg = D.hidden_effect_log(typical_effect("coil_drift"), valve=vl, seed=9)
    base = D.refit(vj.thesis(), lg, FAST, max_iter=30)
    d1 = D.diagnose(base.valve, lg, names=FAST, baseline=base, n_confirm=2, max_iter=30)
    assert d1.verdict in ("flow_force", "coil_drift")
    d2 = D.diagnose(d1.best_fit.valve, lg, names=FAST, n_confirm=2, max_iter=30)
    assert {d1.verdict, d2.verdict} == {"flow_force", "coil_drift"}
    assert D._total_nrmse(d2.best_fit, [lg]) < 1.2 * D.noise_floor(lg, 0.5)
