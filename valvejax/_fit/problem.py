"""The one least-squares problem of valvejax: output error over one or
several logs, with bounds by reparametrisation and per-log offsets.

    r_k(theta) = (y_model,k(theta) + o_k - y_k) / span_k

with o_k an optional per-log sensor offset (a nuisance term). Parameters are
reparametrised onto R by their physical bounds (`BOUNDS` in `_model/params.py`,
an effect's `bounds`): log-scale sigmoid for positive bounds, `hi
sigmoid(theta)` when the lower bound is 0, linear sigmoid otherwise. The model
is driven by the measured current referenced to the command
(`preprocess.filter_current`) or by the voltage, and integrated by fixed-step
RK4 (`STEP_POLICY.for_fit`). `fit`, `fit_many`, the diagnosis's refits and
the joint fit all solve this problem with `lm.lm_solve`.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import scipy.special

from .. import _metrics as metrics
from .._exported import exported_jit
from .._custom_types import Array, Float
from .._data.filters import noise_std
from .._data.log import Log, as_logs, check_output_moves
from .._data.preprocess import AutoCutoff, Cutoff, as_cutoff, log_drive, simulate_log
from .._jit_cache import dynamic
from .._model.params import BOUNDS, get_param, param_names, set_params
from .._model.valve import Valve
from .._solve.methods import STEP_POLICY
from .._solve.simulate import integrate
from .least_squares import AbstractLeastSquares

# Bounds of effect parameters not in BOUNDS: (lower, upper, start when the valve
# holds the null value). Effects may instead define a ClassVar
# `bounds = {"param": (lo, hi)}` and `guess = {"param": value}`.
EFFECT_BOUNDS = {"sensor_lag.tau": (0.0, 1.0, 2e-3)}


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


# Fs / Fc: when a fit names both, Fc is fitted as Fs / ratio with the ratio on
# this log-range (a static-friction level at or above the sliding one, eq. 6;
# wider than the global phase's 1.05-3, `GlobalRange.Fs_over_Fc`). Without it
# a log that determines Fs but not Fc lets Fc run to its bound, 1e-5 N or 100 N
# (experiments/results/identify_study.md, before this change).
FS_OVER_FC_BOUNDS = (1.0, 10.0)


class Transform(eqx.Module):
    """theta (R^p) <-> physical values, per parameter: kind 0 log-sigmoid on
    [lo, hi] (lo > 0), 1 hi*sigmoid (lo == 0), 2 linear sigmoid on [lo, hi],
    3 a ratio: the value of another parameter divided by a log-sigmoid on
    [lo, hi] (Fc = Fs / (Fs/Fc), `FS_OVER_FC_BOUNDS`). `ratios`: the (kind-3
    index, referenced index) pairs (static); a referenced parameter is not
    itself of kind 3."""

    kind: np.ndarray
    lo: np.ndarray
    hi: np.ndarray
    ratios: tuple = eqx.field(static=True, default=())

    @property
    def coupled(self) -> bool:
        """Whether a value depends on another parameter's coordinate (kind 3)."""
        return bool(self.ratios)

    def to_phys(self, th):
        """Physical values at theta (NumPy in, NumPy out; jnp for JAX arrays and tracers)."""
        xp = metrics._xp(th)
        th = xp.asarray(th, dtype=float)
        s = jax.nn.sigmoid(th) if xp is jnp else scipy.special.expit(th)  # (stable, and so are their derivatives)
        lo, hi = xp.asarray(self.lo, dtype=float), xp.asarray(self.hi, dtype=float)
        llo, lhi = xp.log(xp.maximum(lo, 1e-300)), xp.log(xp.maximum(hi, 1e-300))
        p_log = xp.exp(llo + (lhi - llo) * s)
        kind = self.kind
        base = xp.where((kind == 0) | (kind == 3), p_log, xp.where(kind == 1, hi * s, lo + (hi - lo) * s))
        for i, j in self.ratios:
            v = base[..., j] / base[..., i]
            base = base.at[..., i].set(v) if xp is jnp else np.concatenate(
                [base[..., :i], v[..., None], base[..., i + 1:]], axis=-1)
        return base

    def dphys_dtheta(self, th):
        """d phys / d theta (NumPy): elementwise for kinds 0-2, a (p, p) matrix
        (row: value, column: coordinate) when the transform is `coupled`."""
        th = np.asarray(th, dtype=float)
        s = scipy.special.expit(th)
        lo, hi = np.asarray(self.lo, float), np.asarray(self.hi, float)
        kind = np.asarray(self.kind)
        ds = s * (1.0 - s)
        span_log = np.log(np.maximum(hi, 1e-300)) - np.log(np.maximum(lo, 1e-300))
        phys = self.to_phys(th)
        d = np.where((kind == 0), phys * span_log * ds,
                     np.where(kind == 1, hi * ds, np.where(kind == 3, -phys * span_log * ds, (hi - lo) * ds)))
        if not self.coupled:
            return d
        D = np.diag(d)
        for i, j in self.ratios:
            D[i, j] = phys[i] / phys[j] * d[j]
        return D

    def rel_step(self, th, rel):
        """The step in theta that changes each parameter by about the fraction
        `rel` of its value (log kinds and ratios) or of its range (linear kind), at most 1."""
        s = jax.nn.sigmoid(th)
        lo, hi = jnp.asarray(self.lo, dtype=float), jnp.asarray(self.hi, dtype=float)
        kind = self.kind  # (traced under jit)
        span_log = jnp.log(jnp.maximum(hi, 1e-300)) - jnp.log(jnp.maximum(lo, 1e-300))
        g = jnp.where((kind == 0) | (kind == 3), span_log * s * (1.0 - s),
                      jnp.where(kind == 1, 1.0 - s, s * (1.0 - s)))
        return jnp.minimum(1.0, rel / jnp.maximum(g, 1e-12))

    def to_theta(self, p):
        """Theta at physical values `p` (NumPy; values outside the bounds are clipped onto them)."""
        p = np.asarray(p, dtype=float)
        lo, hi, kind = np.asarray(self.lo), np.asarray(self.hi), np.asarray(self.kind)
        if self.ratios:  # the ratio's own value: ref / value
            p = p.copy()
            for i, j in self.ratios:
                p[..., i] = p[..., j] / np.maximum(p[..., i], 1e-300)
        eps = 1e-9
        with np.errstate(divide="ignore", invalid="ignore"):
            s_log = (np.log(np.clip(p, lo * (1 + eps), hi * (1 - eps))) - np.log(np.maximum(lo, 1e-300))) / \
                (np.log(hi) - np.log(np.maximum(lo, 1e-300)))
            s_zero = np.clip(p, hi * 1e-12, hi * (1 - eps)) / hi
            s_lin = (np.clip(p, lo + eps * (hi - lo), hi - eps * (hi - lo)) - lo) / (hi - lo)
        s = np.where((kind == 0) | (kind == 3), s_log, np.where(kind == 1, s_zero, s_lin))
        s = np.clip(s, 1e-12, 1 - 1e-12)
        return np.log(s) - np.log1p(-s)

    def bound_text(self, k: int, names, low: bool = True) -> str:
        """How parameter k sits at its bound (`low`: the lower one), in words (for the status)."""
        for i, j in self.ratios:
            if i == k:  # Fc = Fs / ratio: its lower ratio bound is the upper bound of Fc
                r = float(self.lo[k] if low else self.hi[k])
                return f"{names[k]} (at {names[j]}/{names[k]} = {r:g})"
        return names[k]


def make_transform(valve, names) -> tuple[Transform, dict]:
    """The transform of `names` (their `bounds_of`; Fc as Fs / ratio when both
    Fc and Fs are named) and the start values of parameters whose value in
    `valve` is outside their bounds (an effect at its null value)."""
    names = tuple(names)
    kinds, los, his, ratios, starts = [], [], [], [], {}
    for n in names:
        lo, hi, start = bounds_of(valve, n)
        ratio = n == "Fc" and "Fs" in names
        if ratio:
            lo, hi = FS_OVER_FC_BOUNDS
        kinds.append(3 if ratio else 0 if lo > 0 else 1 if lo == 0 else 2)
        los.append(lo)
        his.append(hi)
        if ratio:
            ratios.append((names.index(n), names.index("Fs")))
        v = float(get_param(valve, n))
        if start is not None and not (lo < v < hi):
            starts[n] = float(start)
    return Transform(np.asarray(kinds), np.asarray(los, float), np.asarray(his, float),
                     tuple(ratios)), starts



class FitProblem(AbstractLeastSquares):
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
    sigmas: tuple = ()  # the measurement noise std of each log (output unit, `filters.noise_std`)
    smooth_s: jnp.ndarray = 0.0  # moving-average window (s) on model and data (continuation), when `smoothed`
    smoothed: bool = eqx.field(static=True, default=False)  # the program holds the moving average (`windowed`);
    # False: outputs compared raw, and no average compiled (benchmarks/results/bench_lm_program.md)
    progress: bool = eqx.field(static=True, default=False)  # report every LM iteration (`lm.progress_to`)
    jac_rel_step: float = eqx.field(static=True, default=0.0)  # 0: forward-mode Jacobian; > 0: secant (see
    # `residual_and_jacobian`)
    weights: tuple = ()  # per log, 1 on its samples and 0 on the samples padded after them (`pad_problem`);
    # () when nothing is padded

    def residual(self, theta):
        return residual(self, theta)

    def residual_and_jacobian(self, theta):
        return residual_and_jacobian(self, theta)

    def noise_floor(self):
        return noise_floor_jnp(self)

    def n_data(self, r):
        return r.shape[0] if not self.weights else sum(jnp.sum(w) for w in self.weights)

    def row_weights(self):
        """The weights of the stacked residual rows (1 where a log has data, 0 where it is padded), or None."""
        return jnp.concatenate(self.weights) if self.weights else None


def simulate_solutions(prob: FitProblem, values: dict, methods=None) -> list:
    """The `Solution` of every log with the named parameters of `prob.valve`
    set to `values` (physical units; any names, traceable); `methods`
    replaces the problem's solver per log (e.g. a finer step)."""
    vl = set_params(prob.valve, values)
    methods = prob.methods if methods is None else methods
    return [integrate(vl, d, t, vl.init_state(i0=y0) if d.current_driven else vl.init_state(), m, "forward", h)
            for d, t, y0, m, h in zip(prob.drives, prob.ts, prob.y0s, methods, prob.hs)]


def simulate_outputs(prob: FitProblem, values: dict):
    """Simulated outputs of every log (`simulate_solutions`) and a failure flag."""
    sols = simulate_solutions(prob, values)
    bad = jnp.asarray(False)
    for sol in sols:
        bad = bad | (sol.status != 0)
    return tuple(sol.q for sol in sols), bad


def model_outputs(prob: FitProblem, th):
    """Simulated outputs of every log at the fit coordinates `th` of `prob.names`."""
    p = prob.transform.to_phys(th)
    return simulate_outputs(prob, {n: p[k] for k, n in enumerate(prob.names)})


def windowed(prob: FitProblem, w: float, *, smoothed: bool | None = None) -> FitProblem:
    """`prob` with the continuation window `w` (s; 0: the raw outputs).
    `smoothed` (default: `w` > 0) puts the moving average in the compiled
    program; the runs of one continuation (its windows, then 0) pass True, so
    that they share one program. Without it (`smoothed` False) the window is
    ignored."""
    smoothed = w > 0 if smoothed is None else smoothed
    return dataclasses.replace(prob, smooth_s=jnp.asarray(float(w)), smoothed=bool(smoothed))


def smoother(prob):
    if not prob.smoothed:  # static: no moving average in the program
        return lambda t, y: y
    w = jnp.asarray(prob.smooth_s)

    def sm(t, y):
        return jnp.where(w > 0, metrics.period_average(t, y, jnp.where(w > 0, w, 1.0)), y)

    return sm


def offset_matrix(prob):
    cols = []
    for k, (y, s) in enumerate(zip(prob.ys, prob.spans)):
        col = 1.0 / s if not prob.weights else prob.weights[k] / s
        cols.append(jnp.zeros((y.shape[0], prob.n_off)).at[:, k].set(col))
    return jnp.concatenate(cols)


def residual(prob: FitProblem, theta):
    """Scaled residual vector (model + offset - measured)/span (primal only)."""
    p = len(prob.names)
    sm = smoother(prob)
    outs, bad = model_outputs(prob, theta[:p])
    r = jnp.concatenate([(sm(t, o) - sm(t, y)) / s for t, o, y, s in zip(prob.ts, outs, prob.ys, prob.spans)])
    if prob.n_off:
        r = r + offset_matrix(prob) @ theta[p:]
    if prob.weights:
        r = r * prob.row_weights()
    return jnp.where(bad, jnp.nan, r)


def profiled_cost(prob: FitProblem, th):
    """The cost (sum of squared scaled residuals, the problem's `smooth_s`
    window applied when `smoothed`) at the fit coordinates `th` of `prob.names`, with each
    log's offset profiled out (set to its least-squares value, the residual's
    mean) when the problem fits offsets; +inf where the simulation fails."""
    p = len(prob.names)
    outs, bad = model_outputs(prob, th[:p])
    w = jnp.asarray(prob.smooth_s)
    c = 0.0
    for k, (t, o, y, s) in enumerate(zip(prob.ts, outs, prob.ys, prob.spans)):
        r = (o - y) / s
        if prob.smoothed:
            r = jnp.where(w > 0, metrics.period_average(t, r, jnp.where(w > 0, w, 1.0)), r)
        if prob.weights:  # a padded log: its padded samples count for nothing
            wk = prob.weights[k]
            r = (r - (jnp.sum(wk * r) / jnp.sum(wk) if prob.n_off else 0.0)) * wk
        elif prob.n_off:
            r = r - jnp.mean(r)
        c = c + jnp.sum(r * r)
    return jnp.where(bad | ~jnp.isfinite(c), jnp.inf, c)


@exported_jit
def profiled_costs(prob: FitProblem, thetas):
    """`profiled_cost` vmapped over the rows of `thetas` (points x parameters)."""
    return jax.vmap(lambda th: profiled_cost(prob, th))(thetas)


def residual_and_jacobian(prob: FitProblem, theta):
    """Scaled residual vector (model + offset - measured)/span and its Jacobian
    in the fit coordinates (offsets last): forward mode, or central
    differences over +-`prob.jac_rel_step` of each parameter when that is > 0."""
    p = len(prob.names)
    sm = smoother(prob)

    wr = prob.row_weights()

    def f(th):
        outs, bad = model_outputs(prob, th)
        q = jnp.concatenate([sm(t, o) / s for t, o, s in zip(prob.ts, outs, prob.spans)])
        if wr is not None:  # padded samples: zero rows
            q = q * wr
        return q, (q, bad)

    if prob.jac_rel_step > 0:
        # secant Jacobian: central differences over +-jac_rel_step of each parameter. Through stick-slip
        # the forward-mode tangents can grow without bound (each slip amplifies them and sticking does not
        # reset them), so the exact derivative of the discrete model says nothing about the cost a few %
        # away; the secant one does
        h = prob.transform.rel_step(theta[:p], prob.jac_rel_step)
        E = jnp.diag(h)
        Q = jax.vmap(lambda th: f(th)[0])(jnp.concatenate([theta[:p] + E, theta[:p] - E]))
        Jp = ((Q[:p] - Q[p:]) / (2.0 * h[:, None])).T
        q, bad = f(theta[:p])[1]
    else:
        Jp, (q, bad) = jax.jacfwd(f, has_aux=True)(theta[:p])
    r = q - jnp.concatenate([sm(t, y) / s for t, y, s in zip(prob.ts, prob.ys, prob.spans)]) * (
        1.0 if wr is None else wr)
    J = Jp
    if prob.n_off:
        E = offset_matrix(prob)
        r = r + E @ theta[p:]
        J = jnp.concatenate([Jp, E], axis=1)
    return jnp.where(bad, jnp.nan, r), J


def check_names(valve, names):
    known = param_names(valve)
    bad = [n for n in names if n not in known]
    if bad:
        raise ValueError(f"cannot fit unknown parameter(s) {bad}; this valve has {known}"
                         + ("; add the effect first (--effects NAME)" if any("." in b for b in bad) else ""))
    if len(set(names)) != len(names):
        raise ValueError(f"parameter names repeat: {list(names)}")


def make_problem(valve, logs, names, *, offsets=True, current_cutoff_hz: Cutoff = AutoCutoff(), method=None,
                 dt_max_s: float | None = None, progress: bool = False) -> FitProblem:
    """The least-squares problem of `fit` (for `residual_fn` and batching).
    method: the model's solver for every log (default `STEP_POLICY.for_fit` per
    log, with `dt_max_s` as its largest RK4 step when given); progress: its LM
    reports every iteration to `lm.progress_to`'s sink (a host callback: such a
    program is not kept in the persistent compilation cache). The problem's
    numeric Python scalars (the valve's fixed parameters) are arrays
    (`dynamic`), so that one compilation serves every valve of one structure."""
    current_cutoff_hz = as_cutoff(current_cutoff_hz)
    logs = as_logs(logs)
    names = tuple(names)
    check_names(valve, names)
    tr, _ = make_transform(valve, names)
    drives, ts, ys, spans, y0s, methods, hs, sigmas = [], [], [], [], [], [], [], []
    for lg in logs:
        if lg.output != valve.output.name:
            raise ValueError(f"{lg.path}: the log's output is {lg.output!r} but the valve's is {valve.output.name!r}; "
                             "use a valve file with the matching output")
        check_output_moves(lg)
        d = log_drive(lg, cutoff_hz=current_cutoff_hz)
        drives.append(d)
        t = jnp.asarray(lg.t)
        ts.append(t)
        y = np.asarray(lg.y)
        ys.append(jnp.asarray(y))
        spans.append(jnp.asarray(metrics.span(y)))  # a leaf: no recompilation per log
        sigmas.append(jnp.asarray(noise_std(lg.t, lg.u, y, lg.dither_hz)))
        y0s.append(jnp.asarray(d.current(t[0]) if d.current_driven else 0.0))
        methods.append(STEP_POLICY.for_fit(lg.fs, lg.dither_hz, dt_max_s) if method is None else method)
        hs.append(float(lg.t[1] - lg.t[0]))
    return dynamic(FitProblem(valve=valve, drives=tuple(drives), ts=tuple(ts), ys=tuple(ys), spans=tuple(spans),
                              y0s=tuple(y0s), methods=tuple(methods), hs=tuple(hs), names=names,
                              n_off=len(logs) if offsets else 0, transform=tr, sigmas=tuple(sigmas),
                              progress=bool(progress)))


def residual_fn(valve: Valve, logs: Log | Sequence[Log], names: Sequence[str], *, offsets: bool = False,
                current_cutoff_hz: Cutoff = AutoCutoff()) -> tuple[
                    Callable[[Float[Array, " p"]], Float[Array, " m"]], Float[np.ndarray, " p"]]:
    """The residual function of `fit`'s least-squares problem, for one's own
    solver or checks: theta -> stacked scaled residuals
    (model + offsets - measured) / span, theta in the fit's internal
    coordinates (see `Transform`; offsets appended in the output's unit).

    **Arguments:**

    - `valve`: the model (its parameters give the returned theta).
    - `logs`: a `Log` or a list of logs of one valve.
    - `names`: the flat parameter names in theta (`param_names`).
    - `offsets`: append one output offset per log to theta (default False).
    - `current_cutoff_hz`: the drive current's low-pass (`filter_current`): a
      cut-off (Hz), `AutoCutoff()` (default) or None.

    **Returns:** `(fn, theta_at_valve)`: the jitted residual function
    (dimensionless residuals, all logs' samples stacked) and the internal
    coordinates of `valve`'s parameters (zero offsets appended).
    """
    current_cutoff_hz = as_cutoff(current_cutoff_hz)
    prob = make_problem(valve, logs, names, offsets=offsets, current_cutoff_hz=current_cutoff_hz)
    th0 = np.concatenate([prob.transform.to_theta([float(get_param(valve, n)) for n in names]),
                          np.zeros(prob.n_off)])

    @jax.jit
    def fn(theta):
        return residual_and_jacobian(prob, theta)[0]

    return fn, th0


def model_output(valve: Valve, log: Log, current_cutoff_hz: Cutoff = AutoCutoff()) -> Float[np.ndarray, " n"]:
    """The simulated output of `valve` driven as in `log` (`simulate_log`), at `log.t`.

    **Arguments:**

    - `valve`: the model.
    - `log`: the log whose drive (measured current or voltage) drives it.
    - `current_cutoff_hz`: the drive current's low-pass (`filter_current`): a
      cut-off (Hz), `AutoCutoff()` (default) or None.

    **Returns:** the model output at `log.t`, in the output's unit (e.g. L/min).
    """
    current_cutoff_hz = as_cutoff(current_cutoff_hz)
    return np.asarray(simulate_log(valve, log, current_cutoff_hz=current_cutoff_hz).q)



def noise_floor_jnp(prob: FitProblem):
    """`noise_floor` in jnp (inside the LM loop)."""
    tot = 0.0
    for k, (y, s, sig) in enumerate(zip(prob.ys, prob.spans, prob.sigmas)):
        n = y.shape[0] if not prob.weights else jnp.sum(prob.weights[k])
        tot = tot + n * (sig / s) ** 2
    return tot


def noise_floor(prob: FitProblem) -> float:
    """The cost (sum of squared scaled residuals) that the measurement noise
    alone would give: sum over logs of n_k (sigma_k / span_k)^2, sigma_k the
    noise std estimated from the data (`filters.noise_std`: the spread on the
    command's holds, so sensor-filtered noise counts in full; the median
    second difference where a log has no holds)."""
    ns = [np.shape(y)[0] for y in prob.ys] if not prob.weights else [float(np.sum(w)) for w in prob.weights]
    return float(sum(n * (float(sig) / float(s)) ** 2 for n, s, sig in zip(ns, prob.spans, prob.sigmas)))


@exported_jit
def residual_and_jacobian_phys(prob: FitProblem, p, offs):
    """Scaled residuals and their Jacobian in physical coordinates: d r / d p
    (parameter units) and d r / d offset (output units), also at a bound."""

    def f(pp):
        outs, _ = simulate_outputs(prob, {n: pp[k] for k, n in enumerate(prob.names)})
        q = jnp.concatenate([o / s for o, s in zip(outs, prob.spans)])
        return q, q

    Jp, q = jax.jacfwd(f, has_aux=True)(p)
    r = q - jnp.concatenate([y / s for y, s in zip(prob.ys, prob.spans)])
    if prob.weights:
        wr = prob.row_weights()
        r, Jp = r * wr, Jp * wr[:, None]
    if prob.n_off:
        E = offset_matrix(prob)
        r = r + E @ offs
        Jp = jnp.concatenate([Jp, E], axis=1)
    return r, Jp


def with_bounds(prob: FitProblem, bounds: dict | None) -> FitProblem:
    """`prob` with the bounds of the named fitted parameters replaced by
    `bounds` (name -> (lo, hi), physical units, within the problem's own;
    names it does not fit are ignored): the same structure (the bounds are
    arrays), so the same compiled programs. A narrow (lo, hi) holds a parameter
    (`fit.stribeck_alternative`: the fit of a rival hypothesis); the states
    are in this problem's coordinates until `restate`d."""
    if not bounds or not any(n in prob.names for n in bounds):
        return prob
    lo, hi = np.array(prob.transform.lo, dtype=float), np.array(prob.transform.hi, dtype=float)
    for n, (a, b) in bounds.items():
        if n in prob.names:
            k = prob.names.index(n)
            a, b = max(float(a), lo[k]), min(float(b), hi[k])
            lo[k], hi[k] = (a, b) if b > a else (lo[k], hi[k])
    dt = np.asarray(prob.transform.lo).dtype
    return eqx.tree_at(lambda q: (q.transform.lo, q.transform.hi), prob, (lo.astype(dt), hi.astype(dt)))


def restate(sim: FitProblem, st, tr_from: Transform):
    """An LM state `st` (unpadded rows) solved in the coordinates of `tr_from`
    (`with_bounds`), in `sim`'s coordinates: theta mapped through the
    physical values, the Jacobian evaluated again there (`residual_and_jacobian_phys`
    on `sim`, padded or not, its rows of the logs' samples) and taken to
    `sim`'s coordinates. The residual and the cost are those of the same point."""
    p = len(sim.names)
    th = np.asarray(st.theta, dtype=float)
    ph = np.asarray(tr_from.to_phys(th[:p]))
    th_new = np.concatenate([sim.transform.to_theta(ph), th[p:]])
    if not np.isfinite(float(st.cost)):
        return eqx.tree_at(lambda x: x.theta, st, jnp.asarray(th_new))
    _, Jph = residual_and_jacobian_phys(sim, jnp.asarray(ph), jnp.asarray(th[p:]))
    Jph = np.asarray(Jph)[real_rows(sim)]
    D = np.asarray(sim.transform.dphys_dtheta(th_new[:p]))
    D = np.diag(D) if D.ndim == 1 else D
    J = np.concatenate([Jph[:, :p] @ D, Jph[:, p:]], axis=1)
    return eqx.tree_at(lambda x: (x.theta, x.J), st, (jnp.asarray(th_new), jnp.asarray(J)))


# ------------------------------------------- stacking problems for batched solves

PAD_MANTISSA_BITS = 3
"""Padded lengths (`bucket_length`) are m 2^e with m of this many bits after a leading one (8-15 times a power
of two): a log is padded by less than 1/8 of its length, and a decade of lengths shares about 27 programs."""


def bucket_length(n: int) -> int:
    """The length a log of `n` samples is padded to for a batched solve: the
    least m 2^e >= n with 2^PAD_MANTISSA_BITS <= m < 2^(PAD_MANTISSA_BITS+1)
    (so less than 1/8 more samples); n itself below 2^(PAD_MANTISSA_BITS+1)."""
    n = int(n)
    top = 1 << (PAD_MANTISSA_BITS + 1)
    if n <= top:
        return n
    e = (n - 1).bit_length() - (PAD_MANTISSA_BITS + 1)  # n - 1 < 2^(e + bits + 1)
    return -(-n // (1 << e)) << e


def _pad_signal(sig, n, t_end):
    pad = getattr(sig, "padded", None)
    if pad is None:
        raise ValueError(f"cannot pad a drive signal of type {type(sig).__name__}")
    return pad(n, t_end)


def _pad_drive(d, n, t_end):
    d = eqx.tree_at(lambda x: x.cmd, d, _pad_signal(d.cmd, n, t_end))
    if d.current_driven:
        d = eqx.tree_at(lambda x: x.cur, d, _pad_signal(d.cur, n, t_end))
    return d


def pad_problem(prob: FitProblem, lengths: Callable[[int], int] = bucket_length) -> FitProblem:
    """`prob` with each log's samples continued to `lengths(n)` (default
    `bucket_length`): the time grid continued at the log's sample interval,
    the drive and the measured output held at their last values there, and
    `weights` 0 on the added samples, so that residual, cost, Jacobian, offsets
    and noise floor are those of `prob` (the added rows are zero) while logs of
    different lengths share one problem structure, hence one compiled program
    and one batch (`stack_problems`). The model is simulated over the added
    samples too (at most 1/8 more steps with the default lengths). With a
    continuation window (`smooth_s` > 0) the last half window of a log's rows
    also averages the held samples; the final, unsmoothed stage is exact.
    Reduce a solved state to `prob`'s rows with `real_rows`
    (`lm.unpadded_state`)."""
    if prob.weights:
        raise ValueError("the problem is padded already")
    ts, ys, drives, ws = [], [], [], []
    for t, y, d, h in zip(prob.ts, prob.ys, prob.drives, prob.hs):
        n0 = int(t.shape[0])
        n = int(lengths(n0))
        t_np = np.asarray(t)
        t_end = float(t_np[0] + (n - 1) * h)  # static in the drive: equal for logs of one start and rate
        ts.append(jnp.asarray(np.concatenate([t_np, t_np[-1] + h * np.arange(1, n - n0 + 1)])))  # (NumPy: no
        # compiled program per length)
        y_np = np.asarray(y)
        ys.append(jnp.asarray(np.concatenate([y_np, np.full(n - n0, y_np[-1])])))
        drives.append(_pad_drive(d, n, t_end))
        ws.append(jnp.asarray(np.concatenate([np.ones(n0), np.zeros(n - n0)])))
    return dataclasses.replace(prob, ts=tuple(ts), ys=tuple(ys), drives=tuple(drives), weights=tuple(ws))


def real_rows(prob: FitProblem) -> np.ndarray:
    """The indices of the residual rows of a padded problem (`pad_problem`)
    that belong to samples of the logs (all rows when nothing is padded)."""
    if not prob.weights:
        return np.arange(sum(int(y.shape[0]) for y in prob.ys))
    return np.flatnonzero(np.concatenate([np.asarray(w) for w in prob.weights]) > 0)



def structure_key(prob):
    """Problems with equal keys can be stacked: same tree (static fields
    included) and the same shapes of the array leaves."""
    leaves, treedef = jax.tree.flatten(prob)
    shapes = tuple((np.shape(x), str(np.asarray(x).dtype)) if eqx.is_array(x) else type(x).__name__
                   for x in leaves)
    return treedef, shapes


def _same(a, b) -> bool:
    if a is b:
        return True
    if eqx.is_array(a) and eqx.is_array(b):
        return np.shape(a) == np.shape(b) and bool(np.array_equal(np.asarray(a), np.asarray(b)))
    return type(a) is type(b) and a == b


def _numeric(x) -> bool:
    return eqx.is_array(x) or (isinstance(x, (int, float)) and not isinstance(x, bool))


def stack_problems(probs):
    """Stack problems of one structure along a leading batch axis: every
    numeric leaf is stacked (also those equal in all problems, so that one
    compilation serves every batch of that structure and size), other
    leaves must be identical and stay shared. Returns (batched, shared):
    `eqx.combine` of one element of `batched` with `shared` is its problem."""
    cols = list(zip(*[jax.tree.leaves(p) for p in probs]))
    treedef = jax.tree.structure(probs[0])
    b_leaves, s_leaves = [], []
    for col in cols:
        if all(_numeric(c) for c in col):
            b_leaves.append(jnp.stack([jnp.asarray(c) for c in col]))
            s_leaves.append(None)
        elif all(_same(col[0], c) for c in col[1:]):
            b_leaves.append(None)
            s_leaves.append(col[0])
        else:
            raise ValueError(f"cannot batch problems that differ in a non-numeric leaf ({type(col[0]).__name__})")
    return treedef.unflatten(b_leaves), treedef.unflatten(s_leaves)
