"""Timing helpers shared by the benchmarks (imported as `_timing` by the
scripts in this folder; they take the package's modules as arguments, so that
a benchmark can time another version of valvejax imported from a worktree)."""

import time

import jax
import jax.numpy as jnp

LM_LIMITS = (1e-10, 1e-10, 1e-10, 0.0)
"""ftol, xtol, gtol, se_tol of the timed LM solves: tolerances that stop only at max_iter or a converged test."""


def lm_args(dynamic, prob, theta0, max_iter: int = 30):
    """The arguments of `lm._lm_solve` for `prob` from `theta0` (`dynamic`: the version's `_jit_cache.dynamic`)."""
    return (dynamic(prob), theta0, jnp.asarray(max_iter), *(jnp.asarray(x, dtype=jnp.float64) for x in LM_LIMITS))


def lower_and_compile(jitted, *args):
    """(lowering s, XLA compile s, the compiled program) of an `eqx.filter_jit` / `jax.jit` function."""
    t0 = time.perf_counter()
    low = jitted.lower(*args)
    t1 = time.perf_counter()
    comp = low.compile()
    return t1 - t0, time.perf_counter() - t1, comp


def timed(f, *args):
    """(wall seconds, result) of `f(*args)`, its arrays ready."""
    t0 = time.perf_counter()
    out = jax.block_until_ready(f(*args))
    return time.perf_counter() - t0, out
