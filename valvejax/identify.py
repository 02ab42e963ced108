"""Output-error identification of friction (and any other) parameters from
ramp logs, with Gauss-Newton uncertainty and identifiability advice.

The model is simulated over the whole log (driven by the measured current,
or by the voltage when the log has none, see `logs.log_drive`) and compared
with the measured output. The current is referenced to the command
(`logs.filter_current`: its fit to the command plus the rest low-passed at
1 Hz): on synthetic thesis-exp logs the model at the true parameters then
sits at the data's noise floor (cost / floor 0.98-1.01 on 6, 15 and 30 s
logs), where the thesis's 20 Hz low-pass of the whole current left it at 79x
(6 s) and 852x (30 s) and moved the best fit away from the truth.
Residuals are scaled by each log's output span:

    r_k(theta) = (y_model,k(theta) + o_k - y_k) / span_k

with o_k an optional per-log sensor offset (a nuisance term). Parameters are
reparametrised onto R by their physical bounds (`params.BOUNDS`): log-scale
sigmoid for positive bounds, `hi sigmoid(theta)` when the lower bound is 0,
linear sigmoid otherwise. The solver is Levenberg-Marquardt (Nielsen's
damping update, Marquardt scaling) written as one `lax.while_loop` under one
`eqx.filter_jit`; each iteration takes the residual and its forward-mode
Jacobian (`jax.jacfwd`) in one pass; it was measured against
`optimistix.LevenbergMarquardt` and `GaussNewton` (experiments/lm_choice.py,
results/lm_choice.md). The model runs on fixed-step RK4 (`logs.fit_method`, 5e-4 s):
forward-mode Jacobians through diffrax's adaptive Tsit5 were measured wrong
where the spool sticks at rest (entries 1e7 times the finite difference on
the final hold of a ramp log), RK4's match finite differences. With more
than Fc, Fs the fit is staged (`fit_stages`).

Starts: the loop geometry (`initial_guess`), then line scans of the cost
over Fs - Fc and Fc (`scan_starts`, vmapped RK4 at 1 ms): with stick-slip
the cost is rough across Fs - Fc (the slip heights set the slip count), the
basin of the true minimum is ~ +-3 % wide there and the geometry guesses it
only within 10-35 % (and Fc up to 14 % low: a second line at the start's
Fs). A fit is "good" when converged, fit % >= min_fit_pct
and its cost is below NOISE_RATIO_LIMIT times the noise floor estimated
from the data (`noise_floor`); otherwise `fit` restarts from the scan's
other minima and seeded points.

Uncertainty, in physical coordinates (a parameter at its bound keeps its
Jacobian column): the Gauss-Newton covariance s^2 (J^T J)^-1, s^2 = cost/(n-p),
and a Newey-West sandwich with Andrews' data-driven bandwidth (residuals of
stick-slip fits are correlated in time); `stderr` is the larger of the two,
plus the covariance caused by noise in the measured current that drives the
model (`drive_noise_covariance`, errors in variables): measured on 12 seeded
15 s logs, the sandwich alone covered the truth at 3 SE in 88 % of the
estimates (errors 2x the SE in RMS), with the drive-noise term in 100 %
(RMS error/SE 0.83).
"""

from __future__ import annotations

import math
import time as _time

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import scipy.special

from . import metrics
from .logs import Log, fit_method, log_drive, lowpass
from .params import BOUNDS, get_param, param_names, set_params
from .solve import _simulate

LUGRE = ("Fc", "Fs", "vs", "sigma0", "sigma1", "sigma2")

# Bounds of effect parameters not in params.BOUNDS: (lower, upper, start when
# the valve holds the null value). Effects may instead define a ClassVar
# `bounds = {"param": (lo, hi)}` and `guess = {"param": value}`.
EFFECT_BOUNDS = {"sensor_lag.tau": (0.0, 1.0, 2e-3)}

ADVICE = {
    "Fc": "a slow full ramp up and down with holds (the loop width sets Fc)",
    "Fs": "a slow ramp with stick-slip, or a reversal from rest (breakaway sets Fs)",
    "vs": "ramps at several speeds (the Stribeck curve needs a range of spool velocities)",
    "sigma0": "small reversals (a few % of the range) or dither: pre-sliding stiffness shows only there",
    "sigma1": "dither or faster small reversals (bristle damping acts at high frequency)",
    "sigma2": "faster ramps (viscous friction grows with spool velocity)",
    "Kq": "a log whose output spans the full range",
    "Kp": "a log whose output spans the full range",
    "p0": "a log that starts from zero current",
}
REL_SE_LIMIT = 0.3
JUMP_GAP_SHARE = 0.25  # relative standard error above which a parameter is not identifiable


class FitResult(eqx.Module):
    """The result of `fit` (physical units; per-log lists in the order of the logs).

    values, stderr: fitted parameters and standard errors; corr: their
    correlation matrix (order of `names`); fit_pct = 100 (1 - NRMSE) per log
    (MATLAB `compare`); residuals: measured minus model; sigma: noise std in
    the output's unit (first log's span); cost: sum of squared residuals
    (output units); bic = n log(cost/n) + p log n; identifiable: name -> bool;
    advice: what test would determine the rest; hysteresis_measured/model: %
    of span per log; offsets: per-log sensor offsets (output unit).
    """

    valve: object
    names: tuple
    values: dict
    stderr: dict
    corr: np.ndarray
    fit_pct: list
    nrmse: list
    residuals: list
    y_model: list
    sigma: float
    n_data: int
    cost: float
    converged: bool
    message: str
    n_iter: int
    identifiable: dict
    advice: list
    hysteresis_measured: list
    hysteresis_model: list
    bic: float
    offsets: list
    offsets_stderr: list
    stderr_iid: dict
    stderr_hac: dict
    rel_stderr: dict
    initial: dict
    n_starts: int
    time_s: float
    log_paths: list
    stderr_conditional: dict | None = None  # as if the non-identifiable parameters were known

    def summary(self) -> str:
        """A few lines for humans."""
        lines = [f"{'converged' if self.converged else 'NOT converged'}: {self.message} "
                 f"({self.n_iter} iterations, {self.n_starts} start(s), {self.time_s:.1f} s)"]
        for n in self.names:
            flag = "" if self.identifiable[n] else "  (not identifiable)"
            lines.append(f"  {n:>14s} = {self.values[n]:.5g} +- {self.stderr[n]:.2g}{flag}")
        for k, p in enumerate(self.log_paths):
            lines.append(f"  {p}: fit {self.fit_pct[k]:.2f} %, hysteresis measured "
                         f"{self.hysteresis_measured[k]:.2f} % vs model {self.hysteresis_model[k]:.2f} %, "
                         f"offset {self.offsets[k]:+.3g} +- {self.offsets_stderr[k]:.2g}")
        lines += [f"  advice: {a}" for a in self.advice]
        return "\n".join(lines)

    def to_dict(self) -> dict:
        """Standard errors and fit statistics (json-able), for the valve file."""
        return {
            "fitted": list(self.names), "stderr": dict(self.stderr), "stderr_iid": dict(self.stderr_iid),
            "stderr_hac": dict(self.stderr_hac),
            "correlation": np.asarray(self.corr).tolist(), "identifiable": dict(self.identifiable),
            "advice": list(self.advice), "fit_pct": list(self.fit_pct), "nrmse": list(self.nrmse),
            "sigma": self.sigma, "n_data": self.n_data, "cost": self.cost, "bic": self.bic,
            "converged": self.converged, "message": self.message, "n_iter": self.n_iter,
            "n_starts": self.n_starts, "hysteresis_measured_pct": list(self.hysteresis_measured),
            "hysteresis_model_pct": list(self.hysteresis_model), "offsets": list(self.offsets),
            "offsets_stderr": list(self.offsets_stderr), "initial": dict(self.initial),
            "logs": list(self.log_paths), "time_s": self.time_s,
            "stderr_conditional": dict(self.stderr_conditional or {}),
        }


# ------------------------------------------------------ reparametrisation


def bounds_of(valve, name: str):
    """(lower, upper, start-if-null) for a flat parameter name."""
    if name in BOUNDS:
        lo, hi = BOUNDS[name]
        return float(lo), float(hi), None
    if name in EFFECT_BOUNDS:
        return EFFECT_BOUNDS[name]
    if "." in name:
        eff, par = name.split(".", 1)
        try:
            e = valve.effect(eff)
        except KeyError:
            e = None
        b = getattr(type(e), "bounds", None) if e is not None else None
        if isinstance(b, dict) and par in b:
            g = getattr(type(e), "guess", {}) or {}
            lo, hi = b[par]
            return float(lo), float(hi), g.get(par)
    v = float(get_param(valve, name))
    if v > 0:
        return v * 1e-4, v * 1e4, None
    if v < 0:
        return v * 1e4, -v * 1e4, None
    raise ValueError(f"no bounds known for parameter {name!r} (its value is 0); give the effect a `bounds` "
                     f"ClassVar or fix it")


class Transform(eqx.Module):
    """theta (R^p) <-> physical values, per parameter: kind 0 log-sigmoid on
    [lo, hi] (lo > 0), 1 hi*sigmoid (lo == 0), 2 linear sigmoid on [lo, hi]."""

    kind: np.ndarray
    lo: np.ndarray
    hi: np.ndarray

    def to_phys(self, th):
        """Physical values at theta (NumPy in, NumPy out; jnp for JAX arrays and tracers)."""
        xp = metrics._xp(th)
        th = xp.asarray(th, dtype=float)
        s = jax.nn.sigmoid(th) if xp is jnp else scipy.special.expit(th)  # (stable, and so are their derivatives)
        lo, hi = xp.asarray(self.lo, dtype=float), xp.asarray(self.hi, dtype=float)
        llo, lhi = xp.log(xp.maximum(lo, 1e-300)), xp.log(xp.maximum(hi, 1e-300))
        p_log = xp.exp(llo + (lhi - llo) * s)
        return xp.where(self.kind == 0, p_log, xp.where(self.kind == 1, hi * s, lo + (hi - lo) * s))

    def dphys_dtheta(self, th):
        """d phys / d theta, elementwise (NumPy)."""
        th = np.asarray(th, dtype=float)
        s = scipy.special.expit(th)
        lo, hi = np.asarray(self.lo, float), np.asarray(self.hi, float)
        ds = s * (1.0 - s)
        span_log = np.log(np.maximum(hi, 1e-300)) - np.log(np.maximum(lo, 1e-300))
        return np.where(self.kind == 0, self.to_phys(th) * span_log * ds,
                        np.where(self.kind == 1, hi * ds, (hi - lo) * ds))

    def to_theta(self, p):
        p = np.asarray(p, dtype=float)
        lo, hi, kind = np.asarray(self.lo), np.asarray(self.hi), np.asarray(self.kind)
        eps = 1e-9
        with np.errstate(divide="ignore", invalid="ignore"):
            s_log = (np.log(np.clip(p, lo * (1 + eps), hi * (1 - eps))) - np.log(np.maximum(lo, 1e-300))) / \
                (np.log(hi) - np.log(np.maximum(lo, 1e-300)))
            s_zero = np.clip(p, hi * 1e-12, hi * (1 - eps)) / hi
            s_lin = (np.clip(p, lo + eps * (hi - lo), hi - eps * (hi - lo)) - lo) / (hi - lo)
        s = np.where(kind == 0, s_log, np.where(kind == 1, s_zero, s_lin))
        s = np.clip(s, 1e-12, 1 - 1e-12)
        return np.log(s) - np.log1p(-s)


def make_transform(valve, names) -> tuple[Transform, dict]:
    kinds, los, his, starts = [], [], [], {}
    for n in names:
        lo, hi, start = bounds_of(valve, n)
        kinds.append(0 if lo > 0 else 1 if lo == 0 else 2)
        los.append(lo)
        his.append(hi)
        v = float(get_param(valve, n))
        if start is not None and not (lo < v < hi):
            starts[n] = float(start)
    return Transform(np.asarray(kinds), np.asarray(los, float), np.asarray(his, float)), starts


# ------------------------------------------------------------ the model


class _Problem(eqx.Module):
    """Everything the residual needs for one set of logs (arrays are leaves)."""

    valve: object
    drives: tuple
    ts: tuple
    ys: tuple
    spans: tuple
    y0s: tuple
    methods: tuple = eqx.field(static=True)
    hs: tuple = eqx.field(static=True)
    names: tuple = eqx.field(static=True)
    n_off: int = eqx.field(static=True)
    transform: Transform
    smooth_s: jnp.ndarray = 0.0  # moving-average window (s) on model and data (continuation)


def _model_outputs(prob: _Problem, th_phys):
    """Simulated outputs of every log at physical-coordinate theta."""
    p = prob.transform.to_phys(th_phys)
    vl = set_params(prob.valve, {n: p[k] for k, n in enumerate(prob.names)})
    outs, bad = [], jnp.asarray(False)
    for d, t, y0, m, h in zip(prob.drives, prob.ts, prob.y0s, prob.methods, prob.hs):
        sol = _simulate(vl, d, t, vl.init_state(i0=y0) if d.current_driven else vl.init_state(), m, "forward", h)
        outs.append(sol.q)
        bad = bad | (sol.status != 0)
    return tuple(outs), bad


def _smoother(prob):
    w = jnp.asarray(prob.smooth_s)

    def sm(t, y):
        return jnp.where(w > 0, metrics.period_average(t, y, jnp.where(w > 0, w, 1.0)), y)

    return sm


def _offset_matrix(prob):
    cols = []
    for k, (y, s) in enumerate(zip(prob.ys, prob.spans)):
        cols.append(jnp.zeros((y.shape[0], prob.n_off)).at[:, k].set(1.0 / s))
    return jnp.concatenate(cols)


def _residual(prob: _Problem, theta):
    """Scaled residual vector (model + offset - measured)/span (primal only)."""
    p = len(prob.names)
    sm = _smoother(prob)
    outs, bad = _model_outputs(prob, theta[:p])
    r = jnp.concatenate([(sm(t, o) - sm(t, y)) / s for t, o, y, s in zip(prob.ts, outs, prob.ys, prob.spans)])
    if prob.n_off:
        r = r + _offset_matrix(prob) @ theta[p:]
    return jnp.where(bad, jnp.nan, r)


def _res_and_jac(prob: _Problem, theta):
    """Scaled residual vector (model + offset - measured)/span and its Jacobian."""
    p = len(prob.names)
    th_phys, offs = theta[:p], theta[p:]

    w = jnp.asarray(prob.smooth_s)

    def sm(t, y):
        return jnp.where(w > 0, metrics.period_average(t, y, jnp.where(w > 0, w, 1.0)), y)

    def f(tp):
        outs, bad = _model_outputs(prob, tp)
        q = jnp.concatenate([sm(t, o) / s for t, o, s in zip(prob.ts, outs, prob.spans)])
        return q, (q, bad)

    Jp, (q, bad) = jax.jacfwd(f, has_aux=True)(th_phys)
    yk = jnp.concatenate([sm(t, y) / s for t, y, s in zip(prob.ts, prob.ys, prob.spans)])
    r = q - yk
    if prob.n_off:
        cols = []
        for k, (y, s) in enumerate(zip(prob.ys, prob.spans)):
            cols.append(jnp.zeros((y.shape[0], prob.n_off)).at[:, k].set(1.0 / s))
        E = jnp.concatenate(cols)
        r = r + E @ offs
        J = jnp.concatenate([Jp, E], axis=1)
    else:
        J = Jp
    r = jnp.where(bad, jnp.nan, r)
    return r, J


class _LMState(eqx.Module):
    theta: jnp.ndarray
    r: jnp.ndarray
    J: jnp.ndarray
    cost: jnp.ndarray
    lam: jnp.ndarray
    nu: jnp.ndarray
    it: jnp.ndarray
    code: jnp.ndarray  # 0 running, 1 ftol, 2 xtol, 3 gtol, 4 max_iter, 5 stuck, 6 bad start, 7 step < se_tol SE
    n_small: jnp.ndarray = 0  # accepted steps in a row that met the ftol or se_tol test


LM_CODES = {1: "relative cost reduction below ftol", 2: "relative step below xtol",
            3: "gradient below gtol", 4: "maximum number of iterations reached",
            5: "no acceptable step (damping exhausted)", 6: "the model failed at the starting point",
            7: "step below se_tol standard errors",
            8: "no acceptable step, but the Gauss-Newton step is below 0.5 standard errors (rough cost surface)",
            9: "step rejected and the Gauss-Newton step below GN_REJECT_SE standard errors (rough cost surface)"}
CONVERGED_CODES = (1, 2, 3, 7, 8, 9)
N_SMALL = 3
GN_REJECT_SE = 0.2  # see code 9


@eqx.filter_jit
def _lm_solve(prob: _Problem, theta0, max_iter: int, ftol: float, xtol: float, gtol: float, se_tol: float = 0.0):
    """Levenberg-Marquardt in one while_loop (Nielsen 1999 damping update)."""
    r0, J0 = _res_and_jac(prob, theta0)
    c0 = jnp.sum(r0 * r0)
    floor = _noise_floor_j(prob)
    ok0 = jnp.isfinite(c0) & jnp.all(jnp.isfinite(J0))
    # the damping multiplies diag(H) (Marquardt scaling), so lam is dimensionless: 1e-3 (it was
    # 1e-3 max diag(H), ~800 on a 15 s log: the first ~8 iterations were near-zero steps)
    lam0 = jnp.full_like(c0, 1e-3)
    s0 = _LMState(theta0, r0, J0, c0, lam0, jnp.asarray(2.0), jnp.asarray(0), jnp.where(ok0, 0, 6), jnp.asarray(0))

    def cond(s):
        return s.code == 0

    def body(s):
        g = s.J.T @ s.r
        H = s.J.T @ s.J
        D = jnp.maximum(jnp.diag(H), 1e-12 * jnp.max(jnp.diag(H)) + 1e-300)
        A = H + s.lam * jnp.diag(D)
        delta = -jnp.linalg.solve(A, g)
        th_t = s.theta + delta
        r_t = _residual(prob, th_t)  # primal only; the Jacobian only for accepted steps
        c_t = jnp.sum(r_t * r_t)
        pred = -(2.0 * g @ delta + delta @ H @ delta)
        rho = (s.cost - c_t) / jnp.maximum(pred, 1e-300)
        acc0 = jnp.isfinite(c_t) & (rho > 1e-4)
        r_t, J_t = jax.lax.cond(acc0, lambda: _res_and_jac(prob, th_t), lambda: (s.r, s.J))
        acc = acc0 & jnp.all(jnp.isfinite(J_t)) & jnp.all(jnp.isfinite(r_t))
        lam_acc = s.lam * jnp.maximum(1.0 / 3.0, 1.0 - (2.0 * rho - 1.0) ** 3)
        lam = jnp.where(acc, lam_acc, s.lam * s.nu)
        nu = jnp.where(acc, 2.0, 2.0 * s.nu)
        theta = jnp.where(acc, th_t, s.theta)
        r = jnp.where(acc, r_t, s.r)
        J = jnp.where(acc, J_t, s.J)
        cost = jnp.where(acc, c_t, s.cost)
        it = s.it + 1
        small_f = acc & ((s.cost - c_t) <= ftol * s.cost)
        small_x = acc & (jnp.linalg.norm(delta) <= xtol * (jnp.linalg.norm(s.theta) + xtol))
        g_new = J.T @ r
        small_g = jnp.max(jnp.abs(g_new)) <= gtol * jnp.maximum(cost, 1e-300)
        # a step shorter than se_tol standard errors (in the Gauss-Newton metric, noise from the cost)
        # (and a relative cost reduction below 1e-4: early on the cost overstates the noise)
        # ... or, whatever the cost does, a step below se_tol standard errors with the noise at most the
        # data's noise floor (far from the fit the cost overstates it): on a stick-slip log such steps
        # keep lowering the cost by % (slips flip) without moving the estimate
        dof = max(r0.shape[0] - theta0.shape[0], 1)
        step2 = delta @ H @ delta
        small_se = acc & (((step2 <= se_tol ** 2 * s.cost / dof) & ((s.cost - c_t) <= 1e-4 * s.cost))
                          | (step2 <= se_tol ** 2 * jnp.minimum(s.cost, floor) / dof))
        # ftol and se_tol count only after N_SMALL such steps in a row: on a stick-slip cost surface a
        # single tiny step is often a kink (measured: stopping there left Fc 6 % off, 6 SE)
        n_small = jnp.where(acc, jnp.where(small_f | small_se, s.n_small + 1, 0), s.n_small)
        many = n_small >= N_SMALL
        code = jnp.where(small_f & many, 1, jnp.where(small_x, 2, jnp.where(small_g, 3,
                                                                            jnp.where(small_se & many, 7, 0))))
        # six rejections in a row: converged (1) if the model predicts < ftol relative gain, else stuck (5)
        flat = pred <= 1e-3 * s.cost  # the quadratic model promises < 0.1 %: rough at this scale, done
        # ... or converged (8) if the undamped Gauss-Newton step is below 0.5 standard errors
        gn2 = g @ jnp.linalg.solve(H + 1e-12 * jnp.diag(D), g)  # (undamped Gauss-Newton step)^2 in the H metric
        gn_small = gn2 <= 0.25 * s.cost / dof
        code = jnp.where((code == 0) & (nu > 100.0), jnp.where(flat, 1, jnp.where(gn_small, 8, 5)), code)
        # a rejected step where even the undamped Gauss-Newton step is below GN_REJECT_SE standard errors:
        # the cost is rough at that scale and the estimate cannot move by more, so stop (measured on a 6 s
        # log: after 2 iterations the fit sat at the noise floor with a Gauss-Newton step of 0.14 SE, and 14
        # more iterations, 9 of them rejected, moved it by < 0.02 SE)
        gn_tiny = gn2 <= GN_REJECT_SE ** 2 * s.cost / dof
        code = jnp.where((code == 0) & ~acc & gn_tiny, 9, code)
        code = jnp.where((code == 0) & (it >= max_iter), 4, code)
        return _LMState(theta, r, J, cost, lam, nu, it, code, n_small)

    return jax.lax.while_loop(cond, body, s0)


# ------------------------------------------------------ geometry / guess


def _drive_signal(log: Log):
    """The drive variable of the loop: current (A) if logged, else u/R-like command (V)."""
    return (np.asarray(log.i), "i") if log.i is not None else (np.asarray(log.u), "u")


def loop_geometry(log: Log, valve) -> dict:
    """Hysteresis-loop geometry from a log: the horizontal gap between the
    rising and falling branches (in the drive variable, A or V), the
    branches' slope (output per A or V) and intercept, and the median
    stick-slip jump height (output units) on the rising branch."""
    from .logs import detect_segments

    fs = log.fs
    x, var = _drive_signal(log)
    xf = lowpass(x, fs, 5.0) if fs > 20 else x
    yf = lowpass(np.asarray(log.y), fs, 20.0) if fs > 80 else np.asarray(log.y)
    segs = detect_segments(log.t, log.u)
    up = np.zeros(log.n, bool)
    dn = np.zeros(log.n, bool)
    for s in segs:
        if s.kind == "rising":
            up[s.start:s.stop] = True
        elif s.kind == "falling":
            dn[s.start:s.stop] = True
    ylo, yhi = np.percentile(yf, 1), np.percentile(yf, 99)
    span = max(yhi - ylo, 1e-300)
    levels = ylo + span * np.linspace(0.25, 0.75, 21)

    def branch_x(mask):
        yy, xx = yf[mask], xf[mask]
        o = np.argsort(yy)
        return np.interp(levels, yy[o], xx[o])

    out = {"variable": var, "gap": None, "slope": None, "intercept": None, "jump": None}
    if up.any() and dn.any():
        xu, xd = branch_x(up), branch_x(dn)
        out["gap"] = float(np.median(xu - xd))  # the rising branch needs more drive (+Fc) for equal output
        xm = 0.5 * (xu + xd)
        A = np.vstack([xm, np.ones_like(xm)]).T
        sl, ic = np.linalg.lstsq(A, levels, rcond=None)[0]
        out["slope"], out["intercept"] = float(sl), float(ic)
    # stick-slip jumps: increments over 20 ms on the rising branch far above the median rise
    y = np.asarray(log.y)
    w = max(1, int(round(0.02 * fs)))
    if up.sum() > 4 * w:
        idx = np.flatnonzero(up)
        dy = y[np.minimum(idx + w, log.n - 1)] - y[idx]
        med = np.median(np.abs(dy)) + 1e-300
        big = dy > max(10 * med, 0.05 * span)
        if big.any():
            # one height per jump: the max of each run of flagged samples
            runs = np.split(dy[big], np.flatnonzero(np.diff(idx[big]) > w) + 1)
            out["jump"] = float(np.median([r.max() for r in runs]))
            out["n_jumps"] = len(runs)
    return out


def initial_guess(valve, logs, names) -> dict:
    """Starting values from the loop geometry (per log, then the median):
    the loop's mean half-width as a force F_gap = alpha * gap / 2 (the gap
    in V is divided by R), Fs - Fc = k * jump / (2 dy/dx) from the
    stick-slip jump height (a released spring-mass jumps by about
    2 (Fs - Fc)/k), and Fc = F_gap - JUMP_GAP_SHARE (Fs - Fc): with stick-slip
    the loop is wider than 2 Fc/alpha because the spool sticks while the
    force climbs towards Fs (the share 0.25 was measured on simulated
    thesis-valve ramps, experiments/make_data.py). Kq or Kp from the
    branch slope, p0 from the intercept. Others stay at the valve's value."""
    alpha, k, R = float(valve.alpha), float(valve.k), float(valve.R)
    dydx = float(jax.grad(lambda xx: valve.output(xx))(jnp.asarray(1e-5)))
    fcs, fss, slopes, ics = [], [], [], []
    for lg in logs:
        try:
            g = loop_geometry(lg, valve)
        except Exception:  # geometry is a guess only
            continue
        if g["gap"] is None or not np.isfinite(g["gap"]) or g["gap"] <= 0:
            continue
        gap_A = g["gap"] if g["variable"] == "i" else g["gap"] / R
        f_gap = alpha * gap_A / 2.0  # the mean half-width of the loop, as a force (N)
        if g.get("jump"):
            d = k * g["jump"] / (2.0 * abs(dydx))  # Fs - Fc from the jump height
            fc = max(f_gap - JUMP_GAP_SHARE * d, 0.2 * f_gap)
            fss.append(fc + d)
        else:
            fc = f_gap
        fcs.append(fc)
        sl = g["slope"] if g["variable"] == "i" else g["slope"] * R
        slopes.append(sl)
        ics.append(g["intercept"])
    guess = {}
    if fcs:
        fc = float(np.median(fcs))
        guess["Fc"] = fc
        guess["Fs"] = float(np.median(fss)) if fss else 1.5 * fc
        if guess["Fs"] <= fc * 1.05:
            guess["Fs"] = 1.2 * fc
    if slopes:
        gain = float(np.median(slopes))  # output per A = dydx * alpha / k
        if "Kq" in names:
            guess["Kq"] = abs(gain) * k / alpha
        if "Kp" in names:
            guess["Kp"] = abs(gain) * k / alpha
        if "p0" in names:
            guess["p0"] = float(np.median(ics))
    return {n: v for n, v in guess.items() if n in names or n in ("Fc", "Fs")}


# ---------------------------------------------------------------- fitting


def _as_logs(logs):
    if isinstance(logs, Log):
        return [logs]
    logs = list(logs)
    if not logs or not all(isinstance(lg, Log) for lg in logs):
        raise TypeError("logs must be a Log or a non-empty list of Logs")
    return logs


def _check_names(valve, names):
    known = param_names(valve)
    bad = [n for n in names if n not in known]
    if bad:
        raise ValueError(f"cannot fit unknown parameter(s) {bad}; this valve has {known}"
                         + ("; add the effect first (--effects NAME)" if any("." in b for b in bad) else ""))
    if len(set(names)) != len(names):
        raise ValueError(f"parameter names repeat: {list(names)}")


def make_problem(valve, logs, names, *, offsets=True, current_cutoff_hz="auto", method=None,
                 dt_max_s: float | None = None) -> _Problem:
    """The least-squares problem of `fit` (for `residual_fn` and batching).
    method: the model's solver for every log (default `logs.fit_method` per
    log, with `dt_max_s` as its largest RK4 step when given)."""
    logs = _as_logs(logs)
    names = tuple(names)
    _check_names(valve, names)
    tr, _ = make_transform(valve, names)
    drives, ts, ys, spans, y0s, methods, hs = [], [], [], [], [], [], []
    for lg in logs:
        if lg.output != valve.output.name:
            raise ValueError(f"{lg.path}: the log's output is {lg.output!r} but the valve's is {valve.output.name!r}; "
                             "use a valve file with the matching output")
        d = log_drive(lg, cutoff_hz=current_cutoff_hz)
        drives.append(d)
        t = jnp.asarray(lg.t)
        ts.append(t)
        y = np.asarray(lg.y)
        ys.append(jnp.asarray(y))
        spans.append(jnp.asarray(float(np.percentile(y, 99.5) - np.percentile(y, 0.5)) or 1.0))  # a leaf: no recompilation per log
        y0s.append(jnp.asarray(d.current(t[0]) if d.current_driven else 0.0))
        methods.append((fit_method(lg) if dt_max_s is None else fit_method(lg, dt_max_s)) if method is None
                       else method)
        hs.append(float(lg.t[1] - lg.t[0]))
    return _Problem(valve=valve, drives=tuple(drives), ts=tuple(ts), ys=tuple(ys), spans=tuple(spans),
                    y0s=tuple(y0s), methods=tuple(methods), hs=tuple(hs), names=names,
                    n_off=len(logs) if offsets else 0, transform=tr)


def residual_fn(valve, logs, names, *, offsets=False, current_cutoff_hz="auto"):
    """theta -> stacked scaled residuals (model + offsets - measured)/span, theta
    in the fit's internal coordinates (see `Transform`; offsets appended in
    the output's unit). Returns (fn, theta_at_valve)."""
    prob = make_problem(valve, logs, names, offsets=offsets, current_cutoff_hz=current_cutoff_hz)
    th0 = np.concatenate([prob.transform.to_theta([float(get_param(valve, n)) for n in names]),
                          np.zeros(prob.n_off)])

    @jax.jit
    def fn(theta):
        return _res_and_jac(prob, theta)[0]

    return fn, th0


def model_output(valve, log: Log, current_cutoff_hz="auto"):
    """The simulated output of `valve` driven as in `log`, at log.t (numpy)."""
    from .logs import simulate_log

    return np.asarray(simulate_log(valve, log, current_cutoff_hz=current_cutoff_hz).q)


def _start_theta(prob, valve, names, guess, starts_null):
    vals = []
    for n in names:
        v = guess.get(n, starts_null.get(n, float(get_param(valve, n))))
        vals.append(v)
    return np.asarray(prob.transform.to_theta(vals))


def _multistart_points(names, base: dict, n: int, seed: int = 0):
    """Deterministic spread of starts: factors of 1/3..3 on vs, sigma0, sigma1
    (log-uniform, seeded) and 0.7..1.4 on Fc, Fs."""
    rng = np.random.default_rng(seed)
    pts = []
    for _ in range(n):
        d = dict(base)
        for nm in names:
            if nm in ("vs", "sigma0", "sigma1", "sigma2") and nm in d:
                d[nm] = d[nm] * float(np.exp(rng.uniform(np.log(1 / 3), np.log(3))))
            elif nm in ("Fc", "Fs") and nm in d:
                d[nm] = d[nm] * float(np.exp(rng.uniform(np.log(0.7), np.log(1.4))))
        if "Fs" in d and "Fc" in d and d["Fs"] < d["Fc"]:
            d["Fs"] = 1.1 * d["Fc"]
        pts.append(d)
    return pts


# ------------------------------------------------------ start scan, noise floor

SCAN_DT_S = 1e-3  # RK4 step of the start scan (s)
SCAN_D = (0.5, 2.0, 71)  # Fs - Fc scanned over these factors of the start's (log-spaced), number
SCAN_FC = (0.7, 1.4, 15)  # then Fc over these factors at the best Fs - Fc
SCAN_BATCH = 16  # simulations per vmapped call of the scan (per simulation on a 6 s log: 0.53 ms at 16, 0.42 at
# 32, 0.39 at 64; 16 wastes least on the padding of the three short scans after the first)
N_RERANK = 16  # the scan's best points simulated again on the fit's model
SCAN_SECOND_LINE = 3.0  # see scan_starts (the 1 ms model costs 1.0-1.2x the floor at the truth)
# cost / noise floor above which a fit is not "good" (multi-start, `_good`). Measured (Fc 0.12, Fs 0.25,
# 2e-5 A current and 0.03 L/min flow noise): 2.0-7.5 at the truth or the fit of 15 s logs (500 Hz, 1 kHz;
# noise in the current that drives the model moves slips, so the truth is above the floor), 10.5 at
# the best fit of a 6 s log; 62-320 in wrong slip-count minima that still fit > 90 %.
NOISE_RATIO_LIMIT = 20.0
N_RESTARTS = 2  # seeded restarts (after the scan's other minima) when the first start is not good


@eqx.filter_jit
def _scan_costs(prob: _Problem, thetas):
    """Sum of squared scaled residuals at each row of `thetas` (vmapped, primal
    only), each log's offset profiled out (the residual's mean removed) when
    the problem has offsets; inf where the model fails."""
    p = len(prob.names)

    def one(th):
        outs, bad = _model_outputs(prob, th[:p])
        c = 0.0
        for o, y, s in zip(outs, prob.ys, prob.spans):
            r = (o - y) / s
            if prob.n_off:
                r = r - jnp.mean(r)
            c = c + jnp.sum(r * r)
        return jnp.where(bad | ~jnp.isfinite(c), jnp.inf, c)

    return jax.vmap(one)(thetas)


def scan_starts(valve, logs, names, base: dict, *, offsets=True, current_cutoff_hz="auto", n_keep: int = 4,
                prob=None, method=None, dt_max_s=None):
    """Better starts for Fc, Fs by two cheap line scans of the cost (one
    vmapped batch of simulations each, RK4 at SCAN_DT_S, the other
    parameters at `base`): Fs - Fc over SCAN_D factors of the start's at the
    start's Fc, then Fc over SCAN_FC factors at the best Fs - Fc, then both
    again in finer steps (1 % in Fc, 0.5 % in Fs - Fc) around the best.

    Why: with stick-slip the output is a staircase and the cost is rough
    across Fs - Fc (which sets the slip heights and so the slip count and
    phase): on a 15 s thesis-exp log the basin of the true minimum is about
    +-3 % wide in Fs - Fc, while the loop geometry guesses it only within
    10-35 %; along Fc at the right Fs - Fc the cost is smooth. The start and
    the N_RERANK - 1 best distinct points are then simulated once more on
    the fit's model (`method`, `dt_max_s` as in `fit`) and ranked by that
    cost. Returns (starts, info): `base` with (Fc, Fs) replaced by the best
    point, then the next ones (best first, up to n_keep in all, for
    restarts); info has the scan's costs. Unchanged `[base]` when Fc or Fs
    is not fitted."""
    if "Fc" not in names or "Fs" not in names:
        return [dict(base)], {}
    fixed = {n: v for n, v in base.items() if n not in ("Fc", "Fs")}
    if prob is None:
        prob = make_problem(set_params(valve, fixed) if fixed else valve, logs, ("Fc", "Fs"), offsets=offsets,
                            current_cutoff_hz=current_cutoff_hz, dt_max_s=SCAN_DT_S)
    elif fixed:
        prob = eqx.tree_at(lambda q: q.valve, prob, set_params(prob.valve, fixed))
    fc0, fs0 = float(base["Fc"]), float(base["Fs"])
    d0 = max(fs0 - fc0, 0.05 * fc0)
    tr = prob.transform

    def costs(pts):  # in chunks of SCAN_BATCH (the last one padded): one compilation per problem structure
        th = np.stack([tr.to_theta([a, b]) for a, b in pts])
        n = th.shape[0]
        m = -(-n // SCAN_BATCH) * SCAN_BATCH
        th = np.concatenate([th, np.repeat(th[-1:], m - n, axis=0)])
        return np.concatenate([np.asarray(_scan_costs(prob, jnp.asarray(th[k:k + SCAN_BATCH])))
                               for k in range(0, m, SCAN_BATCH)])[:n]

    ds = d0 * np.exp(np.linspace(np.log(SCAN_D[0]), np.log(SCAN_D[1]), SCAN_D[2]))
    # Fs - Fc along two lines: at the start's Fc and at the start's Fs (measured on a 30 s log: the
    # geometry's Fc was 14 % low and its Fs 0.4 % off; at the start's Fc the best Fs - Fc was 19 % off,
    # a wrong valley at 29x the noise floor, while the line at the start's Fs crosses the true valley)
    # (the second line only when the first one's best costs more than SCAN_SECOND_LINE x the noise floor)
    pts_d = [(fc0, fc0 + d) for d in ds]
    c_all_d = costs([(fc0, fs0)] + pts_d)
    c_base, c_d = float(c_all_d[0]), c_all_d[1:]
    if not np.min(c_d) <= SCAN_SECOND_LINE * noise_floor(prob):
        pts_2 = [(fs0 - d, fs0) for d in ds if fs0 - d > 0.05 * fc0]
        pts_d = pts_d + pts_2
        c_d = np.concatenate([c_d, costs(pts_2)])
    kk = int(np.argmin(c_d))
    k = kk % len(ds)
    fc0 = pts_d[kk][0]  # the Fc of the best point (its line's)
    fcs = fc0 * np.exp(np.linspace(np.log(SCAN_FC[0]), np.log(SCAN_FC[1]), SCAN_FC[2]))
    c_f = costs([(f, f + ds[k]) for f in fcs])
    j = int(np.argmin(c_f))
    # refine: Fc at 1 % steps around the best, then Fs - Fc at 0.5 % steps
    fcs2 = fcs[j] * np.linspace(0.95, 1.05, 11)
    c_f2 = costs([(f, f + ds[k]) for f in fcs2])
    j2 = int(np.argmin(c_f2))
    ds2 = ds[k] * np.linspace(0.975, 1.025, 11)
    c_d2 = costs([(fcs2[j2], fcs2[j2] + d) for d in ds2])
    k2 = int(np.argmin(c_d2))
    # check: the N_RERANK best points (the start included) again on the fit's own model (its RK4
    # step): where slips are marginal the 1 ms model can be far off (measured on a 30 s log: the
    # scan's best point cost 30 at 1 ms and 248 at 2.5e-4 s, the second best 35 and 30)
    pts = [(float(base["Fc"]), fs0)] + pts_d + [(f, f + ds[k]) for f in fcs] \
        + [(f, f + ds[k]) for f in fcs2] + [(fcs2[j2], fcs2[j2] + d) for d in ds2]
    c_all = np.concatenate([[c_base], c_d, c_f, c_f2, c_d2])
    cand = []
    for i in np.argsort(c_all):
        if np.isfinite(c_all[i]) and all(abs(pts[i][0] / a - 1) > 0.005 or abs(pts[i][1] / b - 1) > 0.005
                                         for a, b in cand):
            cand.append(pts[i])
        if len(cand) == N_RERANK - 1:
            break
    b0 = (float(base["Fc"]), fs0)
    cand = [b0] + [c for c in cand if c != b0][:N_RERANK - 1]
    fine = make_problem(prob.valve, logs, ("Fc", "Fs"), offsets=offsets, current_cutoff_hz=current_cutoff_hz,
                        method=method, dt_max_s=dt_max_s)
    th = np.stack([tr.to_theta(list(c)) for c in cand])
    th = np.concatenate([th, np.repeat(th[-1:], N_RERANK - th.shape[0], axis=0)])
    c_fine = np.asarray(_scan_costs(fine, jnp.asarray(th)))[:len(cand)]
    order = [i for i in np.argsort(c_fine) if np.isfinite(c_fine[i])] or [0]
    out = [dict(base, Fc=float(cand[i][0]), Fs=float(cand[i][1])) for i in order[:max(n_keep, 1)]]
    info = {"cost_start": c_base, "d": ds, "cost_d": c_d, "Fc": fcs, "cost_Fc": c_f, "cost_best": float(c_d2[k2]),
            "candidates": cand, "cost_fine": c_fine,
            "n_sim": len(pts_d) + len(fcs) + len(fcs2) + len(ds2) + 1 + len(cand)}
    return out, info


def _noise_floor_j(prob: _Problem):
    """`noise_floor` in jnp (inside the LM loop)."""
    tot = 0.0
    for y, s in zip(prob.ys, prob.spans):
        d2 = y[2:] - 2.0 * y[1:-1] + y[:-2]
        sig = jnp.median(jnp.abs(d2 - jnp.median(d2))) / 0.6745 / math.sqrt(6.0)
        tot = tot + y.shape[0] * (sig / s) ** 2
    return tot


def noise_floor(prob: _Problem) -> float:
    """The cost (sum of squared scaled residuals) that white measurement
    noise alone would give: sum over logs of n_k (sigma_k / span_k)^2, with
    sigma_k from the median absolute second difference of the measured
    output (robust to ramps and to the few stick-slip jumps; for white noise
    var(y[k+1] - 2 y[k] + y[k-1]) = 6 sigma^2). Noise the sensor filtered
    is underestimated (the floor is then low and the fit judged worse)."""
    tot = 0.0
    for y, s in zip(prob.ys, prob.spans):
        y = np.asarray(y)
        d2 = y[2:] - 2.0 * y[1:-1] + y[:-2]
        sig = float(np.median(np.abs(d2 - np.median(d2)))) / 0.6745 / math.sqrt(6.0)
        tot += y.shape[0] * (sig / float(s)) ** 2
    return tot


def fit_stages(names) -> list[tuple]:
    """The staged order of a fit (each stage starts from the last): the
    friction levels Fc, Fs with the other model parameters (Kq, ...) first
    (the loop width and jumps determine them from any start), then effect
    parameters ("effect.param", from their start value), then vs and sigma0,
    then all. Stages that add nothing are dropped. (Fitting a 3 ms sensor lag
    together with Fc, Fs from the start was measured to end in a local minimum:
    Fc 0.076 for 0.12, tau 61 ms, fit 96 %.)"""
    names = tuple(names)
    first = {n for n in names if n in ("Fc", "Fs") or (n not in LUGRE and "." not in n)}
    effects = first | {n for n in names if "." in n}
    second = effects | {n for n in names if n in ("vs", "sigma0")}
    out = []
    for st in (first, effects, second, set(names)):
        t = tuple(n for n in names if n in st)
        if t and (not out or len(t) > len(out[-1])):
            out.append(t)
    return out


def fit(valve, logs, params=LUGRE, *, offsets=True, multistart=None, max_iter: int = 60, joint=None,
        guess: bool = True, ftol: float = 1e-6, xtol: float = 1e-8, gtol: float = 1e-10,
        current_cutoff_hz="auto", min_fit_pct: float = 90.0,
        smoothing_s=(), staged: bool = True, se_tol: float = 0.05, method=None,
        drive_noise: bool = True, scan: bool = True, dt_max_s: float | None = None) -> FitResult:
    """Fit `params` (flat names, effect parameters as "effect.param") of
    `valve` to one log or jointly to several logs of one valve (shared
    physics, a per-log output offset when `offsets`).

    The start comes from the loop geometry (`initial_guess`) when `guess`,
    else from `valve`; scan: then Fc, Fs from two line scans of the cost
    (`scan_starts`). staged: fit in the stages of `fit_stages` (Fc, Fs
    and non-LuGre parameters; + vs, sigma0; all), each from the last.
    multistart: None = extra starts only when the first is not good (`_good`:
    not converged, fit below `min_fit_pct`, or cost above NOISE_RATIO_LIMIT
    times the noise floor estimated from the data, `noise_floor`): the scan's
    other local minima, then seeded points; an int = that many extra seeded
    starts always; 0 = never. The best start wins. `joint` is accepted for
    symmetry with the CLI (a list of logs is always joint). A stage stops
    when the relative cost reduction is below ftol, the step below xtol
    (internal coordinates) or below `se_tol` standard errors (Gauss-Newton metric).
    method: the solver of the model (default `logs.fit_method`, fixed-step RK4,
    with `dt_max_s` as its largest step when given).
    drive_noise: add the covariance caused by noise in the measured current
    (`drive_noise_covariance`) to the standard errors.

    smoothing_s (continuation, off by default; measured not to help the
    6-parameter fit): first match model and data both averaged over these
    windows (s, widest first), then the raw outputs.
    """
    t_start = _time.perf_counter()
    logs = _as_logs(logs)
    names = tuple(params)
    pk = dict(offsets=offsets, current_cutoff_hz=current_cutoff_hz, method=method, dt_max_s=dt_max_s)
    prob = make_problem(valve, logs, names, **pk)
    _, starts_null = make_transform(valve, names)
    g0 = initial_guess(valve, logs, names) if guess else {}
    base = {n: g0.get(n, starts_null.get(n, float(get_param(valve, n)))) for n in names}
    sk = dict(offsets=offsets, current_cutoff_hz=current_cutoff_hz, method=method, dt_max_s=dt_max_s)
    scanned = scan_starts(valve, logs, names, base, **sk)[0] if scan else [base]
    starts = scanned[:1]
    if isinstance(multistart, int) and multistart > 0:
        starts += _multistart_points(names, starts[0], multistart)
    stages = fit_stages(names) if staged else [names]
    sub = {}  # stage names -> problem (built once; its valve is replaced per start)
    for st in stages[:-1]:
        sub[st] = make_problem(valve, logs, st, **pk)
    sub[names] = prob

    def solve(pr, th):
        n_it = 0
        st = None
        for w in tuple(smoothing_s) + (0.0,):
            pw = eqx.tree_at(lambda q: q.smooth_s, pr, jnp.asarray(float(w)))
            st = _lm_solve(pw, th, int(max_iter), float(ftol), float(xtol), float(gtol), float(se_tol))
            n_it += int(st.it)
            if np.isfinite(float(st.cost)):
                th = st.theta
        return st, n_it

    def run(d):
        d = dict(d)
        offs = np.zeros(prob.n_off)
        n_it, st = 0, None
        for names_k in stages:
            fixed = {n: v for n, v in d.items() if n not in names_k}
            pr = sub[names_k]
            if fixed:
                pr = eqx.tree_at(lambda q: q.valve, pr, set_params(prob.valve, fixed))
            th = jnp.asarray(np.concatenate([pr.transform.to_theta([d[n] for n in names_k]), offs]))
            st, it = solve(pr, th)
            n_it += it
            if not np.isfinite(float(st.cost)):
                break
            ph = sub[names_k].transform.to_phys(np.asarray(st.theta[:len(names_k)]))
            d.update({n: float(ph[k]) for k, n in enumerate(names_k)})
            offs = np.asarray(st.theta[len(names_k):])
        return eqx.tree_at(lambda x: x.it, st, jnp.asarray(n_it))

    def cost_of(s):
        return float(s.cost) if np.isfinite(float(s.cost)) else np.inf

    results = [run(d) for d in starts]
    best = min(results, key=cost_of)
    if multistart is None and not _good(best, prob, min_fit_pct):
        others = scanned[1:] if scan else scan_starts(valve, logs, names, base, **sk)[0]
        for d in others + _multistart_points(names, starts[0], N_RESTARTS):
            results.append(run(d))
            best = min(results, key=cost_of)
            if _good(best, prob, min_fit_pct):
                break
    return _finish(prob, logs, names, best, len(results), base, t_start, max_iter, current_cutoff_hz, drive_noise)


def _fit_pct_from_state(s, prob):
    r = np.asarray(s.r)
    out, k0 = [], 0
    for y, sp in zip(prob.ys, prob.spans):
        n = y.shape[0]
        rk = r[k0:k0 + n] * sp
        yk = np.asarray(y)
        out.append(100.0 * (1.0 - np.linalg.norm(rk) / max(np.linalg.norm(yk - yk.mean()), 1e-300)))
        k0 += n
    return out


def _good(s, prob, min_fit_pct, noise_ratio: float | None = None):
    """Converged, fit % >= min_fit_pct in every log, and cost <= noise_ratio
    (default NOISE_RATIO_LIMIT) times the noise floor (`noise_floor`)."""
    c = int(s.code)
    lim = NOISE_RATIO_LIMIT if noise_ratio is None else noise_ratio
    return c in CONVERGED_CODES and np.isfinite(float(s.cost)) and min(_fit_pct_from_state(s, prob)) >= min_fit_pct \
        and float(s.cost) <= lim * noise_floor(prob)


def andrews_bandwidth(G) -> float:
    """Andrews (1991) data-driven Bartlett bandwidth (lags) from the scores G
    (n x m): an AR(1) fitted to each score column, bw = 1.1447 (alpha n)^(1/3)."""
    G = np.asarray(G)
    n = G.shape[0]
    num = den = 0.0
    for a in range(G.shape[1]):
        g = G[:, a] - G[:, a].mean()
        d = float(g[:-1] @ g[:-1])
        if d <= 0:
            continue
        rho = float(np.clip((g[1:] @ g[:-1]) / d, -0.99, 0.99))
        s2 = float(np.mean((g[1:] - rho * g[:-1]) ** 2))
        num += 4 * rho ** 2 * s2 ** 2 / ((1 - rho) ** 6 * (1 + rho) ** 2)
        den += s2 ** 2 / (1 - rho) ** 4
    alpha = num / den if den > 0 else 0.0
    return float(min(1.1447 * (alpha * n) ** (1.0 / 3.0), n / 4.0))


def long_run_scores(G, bw: float):
    """Bartlett-kernel long-run covariance sum_l w_l (G_t G_{t-l}^T + ...), w_l = 1 - l/(bw+1)."""
    G = np.asarray(G)
    S = G.T @ G
    for lag in range(1, min(int(bw), G.shape[0] - 1) + 1):
        C = G[lag:].T @ G[:-lag]
        S = S + (1.0 - lag / (bw + 1.0)) * (C + C.T)
    return S


def _inv_psd(H, rcond=1e-13):
    """Inverse of a symmetric PSD matrix on column-equilibrated scale; directions
    with eigenvalues below rcond * max get a huge (not a zero) variance."""
    d = np.sqrt(np.maximum(np.diag(H), 1e-300))
    Hn = H / np.outer(d, d)
    w, V = np.linalg.eigh(Hn)
    w = np.maximum(w, rcond * max(float(w.max()), 1e-300))
    return (V / w) @ V.T / np.outer(d, d)


def hac_covariance(J, r, lags=None, segments=None):
    """Newey-West sandwich covariance of least-squares estimates: H^-1 S H^-1
    with H = J^T J and S the long-run covariance of the scores J_t r_t
    (Bartlett kernel). lags: an int, or None for Andrews' data-driven
    bandwidth; segments: (start, stop) rows of independent logs, whose long-run
    covariances add (default: one)."""
    J = np.asarray(J)
    r = np.asarray(r)
    G = J * r[:, None]
    segments = segments or [(0, G.shape[0])]
    S = 0.0
    for a, b in segments:
        bw = andrews_bandwidth(G[a:b]) if lags is None else float(lags)
        S = S + long_run_scores(G[a:b], bw)
    Hi = _inv_psd(J.T @ J)
    return Hi @ S @ Hi


@eqx.filter_jit
def _res_and_jac_phys(prob: _Problem, p, offs):
    """Scaled residuals and their Jacobian in physical coordinates: d r / d p
    (parameter units) and d r / d offset (output units), also at a bound."""

    def f(pp):
        vl = set_params(prob.valve, {n: pp[k] for k, n in enumerate(prob.names)})
        outs = []
        for d, t, y0, mth, h in zip(prob.drives, prob.ts, prob.y0s, prob.methods, prob.hs):
            sol = _simulate(vl, d, t, vl.init_state(i0=y0) if d.current_driven else vl.init_state(), mth,
                            "forward", h)
            outs.append(sol.q)
        q = jnp.concatenate([o / s for o, s in zip(outs, prob.spans)])
        return q, q

    Jp, q = jax.jacfwd(f, has_aux=True)(p)
    r = q - jnp.concatenate([y / s for y, s in zip(prob.ys, prob.spans)])
    if prob.n_off:
        E = _offset_matrix(prob)
        r = r + E @ offs
        Jp = jnp.concatenate([Jp, E], axis=1)
    return r, Jp


def _drive_q(prob: _Problem, k: int, p):
    """coef -> log k's model output / span, the drive's current spline coefficients as input."""
    vl = set_params(prob.valve, {n: p[j] for j, n in enumerate(prob.names)})
    d0, t, mth, h = prob.drives[k], prob.ts[k], prob.methods[k], prob.hs[k]

    def q_of(coef):
        d = eqx.tree_at(lambda dd: dd.cur.coef, d0, coef)
        sol = _simulate(vl, d, t, vl.init_state(i0=d.current(t[0])), mth, "forward", h)
        return sol.q / prob.spans[k]

    return q_of, d0.cur.coef


@eqx.filter_jit
def _drive_jvps(prob: _Problem, k: int, p, coef_tangents):
    """d q_k / d (current spline coefficients) applied to each tangent (rows:
    draws), log k's model output divided by its span: shape (draws, n_k)."""
    q_of, c0 = _drive_q(prob, k, p)
    return jax.vmap(lambda tc: jax.jvp(q_of, (c0,), (tc,))[1])(coef_tangents)


@eqx.filter_jit
def _drive_vjps(prob: _Problem, k: int, p, cotangents):
    """(d q_k / d coefficients)^T applied to each row of `cotangents` (n_k
    values each: the Jacobian's columns), shape (rows, *coef.shape)."""
    q_of, c0 = _drive_q(prob, k, p)
    _, vjp = jax.vjp(q_of, c0)
    return jax.vmap(lambda ct: vjp(ct)[0])(cotangents)


def drive_noise_covariance(prob: _Problem, logs, p, Jph, *, n_draws: int = 16, seed: int = 0,
                           current_cutoff_hz="auto"):
    """Covariance of the estimates caused by noise in the measured current
    that drives the model (errors in variables), by linearised Monte Carlo:
    white noise of the std found in the logged current (`current_noise_std`)
    goes through the drive's processing (`current_spline`) to spline
    coefficients c, its effect on the model output is dq = (dq/dc) c, and
    dtheta = -(J^T J)^-1 J^T dq; cov = mean(dtheta dtheta^T). J^T dq =
    W^T c with W = (dq/dc)^T J from one reverse pass per parameter (the fixed-
    step model; forward tangents per draw otherwise), so draws cost only their
    filtering (measured, 16 draws: 6 s log 110 -> 47 ms; 30 s log ~300 ms
    either way, its reverse pass dominating; the std of the drive term moved
    < 10 % from 16 to 256 draws). The residuals hide most of this (a late
    slip looks like a larger Fs), so the sandwich covariances miss it. Zero
    for voltage-driven logs."""
    from .logs import current_noise_std, current_spline
    from .solve import FixedStep

    m = Jph.shape[1]
    cov = np.zeros((m, m))
    Hi = _inv_psd(Jph.T @ Jph)
    k0 = 0
    for k, lg in enumerate(logs):
        nk = int(prob.ys[k].shape[0])
        sd = current_noise_std(lg) if prob.drives[k].current_driven else 0.0
        if sd > 0:
            rng = np.random.default_rng(seed + k)
            C = np.asarray(current_spline(lg, rng.normal(0.0, sd, (lg.n, n_draws)), current_cutoff_hz).coef)
            Jk = Jph[k0:k0 + nk]
            if isinstance(prob.methods[k], FixedStep):
                W = np.asarray(_drive_vjps(prob, k, jnp.asarray(p), jnp.asarray(Jk.T)))  # (m, *coef)
                G = np.tensordot(W, C, axes=(tuple(range(1, W.ndim)), tuple(range(C.ndim - 1))))  # (m, draws)
            else:
                dq = np.asarray(_drive_jvps(prob, k, jnp.asarray(p), jnp.asarray(np.moveaxis(C, -1, 0))))
                G = Jk.T @ dq.T
            if np.all(np.isfinite(G)):
                dth = -(Hi @ G).T
                cov += dth.T @ dth / n_draws
        k0 += nk
    return cov


def _finish(prob, logs, names, s, n_starts, initial, t_start, max_iter, cutoff_hz="auto", drive_noise=True) -> FitResult:
    p = len(names)
    theta = np.asarray(s.theta)
    J = np.asarray(s.J)
    r = np.asarray(s.r)
    n = r.shape[0]
    m = theta.shape[0]
    code = int(s.code)
    converged = code in CONVERGED_CODES
    tr = prob.transform
    phys, dpd = tr.to_phys(theta[:p]), tr.dphys_dtheta(theta[:p])
    sig = scipy.special.expit(theta[:p])
    at_bound = (sig < 1e-6) | (sig > 1 - 1e-6)
    # Jacobian in physical units (parameters, then offsets in output units): a parameter at
    # its bound keeps its column, so its correlation with the others inflates their errors
    offs_span = theta[p:]
    if np.any(at_bound) and np.all(np.isfinite(r)):
        _, Jph = _res_and_jac_phys(prob, jnp.asarray(phys), jnp.asarray(offs_span))
        Jph = np.asarray(Jph)
    else:
        D = np.concatenate([dpd, np.ones(prob.n_off)])  # offsets are in output units already
        Jph = J / np.where(D == 0, 1e-300, D)
    cost_scaled = float(np.sum(r * r)) if np.all(np.isfinite(r)) else float("nan")
    s2 = cost_scaled / max(n - m, 1)
    ok = np.all(np.isfinite(Jph)) and np.isfinite(s2)
    H = Jph.T @ Jph if ok else None
    cov_iid_p = s2 * _inv_psd(H) if ok else np.full((m, m), np.nan)
    segs, k0 = [], 0
    for y in prob.ys:
        segs.append((k0, k0 + y.shape[0]))
        k0 += y.shape[0]
    cov_hac_p = hac_covariance(Jph, r, None, segs) if ok else np.full((m, m), np.nan)
    cov_drive = drive_noise_covariance(prob, logs, phys, Jph, current_cutoff_hz=cutoff_hz) if ok and drive_noise \
        else np.zeros((m, m))
    cov_hac_p = cov_hac_p + cov_drive
    cov_iid_p = cov_iid_p + cov_drive
    se_iid = np.sqrt(np.maximum(np.diag(cov_iid_p), 0))
    se_hac = np.sqrt(np.maximum(np.diag(cov_hac_p), 0))
    se = np.maximum(se_iid, se_hac)
    # the larger of the two, as a covariance: HAC correlations with the larger variances
    c_hac = cov_hac_p / np.outer(np.maximum(se_hac, 1e-300), np.maximum(se_hac, 1e-300))
    cov = c_hac * np.outer(se, se)
    sd = np.sqrt(np.maximum(np.diag(cov), 1e-300))
    corr = (cov / np.outer(sd, sd))[:p, :p]
    values = {nm: float(phys[k]) for k, nm in enumerate(names)}
    stderr = {nm: float(se[k]) for k, nm in enumerate(names)}
    rel = {nm: float(se[k] / max(abs(phys[k]), 1e-300)) for k, nm in enumerate(names)}
    ident, advice = {}, []
    for k, nm in enumerate(names):
        okk = np.isfinite(rel[nm]) and rel[nm] <= REL_SE_LIMIT and not at_bound[k]
        ident[nm] = bool(okk)
        if not okk:
            why = "it sits at its bound" if at_bound[k] else f"relative standard error {rel[nm]:.2g}"
            advice.append(f"{nm} is not identifiable from these logs ({why}); to determine it, record "
                          f"{ADVICE.get(nm, 'a test that excites it')}")
    # errors of the identifiable ones if the others were known (conditional), for comparison
    se_cond = dict(stderr)
    bad = [k for k in range(p) if not ident[names[k]]]
    keep = [k for k in range(m) if k not in bad]
    if bad and ok and keep:
        Jk = Jph[:, keep]
        ck = np.sqrt(np.maximum(np.diag(np.maximum(s2 * _inv_psd(Jk.T @ Jk),
                                                   hac_covariance(Jk, r, None, segs))), 0))
        for j, k in enumerate(keep):
            if k < p:
                se_cond[names[k]] = float(ck[j])
        good = [names[k] for k in range(p) if ident[names[k]]]
        if good:
            advice.append(f"the standard errors of {', '.join(good)} include the uncertainty of "
                          f"{', '.join(names[k] for k in bad)} (marginal); `stderr_conditional` gives them as if "
                          "those were known")
    fixed = [nm for nm in LUGRE if nm not in names and nm in param_names(prob.valve)]
    if fixed:
        advice.append(f"all standard errors are conditional on the fixed {', '.join(fixed)}")
    for a in range(p):
        for b in range(a + 1, p):
            if abs(corr[a, b]) > 0.98 and ident[names[a]] and ident[names[b]]:
                advice.append(f"{names[a]} and {names[b]} are strongly correlated ({corr[a, b]:+.3f}); "
                              "their combination is better determined than either")
    vl = set_params(prob.valve, values)
    fitp, nrmse, resid, ymod, hm, hmod, offs, offs_se = [], [], [], [], [], [], [], []
    k0 = 0
    total_cost = 0.0
    for j, (lg, y, sp) in enumerate(zip(logs, prob.ys, prob.spans)):
        nk = y.shape[0]
        rk = r[k0:k0 + nk] * sp  # model + offset - measured
        k0 += nk
        yk = np.asarray(y)
        e = -rk
        resid.append(e)
        off = float(theta[p + j]) if prob.n_off else 0.0  # output units (r = (model + off - y)/span)
        offs.append(off)
        offs_se.append(float(se[p + j]) if prob.n_off else 0.0)
        ym = yk + rk - off  # the model without the offset
        ymod.append(ym)
        nr = float(np.linalg.norm(rk) / max(np.linalg.norm(yk - yk.mean()), 1e-300))
        nrmse.append(nr)
        fitp.append(100.0 * (1.0 - nr))
        total_cost += float(np.sum(rk * rk))
        hm.append(_hyst(lg, yk - off))
        hmod.append(_hyst(lg, ym))
    sigma = float(math.sqrt(s2) * prob.spans[0])
    bic = float(n * math.log(max(total_cost, 1e-300) / n) + m * math.log(n))
    msg = LM_CODES.get(code, "running")
    if not converged:
        msg = "did not converge: " + msg + " (try --fit with fewer parameters, a better --valve start, or more logs)"
    return FitResult(valve=vl, names=names, values=values, stderr=stderr, corr=corr, fit_pct=fitp, nrmse=nrmse,
                     residuals=resid, y_model=ymod, sigma=sigma, n_data=int(n), cost=total_cost,
                     converged=converged, message=msg, n_iter=int(s.it), identifiable=ident, advice=advice,
                     hysteresis_measured=hm, hysteresis_model=hmod, bic=bic, offsets=offs, offsets_stderr=offs_se,
                     stderr_iid={nm: float(se_iid[k]) for k, nm in enumerate(names)},
                     stderr_hac={nm: float(se_hac[k]) for k, nm in enumerate(names)}, rel_stderr=rel,
                     initial=dict(initial), n_starts=int(n_starts), time_s=_time.perf_counter() - t_start,
                     log_paths=[lg.path for lg in logs], stderr_conditional=se_cond)


def _corr_lags(r, max_lags: int = 200):
    """Newey-West lags: where the residual autocorrelation first drops below 0.1 (times 2)."""
    r = np.asarray(r) - np.mean(r)
    n = r.shape[0]
    if n < 10:
        return 0
    f = np.fft.rfft(r, 2 * n)
    ac = np.fft.irfft(f * np.conj(f))[:n]
    ac = ac / max(ac[0], 1e-300)
    below = np.flatnonzero(ac[: max_lags + 1] < 0.1)
    lag = int(below[0]) if below.size else max_lags
    return min(2 * lag, max_lags, n - 1)


def _hyst(lg: Log, y):
    """Hysteresis (% of span) of an output over the log's command, the output
    low-passed at 20 Hz (the thesis's processing) and averaged over the dither period."""
    try:
        yy = np.asarray(y)
        if lg.fs > 80:
            yy = lowpass(yy, lg.fs, 20.0)
        u = lowpass(np.asarray(lg.u), lg.fs, 5.0) if lg.fs > 20 else np.asarray(lg.u)
        return float(metrics.hysteresis_pct(np.asarray(lg.t), u, yy, lg.dither_period))
    except Exception:
        return float("nan")
