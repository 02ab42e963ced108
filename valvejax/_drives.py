"""Drives: what drives the valve. Dither, the PWM family, and voltage or
current drives built from a command signal (SI; dither amplitude in % of the
supply voltage and frequencies in Hz at the edges).

A drive tells the valve whether it is voltage-driven (through the coil
equation, thesis eq. 8) or current-driven (a measured current, the coil
equation bypassed), and which corners (kinks, jumps) the solver must hit.
"""

from typing import ClassVar

import equinox as eqx
import jax.numpy as jnp
import numpy as np

from ._custom_types import Array, Float, RealScalarLike
from ._signals import AbstractSignal

class SineDither(eqx.Module):
    """Sinusoidal dither: (amplitude_pct / 100) Vmax sin(2 pi f t + phase) (V).

    Differentiable in amplitude, frequency and phase.

    **Arguments:**

    - `amplitude_pct`: the amplitude, % of `Vmax`.
    - `frequency_hz`: the frequency f (Hz).
    - `Vmax`: the supply voltage (V), default 12.
    - `phase`: the phase (rad), default 0.
    """

    amplitude_pct: RealScalarLike
    frequency_hz: RealScalarLike
    Vmax: RealScalarLike = 12.0
    phase: RealScalarLike = 0.0

    def __call__(self, t):
        return self.amplitude_pct / 100.0 * self.Vmax * jnp.sin(2 * jnp.pi * self.frequency_hz * t + self.phase)

    @property
    def period(self):
        return 1.0 / self.frequency_hz


class AbstractPWM(eqx.Module):
    """Maps a demanded mean voltage (V) to the voltage across the coil (V).

    A subclass provides `__call__(t, u_mean)` (the coil voltage, V, at time t
    (s) for the demanded mean u_mean (V)) and, where the wave switches,
    `corners(t1)` (its switching times in (0, t1), s).

    **Arguments:**

    - `Vsupply`: the supply voltage (V), default 12.
    """

    Vsupply: RealScalarLike = 12.0

    def __call__(self, t, u_mean):
        raise NotImplementedError

    def corners(self, t1) -> tuple:
        return ()


class AveragedPWM(AbstractPWM):
    """High-frequency PWM, averaged: u = clip(u_mean, 0, Vsupply) (thesis eq. 9).

    **Arguments:**

    - `Vsupply`: the supply voltage (V), default 12.
    """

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

    **Arguments:**

    - `Vsupply`: the supply voltage (V), default 12.
    - `frequency_hz`: the PWM frequency (Hz), default 200.
    """

    frequency_hz: RealScalarLike = 200.0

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

    **Arguments:**

    - `Vsupply`: the supply voltage Vs (V), default 12.
    - `frequency_hz`: the PWM frequency f (Hz), default 200.
    - `n_harmonics`: the harmonics kept (static), default 12.
    """

    frequency_hz: RealScalarLike = 200.0
    n_harmonics: int = eqx.field(static=True, default=12)

    def __call__(self, t, u_mean):
        D = _duty(u_mean, self.Vsupply)
        n = jnp.arange(1, self.n_harmonics + 1, dtype=float)
        th = 2 * jnp.pi * self.frequency_hz * t
        sig = jnp.sinc(n / (self.n_harmonics + 1))
        terms = sig / (n * jnp.pi) * (jnp.sin(2 * jnp.pi * n * D) * jnp.cos(n * th)
                                      + (1 - jnp.cos(2 * jnp.pi * n * D)) * jnp.sin(n * th))
        return self.Vsupply * (D + jnp.sum(terms))


def pwm_ripple_amplitude(duty: RealScalarLike, frequency_hz: RealScalarLike, R: RealScalarLike,
                         L: RealScalarLike, Vsupply: RealScalarLike = 12.0) -> Float[Array, ""]:
    """Peak-to-peak steady-state current ripple of an RL coil under PWM
    (thesis 5.1, Fig. 16-17):

    dI = (Vs/R) (1 - e^{-D T/tau})(1 - e^{-(1-D) T/tau}) / (1 - e^{-T/tau}),
    T = 1/f, tau = L/R. Largest at D = 0.5; falls as 1/f at high frequency.

    **Arguments:**

    - `duty`: the duty cycle D (0-1).
    - `frequency_hz`: the PWM frequency f (Hz).
    - `R`: coil resistance (Ohm); `L`: coil inductance (H).
    - `Vsupply`: the supply voltage Vs (V).

    **Returns:** the ripple dI (A, peak to peak).
    """
    T = 1.0 / frequency_hz
    tau = L / R
    a = jnp.exp(-duty * T / tau)
    b = jnp.exp(-(1 - duty) * T / tau)
    return Vsupply / R * (1 - a) * (1 - b) / (1 - jnp.exp(-T / tau))


class AbstractDrive(eqx.Module):
    """What drives the valve: a voltage or a prescribed current.

    A subclass provides `voltage(t)` (V across the coil), `command(t)` (the
    command voltage, V, that metrics are plotted against), `t1` (the end
    time, s), and, when `current_driven` is True, `current(t)` (A); optionally
    `corners` (times of kinks, s) and `dither_period` (s or None).

    **Arguments:** none here; the fields are the subclass's.
    """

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
    """u(t) = pwm(command(t) + dither(t)) across the coil (eq. 8).

    **Arguments:**

    - `cmd`: the command voltage signal (V).
    - `dither`: a `SineDither`, or None (default).
    - `pwm`: the amplifier (`AbstractPWM`), default `AveragedPWM()`.
    """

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
    is the command voltage (V) that the metrics are plotted against.

    **Arguments:**

    - `cur`: the current signal (A).
    - `cmd`: the command voltage signal (V).
    - `dither_frequency_hz`: the dither frequency in the current (Hz), or None (static).
    """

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
