"""How to integrate: the solver methods and the one step-size policy.

`StepPolicy` is the only place in valvejax where a step is chosen: for a
drive (`for_drive`), for simulating a log (`for_log`), for the fit's model
(`for_fit`), for the fit's cheap start scan (`for_scan`), for diagnosis
(`for_diagnosis`), for synthetic logs (`for_synthetic`), and the
dither-locked grid of the optimiser's loss (`locked`). `STEP_POLICY` is the
default instance; every module asks it, so changing a step means changing
one field here. The measurements behind each choice are in
`benchmarks/results/bench_simulate.md` and `experiments/results/`.
"""

import math

import equinox as eqx
import jax
import numpy as np

from .._drives import AbstractDrive, FourierPWM, SwitchedPWM, VoltageDrive
from .._signals import PiecewiseLinear


class AbstractMethod(eqx.Module):
    """How to integrate (a solver and its step control). The subclasses are
    `Adaptive`, `FixedStep` and `LockedRK4`; `simulate` dispatches on them.

    **Arguments:** none here; the fields (static) are the subclass's.
    """


class Adaptive(AbstractMethod):
    """Tsit5 + PI step control on the scaled state; tolerances in scaled units.

    **Arguments:**

    - `rtol`, `atol`: tolerances on the state scaled by `Valve.state_scale`.
    - `pcoeff`, `icoeff`: the PI controller's coefficients.
    - `max_steps`: the solver gives up (RESULTS.max_steps_reached) after this many steps.
    - `dtmax`: an upper bound on the step (s), on top of the stability bound.
    - `solver`: "tsit5", "dopri5", "dopri8" or "kvaerno5" (diffrax solvers).
    - `engine`: "lean" (forward mode through `_solve/tsit5.py`; reverse mode falls
      back to diffeqsolve) or "diffeqsolve" (always diffrax's loop).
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
    """Classical RK4 at a constant step `dt` (s), in `lax.scan`.

    **Arguments:**

    - `dt`: the step (s, static), default 2.5e-4.
    """

    dt: float = eqx.field(static=True, default=2.5e-4)


class LockedRK4(AbstractMethod):
    """RK4 on a time grid locked to a ripple frequency f (Hz): a sample every
    1 / (f `samples_per_period`) s and `substeps` RK4 steps between samples,
    so that every zero crossing of the spool velocity falls at the same place
    in its step whatever f is (the dither loss is then smooth in f).

    **Arguments:**

    - `samples_per_period`: samples per ripple period (static), default 16.
    - `substeps`: RK4 steps between samples (static), default 4.
    """

    samples_per_period: int = eqx.field(static=True, default=16)
    substeps: int = eqx.field(static=True, default=4)


def _even_step(h: float, dt_max: float) -> float:
    """The sample step h (s) divided evenly into steps of at most dt_max."""
    return h / max(1, int(math.ceil(h / dt_max - 1e-9)))


def _float_or(x, default: float) -> float:
    try:
        return float(x)
    except (TypeError, jax.errors.ConcretizationTypeError):
        return default


class StepPolicy(eqx.Module):
    """The step-size policy (all fields static, SI).

    **Arguments:**

    - `rtol`, `atol`: tolerances of the adaptive solver (scaled state).
    - `dither_dt_max_s`, `dither_steps_per_period`: RK4 with sine dither takes
      dt = min(dither_dt_max_s, period / dither_steps_per_period).
    - `pwm_harmonic_steps`: with `FourierPWM`, dt <= 1 / (this f_pwm n_harmonics).
    - `switched_pwm_steps`: with `SwitchedPWM`, dt <= 1 / (this f_pwm).
    - `log_dt_max_s`, `log_dither_steps`: simulating a dithered log (RK4 steps
      dividing the sample step evenly, <= these bounds).
    - `fit_dt_max_s`, `fit_dither_steps`: the fit's fixed-step model.
    - `scan_dt_s`: the start scan's cheap model.
    - `diagnosis_dt_s`: the model of `compare` and `diagnose`.
    - `synthetic_dt_max_s`, `synthetic_dither_steps`: synthetic logs with dither.
    - `traced_dither_hz`, `traced_pwm_hz`: the frequency to size a step for
      when the frequency is traced (the top of the amplifier ranges).
    - `closed_loop_dt_max_s`: the RK4 step bound of a closed-loop record
      (`for_closed_loop`).
    - `check_rtol`: the tolerance of the adaptive solver a fit is checked
      against (`for_check`).
    """

    rtol: float = eqx.field(static=True, default=1e-8)
    atol: float = eqx.field(static=True, default=1e-8)
    dither_dt_max_s: float = eqx.field(static=True, default=1.0 / 3000.0)
    dither_steps_per_period: float = eqx.field(static=True, default=30.0)
    pwm_harmonic_steps: float = eqx.field(static=True, default=6.0)
    switched_pwm_steps: float = eqx.field(static=True, default=200.0)
    log_dt_max_s: float = eqx.field(static=True, default=1e-4)
    log_dither_steps: float = eqx.field(static=True, default=40.0)
    fit_dt_max_s: float = eqx.field(static=True, default=5e-4)
    fit_dither_steps: float = eqx.field(static=True, default=40.0)
    scan_dt_s: float = eqx.field(static=True, default=1e-3)
    diagnosis_dt_s: float = eqx.field(static=True, default=2.5e-4)
    synthetic_dt_max_s: float = eqx.field(static=True, default=1e-4)
    synthetic_dither_steps: float = eqx.field(static=True, default=40.0)
    traced_dither_hz: float = eqx.field(static=True, default=350.0)
    traced_pwm_hz: float = eqx.field(static=True, default=400.0)
    closed_loop_dt_max_s: float = eqx.field(static=True, default=2.5e-4)
    check_rtol: float = eqx.field(static=True, default=1e-9)

    def adaptive(self) -> Adaptive:
        """The adaptive method at this policy's tolerances."""
        return Adaptive(rtol=self.rtol, atol=self.atol)

    def for_drive(self, drive: AbstractDrive) -> AbstractMethod:
        """The method for simulating `drive` (`simulate(method=None)`).

        - Adaptive Tsit5 when the drive does not oscillate, is current-driven,
          or its command jumps (a step makes the slip fast and an explicit
          fixed step unstable).
        - Fixed-step RK4 with sine dither at dt = min(dither_dt_max_s,
          period / dither_steps_per_period); with `FourierPWM` also
          dt <= 1 / (pwm_harmonic_steps f_pwm n_harmonics), whose harmonics
          reach n_harmonics f_pwm; with `SwitchedPWM` dt <= 1 / (switched_pwm_steps f_pwm).
        """
        if not isinstance(drive, VoltageDrive) or drive.dither_period is None:
            return self.adaptive()
        cmd = drive.cmd
        if isinstance(cmd, PiecewiseLinear) and len(set(cmd.times)) < len(cmd.times):
            return self.adaptive()
        dt = 2.5e-4
        if drive.dither is not None:
            f_hz = _float_or(drive.dither.frequency_hz, self.traced_dither_hz)
            dt = min(self.dither_dt_max_s, 1.0 / (self.dither_steps_per_period * f_hz))
        if isinstance(drive.pwm, (FourierPWM, SwitchedPWM)):
            f_pwm = _float_or(drive.pwm.frequency_hz, self.traced_pwm_hz)
            if isinstance(drive.pwm, FourierPWM):
                dt = min(dt, 1.0 / (self.pwm_harmonic_steps * f_pwm * drive.pwm.n_harmonics))
            else:
                dt = min(dt, 1.0 / (self.switched_pwm_steps * f_pwm))
        return FixedStep(dt)

    def for_log(self, fs: float, dither_hz: float | None) -> AbstractMethod:
        """Simulating a log sampled at `fs` (Hz): adaptive Tsit5 without
        dither; RK4 dividing the sample step evenly, dt <= min(log_dt_max_s,
        1 / (log_dither_steps f_d)), with dither."""
        if dither_hz is None:
            return self.adaptive()
        return FixedStep(_even_step(1.0 / fs, min(self.log_dt_max_s, 1.0 / (self.log_dither_steps * dither_hz))))

    def for_check(self, dither_hz: float | None, fit_method: AbstractMethod) -> AbstractMethod:
        """The independent solver a fit's reproducibility is checked against
        (`fit`'s end state): adaptive Tsit5 at rtol = atol = `check_rtol`
        without dither (another scheme and step sequence: a marginal slip that
        moves with the scheme shows even where a finer step of the same RK4
        agrees with the fit's, benchmarks/README.md, "Where the misses come
        from"); with dither a 4x finer step of the fit's fixed-step method (an
        adaptive solver must resolve every dither period)."""
        if dither_hz is None or not isinstance(fit_method, FixedStep):
            return Adaptive(rtol=self.check_rtol, atol=self.check_rtol)
        return FixedStep(fit_method.dt / 4.0)

    def for_fit(self, fs: float, dither_hz: float | None, dt_max_s: float | None = None) -> FixedStep:
        """The fit's model: fixed-step RK4 dividing the sample step evenly,
        dt <= dt_max_s (default `fit_dt_max_s`) and <= 1 / (fit_dither_steps
        f_d) with dither. Forward-mode Jacobians through the adaptive solver
        are wrong where the spool sticks at rest, while RK4's are exact for
        its discrete scheme."""
        dt = self.fit_dt_max_s if dt_max_s is None else float(dt_max_s)
        if dither_hz is not None:
            dt = min(dt, 1.0 / (self.fit_dither_steps * dither_hz))
        return FixedStep(_even_step(1.0 / fs, dt))

    def for_scan(self, fs: float, dither_hz: float | None) -> FixedStep:
        """The start scan's cheap model (RK4 at about `scan_dt_s`)."""
        return self.for_fit(fs, dither_hz, self.scan_dt_s)

    def for_diagnosis(self) -> FixedStep:
        """The model of `compare` and `diagnose` (RK4 at `diagnosis_dt_s`)."""
        return FixedStep(self.diagnosis_dt_s)

    def for_synthetic(self, dither_hz: float | None) -> AbstractMethod:
        """Synthetic logs: the drive's own method without dither; RK4 at
        min(synthetic_dt_max_s, 1 / (synthetic_dither_steps f_d)) with it."""
        if dither_hz is None:
            return None
        return FixedStep(min(self.synthetic_dt_max_s, 1.0 / (self.synthetic_dither_steps * float(dither_hz))))

    def for_closed_loop(self, sample_s: float) -> FixedStep:
        """A closed-loop record sampled every `sample_s` (s): RK4 dividing
        the sample step evenly, dt <= `closed_loop_dt_max_s` (the controller
        holds its output over a sample, so each sample is one smooth piece)."""
        return FixedStep(_even_step(float(sample_s), self.closed_loop_dt_max_s))

    def locked(self, samples_per_period: int = 16, substeps: int = 4) -> LockedRK4:
        """The dither-locked RK4 grid of the optimiser's loss."""
        return LockedRK4(samples_per_period=int(samples_per_period), substeps=int(substeps))


STEP_POLICY = StepPolicy()
"""The default step policy, used everywhere in valvejax."""


def output_times(t1: float, fs: float) -> np.ndarray:
    """0, 1/fs, ..., t1 (s)."""
    n = int(round(t1 * fs))
    return np.arange(n + 1) / fs
