"""Measured ramp logs: the `Log` container, parsing and validation.

A `Log` holds uniform samples of time t (s), command voltage u (V), coil
current i (A, optional) and one output y (flow `q` in L/min or pressure `p`
in bar), plus the CSV's `#` metadata lines and notes on what was done to it
(resampling). Parsers validate everything and raise `LogError` naming the
file, the column and the first bad row (contract.md, "Measured log").
Reading files is `io.read_log`; preprocessing is `preprocess.py`.
"""


import os

import equinox as eqx
from equinox import AbstractVar
import numpy as np
from jaxtyping import ArrayLike, Float

from .._results import LogError
from .filters import describe_segments, detect_dither_hz, detect_segments, has_full_ramp, noise_std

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
MAX_STEP_S = 0.05
"""The largest median sampling step (s) of a valve log (20 Hz): slower sampling cannot show a slip, and a
larger step is almost always time in ms or us."""
MAX_DURATION_S = 3600.0
"""The longest log (s) accepted: a longer one is almost always time in ms."""
GAP_FACTOR = 3.0
"""A time step longer than this many median steps is a gap (reported; interpolated up to `MAX_GAP_S`)."""
MAX_GAP_S = 0.1
"""The longest gap (s) bridged by linear interpolation; a longer one is an error naming its rows (split the
log there: an interpolated straight line over a longer gap would hide slips)."""
MIN_SPAN_NOISE = 10.0
"""`output_moves`: the output must span more than this many noise stds (pure noise spans about 5)."""
THESIS_CUTOFF_HZ = 20.0  # thesis Appendix: butter(5, 20/(fs/2)) + filtfilt


class AbstractRecord(eqx.Module):
    """A validated, uniformly sampled record read from a file (`Log`, `ClosedLoopLog`).

    **Arguments:** the fields of the subclass; every one has `t` (s) and `path`.
    """

    t: AbstractVar[Float[np.ndarray, " n"]]
    path: AbstractVar[str]

    @property
    def n(self) -> int:
        """Number of samples."""
        return int(np.shape(self.t)[0])

    @property
    def duration(self) -> float:
        """Duration (s)."""
        return float(self.t[-1]) - float(self.t[0])

    @property
    def name(self) -> str:
        """The file name of `path`."""
        return os.path.basename(self.path)


class Log(AbstractRecord):
    """A validated, uniformly sampled ramp log (SI; output in its unit). Build
    one with `read_log`, `log_from_arrays` or `log_from_dataframe`.

    **Arguments:**

    - `t`: time (s), uniform and increasing.
    - `u`: command voltage (V) at `t`.
    - `i`: coil current (A) at `t`, or None.
    - `y`: the output at `t` (L/min or bar).
    - `output`: "q" (flow, L/min) or "p" (pressure, bar).
    - `path`: where it came from (named in messages).
    - `meta`: the CSV's `#` metadata lines.
    - `notes`: what was done to it (e.g. resampling).
    - `dither_hz`: the dither frequency detected in the current or command (Hz), or None.
    """

    t: Float[np.ndarray, " n"]
    u: Float[np.ndarray, " n"]
    i: Float[np.ndarray, " n"] | None
    y: Float[np.ndarray, " n"]
    output: str = eqx.field(static=True, default="q")
    path: str = eqx.field(static=True, default="<array>")
    meta: tuple[str, ...] = eqx.field(static=True, default=())
    notes: tuple[str, ...] = eqx.field(static=True, default=())
    dither_hz: float | None = eqx.field(static=True, default=None)


    @property
    def fs(self) -> float:
        """Sampling rate (Hz)."""
        return float((self.n - 1) / (float(self.t[-1]) - float(self.t[0])))


    @property
    def dither_period(self) -> float | None:
        """The dither period (s), or None."""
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


def _detect_delimiter(header: str) -> str:
    counts = {d: header.count(d) for d in (",", ";", "\t")}
    best = max(counts, key=counts.get)
    return best if counts[best] > 0 else ","


def _output_kind(colname: str) -> str:
    c = colname.strip().lower()
    if c in ("p", "pressure") or "press" in c or c.startswith("p_") or "bar" in c:
        return "p"
    return "q"


class ClosedLoopLog(AbstractRecord):
    """A validated closed-loop record (contract.md, "Closed-loop records"):
    uniform samples of time, reference position, measured position and
    control voltage, optionally a pulse voltage added to the controller's
    output. Build one with `read_log` (a CSV with a `q_ref` column) or
    `closed_loop_log_from_arrays`.

    **Arguments:**

    - `t`: time (s), uniform and increasing.
    - `q_ref`: the reference position (m).
    - `q`: the measured position (m).
    - `u`: the control voltage (V).
    - `pulse`: the voltage added before saturation (V), or None.
    - `path`, `meta`, `notes`: as for `Log`.
    """

    t: Float[np.ndarray, " n"]
    q_ref: Float[np.ndarray, " n"]
    q: Float[np.ndarray, " n"]
    u: Float[np.ndarray, " n"]
    pulse: Float[np.ndarray, " n"] | None
    path: str = eqx.field(static=True, default="<array>")
    meta: tuple[str, ...] = eqx.field(static=True, default=())
    notes: tuple[str, ...] = eqx.field(static=True, default=())


    @property
    def dt(self) -> float:
        """The sample step (s)."""
        return float((float(self.t[-1]) - float(self.t[0])) / (self.n - 1))


    def segment(self, start_s: float, stop_s: float) -> "ClosedLoopLog":
        """The samples with start_s <= t - t[0] < stop_s (s from the record's start), e.g. for a hold-out."""
        k = (self.t - self.t[0] >= start_s) & (self.t - self.t[0] < stop_s)
        return ClosedLoopLog(t=self.t[k], q_ref=self.q_ref[k], q=self.q[k], u=self.u[k],
                             pulse=None if self.pulse is None else self.pulse[k], path=self.path, meta=self.meta,
                             notes=self.notes + (f"samples {start_s:g}-{stop_s:g} s",))


CLOSED_LOOP_RANGES = {"q_ref": (-100.0, 100.0), "q": (-100.0, 100.0), "u": (-1000.0, 1000.0),
                      "pulse_V": (-1000.0, 1000.0)}
"""Plausible ranges of a closed-loop record's columns (m, m, V, V): beyond them a unit is wrong (mm for m)."""


def closed_loop_log_from_arrays(t: Float[ArrayLike, " n"], q_ref: Float[ArrayLike, " n"], q: Float[ArrayLike, " n"],
                                u: Float[ArrayLike, " n"], pulse: Float[ArrayLike, " n"] | None = None, *,
                                path: str = "<array>") -> ClosedLoopLog:
    """A validated `ClosedLoopLog` from arrays, with the checks of a file.

    **Arguments:**

    - `t`: time (s), uniform; `q_ref`, `q`: reference and measured position (m); `u`: control voltage (V).
    - `pulse`: the voltage added to the controller's output (V), or None.
    - `path`: the name used in messages.

    **Returns:** the `ClosedLoopLog`. **Raises:** `LogError` naming the array and row.
    """
    arrs = {k: None if a is None else np.asarray(a, dtype=float).ravel()
            for k, a in (("t", t), ("q_ref", q_ref), ("q", q), ("u", u), ("pulse_V", pulse))}
    n = arrs["t"].shape[0]
    for k, a in arrs.items():
        if a is None:
            continue
        if a.shape[0] != n:
            raise LogError(f"{path}: {k!r} has {a.shape[0]} samples, t has {n}")
        bad = np.flatnonzero(~np.isfinite(a))
        if bad.size:
            raise LogError(f"{path}: column {k!r}, row {int(bad[0]) + 1}: value {a[bad[0]]!r} is not finite")
    return _closed_loop_validated(path, arrs, (), line_of=None)


def _closed_loop_validated(path, arrs, meta, *, line_of) -> ClosedLoopLog:
    t = arrs["t"]
    if t.shape[0] < 10:
        raise LogError(f"{path}: only {t.shape[0]} data rows; a closed-loop record needs many more")
    dt = np.diff(t)
    bad = np.flatnonzero(dt <= 0)
    if bad.size:
        r = int(bad[0]) + 1
        raise LogError(f"{path}: column 't', {_where(r, line_of)}: time not increasing ({t[r - 1]!r} then {t[r]!r})")
    med = float(np.median(dt))
    uneven = np.flatnonzero(np.abs(dt - med) > UNEVEN_REL_TOL * med)
    if uneven.size:  # the controller runs at each sample: a record is never resampled
        r = int(uneven[0]) + 1
        raise LogError(f"{path}: column 't', {_where(r, line_of)}: uneven sampling (step {dt[r - 1]:g} s, median "
                       f"{med:g} s); the controller runs at every sample of a closed-loop record, so it must be "
                       "uniform")
    for k, a in arrs.items():
        if a is None or k == "t":
            continue
        lo, hi = CLOSED_LOOP_RANGES[k]
        out = np.flatnonzero((a < lo) | (a > hi))
        if out.size:
            r = int(out[0])
            raise LogError(f"{path}: column {k!r}, {_where(r, line_of)}: value {a[r]:g} is outside [{lo:g}, {hi:g}] "
                           f"({'V' if k in ('u', 'pulse_V') else 'm: is it in mm?'})")
    tu = t[0] + np.arange(t.shape[0]) * ((t[-1] - t[0]) / (t.shape[0] - 1))
    return ClosedLoopLog(t=tu, q_ref=arrs["q_ref"], q=arrs["q"], u=arrs["u"], pulse=arrs["pulse_V"], path=str(path),
                         meta=tuple(meta))


def parse_log_text(raw: bytes, path: str = "<text>", *, time: str = "t", voltage: str = "u",
                   current: str | None = None, output: str | None = None, output_kind: str | None = None,
                   resample: bool = True) -> Log | ClosedLoopLog:
    """Parse and validate the bytes of a ramp-log CSV (contract.md); `path`
    names it in messages (`io.read_log` reads the file).

    Delimiter `,` `;` or tab is detected; with `;` or tab a decimal comma is
    accepted; a UTF-8 BOM and CRLF are fine; `#` lines before the header are
    kept as metadata. A header with a `q_ref` column makes it a closed-loop
    record (`ClosedLoopLog`: `t,q_ref,q,u[,pulse_V]`, never resampled).
    Otherwise column names: `time`, `voltage`, `current` (default:
    `i` when present; a name given explicitly must exist) and `output`
    (default: `q`, else `p`). `output_kind` ("q" or "p") defaults to what the
    output's name suggests. Uneven sampling is resampled to the median step
    and reported in `Log.notes`.
    """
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
        cells_j = [cells[j] if j < len(cells) else "" for _, cells in rows]
        if decimal_comma:
            cells_j = [c.replace(",", ".") for c in cells_j]
        try:  # every cell read by `float`, at C speed; any failure: the row-by-row pass below names it
            vals = np.fromiter(map(float, cells_j), dtype=float, count=len(cells_j))
            if np.all(np.isfinite(vals)):
                return vals
        except ValueError:
            pass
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

    if "q_ref" in names:  # a closed-loop record: t, q_ref, q, u[, pulse_V]
        arrs = {"t": column(time, "time"), "q_ref": column("q_ref", "q_ref"), "q": column("q", "output"),
                "u": column(voltage, "voltage"), "pulse_V": column("pulse_V", "pulse") if "pulse_V" in names else None}
        return _closed_loop_validated(path, arrs, tuple(meta), line_of=[ln for ln, _ in rows])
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


def log_from_arrays(t: Float[ArrayLike, " n"], u: Float[ArrayLike, " n"], y: Float[ArrayLike, " n"],
                    i: Float[ArrayLike, " n"] | None = None, output: str = "q", path: str = "<array>",
                    meta: tuple[str, ...] | list[str] = (), resample: bool = True) -> Log:
    """A validated `Log` from arrays (same checks as `read_log`).

    **Arguments:**

    - `t`: time (s), strictly increasing.
    - `u`: command voltage (V).
    - `y`: the output (L/min for "q", bar for "p").
    - `i`: coil current (A), or None (default).
    - `output`: "q" (flow, default) or "p" (pressure).
    - `path`: the name used in messages (default "<array>").
    - `meta`: `#` metadata lines (default none).
    - `resample`: resample uneven sampling onto a uniform grid (default True), else a `LogError`.

    **Returns:** the validated `Log`.
    """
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


def log_from_dataframe(df: "pandas.DataFrame", *, time: str = "t", voltage: str = "u",  # noqa: F821
                       current: str | None = None, output: str | None = None, output_kind: str | None = None,
                       path: str = "<DataFrame>", resample: bool = True) -> Log:
    """A validated `Log` from a pandas DataFrame (same column rules as `read_log`).

    **Arguments:**

    - `df`: the DataFrame, one column per series.
    - `time`, `voltage`: the time (s) and command voltage (V) columns (default "t", "u").
    - `current`: the current column (A); default "i" when present, else none.
    - `output`: the output column; default "q", else "p".
    - `output_kind`: "q" (L/min) or "p" (bar); default from the output column's name.
    - `path`: the name used in messages (default "<DataFrame>").
    - `resample`: resample uneven sampling onto a uniform grid (default True).

    **Returns:** the validated `Log`.
    """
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
    med = float(np.median(dt))
    if med > MAX_STEP_S or dur > MAX_DURATION_S:
        scale = "ms" if med < 50.0 else "us"
        raise LogError(f"{path}: column {tn!r}: a median sampling step of {med:g} s ({1 / med:.3g} Hz) over "
                       f"{dur:g} s is implausible for a valve log (step at most {MAX_STEP_S:g} s, duration at "
                       f"most {MAX_DURATION_S:g} s); is time in {scale}? It must be in s")
    notes = []
    gaps = np.flatnonzero(dt > GAP_FACTOR * med)
    if gaps.size:
        g = int(gaps[np.argmax(dt[gaps])])
        if dt[g] > MAX_GAP_S:
            raise LogError(f"{path}: column {tn!r}, {_where(g + 1, line_of)}: a gap of {dt[g]:.4g} s in the time "
                           f"(from t = {t[g]:.6g} s to {t[g + 1]:.6g} s; median step {med:.3g} s); gaps longer "
                           f"than {MAX_GAP_S:g} s are not interpolated: split the log there")
        if resample:
            notes.append(f"{gaps.size} gap(s) in the time (longer than {GAP_FACTOR:g} median steps), the longest "
                         f"{dt[g]:.3g} s at t = {t[g]:.6g} s, bridged by linear interpolation")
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


def output_moves(log: Log) -> tuple[bool, float, float]:
    """Whether the log's output moves: its span (0.5-99.5 percentiles) is more
    than `MIN_SPAN_NOISE` noise stds (`filters.noise_std`). An output that does
    not move (a stuck spool: the command never overcomes the friction, or a
    dead sensor) determines no friction parameter.

    **Arguments:**

    - `log`: the log.

    **Returns:** (moves, span, noise std), both in the output's unit.
    """
    y = np.asarray(log.y, dtype=float)
    rng = float(np.percentile(y, 99.5) - np.percentile(y, 0.5))
    sig = float(noise_std(log.t, log.u, y, log.dither_hz))
    tiny = 1e-12 * max(1.0, float(np.max(np.abs(y))))
    return bool(rng > max(MIN_SPAN_NOISE * sig, tiny)), rng, sig


def check_output_moves(log: Log, what: str = "identify") -> None:
    """Raise a `LogError` naming the file and the output column when the
    output does not move (`output_moves`): there is nothing to `what`."""
    moves, rng, sig = output_moves(log)
    if not moves:
        raise LogError(f"{log.path}: column {log.output!r}: the output does not move (span {rng:.3g} against a "
                       f"noise std of {sig:.3g}, {MIN_SPAN_NOISE:g} x needed): nothing to {what}. Does the command "
                       "cross the friction (the spool never moved)? Is the output column the right one?")


def as_logs(logs) -> list[Log]:
    """A `Log` or a non-empty sequence of `Log`s, as a list."""
    if isinstance(logs, Log):
        return [logs]
    logs = list(logs)
    if not logs or not all(isinstance(lg, Log) for lg in logs):
        raise TypeError("logs must be a Log or a non-empty list of Logs")
    return logs
