"""The honest end state of a fit: `ok`, `suspect` (with the reason) or
`failed`, and which parameters the log does not determine (with the
experiment that would).

A fit is `ok` only when the evidence supports it: the optimiser stopped by
its rules, no parameter sits at a bound, the model reproduces the log at the
solver's accuracy, and the cost is within OK_NOISE_RATIO of the noise floor
estimated from the data, or the residual is white. Otherwise it is
`suspect`, and the reason says which case it is:

- a local minimum: the starts ended at different costs, none near the floor;
- the model misses something: every start ended at the same excess cost
  (then `valvejax diagnose` looks for the missing effect);
- ill-conditioned: at the estimate a marginal stick-slip event moves with
  the solver (the fit's against an independent one), so the fit cannot be
  reproduced at the solver's accuracy (a log whose truth is marginal too, or
  an estimate next to a change of the slip count); the estimates' shift it
  causes is part of their errors;
- a parameter at its bound, or the optimiser did not stop by its rules.
"""

import math

import numpy as np

OK_NOISE_RATIO = 1.1
"""A fit's cost may be at most this many times the noise floor to be `ok` (the floor is estimated from the
data; the study's fits at the truth measure how close it is: experiments/results/identify_study.md)."""

SAME_COST_RTOL = 0.05
"""Starts whose final costs are within this relative spread "end at the same cost"."""

REPRODUCIBLE_SIGMA = 0.5
"""The model's output may move by at most this many noise stds (RMS) between
the fit's solver and an independent one (`StepPolicy.for_check`) for the log to count as reproducible..."""

REPRODUCIBLE_SPAN = 0.01
"""... by at most this fraction of the output span at any sample (one slip moving) ..."""

REPRODUCIBLE_SHIFT_SE = 1.0
"""... and the shift of an estimate that this change causes (projected on the Jacobian) may be at most this many
of its statistical standard errors (beyond it the solver's error, not the noise, sets the estimate)."""

DETERMINED_REL_SE = 0.05
"""A parameter is determined by the log when its relative standard error is at most this."""

Z99 = 2.5758293035489004


def whiteness(r, max_lag: int = 50) -> tuple[bool, float]:
    """Whether a residual series is white: the share of its autocorrelations
    at lags 1..max_lag outside the 99 % bounds +-2.576/sqrt(n) is at most 5 %.
    Returns (white, share outside)."""
    r = np.asarray(r, dtype=float) - np.mean(r)
    n = r.shape[0]
    if n < 4 * max_lag:
        return False, 1.0
    f = np.fft.rfft(r, 2 * n)
    ac = np.fft.irfft(f * np.conj(f))[: max_lag + 1]
    ac = ac / max(ac[0], 1e-300)
    share = float(np.mean(np.abs(ac[1:]) > Z99 / math.sqrt(n)))
    return share <= 0.05, share


def advice_for(name: str, *, dither: bool, v_max: float | None, vs: float | None, base: str) -> str:
    """What experiment would determine parameter `name` that this log does not."""
    if dither and name in ("Fc", "Fs", "vs", "sigma0"):
        return ("a ramp without dither (the dither keeps the spool moving, so stick-slip and the friction "
                "levels do not show)")
    if name in ("Fc", "vs", "sigma2") and v_max is not None and vs is not None and v_max < 3.0 * vs:
        return (f"a ramp fast enough that the spool slides well above the Stribeck velocity (here it never "
                f"exceeds {v_max:.2g} m/s against vs = {vs:.2g} m/s)")
    return base


def at_floor(noise_ratio: float, white: bool) -> bool:
    """The evidence an `ok` needs on the misfit: the cost within OK_NOISE_RATIO of the noise floor, or a
    white residual (`classify`; `fit.stribeck_alternative` asks it of a fit before its status)."""
    return noise_ratio <= OK_NOISE_RATIO or white


def classify(*, converged: bool, finite: bool, at_bound: list, noise_ratio: float, white: bool,
             start_costs: list, reproducible: tuple | None,
             values: dict | None = None) -> tuple[str, str]:
    """(status, reason) of a fit from its evidence (see the module docstring).

    **Arguments:**

    - `converged`: the optimiser stopped by its rules.
    - `finite`: the cost and fit % are finite.
    - `at_bound`: names of fitted parameters at a bound.
    - `noise_ratio`: the cost over the noise floor estimated from the data.
    - `white`: every log's residual passes the whiteness test.
    - `start_costs`: the final costs of every start tried.
    - `values`: the fitted values (a static level Fs below the Coulomb level Fc
      is not a physical LuGre law: the log cannot tell them apart there).
    - `reproducible`: (RMS change in noise stds, largest change as a fraction of
      the span, and optionally the largest shift of an estimate it causes in
      statistical standard errors and that estimate's name) of the model
      output between the fit's solver and an independent one (None: not
      checked).
    """
    if not finite:
        return "failed", "the model or its fit is not finite"
    reasons = []
    if at_bound:
        reasons.append(f"{', '.join(at_bound)} at a bound of the physical range")
    shift_se = reproducible[2] if reproducible is not None and len(reproducible) > 2 else 0.0
    if reproducible is not None and (reproducible[0] > REPRODUCIBLE_SIGMA or reproducible[1] > REPRODUCIBLE_SPAN
                                     or shift_se > REPRODUCIBLE_SHIFT_SE):
        moved = (f", which moves {reproducible[3]} by {shift_se:.2g} of its statistical standard errors (included in "
                 "its error)" if len(reproducible) > 3 and shift_se > REPRODUCIBLE_SHIFT_SE else "")
        reasons.append(f"ill-conditioned: at the estimate the model output moves by {reproducible[0]:.2g} noise stds "
                       f"RMS ({100 * reproducible[1]:.2g} % of the span at worst) between the fit's solver and an "
                       f"independent one{moved} (a marginal stick-slip event), so this fit cannot be reproduced at "
                       "the solver's accuracy")
    if values and "Fc" in values and "Fs" in values and values["Fs"] < values["Fc"] * (1.0 - 1e-6):
        reasons.append(f"Fs = {values['Fs']:.4g} N below Fc = {values['Fc']:.4g} N (a static friction level below "
                       "the sliding one): the log does not tell them apart here")
    if not converged:
        reasons.append("the optimiser did not stop by its rules (see message)")
    if not at_floor(noise_ratio, white):
        costs = sorted(float(c) for c in start_costs if np.isfinite(c))
        if len(costs) >= 2 and costs[-1] > (1.0 + SAME_COST_RTOL) * costs[0]:
            reasons.append(f"local minimum: the {len(costs)} starts ended at different costs (best {costs[0]:.4g}, "
                           f"worst {costs[-1]:.4g}) and the best is {noise_ratio:.2g} x the noise floor")
        else:
            n = f"all {len(costs)} starts end" if len(costs) >= 2 else "the fit ends"
            reasons.append(f"model misses something: {n} at {noise_ratio:.2g} x the noise floor with a non-white "
                           "residual; run `valvejax diagnose` to find the missing effect")
    if reasons:
        return "suspect", "; ".join(reasons)
    return "ok", f"cost {noise_ratio:.2f} x the noise floor" + (", white residual" if white else "")
