"""Preprocessing of logs, and logs as drives of the model.

`log_drive` turns a log into the drive of a simulation: the measured current
(its fit to the command plus the zero-phase low-passed rest, see
`filter_current`) when the log has one, the voltage otherwise;
`simulate_log` simulates a valve over a log at `log.t`.
"""

from __future__ import annotations

import warnings

import equinox as eqx
import numpy as np
import scipy.optimize
import scipy.signal

from .._custom_types import ArrayLike, Float
from .._drives import AbstractDrive, CurrentDrive, VoltageDrive
from .._model.valve import Valve
from .._signals import LogSignal, Spline
from .._solve.methods import STEP_POLICY
from .._solve.simulate import Solution, simulate
from .filters import lowpass
from .log import Log

THESIS_CUTOFF_HZ = 20.0  # thesis Appendix: butter(5, 20/(fs/2)) + filtfilt
REF_RESIDUAL_HZ = 1.0  # low-pass (Hz) of the current's deviation from the command-referenced fit, no dither


class AutoCutoff(eqx.Module):
    """The current's low-pass cut-off chosen from the log (the default of every
    `current_cutoff_hz` / `cutoff_hz` option): without dither the default
    cut-off (1 Hz for the rest after the command reference, 20 Hz for the
    whole current, the thesis's Appendix), with dither 3x the dither
    frequency; no filtering at or above 0.45 fs (see `filter_current`).

    **Arguments:** none (a marker; `AutoCutoff()`).
    """


Cutoff = float | AutoCutoff | None
"""A current low-pass option: a cut-off (Hz), `AutoCutoff()`, or None (unfiltered)."""


def as_cutoff(cutoff_hz: float | AutoCutoff | str | None, stacklevel: int = 3) -> float | AutoCutoff | None:
    """The typed cut-off option: the string `"auto"` (release 0.1's spelling,
    kept for one release) becomes `AutoCutoff()` with a DeprecationWarning;
    `AutoCutoff()`, None and numbers pass unchanged.

    **Arguments:**

    - `cutoff_hz`: a cut-off (Hz), `AutoCutoff()`, None, or the deprecated `"auto"`.
    - `stacklevel`: the warning's stack level (the caller of the public function).

    **Returns:** `AutoCutoff()`, None or the cut-off (Hz).
    """
    if isinstance(cutoff_hz, str):
        if cutoff_hz != "auto":
            raise ValueError(f"cutoff must be a frequency (Hz), AutoCutoff() or None, not {cutoff_hz!r}")
        warnings.warn('the cut-off "auto" is deprecated; use valvejax.AutoCutoff()', DeprecationWarning,
                      stacklevel=stacklevel)
        return AutoCutoff()
    return cutoff_hz


REFERENCE_LAG_MAX_S = 1.0
"""The largest first-order lag (s) `command_lag` considers."""

LAG_CHI2 = 10.83
"""`command_lag` keeps a lag only when it lowers the squared error of the fit by more than this many of the
rest's variances (the 0.1 % point of chi-square with one degree of freedom): otherwise the lag is 0."""

DITHER_LEFT_SHARE = 0.01
"""The command reference carries the dither when the current minus the reference keeps at most this share of
the current's power within 1 Hz of the dither frequency (`command_lag`)."""

_LAGS: dict = {}  # (n, fs, dither_hz, hash(u), hash(i)) -> command_lag's result (asked for by every problem)


def _lagged(u, h: float, lag_s: float):
    """u (V) through a first-order lag of time constant lag_s (s), unit gain, u linear between samples h (s)
    apart (the exact discretisation), starting at rest at u[0]."""
    u = np.asarray(u, float)
    if lag_s <= 0.0:
        return u
    a = float(np.exp(-h / lag_s))
    g = lag_s * (1.0 - a) / h
    b = np.asarray([1.0 - g, g - a])
    zi = scipy.signal.lfiltic(b, [1.0, -a], [u[0]], [u[0]])
    return scipy.signal.lfilter(b, [1.0, -a], u, zi=zi)[0]


def _reference_basis(log: Log, lag_s: float):
    y = _lagged(log.u, 1.0 / log.fs, lag_s)
    return np.stack([np.ones_like(y), y], axis=1)


def command_lag(log: Log) -> tuple[float, bool | None]:
    """How the logged current follows the logged command: the time constant
    (s) of the first-order lag that fits `log.i` best (`command_reference`),
    and, on a log with dither, whether the reference carries the dither (the
    rest keeps at most DITHER_LEFT_SHARE of the current's power at the dither
    frequency: a voltage across the coil logged with its dither) or not (a
    current-controlled amplifier whose command does not show the dither);
    None without dither.

    The lag: a bounded scalar search over log(lag) in [0.05 / fs,
    REFERENCE_LAG_MAX_S], the gain and offset by linear least squares at
    each; 0 when the static fit (the current follows the command within a
    sample) is as good (`LAG_CHI2`). A coil driven by a voltage lags by L / R (1 ms for the
    thesis valve). Cached per log (by its dither frequency and the contents of u and i).

    **Arguments:**

    - `log`: a log with a current column.

    **Returns:** (lag in s, carries the dither or None).
    """
    i = np.asarray(log.i, float)
    key = (log.n, log.fs, log.dither_hz, hash(np.asarray(log.u, float).tobytes()), hash(i.tobytes()))
    if key in _LAGS:
        return _LAGS[key]

    def sse(lag_s):
        A = _reference_basis(log, lag_s)
        r = i - A @ np.linalg.lstsq(A, i, rcond=None)[0]
        return float(r @ r)

    h = 1.0 / log.fs
    res = scipy.optimize.minimize_scalar(lambda x: sse(float(np.exp(x))), method="bounded",
                                         bounds=(np.log(0.05 * h), np.log(REFERENCE_LAG_MAX_S)),
                                         options=dict(xatol=1e-3))
    lag = float(np.exp(res.x))
    s_lag, s_0 = sse(lag), sse(0.0)
    if not (s_0 - s_lag) * log.n > LAG_CHI2 * s_lag:  # the lag's one parameter must be significant
        lag = 0.0
    carries = None
    if log.dither_hz is not None:
        f = np.fft.rfftfreq(log.n, h)
        near = np.abs(f - log.dither_hz) < 1.0
        rest = i - command_reference(log, i, lag)
        p_rest = float(np.sum(np.abs(np.fft.rfft(rest - rest.mean())[near]) ** 2))
        p_i = float(np.sum(np.abs(np.fft.rfft(i - i.mean())[near]) ** 2))
        carries = bool(p_rest <= DITHER_LEFT_SHARE * p_i)
    if len(_LAGS) > 256:
        _LAGS.clear()
    _LAGS[key] = (lag, carries)
    return lag, carries


def command_reference(log: Log, i, lag_s: float | None = None):
    """The part of a current series i (A; or columns of series) that follows
    the logged command: its least-squares fit b0 + b1 (u through a first-order
    lag)(t), the lag `lag_s` (s; default `command_lag(log)`'s, fitted on the
    log's own current, so that the reference is linear in i): a current-
    controlled amplifier's static gain and offset (lag 0), or a coil's
    current under the voltage (lag L / R)."""
    lag = command_lag(log)[0] if lag_s is None else float(lag_s)
    A = _reference_basis(log, lag)
    b = np.linalg.lstsq(A, np.asarray(i, float), rcond=None)[0]
    return A @ b


def filter_current(log: Log, i: Float[ArrayLike, " n *columns"], cutoff_hz: Cutoff = AutoCutoff(),
                   reference: bool = True) -> Float[np.ndarray, " n *columns"]:
    """A current series i (A) at log.t as the model's drive (linear in i; a
    2-D i is filtered column by column).

    reference=True (default): the fit to the command (`command_reference`:
    the command through the first-order lag that fits the log's current,
    `command_lag`) plus the rest (i minus that fit: measurement noise, the
    dither where the command does not carry it, amplifier lag) zero-phase
    low-passed (5th-order Butterworth, filtfilt) at the cutoff; `AutoCutoff()`:
    REF_RESIDUAL_HZ (1 Hz) without dither and with a dither that the reference
    carries (a voltage-driven coil logged with its dithered voltage), 3x the
    dither frequency otherwise (capped below Nyquist). The command's ramp
    corners stay sharp. reference=False: the whole current low-passed
    (`AutoCutoff()`: 20 Hz, the thesis's Appendix, or 3x the dither frequency).
    cutoff None: unfiltered.

    Why: the thesis's 20 Hz low-pass of the whole current rounds the ramp
    corners, and on slow ramps with long holds even a few Hz of filtered
    noise in the force shifts the stuck spool (the LuGre model creeps under
    small vibrating forces) and the staircase after it; with the command
    reference and its rest at 1 Hz the model at the true parameters sits at
    the data's noise floor (benchmarks/README.md, "Measurements behind the
    code's choices"). The lag: a coil's current lags its voltage by L / R,
    and under a clipped dither it holds harmonics far above 3x the dither
    frequency, which a static reference leaves in the rest and the low-pass
    removes (benchmarks/README.md, "The lagged command reference").

    **Arguments:**

    - `log`: the log (its `t`, `u`, `fs` and detected dither frequency).
    - `i`: the current series (A) at `log.t`, or columns of series.
    - `cutoff_hz`: the low-pass cut-off (Hz), `AutoCutoff()` (default) or None
      (unfiltered); the string `"auto"` is deprecated.
    - `reference`: filter only the rest after the command reference (default True).

    **Returns:** the filtered current (A), the shape of `i`.
    """
    cutoff_hz = as_cutoff(cutoff_hz)
    i = np.asarray(i, float)
    if reference and log.u is not None:
        lag, carries = command_lag(log) if log.i is not None else (0.0, None)
        if isinstance(cutoff_hz, AutoCutoff) and carries:  # the rest is noise (and slow drift): as without dither
            fc = REF_RESIDUAL_HZ if REF_RESIDUAL_HZ < 0.45 * log.fs else None
        else:
            fc = current_cutoff_hz(log, cutoff_hz, default_hz=REF_RESIDUAL_HZ)
        if fc is None:
            return i
        ref = command_reference(log, i, lag)
        pad = "even" if log.dither_hz is None or carries else "odd"  # the rest: noise, or the dither
        return ref + lowpass(i - ref, log.fs, fc, long_pad=pad)
    fc = current_cutoff_hz(log, cutoff_hz)
    return i if fc is None else lowpass(i, log.fs, fc)


def current_for_drive(log: Log, cutoff_hz: Cutoff = AutoCutoff(), reference: bool = True) -> Float[np.ndarray, " n"]:
    """The measured current (A) as used to drive the model (`filter_current`)."""
    if log.i is None:
        raise ValueError(f"{log.path}: the log has no current column")
    return filter_current(log, log.i, cutoff_hz, reference)


def current_cutoff_hz(log: Log, cutoff_hz: Cutoff = AutoCutoff(), default_hz: float = THESIS_CUTOFF_HZ) -> float | None:
    """The low-pass cutoff (Hz) for `AutoCutoff()` (default_hz without dither, 3x the
    dither frequency with it; None at or above 0.45 fs) or the given one."""
    cutoff_hz = as_cutoff(cutoff_hz)
    if cutoff_hz is None:
        return None
    if isinstance(cutoff_hz, AutoCutoff):
        fc = default_hz if log.dither_hz is None else 3.0 * log.dither_hz
        return fc if fc < 0.45 * log.fs else None
    return float(cutoff_hz)


def log_drive(log: Log, dither_frequency_hz: float | None = None,
              cutoff_hz: Cutoff = AutoCutoff()) -> CurrentDrive | VoltageDrive:
    """The drive of a log: `CurrentDrive` from the (filtered) measured current
    when the log has one, else `VoltageDrive(Sampled(t, u))` through the coil
    equation.

    **Arguments:**

    - `log`: the log.
    - `dither_frequency_hz`: the dither frequency (Hz) the drive reports;
      default the one detected in the log.
    - `cutoff_hz`: the current's low-pass (`filter_current`): a cut-off (Hz),
      `AutoCutoff()` (default) or None.

    **Returns:** the `CurrentDrive` (current in A) or `VoltageDrive` (V).
    """
    cutoff_hz = as_cutoff(cutoff_hz)
    fd = log.dither_hz if dither_frequency_hz is None else dither_frequency_hz
    t = np.asarray(log.t)
    if log.i is not None:
        cur = current_spline(log, np.asarray(log.i), cutoff_hz)
        return CurrentDrive(cur, LogSignal.of(t, np.asarray(log.u)), dither_frequency_hz=fd)
    return VoltageDrive(LogSignal.of(t, np.asarray(log.u)))


def current_spline(log: Log, i: Float[ArrayLike, " n *columns"], cutoff_hz: Cutoff = AutoCutoff()) -> Spline:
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


def simulate_log(valve: Valve, log: Log, *, drive: AbstractDrive | None = None,
                 current_cutoff_hz: Cutoff = AutoCutoff(), **simulate_kw) -> Solution:
    """Simulate `valve` driven as in `log` (see `log_drive`), sampled at log.t.

    **Arguments:**

    - `valve`: the model.
    - `log`: the log.
    - `drive`: the drive; default `log_drive(log, cutoff_hz=current_cutoff_hz)`.
    - `current_cutoff_hz`: the current's low-pass (`filter_current`): a
      cut-off (Hz), `AutoCutoff()` (default) or None.
    - `**simulate_kw`: passed to `simulate` (default `method`:
      `STEP_POLICY.for_log`).

    **Returns:** the `Solution` at `log.t`.
    """
    current_cutoff_hz = as_cutoff(current_cutoff_hz)
    drive = log_drive(log, cutoff_hz=current_cutoff_hz) if drive is None else drive
    simulate_kw.setdefault("method", STEP_POLICY.for_log(log.fs, log.dither_hz))
    return simulate(valve, drive, ts=np.asarray(log.t), **simulate_kw)
