"""Which physical effect is missing? Score tests at the fitted model, refits
of the leaders, a verdict, and logs with a hidden effect to test it on.

The steps (issue 4):

1. `refit(valve, logs, names)`: a least-squares fit (output error, a
   per-log offset) that diagnosis uses for the baseline and for each
   confirmation. It is a compact Levenberg-Marquardt loop around one jitted
   residual+Jacobian step, with the model integrated by fixed-step RK4 at
   dt = 2.5e-4 s (`DIAG_METHOD`; within 1e-5 of the span of a 2.5e-5 s
   solution for every library effect on the test logs) and forward-mode Jacobians (`jax.jacfwd`).
   `identify.fit` is the user-facing fit (adaptive steps, multistart,
   advice); diagnosis refits up to a dozen models, and on this 2-core CPU
   `identify.fit` took 13-165 s per 6 s log while this loop takes a few
   seconds, and forward-mode derivatives through the adaptive solver with
   declared corners were found to blow up (1e34) after the first stick-slip
   event while RK4's match finite differences. Parameter coordinates are
   `identify.make_transform`'s (the physical bounds), so both fit the same
   problem.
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
3. `diagnose(valve, logs)`: shortlists the candidates by LM statistic,
   refits the `n_confirm` leaders with the effect on (first the effect
   alone, then with the fitted parameters; likelihood ratio on the
   prewhitened residuals, Delta BIC, NRMSE after) and ranks by the
   evidence: refitted candidates first, by their error after, then the
   others by LM statistic. The verdict: the best refitted candidate
   when its score test and its likelihood ratio are significant at `alpha`
   after a Bonferroni correction over the candidates, BIC falls by more than
   10 and the NRMSE falls by at least `min_gain` (relative); otherwise None,
   with what the residual correlates with (`compare.residual_signature`).
   A supported candidate that fits worse than an unsupported one is no
   verdict either (the text names both): e.g. position_friction hidden,
   pressure_friction refits best but its score statistic is small, and
   the supported sensor_lag fits far worse.
"""

from __future__ import annotations

import dataclasses
import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from scipy import stats

from .._data.log import as_logs
from .._data.preprocess import current_for_drive
from .._drives import CurrentDrive, VoltageDrive
from .. import _metrics as metrics
from .._metrics import period_average
from .._model.effects import EFFECTS, effect_params
from .._model.library import LIBRARY, typical_effect
from .._model.params import LUGRE, get_param, set_params
from .._signals import LogSignal
from .._solve.methods import STEP_POLICY
from .._solve.simulate import simulate
from .._fit.problem import make_transform
from .compare import residual_signature
from .statistics import Whitener, lm_statistic, lr_statistic

DIAG_METHOD = STEP_POLICY.for_diagnosis()


def _span(y):
    return metrics.span(y)


def diag_drive(log):
    """The drive of a log for diagnosis: the measured current (low-passed as
    in `logs.current_for_drive`) when the log has one, else the voltage."""

    t = np.asarray(log.t, float)
    u = LogSignal.of(t, np.asarray(log.u, float))  # O(1) interval lookup on the log's uniform grid
    if log.i is not None:
        cur = LogSignal.of(t, current_for_drive(log))
        return CurrentDrive(cur, u, dither_frequency_hz=log.dither_hz)
    return VoltageDrive(u)


def _drives(logs):
    return [diag_drive(lg) for lg in logs]


def _outputs(valve, logs, drives, method=DIAG_METHOD):
    """Simulated outputs of every log (tuple of arrays), and a failure flag."""
    outs, bad = [], jnp.asarray(False)
    for lg, d in zip(logs, drives):
        sol = simulate(valve, d, ts=np.asarray(lg.t), method=method, throw=False)
        outs.append(sol.q)
        bad = bad | (sol.status != 0) | ~jnp.all(jnp.isfinite(sol.q))
    return tuple(outs), bad


# --------------------------------------------------------------- refitting


@dataclasses.dataclass
class Refit:
    """A least-squares fit (diagnosis's own, see module docstring).

    valve: the fitted valve; names: fitted parameters; values: their values;
    offsets: per-log output offsets (output unit); residuals: measured minus
    model minus offset, per log (output unit); nrmse, fit_pct per log
    (fit = 100 (1 - NRMSE), NRMSE = |r| / |y - mean y|); cost: sum of squared
    residuals (output units); bic = n log(cost/n) + p log n; J: Jacobian of
    the scaled residual (per span) in the fit coordinates, offsets last.
    """

    valve: object
    names: tuple
    values: dict
    offsets: list
    residuals: list
    y_model: list
    nrmse: list
    fit_pct: list
    cost: float
    bic: float
    n_data: int
    converged: bool
    n_iter: int
    message: str
    theta: np.ndarray
    J: np.ndarray
    spans: list

    def to_dict(self) -> dict:
        return {"names": list(self.names), "values": dict(self.values), "offsets": list(self.offsets),
                "nrmse": list(self.nrmse), "fit_pct": list(self.fit_pct), "cost": self.cost, "bic": self.bic,
                "n_data": self.n_data, "converged": self.converged, "n_iter": self.n_iter,
                "message": self.message}


class _Problem(eqx.Module):
    valve: object
    drives: tuple
    ys: tuple
    spans: tuple
    transform: object
    names: tuple = eqx.field(static=True)
    tss: tuple = eqx.field(static=True)
    smooth_s: jnp.ndarray = 0.0  # moving-average window (s) on the residual (continuation; 0 = raw)

    def outputs(self, th):
        p = self.transform.to_phys(th)
        vl = set_params(self.valve, {n: p[k] for k, n in enumerate(self.names)})
        outs, bad = [], jnp.asarray(False)
        for d, ts in zip(self.drives, self.tss):
            sol = simulate(vl, d, ts=np.asarray(ts), method=DIAG_METHOD, throw=False)
            outs.append(sol.q)
            bad = bad | (sol.status != 0)
        return outs, bad

    def residual(self, theta):
        """(model + offset - y)/span, stacked over the logs; with `smooth_s`
        > 0 each log's residual is averaged over a centred window of that
        length (`metrics.period_average`), the continuation of `refit`."""
        p = len(self.names)
        outs, bad = self.outputs(theta[:p])
        w = jnp.asarray(self.smooth_s)
        parts = []
        for k, (o, y, s, ts) in enumerate(zip(outs, self.ys, self.spans, self.tss)):
            rk = (o + theta[p + k] * s - y) / s
            rs = period_average(jnp.asarray(ts), rk, jnp.where(w > 0, w, 1.0))
            parts.append(jnp.where(w > 0, rs, rk))
        r = jnp.concatenate(parts)
        return jnp.where(bad | ~jnp.all(jnp.isfinite(r)), jnp.nan, r)


@eqx.filter_jit
def _res_jac(prob, theta):
    r = prob.residual(theta)
    return r, jax.jacfwd(prob.residual)(theta)


def _problem(valve, logs, names):
    tr, starts = make_transform(valve, names)
    ys = tuple(jnp.asarray(np.asarray(lg.y, dtype=float)) for lg in logs)
    spans = tuple(_span(lg.y) for lg in logs)
    tss = tuple(tuple(float(t) for t in np.asarray(lg.t)) for lg in logs)
    prob = _Problem(valve=valve, drives=tuple(_drives(logs)), ys=ys, spans=spans, transform=tr,
                    names=tuple(names), tss=tss)
    return prob, starts


START_FACTORS = (0.0, 0.03, 0.1, 0.3, 1.0, 3.0)


def refit(valve, logs, names=LUGRE, *, offsets0=None, max_iter: int = 40, ftol: float = 1e-6,
          xtol: float = 1e-9, smooth_s=()) -> Refit:
    """Least-squares fit of `names` (flat names, effects as "effect.param")
    and one output offset per log, starting from `valve` (an effect
    parameter at its null value on a bound starts at the best of
    START_FACTORS times the effect's `guess`, by cost).
    Levenberg-Marquardt with Nielsen's damping update; returns `Refit`.

    smooth_s: continuation windows (s, widest first): the fit is first run
    on residuals averaged over each window, then on the raw residuals (up
    to `max_iter` iterations each). A stick-slip staircase makes the raw
    output-error cost jump whenever a slip moves by a sample or a step
    appears or vanishes; averaged over more than a step period the
    staircase is a ramp and the cost is much smoother (used by
    `confirm_refit`, see experiments/results/diagnose_study.md)."""
    logs = as_logs(logs)
    names = tuple(names)
    prob, starts = _problem(valve, logs, names)
    p0 = [starts.get(n, float(get_param(valve, n))) for n in names]
    off0 = np.zeros(len(logs)) if offsets0 is None else np.asarray(offsets0, float) / np.asarray(prob.spans)
    theta = np.concatenate([np.asarray(prob.transform.to_theta(p0)), off0])
    for n in starts:  # a parameter starting off its null bound: pick the best of a few sizes
        k = names.index(n)
        best = (np.inf, theta)
        for f in START_FACTORS:
            pk = list(p0)
            pk[k] = f * starts[n]
            th = np.concatenate([np.asarray(prob.transform.to_theta(pk)), off0])
            rr = np.asarray(_res_jac(prob, jnp.asarray(th))[0])
            c = float(rr @ rr) if np.all(np.isfinite(rr)) else np.inf
            if c < best[0]:
                best = (c, th)
        theta = best[1]
        p0 = list(np.asarray(prob.transform.to_phys(jnp.asarray(theta[:len(names)]))))
    r = np.asarray(_res_jac(prob, jnp.asarray(theta))[0])
    if not np.all(np.isfinite(r)):
        raise ValueError("refit: the model fails at the starting parameters")
    n_it = 0
    for w in tuple(float(w) for w in smooth_s if w > 0):
        pw = eqx.tree_at(lambda q: q.smooth_s, prob, jnp.asarray(w))
        th, *_, it, _ = _lm(pw, theta, max_iter, ftol, xtol)
        theta, n_it = th, n_it + it
    theta, r, J, converged, it, code = _lm(prob, theta, max_iter, ftol, xtol)
    return _make_refit(prob, logs, names, theta, r, J, converged, n_it + it, code)


def _lm(prob, theta, max_iter, ftol, xtol):
    """Levenberg-Marquardt (Nielsen's damping update) on `prob.residual`
    from `theta`; returns (theta, r, J, converged, iterations, message)."""
    r, J = (np.asarray(a) for a in _res_jac(prob, jnp.asarray(theta)))
    if not np.all(np.isfinite(r)):
        raise ValueError("refit: the model fails at the starting parameters")
    cost = float(r @ r)
    lam, nu = 1e-3 * float(np.max(np.diag(J.T @ J))), 2.0
    code, it = "maximum number of iterations reached", 0
    converged = False
    for it in range(1, max_iter + 1):
        g = J.T @ r
        H = J.T @ J
        D = np.maximum(np.diag(H), 1e-12 * np.max(np.diag(H)) + 1e-300)
        try:
            delta = -np.linalg.solve(H + lam * np.diag(D), g)
        except np.linalg.LinAlgError:
            delta = -np.linalg.lstsq(H + lam * np.diag(D), g, rcond=None)[0]
        th_t = theta + delta
        r_t, J_t = (np.asarray(a) for a in _res_jac(prob, jnp.asarray(th_t)))
        c_t = float(r_t @ r_t) if np.all(np.isfinite(r_t)) else np.inf
        pred = -(2.0 * g @ delta + delta @ H @ delta)
        rho = (cost - c_t) / max(pred, 1e-300)
        if np.isfinite(c_t) and rho > 1e-4:
            small_f = (cost - c_t) <= ftol * cost
            small_x = np.linalg.norm(delta) <= xtol * (np.linalg.norm(theta) + xtol)
            theta, cost, r, J = th_t, c_t, r_t, J_t
            lam *= max(1.0 / 3.0, 1.0 - (2.0 * rho - 1.0) ** 3)
            nu = 2.0
            if small_f or small_x:
                code, converged = ("relative cost reduction below ftol" if small_f else "relative step below xtol"), True
                break
        else:
            lam *= nu
            nu *= 2.0
            if lam > 1e16:
                code, converged = "no acceptable step (at a minimum within precision)", True
                break
    return theta, r, J, converged, it, code


def _make_refit(prob, logs, names, theta, r, J, converged, it, message):
    p = len(names)
    phys = np.asarray(prob.transform.to_phys(jnp.asarray(theta[:p])))
    values = {n: float(phys[k]) for k, n in enumerate(names)}
    valve = set_params(prob.valve, values)
    res, ymod, nr, fp, offs = [], [], [], [], []
    k0, cost = 0, 0.0
    for k, (lg, s) in enumerate(zip(logs, prob.spans)):
        n = lg.n
        rk = -r[k0:k0 + n] * s  # measured - model - offset
        k0 += n
        y = np.asarray(lg.y, float)
        off = float(theta[p + k] * s)
        offs.append(off)
        res.append(rk)
        ymod.append(y - rk - off)
        e = metrics.nrmse(y, y - rk)
        nr.append(e)
        fp.append(100.0 * (1.0 - e))
        cost += float(rk @ rk)
    n_all = int(r.shape[0])
    m = int(theta.shape[0])
    bic = float(n_all * math.log(max(cost, 1e-300) / n_all) + m * math.log(n_all))
    return Refit(valve=valve, names=tuple(names), values=values, offsets=offs, residuals=res, y_model=ymod,
                 nrmse=nr, fit_pct=fp, cost=cost, bic=bic, n_data=n_all, converged=bool(converged),
                 n_iter=int(it), message=message, theta=np.asarray(theta), J=np.asarray(J),
                 spans=list(prob.spans))


def evaluate_fit(valve, logs, offsets=None) -> dict:
    """NRMSE and fit % of `valve` on (held-out) logs, with the per-log output
    offset re-estimated (the mean residual) unless `offsets` are given."""
    logs = as_logs(logs)
    outs, bad = _outputs(valve, logs, _drives(logs))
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


class _EtaProblem(eqx.Module):
    """Outputs as a function of the candidates' parameters (scaled by their
    typical values), all candidates on the valve, the fitted ones fixed."""

    valve: object
    drives: tuple
    spans: tuple
    full: tuple = eqx.field(static=True)
    scales: tuple = eqx.field(static=True)
    tss: tuple = eqx.field(static=True)

    def __call__(self, a):
        vl = set_params(self.valve, {n: a[k] * s for k, (n, s) in enumerate(zip(self.full, self.scales))})
        outs = []
        for d, ts, sp in zip(self.drives, self.tss, self.spans):
            outs.append(simulate(vl, d, ts=np.asarray(ts), method=DIAG_METHOD, throw=False).q / sp)
        return jnp.concatenate(outs)


@eqx.filter_jit
def _eta_jac(prob, a):
    return jax.jacfwd(prob)(a)


@eqx.filter_jit
def _eta_out(prob, a):
    return prob(a)


def _with_null(valve, candidates):
    for name in candidates:
        valve = valve.with_effect(EFFECTS[name].null())
    return valve


@dataclasses.dataclass
class ScoreTest:
    effect: str
    statistic: float
    dof: int
    p_value: float
    mode: str
    testable: bool
    note: str = ""


def score_tests(fit: Refit, logs, candidates=None, *, whitener: Whitener | None = None):
    """LM (score) test of each candidate effect at the fitted model `fit`
    (no refit). Returns (list of ScoreTest in the candidates' order, whitener)."""
    logs = as_logs(logs)
    present = {e.name for e in fit.valve.effects}
    if candidates is None:
        candidates = [n for n in _library_order() if n not in present]
    candidates = [c for c in candidates if c not in present]
    unknown = [c for c in candidates if c not in EFFECTS]
    if unknown:
        raise ValueError(f"unknown candidate effect(s) {unknown}; known: {sorted(EFFECTS)}")
    spans = fit.spans
    r_scaled = np.concatenate([res / s for res, s in zip(fit.residuals, spans)])  # measured - model
    if whitener is None:
        whitener = Whitener([res / s for res, s in zip(fit.residuals, spans)])
    pairs = _eta_names(fit.valve, candidates)
    full = tuple(f"{e}.{p}" for e, p in pairs)
    scales = tuple(_eta_scale(e, p) for e, p in pairs)
    vall = _with_null(fit.valve, candidates)
    tss = tuple(tuple(float(t) for t in np.asarray(lg.t)) for lg in logs)
    prob = _EtaProblem(valve=vall, drives=tuple(_drives(logs)), spans=tuple(spans), full=full, scales=scales,
                       tss=tss)
    a0 = jnp.zeros(len(full))
    Jeta = np.asarray(_eta_jac(prob, a0))  # d(model/span)/d(a)
    f0 = None
    voltage_driven = all(lg.i is None for lg in logs)
    sizes = [lg.n for lg in logs]
    Xr = fit.J  # d(model + offset)/d theta per span, fit coordinates (offsets last)
    out = []
    for name in candidates:
        cols = [k for k, (e, _) in enumerate(pairs) if e == name]
        cls = EFFECTS[name]
        mode = getattr(cls, "score", "derivative")
        if mode == "secant":
            if f0 is None:
                f0 = np.asarray(_eta_out(prob, a0))
            Z = np.column_stack([np.asarray(_eta_out(prob, a0.at[k].set(1.0))) - f0 for k in cols])
        else:
            Z = Jeta[:, cols]
        note = ""
        if getattr(cls, "needs_voltage_drive", False) and not voltage_driven:
            note = "not testable: current-driven logs bypass the coil equation"
        if not np.all(np.isfinite(Z)) or np.max(np.abs(Z)) < 1e-12:
            out.append(ScoreTest(name, 0.0, len(cols), 1.0, mode, False, note or "no effect on the output here"))
            continue
        lm = lm_statistic(r_scaled, Xr, Z, sizes)
        out.append(ScoreTest(name, lm, len(cols), float(stats.chi2.sf(lm, len(cols))), mode, not note, note))
    return out, whitener


def _library_order():
    extra = [n for n in EFFECTS if n not in LIBRARY]
    return list(LIBRARY) + extra


# ------------------------------------------------------------ diagnosis


@dataclasses.dataclass
class Diagnosis:
    """The result of `diagnose`: `ranking` (best first, dicts with effect,
    statistic, p_value, nrmse_before, nrmse_after, ...), `verdict` (an
    effect name or None), the baseline and the confirming refits."""

    ranking: list
    verdict: str | None
    verdict_text: str
    baseline: Refit
    refits: dict
    whitening_orders: list
    signature: dict
    alpha: float
    notes: list

    def to_dict(self) -> dict:
        return {"ranking": self.ranking, "verdict": self.verdict, "verdict_text": self.verdict_text,
                "alpha": self.alpha, "baseline": self.baseline.to_dict(),
                "refits": {k: v.to_dict() for k, v in self.refits.items()},
                "whitening_ar_orders": self.whitening_orders, "residual_signature": self.signature,
                "notes": self.notes}

    @property
    def best_fit(self) -> Refit:
        """The refit with the verdict's effect on (the baseline if none)."""
        return self.refits[self.verdict] if self.verdict else self.baseline


def _total_nrmse(fit: Refit, logs):
    num = sum(float(r @ r) for r in fit.residuals)
    den = sum(float(np.sum((np.asarray(lg.y) - np.mean(lg.y)) ** 2)) for lg in logs)
    return math.sqrt(num / max(den, 1e-300))


def effect_names_of(name: str):
    return [f"{name}.{p}" for p in effect_params(EFFECTS[name].null())]


CONFIRM_STARTS = (0.3, 1.0, 3.0)  # times the effect's typical strength (multi-start of a confirmation)
STAGE1 = ("Fc", "Fs")  # refitted with the effect in stage 1 of a multi-start
CONTINUATION_S = (0.1, 0.03)  # residual-averaging windows (s) of the continuation run of a confirmation


def confirm_refit(base: Refit, logs, names, effect: str, *, starts=None, max_iter: int = 40,
                  first: Refit | None = None, continuation=None) -> Refit:
    """The refit of `base` with `effect` added, the best (least cost) of
    several Levenberg-Marquardt runs, because stick-slip makes the
    output-error cost rough and one run stops short of the optimum:

    - from null: stage 1 the effect (and offsets) alone, the rest at the
      baseline (its start picked by cost among START_FACTORS x guess);
      stage 2 everything;
    - for each f in `starts` (default CONFIRM_STARTS) times the effect's
      typical strength (effects with `typical` values): stage 1 the
      effect with Fc, Fs (the friction that absorbed the effect in the
      baseline); stage 2 everything;
    - continuation (effects with `typical` values, unless `continuation`
      is empty): everything at once from the effect at its typical
      strength, first on residuals averaged over the windows
      `continuation` (default CONTINUATION_S, s), then raw (`refit`'s
      smooth_s). On the stick-slip ramp logs the baseline's friction
      compensates the missing effect (e.g. sigma0, sigma1 off by 2x) and
      the raw-cost runs above stall next to it; the averaged cost lets
      them move back (stroke_force: 2.19 % -> 1.15 %, floor 1.17 %).

    `first`: the from-null run if already done (it is then not repeated).
    """
    logs = as_logs(logs)
    names = tuple(names)
    cls = EFFECTS[effect]
    en = tuple(effect_names_of(effect))
    if first is None:
        vl = base.valve.with_effect(cls.null())
        rf = refit(vl, logs, en, offsets0=base.offsets, max_iter=max_iter)
        first = refit(rf.valve, logs, names + en, offsets0=rf.offsets, max_iter=max_iter)
    best = first
    starts = CONFIRM_STARTS if starts is None else tuple(starts)
    if not cls.typical:
        return best
    s1 = tuple(n for n in STAGE1 if n in names) + en
    for f in starts:
        try:
            v0 = base.valve.with_effect(typical_effect(effect, f))
            rf = refit(v0, logs, s1, offsets0=base.offsets, max_iter=max_iter)
            rf = refit(rf.valve, logs, names + en, offsets0=rf.offsets, max_iter=max_iter)
        except ValueError:
            continue
        if rf.cost < best.cost:
            best = rf
    windows = CONTINUATION_S if continuation is None else tuple(continuation)
    if windows:
        try:
            v0 = base.valve.with_effect(typical_effect(effect, 1.0))
            rf = refit(v0, logs, names + en, offsets0=base.offsets, max_iter=max_iter, smooth_s=windows)
            if rf.cost < best.cost:
                best = rf
        except ValueError:
            pass
    return best


def diagnose(valve, logs, *, names=LUGRE, candidates=None, n_confirm: int = 4, alpha: float = 0.01,
             min_gain: float = 0.1, baseline: Refit | None = None, max_iter: int = 40,
             starts=None, n_multistart: int = 2, continuation=None) -> Diagnosis:
    """Rank every candidate effect for `valve` (a fitted model) on `logs`.

    The baseline is refitted (from `valve`, so at an exact least-squares
    optimum) unless `baseline` is given; every candidate gets a score test;
    the `n_confirm` leaders are refitted with the effect on. Verdict: see the
    module docstring. `names`: the fitted parameters (plus those of effects
    already on the valve). The `n_multistart` confirmations of least cost
    are redone by `confirm_refit` from `starts` (x typical strength; default
    CONFIRM_STARTS) and the continuation windows `continuation` (default
    CONTINUATION_S; () for none), and the best run is kept."""
    logs = as_logs(logs)
    names = tuple(names) + tuple(n for e in valve.effects for n in effect_names_of(e.name)
                                 if n not in names and e.name in EFFECTS)
    base = baseline if baseline is not None else refit(valve, logs, names, max_iter=max_iter)
    tests, wh = score_tests(base, logs, candidates)
    m = max(len(tests), 1)
    nr0 = _total_nrmse(base, logs)
    order = sorted(tests, key=lambda t: (not t.testable, -t.statistic))
    refits, conf = {}, {}
    r0 = np.concatenate([r / s for r, s in zip(base.residuals, base.spans)])
    sizes = [lg.n for lg in logs]
    for t in order[:n_confirm]:
        if not t.testable:
            continue
        try:
            rf = confirm_refit(base, logs, names, t.effect, max_iter=max_iter, starts=(), continuation=())
        except ValueError as exc:
            conf[t.effect] = {"error": str(exc)}
            continue
        r1 = np.concatenate([r / s for r, s in zip(rf.residuals, rf.spans)])
        d = t.dof
        lr, dbic, _ = lr_statistic(r0, r1, sizes, d)
        conf[t.effect] = {"lr": lr, "lr_p_value": float(stats.chi2.sf(lr, d)), "delta_bic": dbic, "dof": d,
                          "nrmse_after": _total_nrmse(rf, logs), "params": {k: rf.values[k] for k in
                                                                            effect_names_of(t.effect)}}
        refits[t.effect] = rf
    # multi-start (confirm_refit) for the `n_multistart` best single-start confirmations
    lead = sorted(refits, key=lambda e: refits[e].cost)[:max(int(n_multistart), 0)]
    for e in lead:
        rf = confirm_refit(base, logs, names, e, max_iter=max_iter, starts=starts, first=refits[e],
                           continuation=continuation)
        if rf is not refits[e]:
            r1 = np.concatenate([r / s for r, s in zip(rf.residuals, rf.spans)])
            d = conf[e]["dof"]
            lr, dbic, _ = lr_statistic(r0, r1, sizes, d)
            conf[e] = {"lr": lr, "lr_p_value": float(stats.chi2.sf(lr, d)), "delta_bic": dbic, "dof": d,
                       "nrmse_after": _total_nrmse(rf, logs), "params": {k: rf.values[k] for k in
                                                                         effect_names_of(e)}}
            refits[e] = rf
    ranking = []
    for t in order:
        c = conf.get(t.effect, {})
        ranking.append({"effect": t.effect, "statistic": t.statistic, "p_value": t.p_value,
                        "p_value_adjusted": min(1.0, t.p_value * m), "dof": t.dof, "score": t.mode,
                        "testable": t.testable, "nrmse_before": nr0, "nrmse_after": c.get("nrmse_after"),
                        "lr": c.get("lr"), "lr_p_value": c.get("lr_p_value"), "delta_bic": c.get("delta_bic"),
                        "params_after": c.get("params"), "note": t.note})
    # best first by the evidence: the refitted candidates by their error after, then the rest by score
    ranking.sort(key=lambda r: (r["nrmse_after"] is None, r["nrmse_after"] if r["nrmse_after"] is not None
                                else -r["statistic"]))
    verdict, text = _verdict(ranking, nr0, m, alpha, min_gain)
    notes = []
    final = refits[verdict] if verdict else base
    sig = residual_signature(final, logs)
    if verdict is None:
        text += f". The residual correlates most with {sig['strongest']} ({sig['strongest_text']})"
    if not all(lg.i is None for lg in logs):
        notes.append("coil_drift is not testable on current-driven logs (the coil equation is bypassed)")
    return Diagnosis(ranking=ranking, verdict=verdict, verdict_text=text, baseline=base, refits=refits,
                     whitening_orders=wh.orders, signature=sig, alpha=alpha, notes=notes)


def _verdict(ranking, nr0, m, alpha, min_gain):
    """(verdict, text) from the ranking (best refit first, see `diagnose`):
    the best refitted candidate if `_supported`, else None, the text saying
    why (a supported candidate that fits worse; a weak improvement)."""
    verdict, text = None, ""
    supported = [r for r in ranking if _supported(r, m, alpha, min_gain)]
    leader = ranking[0] if ranking and ranking[0]["nrmse_after"] is not None else None  # the best refit
    if leader is not None and _supported(leader, m, alpha, min_gain):
        best = leader
        verdict = best["effect"]
        text = (f"{verdict} is supported: score statistic {best['statistic']:.1f} (p = {best['p_value']:.2g}), "
                f"likelihood ratio {best['lr']:.1f}, Delta BIC {best['delta_bic']:.1f}; NRMSE "
                f"{100 * nr0:.2f} % -> {100 * best['nrmse_after']:.2f} %")
    else:
        weak = [r for r in ranking if r["nrmse_after"] is not None and r["lr_p_value"] is not None
                and r["lr_p_value"] * m < alpha and r["delta_bic"] < -10]
        text = "no candidate effect is supported by the data"
        if supported:  # a supported candidate, but one that is not supported fits better: no verdict
            sup = min(supported, key=lambda r: r["nrmse_after"])
            text += (f": {leader['effect']} fits best (NRMSE {100 * nr0:.2f} % -> {100 * leader['nrmse_after']:.2f} "
                     f"%) but is not supported ({_why_not(leader, m, alpha, min_gain)}), and {sup['effect']}, "
                     f"supported, fits worse ({100 * sup['nrmse_after']:.2f} %)")
        elif weak:
            w = min(weak, key=lambda r: r["nrmse_after"])
            text += (f"; WEAK improvement only: {w['effect']} lowers the NRMSE from {100 * nr0:.2f} % to "
                     f"{100 * w['nrmse_after']:.2f} % with a significant likelihood ratio, but "
                     f"{_why_not(w, m, alpha, min_gain)}: not enough to name it")
    return verdict, text


def _why_not(r, m, alpha, min_gain):
    """Why the refitted candidate `r` is not supported (`_supported`), in words."""
    why = []
    if r["p_value"] * m >= alpha:
        why.append(f"score test adjusted p = {min(1.0, r['p_value'] * m):.2g}")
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
    return (r["p_value"] * m < alpha and r["lr_p_value"] * m < alpha and r["delta_bic"] < -10
            and r["nrmse_after"] <= (1.0 - min_gain) * r["nrmse_before"])


