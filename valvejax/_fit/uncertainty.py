"""Uncertainty of the estimates: the Gauss-Newton covariance, a Newey-West
sandwich with Andrews' data-driven bandwidth (residuals of stick-slip fits are
correlated in time), the covariance caused by noise in the measured
current that drives the model (errors in variables), and the likelihood
probe that checks the linearisation behind all of them (`likelihood_probe`)."""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._exported import exported_jit
from .._data.preprocess import AutoCutoff, Cutoff, current_noise_std, current_spline
from .._model.params import set_params
from .._solve.methods import FixedStep
from .._solve.simulate import integrate
from .problem import FitProblem, profiled_costs


def andrews_bandwidth(G, col_scale=None) -> float:
    """Andrews (1991) data-driven Bartlett bandwidth (lags) from the scores G
    (n x m): an AR(1) fitted to each score column, bw = 1.1447 (alpha n)^(1/3).
    `col_scale` (m,): the scores are G * col_scale (columns computed scaled
    down, so nothing overflows); alpha weighs each column by its innovation
    variance squared, so the scale enters as (col_scale / max)^4."""
    G = np.asarray(G, dtype=float)
    cs = np.ones(G.shape[1]) if col_scale is None else np.asarray(col_scale, dtype=float)
    keep = np.all(np.isfinite(G), axis=0) & np.isfinite(cs)
    G, cs = G[:, keep], cs[keep]
    scale = float(np.max(np.abs(G))) if G.size else 0.0
    G = G / scale if scale > 0 else G  # one global factor: alpha does not change, nothing overflows
    w4 = (cs / np.max(cs)) ** 4 if cs.size else cs
    n = G.shape[0]
    num = den = 0.0
    for a in range(G.shape[1]):
        g = G[:, a] - G[:, a].mean()
        d = float(g[:-1] @ g[:-1])
        if d <= 0:
            continue
        rho = float(np.clip((g[1:] @ g[:-1]) / d, -0.99, 0.99))
        s2 = float(np.mean((g[1:] - rho * g[:-1]) ** 2))
        num += w4[a] * 4 * rho ** 2 * s2 ** 2 / ((1 - rho) ** 6 * (1 + rho) ** 2)
        den += w4[a] * s2 ** 2 / (1 - rho) ** 4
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


def inv_psd(H, rcond=1e-13):
    """Inverse of a symmetric PSD matrix on column-equilibrated scale; directions
    with eigenvalues below rcond * max get a huge (not a zero) variance. Rows
    that are not finite (a Jacobian column that overflowed: the linearisation
    is broken there) get an infinite variance and no covariance, and the rest
    is inverted without them."""
    H = np.asarray(H, dtype=float)
    good = np.all(np.isfinite(H), axis=1) & np.isfinite(np.diag(H))
    if not good.all():
        out = np.zeros_like(H)
        out[np.diag_indices_from(out)] = np.inf
        if good.any():
            g = np.flatnonzero(good)
            out[np.ix_(g, g)] = inv_psd(H[np.ix_(g, g)], rcond)
        return out
    d = np.sqrt(np.maximum(np.diag(H), 1e-300))
    Hn = H / np.outer(d, d)
    if not np.all(np.isfinite(Hn)):  # an overflowed product of finite entries
        return inv_psd(np.where(np.isfinite(Hn), H, np.inf), rcond)
    w, V = np.linalg.eigh(Hn)
    w = np.maximum(w, rcond * max(float(w.max()), 1e-300))
    with np.errstate(over="ignore"):  # a zero column's (d ~ 1e-150) variance overflows to inf: intended
        return (V / w) @ V.T / np.outer(d, d)


def usable_columns(J) -> np.ndarray:
    """Which columns of a Jacobian carry information: finite and not all zero
    (the others get an infinite variance and no covariance)."""
    J = np.asarray(J, dtype=float)
    return np.all(np.isfinite(J), axis=0) & np.any(J != 0, axis=0)


def hac_covariance(J, r, lags=None, segments=None):
    """Newey-West sandwich covariance of least-squares estimates: H^-1 S H^-1
    with H = J^T J and S the long-run covariance of the scores J_t r_t
    (Bartlett kernel). lags: an int, or None for Andrews' data-driven
    bandwidth; segments: (start, stop) rows of independent logs, whose long-run
    covariances add (default: one). Computed on columns scaled to unit
    maximum and scaled back, the data-driven bandwidth weighing the columns as
    unscaled (the same covariance as on J itself, without overflow where a
    forward-mode Jacobian grew to 1e200; the bandwidth, like Andrews's, depends
    on the columns' units); a column that is not finite, or zero, gets an
    infinite variance and no covariance; NaN throughout when r is not finite."""
    J = np.asarray(J, dtype=float)
    r = np.asarray(r, dtype=float)
    m = J.shape[1]
    ok = usable_columns(J)  # (a zero column's variance would be inf x 0)
    if not np.all(np.isfinite(r)) or not ok.any():
        return np.full((m, m), np.nan)
    if not ok.all():
        out = np.zeros((m, m))
        out[np.diag_indices(m)] = np.inf
        g = np.flatnonzero(ok)
        out[np.ix_(g, g)] = hac_covariance(J[:, g], r, lags, segments)
        return out
    D = np.max(np.abs(J), axis=0)
    D = np.where(D > 0, D, 1.0)
    Jn = J / D
    G = Jn * r[:, None]
    segments = segments or [(0, G.shape[0])]
    S = 0.0
    for a, b in segments:
        bw = andrews_bandwidth(G[a:b], D) if lags is None else float(lags)  # the bandwidth of the unscaled scores
        S = S + long_run_scores(G[a:b], bw)
    Hi = inv_psd(Jn.T @ Jn)
    with np.errstate(over="ignore", under="ignore"):  # a variance below 1e-308 is 0
        return Hi @ S @ Hi / np.outer(D, D)



def _drive_q(prob: FitProblem, k: int, p):
    """coef -> log k's model output / span, the drive's current spline coefficients as input."""
    vl = set_params(prob.valve, {n: p[j] for j, n in enumerate(prob.names)})
    d0, t, mth, h = prob.drives[k], prob.ts[k], prob.methods[k], prob.hs[k]

    def q_of(coef):
        d = eqx.tree_at(lambda dd: dd.cur.coef, d0, coef)
        sol = integrate(vl, d, t, vl.init_state(i0=d.current(t[0])), mth, "forward", h)
        return sol.q / prob.spans[k]

    return q_of, d0.cur.coef


@exported_jit
def _drive_jvps(prob: FitProblem, k: int, p, coef_tangents):
    """d q_k / d (current spline coefficients) applied to each tangent (rows:
    draws), log k's model output divided by its span: shape (draws, n_k)."""
    q_of, c0 = _drive_q(prob, k, p)
    return jax.vmap(lambda tc: jax.jvp(q_of, (c0,), (tc,))[1])(coef_tangents)


@exported_jit
def _drive_vjps(prob: FitProblem, k: int, p, cotangents):
    """(d q_k / d coefficients)^T applied to each row of `cotangents` (n_k
    values each: the Jacobian's columns), shape (rows, *coef.shape)."""
    q_of, c0 = _drive_q(prob, k, p)
    _, vjp = jax.vjp(q_of, c0)
    return jax.vmap(lambda ct: vjp(ct)[0])(cotangents)


def drive_noise_covariance(prob: FitProblem, logs, p, Jph, *, n_draws: int = 16, seed: int = 0,
                           current_cutoff_hz: Cutoff = AutoCutoff()):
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
    m = Jph.shape[1]
    cov = np.zeros((m, m))
    Hi = inv_psd(Jph.T @ Jph)
    k0 = 0
    for k, lg in enumerate(logs):
        nk = lg.n  # the log's rows of Jph; a padded problem (`pad_problem`) simulates n_pad >= nk samples,
        n_pad = int(prob.ys[k].shape[0])  # its added ones get zero cotangents and zero coefficient noise
        sd = current_noise_std(lg) if prob.drives[k].current_driven else 0.0
        if sd > 0:
            rng = np.random.default_rng(seed + k)
            C = np.asarray(current_spline(lg, rng.normal(0.0, sd, (lg.n, n_draws)), current_cutoff_hz).coef)
            C = np.concatenate([C, np.zeros((C.shape[0], n_pad - nk) + C.shape[2:])], axis=1)
            Jk = Jph[k0:k0 + nk]
            if isinstance(prob.methods[k], FixedStep):
                ct = np.concatenate([Jk.T, np.zeros((Jk.shape[1], n_pad - nk))], axis=1)
                W = np.asarray(_drive_vjps(prob, k, jnp.asarray(p), jnp.asarray(ct)))  # (m, *coef)
                G = np.tensordot(W, C, axes=(tuple(range(1, W.ndim)), tuple(range(C.ndim - 1))))  # (m, draws)
            else:
                dq = np.asarray(_drive_jvps(prob, k, jnp.asarray(p), jnp.asarray(np.moveaxis(C, -1, 0))))
                G = Jk.T @ dq[:, :nk].T
            if np.all(np.isfinite(G)):
                dth = -(Hi @ G).T
                cov += dth.T @ dth / n_draws
        k0 += nk
    return cov




PROBE_LEVELS = (1.0, 3.0, 10.0, 30.0)
"""Steps (in linearised standard errors) at which `likelihood_probe` evaluates the cost."""

PROBE_BATCH = 16


class Probe(eqx.Module):
    """The result of `likelihood_probe`.

    **Arguments:**

    - `scale`: per fitted parameter, the factor (>= 1, or inf) by which its
      linearised standard error must be widened so that the cost rises by one
      noise variance at +-1 standard error along its profile direction.
    - `delta_chi2`: per parameter, (minus side, plus side) rise of the cost in
      noise variances at 1 linearised standard error (1 for an exactly
      quadratic cost).
    - `better_theta`: the fit coordinates of the parameters (offsets
      profiled out) of a probed point whose cost is below the fit's by more
      than one noise variance, or None.
    - `better_cost`: that point's cost (scaled units), or None.
    - `n_sim`: simulations spent.
    """

    scale: np.ndarray
    delta_chi2: np.ndarray
    better_theta: np.ndarray | None
    better_cost: float | None
    n_sim: int


FLAT_THETA_SD = 40.0
"""A parameter whose linearised standard error in the fit coordinate (`Transform`: a sigmoid's argument, whose
+-37 span all of float64's (0, 1)) exceeds this spans its whole range within one standard error: the
probe treats it as flat (`profile_directions`)."""


def profile_directions(J, s2: float, p: int):
    """(D, flat): row k of D is the profile direction of parameter k (of the
    first `p` columns of J; the rest are nuisance offsets), one linearised
    standard error long, C[:, k] / sqrt(C_kk) with C = s2 (J^T J)^-1 over the
    columns that are finite and not zero; `flat[k]` marks a parameter whose
    column is not, or whose standard error even so exceeds FLAT_THETA_SD (a
    direction that `inv_psd` clipped: moving along it would throw the others'
    coordinates across their whole range): it has no direction (a zero row),
    and the others' directions hold it at its value."""
    m = J.shape[1]
    ok = usable_columns(J)
    ok[p:] = True  # (the offsets' columns are never zero)
    while True:
        g = np.flatnonzero(ok)
        if g.size == 0:
            return np.zeros((p, p)), np.ones(p, bool)
        C = s2 * inv_psd(J[:, g].T @ J[:, g])
        v = np.diag(C)
        if not np.isfinite(v).all():
            ok[g[~np.isfinite(v)]] = False
            continue
        wide = np.where(g < p, v, 0.0)
        if wide.max() <= FLAT_THETA_SD ** 2:
            break
        ok[g[np.argmax(wide)]] = False  # (the widest only: its partners may be determined without it)
    D = np.zeros((p, m))
    gp = g[g < p]  # the parameters with a direction (their positions in g come first: g is sorted)
    sd = np.sqrt(np.maximum(np.diag(C)[:gp.size], 1e-300))
    D[np.ix_(gp, g)] = (C[:gp.size, :] / sd[:, None])
    return D[:, :p], ~ok[:p]


def likelihood_probe(prob: FitProblem, theta, J, s2: float, levels=PROBE_LEVELS) -> Probe:
    """Check the linearisation behind the standard errors where the cost is
    rough (stick-slip): for each fitted parameter k, move along its profile
    direction d_k = C[:, k] / sqrt(C_kk) (C = s2 (J^T J)^-1, the Gauss-Newton
    covariance in the fit coordinates: the direction in which the other
    parameters compensate a change of k, one linearised standard error long)
    and evaluate the cost, the offsets profiled out (`profiled_costs`), at
    +-lambda d_k for lambda in `levels`. For a quadratic cost it rises by
    lambda^2 s2. The parameter's interval is where the rise first reaches s2
    (interpolated as if quadratic between the fit and the first level that
    reaches it); `scale` is its half-width over the linearised one, never
    below 1. A level that never reaches it gives inf: the cost is flat over
    +-max(levels) standard errors, so the log does not determine the
    parameter, however small its linearised error. A parameter without a
    profile direction (`profile_directions`: its column zero or not finite,
    or its standard error beyond FLAT_THETA_SD) gets inf too, and the others
    are probed holding it at its value.

    **Arguments:**

    - `prob`: the fit's problem.
    - `theta`: the solution in the fit coordinates (parameters, then offsets).
    - `J`: the Jacobian of the scaled residual at `theta` (the LM's).
    - `s2`: the residual variance per sample (scaled units).
    - `levels`: the steps in linearised standard errors, increasing.

    **Returns:** a `Probe`.
    """
    p = len(prob.names)
    theta = np.asarray(theta, float)
    J = np.asarray(J, float)
    th = theta[:p]
    D, flat = profile_directions(J, s2, p)

    def costs(rows):
        rows = np.asarray(rows, float)
        n = rows.shape[0]
        m = -(-n // PROBE_BATCH) * PROBE_BATCH
        rows = np.concatenate([rows, np.repeat(rows[-1:], m - n, axis=0)])
        return np.concatenate([np.asarray(profiled_costs(prob, jnp.asarray(rows[k:k + PROBE_BATCH])))
                               for k in range(0, m, PROBE_BATCH)])[:n]

    c0 = float(costs(th[None, :])[0])
    n_sim = 1
    scale = np.full(p, np.inf)
    d1 = np.full((p, 2), np.nan)
    lam_side = np.full((p, 2), np.inf)
    best_c, best_th = c0 - s2, None
    active = [(k, j) for k in range(p) for j in range(2) if not flat[k]]
    for lam in levels:
        if not active:
            break
        rows = [th + (2 * j - 1) * lam * D[k] for k, j in active]
        c = costs(rows)
        n_sim += len(rows)
        still = []
        lam_prev = 0.0 if lam == levels[0] else levels[list(levels).index(lam) - 1]
        for (k, j), ck, row in zip(active, c, rows):
            dchi = (ck - c0) / s2 if np.isfinite(ck) else np.inf
            if lam == levels[0]:
                d1[k, j] = dchi
            if np.isfinite(ck) and ck < best_c:
                best_c, best_th = float(ck), np.asarray(row)
            if dchi >= 1.0:
                lam_side[k, j] = max(lam_prev, lam / np.sqrt(dchi)) if np.isfinite(dchi) else lam  # a wall: at most lam
            else:
                still.append((k, j))
        active = still
    for k in range(p):
        scale[k] = max(1.0, float(np.max(lam_side[k])))
    return Probe(scale=scale, delta_chi2=d1, better_theta=best_th,
                 better_cost=None if best_th is None else best_c, n_sim=n_sim)


def covering_scale(theta_a, theta_b, J, s2: float, p: int, transform=None) -> np.ndarray:
    """Per parameter, the factor (>= 1) by which the linearised standard
    errors at `theta_b` (Gauss-Newton from `J`, residual variance `s2`)
    must be widened to reach `theta_a`: two minima whose costs differ by
    little are equally supported by the data, so the interval spans both.
    With `transform` (the problem's `Transform`) in physical units, per
    physical parameter, as the errors it widens are (with Fc fitted as
    Fs / (Fs/Fc) a well-determined Fc can have a poorly determined ratio
    coordinate, so minima far apart in Fc can be close in that coordinate:
    benchmarks/README.md, "Covering other minima in physical units");
    without it, in the fit coordinates (the first `p` entries)."""
    C = s2 * inv_psd(np.asarray(J).T @ np.asarray(J))[:p, :p]
    ta, tb = np.asarray(theta_a, float)[:p], np.asarray(theta_b, float)[:p]
    if transform is None:
        se, d = np.sqrt(np.maximum(np.diag(C), 1e-300)), np.abs(ta - tb)
    else:
        D = np.asarray(transform.dphys_dtheta(tb))
        D = np.diag(D) if D.ndim == 1 else D  # row: value, column: coordinate
        se = np.sqrt(np.maximum(_propagated_var(D, C), 1e-300))
        d = np.abs(np.asarray(transform.to_phys(ta)) - np.asarray(transform.to_phys(tb)))
    with np.errstate(invalid="ignore"):
        out = np.maximum(1.0, d / se)  # (an infinite error spans anything: no widening)
    return unknown_as_inf(out)  # a factor that cannot be computed: the error is unknown


def unknown_as_inf(x) -> np.ndarray:
    """`x` with NaN as inf: a standard error or widening factor that cannot be
    computed (a degenerate covariance, 0 x inf) is unknown, never a silent NaN
    (seed 0 of experiments/results/identify_study_a3157a8.md reported vs +- NaN)."""
    x = np.asarray(x, float)
    return np.where(np.isnan(x), np.inf, x)


def correlation(cov) -> np.ndarray:
    """The correlation matrix of the covariance `cov`: cov_ij / (sd_i sd_j).
    A coordinate whose standard deviation is 0, infinite or unknown has no
    defined correlation: its row and column are 0 (its diagonal 1), never a
    NaN or an overflow (a JSON-safe matrix in [-1, 1])."""
    cov = np.asarray(cov, float)
    sd = np.sqrt(np.maximum(np.diag(cov), 0.0))
    good = np.isfinite(sd) & (sd > 0)
    s = np.where(good, sd, 1.0)
    with np.errstate(all="ignore"):
        c = cov / s[:, None] / s[None, :]
    c = np.where(np.outer(good, good) & np.isfinite(c), np.clip(c, -1.0, 1.0), 0.0)
    np.fill_diagonal(c, 1.0)
    return c


def _propagated_var(D, C) -> np.ndarray:
    """diag(D C D^T), each row over the coordinates it depends on (D != 0)
    only: a coordinate with infinite variance (a degenerate covariance) that a
    value does not depend on (a saturated bound: dphys/dtheta = 0) leaves that
    value's variance alone instead of making it 0 * inf = NaN."""
    out = np.empty(D.shape[0])
    for k in range(D.shape[0]):
        nz = np.flatnonzero(D[k] != 0)
        dk = D[k, nz]
        with np.errstate(invalid="ignore", over="ignore"):
            v = float(dk @ C[np.ix_(nz, nz)] @ dk) if nz.size else 0.0
        out[k] = np.inf if np.isnan(v) else v
    return out


def solver_shift(J, dr) -> np.ndarray:
    """The shift of each estimate that an output change `dr` would cause, to
    first order: |J^+ dr| (least squares on column-equilibrated J; J the
    residual's Jacobian in the estimates' units, dr the change in the
    residual's scaling, e.g. an independent solver's output minus the fit's,
    over the span). inf where it cannot be computed."""
    J = np.asarray(J, dtype=float)
    dr = np.asarray(dr, dtype=float)
    if not (np.all(np.isfinite(J)) and np.all(np.isfinite(dr))):
        return np.full(J.shape[1], np.inf)
    cn = np.linalg.norm(J, axis=0)
    cn = np.where(cn > 0, cn, 1.0)
    d = np.abs(np.linalg.lstsq(J / cn, dr, rcond=1e-13)[0] / cn)
    return np.where(np.isfinite(d), d, np.inf)
