"""Uncertainty of the estimates: the Gauss-Newton covariance, a Newey-West
sandwich with Andrews' data-driven bandwidth (residuals of stick-slip fits are
correlated in time), and the covariance caused by noise in the measured
current that drives the model (errors in variables)."""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._data.preprocess import AutoCutoff, Cutoff, current_noise_std, current_spline
from .._model.params import set_params
from .._solve.methods import FixedStep
from .._solve.simulate import integrate
from .problem import FitProblem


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


def inv_psd(H, rcond=1e-13):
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
    Hi = inv_psd(J.T @ J)
    return Hi @ S @ Hi



def _drive_q(prob: FitProblem, k: int, p):
    """coef -> log k's model output / span, the drive's current spline coefficients as input."""
    vl = set_params(prob.valve, {n: p[j] for j, n in enumerate(prob.names)})
    d0, t, mth, h = prob.drives[k], prob.ts[k], prob.methods[k], prob.hs[k]

    def q_of(coef):
        d = eqx.tree_at(lambda dd: dd.cur.coef, d0, coef)
        sol = integrate(vl, d, t, vl.init_state(i0=d.current(t[0])), mth, "forward", h)
        return sol.q / prob.spans[k]

    return q_of, d0.cur.coef


@eqx.filter_jit
def _drive_jvps(prob: FitProblem, k: int, p, coef_tangents):
    """d q_k / d (current spline coefficients) applied to each tangent (rows:
    draws), log k's model output divided by its span: shape (draws, n_k)."""
    q_of, c0 = _drive_q(prob, k, p)
    return jax.vmap(lambda tc: jax.jvp(q_of, (c0,), (tc,))[1])(coef_tangents)


@eqx.filter_jit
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


