"""Measured ramp logs: reading, validation, preprocessing, segment detection.

A `Log` holds uniform samples of time t (s), command voltage u (V), coil
current i (A, optional) and one output y (flow `q` in L/min or pressure `p`
in bar), plus the CSV's `#` metadata lines and notes on what was done to it
(resampling). Readers validate everything and raise `LogError` naming the
file, the column and the first bad row (contract.md, "Measured log").

Preprocessing (thesis section 8.1 and Appendix): zero-phase Butterworth
low-pass (`lowpass`, 5th order, filtfilt), averaging over one dither period
(`dither_average`), detection of rising, falling and hold segments from the
command (`detect_segments`) and of the dither frequency (`detect_dither_hz`).

`log_drive` turns a log into the drive of a simulation: the measured current
(its fit to the command plus the zero-phase low-passed rest, see
`filter_current`) when the log has one, the voltage otherwise;
`simulate_log` simulates a valve over a log at `log.t`.
"""

from __future__ import annotations

import functools
import io
import os
from typing import NamedTuple

import equinox as eqx
import jax.numpy as jnp
import numpy as np

from .signals import AbstractSignal, grid_index, interp_linear, is_gridded

# Plausible physical ranges (edges of the contract's units). Values beyond
# them are almost always a unit mistake (mA for A, Pa for bar, ms for s).
RANGES = {
    "u": (-100.0, 100.0),  # V
    "i": (-20.0, 20.0),  # A (a proportional solenoid draws < 5 A)
    "q": (-1e4, 1e4),  # L/min
    "p": (-50.0, 2000.0),  # bar
}
UNIT_HINTS = {
    "u": "V (is it in mV?)",
    "i": "A (is it in mA? divide by 1000)",
    "q": "L/min (is it in mL/min or m^3/s?)",
    "p": "bar (is it in Pa or psi? 1 bar = 1e5 Pa = 14.5 psi)",
}
UNEVEN_REL_TOL = 0.01  # a time step further than 1 % from the median is uneven
THESIS_CUTOFF_HZ = 20.0  # thesis Appendix: butter(5, 20/(fs/2)) + filtfilt


class LogError(ValueError):
    """A log that cannot be used; the message names the file, the column and
    the first bad row (1-based data row, and the line of the file)."""


class Log(eqx.Module):
    """A validated, uniformly sampled ramp log (SI; output in its unit).

    t: time (s); u: command voltage (V); i: coil current (A) or None; y: the
    output; output: "q" (flow, L/min) or "p" (pressure, bar); path: where it
    came from; meta: the `#` metadata lines; notes: what was done to it;
    dither_hz: the dither frequency detected in the current or command (Hz),
    or None.
    """

    t: np.ndarray
    u: np.ndarray
    i: np.ndarray | None
    y: np.ndarray
    output: str = eqx.field(static=True, default="q")
    path: str = eqx.field(static=True, default="<array>")
    meta: tuple = eqx.field(static=True, default=())
    notes: tuple = eqx.field(static=True, default=())
    dither_hz: float | None = eqx.field(static=True, default=None)

    @property
    def n(self) -> int:
        return int(np.shape(self.t)[0])

    @property
    def fs(self) -> float:
        """Sampling rate (Hz)."""
        return float((self.n - 1) / (float(self.t[-1]) - float(self.t[0])))

    @property
    def duration(self) -> float:
        return float(self.t[-1]) - float(self.t[0])

    @property
    def name(self) -> str:
        return os.path.basename(self.path)

    @property
    def dither_period(self) -> float | None:
        return None if self.dither_hz is None else 1.0 / self.dither_hz

    def metadata(self) -> dict:
        """`# key: value` (or `key=value`) metadata lines as a dict of strings."""
        out = {}
        for line in self.meta:
            s = line.lstrip("#").strip()
            for sep in (":", "="):
                if sep in s:
                    k, v = s.split(sep, 1)
                    out[k.strip()] = v.strip()
                    break
        return out


# ---------------------------------------------------------------- reading


def _detect_delimiter(header: str) -> str:
    counts = {d: header.count(d) for d in (",", ";", "\t")}
    best = max(counts, key=counts.get)
    return best if counts[best] > 0 else ","


def _output_kind(colname: str) -> str:
    c = colname.strip().lower()
    if c in ("p", "pressure") or "press" in c or c.startswith("p_") or "bar" in c:
        return "p"
    return "q"


def read_log(path, *, time: str = "t", voltage: str = "u", current: str | None = None,
             output: str | None = None, output_kind: str | None = None,
             resample: bool = True) -> Log:
    """Read and validate a ramp-log CSV (contract.md).

    Delimiter `,` `;` or tab is detected; with `;` or tab a decimal comma is
    accepted; a UTF-8 BOM and CRLF are fine; `#` lines before the header are
    kept as metadata. Column names: `time`, `voltage`, `current` (default:
    `i` when present; a name given explicitly must exist) and `output`
    (default: `q`, else `p`). `output_kind` ("q" or "p") defaults to what the
    output's name suggests. Uneven sampling is resampled to the median step
    and reported in `Log.notes`.
    """
    path = os.fspath(path)
    if not os.path.exists(path):
        raise FileNotFoundError(f"{path}: no such log file")
    with open(path, "rb") as fh:
        raw = fh.read()
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        raise LogError(f"{path}: not a UTF-8 text file ({exc})") from None
    lines = text.replace("\r\n", "\n").replace("\r", "\n").split("\n")
    meta, k = [], 0
    while k < len(lines) and (lines[k].startswith("#") or not lines[k].strip()):
        if lines[k].startswith("#"):
            meta.append(lines[k].rstrip())
        k += 1
    if k >= len(lines):
        raise LogError(f"{path}: no header row (the file is empty or only has '#' lines)")
    header_line = k + 1
    delim = _detect_delimiter(lines[k])
    names = [c.strip().strip('"').strip() for c in lines[k].split(delim)]
    body = [(ln_no, ln) for ln_no, ln in enumerate(lines[k + 1:], start=header_line + 1) if ln.strip()]
    if not body:
        raise LogError(f"{path}: no data rows after the header (line {header_line})")
    rows = []
    for ln_no, ln in body:
        cells = [c.strip().strip('"').strip() for c in ln.split(delim)]
        rows.append((ln_no, cells))
    decimal_comma = delim in (";", "\t")

    def column(name, role):
        if name not in names:
            raise LogError(f"{path}: missing column {name!r} ({role}); the header (line {header_line}) has "
                           f"{names}; map another name with --{role} / {role}=...")
        j = names.index(name)
        vals = np.empty(len(rows))
        for r, (ln_no, cells) in enumerate(rows):
            cell = cells[j] if j < len(cells) else ""
            if decimal_comma:
                cell = cell.replace(",", ".")
            try:
                v = float(cell)
            except ValueError:
                what = "an empty cell" if cell == "" else f"non-numeric cell {cell!r}"
                raise LogError(f"{path}: column {name!r}, row {r + 1} (line {ln_no}): {what}") from None
            if not np.isfinite(v):
                raise LogError(f"{path}: column {name!r}, row {r + 1} (line {ln_no}): value {cell!r} is not finite")
            vals[r] = v
        return vals

    if output is None:
        output = "q" if "q" in names else "p" if "p" in names else None
        if output is None:
            raise LogError(f"{path}: missing output column: neither 'q' (flow) nor 'p' (pressure) in the header "
                           f"(line {header_line}) {names}; name it with --output COLUMN")
    cur_name = current if current is not None else ("i" if "i" in names else None)
    t = column(time, "time")
    u = column(voltage, "voltage")
    i = column(cur_name, "current") if cur_name is not None else None
    y = column(output, "output")
    kind = output_kind or _output_kind(output)
    line_of = [ln for ln, _ in rows]
    return _validated(path, t, u, i, y, kind, tuple(meta),
                      colnames=dict(t=time, u=voltage, i=cur_name, y=output), line_of=line_of,
                      resample=resample)


def log_from_arrays(t, u, y, i=None, output: str = "q", path: str = "<array>", meta=(),
                    resample: bool = True) -> Log:
    """A validated `Log` from arrays: t (s), u (V), y (output), i (A) or None."""
    def arr(x, name):
        a = np.asarray(x, dtype=float).reshape(-1)
        return a
    t, u, y = arr(t, "t"), arr(u, "u"), arr(y, "y")
    i = None if i is None else arr(i, "i")
    for name, a in (("u", u), ("y", y), ("i", i)):
        if a is not None and a.shape != t.shape:
            raise LogError(f"{path}: column {name!r} has {a.shape[0]} values but 't' has {t.shape[0]}")
    for name, a in (("t", t), ("u", u), ("i", i), ("y", y)):
        if a is not None and not np.all(np.isfinite(a)):
            r = int(np.flatnonzero(~np.isfinite(a))[0])
            raise LogError(f"{path}: column {name!r}, row {r + 1}: value {float(a[r])} is not finite")
    if output not in ("q", "p"):
        raise LogError(f"{path}: output must be 'q' (flow) or 'p' (pressure), not {output!r}")
    return _validated(path, t, u, i, y, output, tuple(meta), colnames=dict(t="t", u="u", i="i", y=output),
                      line_of=None, resample=resample)


def log_from_dataframe(df, *, time: str = "t", voltage: str = "u", current: str | None = None,
                       output: str | None = None, output_kind: str | None = None,
                       path: str = "<DataFrame>", resample: bool = True) -> Log:
    """A validated `Log` from a pandas DataFrame (same column rules as `read_log`)."""
    cols = [str(c) for c in df.columns]
    if output is None:
        output = "q" if "q" in cols else "p" if "p" in cols else None
        if output is None:
            raise LogError(f"{path}: missing output column: neither 'q' nor 'p' in {cols}")
    cur = current if current is not None else ("i" if "i" in cols else None)
    data = {}
    for role, name in (("time", time), ("voltage", voltage), ("current", cur), ("output", output)):
        if name is None:
            continue
        if name not in cols:
            raise LogError(f"{path}: missing column {name!r} ({role}); the DataFrame has {cols}")
        import pandas as pd

        raw = df[name]
        num = pd.to_numeric(raw, errors="coerce")
        bad = np.flatnonzero(num.isna().to_numpy() & ~raw.isna().to_numpy())
        if bad.size:
            r = int(bad[0])
            raise LogError(f"{path}: column {name!r}, row {r + 1}: non-numeric cell {raw.iloc[r]!r}")
        a = num.to_numpy(dtype=float)
        if not np.all(np.isfinite(a)):
            r = int(np.flatnonzero(~np.isfinite(a))[0])
            raise LogError(f"{path}: column {name!r}, row {r + 1}: value {float(a[r])} is not finite")
        data[role] = a
    kind = output_kind or _output_kind(output)
    return _validated(path, data["time"], data["voltage"], data.get("current"), data["output"], kind, (),
                      colnames=dict(t=time, u=voltage, i=cur, y=output), line_of=None, resample=resample)


def _where(r, line_of):
    return f"row {r + 1}" + (f" (line {line_of[r]})" if line_of is not None else "")


def _validated(path, t, u, i, y, kind, meta, *, colnames, line_of, resample) -> Log:
    """Check time, ranges and ramps; resample uneven sampling."""
    tn = colnames["t"]
    if t.shape[0] < 10:
        raise LogError(f"{path}: only {t.shape[0]} data rows; a ramp log needs many more")
    dt = np.diff(t)
    bad = np.flatnonzero(dt <= 0)
    if bad.size:
        r = int(bad[0]) + 1
        what = "duplicated" if dt[bad[0]] == 0 else "decreasing"
        raise LogError(f"{path}: column {tn!r}, {_where(r, line_of)}: {what} time "
                       f"({t[r - 1]!r} then {t[r]!r}); time must be strictly increasing")
    checks = [("u", u, colnames["u"]), ("i", i, colnames["i"]), (kind, y, colnames["y"])]
    for role, a, cname in checks:
        if a is None:
            continue
        lo, hi = RANGES[role]
        out = np.flatnonzero((a < lo) | (a > hi))
        if out.size:
            r = int(out[0])
            raise LogError(f"{path}: column {cname!r}, {_where(r, line_of)}: value {a[r]:g} is outside the "
                           f"physical range [{lo:g}, {hi:g}] {UNIT_HINTS[role]}")
    dur = t[-1] - t[0]
    if dur > 1e5:
        raise LogError(f"{path}: column {tn!r}: the log lasts {dur:g} s; is time in ms? (it must be in s)")
    notes = []
    med = float(np.median(dt))
    if np.max(np.abs(dt - med)) > UNEVEN_REL_TOL * med:
        if not resample:
            r = int(np.flatnonzero(np.abs(dt - med) > UNEVEN_REL_TOL * med)[0]) + 1
            raise LogError(f"{path}: column {tn!r}, {_where(r, line_of)}: uneven sampling (step {dt[r - 1]:g} s, "
                           f"median {med:g} s)")
        n = int(np.floor(dur / med + 1e-9)) + 1
        tu = t[0] + np.arange(n) * med
        notes.append(f"resampled from uneven sampling (steps {dt.min():.3g}..{dt.max():.3g} s, "
                     f"{t.shape[0]} samples) to a uniform {1 / med:.6g} Hz ({n} samples) by linear interpolation")
        u = np.interp(tu, t, u)
        y = np.interp(tu, t, y)
        i = None if i is None else np.interp(tu, t, i)
        t = tu
    else:
        t = t[0] + np.arange(t.shape[0]) * (dur / (t.shape[0] - 1))  # exactly uniform
    segs = detect_segments(t, u)
    if not has_full_ramp(segs, u):
        raise LogError(f"{path}: column {colnames['u']!r}: no complete ramp (the command must rise over at least "
                       f"half its range and fall back; found {describe_segments(segs)})")
    src = i if i is not None else u
    f_d = detect_dither_hz(t, src)
    if f_d is not None:
        notes.append(f"dither detected at {f_d:.4g} Hz in the {'current' if i is not None else 'command'}")
    return Log(t=t, u=u, i=i, y=y, output=kind, path=str(path), meta=tuple(meta), notes=tuple(notes),
               dither_hz=f_d)


def write_log(path, log: Log, fmt: str = "%.7g") -> None:
    """Write a log as the contract's CSV (metadata lines, then t,u[,i],q|p), atomically."""
    import tempfile

    path = os.fspath(path)
    cols = ["t", "u"] + (["i"] if log.i is not None else []) + [log.output]
    data = [np.asarray(log.t), np.asarray(log.u)] + ([np.asarray(log.i)] if log.i is not None else []) + \
        [np.asarray(log.y)]
    buf = io.StringIO()
    for m in log.meta:
        buf.write((m if m.startswith("#") else "# " + m) + "\n")
    buf.write(",".join(cols) + "\n")
    np.savetxt(buf, np.column_stack(data), fmt=fmt, delimiter=",")
    d = os.path.dirname(os.path.abspath(path))
    os.makedirs(d, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=d, prefix=".tmp-", suffix=".csv")
    try:
        with os.fdopen(fd, "w", encoding="utf-8", newline="\n") as fh:
            fh.write(buf.getvalue())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


# ---------------------------------------------------------- preprocessing


@functools.lru_cache(maxsize=64)
def _butter_sos(order: int, wn: float):
    """Butterworth low-pass sections (designed once per order and cutoff: ~2 ms each)."""
    from scipy.signal import butter

    return butter(order, wn, output="sos")


def lowpass(y, fs: float, cutoff_hz: float, order: int = 5, long_pad: str | None = None):
    """Zero-phase Butterworth low-pass (filtfilt, second-order sections), as in
    the thesis (`butter(5, fc/(fs/2))`, `filtfilt`). Returns y unchanged when
    the cutoff is at or above Nyquist. long_pad "even" or "odd": pad the ends
    by three periods of the cutoff (at most the series' length) with that
    reflection instead of scipy's few samples (odd). Odd reflection pins the
    ends to the first and last raw samples (measured: end errors of 1.7x the
    noise std at 1 Hz): "even" for noise; "odd" keeps a sinusoid (dither)."""
    from scipy.signal import sosfiltfilt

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
    from .metrics import period_average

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

    Why (measured on synthetic thesis-exp logs, true current = command / R
    logged with 2e-5 A noise, scaled cost at the true Fc, Fs over the data's
    noise floor): a 6 s log 78.7 with the 20 Hz low-pass of the whole current
    (it rounds the ramp corners over ~50 ms), 1.12 with the reference and its
    rest at 20 Hz, 0.99 with the rest at 5, 2 or 1 Hz; a 30 s log 852 at 20 Hz
    either way, 1020 with the rest at 5 Hz, 1.02 at 2 Hz and 1.01 without any
    rest: on its slow ramps and long holds even 5 Hz of filtered noise in the
    force shifts the stuck spool (the LuGre model creeps under small vibrating
    forces) and the staircase after it."""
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
    from .signals import CurrentDrive, VoltageDrive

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


class LogSignal(AbstractSignal):
    """Samples of a log, linearly interpolated; like `Sampled` but with a
    static end time, so that it can be traced (vmap/jit over drives)."""

    ts: jnp.ndarray
    ys: jnp.ndarray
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


class Spline(AbstractSignal):
    """A C2 cubic spline through samples (knots ts in s, static count);
    `coef` (4, n-1) are the per-interval polynomial coefficients in
    (t - ts[k]), highest power first (scipy's CubicSpline, not-a-knot)."""

    ts: jnp.ndarray
    coef: jnp.ndarray
    t_end: float = eqx.field(static=True, default=0.0)
    gridded: bool = eqx.field(static=True, default=False)

    @classmethod
    def through(cls, ts, ys):
        from scipy.interpolate import CubicSpline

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


def log_method(log: Log):
    """Adaptive Tsit5 for smooth drives; fixed-step RK4 (dt <= 1/(20 f_d)) when
    the log has dither, where adaptive steps gain nothing (solve.py)."""
    from .solve import Adaptive, FixedStep

    if log.dither_hz is None:
        return Adaptive()
    h = 1.0 / log.fs
    n_sub = max(1, int(np.ceil(h / min(1e-4, 1.0 / (40.0 * log.dither_hz)))))
    return FixedStep(dt=h / n_sub)


FIT_DT_MAX_S = 5e-4  # largest RK4 step (s) of the fit's model without dither


def fit_method(log: Log, dt_max_s: float = FIT_DT_MAX_S):
    """Fixed-step RK4 for fitting: dt = the sample step divided evenly, <= dt_max_s
    (and <= 1/(40 f_d) with dither). Forward-mode Jacobians through the
    adaptive solver are wrong where the spool sticks at rest (up to 1e7 times
    the finite difference on the final hold), while RK4's are exact for its
    discrete scheme. Step measured on synthetic thesis-exp logs (6, 15, 30 s
    at 1 kHz, command-referenced drive): the cost at the true parameters over
    the data's noise floor is the same to three digits at 5e-4 s and 2.5e-4 s
    (0.984-1.013), 1.01-1.21 at 1e-3 s."""
    from .solve import FixedStep

    h = 1.0 / log.fs
    dt = dt_max_s if log.dither_hz is None else min(dt_max_s, 1.0 / (40.0 * log.dither_hz))
    return FixedStep(dt=h / max(1, int(np.ceil(h / dt - 1e-9))))


def simulate_log(valve, log: Log, *, drive=None, current_cutoff_hz="auto", **simulate_kw):
    """Simulate `valve` driven as in `log` (see `log_drive`), sampled at log.t."""
    from .solve import simulate

    drive = log_drive(log, cutoff_hz=current_cutoff_hz) if drive is None else drive
    simulate_kw.setdefault("method", log_method(log))
    return simulate(valve, drive, ts=np.asarray(log.t), **simulate_kw)


# -------------------------------------------------------------- synthetic


def synthetic_log(valve, cmd, *, fs: float = 1000.0, current: bool = True, noise_i_A: float = 1e-4,
                  noise_y: float = 0.03, offset_y: float = 0.0, dither=None, seed: int = 0,
                  path: str = "<synthetic>", meta=(), method=None) -> Log:
    """A ramp log simulated from known parameters, with measurement noise.

    current=True: a current-controlled amplifier, the coil current follows
    (cmd(t) + dither(t)) / R exactly and is logged with Gaussian noise of std
    `noise_i_A` (A); current=False: a voltage amplifier (coil equation), no
    current column. The output gets Gaussian noise of std `noise_y` (its unit)
    and a sensor offset `offset_y`. `dither` is a `SineDither` or None. Put a
    `sensor_lag` effect on `valve` to model a filtering sensor.
    """
    from .signals import CurrentDrive, Sampled, VoltageDrive
    from .solve import FixedStep, output_times, simulate

    ts = output_times(cmd.t1, fs)
    if current:
        # a fine grid keeps the prescribed current (ramp + dither) exact to < 1e-6 A
        tf = output_times(cmd.t1, max(20.0 * fs, 20_000.0 if dither is not None else fs))
        uf = np.asarray(jax_map(cmd, tf))
        if dither is not None:
            uf = uf + np.asarray(jax_map(dither, tf))
        drive = CurrentDrive(Sampled(tf, uf / float(valve.R)), cmd)
    else:
        drive = VoltageDrive(cmd, dither)
    if method is None:
        method = FixedStep(dt=min(1e-4, 1.0 / (40.0 * float(dither.frequency_hz)))) if dither is not None else "auto"
    sol = simulate(valve, drive, ts=ts, method=method)
    rng = np.random.default_rng(seed)
    y = np.asarray(sol.q) + offset_y + rng.normal(0.0, noise_y, ts.shape)
    # current mode: the logged u is the command; voltage mode: the voltage applied (with its dither)
    u = np.asarray(sol.u_cmd) if current else np.asarray(sol.u)
    i = np.asarray(sol.i) + rng.normal(0.0, noise_i_A, ts.shape) if current else None
    return log_from_arrays(ts, u, y, i=i, output=valve.output.name, path=path, meta=meta)


def jax_map(sig, ts):
    """Evaluate a signal at many times (vmap)."""
    import jax
    import jax.numpy as jnp

    return jax.vmap(sig)(jnp.asarray(ts))


def shipped_log(name: str = "ramp_valve_A.csv") -> Log:
    """A synthetic log shipped in valvejax/data/ (see its README.md)."""
    path = os.path.join(os.path.dirname(os.path.abspath(__file__)), "data", name)
    return read_log(path)
