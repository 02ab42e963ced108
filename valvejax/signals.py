"""Commands, protocols, dither and PWM (SI: s, V, A; Hz and % at the edges).

A signal is an `equinox.Module` with `__call__(t)` and `corners`: the times
of its kinks and jumps, which `solve` declares to the step-size controller
(`jump_ts`). A drive combines a command with dither and PWM and tells the
valve whether it is voltage- or current-driven.
"""

from typing import ClassVar

import equinox as eqx
import jax.numpy as jnp
import numpy as np


class AbstractSignal(eqx.Module):
    """u(t) with declared corner times and an end time t1 (s)."""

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

    times (s) are static (they are corners); values may be traced.
    """

    times: tuple = eqx.field(static=True)
    values: jnp.ndarray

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


def ramp(levels_and_durations, t_start=0.0) -> PiecewiseLinear:
    """Build a piecewise-linear command from [(duration_s, end_level_V), ...]
    starting at level 0 V (or the first level when duration is 0)."""
    times, values = [t_start], [0.0]
    for dur, lev in levels_and_durations:
        times.append(times[-1] + float(dur))
        values.append(float(lev))
    return PiecewiseLinear(tuple(times), jnp.asarray(values, dtype=float))


def thesis_sim(Vmax=12.0, scale=1.0) -> PiecewiseLinear:
    """`thesis-sim`: 0->Vmax over 5 s, hold 2.5 s, Vmax->0 over 5 s, hold 2.5 s.

    `scale` shortens every segment (tests use short versions)."""
    s = float(scale)
    return ramp([(5 * s, Vmax), (2.5 * s, Vmax), (5 * s, 0.0), (2.5 * s, 0.0)])


def thesis_exp(Vmax=12.0, scale=1.0) -> PiecewiseLinear:
    """`thesis-exp` (section 8.1): 5 s at 0, 5 s up, 10 s at Vmax, 5 s down, 5 s at 0."""
    s = float(scale)
    return ramp([(5 * s, 0.0), (5 * s, Vmax), (10 * s, Vmax), (5 * s, 0.0), (5 * s, 0.0)])


def step(level, t_step=0.0, t_end=0.1, v0=0.0) -> PiecewiseLinear:
    """A step from v0 to `level` (V) at t_step (s), held until t_end."""
    if t_step <= 0.0:
        return PiecewiseLinear((0.0, float(t_end)), jnp.asarray([level, level], dtype=float))
    return PiecewiseLinear((0.0, float(t_step), float(t_step), float(t_end)),
                           jnp.asarray([v0, v0, level, level], dtype=float))


def staircase(levels, hold=0.2) -> PiecewiseLinear:
    """Steps through `levels` (V), each held `hold` seconds."""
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
    """offset + amplitude sin(2 pi f t + phase) (V), for t in [0, duration]."""

    offset: float
    amplitude: float
    frequency_hz: float
    duration: float = eqx.field(static=True)
    phase: float = 0.0

    def __call__(self, t):
        return self.offset + self.amplitude * jnp.sin(2 * jnp.pi * self.frequency_hz * t + self.phase)

    @property
    def t1(self):
        return float(self.duration)


class Chirp(AbstractSignal):
    """Linear chirp offset + amplitude sin(2 pi (f0 t + (f1-f0) t^2 / (2 T)))."""

    offset: float
    amplitude: float
    f0_hz: float
    f1_hz: float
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
    held at the end values outside them."""

    ts: jnp.ndarray
    ys: jnp.ndarray
    gridded: bool = eqx.field(static=True)

    def __init__(self, ts, ys):
        self.gridded = is_gridded(ts)
        self.ts = jnp.asarray(ts, dtype=float)
        self.ys = jnp.asarray(ys, dtype=float)

    def __call__(self, t):
        return interp_linear(self.ts, self.ys, t, self.gridded)

    @property
    def t1(self):
        return float(np.asarray(self.ts)[-1])


class SineDither(eqx.Module):
    """Sinusoidal dither: (amplitude_pct / 100) Vmax sin(2 pi f t + phase) (V).

    amplitude in % of the supply voltage Vmax (V), frequency in Hz, phase in
    rad. Differentiable in all three.
    """

    amplitude_pct: float
    frequency_hz: float
    Vmax: float = 12.0
    phase: float = 0.0

    def __call__(self, t):
        return self.amplitude_pct / 100.0 * self.Vmax * jnp.sin(2 * jnp.pi * self.frequency_hz * t + self.phase)

    @property
    def period(self):
        return 1.0 / self.frequency_hz


class AbstractPWM(eqx.Module):
    """Maps a demanded mean voltage (V) to the voltage across the coil (V)."""

    Vsupply: float = 12.0

    def __call__(self, t, u_mean):
        raise NotImplementedError

    def corners(self, t1) -> tuple:
        return ()


class AveragedPWM(AbstractPWM):
    """High-frequency PWM, averaged: u = clip(u_mean, 0, Vsupply) (thesis eq. 9)."""

    def __call__(self, t, u_mean):
        return jnp.clip(u_mean, 0.0, self.Vsupply)


def _duty(u_mean, Vsupply):
    return jnp.clip(u_mean / Vsupply, 0.0, 1.0)


class SwitchedPWM(AbstractPWM):
    """Low-frequency switched PWM (thesis 5.1): Vsupply while the carrier
    phase is below the duty cycle D = u_mean / Vsupply, else 0.

    Its current ripple through the coil acts as dither, with an amplitude that
    depends on D and the PWM frequency (Fig. 16-17). Exact switching is not
    differentiable in frequency_hz: use `FourierPWM` for gradients.
    """

    frequency_hz: float = 200.0

    def __call__(self, t, u_mean):
        D = _duty(u_mean, self.Vsupply)
        ph = jnp.mod(t * self.frequency_hz, 1.0)
        return jnp.where(ph < D, self.Vsupply, 0.0)

    def corners(self, t1):
        f = float(self.frequency_hz)
        return tuple(np.arange(1, int(np.floor(t1 * f)) + 1) / f)


class FourierPWM(AbstractPWM):
    """The switched PWM wave as its Fourier series, truncated at n_harmonics
    with Lanczos sigma factors: smooth, and differentiable in frequency_hz.

    u = Vs [D + sum_n sigma_n/(n pi) (sin(2 pi n D) cos(n th) + (1 - cos(2 pi n D)) sin(n th))],
    th = 2 pi f t. The coil (R/L corner 159 Hz for the thesis valve) filters
    the harmonics, so a few suffice for the current ripple.
    """

    frequency_hz: float = 200.0
    n_harmonics: int = eqx.field(static=True, default=12)

    def __call__(self, t, u_mean):
        D = _duty(u_mean, self.Vsupply)
        n = jnp.arange(1, self.n_harmonics + 1, dtype=float)
        th = 2 * jnp.pi * self.frequency_hz * t
        sig = jnp.sinc(n / (self.n_harmonics + 1))
        terms = sig / (n * jnp.pi) * (jnp.sin(2 * jnp.pi * n * D) * jnp.cos(n * th)
                                      + (1 - jnp.cos(2 * jnp.pi * n * D)) * jnp.sin(n * th))
        return self.Vsupply * (D + jnp.sum(terms))


def pwm_ripple_amplitude(duty, frequency_hz, R, L, Vsupply=12.0):
    """Peak-to-peak steady-state current ripple (A) of an RL coil under PWM.

    dI = (Vs/R) (1 - e^{-D T/tau})(1 - e^{-(1-D) T/tau}) / (1 - e^{-T/tau}),
    T = 1/f, tau = L/R. Largest at D = 0.5; falls as 1/f at high frequency.
    """
    T = 1.0 / frequency_hz
    tau = L / R
    a = jnp.exp(-duty * T / tau)
    b = jnp.exp(-(1 - duty) * T / tau)
    return Vsupply / R * (1 - a) * (1 - b) / (1 - jnp.exp(-T / tau))


class AbstractDrive(eqx.Module):
    """What drives the valve: a voltage or a prescribed current."""

    current_driven: ClassVar[bool] = False

    def voltage(self, t):
        raise NotImplementedError

    def command(self, t):
        raise NotImplementedError

    def current(self, t):
        raise NotImplementedError

    @property
    def t1(self) -> float:
        raise NotImplementedError

    @property
    def corners(self) -> tuple:
        return ()

    @property
    def dither_period(self):
        return None


class VoltageDrive(AbstractDrive):
    """u(t) = pwm(command(t) + dither(t)) across the coil (eq. 8)."""

    cmd: AbstractSignal
    dither: SineDither | None = None
    pwm: AbstractPWM = AveragedPWM()

    def voltage(self, t):
        u = self.cmd(t)
        if self.dither is not None:
            u = u + self.dither(t)
        return self.pwm(t, u)

    def command(self, t):
        return self.cmd(t)

    @property
    def t1(self):
        return self.cmd.t1

    @property
    def corners(self):
        c = set(self.cmd.corners) | set(self.pwm.corners(self.t1))
        return tuple(sorted(t for t in c if 0.0 < t < self.t1))

    @property
    def dither_period(self):
        if self.dither is not None:
            return 1.0 / self.dither.frequency_hz
        if isinstance(self.pwm, (SwitchedPWM, FourierPWM)):
            return 1.0 / self.pwm.frequency_hz
        return None


class CurrentDrive(AbstractDrive):
    """A prescribed coil current i(t) (A), bypassing the coil equation; `cmd`
    is the command voltage (V) that the metrics are plotted against."""

    cur: AbstractSignal
    cmd: AbstractSignal
    dither_frequency_hz: float | None = eqx.field(static=True, default=None)

    current_driven: ClassVar[bool] = True

    def voltage(self, t):
        return self.cmd(t)

    def command(self, t):
        return self.cmd(t)

    def current(self, t):
        return self.cur(t)

    @property
    def t1(self):
        return self.cmd.t1

    @property
    def corners(self):
        return tuple(sorted(set(self.cmd.corners) | set(self.cur.corners)))

    @property
    def dither_period(self):
        return None if self.dither_frequency_hz is None else 1.0 / self.dither_frequency_hz


def protocol(spec: str, Vmax: float = 12.0) -> AbstractSignal:
    """Parse a CLI protocol: thesis-sim, thesis-exp, step:V[:T], sine:OFFSET:AMP:HZ:T,
    chirp:OFFSET:AMP:F0:F1:T, staircase:V1,V2,...[:HOLD]."""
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
