"""A lean adaptive Tsit5 loop for small ODEs on CPU (forward mode).

diffrax's `diffeqsolve` runs every Runge-Kutta stage inside a checkpointed
while loop and every step through its generic controller, saving and event
machinery: on this 4-state valve that is ~3.4 us per step against ~0.3 us of
vector-field work (benchmarks/bench_simulate.py). This loop takes diffrax's
Tsit5 tableau (`diffrax.Tsit5.tableau`) and the polynomials of its 5th-order
dense interpolation and runs them unrolled inside one
`lax.while_loop`, with diffrax's PI rule (safety 0.9, factor in [0.2, 10],
error order 6, RMS norm, stop-gradient on the step size), a step bound
`dtmax`, and the kinks of the drive hit exactly (`jump_ts`, vector field
re-evaluated just after each).

Differentiable in forward mode (jvp/jacfwd, vmap); reverse mode goes through
`diffeqsolve` with checkpointing instead (see solve.py).
"""

import diffrax as dfx
import jax
import jax.numpy as jnp
import numpy as np

_TAB = dfx.Tsit5.tableau
_A = [np.asarray(r, dtype=float) for r in _TAB.a_lower]
_C = np.concatenate([[0.0], np.asarray(_TAB.c, dtype=float)])
_B_ERR = np.asarray(_TAB.b_error, dtype=float)
_ERROR_ORDER = 6.0  # diffrax: order + 1 for an ODE
SAFETY, FACTOR_MIN, FACTOR_MAX = 0.9, 0.2, 10.0
MAX_STEP_S = 3e-3  # sample slots per step: K = ceil(MAX_STEP_S / sample spacing), bounding the step
# (measured, thesis-sim at 1 kHz: 4e-3 s, K = 4, took 6512 steps instead of 6800 but 8.0-8.3 ms instead of 6.5-6.7)


def tsit5_step(f, t, y, f0, h):
    """One Tsit5 step of length h from (t, y) with f0 = f(t, y) (FSAL).

    Returns y1, the embedded error estimate, the stage increments h k_i
    (7, n) for the dense interpolation, and f(t + h, y1)."""
    ks = [f0]
    for a, c in zip(_A, _C[1:]):
        yi = y + h * sum(float(a[j]) * ks[j] for j in range(len(a)))
        ks.append(f(t + c * h, yi))
    y1 = yi  # the last row of a_lower is b_sol (FSAL): the 7th stage is at y1
    err = h * sum(float(e) * k for e, k in zip(_B_ERR, ks) if e != 0.0)
    return y1, err, h * jnp.stack(ks), ks[-1]


def tsit5_dense(theta, y0, hk):
    """Tsit5's 5th-order dense output at theta = (t - t0)/h in [0, 1]
    (shape (q,)) from y0 (n,) and the stage increments hk (7, n): the
    polynomials of diffrax's `_Tsit5Interpolation`, written as elementwise
    multiply-adds (XLA:CPU runs a tiny `dot` as a library call costing more
    than the whole step)."""
    t = theta[:, None]
    b = (
        -1.0530884977290216 * t * (t - 1.3299890189751412) * (t**2 - 1.4364028541716351 * t + 0.7139816917074209),
        0.1017 * t**2 * (t**2 - 2.1966568338249754 * t + 1.2949852507374631),
        2.490627285651252793 * t**2 * (t**2 - 2.38535645472061657 * t + 1.57803468208092486),
        -16.54810288924490272 * (t - 1.21712927295533244) * (t - 0.61620406037800089) * t**2,
        47.37952196281928122 * (t - 1.203071208372362603) * (t - 0.658047292653547382) * t**2,
        -34.87065786149660974 * (t - 1.2) * (t - 0.666666666666666667) * t**2,
        2.5 * (t - 1) * (t - 0.6) * t**2,
    )
    return y0[None, :] + sum(bi * hk[i][None, :] for i, bi in enumerate(b))


def solve_tsit5(f, ts, y0, *, h_out_static, jump_ts=(), restart_at_jumps=True, rtol=1e-8, atol=1e-8, pcoeff=0.3, icoeff=0.3,
                dtmax=None, max_steps=400_000, dt0=1e-5, ring_rows=12):
    """Integrate y' = f(t, y) (y a 1-D array) from ts[0] to ts[-1], saving y
    at every ts (uniform, s; h_out_static = their spacing as a Python float)
    by dense interpolation.

    jump_ts: static times (s) where the vector field has a kink or jump; steps
    end exactly on them, and with restart_at_jumps (needed when f jumps there,
    not when it only kinks) f is re-evaluated just past them. Returns (ys (len(ts), n), status, n_steps) with status
    0 ok, 1 max steps, 2 non-finite state.

    Layout: an outer `lax.scan` over chunks of M samples around an inner
    `lax.while_loop` of steps whose carry holds only a ring of `ring_rows`
    samples, written by selects: on XLA:CPU a long array read or updated
    inside a while loop costs more per iteration than the Tsit5 step itself
    (~0.35 us here), a select-written ring of <= 16 rows almost nothing. A step that passes the chunk's end leaves
    its later samples in the ring's last K + 1 rows for the next chunk.
    """
    ts = jnp.asarray(ts)
    n_out = ts.shape[0]
    t0, t1 = ts[0], ts[-1]
    # sample slots filled per step: bounds the step to K sample intervals
    # (3 ms at 1 kHz; the valve's own stability bound is ~2.5 ms)
    K = int(np.clip(np.ceil(MAX_STEP_S / float(h_out_static) - 1e-9), 1, 8))
    M = max(1, int(ring_rows) - K - 1)
    n_rows = M + K + 1
    n_chunks = -(-(n_out - 1) // M)
    h_out = (t1 - t0) / (n_out - 1)
    corners = np.asarray(sorted(set(float(c) for c in jump_ts)), dtype=float)
    dtmax = jnp.inf if dtmax is None else dtmax
    b1 = (icoeff + pcoeff) / _ERROR_ORDER
    b2 = pcoeff / _ERROR_ORDER
    n_y = jnp.shape(y0)[0]
    rows = jnp.arange(n_rows)[:, None]

    def step(s, base):
        t, y, f0, h, e_prev, k, ring, n, bad = s
        t_stop = t1  # the next corner after t (a select per static corner: no gather)
        for c in corners[::-1].tolist():
            t_stop = jnp.where(c > t, c, t_stop)
        t_stop = jnp.minimum(t_stop, t1)
        h_try = jnp.minimum(jnp.minimum(h, dtmax), K * h_out_static)
        hit = t + h_try >= t_stop
        # a step that hits a kink ends one ulp before it (as diffrax's
        # ClipStepSizeController), so no stage sees the far side of a jump
        t_new = jnp.where(hit, jnp.nextafter(t_stop, -jnp.inf), t + h_try)
        h_eff = t_new - t
        y1, err, hk, f1 = tsit5_step(f, t, y, f0, h_eff)
        sc = jnp.maximum(jnp.abs(y), jnp.abs(y1))
        en = jax.lax.stop_gradient(jnp.sqrt(jnp.mean((err / (atol + rtol * sc)) ** 2)))
        nan = ~jnp.isfinite(en)  # a non-finite stage or state makes the norm non-finite
        en = jnp.where(nan, jnp.inf, en)
        accept = en <= 1.0
        # dense output at the sample times in (t, t_new], into the ring
        # sample times computed, not gathered: a dynamic slice of a long array
        # inside the loop doubles its cost on XLA:CPU
        idx = k + jnp.arange(K + 1)
        # the last sample is t1 itself: t0 + (n_out - 1) h_out can round one ulp past t1, where no step ends
        tq = jnp.where(idx < n_out - 1, t0 + idx * h_out, jnp.where(idx == n_out - 1, t1, jnp.inf))
        t_end = jnp.where(hit, t_stop, t_new)
        ok = accept & (tq <= t_end)
        vals = tsit5_dense(jnp.minimum((tq - t) / jnp.where(h_eff > 0, h_eff, 1.0), 1.0), y, hk)
        for q in range(K + 1):
            ring = jnp.where((rows == k + q - base) & ok[q], vals[q][None, :], ring)
        k = k + jnp.sum(ok)
        # PI step-size control (diffrax's PIDController rule)
        inv = 1.0 / jnp.maximum(en, 1e-10)
        factor = SAFETY * inv ** b1 * e_prev ** b2
        factor = jnp.clip(factor, jnp.where(accept, 1.0, FACTOR_MIN), jnp.where(accept, FACTOR_MAX, SAFETY))
        factor = jnp.where(nan, FACTOR_MIN, factor)
        h_next = jax.lax.stop_gradient(h_eff * factor)
        # after a jump restart from the derivative just past it (a where is
        # cheaper than a cond here)
        f_next = jnp.where(hit, f(jnp.nextafter(t_stop, jnp.inf), y1), f1) if restart_at_jumps else f1
        return (jnp.where(accept, t_end, t), jnp.where(accept, y1, y), jnp.where(accept, f_next, f0),
                h_next, jnp.where(accept, jnp.maximum(en, 1e-4), e_prev), k, ring,
                n + (t < t1),  # under vmap finished elements idle through the loop
                bad | (nan & (h_eff < 1e-14)))

    def run_chunk(s, c):
        base = 1 + c * M  # the chunk's first sample

        def cond(s):
            t, k, n, bad = s[0], s[5], s[7], s[8]
            return (k < base + M) & (t < t1) & (n < max_steps) & ~bad

        s = jax.lax.while_loop(cond, lambda s: step(s, base), s)
        ring = s[6]
        nxt = jnp.concatenate([ring[M:], jnp.zeros((M, n_y), ring.dtype)])
        return s[:6] + (nxt,) + s[7:], ring[:M]

    s0 = (t0, y0, f(t0, y0), jnp.asarray(dt0, float), jnp.asarray(1.0),
          jnp.asarray(1),
          jnp.zeros((n_rows, n_y), dtype=jnp.result_type(y0, float)), jnp.asarray(0), jnp.asarray(False))
    s, blocks = jax.lax.scan(run_chunk, s0, jnp.arange(n_chunks))
    ys = jnp.concatenate([y0[None], blocks.reshape(-1, n_y)[: n_out - 1]])
    t, n, bad = s[0], s[7], s[8]
    status = jnp.where(bad | ~jnp.all(jnp.isfinite(ys)), 2, jnp.where(t < t1, 1, 0))
    return ys, status, n
