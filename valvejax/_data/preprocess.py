"""Preprocessing of logs, and logs as drives of the model.

Thesis section 8.1 and Appendix: zero-phase Butterworth low-pass
(`lowpass`, 5th order, filtfilt), averaging over one dither period
(`dither_average`), detection of rising, falling and hold segments from the
command (`detect_segments`) and of the dither frequency (`detect_dither_hz`).

`log_drive` turns a log into the drive of a simulation: the measured current
(its fit to the command plus the zero-phase low-passed rest, see
`filter_current`) when the log has one, the voltage otherwise;
`simulate_log` simulates a valve over a log at `log.t`.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import numpy as np
from scipy.signal import butter, sosfiltfilt

from .._drives import CurrentDrive, VoltageDrive
from .._metrics import period_average
from .._signals import LogSignal, Spline
from .._solve.methods import STEP_POLICY
from .._solve.simulate import simulate
from .log import Log

THESIS_CUTOFF_HZ = 20.0  # thesis Appendix: butter(5, 20/(fs/2)) + filtfilt

@functools.lru_cache(maxsize=64)
def _butter_sos(order: int, wn: float):
    """Butterworth low-pass sections (designed once per order and cutoff, then cached)."""
    return butter(order, wn, output="sos")


def lowpass(y, fs: float, cutoff_hz: float, order: int = 5, long_pad: str | None = None):
    """Zero-phase Butterworth low-pass (filtfilt, second-order sections), as in
    the thesis (`butter(5, fc/(fs/2))`, `filtfilt`). Returns y unchanged when
    the cutoff is at or above Nyquist. long_pad "even" or "odd": pad the ends
    by three periods of the cutoff (at most the series' length) with that
    reflection instead of scipy's few samples (odd). Odd reflection pins the
    ends to the first and last raw samples (their noise stays in the ends):
    "even" for noise; "odd" keeps a sinusoid (dither)."""
    y = np.asarray(y, dtype=float)
    wn = cutoff_hz / (fs / 2.0)
    if wn >= 1.0:
        return y.copy()
    sos = _butter_sos(int(order), float(wn)).copy()  # (SciPy's filter wants a writeable array)
    if long_pad:  # along axis 0 (columns of a 2-D y are separate series)
        return sosfiltfilt(sos, y, axis=0, padtype=long_pad, padlen=int(min(y.shape[0] - 1, 3.0 * fs / cutoff_hz)))
    return sosfiltfilt(sos, y, axis=0)


def dither_average(t, y, period_s: float):
    """The centred average of y over one dither period (s) (metrics.period_average)."""
    return np.asarray(period_average(np.asarray(t), np.asarray(y), float(period_s)))


class Segment(NamedTuple):
    """A run of the command: kind "rising" | "falling" | "hold", samples
    [start, stop), and the command (V) at both ends."""

    kind: str
    start: int
    stop: int
    u0: float
    u1: float


def detect_segments(t, u, *, min_duration_s: float = 0.05, slope_frac: float = 0.1) -> list[Segment]:
    """Rising, falling and hold segments of the command u (V) over t (s).

    The command is first low-passed (zero-phase, 5 Hz, removing dither and
    noise); a sample is rising/falling where the slope exceeds `slope_frac`
    of the largest |slope|; runs shorter than `min_duration_s` are merged
    into their neighbours.
    """
    t = np.asarray(t, dtype=float)
    u = np.asarray(u, dtype=float)
    fs = (len(t) - 1) / (t[-1] - t[0])
    us = lowpass(u, fs, 5.0) if fs > 20.0 else u
    du = np.gradient(us, t)
    top = np.max(np.abs(du))
    span = np.ptp(us)
    if top <= 0 or span <= 0:
        return [Segment("hold", 0, len(t), float(u[0]), float(u[-1]))]
    lab = np.where(du > slope_frac * top, 1, np.where(du < -slope_frac * top, -1, 0))
    runs = _runs(lab)
    min_n = max(1, int(round(min_duration_s * fs)))
    changed = True
    while changed and len(runs) > 1:
        changed = False
        for k, (v, a, b) in enumerate(runs):
            if b - a < min_n:
                nb = runs[k - 1] if k > 0 else runs[k + 1]
                lab[a:b] = nb[0]
                runs = _runs(lab)
                changed = True
                break
    names = {1: "rising", -1: "falling", 0: "hold"}
    return [Segment(names[v], a, b, float(us[a]), float(us[b - 1])) for v, a, b in runs]


def _runs(lab):
    edges = np.flatnonzero(np.diff(lab)) + 1
    starts = np.concatenate([[0], edges])
    stops = np.concatenate([edges, [len(lab)]])
    return [(int(lab[a]), int(a), int(b)) for a, b in zip(starts, stops)]


def has_full_ramp(segs: list[Segment], u) -> bool:
    """True when a rise over >= half the command range is followed by a fall
    over >= half of it (one complete ramp up and down)."""
    span = float(np.ptp(np.asarray(u)))
    if span <= 0:
        return False
    rose = False
    for s in segs:
        if s.kind == "rising" and s.u1 - s.u0 >= 0.5 * span:
            rose = True
        if s.kind == "falling" and rose and s.u0 - s.u1 >= 0.5 * span:
            return True
    return False


def describe_segments(segs: list[Segment]) -> str:
    return ", ".join(f"{s.kind} {s.u0:.3g}->{s.u1:.3g} V" for s in segs[:8]) + (" ..." if len(segs) > 8 else "")


def detect_dither_hz(t, x, *, f_min_hz: float = 30.0, min_fraction: float = 0.3) -> float | None:
    """The dither frequency (Hz) of x, or None: the largest spectral peak above
    f_min_hz of x minus its 10 Hz low-pass, counted as dither when the peak
    (+-2 bins) holds at least `min_fraction` of the power above f_min_hz (a
    sinusoid does; noise and ramp corners do not)."""
    t = np.asarray(t, dtype=float)
    x = np.asarray(x, dtype=float)
    fs = (len(t) - 1) / (t[-1] - t[0])
    if fs < 4 * f_min_hz or len(t) < 256:
        return None
    r = x - lowpass(x, fs, 10.0)
    spec = np.abs(np.fft.rfft(r * np.hanning(len(r)))) ** 2
    f = np.fft.rfftfreq(len(r), 1.0 / fs)
    band = np.flatnonzero(f >= f_min_hz)
    if band.size < 8:
        return None
    kk = band[int(np.argmax(spec[band]))]
    lo, hi = max(kk - 2, band[0]), min(kk + 3, len(f))
    total = float(np.sum(spec[band])) + 1e-300
    if np.sum(spec[lo:hi]) < min_fraction * total:
        return None
    return float(np.sum(f[lo:hi] * spec[lo:hi]) / np.sum(spec[lo:hi]))


# ------------------------------------------------------------- simulation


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

    Why: a low-pass of the whole current rounds the ramp corners, and on slow
    ramps and long holds even a few Hz of filtered noise in the force shifts
    the stuck spool (the LuGre model creeps under small vibrating forces) and
    the staircase after it; the cost at the true parameters stays near the
    noise floor only with the reference and a ~1 Hz rest (the comparison
    belongs in `experiments/results/bench_identify.md`)."""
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
