"""Integration with diffrax (float64): solver, step control, adjoints,
batching and failure reporting.

Two methods, chosen from measurements on this problem (experiments/bench_simulate.py):

- `Adaptive`: Tsit5 with a PI controller (pcoeff = icoeff = 0.3) on a state
  scaled by per-state magnitudes (0.1 A, 1e-4 m, 1e-3 m/s, 1e-6 m: one atol
  is then a per-state absolute tolerance), every corner of the drive declared
  in `jump_ts`, and the step bounded by `stable_dtmax` (the explicit
  stability limit of the sticking valve's stiff modes, without which
  forward-mode tangents blow up). Fast without dither, when the solver can
  take long steps between stick-slip events (thesis-sim: ~7700 steps).
  In forward mode it runs in `_tsit5_loop.solve_tsit5`: diffrax's Tsit5
  tableau, dense output and PI rule in one lean `lax.while_loop`, about 2x
  faster here than `diffeqsolve` (whose stages run in a checkpointed inner
  loop); reverse mode, or `engine="diffeqsolve"`, uses `diffrax.diffeqsolve`.
- `FixedStep`: classical RK4 at constant dt in `lax.scan` (checkpointed per
  output sample for reverse mode). With dither the solution oscillates all the
  time and an adaptive solver pays for error control and rejected steps
  without gaining step length (2 % 100 Hz: 109k adaptive steps vs 60k RK4).

`simulate(method="auto")` picks between them by `choose_method`. Failures (max steps, non-finite state) raise
`SimulationError` in eager use and are reported per element in
`Solution.status` under jit/vmap (`throw=False`).
"""


from typing import ClassVar

import diffrax as dfx
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.flatten_util import ravel_pytree

from ._tsit5_loop import solve_tsit5
from .signals import AbstractDrive
from .valve import Valve, evaluate

STATUS = {0: "ok", 1: "maximum number of solver steps reached", 2: "non-finite state", 3: "solver failed"}


class SimulationError(RuntimeError):
    """The solver failed (see the message)."""


class AbstractMethod(eqx.Module):
    """How to integrate."""


class Adaptive(AbstractMethod):
    """Tsit5 + PI step control on the scaled state; tolerances in scaled units.

    engine: "lean" (forward mode through `_tsit5_loop.solve_tsit5`; reverse
    mode falls back to diffeqsolve) or "diffeqsolve" (always diffrax's loop).
    """

    rtol: float = eqx.field(static=True, default=1e-8)
    atol: float = eqx.field(static=True, default=1e-8)
    pcoeff: float = eqx.field(static=True, default=0.3)
    icoeff: float = eqx.field(static=True, default=0.3)
    max_steps: int = eqx.field(static=True, default=400_000)
    dtmax: float | None = eqx.field(static=True, default=None)
    solver: str = eqx.field(static=True, default="tsit5")
    engine: str = eqx.field(static=True, default="lean")


class FixedStep(AbstractMethod):
    """Classical RK4 at constant dt (s), in `lax.scan`."""

    dt: float = eqx.field(static=True, default=2.5e-4)


class Solution(eqx.Module):
    """Sampled trajectories (SI; q in the output's unit) and solver status.

    status: 0 ok, 1 max steps, 2 non-finite, 3 other failure (see STATUS).
    """

    ts: jnp.ndarray
    u_cmd: jnp.ndarray
    u: jnp.ndarray
    i: jnp.ndarray
    x: jnp.ndarray
    v: jnp.ndarray
    z: jnp.ndarray
    q: jnp.ndarray
    F: jnp.ndarray
    ys: jnp.ndarray
    status: jnp.ndarray
    n_steps: jnp.ndarray

    @property
    def ok(self):
        return self.status == 0


def output_times(t1: float, fs: float) -> np.ndarray:
    """0, 1/fs, ..., t1 (s)."""
    n = int(round(t1 * fs))
    return np.arange(n + 1) / fs


def _scaled_rhs(t, ys, args):
    valve, drive, scale = args
    dy, _ = evaluate(valve, drive, t, ys * scale)
    return dy / scale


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
    field's Jacobian at rest (coil R/L, bristle stiffness and damping;
    ~923 1/s for the thesis valve, so ~3.25e-3 s).

    The step controller watches the state only. While the spool sticks the
    state is nearly constant and Tsit5's steps grow past its stability limit;
    the state does not notice (its perturbations are round-off) but the
    forward-mode tangents do and blow up (jacfwd reached 1e25-1e52 on
    thesis-exp without this bound; with it, it agrees with finite differences).
    """
    scale = valve.state_scale()
    J = jax.jacfwd(lambda y: _scaled_rhs(0.0, y, (valve, drive, scale)))(y_rest / scale)
    return STABILITY_FACTOR / jax.lax.stop_gradient(spectral_radius_estimate(J, n_squarings=10))


def _continuous(drive) -> bool:
    """True when the drive is known to be continuous in t (its corners are
    kinks, not jumps), so the FSAL derivative stays valid across them."""
    from .logs import LogSignal, Spline
    from .signals import (AveragedPWM, Chirp, CurrentDrive, FourierPWM, PiecewiseLinear, Sampled, Sine,
                          SineDither, VoltageDrive)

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
            return _scaled_rhs(t, y, (vl, dr, scale))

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
        dfx.ODETerm(_scaled_rhs), solver, t0=ts[0], t1=ts[-1], dt0=1e-5, y0=y0 / scale,
        args=(valve, drive, scale), saveat=dfx.SaveAt(ts=ts), stepsize_controller=ctrl,
        max_steps=method.max_steps, adjoint=adj, throw=False,
    )
    ys = sol.ys * scale
    res = sol.result
    status = jnp.where(res == dfx.RESULTS.successful, 0,
                       jnp.where(res == dfx.RESULTS.max_steps_reached, 1, 3))
    return ys, status, sol.stats["num_steps"]


def rk4_step(valve, drive, scale, t, y, h, drive_half=None, drive_end=None):
    """One classical RK4 step of length h (s) of the vector field on the
    scaled state y (physical state / scale). drive_half, drive_end: the
    drive to use at t + h/2 and t + h (default `drive`; `_rk4_presampled`
    passes values sampled there)."""
    dh = drive if drive_half is None else drive_half
    de = drive if drive_end is None else drive_end
    k1 = _scaled_rhs(t, y, (valve, drive, scale))
    k2 = _scaled_rhs(t + h / 2, y + h / 2 * k1, (valve, dh, scale))
    k3 = _scaled_rhs(t + h / 2, y + h / 2 * k2, (valve, dh, scale))
    k4 = _scaled_rhs(t + h, y + h * k3, (valve, de, scale))
    return y + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)


UNROLL_SUBSTEPS = 8  # RK4 substeps per sample written out rather than looped


class _FrozenCurrent(AbstractDrive):
    """A current drive whose current (A) and voltage (V) are values sampled
    beforehand (inside `_rk4_presampled`)."""

    u: jnp.ndarray
    i: jnp.ndarray
    current_driven: ClassVar[bool] = True

    def voltage(self, t):
        return self.u

    def command(self, t):
        return self.u

    def current(self, t):
        return self.i


def _rk4(valve, drive, ts, y0, method: FixedStep, h_out: float):
    """Current drives (a measured current's spline: the fits) are presampled;
    voltage drives are evaluated in the loop: formulas (ramps, sine dither)
    are cheaper there than rows read from an array (measured, thesis-sim 2 %
    100 Hz: 18.3-20.2 ms evaluated, 24.7-25.7 ms presampled)."""
    if drive.current_driven:
        return _rk4_presampled(valve, drive, ts, y0, method, h_out)
    return _rk4_direct(valve, drive, ts, y0, method, h_out)


def _rk4_direct(valve, drive, ts, y0, method: FixedStep, h_out: float):
    """RK4 at h = h_out / n_sub between samples, the drive evaluated in the loop
    (the substeps in an inner scan: unrolled, the 2 % 100 Hz gradient compiled in
    3.0-3.8 s instead of 1.9-2.2 s and ran 88-129 ms instead of ~45)."""
    scale = valve.state_scale()
    n_sub = max(1, int(round(h_out / method.dt)))
    h = h_out / n_sub

    def substep(carry, _):
        t, y = carry
        return (t + h, rk4_step(valve, drive, scale, t, y, h)), None

    @jax.checkpoint
    def block(y, t0):
        (_, y1), _ = jax.lax.scan(substep, (t0, y), None, length=n_sub)
        return y1

    def outer(y, t0):
        y1 = block(y, t0)
        return y1, y1

    ys0 = y0 / scale
    _, ys = jax.lax.scan(outer, ys0, ts[:-1])
    ys = jnp.concatenate([ys0[None], ys]) * scale
    return ys, jnp.asarray(0), jnp.asarray(n_sub * (ts.shape[0] - 1))


def _rk4_presampled(valve, drive, ts, y0, method: FixedStep, h_out: float):
    """RK4 at h = h_out / n_sub between samples for a current drive. The drive is evaluated
    beforehand on the grid of stage times (every h/2), vectorised, and enters
    the loop as scanned rows: inside the loop the vector field then does no
    signal lookups or sines (measured on a 6 s current-driven log at 2.5e-4 s,
    one core: a simulation 16.8 -> 7.7 ms, its 2-parameter jacfwd 40.6 ->
    31.4 ms, outputs equal to 1e-13). Unrolling more samples per scan
    iteration was measured slower (jacfwd 36 ms at 2, 64 ms at 4)."""
    scale = valve.state_scale()
    n_sub = max(1, int(round(h_out / method.dt)))
    h = h_out / n_sub
    t0s = ts[:-1]
    # stage times of substep j after sample k: t0s[k] + (2 j + m) h / 2, m = 0, 1, 2
    m = 2 * np.arange(n_sub)[:, None] + np.arange(3)[None, :]
    tt = t0s[:, None, None] + jnp.asarray(m * (h / 2))[None]
    uu = jax.vmap(jax.vmap(jax.vmap(drive.voltage)))(tt)
    ii = jax.vmap(jax.vmap(jax.vmap(drive.current)))(tt)

    def substep(y, xs):
        t, u3, i3 = xs
        d = [_FrozenCurrent(u3[m], i3[m]) for m in range(3)]
        return rk4_step(valve, d[0], scale, t, y, h, d[1], d[2]), None

    @jax.checkpoint
    def block(y, t0, u_rows, i_rows):
        tj = t0 + jnp.arange(n_sub) * h
        if n_sub <= UNROLL_SUBSTEPS:  # straight-line code
            for j in range(n_sub):
                y, _ = substep(y, (tj[j], u_rows[j], i_rows[j]))
            return y
        return jax.lax.scan(substep, y, (tj, u_rows, i_rows))[0]

    def outer(y, xs):
        y1 = block(y, *xs)
        return y1, y1

    ys0 = y0 / scale
    _, ys = jax.lax.scan(outer, ys0, (t0s, uu, ii))
    ys = jnp.concatenate([ys0[None], ys]) * scale
    return ys, jnp.asarray(0), jnp.asarray(n_sub * (ts.shape[0] - 1))


@eqx.filter_jit
def _simulate(valve: Valve, drive: AbstractDrive, ts, y0, method, adjoint, h_out: float):
    ts_j = jnp.asarray(ts)
    if y0 is None:  # built here, not eagerly: ~0.5 ms of dispatch per call
        y0 = valve.init_state(i0=drive.current(ts_j[0]) if drive.current_driven else 0.0)
    if isinstance(method, FixedStep):
        ys, status, n = _rk4(valve, drive, ts_j, y0, method, h_out)
    else:
        ys, status, n = _adaptive(valve, drive, ts_j, y0, method, adjoint, h_out)
    _, obs = jax.vmap(lambda t, y: evaluate(valve, drive, t, y))(ts_j, ys)
    finite = jnp.all(jnp.isfinite(ys))
    status = jnp.where((status == 0) & ~finite, 2, status)
    u_cmd = jax.vmap(drive.command)(ts_j)
    return Solution(ts=ts_j, u_cmd=u_cmd, u=obs["u"], i=obs["i"], x=obs["x"], v=obs["v"],
                    z=obs["z"], q=obs["q"], F=obs["F"], ys=ys, status=status, n_steps=n)


def choose_method(drive: AbstractDrive) -> AbstractMethod:
    """The measured best (experiments/bench_simulate.py, tests/test_reference.py).

    - Adaptive Tsit5, rtol = atol = 1e-8 on the scaled state, when the drive
      does not oscillate, or is current-driven, or its command jumps (a step
      makes the slip fast and an explicit fixed step unstable). With the
      `stable_dtmax` bound, 1e-5..1e-9 all keep thesis-sim within 2e-4 of the
      span of a DOP853 reference (without it, 1e-5..1e-7 moved one stick-slip
      event and changed the flow by 9 % of its span); 1e-6..1e-9 all give
      9e-5 (the reference's own floor), but forward-mode Jacobians through
      stick-slip need 1e-8 (at 1e-7: 6 % off central differences).
    - FixedStep RK4 with sinusoidal dither at dt = min(1/3000 s, period/30):
      flow within 3e-5 of the span of a DOP853 reference (rtol 1e-10) on the
      full thesis-sim at 0.5 %-60 Hz (3.7e-6), 1 %-50 Hz (1.7e-6), 2 %-100 Hz
      (5.0e-6), 10 %-100 Hz (2.4e-5), 5 %-200 Hz (8.8e-6) and 10 %-350 Hz
      (3.5e-6); min(2.5e-4 s, period/40) gave 5e-7 to 1.1e-5 for up to 33 % more
      steps, period/20 5.4e-3 at 10 %-350 Hz (a slip moved); without dither
      RK4 needs adaptive steps (1e-3 s: 7.8e-3). At 1/(6 f_pwm n_harmonics)
      with FourierPWM, whose harmonics reach
      n_harmonics f_pwm.
    """
    from .signals import FourierPWM, PiecewiseLinear, SwitchedPWM, VoltageDrive

    if not isinstance(drive, VoltageDrive) or drive.dither_period is None:
        return Adaptive()
    cmd = drive.cmd
    if isinstance(cmd, PiecewiseLinear) and len(set(cmd.times)) < len(cmd.times):
        return Adaptive()
    dt = 2.5e-4
    if drive.dither is not None:
        try:
            f_hz = float(drive.dither.frequency_hz)
        except (TypeError, jax.errors.ConcretizationTypeError):
            f_hz = 350.0  # traced frequency: size the step for the top of the amplifier range
        dt = min(1.0 / 3000.0, 1.0 / (30.0 * f_hz))
    if isinstance(drive.pwm, (FourierPWM, SwitchedPWM)):
        try:
            f_pwm = float(drive.pwm.frequency_hz)
        except (TypeError, jax.errors.ConcretizationTypeError):
            f_pwm = 400.0  # traced: the top of the low-frequency PWM range
        if isinstance(drive.pwm, FourierPWM):
            dt = min(dt, 1.0 / (6.0 * f_pwm * drive.pwm.n_harmonics))
        else:
            dt = min(dt, 1.0 / (200.0 * f_pwm))
    return FixedStep(dt)


def simulate(valve: Valve, drive: AbstractDrive, *, fs: float = 1000.0, ts=None, y0=None,
             method: AbstractMethod | str = "auto", adjoint: str = "forward", throw: bool = True) -> Solution:
    """Simulate `valve` under `drive`, sampled at `fs` Hz from 0 to drive.t1
    (or at the given `ts`, which must be uniform, s).

    adjoint: "forward" (ForwardMode: jacfwd/jvp, least squares) or "reverse"
    (recursive checkpointing: grad of scalar losses). `FixedStep` supports both.
    throw=True raises `SimulationError` on failure when called eagerly; under
    jit/vmap read `Solution.status` (see `check`).
    """
    if ts is None:
        ts = output_times(drive.t1, fs)
    ts = np.asarray(ts, dtype=float)
    if ts.ndim != 1 or len(ts) < 2:
        raise ValueError("ts must be a 1-D array of at least two times")
    if method == "auto":
        method = choose_method(drive)
    elif method == "adaptive":
        method = Adaptive()
    elif method == "fixed":
        method = FixedStep()
    if adjoint not in ("forward", "reverse"):
        raise ValueError(f"adjoint must be 'forward' or 'reverse', not {adjoint!r}")
    if isinstance(method, FixedStep):
        d = np.diff(ts)
        if not np.allclose(d, d[0], rtol=1e-9, atol=0):
            raise ValueError("FixedStep needs uniformly spaced ts")
    sol = _simulate(valve, drive, ts, y0, method, adjoint, float(ts[1] - ts[0]))
    if throw:
        check(sol)
    return sol


def check(sol: Solution) -> Solution:
    """Raise `SimulationError` if any element of `sol` failed (eager only)."""
    status = sol.status
    if isinstance(status, jax.core.Tracer):
        return sol
    st = np.asarray(status)
    if np.any(st != 0):
        bad = np.flatnonzero(st.reshape(-1) != 0)
        codes = sorted(set(int(c) for c in st.reshape(-1)[bad]))
        msg = "; ".join(STATUS[c] for c in codes)
        where = "" if st.ndim == 0 else f" in batch element(s) {bad[:10].tolist()}"
        raise SimulationError(f"simulation failed{where}: {msg}")
    return sol


def simulate_batch(valves: Valve, drive: AbstractDrive, **kw) -> Solution:
    """vmap `simulate` over a batch of valves (leading axis on every array
    leaf); never raises: check `Solution.status` per element."""
    kw = dict(kw, throw=False)
    fs = kw.pop("fs", 1000.0)
    ts = kw.pop("ts", None)
    if ts is None:
        ts = output_times(drive.t1, fs)
    method = kw.pop("method", "auto")
    if method == "auto":
        method = choose_method(drive)
    adjoint = kw.pop("adjoint", "forward")

    def one(vl):
        return _simulate(vl, drive, np.asarray(ts), None, method, adjoint, float(ts[1] - ts[0]))

    return eqx.filter_vmap(one)(valves)
