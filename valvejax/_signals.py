"""Signals: commands, protocols and sampled measurements (SI: s, V, A).

A signal is an `equinox.Module` with `__call__(t)` and `corners`: the times
of its kinks and jumps, which the solver declares to the step-size
controller (`jump_ts`). Sampled signals (`Sampled`, `LogSignal`, `Spline`)
find their interval in O(1) on uniform grids (`grid_index`).
"""


import equinox as eqx
import jax.numpy as jnp
import numpy as np
from scipy.interpolate import CubicSpline

from collections.abc import Sequence

from ._custom_types import ArrayLike, Float, RealScalarLike


class AbstractSignal(eqx.Module):
    """u(t) with declared corner times and an end time t1 (s).

    A subclass provides `__call__(t)` (the value at time t, s; traceable),
    `t1` (the end time, s) and, where it has kinks or jumps, `corners` (their
    times, s, declared to the step-size controller).

    **Arguments:** none here; the fields are the subclass's.
    """

    def __call__(self, t):
        raise NotImplementedError

    @property
    def corners(self) -> tuple:
        return ()

    @property
    def t1(self) -> float:
        raise NotImplementedError


class PiecewiseLinear(AbstractSignal):
    """Linear interpolation through (times, values); equal times make a jump.

    **Arguments:**

    - `times`: the knot times (s), non-decreasing; static (they are corners).
    - `values`: the values at the knots (V, or the signal's unit); may be traced.
    """

    times: tuple[float, ...] = eqx.field(static=True)
    values: Float[ArrayLike, " k"]

    def __call__(self, t):
        # a sum over the (few, static) segments: no search loop and no gather
        # inside the vector field, which on XLA:CPU cost more than the physics
        vs = jnp.asarray(self.values)
        u = vs[0]
        for j, (a, b) in enumerate(zip(self.times[:-1], self.times[1:])):
            dv = vs[j + 1] - vs[j]
            if b > a:
                u = u + dv * jnp.clip((t - a) / (b - a), 0.0, 1.0)
            else:  # equal times: a jump, to the new value at t = a
                u = u + jnp.where(t >= a, dv, 0.0)
        return u

    @property
    def corners(self):
        return tuple(sorted(set(float(t) for t in self.times[1:-1])))

    @property
    def t1(self):
        return float(self.times[-1])


def ramp(levels_and_durations: Sequence[tuple[float, float]], t_start: float = 0.0) -> PiecewiseLinear:
    """A piecewise-linear command from 0 V through a list of segments.

    **Arguments:**

    - `levels_and_durations`: `[(duration_s, end_level_V), ...]`; a segment of
      duration 0 jumps to its level.
    - `t_start`: the start time (s).

    **Returns:** a `PiecewiseLinear` command (V).
    """
    times, values = [t_start], [0.0]
    for dur, lev in levels_and_durations:
        times.append(times[-1] + float(dur))
        values.append(float(lev))
    return PiecewiseLinear(tuple(times), jnp.asarray(values, dtype=float))


def thesis_sim(Vmax: float = 12.0, scale: float = 1.0) -> PiecewiseLinear:
    """The `thesis-sim` protocol (contract.md): 0 -> Vmax over 5 s, hold 2.5 s,
    Vmax -> 0 over 5 s, hold 2.5 s (15 s).

    **Arguments:**

    - `Vmax`: the top level (V).
    - `scale`: multiplies every duration (tests use short versions).

    **Returns:** a `PiecewiseLinear` command (V).
    """
    s = float(scale)
    return ramp([(5 * s, Vmax), (2.5 * s, Vmax), (5 * s, 0.0), (2.5 * s, 0.0)])


def thesis_exp(Vmax: float = 12.0, scale: float = 1.0) -> PiecewiseLinear:
    """The `thesis-exp` protocol (thesis section 8.1): 5 s at 0 V, 5 s up, 10 s at
    Vmax, 5 s down, 5 s at 0 V (30 s).

    **Arguments:** as `thesis_sim`.

    **Returns:** a `PiecewiseLinear` command (V).
    """
    s = float(scale)
    return ramp([(5 * s, 0.0), (5 * s, Vmax), (10 * s, Vmax), (5 * s, 0.0), (5 * s, 0.0)])


def step(level: float, t_step: float = 0.0, t_end: float = 0.1, v0: float = 0.0) -> PiecewiseLinear:
    """A step command.

    **Arguments:**

    - `level`: the level after the step (V).
    - `t_step`: the time of the step (s); at 0 the command starts at `level`.
    - `t_end`: the end time (s).
    - `v0`: the level before the step (V).

    **Returns:** a `PiecewiseLinear` command (V) with a jump at `t_step`.
    """
    if t_step <= 0.0:
        return PiecewiseLinear((0.0, float(t_end)), jnp.asarray([level, level], dtype=float))
    return PiecewiseLinear((0.0, float(t_step), float(t_step), float(t_end)),
                           jnp.asarray([v0, v0, level, level], dtype=float))


def staircase(levels: Sequence[float], hold: float = 0.2) -> PiecewiseLinear:
    """Steps through `levels`.

    **Arguments:**

    - `levels`: the levels (V), in order.
    - `hold`: how long each level is held (s).

    **Returns:** a `PiecewiseLinear` command (V).
    """
    times, values = [0.0], [float(levels[0])]
    t = 0.0
    for a, b in zip(levels[:-1], levels[1:]):
        t += hold
        times += [t, t]
        values += [float(a), float(b)]
    times.append(t + hold)
    values.append(float(levels[-1]))
    return PiecewiseLinear(tuple(times), jnp.asarray(values, dtype=float))


class Sine(AbstractSignal):
    """offset + amplitude sin(2 pi f t + phase) (V), for t in [0, duration].

    **Arguments:**

    - `offset`: the mean (V).
    - `amplitude`: the amplitude (V).
    - `frequency_hz`: the frequency f (Hz).
    - `duration`: the end time (s), static.
    - `phase`: the phase (rad), default 0.
    """

    offset: RealScalarLike
    amplitude: RealScalarLike
    frequency_hz: RealScalarLike
    duration: float = eqx.field(static=True)
    phase: RealScalarLike = 0.0

    def __call__(self, t):
        return self.offset + self.amplitude * jnp.sin(2 * jnp.pi * self.frequency_hz * t + self.phase)

    @property
    def t1(self):
        return float(self.duration)


class Chirp(AbstractSignal):
    """Linear chirp offset + amplitude sin(2 pi (f0 t + (f1-f0) t^2 / (2 T))) (V),
    T the duration.

    **Arguments:**

    - `offset`: the mean (V).
    - `amplitude`: the amplitude (V).
    - `f0_hz`, `f1_hz`: the start and end frequencies (Hz).
    - `duration`: the duration T (s), static.
    """

    offset: RealScalarLike
    amplitude: RealScalarLike
    f0_hz: RealScalarLike
    f1_hz: RealScalarLike
    duration: float = eqx.field(static=True)

    def __call__(self, t):
        ph = 2 * jnp.pi * (self.f0_hz * t + (self.f1_hz - self.f0_hz) * t * t / (2 * self.duration))
        return self.offset + self.amplitude * jnp.sin(ph)

    @property
    def t1(self):
        return float(self.duration)


def is_gridded(ts) -> bool:
    """True when the knots ts (s, increasing) lie within half a spacing of the
    grid ts[0] + k (ts[1] - ts[0]) (a uniform log, or one whose last knot was
    appended early): then `grid_index` finds the interval in O(1)."""
    try:
        ts = np.asarray(ts, dtype=float)
    except Exception:  # traced knots: no static check possible
        return False
    if ts.ndim != 1 or len(ts) < 3:
        return False
    h = ts[1] - ts[0]
    k = np.arange(len(ts))
    dev = np.abs(ts[:-1] - (ts[0] + k[:-1] * h))
    return bool(h > 0 and np.all(dev < 0.5 * h) and ts[-2] < ts[-1] <= ts[-2] + 1.5 * h)


def grid_index(ts, t, gridded: bool):
    """The interval k with ts[k] <= t < ts[k+1] (clipped to 0..n-2).

    gridded (see `is_gridded`): one division and two comparisons, no search
    (a binary-search loop in every vector-field evaluation costs more than the
    physics); otherwise a searchsorted."""
    n = ts.shape[0]
    if not gridded:
        return jnp.clip(jnp.searchsorted(ts, t, side="right") - 1, 0, n - 2)
    k = jnp.clip(jnp.floor((t - ts[0]) / (ts[1] - ts[0])).astype(jnp.int32), 0, n - 2)
    k = jnp.where((k > 0) & (t < ts[k]), k - 1, k)
    return jnp.where((k < n - 2) & (t >= ts[jnp.minimum(k + 1, n - 1)]), k + 1, k)


def interp_linear(ts, ys, t, gridded: bool):
    """Linear interpolation of samples (ts, ys) at t, held constant outside."""
    k = grid_index(ts, t, gridded)
    t0, t1 = ts[k], ts[k + 1]
    w = jnp.clip((t - t0) / (t1 - t0), 0.0, 1.0)
    return ys[k] + w * (ys[k + 1] - ys[k])


class Sampled(AbstractSignal):
    """A measured signal, linearly interpolated between samples (for logs);
    held at the end values outside them.

    **Arguments:**

    - `ts`: the sample times (s), increasing.
    - `ys`: the samples (the signal's unit, e.g. V or A).
    """

    ts: Float[jnp.ndarray, " n"]
    ys: Float[jnp.ndarray, " n"]
    gridded: bool = eqx.field(static=True)

    def __init__(self, ts: Float[ArrayLike, " n"], ys: Float[ArrayLike, " n"]):
        self.gridded = is_gridded(ts)
        self.ts = jnp.asarray(ts, dtype=float)
        self.ys = jnp.asarray(ys, dtype=float)

    def __call__(self, t):
        return interp_linear(self.ts, self.ys, t, self.gridded)

    @property
    def t1(self):
        return float(np.asarray(self.ts)[-1])


class LogSignal(AbstractSignal):
    """Samples of a log, linearly interpolated; like `Sampled` but with a
    static end time, so that it can be traced (vmap/jit over drives). Build it
    with `LogSignal.of(ts, ys)`.

    **Arguments:**

    - `ts`: the sample times (s), increasing.
    - `ys`: the samples (the signal's unit).
    - `t_end`: the end time (s), static.
    - `gridded`: whether `ts` is a uniform grid (`is_gridded`), static.
    """

    ts: Float[jnp.ndarray, " n"]
    ys: Float[jnp.ndarray, " n *columns"]
    t_end: float = eqx.field(static=True, default=0.0)
    gridded: bool = eqx.field(static=True, default=False)

    @classmethod
    def of(cls, ts, ys):
        return cls(jnp.asarray(ts, dtype=float), jnp.asarray(ys, dtype=float), float(np.asarray(ts)[-1]),
                   is_gridded(ts))

    def __call__(self, t):
        return interp_linear(self.ts, self.ys, t, self.gridded)

    @property
    def t1(self):
        return self.t_end

    def padded(self, n: int, t_end: float) -> "LogSignal":
        """This signal on `n` >= len(ts) knots: the grid continued past the
        last knot at its last spacing, the last value held there (so the
        values up to the last knot are unchanged); `t_end` the static end time
        (equal for every signal padded to one length, so that they stack)."""
        ts, ys = _pad_knots(self.ts, n), _hold(self.ys, n)
        return LogSignal(jnp.asarray(ts), jnp.asarray(ys), float(t_end), is_gridded(ts))


def _pad_knots(ts, n):
    """Knots `ts` continued to `n` at the last spacing (NumPy: no compiled program per length)."""
    ts = np.asarray(ts, dtype=float)
    if n < ts.shape[0]:
        raise ValueError(f"cannot pad {ts.shape[0]} knots to {n}")
    h = ts[-1] - ts[-2]
    return np.concatenate([ts, ts[-1] + h * np.arange(1, n - ts.shape[0] + 1)])


def _hold(a, n, axis=0):
    """`a` with its last entry along `axis` repeated up to length `n` (NumPy)."""
    a = np.asarray(a)
    last = np.take(a, [a.shape[axis] - 1], axis=axis)
    return np.concatenate([a, np.repeat(last, n - a.shape[axis], axis=axis)], axis=axis)


class Spline(AbstractSignal):
    """A C2 cubic spline through samples (knots ts in s, static count);
    `coef` (4, n-1) are the per-interval polynomial coefficients in
    (t - ts[k]), highest power first (scipy's CubicSpline, not-a-knot). Build
    it with `Spline.through(ts, ys)`.

    **Arguments:**

    - `ts`: the knots (s), increasing.
    - `coef`: the coefficients, shape (4, n - 1) (or (4, n - 1, columns)).
    - `t_end`: the end time (s), static.
    - `gridded`: whether `ts` is a uniform grid (`is_gridded`), static.
    """

    ts: Float[jnp.ndarray, " n"]
    coef: Float[jnp.ndarray, "4 n-1 *columns"]
    t_end: float = eqx.field(static=True, default=0.0)
    gridded: bool = eqx.field(static=True, default=False)

    @classmethod
    def through(cls, ts, ys):
        cs = CubicSpline(np.asarray(ts, float), np.asarray(ys, float))
        return cls(jnp.asarray(ts, dtype=float), jnp.asarray(cs.c, dtype=float), float(np.asarray(ts)[-1]),
                   is_gridded(ts))

    def __call__(self, t):
        k = grid_index(self.ts, t, self.gridded)
        d = t - self.ts[k]
        c = self.coef[:, k]
        return ((c[0] * d + c[1]) * d + c[2]) * d + c[3]

    @property
    def t1(self):
        return self.t_end

    def padded(self, n: int, t_end: float) -> "Spline":
        """This spline on `n` >= len(ts) knots: the grid continued past the
        last knot at its last spacing, with constant pieces holding the value
        at the last knot (the values up to it are unchanged; the spline is only
        continuous there); `t_end` as `LogSignal.padded`."""
        ts = _pad_knots(self.ts, n)
        c = np.asarray(self.coef)
        d = float(ts[self.ts.shape[0] - 1] - ts[self.ts.shape[0] - 2])
        end = ((c[0, -1] * d + c[1, -1]) * d + c[2, -1]) * d + c[3, -1]  # the value at the last knot
        const = np.zeros((4, n - self.ts.shape[0]) + c.shape[2:])
        const[3] = end
        return Spline(jnp.asarray(ts), jnp.asarray(np.concatenate([c, const], axis=1)), float(t_end), is_gridded(ts))


def protocol(spec: str, Vmax: float = 12.0) -> AbstractSignal:
    """Parse a command-line protocol (`valvejax simulate --protocol`).

    **Arguments:**

    - `spec`: `thesis-sim`, `thesis-exp`, `step:V[:T]`, `sine:OFFSET:AMP:HZ:T`,
      `chirp:OFFSET:AMP:F0:F1:T` or `staircase:V1,V2,...[:HOLD]` (V, Hz, s).
    - `Vmax`: the top level of the thesis protocols (V).

    **Returns:** the command signal (V).

    **Raises:** `ValueError` for an unknown or malformed `spec`.
    """
    name, _, rest = spec.partition(":")
    args = [a for a in rest.split(":") if a] if rest else []
    try:
        if name == "thesis-sim":
            return thesis_sim(Vmax)
        if name == "thesis-exp":
            return thesis_exp(Vmax)
        if name == "step":
            return step(float(args[0]), 0.0, float(args[1]) if len(args) > 1 else 0.1)
        if name == "sine":
            off, amp, f, T = map(float, args)
            return Sine(jnp.asarray(off), jnp.asarray(amp), jnp.asarray(f), T)
        if name == "chirp":
            off, amp, f0, f1, T = map(float, args)
            return Chirp(jnp.asarray(off), jnp.asarray(amp), jnp.asarray(f0), jnp.asarray(f1), T)
        if name == "staircase":
            lev = [float(a) for a in args[0].split(",")]
            return staircase(lev, float(args[1]) if len(args) > 1 else 0.2)
    except (IndexError, ValueError):
        raise ValueError(f"bad protocol {spec!r}: see `valvejax simulate --help`") from None
    raise ValueError(f"unknown protocol {spec!r}; known: thesis-sim, thesis-exp, step:V[:T], "
                     "sine:OFFSET:AMP:HZ:T, chirp:OFFSET:AMP:F0:F1:T, staircase:V1,V2,...[:HOLD]")
