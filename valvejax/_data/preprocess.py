"""Preprocessing of logs, and logs as drives of the model.

`log_drive` turns a log into the drive of a simulation: the measured current
(its fit to the command plus the zero-phase low-passed rest, see
`filter_current`) when the log has one, the voltage otherwise;
`simulate_log` simulates a valve over a log at `log.t`.
"""

from __future__ import annotations

import numpy as np

from .._drives import CurrentDrive, VoltageDrive
from .._signals import LogSignal, Spline
from .._solve.methods import STEP_POLICY
from .._solve.simulate import simulate
from .filters import lowpass
from .log import Log

THESIS_CUTOFF_HZ = 20.0  # thesis Appendix: butter(5, 20/(fs/2)) + filtfilt
REF_RESIDUAL_HZ = 1.0  # low-pass (Hz) of the current's deviation from the command-referenced fit, no dither


def command_reference(log: Log, i):
    """The part of a current series i (A; or columns of series) that follows
    the logged command: its least-squares fit b0 + b1 u(t) (a
    current-controlled amplifier's static gain and offset; linear in i)."""
    u = np.asarray(log.u, float)
    A = np.stack([np.ones_like(u), u], axis=1)
    b = np.linalg.lstsq(A, np.asarray(i, float), rcond=None)[0]
    return A @ b


def filter_current(log: Log, i, cutoff_hz: float | str | None = "auto", reference: bool = True):
    """A current series i (A) at log.t as the model's drive (linear in i; a
    2-D i is filtered column by column).

    reference=True (default): the fit to the command (`command_reference`)
    plus the rest (i minus that fit: measurement noise, dither, amplifier
    lag) zero-phase low-passed (5th-order Butterworth, filtfilt) at the
    cutoff; "auto": REF_RESIDUAL_HZ (1 Hz) without dither, 3x the dither
    frequency with dither (capped below Nyquist). The command's ramp corners
    stay sharp. reference=False: the whole current low-passed ("auto": 20 Hz,
    the thesis's Appendix, or 3x the dither frequency). cutoff None: unfiltered.

    Why: the thesis's 20 Hz low-pass of the whole current rounds the ramp
    corners, and on slow ramps with long holds even a few Hz of filtered
    noise in the force shifts the stuck spool (the LuGre model creeps under
    small vibrating forces) and the staircase after it; with the command
    reference and its rest at 1 Hz the model at the true parameters sits at
    the data's noise floor (benchmarks/README.md, "Measurements behind the
    code's choices")."""
    i = np.asarray(i, float)
    if reference and log.u is not None:
        fc = current_cutoff_hz(log, cutoff_hz, default_hz=REF_RESIDUAL_HZ)
        if fc is None:
            return i
        ref = command_reference(log, i)
        pad = "even" if log.dither_hz is None else "odd"  # the rest: noise, or the dither
        return ref + lowpass(i - ref, log.fs, fc, long_pad=pad)
    fc = current_cutoff_hz(log, cutoff_hz)
    return i if fc is None else lowpass(i, log.fs, fc)


def current_for_drive(log: Log, cutoff_hz: float | str | None = "auto", reference: bool = True):
    """The measured current (A) as used to drive the model (`filter_current`)."""
    if log.i is None:
        raise ValueError(f"{log.path}: the log has no current column")
    return filter_current(log, log.i, cutoff_hz, reference)


def current_cutoff_hz(log: Log, cutoff_hz="auto", default_hz: float = THESIS_CUTOFF_HZ):
    """The low-pass cutoff (Hz) for "auto" (default_hz without dither, 3x the
    dither frequency with it; None at or above 0.45 fs) or the given one."""
    if cutoff_hz is None:
        return None
    if cutoff_hz == "auto":
        fc = default_hz if log.dither_hz is None else 3.0 * log.dither_hz
        return fc if fc < 0.45 * log.fs else None
    return float(cutoff_hz)


def log_drive(log: Log, dither_frequency_hz: float | None = None, cutoff_hz: float | str | None = "auto"):
    """The drive of a log: `CurrentDrive` from the (filtered) measured current
    when the log has one, else `VoltageDrive(Sampled(t, u))` through the coil
    equation. dither_frequency_hz defaults to the detected one."""
    fd = log.dither_hz if dither_frequency_hz is None else dither_frequency_hz
    t = np.asarray(log.t)
    if log.i is not None:
        cur = current_spline(log, np.asarray(log.i), cutoff_hz)
        return CurrentDrive(cur, LogSignal.of(t, np.asarray(log.u)), dither_frequency_hz=fd)
    return VoltageDrive(LogSignal.of(t, np.asarray(log.u)))


def current_spline(log: Log, i, cutoff_hz="auto"):
    """A current series i (A) at log.t as the model's drive: `filter_current`,
    then a C2 cubic spline through every sample, so that the adaptive solver
    does not stop at every sample's kink (the command reference's sharp ramp
    corners need every knot). A 2-D i gives one spline per column, coef
    (4, n - 1, columns). Linear in i."""
    t = np.asarray(log.t)
    return Spline.through(t, filter_current(log, i, cutoff_hz))


def current_noise_std(log: Log) -> float:
    """The white-noise std (A) of the logged current, from its part above a
    quarter of the sampling rate (above any dither below fs/4): std of the
    high-passed current / sqrt(1 - 2 f_hp / fs). 0 without a current column."""
    if log.i is None:
        return 0.0
    f_hp = 0.25 * log.fs
    if log.dither_hz is not None:
        f_hp = max(f_hp, 2.0 * log.dither_hz)
    if f_hp >= 0.45 * log.fs:
        return 0.0
    hp = np.asarray(log.i) - lowpass(log.i, log.fs, f_hp)
    return float(np.std(hp[10:-10]) / np.sqrt(1.0 - 2.0 * f_hp / log.fs))


def simulate_log(valve, log: Log, *, drive=None, current_cutoff_hz="auto", **simulate_kw):
    """Simulate `valve` driven as in `log` (see `log_drive`), sampled at log.t."""
    drive = log_drive(log, cutoff_hz=current_cutoff_hz) if drive is None else drive
    simulate_kw.setdefault("method", STEP_POLICY.for_log(log.fs, log.dither_hz))
    return simulate(valve, drive, ts=np.asarray(log.t), **simulate_kw)
