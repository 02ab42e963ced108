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
