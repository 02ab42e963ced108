"""Simulating an `Axis` in closed loop from a reference position (contract.md,
"Closed-loop records").

At each sample time t_k the controller reads q(t_k) and its memory and sets
the voltage u_k, held until t_{k+1} (zero-order hold: the vector field jumps
at every sample, so each sample interval is integrated as one smooth piece).
Between samples the mechanics are integrated by fixed-step RK4
(`STEP_POLICY.for_closed_loop`, dividing each sample step evenly), so the
whole record is one `lax.scan` over samples with the controller's memory in
its carry: differentiable in forward mode (`jax.jacfwd`, the fit) and in
reverse mode (each sample is checkpointed).
"""

import equinox as eqx
import jax
import jax.numpy as jnp

from .._custom_types import Array, ArrayLike, Float, Int, RealScalarLike
from .._model.axis import Axis
from .._results import RESULTS, SOLVER_RESULTS
from .methods import STEP_POLICY, FixedStep
from .rk4 import rk4


class ClosedLoopSolution(eqx.Module):
    """A closed-loop run sampled at the controller's sample times.

    **Arguments:** `ts` (s), `q` (position, m), `v` (velocity, m/s), `u` (control
    voltage after saturation, V), `force` (the drive force gtau u, N), `F`
    (friction force without `Fv`, N), `status` (0 ok, 2 a non-finite state: the
    `SOLVER_RESULTS` codes).
    """

    ts: Float[Array, " n"]
    q: Float[Array, " n"]
    v: Float[Array, " n"]
    u: Float[Array, " n"]
    force: Float[Array, " n"]
    F: Float[Array, " n"]
    status: Int[Array, ""]

    @property
    def result(self):
        """The outcome as a `RESULTS` item (`SOLVER_RESULTS[status]`)."""
        return RESULTS.where(self.status == 0, SOLVER_RESULTS[0], SOLVER_RESULTS[2])


def start_velocity(t: Float[ArrayLike, " n"], q: Float[ArrayLike, " n"]) -> float:
    """The velocity (m/s) of a record's first sample step, (q1 - q0) / (t1 - t0):
    the start that `simulate_closed_loop` uses for a measured record."""
    return float((q[1] - q[0]) / (t[1] - t[0]))


def simulate_closed_loop(axis: Axis, ts: Float[ArrayLike, " n"], q_ref: Float[ArrayLike, " n"],
                         pulse: Float[ArrayLike, " n"] | None = None, *, q0: RealScalarLike = 0.0,
                         v0: RealScalarLike = 0.0, method: FixedStep | None = None) -> ClosedLoopSolution:
    """Simulate `axis` in closed loop from the reference `q_ref` (m) at the
    sample times `ts` (s, uniform: the controller runs at each of them).

    **Arguments:**

    - `axis`: the `Axis` (mass, friction, drive gain, offset, controller).
    - `ts`: the sample times (s), spaced by the controller's `dt` (the RK4
      steps divide `dt`; a record's step is checked on reading).
    - `q_ref`: the reference position at `ts` (m).
    - `pulse`: a voltage added to the controller's output before saturation at `ts` (V), or None.
    - `q0`, `v0`: the start (m, m/s); the controller's memory starts as if the
      axis had moved at `v0` before (`AbstractController.init_memory`).
    - `method`: a `FixedStep` (default `STEP_POLICY.for_closed_loop` of the sample step).

    **Returns:** a `ClosedLoopSolution` at `ts`; traceable (jit, vmap, jacfwd).
    """
    ts = jnp.asarray(ts, float)
    q_ref = jnp.asarray(q_ref, float)
    pulse = jnp.zeros_like(q_ref) if pulse is None else jnp.asarray(pulse, float)
    h_sample = float(axis.controller.dt)  # the record's sample step (`check_closed_loop_record`)
    method = STEP_POLICY.for_closed_loop(h_sample) if method is None else method
    n_sub = max(1, int(round(h_sample / method.dt)))
    hs = jnp.concatenate([jnp.diff(ts), jnp.zeros((1,))])
    y0 = axis.init_state(q0, v0)
    m0 = axis.controller.init_memory(q0, v0)

    def f(u):
        return lambda t, y: axis.rhs(y, u)

    @jax.checkpoint
    def body(carry, xs):
        y, mem = carry
        qr, pu, h = xs
        u, mem = axis.controller.control(qr, y[0], mem, pu)
        out = (y[0], y[1], u, axis.friction_force(y))
        fu, hh = f(u), h / n_sub
        y = jax.lax.fori_loop(0, n_sub, lambda _, yy: rk4(fu, 0.0, yy, hh), y)  # (a loop, not written out:
        # half the compile time and run time, benchmarks/results/bench_closed_loop.md)
        return (y, mem), out

    (y_end, _), (q, v, u, F) = jax.lax.scan(body, (y0, m0), (q_ref, pulse, hs))
    finite = jnp.all(jnp.isfinite(q)) & jnp.all(jnp.isfinite(u)) & jnp.all(jnp.isfinite(y_end))
    return ClosedLoopSolution(ts=ts, q=q, v=v, u=u, force=axis.gtau * u, F=F,
                              status=jnp.where(finite, 0, 2).astype(int))
