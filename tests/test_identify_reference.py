"""Identification on logs valvejax did not make (issue 12): random cases of
the independent simulator `tests/reference.py` (friction drawn over the
global range, protocol shape, sampling, drive, noise and dither at random),
shortened to 6 s (at most 1 kHz; one to 12 s at 2 kHz), fitted with the CLI defaults (`fit_many(thesis, [log],
LUGRE)`: the loop-geometry start and the scans, never the truth).

What must hold on every log, whatever the search finds: no confident wrong
answer. A parameter the fit reports as determined by the log (relative
standard error <= 5 %, not at a bound) in an `ok` fit is within 10 % of the
truth; a parameter not determined is said to be, with advice; the standard
errors of a `suspect` fit are labelled as such. The accuracy and the SE
coverage over many logs are study results (experiments/results/identify_study.md)."""

import numpy as np
import pytest

import valvejax as vj
from valvejax._fit import status as S
from helpers import reference_log, short_identification_case

R = pytest.importorskip("reference")

# the first four of a fixed sequence, not picked by outcome (303 was a confident wrong answer, Fs 0.659 for
# 1.014 N reported `ok`, before the second-opinion start and Fc = Fs / ratio; now `suspect`, Fs flagged)
SEEDS = (300, 301, 302, 303, pytest.param(315, marks=pytest.mark.slow))  # 315: the first seed after them with a
# dither on a voltage-driven coil logged with its current (the lagged command reference's case, benchmarks/README.md),
# not picked by outcome; `slow` since 2026-12-25 (46 s of the suite's 12 min; the four above stay in the default suite)


def _no_confident_wrong_answer(res, truth):
    assert res.status in ("ok", "suspect"), res.status_reason
    for k in vj.LUGRE:
        err = abs(res.values[k] / truth[k] - 1.0)
        if res.identifiable[k] and res.status == "ok":  # a confident answer must be right
            assert err <= 0.10, (k, res.values[k], truth[k], res.stderr[k], res.status_reason)
        elif not res.identifiable[k]:  # not determined: said so, with advice naming it
            assert any(a.startswith(f"{k} is not determined") for a in res.advice), res.advice
    if res.status == "suspect":  # its standard errors are labelled as those of a suspect fit
        assert res.advice[0].startswith("the fit is suspect: "), res.advice
        assert "[standard error of a suspect fit]" in res.summary()
    assert np.isfinite(res.noise_ratio)


@pytest.mark.parametrize("seed", SEEDS)
def test_no_confident_wrong_answer_on_a_reference_log(seed, tmp_path):
    case = short_identification_case(R, seed, duration=6.0, fs_max=1000.0)
    truth = {k: float(case.params[k]) for k in vj.LUGRE}
    lg = reference_log(R, case, tmp_path / f"id_{seed}.csv")
    res = vj.fit_many(vj.thesis(), [lg], vj.LUGRE)[0]
    assert isinstance(res, vj.FitResult), res
    assert all(res.initial[k] != truth[k] for k in ("Fc", "Fs"))  # the start is not the truth
    _no_confident_wrong_answer(res, truth)


def test_an_ill_conditioned_reference_log_is_reported_so(tmp_path):
    """The study's seed 31 (a current-driven up-down ramp, flagged ill-conditioned in
    experiments/results/identify_study.md), shortened to 12 s at 2 kHz: a slip is marginal, so the
    reference itself moves with its solver (DOP853 at rtol 1e-12 against its default odeint: 2.1 noise stds
    RMS, measured 2026-12-22; checked here), and valvejax's fit from the preset with the CLI defaults says
    so: `suspect`, ill-conditioned (its RK4 and the independent adaptive solver disagree at the estimate),
    its standard errors labelled, no confident wrong answer."""
    case = short_identification_case(R, 31, duration=12.0, fs_max=2000.0)
    truth = {k: float(case.params[k]) for k in vj.LUGRE}
    raw = R.make_log(case)
    other = R.simulate_valve(case.params, case.knots, raw["t"], drive=case.drive, dither=case.dither,
                             effects=case.effects, rtol=1e-12, method="DOP853").q
    d = other - raw["q_clean"]
    assert np.std(d) > 0.5 * raw["noise_std"]  # the log is ill-conditioned: the reference moves with its solver
    lg = reference_log(R, case, tmp_path / "id_31.csv")
    res = vj.fit_many(vj.thesis(), [lg], vj.LUGRE)[0]
    assert isinstance(res, vj.FitResult), res
    assert all(res.initial[k] != truth[k] for k in ("Fc", "Fs"))
    assert res.status == "suspect" and "ill-conditioned: at the estimate" in res.status_reason, res.status_reason
    rms, worst = res.reproducibility[:2]
    assert rms > S.REPRODUCIBLE_SIGMA or worst > S.REPRODUCIBLE_SPAN
    _no_confident_wrong_answer(res, truth)



WRONG_301 = {"Fc": 0.16044, "Fs": 0.17572, "vs": 2.5474e-05, "sigma0": 98332.7, "sigma1": 1321.05, "sigma2": 47.134}


def test_a_rival_with_the_stribeck_drop_not_passed_is_fitted_before_an_ok(tmp_path):
    """Reference seed 301 (the first test's), the fit started at the minimum that the batched fit with the
    LM's one pass (`lm_solve(one_pass=True)`) reached on 2026-12-25, WRONG_301: vs far below the fastest
    slide, so the fit reads Fc from the slides. Alone, that minimum ends `ok` with Fc = 0.1605 N +- 0.7 %, 45 %
    off the truth's 0.110 N (measured with `stribeck_alternative` switched off). The log's slides stay below
    the truth's vs (7.5e-4 m/s), so a large vs with Fc anywhere below explains the log as well;
    `stribeck_alternative`'s fit (vs held above the slides) finds it, and there is no confident wrong answer."""
    case = short_identification_case(R, 301, duration=6.0, fs_max=1000.0)
    truth = {k: float(case.params[k]) for k in vj.LUGRE}
    lg = reference_log(R, case, tmp_path / "id_301.csv")
    res = vj.fit(vj.set_params(vj.thesis(), WRONG_301), [lg], vj.LUGRE, guess=False, scan=False, search=None)
    assert res.n_starts >= 3  # the start, its second opinion and the rival (held, then free where it wins)
    _no_confident_wrong_answer(res, truth)
    assert not (res.identifiable["Fc"] and abs(res.values["Fc"] / truth["Fc"] - 1.0) > 0.10), res.summary()
