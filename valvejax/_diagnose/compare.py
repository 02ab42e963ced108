"""Measured vs model: fit %, loop metrics, residual whiteness tests, errors
by regime, the residual spectrum and what the residual correlates with.

Like MATLAB's `compare` and `resid`: fit % = 100 (1 - |y - y_model| / |y -
mean y|); the residual autocorrelation and the command-residual
cross-correlation with 99 % confidence bounds +-2.576/sqrt(n) (the bounds of
a white residual); plus what `resid` does not give: hysteresis, threshold
and slope measured vs model, residual RMS and mean per regime (sticking vs
sliding, rising vs falling vs hold, current level, position), the residual
spectrum, and `residual_signature`: the share of the residual variance
explained by time, position, velocity sign, current level or one frequency.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import equinox as eqx
import numpy as np

from scipy.signal import welch

from .. import _metrics as metrics
from .._data.log import Log, as_logs, check_output_moves
from .._data.filters import lowpass
from .._data.preprocess import simulate_log
from .._model.valve import Valve
from .._solve.methods import STEP_POLICY

DIAG_METHOD = STEP_POLICY.for_diagnosis()

Z99 = 2.5758293035489004  # two-sided 99 % normal quantile
N_LAGS = 50


def _xcorr(a, b, max_lag):
    """Normalised cross-correlation r_ab(k) = sum a_t b_{t+k} / (n sd_a sd_b), k = -max_lag..max_lag."""
    a = np.asarray(a, float) - np.mean(a)
    b = np.asarray(b, float) - np.mean(b)
    n = a.shape[0]
    f = np.fft.rfft(a, 2 * n)
    g = np.fft.rfft(b, 2 * n)
    c = np.fft.irfft(np.conj(f) * g)
    den = max(math.sqrt(float(a @ a) * float(b @ b)), 1e-300)
    pos = c[: max_lag + 1] / den
    neg = c[::-1][: max_lag][::-1] / den
    return np.arange(-max_lag, max_lag + 1), np.concatenate([neg, pos])


def autocorrelation(r, max_lag=N_LAGS):
    """Residual autocorrelation at lags 0..max_lag and the 99 % bound."""
    lags, c = _xcorr(r, r, max_lag)
    return lags[max_lag:], c[max_lag:], Z99 / math.sqrt(len(r))


def spectrum(r, fs):
    """One-sided power spectral density (Welch, Hann windows of 1 s or n/4)."""

    nper = int(min(len(r), max(64, min(fs, len(r) // 4))))
    f, p = welch(np.asarray(r, float), fs=fs, nperseg=nper)
    return f, p


def _bins(x, k):
    """k equal-width bins over the range of x: (bin index per sample, edges)."""
    x = np.asarray(x, float)
    lo, hi = float(np.min(x)), float(np.max(x))
    if hi <= lo:
        return np.zeros(len(x), int), np.array([lo, hi])
    edges = np.linspace(lo, hi, k + 1)
    return np.clip(np.searchsorted(edges, x, side="right") - 1, 0, k - 1), edges


def _r2_groups(r, g):
    """Share of var(r) explained by group means."""
    r = np.asarray(r, float) - np.mean(r)
    tot = float(r @ r)
    if tot <= 0:
        return 0.0
    fitted = np.zeros_like(r)
    for k in np.unique(g):
        m = g == k
        fitted[m] = r[m].mean()
    return float(fitted @ fitted) / tot


def _r2_poly(r, t, deg=3):
    r = np.asarray(r, float) - np.mean(r)
    tot = float(r @ r)
    if tot <= 0:
        return 0.0
    x = (t - t.mean()) / max(np.ptp(t), 1e-300)
    A = np.vander(x, deg + 1)
    c = np.linalg.lstsq(A, r, rcond=None)[0]
    f = A @ c
    return float(f @ f) / tot


def _peak_share(r, fs):
    """The frequency (Hz) of the largest spectral peak above 0.5 Hz and the
    share of var(r) a sinusoid at that frequency explains (an R^2, like the
    other signatures)."""
    r = np.asarray(r, float) - np.mean(r)
    f, p = spectrum(r, fs)
    ok = f > 0.5
    if len(f) < 8 or not ok.any() or float(r @ r) <= 0:
        return None, 0.0
    fk = float(f[int(np.flatnonzero(ok)[np.argmax(p[ok])])])
    t = np.arange(len(r)) / fs
    best = 0.0
    for ff in fk * np.linspace(0.9, 1.1, 21):  # the Welch bin is coarse: refine the frequency
        A = np.column_stack([np.sin(2 * np.pi * ff * t), np.cos(2 * np.pi * ff * t)])
        c = np.linalg.lstsq(A, r, rcond=None)[0]
        g = A @ c
        share = float(g @ g) / float(r @ r)
        if share > best:
            best, fk_best = share, ff
    return float(fk_best), best


def _regime_masks(log, sol):
    u = np.asarray(log.u, float)
    rising, falling, hold = metrics.segments(_smooth_cmd(log))
    v = np.asarray(sol.v)
    vmax = max(float(np.max(np.abs(v))), 1e-300)
    stick = np.abs(v) < 0.01 * vmax
    drive = np.asarray(log.i) if log.i is not None else u
    cb, _ = _bins(drive, 4)
    x = np.asarray(sol.x)
    xb, _ = _bins(x, 4)
    masks = {"sticking": stick, "sliding": ~stick, "rising": rising, "falling": falling, "hold": hold}
    for k in range(cb.max() + 1):
        masks[f"current level {k + 1}/4" if log.i is not None else f"command level {k + 1}/4"] = cb == k
    for k in range(xb.max() + 1):
        masks[f"position {k + 1}/4"] = xb == k
    return masks


def _smooth_cmd(log):

    u = np.asarray(log.u, float)
    return lowpass(u, log.fs, 5.0) if log.fs > 20 else u


def residual_signature(valve, residuals, logs) -> dict:
    """What the residual correlates with (pooled over the logs).

    **Arguments:** `valve` (the model, simulated for its spool position and
    velocity), `residuals` (measured minus model, one array per log, output
    unit), `logs`.

    **Returns:** a dict: `r2` (the R^2 of the residual on a cubic in time, on
    10 position bins of the model's x, on the velocity sign (+, -, at rest),
    on 10 current (or command) level bins, and the share of the largest
    spectral peak), `peak_frequency_hz`, `strongest` (the largest) and
    `strongest_text`. A white residual has all of them small."""

    logs = as_logs(logs)
    parts = {"time": [], "position": [], "velocity sign": [], "current level": [], "frequency": []}
    freqs, weights = [], []
    for lg, r in zip(logs, residuals):
        sol = simulate_log(valve, lg, method=DIAG_METHOD)
        t = np.asarray(lg.t)
        v = np.asarray(sol.v)
        vmax = max(float(np.max(np.abs(v))), 1e-300)
        vs = np.where(v > 0.01 * vmax, 1, np.where(v < -0.01 * vmax, -1, 0))
        xb, _ = _bins(np.asarray(sol.x), 10)
        cb, _ = _bins(np.asarray(lg.i) if lg.i is not None else np.asarray(lg.u), 10)
        w = float(np.var(r)) * len(r)
        parts["time"].append(_r2_poly(r, t))
        parts["position"].append(_r2_groups(r, xb))
        parts["velocity sign"].append(_r2_groups(r, vs))
        parts["current level"].append(_r2_groups(r, cb))
        fpk, sh = _peak_share(r, lg.fs)
        parts["frequency"].append(sh)
        freqs.append(fpk)
        weights.append(w)
    wts = np.asarray(weights) / max(sum(weights), 1e-300)
    r2 = {k: float(np.dot(wts, v)) for k, v in parts.items()}
    strongest = max(r2, key=r2.get)
    f_main = freqs[int(np.argmax(weights))]
    texts = {"time": "a slow drift in time", "position": "the spool position",
             "velocity sign": "the direction of motion (rising vs falling)",
             "current level": "the current (command) level",
             "frequency": f"an oscillation at {f_main:.3g} Hz" if f_main else "one frequency"}
    return {"r2": r2, "peak_frequency_hz": f_main, "strongest": strongest,
            "strongest_text": f"{texts[strongest]}, R^2 = {r2[strongest]:.2f}"}


def _loop_metrics(log, y):

    t = np.asarray(log.t)
    u = _smooth_cmd(log)
    yy = lowpass(np.asarray(y, float), log.fs, 20.0) if log.fs > 80 else np.asarray(y, float)
    out = {}
    for k, fn in (("hysteresis_pct", metrics.hysteresis_pct), ("threshold_pct", metrics.threshold_pct)):
        try:
            out[k] = float(fn(t, u, yy, log.dither_period))
        except ValueError:
            out[k] = None
    rising, falling, _ = metrics.segments(u)
    sl = []
    for m in (rising, falling):
        if m.sum() > 10:
            sl.append(float(np.polyfit(u[m], yy[m], 1)[0]))
    out["slope_per_V"] = float(np.mean(sl)) if sl else None
    return out


class Comparison(eqx.Module):
    """The result of `compare`.

    `c["logs"]` reads a field as a dict would.

    **Arguments:**

    - `logs`: one json-able dict per log: fit %, NRMSE, offset, loop metrics
      measured vs model, whiteness tests, regimes, spectrum peak.
    - `residual_signature`: what the residual correlates with (`residual_signature`).
    - `output`, `output_unit`: the output's name ("q" or "p") and unit.
    - `arrays`: per log, a dict of arrays (t, u, y, y_model, e, the spectrum
      and correlations) for the figures; not written to JSON.
    """

    logs: tuple[dict, ...]
    residual_signature: dict
    output: str
    output_unit: str
    arrays: tuple[dict[str, np.ndarray], ...]

    def to_dict(self) -> dict:
        """The json-able part (`comparison.json`)."""
        return {"logs": list(self.logs), "residual_signature": self.residual_signature, "output": self.output,
                "output_unit": self.output_unit}

    def __getitem__(self, key):
        return self.to_dict()[key]


def compare(valve: Valve, logs: Log | Sequence[Log], *, offset: bool = True) -> Comparison:
    """Compare `valve` with measured logs (MATLAB `compare` and `resid`, and more).

    **Arguments:**

    - `valve`: the model (e.g. a fitted `FitResult.valve`).
    - `logs`: a `Log` or a list of them.
    - `offset`: remove the mean residual (a sensor offset) first.

    **Returns:** a `Comparison`: per log fit % = 100 (1 - NRMSE), the offset,
    hysteresis, threshold and slope measured vs model, the residual
    autocorrelation and command-residual cross-correlation with 99 % bounds
    +-2.576/sqrt(n) and whether they pass, the residual by regime, the
    spectrum peak, and what the residual correlates with.
    """
    logs = as_logs(logs)
    res_out, arrays, resids = [], [], []
    for lg in logs:
        check_output_moves(lg, "compare with")
        sol = simulate_log(valve, lg, method=DIAG_METHOD)
        y = np.asarray(lg.y, float)
        ym = np.asarray(sol.q)
        e = y - ym
        off = float(np.mean(e)) if offset else 0.0
        ym = ym + off
        e = e - off
        nr = metrics.nrmse(y, ym)
        lags, ac, bound = autocorrelation(e)
        xl, xc = _xcorr(np.asarray(lg.u) - np.mean(lg.u), e, N_LAGS)
        f, p = spectrum(e, lg.fs)
        fpk, share = _peak_share(e, lg.fs)
        regimes = {}
        span = metrics.span(y)
        for k, m in _regime_masks(lg, sol).items():
            if m.sum() == 0:
                continue
            regimes[k] = {"fraction": float(m.mean()), "rms": float(np.sqrt(np.mean(e[m] ** 2))),
                          "mean": float(np.mean(e[m])), "rms_pct_span": float(100 * np.sqrt(np.mean(e[m] ** 2)) / span)}
        meas, mod = _loop_metrics(lg, y), _loop_metrics(lg, ym)
        res_out.append({
            "log": lg.path, "n": lg.n, "fs_hz": lg.fs, "fit_pct": metrics.fit_pct(y, ym), "nrmse": nr, "offset": off,
            "rms_residual": float(np.sqrt(np.mean(e ** 2))), "span": span,
            "measured": meas, "model": mod,
            "autocorrelation": {"lags": lags.tolist(), "values": ac.tolist(), "bound99": bound,
                                "outside_fraction": float(np.mean(np.abs(ac[1:]) > bound)),
                                "white": bool(np.mean(np.abs(ac[1:]) > bound) <= 0.05)},
            "cross_correlation_u": {"lags": xl.tolist(), "values": xc.tolist(), "bound99": bound,
                                    "outside_fraction": float(np.mean(np.abs(xc) > bound)),
                                    "independent": bool(np.mean(np.abs(xc) > bound) <= 0.05)},
            "regimes": regimes,
            "spectrum_peak": {"frequency_hz": fpk, "share": share},
        })
        arrays.append({"t": np.asarray(lg.t), "u": np.asarray(lg.u), "y": y, "y_model": ym, "e": e,
                       "f": f, "psd": p, "lags": lags, "ac": ac, "xlags": xl, "xc": xc, "bound": bound})
        resids.append(e)

    sig = residual_signature(valve, resids, logs)
    return Comparison(logs=tuple(res_out), residual_signature=sig, output=valve.output.name,
                      output_unit=valve.output.unit, arrays=tuple(arrays))
