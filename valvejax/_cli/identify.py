"""`valvejax identify LOG...`: friction identification from ramp logs.

One result per log (`<log>.valve.json` in --out: the contract's valve file
plus standard errors and fit statistics, readable by `load_valve`) and
`summary.csv`; with --joint, one result (`joint.valve.json`) for all logs of
one valve. A bad log is reported and skipped, the others finish (exit 1).
Results are written atomically; a re-run skips logs already done unless
--redo.
"""

import argparse
import contextlib
import csv
import dataclasses
import hashlib
import json
import os
import sys

import numpy as np
from tqdm import tqdm

from .. import __version__
from .._data.log import ClosedLoopLog
from .._fit.batch import fit_many
from .._fit.closed_loop import default_names, fit_closed_loop
from .._fit.fit import fit
from .._fit.lm import progress_to
from .._fit.problem import bucket_length
from .._fit.starts import DEFAULT_RANGE, GlobalRange
from .._model.axis import Axis
from .._model.effects import make_effect
from .._model.params import LUGRE, param_names, thesis
from .._data.io import read_log, shipped_log
from .._results import LogError, UsageError
from .._data.io import load_valve, save_valve
from ..plots.identify import plot_fit
from .common import add_out, add_valve, check_number, write_csv_atomic
from .fleet import Cluster, add_cluster_options, wants_cluster


RANGE_NAMES = ("Fc", "Fs_over_Fc", "vs", "sigma0")
"""The ranges of `GlobalRange` that --search-range sets."""


def add_parser(sub):
    p = sub.add_parser("identify", help="identify friction parameters from ramp logs",
                       description="Output-error fit of friction (and other) parameters to measured ramp logs "
                       "(CSV per contract.md). Writes <log>.valve.json per log and summary.csv into --out.")
    p.add_argument("logs", nargs="+", metavar="LOG", help="ramp log CSV files")
    add_valve(p)
    p.add_argument("--fit", default=None,
                   help="comma-separated parameters to fit (flat names, effect ones as effect.param); "
                   f"default {','.join(LUGRE)}; for a closed-loop valve file (preset emps): M, Fv, offset and "
                   "the friction's")
    p.add_argument("--effects", default="",
                   help="comma-separated library effects to add at their null value; their parameters are fitted too")
    p.add_argument("--joint", action="store_true", help="fit all logs jointly (one valve, per-log offsets)")
    p.add_argument("--no-offsets", action="store_true", help="no per-log output offset")
    p.add_argument("--multistart", type=int, default=None, help="extra seeded starts (default: only if needed)")
    p.add_argument("--max-iter", type=int, default=60, help="Levenberg-Marquardt iterations per start")
    p.add_argument("--search", choices=("global", "local"), default="global",
                   help="global (default): add the starts of a grid over vs x sigma0 (the global phase, "
                   "`GlobalRange`); local: the start around the loop geometry only, with a second opinion and "
                   "restarts")
    p.add_argument("--search-range", default="", metavar="NAME=LO:HI,...",
                   help="the global phase's range, any of Fc (N), Fs_over_Fc, vs (m/s), sigma0 (N/m); default "
                   f"{_range_text(DEFAULT_RANGE)}")
    p.add_argument("--time", default="t", help="time column (s)")
    p.add_argument("--voltage", default="u", help="command voltage column (V)")
    p.add_argument("--current", default=None, help="current column (A); default 'i' when present")
    p.add_argument("--output", default=None, help="output column; default 'q', else 'p'")
    p.add_argument("--redo", action="store_true", help="refit logs whose result already exists")
    p.add_argument("--chunk", type=int, default=None, metavar="N",
                   help=f"the most logs fitted as one batch (one work unit on a cluster; default {BATCH_CHUNK})")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    add_out(p)
    add_cluster_options(p)
    p.set_defaults(run=run)
    return p


SUMMARY_PARAMS_MAX = 12
LONG_LOG_SAMPLES = 100_000
"""Logs of at least this many samples show a bar of LM iterations while they are fitted (their programs
carry a host callback, so they stay out of the persistent compilation cache; the shorter ones' do not)."""
BATCH_CHUNK = 16
"""The most logs in one work unit by default (`--chunk`; one `batch.fit_many` call, logs of one padded length,
`bucket_length`, and one rate). The logs of a padded length are split into equal chunks of at most this many;
the chunks depend on the logs and `--chunk` only, never on how many workers run them, so a cluster's results
equal the serial run's (a vmapped batch's rounding depends on its members)."""


def _valve_for(args):
    valve = load_valve(args.valve)
    for name in [e.strip() for e in args.effects.split(",") if e.strip()]:
        valve = valve.with_effect(make_effect(name))
    return valve


def _names(args, valve):
    if args.fit is None:
        return list(default_names(valve)) if isinstance(valve, Axis) else list(LUGRE)
    names = [n.strip() for n in args.fit.split(",") if n.strip()]
    for e in [e.strip() for e in args.effects.split(",") if e.strip()]:
        names += [n for n in param_names(valve) if n.startswith(e + ".") and n not in names]
    return names


def result_path(out, log_path):
    """The result file of a log when no other log claims its name: `<log>.valve.json` (see `_Results`)."""
    return os.path.join(out, os.path.basename(log_path) + ".valve.json")


def save_result(path, res, preset="thesis", job=None, logs=()):
    ident = res.to_dict()
    if job is not None:
        ident["job"] = job
    if logs:  # what was done to the log(s) on reading (resampling, gaps bridged)
        ident["preprocessing"] = list(logs[0].notes) if len(logs) == 1 else {lg.path: list(lg.notes) for lg in logs}
    save_valve(res.valve, path, preset=preset, extra={"identification": ident})


def _sha256_file(path):
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _settings(args):
    """What, besides the log's content, decides a fit's result (a re-run skips a log only when all are equal)."""
    valve = "thesis preset" if args.valve is None else _sha256_file(args.valve)
    d = {"valve": valve, "fit": args.fit if args.fit is not None else ",".join(LUGRE), "effects": args.effects, "joint": bool(args.joint),
         "offsets": not args.no_offsets, "multistart": args.multistart, "max_iter": args.max_iter,
         "search": getattr(args, "search", "global"), "search_range": getattr(args, "search_range", ""),
         "columns": [args.time, args.voltage, args.current, args.output], "valvejax": __version__}
    return hashlib.sha256(json.dumps(d, sort_keys=True).encode()).hexdigest()


class _Results:
    """The identity of each log's result in --out: the log's absolute path,
    its content's SHA-256 and the fit settings' (`job`, stored in the result
    file). A log's result is `<log>.valve.json` unless that name belongs to
    another path (two `log.csv` in different folders), then
    `<log>.<8 hex of its path>.valve.json`. A re-run skips a log only when its
    result holds the very same job.

    summary.csv accumulates: one row per result file ever written into --out,
    keyed by the `result` column, the latest fit winning; columns of earlier
    calls (other --fit names) are kept. It is rewritten atomically after every log."""

    def __init__(self, out, header):
        self.out = out
        self.path = os.path.join(out, "summary.csv")
        self.rows, self.fields = {}, list(header)
        self.claimed = {}
        if os.path.exists(self.path):
            with open(self.path, newline="", encoding="utf-8") as fh:
                rd = csv.DictReader(fh)
                self.fields += [f for f in (rd.fieldnames or []) if f not in self.fields]
                for r in rd:
                    key = r.get("result") or os.path.basename(r.get("log", "")) + ".valve.json"
                    self.rows[key] = r

    def name_for(self, log_path):
        ap = os.path.abspath(log_path)
        base = os.path.basename(log_path)
        tag = hashlib.sha256(ap.encode()).hexdigest()[:8]
        for name in (base + ".valve.json", f"{base}.{tag}.valve.json"):
            if self.claimed.get(name, ap) != ap:
                continue
            owner = self.job_in(name).get("log")
            if owner not in (None, ap):
                continue
            self.claimed[name] = ap
            return name
        raise UsageError(f"{log_path}: two logs in this call have the same path")

    def job_in(self, name):
        return _job_in(self.out, name)

    def put(self, name, row):
        self.rows[name] = dict(zip(self.fields, row[:1] + [name] + row[1:]))
        write_csv_atomic(self.path, self.fields, ([r.get(f, "") for f in self.fields] for r in self.rows.values()))

    def reserve(self, name, path):
        """Keep the log's place in the call's order (a new row is `pending` until its fit is written)."""
        if name not in self.rows:
            self.rows[name] = {"log": path, "result": name, "status": "pending", "status_reason": "not fitted yet"}

    def has_row(self, name):
        """Whether the summary already holds a finished row for `name` (not a `pending` one: a run killed
        between writing a result file and its summary row left that)."""
        return self.rows.get(name, {}).get("status") not in (None, "", "pending")


def _job_in(out, name):
    """The job stored in the result file `name` in `out` ({} when there is none)."""
    try:
        with open(os.path.join(out, name), encoding="utf-8") as fh:
            return json.load(fh).get("identification", {}).get("job", {}) or {}
    except (OSError, ValueError, AttributeError):
        return {}


def _row(log_path, names, res=None, err=None):
    row = [log_path]
    if res is None:
        return row + ["failed", err] + [""] * (2 * len(names) + 6) + ["False"]
    row += [res.status, res.status_reason]
    for n in names:
        row += [f"{res.values[n]:.6g}", f"{res.stderr[n]:.3g}"]
    row += [f"{np.mean(res.fit_pct):.3f}", f"{np.mean(res.hysteresis_measured):.3f}",
            f"{np.mean(res.hysteresis_model):.3f}", f"{res.sigma:.4g}", f"{res.noise_ratio:.3g}", str(res.n_iter),
            str(res.converged)]
    return row


def _header(names):
    h = ["log", "result", "status", "status_reason"]
    for n in names:
        h += [n, f"{n}_stderr"]
    return h + ["fit_pct", "hysteresis_measured_pct", "hysteresis_model_pct", "sigma", "noise_ratio", "n_iter",
                "converged"]


def _why(path, exc):
    """The message of `exc` without its leading path (the line starts with the path already)."""
    msg = str(exc)
    return msg[len(path) + 2:] if msg.startswith(f"{path}: ") else msg


def _read(args, path):
    return read_log(path, time=args.time, voltage=args.voltage, current=args.current, output=args.output)


def _range_text(g: GlobalRange) -> str:
    return ",".join(f"{n}={getattr(g, n)[0]:g}:{getattr(g, n)[1]:g}" for n in RANGE_NAMES)


def search_of(args) -> GlobalRange | None:
    """The global phase's `GlobalRange` from --search and --search-range (None for --search local)."""
    if getattr(args, "search", "global") == "local":
        return None
    spec = getattr(args, "search_range", "") or ""
    kw = {}
    for item in filter(None, (x.strip() for x in spec.split(","))):
        name, _, val = item.partition("=")
        lo, _, hi = val.partition(":")
        if name.strip() not in RANGE_NAMES:
            raise UsageError(f"--search-range: unknown name {name.strip()!r} (one of {', '.join(RANGE_NAMES)})")
        try:
            a, b = float(lo), float(hi)
        except ValueError:
            raise UsageError(f"--search-range: {item!r} is not NAME=LO:HI") from None
        if not (np.isfinite(a) and np.isfinite(b) and 0 < a < b):
            raise UsageError(f"--search-range: {name.strip()} needs 0 < LO < HI, got {item!r}")
        kw[name.strip()] = (a, b)
    if "Fs_over_Fc" in kw and kw["Fs_over_Fc"][0] < 1.0:
        raise UsageError("--search-range: Fs_over_Fc must be >= 1 (a static level at or above the sliding one)")
    return dataclasses.replace(DEFAULT_RANGE, **kw)


def _check_options(args):
    check_number(args.max_iter, "--max-iter", low=1)
    search_of(args)
    if args.multistart is not None:
        check_number(args.multistart, "--multistart", low=0)
    if getattr(args, "chunk", None) is not None:
        check_number(args.chunk, "--chunk", low=1, integer=True)


def run(args):
    _check_options(args)
    cluster = wants_cluster(args)
    if cluster and args.joint:
        raise UsageError("--joint is one fit of all logs, run in this process: drop --workers/--scheduler")
    valve = _valve_for(args)
    names = _names(args, valve)
    os.makedirs(args.out, exist_ok=True)
    if isinstance(valve, Axis):
        if cluster:
            raise UsageError("a closed-loop valve file (preset emps) is fitted in this process: drop "
                             "--workers/--scheduler")
        return _run_closed_loop(args, valve, names)
    if args.joint:
        return _run_joint(args, valve, names)
    with contextlib.ExitStack() as stack:
        # a local cluster's workers start (and import JAX) while this process reads the logs
        cl = stack.enter_context(Cluster(args, quiet=args.quiet, preload=__name__)) if cluster else None
        book = _Results(args.out, _header(names))
        settings = _settings(args)
        n_bad, n_done, n_new, todo = 0, 0, 0, []
        bar = tqdm(args.logs, desc="identify: read", unit="log", file=sys.stderr, disable=args.quiet)
        for path in bar:
            name = book.name_for(path)
            try:
                lg = _read(args, path)
                job = {"log": os.path.abspath(path), "sha256": _sha256_file(path), "settings_sha256": settings}
            except (LogError, ValueError, OSError) as exc:
                n_bad += 1
                book.put(name, _row(path, names, err=str(exc)))
                bar.write(f"{path}: skipped: {_why(path, exc)}", file=sys.stderr)
                continue
            if not args.redo and book.job_in(name) == job:
                n_done += 1
                if not book.has_row(name):
                    book.put(name, _row_from_file(path, os.path.join(args.out, name), names))
                continue
            for note in lg.notes:
                bar.write(f"{path}: {note}", file=sys.stderr)
            book.reserve(name, path)
            todo.append((path, name, job, lg))
        chunks = _chunks(todo, args.chunk)
        settings_d = {k: getattr(args, k) for k in _SETTING_KEYS}

        def report(o):
            nonlocal n_bad, n_new
            book.put(o["name"], o["row"])
            tqdm.write(o["line"], file=sys.stderr)
            if o["failed"]:
                n_bad += 1
            elif o["new"]:
                n_new += 1

        if cl is not None:
            with tqdm(total=len(todo), desc="identify", unit="log", file=sys.stderr, disable=args.quiet) as lbar:
                def chunk_done(c, value):
                    items = [(path, name, job) for path, name, job, _ in chunks[c]]
                    outs = value if isinstance(value, list) else _recover(args.out, items, names, value)
                    for o in outs:
                        report(o)
                    lbar.update(len(items))

                units = [(settings_d, [(path, name, job) for path, name, job, _ in ch]) for ch in chunks]
                cl.map(fit_chunk_task, units, on_done=chunk_done)
        else:
            for chunk in chunks:
                if not args.quiet:
                    print(f"identify: fitting {len(chunk)} log(s) of {bucket_length(chunk[0][3].n)} samples (padded)",
                          file=sys.stderr)
                _fit_chunk(args, valve, names, [it[:3] for it in chunk], [it[3] for it in chunk], report)
    counts = {st: sum(1 for r in book.rows.values() if r.get("status") == st) for st in ("ok", "suspect", "failed")}
    print(f"identified {n_new} of {len(args.logs)} log(s) ({n_done} already done, skipped; --redo to refit; "
          f"{n_bad} failed); {book.path} now holds {counts['ok']} ok, {counts['suspect']} suspect, "
          f"{counts['failed']} failed")
    return 1 if n_bad else 0


_SETTING_KEYS = ("valve", "effects", "fit", "no_offsets", "multistart", "max_iter", "search", "search_range", "time",
                 "voltage", "current", "output", "out", "quiet", "redo")
"""The options a work unit needs (sent to a worker as plain data)."""


def _chunks(todo, size_max=None):
    """The work units: logs of one padded length (`bucket_length`: the batched fit pads each log to it) and
    rate, split into equal chunks of at most `size_max` (default `BATCH_CHUNK`; a function of the logs only, so
    that a cluster fits the very batches the serial run fits)."""
    size_max = BATCH_CHUNK if size_max is None else size_max
    groups = {}
    for item in todo:
        groups.setdefault((bucket_length(item[3].n), round(item[3].fs, 6)), []).append(item)
    chunks = []
    for g in groups.values():
        n = -(-len(g) // size_max)
        size = -(-len(g) // n)
        chunks += [g[c0:c0 + size] for c0 in range(0, len(g), size)]
    return chunks


def _outcome(path, name, row, line, *, failed=False, new=True):
    return {"path": path, "name": name, "row": row, "line": line, "failed": failed, "new": new}


def _fit_chunk(args, valve, names, items, logs, report=None):
    """Fit one work unit (`items` of (path, result name, job), their `logs`) with
    `batch.fit_many`, write each result's valve file atomically as soon as it is
    final, and hand its outcome (summary row, console line) to `report`. A log
    whose result file already holds its job (a task run again after its worker
    died) is not fitted again, unless --redo. **Returns:** the outcomes, in the order of `items`."""
    outs = [None] * len(items)
    todo = []
    for k, (path, name, job) in enumerate(items):
        if not args.redo and _job_in(args.out, name) == job:
            outs[k] = _outcome(path, name, _row_from_file(path, os.path.join(args.out, name), names),
                               f"{path}: already written", new=False)
            if report is not None:
                report(outs[k])
        else:
            todo.append(k)

    def done(j, res):
        k = todo[j]
        path, name, job = items[k]
        if isinstance(res, Exception) or res.status == "failed":
            why = _why(path, res) if isinstance(res, Exception) else res.status_reason
            outs[k] = _outcome(path, name, _row(path, names, err=why), f"{path}: failed: {why} (no valve file written)",
                               failed=True)
        else:
            save_result(os.path.join(args.out, name), res, job=job, logs=[logs[k]])
            outs[k] = _outcome(path, name, _row(path, names, res), f"{path}: {res.status}, fit {res.fit_pct[0]:.2f} %, "
                               + ", ".join(f"{n}={res.values[n]:.4g}" for n in names[:4])
                               + ("" if res.status == "ok" else f" [{res.status_reason}]"))
        if report is not None:
            report(outs[k])

    if not todo:
        return outs
    long = logs[todo[0]].n >= LONG_LOG_SAMPLES and not args.quiet
    with tqdm(desc="identify: LM iterations", unit="it", file=sys.stderr, disable=not long) as lm_bar:
        def tick(it, cost):
            lm_bar.update(int(np.size(it)))
            lm_bar.set_postfix_str(f"cost {float(np.min(cost)):.4g}", refresh=False)

        with progress_to(tick):
            fit_many(valve, [logs[k] for k in todo], names, offsets=not args.no_offsets, multistart=args.multistart,
                     max_iter=args.max_iter, search=search_of(args), on_result=done, progress=long)
    return outs


def fit_chunk_task(settings, items):
    """A worker's work unit: read the logs of `items` (paths), fit them as the
    serial run does (`_fit_chunk`), write their valve files into the output
    folder. **Returns:** the outcomes (the client writes summary.csv)."""
    args = argparse.Namespace(**{**settings, "quiet": True})
    valve = _valve_for(args)
    names = _names(args, valve)
    logs, ok, outs = [], [], []
    for path, name, job in items:
        try:
            logs.append(_read(args, path))
            ok.append((path, name, job))
        except (LogError, ValueError, OSError) as exc:
            outs.append(_outcome(path, name, _row(path, names, err=str(exc)), f"{path}: skipped: {_why(path, exc)}",
                                 failed=True))
    return outs + _fit_chunk(args, valve, names, ok, logs)


def _recover(out, items, names, exc):
    """The outcomes of a work unit that did not return (`exc`: its worker died on
    every try, or it raised): the logs whose result file holds their job are
    kept (nothing written is lost), the others are failed."""
    outs = []
    for path, name, job in items:
        if _job_in(out, name) == job:
            outs.append(_outcome(path, name, _row_from_file(path, os.path.join(out, name), names),
                                 f"{path}: written before its worker stopped"))
        else:
            why = f"not fitted: {exc}"
            outs.append(_outcome(path, name, _row(path, names, err=why), f"{path}: failed: {why}", failed=True))
    return outs


def _row_from_file(path, rp, names):
    with open(rp, encoding="utf-8") as fh:
        d = json.load(fh)
    idn = d.get("identification", {})
    vals = {**d.get("params", {}), **{f"{k}.{p}": v for k, ps in d.get("effects", {}).items() for p, v in ps.items()}}
    row = [path, idn.get("status", ""), idn.get("status_reason", "")]
    for n in names:
        row += [f"{vals.get(n, float('nan')):.6g}", f"{idn.get('stderr', {}).get(n, float('nan')):.3g}"]
    row += [f"{np.mean(idn.get('fit_pct', [np.nan])):.3f}", f"{np.mean(idn.get('hysteresis_measured_pct', [np.nan])):.3f}",
            f"{np.mean(idn.get('hysteresis_model_pct', [np.nan])):.3f}", f"{idn.get('sigma', np.nan):.4g}",
            f"{idn.get('noise_ratio', np.nan):.3g}", str(idn.get("n_iter", "")), str(idn.get("converged", ""))]
    return row


def _run_joint(args, valve, names):
    book = _Results(args.out, _header(names))
    logs, n_bad = [], 0
    for path in args.logs:
        try:
            logs.append(_read(args, path))
            for note in logs[-1].notes:
                print(f"{path}: {note}", file=sys.stderr)
        except (LogError, ValueError, OSError) as exc:
            n_bad += 1
            book.put(book.name_for(path), _row(path, names, err=str(exc)))
            print(f"{path}: skipped: {_why(path, exc)}", file=sys.stderr)
    if not logs:
        print("no readable log", file=sys.stderr)
        return 1
    res = fit(valve, logs, names, offsets=not args.no_offsets, multistart=args.multistart, max_iter=args.max_iter,
              search=search_of(args))
    label = "joint:" + "+".join(lg.path for lg in logs)
    if res.status == "failed":
        book.put("joint.valve.json", _row(label, names, err=res.status_reason))
        print(f"joint fit failed: {res.status_reason} (no valve file written)", file=sys.stderr)
        return 1
    rp = os.path.join(args.out, "joint.valve.json")
    save_result(rp, res, job={"logs": [os.path.abspath(lg.path) for lg in logs], "settings_sha256": _settings(args)},
                logs=logs)
    book.put("joint.valve.json", _row(label, names, res))
    print(res.summary())
    print(f"-> {rp}, {book.path}")
    return 1 if n_bad else 0


def _closed_loop_header(names):
    h = ["log", "result", "status", "status_reason"]
    for n in names:
        h += [n, f"{n}_stderr"]
    return h + ["relerr_q_pct", "relerr_u_pct", "fit_q_pct", "fit_u_pct", "noise_ratio", "n_iter", "converged"]


def _closed_loop_row(path, names, res=None, err=None):
    if res is None:
        return [path, "failed", err] + [""] * (2 * len(names) + 7)
    row = [path, res.status, res.status_reason]
    for n in names:
        row += [f"{res.values[n]:.6g}", f"{res.stderr[n]:.3g}"]
    e, f = res.relerr_pct[0], res.fit_pct[0]
    return row + [f"{e['q']:.4g}", f"{e['u']:.4g}", f"{f['q']:.3f}", f"{f['u']:.3f}", f"{res.noise_ratio:.3g}",
                  str(res.n_iter), str(res.converged)]


def _run_closed_loop(args, axis, names):
    """`identify` on closed-loop records (a valve file with preset emps): one fit per record (or one joint fit)."""
    book = _Results(args.out, _closed_loop_header(names))
    settings = _settings(args)
    recs, n_bad, n_done, n_new = [], 0, 0, 0
    for path in args.logs:
        name = "joint.valve.json" if args.joint else book.name_for(path)
        try:
            rec = _read(args, path)
            if not isinstance(rec, ClosedLoopLog):
                raise LogError(f"{path}: not a closed-loop record (no 'q_ref' column); the valve file is a "
                               "closed-loop one (preset emps), which needs t,q_ref,q,u[,pulse_V]")
        except (LogError, ValueError, OSError) as exc:
            n_bad += 1
            book.put(name if not args.joint else book.name_for(path), _closed_loop_row(path, names, err=str(exc)))
            print(f"{path}: skipped: {_why(path, exc)}", file=sys.stderr)
            continue
        job = {"log": os.path.abspath(path), "sha256": _sha256_file(path), "settings_sha256": settings}
        if not args.joint and not args.redo and book.job_in(name) == job:
            n_done += 1
            continue
        recs.append((path, name, job, rec))
    groups = [recs] if args.joint and recs else [[r] for r in recs]
    for grp in groups:
        label = "joint:" + "+".join(p for p, *_ in grp) if args.joint else grp[0][0]
        name = "joint.valve.json" if args.joint else grp[0][1]
        try:
            res = fit_closed_loop(axis, [r for *_, r in grp], names, max_iter=args.max_iter)
        except (ValueError, OSError) as exc:
            n_bad += 1
            book.put(name, _closed_loop_row(label, names, err=str(exc)))
            print(f"{label}: failed: {exc}", file=sys.stderr)
            continue
        if res.status == "failed":
            n_bad += 1
            book.put(name, _closed_loop_row(label, names, err=res.status_reason))
            print(f"{label}: failed: {res.status_reason} (no valve file written)", file=sys.stderr)
            continue
        ident = res.to_dict()
        ident["job"] = grp[0][2] if not args.joint else {"logs": [os.path.abspath(p) for p, *_ in grp],
                                                         "settings_sha256": settings}
        save_valve(res.axis, os.path.join(args.out, name), extra={"identification": ident})
        book.put(name, _closed_loop_row(label, names, res))
        n_new += 1
        print(f"{label}:\n{res.summary()}")
    counts = {st: sum(1 for r in book.rows.values() if r.get("status") == st) for st in ("ok", "suspect", "failed")}
    print(f"identified {n_new} closed-loop fit(s) of {len(args.logs)} record(s) ({n_done} already done, skipped; "
          f"{n_bad} failed); {book.path} now holds {counts['ok']} ok, {counts['suspect']} suspect, "
          f"{counts['failed']} failed")
    return 1 if n_bad else 0


def demo_step(out_dir, ctx):
    """Identify valve A's friction from the shipped log ramp_valve_A.csv (15 s, 1 kHz).

    quick (tests): Fc and Fs only; otherwise Fc, Fs, vs, sigma0 (what a slow
    ramp determines). Measured on the shared 2-core CPU: quick 28 LM
    iterations, ~17 s CPU (mostly compilation); full ~28 s CPU. Puts
    ctx["identified_valve"], ctx["fit"] (FitResult), ctx["log"] for the
    diagnose and optimise steps."""
    lg = shipped_log("ramp_valve_A.csv")
    quick = bool(ctx.get("quick"))
    names = ("Fc", "Fs") if quick else ("Fc", "Fs", "vs", "sigma0")
    res = fit(thesis(), lg, names, max_iter=30, multistart=0)
    d = os.path.join(out_dir, "identify")
    os.makedirs(d, exist_ok=True)
    save_result(os.path.join(d, "ramp_valve_A.csv.valve.json"), res)
    fig = plot_fit(lg, res, os.path.join(d, "fit.png"))
    ctx["identified_valve"] = res.valve
    ctx["fit"] = res
    ctx["log"] = lg
    lines = [f"identified {', '.join(names)} of valve A from {os.path.basename(lg.path)} "
             f"({lg.duration:.1f} s, synthetic, truth Fc 0.12 N, Fs 0.25 N): fit {res.fit_pct[0]:.2f} %, "
             f"{res.status}: {res.status_reason} ({res.n_iter} iterations)"]
    lines += [f"{n} = {res.values[n]:.4g} +- {res.stderr[n]:.2g}"
              + ("" if res.identifiable[n] else " (not identifiable)") for n in names]
    lines += [f"hysteresis measured {res.hysteresis_measured[0]:.2f} % vs model {res.hysteresis_model[0]:.2f} %"]
    lines += res.advice[:3]
    return {"summary": lines, "figures": [os.path.relpath(fig, out_dir)],
            "results": {"values": res.values, "stderr": res.stderr, "fit_pct": res.fit_pct,
                        "converged": res.converged, "status": res.status, "status_reason": res.status_reason,
                        "n_iter": res.n_iter, "identifiable": res.identifiable}}
