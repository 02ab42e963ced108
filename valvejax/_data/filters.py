"""Signal processing of sampled series (thesis section 8.1 and Appendix):
zero-phase Butterworth low-pass (`lowpass`, 5th order, filtfilt), averaging
over one dither period (`dither_average`), detection of rising, falling and
hold segments of a command (`detect_segments`) and of a dither frequency
(`detect_dither_hz`)."""

import functools
from typing import NamedTuple

import numpy as np
from jaxtyping import ArrayLike, Float
from scipy.signal import butter, sosfiltfilt

from .._metrics import period_average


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


def detect_segments(t: Float[ArrayLike, " n"], u: Float[ArrayLike, " n"], *, min_duration_s: float = 0.05,
                    slope_frac: float = 0.1) -> list[Segment]:
    """Rising, falling and hold segments of the command u (V) over t (s).

    The command is first low-passed (zero-phase, 5 Hz, removing dither and
    noise); a sample is rising/falling where the slope exceeds `slope_frac`
    of the largest |slope|; runs shorter than `min_duration_s` are merged
    into their neighbours.

    **Arguments:**

    - `t`: sample times (s), uniform.
    - `u`: the command voltage (V) at `t`.
    - `min_duration_s`: the shortest run kept (s), default 0.05.
    - `slope_frac`: the slope threshold, a fraction of the largest |du/dt|, default 0.1.

    **Returns:** the segments in time order, each a `Segment(kind, start, stop,
    u0, u1)`: kind "rising", "falling" or "hold", the samples [start, stop)
    and the command (V) at both ends.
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
    """True when the command rises over >= half its range and later falls
    back over >= half of it (one complete ramp up and down); a rise or a fall
    may pause on holds (a staircase of plateaus counts)."""
    span = float(np.ptp(np.asarray(u)))
    if span <= 0:
        return False
    rise_lo, fall_hi, rose = None, None, False
    for s in segs:
        if s.kind == "rising":
            rise_lo = s.u0 if rise_lo is None else rise_lo
            rose = rose or s.u1 - rise_lo >= 0.5 * span
            fall_hi = None
        elif s.kind == "falling":
            rise_lo = None
            if rose:
                fall_hi = s.u0 if fall_hi is None else fall_hi
                if fall_hi - s.u1 >= 0.5 * span:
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


HOLD_MIN_S = 0.3  # holds shorter than this are not used by `noise_std`
HOLD_SETTLE_S = 0.15  # the start of a hold skipped by `noise_std` (the spool settles)


def second_difference_std(y) -> float:
    """The std of white noise on a series y (its unit) from the median absolute deviation of its second
    difference: var(y[k+1] - 2 y[k] + y[k-1]) = 6 sigma^2 (it underestimates noise that a sensor filtered)."""
    y = np.asarray(y, dtype=float)
    d2 = y[2:] - 2.0 * y[1:-1] + y[:-2]
    return float(np.median(np.abs(d2 - np.median(d2)))) / 0.6745 / np.sqrt(6.0)


def noise_std(t, u, y, dither_hz: float | None = None) -> float:
    """The std of the measurement noise on a series y (its unit), robust to
    coloured (sensor-filtered) noise.

    On the command's holds (`detect_segments`, at least HOLD_MIN_S long,
    their first HOLD_SETTLE_S skipped) the true output is nearly constant, so
    the spread of y there is the noise whatever its spectrum: y is regressed
    per hold on a quadratic in time (creep) and, with dither, on the first
    three harmonics of the dither frequency (the modelled ripple), and the
    residual variances are pooled. Without usable holds: the median absolute
    second difference (exact for white noise: var(y[k+1] - 2 y[k] + y[k-1]) =
    6 sigma^2; it underestimates noise that a sensor filtered). The larger of
    the two is returned when both exist (the second difference never
    overestimates white noise)."""
    t = np.asarray(t, dtype=float)
    y = np.asarray(y, dtype=float)
    sig_d2 = second_difference_std(y)
    fs = (len(t) - 1) / (t[-1] - t[0])
    num, den = 0.0, 0
    for s in detect_segments(t, u):
        if s.kind != "hold":
            continue
        a = s.start + int(round(HOLD_SETTLE_S * fs))
        b = s.stop - 2
        if (b - a) / fs < HOLD_MIN_S - HOLD_SETTLE_S or b - a < 20:
            continue
        tt = t[a:b] - t[a]
        cols = [np.ones_like(tt), tt, tt * tt]
        if dither_hz:
            for k in (1, 2, 3):
                w = 2.0 * np.pi * k * dither_hz
                if k * dither_hz < 0.45 * fs:
                    cols += [np.sin(w * tt), np.cos(w * tt)]
        A = np.stack(cols, axis=1)
        res = y[a:b] - A @ np.linalg.lstsq(A, y[a:b], rcond=None)[0]
        num += float(res @ res)
        den += (b - a) - A.shape[1]
    if den <= 0:
        return sig_d2
    return max(sig_d2, float(np.sqrt(num / den)))
