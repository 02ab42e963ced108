"""Integration with diffrax (float64): solver, step control, adjoints,
batching and failure reporting.

Two methods, chosen from measurements on this problem (`experiments/bench_simulate.py`;
the numbers are in `benchmarks/results/bench_simulate.md`):

- `Adaptive`: Tsit5 with a PI controller (pcoeff = icoeff = 0.3) on a state
  scaled by per-state magnitudes (0.1 A, 1e-4 m, 1e-3 m/s, 1e-6 m: one atol
  is then a per-state absolute tolerance), every corner of the drive declared
  in `jump_ts`, and the step bounded by `stable_dtmax` (the explicit
  stability limit of the sticking valve's stiff modes, without which
  forward-mode tangents blow up). Fast without dither, when the solver can
  take long steps between stick-slip events. In forward mode it runs in
  `tsit5.solve_tsit5`: diffrax's Tsit5 tableau, dense output and PI rule in
  one lean `lax.while_loop` (diffeqsolve's stages run in a checkpointed inner
  loop); reverse mode, or `engine="diffeqsolve"`, uses `diffrax.diffeqsolve`.
- `FixedStep`: classical RK4 at constant dt in `lax.scan` (checkpointed per
  output sample for reverse mode). With dither the solution oscillates all the
  time and an adaptive solver pays for error control and rejected steps
  without gaining step length (step counts: `benchmarks/results/bench_simulate.md`).

`simulate(method=None)` picks between them by `STEP_POLICY.for_drive`
(`methods.py`). Failures (max steps, non-finite state) are `RESULTS` items:
with `throw=True` they are raised through `eqx.error_if` (as
`SimulationError` in eager use); under jit/vmap (`throw=False`) they are
reported per element in `Solution.result` / `Solution.status`.
"""


import diffrax as dfx
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.flatten_util import ravel_pytree
from jaxtyping import Array, ArrayLike, Float, Int

from .._exported import exported_jit
from .._jit_cache import dynamic
from .._drives import AbstractDrive, AveragedPWM, CurrentDrive, FourierPWM, SineDither, VoltageDrive
from .._model.valve import Valve, evaluate
from .._results import RESULTS, SOLVER_RESULTS, SimulationError, message
from .._signals import Chirp, LogSignal, PiecewiseLinear, Sampled, Sine, Spline
from .methods import STEP_POLICY, AbstractMethod, Adaptive, FixedStep, output_times
from .rk4 import rk4_solve, scaled_rhs
from .tsit5 import solve_tsit5

class Solution(eqx.Module):
    """Sampled trajectories (SI; q in the output's unit) and the solver's outcome.

    **Arguments:** `ts` (s), `u_cmd` (command, V), `u` (applied voltage, V), `i` (A),
    `x` (m), `v` (m/s), `z` (LuGre bristle deflection, m), `q` (the output after
    all effects), `F` (friction force, N), `ys` (the whole state), `status` (an
    int code into `SOLVER_RESULTS`: 0 ok, 1 max steps, 2 non-finite, 3 other),
    `n_steps` (solver steps taken).
    """

    ts: Float[Array, " n"]
    u_cmd: Float[Array, " n"]
    u: Float[Array, " n"]
    i: Float[Array, " n"]
    x: Float[Array, " n"]
    v: Float[Array, " n"]
    z: Float[Array, " n"]
    q: Float[Array, " n"]
    F: Float[Array, " n"]
    ys: Float[Array, "n state"]
    status: Int[Array, ""]
    n_steps: Int[Array, ""]

    @property
    def ok(self):
        """True where the simulation succeeded."""
        return self.status == 0

    @property
    def result(self):
        """The outcome as a `RESULTS` item."""
        r = SOLVER_RESULTS[0]
        for code in range(len(SOLVER_RESULTS) - 1, 0, -1):
            r = RESULTS.where(self.status == code, SOLVER_RESULTS[code], r)
        return r


def spectral_radius_estimate(A, n_squarings=5):
    """||A^(2^n)||_F^(1/2^n) (>= the spectral radius, -> it as n grows),
    by repeated normalised squaring: jnp-only, so it runs on any device."""
    log_rho = 0.0
    w = 1.0
    for _ in range(n_squarings):
        c = jnp.linalg.norm(A) + 1e-300
        log_rho = log_rho + w * jnp.log(c)
        A = (A / c) @ (A / c)
        w = w / 2
    return jnp.exp(log_rho + w * jnp.log(jnp.linalg.norm(A) + 1e-300))


# |R(z)| of Tsit5's stability function on the negative real axis: 0.18 at
# z = -2.5, 0.39 at -3.0, 0.99 at -3.5 (and within 0.02 of that along the
# sticking valve's eigenvalue direction, -915 +- 90j 1/s): 3.0 keeps
# perturbations and tangents damped by ~2.5x per step while taking 17 % fewer
# steps than 2.5 (the spectral-radius estimate after 10 squarings is 0.4 %
# above the true 919 1/s of the thesis valve; after 5 it was 10 % high).
STABILITY_FACTOR = 3.0


def stable_dtmax(valve, drive, y_rest):
    """Largest step (s) that keeps Tsit5 stable on the stiff modes of the
    resting (sticking) valve: STABILITY_FACTOR / spectral radius of the vector
    field's Jacobian at rest (coil R/L, bristle stiffness and damping).

    The step controller watches the state only. While the spool sticks the
    state is nearly constant and Tsit5's steps grow past its stability limit;
    the state does not notice (its perturbations are round-off) but the
    forward-mode tangents do and blow up; with this bound jacfwd agrees with
    finite differences (tests/test_gradients.py; numbers in `benchmarks/results/bench_simulate.md`).
    """
    scale = valve.state_scale()
    J = jax.jacfwd(lambda y: scaled_rhs(0.0, y, (valve, drive, scale)))(y_rest / scale)
    return STABILITY_FACTOR / jax.lax.stop_gradient(spectral_radius_estimate(J, n_squarings=10))


def _continuous(drive) -> bool:
    """True when the drive is known to be continuous in t (its corners are
    kinks, not jumps), so the FSAL derivative stays valid across them."""
    def signal_ok(sig):
        if isinstance(sig, PiecewiseLinear):
            return len(set(sig.times)) == len(sig.times)
        return isinstance(sig, (Sine, Chirp, Sampled, LogSignal, Spline))

    if isinstance(drive, VoltageDrive):
        return (signal_ok(drive.cmd) and (drive.dither is None or type(drive.dither) is SineDither)
                and type(drive.pwm) in (AveragedPWM, FourierPWM))
    if isinstance(drive, CurrentDrive):
        return signal_ok(drive.cmd) and signal_ok(drive.cur)
    return False


def _adaptive(valve, drive, ts, y0, method: Adaptive, adjoint, h_out: float):
    scale = valve.state_scale()
    solver = {"tsit5": dfx.Tsit5(), "dopri5": dfx.Dopri5(), "dopri8": dfx.Dopri8(),
              "kvaerno5": dfx.Kvaerno5()}[method.solver]
    dtmax = stable_dtmax(valve, drive, y0) if method.solver != "kvaerno5" else None
    if method.dtmax is not None:
        dtmax = method.dtmax if dtmax is None else jnp.minimum(dtmax, method.dtmax)
    corners = drive.corners
    if method.engine == "lean" and method.solver == "tsit5" and adjoint == "forward":
        # the valve's and drive's arrays enter the loop as one vector: XLA
        # carries every loop-invariant operand in the while loop's tuple, and
        # one operand instead of ~20 scalars is ~10 % faster per step here
        arrays, static = eqx.partition((valve, drive), eqx.is_array)
        packed, unravel = ravel_pytree(arrays)

        def f(t, y):
            vl, dr = eqx.combine(unravel(packed), static)
            return scaled_rhs(t, y, (vl, dr, scale))

        ys, status, n = solve_tsit5(f, ts, y0 / scale, h_out_static=h_out, jump_ts=corners,
                                    restart_at_jumps=not _continuous(drive), rtol=method.rtol, atol=method.atol,
                                    pcoeff=method.pcoeff, icoeff=method.icoeff, dtmax=dtmax,
                                    max_steps=method.max_steps)
        return ys * scale, status, n
    pid = dfx.PIDController(rtol=method.rtol, atol=method.atol, pcoeff=method.pcoeff,
                            icoeff=method.icoeff, dtmax=dtmax)
    ctrl = dfx.ClipStepSizeController(pid, jump_ts=jnp.asarray(corners, dtype=float)) if corners else pid
    adj = dfx.ForwardMode() if adjoint == "forward" else dfx.RecursiveCheckpointAdjoint()
    sol = dfx.diffeqsolve(
        dfx.ODETerm(scaled_rhs), solver, t0=ts[0], t1=ts[-1], dt0=1e-5, y0=y0 / scale,
        args=(valve, drive, scale), saveat=dfx.SaveAt(ts=ts), stepsize_controller=ctrl,
        max_steps=method.max_steps, adjoint=adj, throw=False,
    )
    ys = sol.ys * scale
    res = sol.result
    status = jnp.where(res == dfx.RESULTS.successful, 0,
                       jnp.where(res == dfx.RESULTS.max_steps_reached, 1, 3))
    return ys, status, sol.stats["num_steps"]


@exported_jit
def integrate(valve: Valve, drive: AbstractDrive, ts, y0, method, adjoint, h_out: float, throw: bool = False):
    ts_j = jnp.asarray(ts)
    if y0 is None:  # built here, not eagerly: ~0.5 ms of dispatch per call
        y0 = valve.init_state(i0=drive.current(ts_j[0]) if drive.current_driven else 0.0)
    if isinstance(method, FixedStep):
        ys, status, n = rk4_solve(valve, drive, ts_j, y0, method, h_out)
    else:
        ys, status, n = _adaptive(valve, drive, ts_j, y0, method, adjoint, h_out)
    _, obs = jax.vmap(lambda t, y: evaluate(valve, drive, t, y))(ts_j, ys)
    finite = jnp.all(jnp.isfinite(ys))
    status = jnp.where((status == 0) & ~finite, 2, status)
    u_cmd = jax.vmap(drive.command)(ts_j)
    sol = Solution(ts=ts_j, u_cmd=u_cmd, u=obs["u"], i=obs["i"], x=obs["x"], v=obs["v"],
                   z=obs["z"], q=obs["q"], F=obs["F"], ys=ys, status=status, n_steps=n)
    if throw:
        for code in range(1, len(SOLVER_RESULTS)):
            sol = SOLVER_RESULTS[code].error_if(sol, status == code)
    return sol


def _adjoint(adjoint) -> dfx.AbstractAdjoint:
    if isinstance(adjoint, (dfx.ForwardMode, dfx.RecursiveCheckpointAdjoint)):
        return adjoint
    if adjoint == "forward":  # deprecated spelling
        return dfx.ForwardMode()
    if adjoint == "reverse":
        return dfx.RecursiveCheckpointAdjoint()
    raise ValueError(f"adjoint must be diffrax.ForwardMode() or diffrax.RecursiveCheckpointAdjoint(), not {adjoint!r}")


def _method(method, drive) -> AbstractMethod:
    if method is None or method == "auto":
        return STEP_POLICY.for_drive(drive)
    if method == "adaptive":  # deprecated spellings
        return STEP_POLICY.adaptive()
    if method == "fixed":
        return FixedStep()
    if not isinstance(method, AbstractMethod):
        raise TypeError(f"method must be an AbstractMethod (Adaptive(), FixedStep(dt)) or None, not {method!r}")
    return method


def simulate(valve: Valve, drive: AbstractDrive, *, fs: float = 1000.0, ts: ArrayLike | None = None,
             y0: ArrayLike | None = None, method: AbstractMethod | None = None,
             adjoint: dfx.AbstractAdjoint = dfx.ForwardMode(), throw: bool = True) -> Solution:
    """Simulate `valve` under `drive`.

    **Arguments:**

    - `valve`: the `Valve` (SI parameters).
    - `drive`: a `VoltageDrive` or `CurrentDrive` (its `t1` ends the run).
    - `fs`: output sampling rate (Hz), from 0 to `drive.t1`, unless `ts` is given.
    - `ts`: uniform output times (s).
    - `y0`: the initial state (default: at rest, `Valve.init_state`).
    - `method`: `Adaptive()`, `FixedStep(dt)`, or None for `STEP_POLICY.for_drive(drive)`.
    - `adjoint`: `diffrax.ForwardMode()` (jacfwd/jvp, least squares) or
      `diffrax.RecursiveCheckpointAdjoint()` (checkpointed reverse mode, grad of scalar losses).
    - `throw`: raise `SimulationError` on failure (through `eqx.error_if`); with
      False read `Solution.result` (needed under vmap).

    **Returns:** a `Solution` sampled at `ts`.
    """
    if ts is None:
        ts = output_times(drive.t1, fs)
    ts = np.asarray(ts, dtype=float)
    if ts.ndim != 1 or len(ts) < 2:
        raise ValueError("ts must be a 1-D array of at least two times")
    method = _method(method, drive)
    adj = "forward" if isinstance(_adjoint(adjoint), dfx.ForwardMode) else "reverse"
    if isinstance(method, FixedStep):
        d = np.diff(ts)
        if not np.allclose(d, d[0], rtol=1e-9, atol=0):
            raise ValueError("FixedStep needs uniformly spaced ts")
    traced = any(isinstance(x, jax.core.Tracer) for x in jax.tree.leaves((valve, drive, y0)))
    try:
        return integrate(dynamic(valve), drive, ts, y0, method, adj, float(ts[1] - ts[0]), bool(throw))
    except eqx.EquinoxRuntimeError as exc:
        if traced:
            raise
        msg = next((message(r) for r in SOLVER_RESULTS[1:] if message(r) in str(exc)), "solver failed")
        raise SimulationError(f"simulation failed: {msg}") from None


def check(sol: Solution) -> Solution:
    """Raise if any element of `sol` failed (eager use only; a traced `sol`
    passes through).

    **Arguments:**

    - `sol`: a `Solution`, batched (`simulate_batch`) or not.

    **Returns:** `sol` unchanged.

    **Raises:** `SimulationError` naming the failure and the batch elements.
    """
    status = sol.status
    if isinstance(status, jax.core.Tracer):
        return sol
    st = np.asarray(status)
    if np.any(st != 0):
        bad = np.flatnonzero(st.reshape(-1) != 0)
        codes = sorted(set(int(c) for c in st.reshape(-1)[bad]))
        msg = "; ".join(message(SOLVER_RESULTS[c]) for c in codes)
        where = "" if st.ndim == 0 else f" in batch element(s) {bad[:10].tolist()}"
        raise SimulationError(f"simulation failed{where}: {msg}")
    return sol


def simulate_batch(valves: Valve, drive: AbstractDrive, *, fs: float = 1000.0, ts: ArrayLike | None = None,
                   method: AbstractMethod | None = None,
                   adjoint: dfx.AbstractAdjoint = dfx.ForwardMode()) -> Solution:
    """`simulate` vmapped over a batch of valves.

    **Arguments:**

    - `valves`: a `Valve` with a leading batch axis on every array leaf (e.g.
      from `jax.vmap` of `set_params`).
    - `drive`, `fs`, `ts`, `method`, `adjoint`: as `simulate`.

    **Returns:** a `Solution` with a leading batch axis. It never raises: read
    `Solution.status` / `Solution.result` per element, or call `check`.
    """
    if ts is None:
        ts = output_times(drive.t1, fs)
    ts = np.asarray(ts, dtype=float)
    method = _method(method, drive)
    adj = "forward" if isinstance(_adjoint(adjoint), dfx.ForwardMode) else "reverse"

    def one(vl):
        return integrate(vl, drive, ts, None, method, adj, float(ts[1] - ts[0]))

    return eqx.filter_vmap(one)(valves)
