"""Residual statistics for diagnosis: AR(p) prewhitening (Yule-Walker,
order by BIC), the prewhitened Lagrange-multiplier (score) statistic and the
likelihood ratio of nested least-squares fits."""

import math

import numpy as np


def ar_fit(r, p_max: int = 30):
    """AR(p) model of a residual series (Yule-Walker, Levinson-Durbin on
    the biased autocovariance, so the filter is stable), p in 0..p_max by
    BIC. Returns (coefficients a_1..a_p, innovation variance)."""
    r = np.asarray(r, float) - np.mean(r)
    n = r.shape[0]
    p_max = int(min(p_max, max(n // 20, 0)))
    f = np.fft.rfft(r, 2 * n)
    acov = np.fft.irfft(f * np.conj(f))[: p_max + 1] / n
    best_bic, best_a, best_s2 = n * math.log(max(acov[0], 1e-300)), np.zeros(0), float(acov[0])
    a = np.zeros(0)
    e = float(acov[0])
    for p in range(1, p_max + 1):
        if e <= 0:
            break
        k = (acov[p] - (a @ acov[1:p][::-1] if p > 1 else 0.0)) / e
        a = np.concatenate([a - k * a[::-1], [k]])
        e = e * (1.0 - k * k)
        bic = n * math.log(max(e, 1e-300)) + p * math.log(n)
        if bic < best_bic:
            best_bic, best_a, best_s2 = bic, a.copy(), e
    return best_a, best_s2


def ar_whiten(a, x):
    """e_t = x_t - sum_k a_k x_{t-k} for t >= p (along axis 0)."""
    x = np.asarray(x, float)
    p = len(a)
    if p == 0:
        return x
    out = x[p:].copy()
    for k in range(1, p + 1):
        out -= a[k - 1] * x[p - k:x.shape[0] - k]
    return out


class Whitener:
    """Per-log AR(p) prewhitening fitted to the baseline residuals (scaled)."""

    def __init__(self, residuals_scaled: list, p_max: int = 30):
        self.models = [ar_fit(r, p_max) for r in residuals_scaled]
        self.sizes = [len(r) for r in residuals_scaled]

    @property
    def orders(self):
        return [len(a) for a, _ in self.models]

    def __call__(self, x):
        """Whiten a stacked vector or matrix (rows = stacked samples)."""
        parts, k0 = [], 0
        for (a, _), n in zip(self.models, self.sizes):
            parts.append(ar_whiten(a, x[k0:k0 + n]))
            k0 += n
        return np.concatenate(parts)



def _equilibrated(X):
    """The finite columns of X, each divided by its largest absolute entry."""
    X = np.asarray(X, dtype=float)
    X = X[:, np.all(np.isfinite(X), axis=0)]
    s = np.max(np.abs(X), axis=0) if X.shape[1] else np.ones(0)
    return X / np.where(s > 0, s, 1.0)


def lm_statistic(r, X, Z, sizes, p_max: int = 30):
    """The prewhitened LM statistic of adding columns Z to a fit with
    Jacobian X and residual r (stacked logs of `sizes`). The AR(p) noise
    model is fitted, per log, to the residual left after regressing r on
    [X, Z], so that the effect's own signature is not whitened away; under
    H0 this is a consistent estimate of the noise process. The columns
    are scaled to unit maximum first (the statistic does not depend on their
    scale) and nuisance columns that are not finite are left out: a
    forward-mode Jacobian grown through many slips can reach 1e200, whose
    squares overflow."""
    X, Z = _equilibrated(X), _equilibrated(Z)
    A = np.column_stack([X, Z])
    full = r - A @ np.linalg.lstsq(A, r, rcond=None)[0]
    parts, k0 = [], 0
    for n in sizes:
        parts.append(full[k0:k0 + n])
        k0 += n
    wh = Whitener(parts, p_max)
    rw, Xw, Zw = wh(r), wh(X), wh(Z)
    Q, _ = np.linalg.qr(Xw)
    rm = rw - Q @ (Q.T @ rw)
    Zm = Zw - Q @ (Q.T @ Zw)
    g = Zm.T @ rm
    G = Zm.T @ Zm
    s2 = float(rm @ rm) / max(len(rm) - X.shape[1], 1)
    return float(g @ np.linalg.lstsq(G, g, rcond=None)[0]) / max(s2, 1e-300)


def lr_statistic(r0, r1, sizes, d, p_max: int = 30):
    """Likelihood ratio of two nested least-squares fits on residuals
    prewhitened by the AR(p) model of the larger model's residual r1:
    (SSR0 - SSR1) / s1^2, and Delta BIC = n log(SSR1/SSR0) + d log n."""
    parts, k0 = [], 0
    for n in sizes:
        parts.append(r1[k0:k0 + n])
        k0 += n
    wh = Whitener(parts, p_max)
    w0, w1 = wh(r0), wh(r1)
    s0, s1 = float(w0 @ w0), float(w1 @ w1)
    n = len(w1)
    lr = max((s0 - s1) / max(s1 / n, 1e-300), 0.0)
    return lr, float(n * math.log(max(s1, 1e-300) / max(s0, 1e-300)) + d * math.log(n)), wh.orders


