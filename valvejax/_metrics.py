"""Hysteresis, vibration and step-response metrics (contract.md), exact and
differentiable.

All functions take sampled arrays (time in s, command in V, output in its
unit) and return percentages of the output span where stated. The exact
metrics use a hard max; `hysteresis_smooth` replaces it by a softmax-weighted
mean (temperature `tau`, in percentage points) for gradient-based losses.
"""

import jax
import jax.numpy as jnp
import numpy as np

from ._custom_types import Array, Float, RealScalarLike, Series, Times
from ._solve.simulate import Solution

NO_DITHER_WINDOW_S = 0.020
HOLD_SETTLE_S = 0.100  # transients after a corner or step are not vibration


def _xp(*arrays):
    """NumPy when no argument is a JAX array or tracer (NumPy in, NumPy out:
    eager jnp ops are slow on log-sized arrays), else jnp."""
    return jnp if any(isinstance(a, jax.Array) for a in arrays) else np


def period_average(ts: Times, y: Series, period: RealScalarLike) -> Float[Array, " n"]:
    """Centred moving average of `y` over one `period`, computed exactly for any
    period from the cumulative trapezoid integral (not restricted to a whole
    number of samples). Near the ends the window shrinks.

    **Arguments:**

    - `ts`: sample times (s), increasing.
    - `y`: the series at `ts` (any unit).
    - `period`: the averaging window (s), e.g. the dither period.

    **Returns:** the averaged series at `ts`, in the unit of `y` (NumPy for NumPy
    input, else a JAX array).
    """
    xp = _xp(ts, y, period)
    ts = xp.asarray(ts, dtype=float)
    y = xp.asarray(y)
    Y = xp.concatenate([xp.zeros(1), xp.cumsum(0.5 * (y[1:] + y[:-1]) * xp.diff(ts))])
    a = xp.clip(ts - period / 2, ts[0], ts[-1])
    b = xp.clip(ts + period / 2, ts[0], ts[-1])
    return (xp.interp(b, ts, Y) - xp.interp(a, ts, Y)) / (b - a)


def segments(u_cmd, rel_tol=1e-3):
    """Masks (rising, falling, hold) of the command (numpy, from its slope)."""
    u = np.asarray(u_cmd, dtype=float)
    du = np.gradient(u)
    tol = rel_tol * max(np.max(np.abs(du)), 1e-300)
    rising, falling = du > tol, du < -tol
    return rising, falling, ~(rising | falling)


def _branch(u, y, mask, grid):
    """y of one branch (mask) linearly interpolated onto the command grid, as
    jnp.interp on the branch sorted by command; the command is concrete, so
    the indices and weights are found in NumPy and only y is traced (jnp.interp's
    search inside a jacfwd is slow to compile)."""
    idx = np.flatnonzero(mask)
    order = idx[np.argsort(u[idx], kind="stable")]
    xp = u[order]
    x = np.asarray(grid, dtype=float)
    i = np.clip(np.searchsorted(xp, x, side="right"), 1, len(xp) - 1)
    dx = xp[i] - xp[i - 1]
    w = np.where(dx > 0, (x - xp[i - 1]) / np.where(dx > 0, dx, 1.0), 1.0)
    w = np.where(x <= xp[0], 0.0, np.where(x >= xp[-1], 1.0, w))  # beyond the ends: the end values
    i = np.where(x <= xp[0], 1, i)
    yb = _xp(y).asarray(y)
    lo, hi = yb[order[i - 1]], yb[order[i]]
    return lo + (hi - lo) * w


def hysteresis_curves(u_cmd, y, *, lo=0.05, hi=0.95, n=181):
    """The rising and falling output curves on a command grid covering
    lo..hi of the command range. Returns (grid, up, down)."""
    u = np.asarray(u_cmd, dtype=float)
    rising, falling, _ = segments(u)
    if not rising.any() or not falling.any():
        raise ValueError("the command has no rising and falling segment: cannot measure hysteresis")
    umin, umax = float(u.min()), float(u.max())
    grid = umin + (umax - umin) * np.linspace(lo, hi, n)
    return grid, _branch(u, y, rising, grid), _branch(u, y, falling, grid)


def _prep(ts, y, period):
    return period_average(ts, y, period) if period else _xp(y).asarray(y)


def hysteresis_gaps(ts, u_cmd, y, period=None, **kw):
    """Gaps |up - down| in % of the output span along the command grid."""
    ya = _prep(ts, y, period)
    _, up, down = hysteresis_curves(u_cmd, ya, **kw)
    xp = _xp(ya)
    span = xp.max(ya) - xp.min(ya)
    return 100.0 * xp.abs(up - down) / span


def hysteresis_pct(ts: Times, u_cmd: Series, y: Series, period: RealScalarLike | None = None,
                   **kw) -> Float[Array, ""]:
    """Parker's hysteresis (contract.md, "Metrics as reported"): the largest gap
    between the rising and the falling output-vs-command curves, over 5-95 % of
    the command range, after averaging the output over one dither `period`.

    **Arguments:**

    - `ts`: sample times (s).
    - `u_cmd`: the command without dither (V) at `ts`; it must rise and fall.
    - `y`: the output at `ts` (its unit: L/min, bar, m).
    - `period`: the dither period (s), or None for no averaging.
    - `**kw`: `lo`, `hi` (the command range as fractions, 0.05 and 0.95) and `n`
      (grid points, 181).

    **Returns:** the hysteresis in % of the output span (0-d; differentiable in `y`
    where the max is attained).
    """
    g = hysteresis_gaps(ts, u_cmd, y, period, **kw)
    return _xp(g).max(g)


def mean_gap_pct(ts: Times, u_cmd: Series, y: Series, period: RealScalarLike | None = None,
                 **kw) -> Float[Array, ""]:
    """The mean gap between the rising and falling curves (as `hysteresis_pct`,
    with the mean instead of the max).

    **Arguments:** as `hysteresis_pct`.

    **Returns:** the mean gap in % of the output span.
    """
    g = hysteresis_gaps(ts, u_cmd, y, period, **kw)
    return _xp(g).mean(g)


def hysteresis_smooth(ts, u_cmd, y, period=None, tau=0.25, **kw):
    """Differentiable hysteresis (%): softmax(gaps/tau)-weighted mean of the
    gaps. Below the exact max by at most ~tau log(n) points, -> max as tau -> 0.
    The |.| of the gap is smoothed at 1e-3 points."""
    ya = _prep(ts, y, period)
    _, up, down = hysteresis_curves(u_cmd, ya, **kw)
    span = jnp.max(ya) - jnp.min(ya)
    d = 100.0 * (up - down) / span
    g = jnp.sqrt(d * d + 1e-6)
    w = jax.nn.softmax(g / tau)
    return jnp.sum(w * g)


def hold_mask(ts, u_cmd, window, settle=HOLD_SETTLE_S):
    """Samples in the steady holds of the command: from `settle` s after a
    hold starts (transients are not vibration) to window/2 before it ends.
    A step in the command (a jump between samples) starts a new hold."""
    u = np.asarray(u_cmd, dtype=float)
    _, _, hold = segments(u)
    t = np.asarray(ts)
    jump = np.zeros_like(hold)
    jump[1:] = np.abs(np.diff(u)) > 1e-9 * max(np.ptp(u), 1e-300)
    m = np.zeros_like(hold)
    k, n = 0, len(t)
    while k < n:
        if not hold[k]:
            k += 1
            continue
        j = k + 1
        while j < n and hold[j] and not jump[j]:
            j += 1
        start, end = t[k], t[j - 1]
        m[k:j] = (t[k:j] >= start + max(settle, window / 2)) & (t[k:j] <= end - window / 2)
        k = j
    return m


def vibration_pct(ts: Times, u_cmd: Series, y: Series, period: RealScalarLike | None = None) -> Float[Array, ""]:
    """Vibration (contract.md): the RMS of `y` minus its moving average over one
    dither period during the steady holds of the command (from 0.1 s after a
    hold starts), in % of the output span; without dither the window is 20 ms.

    **Arguments:**

    - `ts`: sample times (s).
    - `u_cmd`: the command without dither (V), whose holds are used.
    - `y`: the output at `ts`.
    - `period`: the dither period (s), or None.

    **Returns:** the vibration in % of the output span (0-d, differentiable in `y`).
    """
    window = period if period else NO_DITHER_WINDOW_S
    y = jnp.asarray(y)
    ya = period_average(ts, y, window)
    m = jnp.asarray(hold_mask(ts, u_cmd, window))
    span = jnp.max(ya) - jnp.min(ya)
    r = jnp.where(m, y - ya, 0.0)
    ms = jnp.sum(r * r) / jnp.maximum(jnp.sum(m), 1)
    return 100.0 * jnp.sqrt(ms + 1e-30) / span


def step_metrics(ts: Times, y: Series, t_step: float = 0.0, band: float = 0.02) -> dict[str, float]:
    """Figures of a step response.

    **Arguments:**

    - `ts`: sample times (s).
    - `y`: the response at `ts`.
    - `t_step`: the time of the step (s).
    - `band`: the settling band, a fraction of the step.

    **Returns:** a dict with `rise_time_s` (10-90 %, s), `settling_time_s` (within
    `band` of the final value for good, s, from `t_step`), `overshoot_pct` (% of
    the step) and `final` (the mean of the last 5 % of `y`, its unit).
    """
    t = np.asarray(ts)
    y = np.asarray(y)
    k0 = np.searchsorted(t, t_step)
    y0 = y[k0]
    tail = max(3, len(y) // 20)
    yf = float(np.mean(y[-tail:]))
    dy = yf - y0
    if abs(dy) < 1e-12:
        return dict(rise_time_s=np.nan, settling_time_s=np.nan, overshoot_pct=0.0, final=yf)
    r = (y - y0) / dy
    after = np.arange(len(t)) >= k0
    t10 = t[np.flatnonzero(after & (r >= 0.1))[0]]
    t90 = t[np.flatnonzero(after & (r >= 0.9))[0]]
    outside = np.flatnonzero(after & (np.abs(r - 1) > band))
    t_set = (t[outside[-1] + 1] if outside.size and outside[-1] + 1 < len(t) else t[k0]) - t_step
    overshoot = max(0.0, float(np.max(r[after]) - 1.0)) * 100.0
    return dict(rise_time_s=float(t90 - t10), settling_time_s=float(t_set), overshoot_pct=overshoot, final=yf)


def threshold_pct(ts: Times, u_cmd: Series, y: Series, period: RealScalarLike | None = None,
                  level: float = 0.01) -> float:
    """Reversal threshold: the command change after the top reversal needed
    before the output has fallen by `level` of its span.

    **Arguments:**

    - `ts`, `u_cmd`, `y`, `period`: as `hysteresis_pct`.
    - `level`: the output change that counts as a response, a fraction of the span.

    **Returns:** the threshold in % of the command range (NaN if the output never
    falls that far).
    """
    u = np.asarray(u_cmd)
    ya = np.asarray(_prep(ts, y, period))
    _, falling, _ = segments(u)
    k = np.flatnonzero(falling)
    if k.size == 0:
        raise ValueError("no falling segment: cannot measure the threshold")
    k0 = k[0]
    span = ya.max() - ya.min()
    moved = np.flatnonzero((np.arange(len(u)) >= k0) & (ya[k0] - ya >= level * span))
    if moved.size == 0:
        return float("nan")
    return float(100.0 * (u[k0] - u[moved[0]]) / (u.max() - u.min()))


def summarize(sol: Solution, period: float | None = None) -> dict[str, float]:
    """The reported metrics of a ramp simulation.

    **Arguments:**

    - `sol`: a `Solution` of a ramp protocol (its `ts`, `u_cmd` and `q`).
    - `period`: the dither period (s), or None.

    **Returns:** a dict of `hysteresis_pct`, `mean_gap_pct`, `vibration_pct`
    (% of the output span) and `threshold_pct` (% of the command range).
    """
    ts, u, q = np.asarray(sol.ts), np.asarray(sol.u_cmd), sol.q
    return dict(
        hysteresis_pct=float(hysteresis_pct(ts, u, q, period)),
        mean_gap_pct=float(mean_gap_pct(ts, u, q, period)),
        vibration_pct=float(vibration_pct(ts, u, q, period)),
        threshold_pct=float(threshold_pct(ts, u, q, period)),
    )


# ------------------------------------------------- fit statistics (one place)


def span(y: Series, lo_pct: float = 0.5, hi_pct: float = 99.5) -> float:
    """The span of a (noisy) series: the `hi_pct`-th minus the `lo_pct`-th
    percentile (robust to a few outliers).

    **Arguments:**

    - `y`: the series.
    - `lo_pct`, `hi_pct`: the percentiles (%).

    **Returns:** the span in the unit of `y`; 1.0 for a constant series.
    """
    y = np.asarray(y, dtype=float)
    return float(np.percentile(y, hi_pct) - np.percentile(y, lo_pct)) or 1.0


def nrmse(y: Series, y_model: Series) -> float:
    """Normalised RMS error `||y - y_model|| / ||y - mean(y)||` (MATLAB `compare`'s NRMSE).

    **Arguments:**

    - `y`: the measured series.
    - `y_model`: the model's series (same shape and unit).

    **Returns:** the NRMSE (dimensionless; 0 is a perfect fit).
    """
    y = np.asarray(y, dtype=float)
    e = y - np.asarray(y_model, dtype=float)
    return float(np.linalg.norm(e) / max(np.linalg.norm(y - y.mean()), 1e-300))


def nrmse_pooled(ys, residuals) -> float:
    """NRMSE pooled over several series: sqrt(sum |r_k|^2 / sum |y_k - mean y_k|^2)."""
    num = sum(float(np.sum(np.asarray(r, dtype=float) ** 2)) for r in residuals)
    den = sum(float(np.sum((np.asarray(y, dtype=float) - np.mean(y)) ** 2)) for y in ys)
    return float(np.sqrt(num / max(den, 1e-300)))


def fit_pct(y: Series, y_model: Series) -> float:
    """Fit % = 100 (1 - NRMSE) (MATLAB `compare`).

    **Arguments:** as `nrmse`.

    **Returns:** the fit in % (100 is perfect; negative is worse than the mean).
    """
    return 100.0 * (1.0 - nrmse(y, y_model))


def relerr_pct(y: Series, y_model: Series) -> float:
    """The EMPS benchmark's relative error `100 ||y - y_model|| / ||y||`.

    **Arguments:** as `nrmse`.

    **Returns:** the relative error in %.
    """
    y = np.asarray(y, dtype=float)
    return float(100.0 * np.linalg.norm(y - np.asarray(y_model, dtype=float)) / max(np.linalg.norm(y), 1e-300))
