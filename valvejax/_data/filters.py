"""Signal processing of sampled series (thesis section 8.1 and Appendix):
zero-phase Butterworth low-pass (`lowpass`, 5th order, filtfilt), averaging
over one dither period (`dither_average`), detection of rising, falling and
hold segments of a command (`detect_segments`) and of a dither frequency
(`detect_dither_hz`)."""

import functools
from typing import NamedTuple

import numpy as np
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
