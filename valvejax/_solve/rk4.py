"""Fixed-step classical RK4 on the scaled state: at a constant step between
output samples (`rk4_solve`, in `lax.scan`, checkpointed per sample for
reverse mode), and on a grid locked to a ripple frequency
(`simulate_locked`, the dither loss's integrator)."""

from typing import ClassVar

import jax
import jax.numpy as jnp
import numpy as np

from .._drives import AbstractDrive, AveragedPWM, VoltageDrive
from .._model.valve import evaluate
from .._signals import LogSignal
from .methods import FixedStep, LockedRK4


def scaled_rhs(t, ys, args):
    valve, drive, scale = args
    dy, _ = evaluate(valve, drive, t, ys * scale)
    return dy / scale


def rk4(f, t, y, h, f_half=None, f_end=None):
    """One classical RK4 step of length h (s) of dy/dt = f(t, y) from (t, y).
    f_half, f_end: the vector field to use at t + h/2 and t + h (default `f`)."""
    fh = f if f_half is None else f_half
    fe = f if f_end is None else f_end
    k1 = f(t, y)
    k2 = fh(t + h / 2, y + h / 2 * k1)
    k3 = fh(t + h / 2, y + h / 2 * k2)
    k4 = fe(t + h, y + h * k3)
    return y + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)


def rk4_step(valve, drive, scale, t, y, h, drive_half=None, drive_end=None):
    """One classical RK4 step (`rk4`) of length h (s) of the valve's vector
    field on the scaled state y (physical state / scale). drive_half,
    drive_end: the drive to use at t + h/2 and t + h (default `drive`;
    `_rk4_presampled` passes values sampled there)."""
    dh = drive if drive_half is None else drive_half
    de = drive if drive_end is None else drive_end
    return rk4(lambda tt, yy: scaled_rhs(tt, yy, (valve, drive, scale)), t, y, h,
               lambda tt, yy: scaled_rhs(tt, yy, (valve, dh, scale)),
               lambda tt, yy: scaled_rhs(tt, yy, (valve, de, scale)))


UNROLL_SUBSTEPS = 0
"""`_rk4_presampled` writes a sample's RK4 substeps out as straight-line code when there are at most this
many, and loops them in an inner `lax.scan` otherwise. 0 (always the loop): a simulation and its
forward-mode Jacobian compile and run faster than with the substeps written out, with the same outputs to float rounding
(`benchmarks/bench_substeps.py` compares the two)."""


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


class _FrozenVoltage(AbstractDrive):
    """A voltage drive whose voltage (V) is a value sampled beforehand (inside `_rk4_presampled`)."""

    u: jnp.ndarray

    def voltage(self, t):
        return self.u

    def command(self, t):
        return self.u


def presampled(drive) -> bool:
    """Whether `rk4_solve` samples the drive beforehand: a current drive (a
    measured current's spline: the fits), or a voltage drive of a log's
    samples (`VoltageDrive` of a `LogSignal`, averaged PWM, no dither formula:
    a voltage-driven log without a current column), whose lookups inside the
    loop cost more than the physics (`benchmarks/results/bench_presampled_voltage.md`)."""
    return drive.current_driven or (isinstance(drive, VoltageDrive) and isinstance(drive.cmd, LogSignal)
                                    and drive.dither is None and isinstance(drive.pwm, AveragedPWM))


def rk4_solve(valve, drive, ts, y0, method: FixedStep, h_out: float):
    """Drives of sampled signals (`presampled`) are presampled; other voltage
    drives are evaluated in the loop: formulas (ramps, sine dither) are
    cheaper there than rows read from an array (see `benchmarks/results/bench_simulate.md`)."""
    if presampled(drive):
        return _rk4_presampled(valve, drive, ts, y0, method, h_out)
    return _rk4_direct(valve, drive, ts, y0, method, h_out)


def _rk4_direct(valve, drive, ts, y0, method: FixedStep, h_out: float):
    """RK4 at h = h_out / n_sub between samples, the drive evaluated in the loop
    (the substeps in an inner scan, which compiles and runs faster than unrolled
    substeps: see `benchmarks/results/bench_simulate.md`)."""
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
    """RK4 at h = h_out / n_sub between samples for a drive of sampled signals
    (`presampled`: a current drive, or a log's voltage). The drive is evaluated
    beforehand on the grid of stage times (every h/2), vectorised, and enters
    the loop as scanned rows: inside the loop the vector field then does no
    signal lookups or sines (faster, same outputs). One sample per iteration of
    the outer scan, its substeps in an inner scan (`UNROLL_SUBSTEPS`; see
    `benchmarks/results/bench_substeps.md`)."""
    scale = valve.state_scale()
    n_sub = max(1, int(round(h_out / method.dt)))
    h = h_out / n_sub
    t0s = ts[:-1]
    # stage times of substep j after sample k: t0s[k] + (2 j + m) h / 2, m = 0, 1, 2
    m = 2 * np.arange(n_sub)[:, None] + np.arange(3)[None, :]
    tt = t0s[:, None, None] + jnp.asarray(m * (h / 2))[None]
    uu = jax.vmap(jax.vmap(jax.vmap(drive.voltage)))(tt)
    ii = jax.vmap(jax.vmap(jax.vmap(drive.current)))(tt) if drive.current_driven else uu  # (ii unused then)

    def substep(y, xs):
        t, u3, i3 = xs
        if drive.current_driven:
            d = [_FrozenCurrent(u3[m], i3[m]) for m in range(3)]
        else:
            d = [_FrozenVoltage(u3[m]) for m in range(3)]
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


def simulate_locked(valve, drive, t1, lock_hz, n_out_max: int, method: LockedRK4):
    """RK4 on a grid locked to `lock_hz` (`LockedRK4`): samples every 1/(lock_hz
    samples_per_period) s, `substeps` RK4 steps between samples, from 0 to at
    least t1 (s). Forward-mode differentiable (a `lax.while_loop`, whose trip
    count depends on lock_hz). Returns (t, q, x, n) with n the index of the
    last computed sample; later entries repeat the last state."""
    scale = valve.state_scale()
    dts = 1.0 / (lock_hz * method.samples_per_period)
    h = dts / method.substeps
    substeps = method.substeps
    n_out = jnp.minimum(jnp.ceil(t1 / dts).astype(int), n_out_max)
    y0 = valve.init_state() / scale

    def substep(c, _):
        t, y = c
        return (t + h, rk4_step(valve, drive, scale, t, y, h)), None

    buf = jnp.zeros((n_out_max + 1, y0.shape[0]), dtype=y0.dtype).at[0].set(y0)

    def body(c):
        j, y, b = c
        (_, y1), _ = jax.lax.scan(substep, (j * dts, y), None, length=substeps)
        return j + 1, y1, b.at[j + 1].set(y1)

    _, y_last, buf = jax.lax.while_loop(lambda c: c[0] < n_out, body, (0, y0, buf))
    idx = jnp.arange(n_out_max + 1)
    buf = jnp.where((idx > n_out)[:, None], y_last[None, :], buf)
    ts = idx * dts
    ys = buf * scale
    _, obs = jax.vmap(lambda t, y: evaluate(valve, drive, t, y))(ts, ys)
    return ts, obs["q"], obs["x"], n_out
