"""Which physical effect is missing? Score tests at the fitted model, refits
of the leaders, a verdict, and logs with a hidden effect to test it on.

The steps (issue 4):

1. `refit(valve, logs, names)`: the least-squares fit (output error, a
   per-log offset) that diagnosis uses for the baseline and for each
   confirmation. It is `fit`'s engine: the problem of `make_problem`, the
   jitted Levenberg-Marquardt `lm_solve` and the result of `finish` (a
   `FitResult`; `Refit` is its name here), without `fit`'s geometric
   starts, scans, stages and drive-noise covariance. The model is
   integrated by fixed-step RK4 at `STEP_POLICY.for_diagnosis()` (2.5e-4 s;
   within 1e-5 of the span of a 2.5e-5 s solution for every library effect
   on the test logs), with forward-mode Jacobians (`jax.jacfwd`).
2. `score_tests(fit, logs, candidates)`: the Lagrange-multiplier (score)
   test of every candidate at its null value, with no refit: with the
   residual r, J_theta (fitted parameters and offsets) and J_eta (the
   effect's parameters at null), all prewhitened by an AR(p) model of the
   residual left after regressing on [J_theta, J_eta] (order by BIC, per
   log; the effect's own signature is not whitened away),

       LM = r' M J_eta (J_eta' M J_eta)^-1 J_eta' M r / s^2,  M = I - P_theta,

   chi^2 with dim(eta) d.o.f. All candidates are added to the valve at once
   (they are exactly off at null), so one Jacobian gives every J_eta.
   Effects whose derivative at null carries no information (`score =
   "secant"`, e.g. pwm_ripple) use the secant direction to their typical
   strength instead: a directional LM test, still chi^2 under H0.
3. `diagnose(valve, logs)`: refits a shortlist (the `n_confirm` largest
   score statistics and the `n_confirm` largest shares of the residual
   along the effect's secant, `ScoreTest.share`: the baseline's friction
   absorbs part of a missing effect's signature, and the score statistic
   sees only the rest; or every testable candidate), each with its effect on
   (`confirm_refit`: the best of a from-null run, a grid multi-start, a
   continuation run and the identification engine, `fit` from `valve` with
   its global phase and the effect started at `effect_start`'s size;
   likelihood ratio on the
   prewhitened residuals, Delta BIC, NRMSE after) and ranks by the
   evidence: refitted candidates first, by their error after, then the
   others by score statistic. The verdict (`verdict_kind`, `_verdict`):
   `supported` when the best refitted candidate is significant (its
   likelihood ratio against the baseline at `alpha` after a Bonferroni
   correction over the candidates, BIC down by more than 10, the NRMSE by
   at least `min_gain`), fits clearly better than the runner-up (the
   runner-up's whitened excess cost above the chi^2(1) critical value, and
   its excess error over the noise floor RUNNER_EXCESS times the leader's), AND
   brings the error close to the noise floor estimated from the data (NRMSE
   within FLOOR_FACTOR of `noise_floor_nrmse`) or leaves a white residual;
   and, when the shortlist gives it, beats every other candidate as well:
   before a leader is named `supported`, the testable candidates outside the
   shortlist are refitted too (`check_refit`: everything at once, the
   effect from null) and the verdict is taken again over all of them (a
   screen can miss the hidden effect when the baseline's friction absorbs
   its signature, and a flexible effect then wins against the shortlist
   alone);
   `partial` when it is significant and ahead only: it explains a share of
   the excess error and something remains (`remaining`: the signature of
   the residual left, `compare.residual_signature`); otherwise `none`, with
   the reason (two candidates the logs cannot tell apart, and the
   experiment that would: SEPARATING_EXPERIMENT; or a leader whose twin is
   among the candidates, `AbstractEffect.twins`: position_friction and
   pressure_friction, whose refits cannot be ranked, with what would tell
   them apart).

   The searches stop at the noise floor: the baseline skips the
   identification fits, and a confirmation its later runs, once a refit is
   within EARLY_STOP of `noise_floor_nrmse`; and when the baseline is so
   close to the floor that a verdict would need a refit below it (the NRMSE
   down by `min_gain`), each leader is refitted from null only. Both only
   where the baseline's residual is quiet (`QUIET_R2`), since an effect that
   shows on the command's holds inflates the floor's estimate.
"""

from __future__ import annotations

import functools
import time as _time
from collections.abc import Callable, Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from scipy import stats

from .._exported import exported_jit
from .._jit_cache import release_if_needed
from .._data.filters import noise_std
from .._data.log import Log, as_logs
from .. import _metrics as metrics
from .._model.effects import EFFECTS, effect_params
from .._model.axis_library import AXIS_LIBRARY
from .._model.library import LIBRARY, typical_effect
from .._model.params import LUGRE, get_param, set_params
from .._model.valve import Valve
from .._results import LM_RESULTS, RESULTS, ValvejaxError
from .._fit.fit import FitResult, finish, fit, fit_stages
from .._fit.status import whiteness
from .._fit.lm import lm_continued, unpadded_state
from .._fit.problem import FitProblem, make_problem, make_transform, pad_problem, residual, simulate_outputs
from .._fit.starts import DEFAULT_RANGE, scan_starts, searches_globally
from .compare import DIAG_METHOD, residual_signature
from .statistics import Whitener, lm_statistic, lr_statistic

Refit = FitResult
"""The result of `refit` (and of `confirm_refit`): a `FitResult` from the
fit's own finish path (`_fit.fit.finish`, without the drive-noise
covariance), with `theta` and `jacobian` in the fit coordinates."""

START_FACTORS = (0.0, 0.03, 0.1, 0.25, 0.8, 2.5)
"""Times an effect's `guess`: the sizes a from-null refit picks its start from, by cost (a log grid, 1 not
among them: a hidden effect in a test or a study may sit at its typical size)."""
LM_TOL = dict(ftol=1e-6, xtol=1e-9, gtol=0.0, se_tol=0.0)  # refit's stopping rules (no se_tol / gtol stop)


def refit_problem(valve, logs, names, *, offsets: bool = True) -> FitProblem:
    """The least-squares problem of diagnosis: `make_problem` with the model
    integrated by RK4 at `STEP_POLICY.for_diagnosis()` (one per-log offset
    when `offsets`)."""
    return make_problem(valve, logs, names, offsets=offsets, method=DIAG_METHOD)


@exported_jit
def _cost_jit(prob, theta):
    """The scaled cost (sum of squared residuals) of `prob` at `theta` (compiled; its programs exported)."""
    return jnp.sum(residual(prob, theta) ** 2)


def _cost(prob, theta) -> float:
    c = float(_cost_jit(prob, jnp.asarray(theta)))
    return c if np.isfinite(c) else np.inf


def refit(valve: Valve, logs: Log | Sequence[Log], names: Sequence[str] = LUGRE, *,
          offsets0: Sequence[float] | None = None, max_iter: int = 40, ftol: float = 1e-6, xtol: float = 1e-9, smooth_s: Sequence[float] = ()) -> Refit:
    """The least-squares refit that diagnosis uses for its baseline and for
    each confirmation: `fit`'s problem, LM and finish, without its starts,
    scans, stages and drive-noise covariance.

    **Arguments:**

    - `valve`: the start (an effect parameter at its null value on a bound
      starts at the best of START_FACTORS times the effect's `guess`, by cost).
    - `logs`: a `Log` or a list of logs of one valve.
    - `names`: flat parameter names (effects as "effect.param").
    - `offsets0`: the per-log output offsets to start from (output unit).
    - `max_iter`, `ftol`, `xtol`: the LM's limits per continuation stage.
    - `smooth_s`: continuation windows (s, widest first): the fit is first run
      on model and data averaged over each window, then on the raw outputs.
      A stick-slip staircase makes the raw cost jump whenever a slip moves by
      a sample; averaged over more than a step period it is much smoother.

    **Returns:** a `FitResult` (`Refit` is its name here). Raises `ValueError`
    when the model fails at the start.
    """
    release_if_needed()  # a long run of many compilations stays below the memory-map limit
    t0 = _time.perf_counter()
    logs = as_logs(logs)
    names = tuple(names)
    prob = refit_problem(valve, logs, names)
    solve = pad_problem(prob)  # as `fit` solves: each log padded to its bucket length (the same programs as fit's)
    _, starts = make_transform(valve, names)
    p0 = [starts.get(n, float(get_param(valve, n))) for n in names]
    off0 = np.zeros(len(logs)) if offsets0 is None else np.asarray(offsets0, float)

    def theta_of(p):
        return np.concatenate([np.asarray(prob.transform.to_theta(p)), off0])

    for n in starts:  # a parameter starting off its null bound: pick the best of a few sizes
        k = names.index(n)
        cands = [[f * starts[n] if j == k else v for j, v in enumerate(p0)] for f in START_FACTORS]
        p0 = min(cands, key=lambda pk: _cost(solve, theta_of(pk)))
    st = unpadded_state(solve, lm_continued(solve, theta_of(p0), smooth_s, max_iter=max_iter,
                                            **{**LM_TOL, "ftol": ftol, "xtol": xtol}))
    if LM_RESULTS[int(st.code)] == RESULTS.bad_start:
        raise ValueError("refit: the model fails at the starting parameters")
    return finish(prob, logs, names, st, 1, dict(zip(names, p0)), t0, max_iter, drive_noise=False, assess=False,
                  sim=solve)


def evaluate_fit(valve, logs, offsets=None) -> dict:
    """NRMSE and fit % of `valve` on (held-out) logs, with the per-log output
    offset re-estimated (the mean residual) unless `offsets` are given."""
    logs = as_logs(logs)
    prob = refit_problem(valve, logs, (), offsets=False)
    outs, bad = _outputs_jit(prob)
    if bool(bad):
        raise ValueError("evaluate_fit: the simulation failed")
    nr, fp, res = [], [], []
    for k, (lg, o) in enumerate(zip(logs, outs)):
        y = np.asarray(lg.y, float)
        e = y - np.asarray(o)
        off = float(np.mean(e)) if offsets is None else float(offsets[k])
        e = e - off
        v = metrics.nrmse(y, y - e)
        nr.append(v)
        fp.append(100 * (1 - v))
        res.append(e)
    return {"nrmse": nr, "fit_pct": fp, "residuals": res}


@exported_jit
def _outputs_jit(prob):
    """`simulate_outputs` of `prob` at its valve (compiled; its programs exported)."""
    return simulate_outputs(prob, {})


# ------------------------------------------------------------ score tests


def _eta_names(valve, candidates):
    """(effect, param) pairs of the candidates, in order."""
    pairs = []
    for name in candidates:
        cls = EFFECTS[name]
        for par in effect_params(cls.null()):
            pairs.append((name, par))
    return pairs


def _eta_scale(name, par):
    v = EFFECTS[name].typical.get(par)
    return float(v) if v else 1.0


def _eta_outputs(prob, full, scales, a):
    """The outputs per span of `prob` (all candidates on its valve, at null)
    with the candidates' parameters `full` at a * scales (their typical values)."""
    outs, _ = simulate_outputs(prob, {n: a[k] * sc for k, (n, sc) in enumerate(zip(full, scales))})
    return jnp.concatenate([o / sp for o, sp in zip(outs, prob.spans)])


@exported_jit
def _eta_jac(prob, full, scales, a):
    """d `_eta_outputs` / d a, forward mode (compiled; its programs exported)."""
    return jax.jacfwd(_eta_outputs, argnums=3)(prob, full, scales, a)


_eta_out = exported_jit(_eta_outputs)


@exported_jit
def _eta_out_many(prob, full, scales, a_rows):
    """`_eta_outputs` at each row of `a_rows` (vmapped; compiled; its programs exported)."""
    return jax.vmap(_eta_outputs, in_axes=(None, None, None, 0))(prob, full, scales, a_rows)


def _with_null(valve, candidates):
    for name in candidates:
        valve = valve.with_effect(EFFECTS[name].null())
    return valve


class ScoreTest(eqx.Module):
    """One candidate's score test: the LM statistic, its degrees of freedom and
    p-value, the mode ("derivative" or "secant"), and whether it could be tested."""

    effect: str
    statistic: float
    dof: int
    p_value: float
    mode: str
    testable: bool
    note: str = ""
    share: float = 0.0  # the share of the residual's variance along the effect's secant (`_screen`)
    size: float = 0.0  # the effect's size (x typical) that secant suggests: the identification run's start


SCREEN_SIZES = (0.25, 0.8, 2.5)
"""Times the typical strength (both signs where the effect's bounds allow): the secants of the screen."""


def _centred(x, sizes):
    parts, k0 = [], 0
    for n in sizes:
        parts.append(x[k0:k0 + n] - np.mean(x[k0:k0 + n], axis=0))
        k0 += n
    return np.concatenate(parts)


def _screen(r, secants, sizes):
    """(share, size) of the best of an effect's `secants` ((s, z): the model
    output's change per span when the effect goes from null to s x typical):
    the share of the variance of the residual `r` (stacked logs of `sizes`,
    each centred) along z, with no projection on the fitted parameters'
    Jacobian, and the size s c (c the least-squares coefficient of r on z,
    kept in 1/3..3) it suggests. A screen for a missing effect that the
    baseline's friction has partly absorbed, or whose effect is not linear
    in its size (stick-slip moves slips by whole steps): the score
    statistic, from the derivative at null and with the friction's
    directions projected out, is then small (stroke_force: below 6)."""
    rc = _centred(r, sizes)
    best = (0.0, 0.0)
    for s, z in secants:
        zc = _centred(z, sizes)
        zz = float(zc @ zc)
        if not np.all(np.isfinite(zc)) or zz <= 0:
            continue
        c = float(zc @ rc) / zz
        share = c * c * zz / max(float(rc @ rc), 1e-300)
        if c > 0 and share > best[0]:
            best = (float(min(share, 1.0)), s * float(np.clip(c, 1.0 / 3.0, 3.0)))
    return best


def score_tests(fit: Refit, logs: Log | Sequence[Log], candidates: Sequence[str] | None = None, *,
                whitener: Whitener | None = None) -> tuple[list[ScoreTest], Whitener]:
    """The Lagrange-multiplier (score) test of each candidate effect at the
    fitted model, with no refit (module docstring, step 2).

    **Arguments:**

    - `fit`: the baseline fit (a `FitResult` from `refit` or `fit`).
    - `logs`: the logs it was fitted on.
    - `candidates`: effect names (default: the library, less those on the valve).
    - `whitener`: an AR prewhitener (default: fitted to `fit`'s residuals).

    **Returns:** `(tests, whitener)`: a `ScoreTest` per candidate in order
    (statistic chi^2 with `dof` degrees of freedom, p-value, whether testable).
    """
    logs = as_logs(logs)
    present = {e.name for e in fit.valve.effects}
    if candidates is None:
        candidates = [n for n in _library_order() if n not in present]
    candidates = [c for c in candidates if c not in present]
    unknown = [c for c in candidates if c not in EFFECTS]
    if unknown:
        raise ValueError(f"unknown candidate effect(s) {unknown}; known: {sorted(EFFECTS)}")
    spans = fit.spans
    r_scaled = _scaled_residual(fit)  # measured - model
    if whitener is None:
        whitener = Whitener([res / s for res, s in zip(fit.residuals, spans)])
    pairs = _eta_names(fit.valve, candidates)
    full = tuple(f"{e}.{p}" for e, p in pairs)
    scales = tuple(_eta_scale(e, p) for e, p in pairs)
    prob = refit_problem(_with_null(fit.valve, candidates), logs, (), offsets=False)  # the refit's drives and model
    a0 = jnp.zeros(len(full))
    Jeta = np.asarray(_eta_jac(prob, full, scales, a0))  # d(model/span)/d(a)
    voltage_driven = all(lg.i is None for lg in logs)
    sizes = [lg.n for lg in logs]
    Xr = fit.jacobian  # d(model + offset)/d theta per span, fit coordinates (offsets last)
    grid = [(name, f) for name in candidates for f in _grid(name, SCREEN_SIZES)]
    avec = np.zeros((len(grid), len(full)))
    for g, (name, f) in enumerate(grid):
        avec[g, [k for k, (e, _) in enumerate(pairs) if e == name]] = f
    f0 = np.asarray(_eta_out(prob, full, scales, a0))
    outs = np.asarray(_eta_out_many(prob, full, scales, jnp.asarray(avec))) - f0[None, :]
    out = []
    for name in candidates:
        cols = [k for k, (e, _) in enumerate(pairs) if e == name]
        cls = EFFECTS[name]
        mode = getattr(cls, "score", "derivative")
        if mode == "secant":
            Z = np.column_stack([np.asarray(_eta_out(prob, full, scales, a0.at[k].set(1.0))) - f0 for k in cols])
        else:
            Z = Jeta[:, cols]
        note = ""
        if getattr(cls, "needs_voltage_drive", False) and not voltage_driven:
            note = "not testable: current-driven logs bypass the coil equation"
        if not np.all(np.isfinite(Z)) or np.max(np.abs(Z)) < 1e-12:
            out.append(ScoreTest(name, 0.0, len(cols), 1.0, mode, False, note or "no effect on the output here"))
            continue
        lm = lm_statistic(r_scaled, Xr, Z, sizes)
        share, size = _screen(r_scaled, [(f, outs[g]) for g, (nm, f) in enumerate(grid) if nm == name], sizes)
        out.append(ScoreTest(name, lm, len(cols), float(stats.chi2.sf(lm, len(cols))), mode, not note, note,
                             share, size))
    return out, whitener


def _library_order():
    extra = [n for n in EFFECTS if n not in LIBRARY and n not in AXIS_LIBRARY]  # (a user's own effects)
    return list(LIBRARY) + extra


# ------------------------------------------------------------ diagnosis


class Diagnosis(eqx.Module):
    """The result of `diagnose`.

    **Arguments:**

    - `ranking`: best first, dicts with effect, statistic, p_value,
      nrmse_before, nrmse_after, lr, delta_bic, ... (contract.md).
    - `verdict`: the missing effect's name when `supported`, else None.
    - `verdict_text`: why.
    - `verdict_kind`: `supported`, `partial` or `none` (module docstring, step 3).
    - `partial`, `explained_pct`: the effect of a partial verdict and the share
      (%) of the excess error over the noise floor it explains; else None.
    - `noise_floor_nrmse`: the NRMSE of the noise alone, estimated from the data
      (`noise_floor_nrmse`).
    - `remaining`: the signature of what is left unexplained (`residual_signature`).
    - `baseline`: the refit without a candidate.
    - `refits`: effect name -> its confirming refit.
    - `whitening_orders`: the AR prewhitening order per log.
    - `signature`: what the final residual correlates with (`residual_signature`).
    - `alpha`: the family-wise significance level.
    - `notes`: remarks (e.g. effects that could not be tested).
    """

    ranking: list[dict]
    verdict: str | None
    verdict_text: str
    verdict_kind: str  # "supported", "partial" or "none"
    partial: str | None  # the effect of a partial verdict (it explains `explained_pct` % of the excess error)
    explained_pct: float | None
    noise_floor_nrmse: float  # the NRMSE the noise alone gives (estimated from the data)
    remaining: dict  # the signature of the residual left after the verdict's (or the partial's) refit
    baseline: Refit
    refits: dict[str, Refit]
    whitening_orders: list[int]
    signature: dict
    alpha: float
    notes: list[str]

    def to_dict(self) -> dict:
        return {"ranking": self.ranking, "verdict": self.verdict, "verdict_kind": self.verdict_kind,
                "partial": self.partial, "explained_pct": self.explained_pct,
                "noise_floor_nrmse": self.noise_floor_nrmse, "remaining": self.remaining,
                "verdict_text": self.verdict_text,
                "alpha": self.alpha, "baseline": _fit_dict(self.baseline),
                "refits": {k: _fit_dict(v) for k, v in self.refits.items()},
                "whitening_ar_orders": self.whitening_orders, "residual_signature": self.signature,
                "notes": self.notes}

    @property
    def best_fit(self) -> Refit:
        """The refit with the verdict's effect on, or the partial one's (the baseline if none)."""
        e = self.verdict or self.partial
        return self.refits[e] if e else self.baseline


def _fit_dict(fit: Refit) -> dict:
    """A refit as JSON: `FitResult.to_dict` with the fitted values."""
    return {"values": dict(fit.values), **fit.to_dict()}


def _scaled_residual(fit: Refit):
    """The fit's residuals (measured - model) over each log's span, stacked."""
    return np.concatenate([np.asarray(r) / s for r, s in zip(fit.residuals, fit.spans)])


def _total_nrmse(fit: Refit, logs):
    return metrics.nrmse_pooled([lg.y for lg in logs], fit.residuals)


def effect_names_of(name: str):
    return [f"{name}.{p}" for p in effect_params(EFFECTS[name].null())]


def baseline_fit(valve: Valve, logs: Log | Sequence[Log], names: Sequence[str] = LUGRE, *,
                 max_iter: int = 40, floor_nrmse: float | None = None) -> Refit:
    """The baseline of a diagnosis: the best (lowest cost) of `refit` from
    `valve` and `refit` from each of two identification fits of `names` from
    `valve` (`fit`: its start from the loop geometry, scans, stages and
    restarts), one with the local start only (`search=None`) and one with the
    global phase over `DEFAULT_RANGE` (where it applies,
    `searches_globally`), so that a missing effect is not looked for next to
    a friction that the plain refit left in a wrong minimum. Both, because on
    a log with a missing effect each ended lower on some blind log
    (benchmarks/README.md, "The global phase in the diagnosis"), and the
    baseline decides which candidates are screened in.

    **Arguments:**

    - `valve`: the model (a preset or a fitted valve).
    - `logs`: a `Log` or a list of logs of one valve.
    - `names`: the parameters fitted.
    - `max_iter`: Levenberg-Marquardt iterations per refit.
    - `floor_nrmse`: the noise floor's NRMSE (`noise_floor_nrmse`); when the
      best refit so far is within EARLY_STOP of it with a quiet residual
      (`QUIET_R2`), the identification fits left are skipped (no search can
      lower the error materially). None: always run them.

    **Returns:** the baseline `Refit`.
    """
    logs = as_logs(logs)
    cands = [refit(valve, logs, names, max_iter=max_iter)]
    searches = (None, DEFAULT_RANGE) if searches_globally(names, DEFAULT_RANGE, logs) else (None,)
    for search in searches:  # the local start, then the global phase (each ends at a different cost on some log)
        if _search_done(min(cands, key=_cost_of), logs, floor_nrmse):
            break
        try:  # (the estimate only, refitted below)
            f = fit(valve, logs, names, drive_noise=False, search=search, assess=False)
            cands.append(refit(f.valve, logs, names, offsets0=f.offsets, max_iter=max_iter))
        except ValueError:
            pass
    return min(cands, key=_cost_of)


def _cost_of(r: Refit) -> float:
    return r.cost if np.isfinite(r.cost) else np.inf


EARLY_STOP = 1.05
"""A refit whose NRMSE is within this factor of the noise floor's (`noise_floor_nrmse`), with a quiet residual
(`QUIET_R2`), ends its search: the baseline skips the identification fits left, a confirmation its remaining runs
(`confirm_refit`). On the first blind study's logs the hidden effect's best refit ended 1.00-1.06 x the
estimated floor, which sits slightly below what a refit reaches (experiments/results/diagnose_blind_2ef46a8.md),
so further runs could lower it by a few % at most."""


def _at_floor(fit: Refit, logs, floor_nrmse: float | None) -> bool:
    """Whether `fit`'s pooled NRMSE is within EARLY_STOP of `floor_nrmse` (False when that is None)."""
    if floor_nrmse is None or not np.isfinite(fit.cost):
        return False
    return _total_nrmse(fit, logs) <= EARLY_STOP * floor_nrmse


QUIET_R2 = 0.1
"""A residual is quiet when no part of its signature (`residual_signature`: drift, position, direction,
level, one frequency) explains this share of its variance. The noise floor is estimated on the command's
holds, so an effect that shows there (a ripple) inflates it: on the blind study's supply-ripple log the
baseline sat at 0.92 x the estimated floor and 2.47 x the true one, its residual an oscillation at 13.6 Hz
with R^2 0.48, where the baselines at their true floor had 0.00-0.04. The searches stop at the floor only where
the residual is quiet."""


def _quiet(fit: Refit, logs) -> bool:
    """Whether `fit`'s residual is quiet (QUIET_R2)."""
    return bool(max(residual_signature(fit.valve, fit.residuals, logs)["r2"].values()) < QUIET_R2)


def _search_done(fit: Refit, logs, floor_nrmse: float | None) -> bool:
    """Whether a search may stop at `fit`: within EARLY_STOP of the floor (`_at_floor`) with a quiet residual."""
    return _at_floor(fit, logs, floor_nrmse) and _quiet(fit, logs)


CONFIRM_START = 0.8
"""Times the typical strength: the identification run's start of an effect the screen gives no size for
(`ScoreTest.size` 0) when Fc or Fs is not fitted (`effect_start` scans otherwise); not 1, where a hidden
effect in a test or a study may sit."""
CONFIRM_STARTS = (0.25, 0.8, 2.5)
"""Times the typical strength: the multi-start of a confirmation (a log grid over 0.3-3 x typical, 1 not among
them); the continuation run starts from the size whose stage 1 fitted best."""
STAGE1 = ("Fc", "Fs")  # refitted with the effect in stage 1 of the multi-start
CONTINUATION_S = (0.1, 0.03)  # residual-averaging windows (s) of the continuation run of a confirmation
DAMPING = ("sigma1", "sigma2")  # freed with the effect in stage 1 of the from-null confirmation


def scanned_valve(fit: Refit, logs, names):
    """`fit.valve` with Fc, Fs from `fit`'s start scan (`scan_starts`, the
    other parameters at their values; the current Fc, Fs compete and stay
    when best). The baseline's friction absorbs a missing effect (measured
    on hidden_flow_force.csv: Fs 0.232 for 0.2) and stick-slip makes the
    cost rough across Fs - Fc, so a refit from there with the effect on
    stops in the next valley (NRMSE 2.5 %, truth 1.17 %)."""
    vals = {n: float(get_param(fit.valve, n)) for n in names}
    best = scan_starts(fit.valve, logs, names, vals, method=DIAG_METHOD, n_keep=1, pad=True)[0][0]  # (as fit scans)
    return set_params(fit.valve, {n: best[n] for n in ("Fc", "Fs") if n in best})


def confirm_stages(names, en):
    """The stages of the from-null confirmation after its stage 1:
    `fit_stages` (identification's order) from the first stage that holds
    the effect's parameters `en`: Fc, Fs (and non-LuGre parameters) with
    the effect; + vs, sigma0; all. With all of LuGre free at once from the
    baseline, vs, sigma0 and sigma1 absorb the effect (measured on
    hidden_flow_force.csv, seed 3, full LuGre: NRMSE 2.22 %, floor 1.19 %)."""
    return [st for st in fit_stages(names) if set(en) <= set(st)] or [tuple(names)]


def _staged_refit(valve, logs, names, en, offsets0, max_iter):
    """`refit` in the stages of `confirm_stages`, each from the last."""
    rf, offs = None, offsets0
    for st in confirm_stages(names, en):
        rf = refit(valve if rf is None else rf.valve, logs, st, offsets0=offs, max_iter=max_iter)
        offs = rf.offsets
    return rf


EFFECT_SCAN = (0.1, 3.0, 9)
"""(lo, hi, n): the log grid of sizes (times the typical strength; 1 not among its points) over which a
confirmation's identification run picks its effect's start (`effect_start`)."""


def effect_start(base: Refit, logs, names, effect: str, size: float | None = None) -> float:
    """The effect's start (times its typical strength) for the identification
    run of a confirmation: of the sizes of EFFECT_SCAN (with the screen's sign
    when `size`, the screen's estimate `ScoreTest.size`, is given; both signs
    for a signed effect otherwise) and `size`, the one whose start scan of
    Fc, Fs (`scan_starts`, the other parameters at the baseline's) costs
    least. Why: the baseline's friction absorbs the missing effect, so the
    screen's linearised size falls short of the effect's, and the
    identification run from it can stop in another valley
    (benchmarks/README.md). CONFIRM_START or `size` when Fc or Fs is not
    fitted.

    **Arguments:** `base` (the baseline refit), `logs`, `names` (the fitted
    parameters), `effect` (a library name), `size` (the screen's estimate,
    times typical; None or 0 when it has none).

    **Returns:** the start, times the typical strength (signed)."""
    if "Fc" not in names or "Fs" not in names:
        return size if size else CONFIRM_START
    lo, hi, n = EFFECT_SCAN
    grid = tuple(np.exp(np.linspace(np.log(lo), np.log(hi), n)))
    sizes = tuple(np.copysign(f, size) for f in grid) + (size,) if size else _grid(effect, grid)
    en = tuple(effect_names_of(effect))
    best, c_best = sizes[0], np.inf
    for f in sizes:
        v = base.valve.with_effect(typical_effect(effect, float(f)))
        vals = {k: float(get_param(v, k)) for k in tuple(names) + en}
        _, info = scan_starts(v, logs, tuple(names) + en, vals, method=DIAG_METHOD, n_keep=1, pad=True)
        c = float(np.min(info["cost_fine"]))
        if c < c_best:
            best, c_best = float(f), c
    return best


def _grid(effect, starts):
    """`starts` (times the typical strength), mirrored to negative sizes for an
    effect whose parameters may be negative (its `bounds`)."""
    cls = EFFECTS[effect]
    signed = any(lo < 0 for lo, _ in getattr(cls, "bounds", {}).values())
    return tuple(-f for f in starts[::-1]) + tuple(starts) if signed else tuple(starts)


def confirm_refit(base: Refit, logs, names, effect: str, *, valve: Valve | None = None,
                  max_iter: int = 40, full_fit: bool = True, size: float | None = None,
                  floor_nrmse: float | None = None) -> Refit:
    """The refit of `base` with `effect` added: the best (least cost) of
    the from-null run and, when `full_fit`, the multi-start, the continuation
    run and the identification run (stick-slip makes the output-error cost
    rough: each of them reaches the floor on some log where the others stop
    short, benchmarks/README.md).

    - `full_fit`, multi-start (effects with `typical` values): for each f in
      CONFIRM_STARTS x the typical strength, stage 1 the effect with Fc, Fs
      (the friction that absorbed the effect in the baseline); stage 2
      everything.
    - `full_fit`, continuation: everything at once from the grid's size whose
      stage 1 fitted best, first on residuals averaged over CONTINUATION_S
      (s), then raw (`refit`'s smooth_s).
    - `full_fit`, identification run (`identification_refit`): the
      identification engine with its global phase and the effect on,
      because stick-slip makes the output-error cost rough and the
      baseline's friction has absorbed the missing effect, so a refit next
      to it stops short of the optimum. The effect's start is
      `effect_start`'s (a log grid of sizes, with the sign of the screen's
      estimate `size` when given, each with a start scan of Fc, Fs; never
      the truth), `fit` starts from `valve` (the model the diagnosis
      started from; default the baseline's valve).
    - the from-null run: stage 1 the effect (and offsets) alone,
      the rest at the baseline (its start picked by cost among START_FACTORS
      x guess); stage 2 the effect with the damping DAMPING (sigma1, sigma2,
      where fitted): the damping, which identification frees last
      (`fit_stages`), is what absorbs the missing effect in the baseline
      while the loop width pins Fc, Fs; then Fc and Fs from the start scan
      (`scanned_valve`) and the stages of `confirm_stages` (with the
      effect: Fc, Fs; + vs, sigma0; all), each from the last.

    With `floor_nrmse` (the noise floor's NRMSE) the runs after the from-null
    one stop as soon as the best refit so far (of `names` and the effect) is
    within EARLY_STOP of it with a quiet residual (`QUIET_R2`; in the order:
    from-null, each multi-start size, continuation, identification run).

    Returns the `Refit`. Raises `ValueError` when the from-null run cannot start.
    (On hidden_flow_force.csv with Fc, Fs fitted the from-null run reaches the floor where the identification run
    stops at 2.2x it; on the full-LuGre stroke_force log of the slow test the other way round: benchmarks/README.md.)
    """
    logs = as_logs(logs)
    names = tuple(names)
    cls = EFFECTS[effect]
    en = tuple(effect_names_of(effect))
    null = base.valve.with_effect(cls.null())
    rf = refit(null, logs, en, offsets0=base.offsets, max_iter=max_iter)
    damp = tuple(n for n in names if n in DAMPING)
    if damp:
        rf = refit(rf.valve, logs, damp + en, offsets0=rf.offsets, max_iter=max_iter)
    best = _staged_refit(scanned_valve(rf, logs, names + en), logs, names + en, en, rf.offsets, max_iter)
    if full_fit and cls.typical:  # the multi-start: stage 1 the effect with Fc, Fs from each grid size, then all
        s1 = tuple(n for n in STAGE1 if n in names) + en
        f_best, c_best = CONFIRM_START, np.inf
        for f in CONFIRM_STARTS:
            if _search_done(best, logs, floor_nrmse):
                return best
            try:
                rf = refit(base.valve.with_effect(typical_effect(effect, f)), logs, s1, offsets0=base.offsets,
                           max_iter=max_iter)
                if rf.cost < c_best:
                    f_best, c_best = f, rf.cost
                rf = refit(rf.valve, logs, names + en, offsets0=rf.offsets, max_iter=max_iter)
            except ValueError:
                continue
            if rf.cost < best.cost:
                best = rf
        if _search_done(best, logs, floor_nrmse):
            return best
        try:  # the continuation run: everything at once on averaged residuals, from the grid's best size
            rf = refit(base.valve.with_effect(typical_effect(effect, f_best)), logs, names + en,
                       offsets0=base.offsets, max_iter=max_iter, smooth_s=CONTINUATION_S)
            if rf.cost < best.cost:
                best = rf
        except ValueError:
            pass
        if _search_done(best, logs, floor_nrmse):
            return best
        try:
            rf = identification_refit(base, logs, names, effect, valve=valve, size=size, max_iter=max_iter)
        except ValueError:
            rf = best
        if rf.cost < best.cost:
            best = rf
    return best


def check_refit(base: Refit, logs, names, effect: str, *, max_iter: int = 40, size: float | None = None) -> Refit:
    """The refit that checks a candidate outside the shortlist before a leader
    is named (`diagnose`): `names` and the effect at once, from the baseline
    with the effect at null (`refit` starts it at the best of START_FACTORS
    times its guess, by cost). One Levenberg-Marquardt run, so one program
    per candidate to compile, where `confirm_refit`'s from-null run has five
    and a scan (benchmarks/README.md, "Every candidate before a verdict").
    `size` is not used (the signature of `confirm_refit`'s jobs). Raises
    `ValueError` when the refit cannot start."""
    null = base.valve.with_effect(EFFECTS[effect].null())
    return refit(null, logs, tuple(names) + tuple(effect_names_of(effect)), offsets0=base.offsets, max_iter=max_iter)


def identification_refit(base: Refit, logs, names, effect: str, *, valve: Valve | None = None,
                         size: float | None = None, max_iter: int = 40) -> Refit:
    """The identification run of a confirmation (`confirm_refit`): `fit` of
    `names` and `effect`'s parameters from `valve` (default the baseline's
    valve) with the effect at `effect_start`'s size (never the truth), with
    identification's loop-geometry guess, start scans, global phase over
    `DEFAULT_RANGE` (where it applies: Fc, Fs and vs or sigma0 fitted, no
    dither), stages and restarts; then a `refit` from its estimate with the
    diagnosis's solver, so that its cost compares with the baseline's.
    Raises `ValueError` when a fit cannot start."""
    logs = as_logs(logs)
    names = tuple(names)
    cls = EFFECTS[effect]
    en = tuple(effect_names_of(effect))
    f0 = effect_start(base, logs, names, effect, size)
    null = base.valve.with_effect(cls.null())
    pick = {n: float(get_param(null.with_effect(typical_effect(effect, f0)), n)) for n in en}
    v0 = set_params((base.valve if valve is None else valve).with_effect(cls.null()), pick)
    f = fit(v0, logs, names + en, drive_noise=False, assess=False)
    return refit(f.valve, logs, names + en, offsets0=f.offsets, max_iter=max_iter)


def _confirm_one(job, effect, size):
    """One confirmation refit (`confirm_refit` with the leader's `size`)."""
    return job(effect, size=size)


def _serial_map(fn, items):
    """`fn(*item)` for each item here; a `ValueError` (an unusable refit) is returned, not raised."""
    out = []
    for it in items:
        try:
            out.append(fn(*it))
        except ValueError as exc:
            out.append(exc)
    return out


def diagnose(valve: Valve, logs: Log | Sequence[Log], *, names: Sequence[str] = LUGRE,
             candidates: Sequence[str] | None = None, n_confirm: int | None = 3, alpha: float = 0.01,
             min_gain: float = 0.1, baseline: Refit | None = None, max_iter: int = 40,
             full_fit: bool = True, map_fn: Callable | None = None) -> Diagnosis:
    """Which candidate effect is missing from `valve` on `logs`?

    **Arguments:**

    - `valve`: the model (e.g. a fitted `FitResult.valve`).
    - `logs`: a `Log` or a list of logs of one valve.
    - `names`: the parameters refitted with each candidate (plus those of
      effects already on the valve).
    - `candidates`: effect names (default: the library).
    - `n_confirm`: how many leaders are refitted with their effect (None:
      every testable candidate, for logs where the baseline's friction
      absorbed the missing effect so far that neither screen sees it): the
      `n_confirm` largest score statistics and the `n_confirm` largest shares
      of the residual along the effect's direction (`ScoreTest.share`: the
      baseline's friction absorbs part of a missing effect's signature, and
      the score statistic sees only the rest). A leader that the shortlist
      would name `supported` is checked against the rest: every other
      testable candidate is refitted (`check_refit`) before the verdict.
    - `alpha`: the significance level (Bonferroni-corrected over the candidates).
    - `min_gain`: the relative NRMSE drop a verdict needs.
    - `baseline`: the baseline refit if already done (default: `baseline_fit`).
    - `max_iter`: Levenberg-Marquardt iterations per refit.
    - `full_fit`: `confirm_refit`'s identification run (`fit` from `valve`);
      False: the cheaper from-null refit only. Also the from-null refit only
      when the baseline's NRMSE is within 1 / (1 - `min_gain`) of the noise
      floor's and its residual is quiet (`QUIET_R2`; a verdict would need a
      refit below the noise; `notes` says so).
      The baseline's and each confirmation's search stop once a refit is
      within EARLY_STOP of the noise floor.
    - `map_fn`: runs the confirmation refits, `map_fn(fn, items)` -> the list
      of `fn(*item)`, each the value or the exception it raised (default: one
      after the other here; the command line's `--workers` passes a Dask
      cluster's). The refits are independent, so the diagnosis is the same.

    **Returns:** a `Diagnosis` (the verdict rule: module docstring, step 3).
    """
    logs = as_logs(logs)
    names = tuple(names) + tuple(n for e in valve.effects for n in effect_names_of(e.name)
                                 if n not in names and e.name in EFFECTS)
    floor_nr = noise_floor_nrmse(logs)
    base = baseline if baseline is not None else baseline_fit(valve, logs, names, max_iter=max_iter,
                                                              floor_nrmse=floor_nr)
    tests, wh = score_tests(base, logs, candidates)
    m = max(len(tests), 1)
    nr0 = _total_nrmse(base, logs)
    notes = []
    # a verdict needs the NRMSE down by min_gain; from a baseline this close to the floor that means a refit below
    # the noise floor, which none reached on the blind study's logs: the from-null refits only
    # (only where the baseline's residual is quiet: an effect on the holds inflates the floor's estimate)
    reachable = (1.0 - min_gain) * nr0 >= floor_nr or not _quiet(base, logs)
    if full_fit and not reachable:
        notes.append(f"the baseline's NRMSE ({100 * nr0:.2f} %) is within {1 / (1 - min_gain):.3g} x the noise floor "
                     f"({100 * floor_nr:.2f} %) and its residual is quiet (no signature above R^2 = {QUIET_R2:g}): "
                     f"a candidate could lower it by {100 * min_gain:.0f} % only by fitting below the noise, so each "
                     "was refitted from null only (no multi-start, continuation or identification run)")
    order = sorted(tests, key=lambda t: (not t.testable, -t.statistic))
    refits, conf = {}, {}
    r0 = _scaled_residual(base)
    sizes = [lg.n for lg in logs]
    testable = [t for t in order if t.testable]
    if n_confirm is None:
        lead = {t.effect for t in testable}
    else:
        lead = {t.effect for t in testable[:n_confirm]}
        lead |= {t.effect for t in sorted(testable, key=lambda t: -t.share)[:n_confirm]}
    def confirm(jobs, job):
        done = (map_fn or _serial_map)(_confirm_one, [(job, t.effect, t.size or None) for t in jobs])
        for t, rf in zip(jobs, done):
            if isinstance(rf, (ValueError, ValvejaxError)):
                conf[t.effect] = {"error": str(rf)}
                continue
            if isinstance(rf, BaseException):
                raise rf
            r1 = _scaled_residual(rf)
            d = t.dof
            lr, dbic, _ = lr_statistic(r0, r1, sizes, d)
            conf[t.effect] = {"lr": lr, "lr_p_value": float(stats.chi2.sf(lr, d)), "delta_bic": dbic, "dof": d,
                              "nrmse_after": _total_nrmse(rf, logs),
                              "params": {k: rf.values[k] for k in effect_names_of(t.effect)}}
            refits[t.effect] = rf

    def judge():
        ranking = []
        for t in order:
            c = conf.get(t.effect, {})
            ranking.append({"effect": t.effect, "statistic": t.statistic, "p_value": t.p_value,
                            "p_value_adjusted": min(1.0, t.p_value * m), "dof": t.dof, "score": t.mode,
                            "testable": t.testable, "share": t.share, "size": t.size, "nrmse_before": nr0,
                            "nrmse_after": c.get("nrmse_after"), "lr": c.get("lr"),
                            "lr_p_value": c.get("lr_p_value"), "delta_bic": c.get("delta_bic"),
                            "params_after": c.get("params"), "note": t.note})
        # best first by the evidence: the refitted candidates by their error after, then the rest by score
        ranking.sort(key=lambda r: (r["nrmse_after"] is None, r["nrmse_after"] if r["nrmse_after"] is not None
                                    else -r["statistic"]))
        if len(ranking) > 1 and ranking[0]["nrmse_after"] is not None:  # the runner-ups against the leader
            lead_r = _scaled_residual(refits[ranking[0]["effect"]])
            for row in ranking[1:]:
                if row["nrmse_after"] is not None:
                    row["lr_vs_leader"] = lr_statistic(_scaled_residual(refits[row["effect"]]), lead_r, sizes, 0)[0]
        white = {e: all(whiteness(r)[0] for r in rf.residuals) for e, rf in refits.items()}
        return ranking, _verdict(ranking, nr0, m, alpha, min_gain, floor_nr, white)

    confirm([t for t in testable if t.effect in lead],
            functools.partial(confirm_refit, base, logs, names, valve=valve, max_iter=max_iter,
                              full_fit=full_fit and reachable, floor_nrmse=floor_nr))
    ranking, (verdict, kind, partial, explained, text) = judge()
    rest = [t for t in testable if t.effect not in conf]
    if kind == "supported" and rest:
        # a leader is named only when it beats every candidate: a screen can miss the hidden effect (its signature
        # absorbed by the baseline's friction), and a flexible effect then wins against the shortlist alone
        leader = verdict
        confirm(rest, functools.partial(check_refit, base, logs, names, max_iter=max_iter))
        ranking, (verdict, kind, partial, explained, text) = judge()
        notes.append(f"{leader} led the shortlist, so the {len(rest)} candidates outside it "
                     f"({', '.join(t.effect for t in rest)}) were refitted too before a verdict (`check_refit`)")
    final = refits[verdict or partial] if (verdict or partial) else base
    sig = residual_signature(final.valve, final.residuals, logs)
    if verdict is None:
        text += f". The residual correlates most with {sig['strongest']} ({sig['strongest_text']})"
    if not all(lg.i is None for lg in logs):
        notes.append("coil_drift is not testable on current-driven logs (the coil equation is bypassed)")
    return Diagnosis(ranking=ranking, verdict=verdict, verdict_text=text, verdict_kind=kind, partial=partial,
                     explained_pct=explained, noise_floor_nrmse=floor_nr, remaining=sig, baseline=base, refits=refits,
                     whitening_orders=wh.orders, signature=sig, alpha=alpha, notes=notes)


FLOOR_FACTOR = 1.3
"""A supported verdict's refit has its NRMSE within this factor of the noise floor's (or a white residual)."""


def noise_floor_nrmse(logs) -> float:
    """The NRMSE the measurement noise alone gives on `logs`: sqrt(sum n_k
    sigma_k^2 / sum |y_k - mean y_k|^2), sigma_k the noise std estimated
    from the data (`filters.noise_std`: the spread on the command's holds).
    The denominator is the clean output's spread (the noise's share removed),
    not the noisy one's."""
    num = den = 0.0
    for lg in as_logs(logs):
        y = np.asarray(lg.y, float)
        sg = float(noise_std(lg.t, lg.u, y, lg.dither_hz))
        num += y.size * sg * sg
        den += max(float(np.sum((y - y.mean()) ** 2)) - y.size * sg * sg, 1e-300)
    return float(np.sqrt(num / max(den, 1e-300)))


SEPARATING_EXPERIMENT = ("ramps at two or more rates, reversals at several amplitudes, and holds at several "
                         "levels (effects that act alike on one ramp differ in how they scale with rate, "
                         "amplitude and level)")
"""The advice when two candidates fit a log equally well."""


RUNNER_EXCESS = 2.0
"""The leader beats the runner-up only when the runner-up leaves at least this many times the leader's excess
over the noise floor (NRMSE^2 - floor^2, counted from 0), plus TIE_FLOOR_SHARE of the floor's NRMSE^2 (`_clear_of`).
The likelihood ratio between two refits assumes that each reached its optimum; a refit that stopped short of it
can lose to a wrong effect by a significant margin while both leave nearly the same excess (the blind log and the
study's ratios behind the factor: benchmarks/README.md, "Where a diagnosis's time goes")."""

TIE_FLOOR_SHARE = 0.02
"""See RUNNER_EXCESS: two refits within the noise floor (no excess left by either) are a tie."""


def _clear_of(leader, runner, floor_nr) -> tuple[bool, float]:
    """(whether `runner` leaves RUNNER_EXCESS times `leader`'s excess over the
    floor plus TIE_FLOOR_SHARE of the floor's NRMSE^2, the ratio of the two
    excesses, inf when the leader leaves none); True when no floor is known
    (`floor_nr` 0)."""
    f2 = float(floor_nr) ** 2
    ea = max(leader["nrmse_after"] ** 2 - f2, 0.0)
    eb = max(runner["nrmse_after"] ** 2 - f2, 0.0)
    ratio = eb / ea if ea > 0 else np.inf  # (the leader within the floor)
    return (f2 <= 0.0 or eb >= RUNNER_EXCESS * ea + TIE_FLOOR_SHARE * f2), float(ratio)


def _verdict(ranking, nr0, m, alpha, min_gain, floor_nr=0.0, white=None):
    """(verdict, kind, partial, explained_pct, text) from the ranking (best
    refit first, see `diagnose`). The leader (the best refitted candidate)
    is named only when it is significant (`_supported`: likelihood ratio
    against the baseline at `alpha` after a Bonferroni correction, Delta BIC
    below -10, the NRMSE down by `min_gain`), it beats the runner-up (the
    runner-up's `lr_vs_leader`, its whitened excess cost over the leader's,
    above the chi^2(1) critical value at alpha / m, and the runner-up leaving
    RUNNER_EXCESS times the leader's excess over the noise floor, `_clear_of`;
    no runner-up: ahead), and its NRMSE is within FLOOR_FACTOR of `floor_nr` or its
    residual is white (`white`: effect -> bool): `supported`. Significant and
    ahead but above the floor: `partial` (explained_pct its share of the
    excess error nr0^2 - floor_nr^2). Otherwise `none`, the text saying why
    (two candidates the log cannot tell apart, with the experiment that
    would; a leader whose twin, `AbstractEffect.twins`, is among the
    candidates, `_twin_of`, with what would tell them apart; a weak
    improvement)."""
    white = white or {}
    verdict, partial, explained, kind, text = None, None, None, "none", ""
    leader = ranking[0] if ranking and ranking[0]["nrmse_after"] is not None else None  # the best refit
    runner = ranking[1] if len(ranking) > 1 and ranking[1]["nrmse_after"] is not None else None
    crit = float(stats.chi2.isf(alpha / max(m, 1), 1))
    lr_ahead = runner is None or runner.get("lr_vs_leader") is None or runner["lr_vs_leader"] > crit
    clear, ratio = _clear_of(leader, runner, floor_nr) if leader is not None and runner is not None else (True, np.inf)
    ahead = lr_ahead and clear
    twin = _twin_of(leader, ranking) if leader is not None else None
    if leader is not None and _supported(leader, m, alpha, min_gain) and ahead and twin is not None:
        r, why = twin
        other = "not refitted" if r["nrmse_after"] is None else f"NRMSE {100 * r['nrmse_after']:.2f} %"
        text = (f"no candidate effect is supported by the data: {leader['effect']} fits best (NRMSE {100 * nr0:.2f} % "
                f"-> {100 * leader['nrmse_after']:.2f} %, noise floor {100 * floor_nr:.2f} %; {r['effect']}: {other}), "
                f"but {r['effect']} is its twin: {why}")
    elif leader is not None and _supported(leader, m, alpha, min_gain) and ahead:
        best = leader
        near = best["nrmse_after"] <= FLOOR_FACTOR * floor_nr or bool(white.get(best["effect"], False))
        ev = (f"likelihood ratio {best['lr']:.1f}, Delta BIC {best['delta_bic']:.1f}, score statistic "
              f"{best['statistic']:.1f} (p = {best['p_value']:.2g}); NRMSE {100 * nr0:.2f} % -> "
              f"{100 * best['nrmse_after']:.2f} % (noise floor {100 * floor_nr:.2f} %)")
        if runner is not None:
            ev += f"; next best {runner['effect']} at {100 * runner['nrmse_after']:.2f} %"
        if near:
            verdict, kind = best["effect"], "supported"
            text = f"{verdict} is supported: {ev}"
        else:
            partial, kind = best["effect"], "partial"
            excess = max(nr0 ** 2 - floor_nr ** 2, 1e-300)
            explained = float(np.clip((nr0 ** 2 - best["nrmse_after"] ** 2) / excess, 0.0, 1.0) * 100.0)
            text = (f"partial: {partial} explains {explained:.0f} % of the excess error over the noise floor ({ev}), "
                    f"but its refit stays above {FLOOR_FACTOR:g} x the floor with a non-white residual: something "
                    "remains (another effect, or a refit that did not reach the optimum)")
    elif leader is not None and _supported(leader, m, alpha, min_gain):
        if not lr_ahead:
            why = f"whitened cost difference {runner['lr_vs_leader']:.1f} against {crit:.1f} needed"
        elif np.isfinite(ratio):
            why = (f"the runner-up leaves {ratio:.2f} x the leader's excess error over the noise floor "
                   f"({100 * floor_nr:.2f} %) against {RUNNER_EXCESS:g} x plus {100 * TIE_FLOOR_SHARE:g} % of the "
                   "floor's squared NRMSE needed")
        else:
            why = f"both within the noise floor ({100 * floor_nr:.2f} %)"
        text = (f"no candidate effect is supported by the data: {leader['effect']} and {runner['effect']} fit these "
                f"logs equally well (NRMSE {100 * leader['nrmse_after']:.2f} % and {100 * runner['nrmse_after']:.2f} "
                f"%, {why}): the logs cannot tell them apart; "
                + (f"{runner['effect']} is its twin: {twin[1]}" if twin is not None and twin[0] is runner
                   else f"to separate them, record {SEPARATING_EXPERIMENT}"))
    else:
        weak = [r for r in ranking if r["nrmse_after"] is not None and r["lr_p_value"] is not None
                and r["lr_p_value"] * m < alpha and r["delta_bic"] < -10]
        text = "no candidate effect is supported by the data"
        if weak:
            w = min(weak, key=lambda r: r["nrmse_after"])
            text += (f"; WEAK improvement only: {w['effect']} lowers the NRMSE from {100 * nr0:.2f} % to "
                     f"{100 * w['nrmse_after']:.2f} % with a significant likelihood ratio, but "
                     f"{_why_not(w, m, alpha, min_gain)}: not enough to name it")
    return verdict, kind, partial, explained, text


def _twin_of(leader, ranking):
    """(row, why) of the first testable candidate in `ranking` that the leader's
    effect lists as its twin (`AbstractEffect.twins`), else None. A leader with
    a twin among the candidates is not named: the two change the model through
    the same quantity with shapes so alike that the refits' ranking rests on
    which search reached its optimum."""
    tw = EFFECTS[leader["effect"]].twins if leader["effect"] in EFFECTS else {}
    for r in ranking:
        if r["effect"] in tw and r.get("testable", True):
            return r, tw[r["effect"]]
    return None


def _why_not(r, m, alpha, min_gain):
    """Why the refitted candidate `r` is not supported (`_supported`), in words."""
    why = []
    if r["lr_p_value"] is None or r["lr_p_value"] * m >= alpha:
        why.append("likelihood ratio not significant")
    if r["delta_bic"] is None or r["delta_bic"] >= -10:
        why.append("Delta BIC above -10")
    if r["nrmse_after"] > (1.0 - min_gain) * r["nrmse_before"]:
        why.append(f"NRMSE falls by less than {100 * min_gain:.0f} %")
    return ", ".join(why) or "not supported"


def _supported(r, m, alpha, min_gain):
    if r["nrmse_after"] is None or r["lr_p_value"] is None:
        return False
    return (r["lr_p_value"] * m < alpha and r["delta_bic"] < -10
            and r["nrmse_after"] <= (1.0 - min_gain) * r["nrmse_before"])


