"""NaN-safe smooth replacements for |v| and sign(v).

Both are C-infinity and have finite derivatives of every order at v = 0, so
forward and reverse mode stay finite. `eps` is the smoothing scale, in the
units of `v` (m/s for a velocity); as `eps -> 0` they converge to the exact
functions (error <= eps for `smooth_abs`).
"""

import jax.numpy as jnp


def smooth_abs(v, eps):
    """sqrt(v^2 + eps^2) - eps: 0 at 0, |v| - eps for |v| >> eps."""
    return jnp.sqrt(v * v + eps * eps) - eps


def smooth_sign(v, eps):
    """v / sqrt(v^2 + eps^2): the derivative of `smooth_abs`."""
    return v / jnp.sqrt(v * v + eps * eps)

def smooth_clip(e, w, eps):
    """clip(e, -w, w), smoothed at scale eps: exactly 0 for w = 0 and
    d/dw at w = 0 equals smooth_sign(e) (so score tests are well defined)."""
    return 0.5 * (jnp.sqrt((e + w) ** 2 + eps * eps) - jnp.sqrt((e - w) ** 2 + eps * eps))


def dead_zone(e, w, eps):
    """e - clip(e, -w, w): 0 inside the band |e| < w, e -/+ w outside."""
    return e - smooth_clip(e, w, eps)


def tanh_ratio(u):
    """tanh(sqrt(u)) / sqrt(u) for u >= 0 (1 - u/3 + ... near 0, smooth)."""
    small = u < 1e-3
    us = jnp.where(small, 1.0, jnp.maximum(u, 1e-3))
    r = jnp.sqrt(us)
    series = 1.0 - u / 3.0 + 2.0 * u * u / 15.0 - 17.0 * u ** 3 / 315.0
    return jnp.where(small, series, jnp.tanh(r) / r)
