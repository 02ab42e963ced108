"""`valvejax identify LOG...`: friction identification from ramp logs.

One result per log (`<log>.valve.json` in --out: the contract's valve file
plus standard errors and fit statistics, readable by `load_valve`) and
`summary.csv`; with --joint, one result (`joint.valve.json`) for all logs of
one valve. A bad log is reported and skipped, the others finish (exit 1).
Results are written atomically; a re-run skips logs already done unless
--redo.
"""

import csv
import json
import os
import sys

import numpy as np
from tqdm import tqdm

from .._fit.batch import fit_many
from .._fit.fit import fit
from .._model.effects import make_effect
from .._model.params import LUGRE, param_names, thesis
from .._data.io import read_log, shipped_log
from .._results import LogError
from .._data.io import load_valve, save_valve
from ..plots.identify import plot_fit
from .common import add_out, add_valve, write_csv_atomic


def add_parser(sub):
    p = sub.add_parser("identify", help="identify friction parameters from ramp logs",
                       description="Output-error fit of friction (and other) parameters to measured ramp logs "
                       "(CSV per contract.md). Writes <log>.valve.json per log and summary.csv into --out.")
    p.add_argument("logs", nargs="+", metavar="LOG", help="ramp log CSV files")
    add_valve(p)
    p.add_argument("--fit", default=",".join(LUGRE),
                   help="comma-separated parameters to fit (flat names, effect ones as effect.param); "
                   f"default {','.join(LUGRE)}")
    p.add_argument("--effects", default="",
                   help="comma-separated library effects to add at their null value; their parameters are fitted too")
    p.add_argument("--joint", action="store_true", help="fit all logs jointly (one valve, per-log offsets)")
    p.add_argument("--no-offsets", action="store_true", help="no per-log output offset")
    p.add_argument("--multistart", type=int, default=None, help="extra seeded starts (default: only if needed)")
    p.add_argument("--max-iter", type=int, default=60, help="Levenberg-Marquardt iterations per start")
    p.add_argument("--time", default="t", help="time column (s)")
    p.add_argument("--voltage", default="u", help="command voltage column (V)")
    p.add_argument("--current", default=None, help="current column (A); default 'i' when present")
    p.add_argument("--output", default=None, help="output column; default 'q', else 'p'")
    p.add_argument("--redo", action="store_true", help="refit logs whose result already exists")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    add_out(p)
    p.set_defaults(run=run)
    return p


SUMMARY_PARAMS_MAX = 12
BATCH_CHUNK = 64  # logs per batch.fit_many call (results are saved after each)


def _valve_for(args):
    valve = load_valve(args.valve)
    for name in [e.strip() for e in args.effects.split(",") if e.strip()]:
        valve = valve.with_effect(make_effect(name))
    return valve


def _names(args, valve):
    names = [n.strip() for n in args.fit.split(",") if n.strip()]
    for e in [e.strip() for e in args.effects.split(",") if e.strip()]:
        names += [n for n in param_names(valve) if n.startswith(e + ".") and n not in names]
    return names


def result_path(out, log_path):
    return os.path.join(out, os.path.basename(log_path) + ".valve.json")


def save_result(path, res, preset="thesis"):
    save_valve(res.valve, path, preset=preset, extra={"identification": res.to_dict()})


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
    h = ["log", "status", "status_reason"]
    for n in names:
        h += [n, f"{n}_stderr"]
    return h + ["fit_pct", "hysteresis_measured_pct", "hysteresis_model_pct", "sigma", "noise_ratio", "n_iter",
                "converged"]


def _read(args, path):
    return read_log(path, time=args.time, voltage=args.voltage, current=args.current, output=args.output)


def _read_summary(path):
    if not os.path.exists(path):
        return {}
    with open(path, newline="", encoding="utf-8") as fh:
        rows = list(csv.reader(fh))
    return {r[0]: r for r in rows[1:] if r}


def run(args):
    valve = _valve_for(args)
    names = _names(args, valve)
    os.makedirs(args.out, exist_ok=True)
    summary_path = os.path.join(args.out, "summary.csv")
    if args.joint:
        return _run_joint(args, valve, names, summary_path)

    old = _read_summary(summary_path)
    rows, n_bad, n_done, todo = [], 0, 0, []
    bar = tqdm(args.logs, desc="identify: read", unit="log", file=sys.stderr, disable=args.quiet)
    for path in bar:
        rp = result_path(args.out, path)
        if os.path.exists(rp) and not args.redo:
            n_done += 1
            prev = old.get(path)
            rows.append(prev if prev is not None and len(prev) == len(_header(names)) else _row_from_file(path, rp, names))
            continue
        try:
            todo.append((len(rows), path, _read(args, path)))
            rows.append(_row(path, names, err="not fitted yet"))
        except (LogError, ValueError, FileNotFoundError, RuntimeError) as exc:
            n_bad += 1
            rows.append(_row(path, names, err=str(exc)))
            bar.write(f"{path}: skipped: {exc}", file=sys.stderr)
    # logs of equal length are fitted together (batch.fit_many: vmap over logs in one jit; measured
    # faster than one by one, benchmarks/bench_identify.py); a bad log comes back as its exception

    for c0 in range(0, len(todo), BATCH_CHUNK):
        chunk = todo[c0:c0 + BATCH_CHUNK]
        if not args.quiet:
            print(f"identify: fitting logs {c0 + 1}-{c0 + len(chunk)} of {len(todo)}", file=sys.stderr)
        results = fit_many(valve, [lg for _, _, lg in chunk], names, offsets=not args.no_offsets,
                           multistart=args.multistart, max_iter=args.max_iter)
        for (k, path, _), res in zip(chunk, results):
            try:
                if isinstance(res, Exception):
                    raise res
                save_result(result_path(args.out, path), res)
                rows[k] = _row(path, names, res)
                print(f"{path}: {res.status}, fit {res.fit_pct[0]:.2f} %, " + ", ".join(
                    f"{n}={res.values[n]:.4g}" for n in names[:4]) + ("" if res.status == "ok" else
                                                                      f" [{res.status_reason}]"), file=sys.stderr)
                if res.status == "failed":
                    n_bad += 1
            except (LogError, ValueError, FileNotFoundError, RuntimeError, TypeError) as exc:
                n_bad += 1
                rows[k] = _row(path, names, err=str(exc))
                print(f"{path}: skipped: {exc}", file=sys.stderr)
        write_csv_atomic(summary_path, _header(names), rows)  # progress is saved after every batch
    write_csv_atomic(summary_path, _header(names), rows)
    counts = {st: sum(1 for r in rows if len(r) > 1 and r[1] == st) for st in ("ok", "suspect", "failed")}
    print(f"identified {len(args.logs) - n_bad} of {len(args.logs)} log(s): {counts['ok']} ok, {counts['suspect']} "
          f"suspect, {counts['failed']} failed ({n_done} already done, skipped; --redo to refit) -> {summary_path}")
    return 1 if n_bad else 0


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


def _run_joint(args, valve, names, summary_path):
    logs, rows, n_bad = [], [], 0
    for path in args.logs:
        try:
            logs.append(_read(args, path))
        except (LogError, ValueError, FileNotFoundError) as exc:
            n_bad += 1
            rows.append(_row(path, names, err=str(exc)))
            print(f"{path}: skipped: {exc}", file=sys.stderr)
    if not logs:
        write_csv_atomic(summary_path, _header(names), rows)
        print("no readable log", file=sys.stderr)
        return 1
    rp = os.path.join(args.out, "joint.valve.json")
    res = fit(valve, logs, names, offsets=not args.no_offsets, multistart=args.multistart, max_iter=args.max_iter)
    save_result(rp, res)
    rows.insert(0, _row("joint:" + "+".join(lg.path for lg in logs), names, res))
    write_csv_atomic(summary_path, _header(names), rows)
    print(res.summary())
    print(f"-> {rp}, {summary_path}")
    return 1 if (n_bad or res.status == "failed") else 0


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
