"""`valvejax compare LOG --valve F`: measured vs model, residual tests,
errors by regime; figures and comparison.json in --out."""

import os
import sys

import numpy as np

from .._data.io import load_valve, write_json_atomic
from .._data.log import ClosedLoopLog
from .._diagnose.closed_loop import closed_loop_signature
from .._fit.closed_loop import closed_loop_errors
from .._fit.status import whiteness
from .._model.axis import Axis
from ..plots.closed_loop import plot_closed_loop
from .._data.io import read_log
from .._diagnose.compare import compare
from .._results import LogError
from ..plots.diagnose import plot_compare, plot_regimes
from .common import add_out, add_valve


def add_log_columns(p):
    p.add_argument("--time", default="t", help="time column (s)")
    p.add_argument("--voltage", default="u", help="command voltage column (V)")
    p.add_argument("--current", default=None, help="current column (A); default 'i' when present")
    p.add_argument("--output", default=None, help="output column; default 'q', else 'p'")


def read_logs(paths, args):
    """Read every log; return (logs, errors) where errors are messages of the bad ones."""
    logs, errors = [], []
    for p in paths:
        try:
            logs.append(read_log(p, time=args.time, voltage=args.voltage, current=args.current, output=args.output))
        except (ValueError, OSError) as exc:
            errors.append(str(exc))
            continue
        for note in logs[-1].notes:
            print(f"{p}: {note}", file=sys.stderr)
    return logs, errors


def preprocessing(logs):
    """What was done to each log on reading (resampling, gaps bridged; `Log.notes`), by path."""
    return {lg.path: list(lg.notes) for lg in logs}


def add_parser(sub):
    p = sub.add_parser("compare", help="compare a model with a measured log",
                       description="Measured vs model in time and as hysteresis loops; fit %%, hysteresis, "
                       "threshold and slope measured vs model; residual autocorrelation and command-residual "
                       "cross-correlation with 99 %% bounds; residuals by regime; the residual spectrum. "
                       "Writes comparison.json and figures into --out.")
    p.add_argument("log", metavar="LOG", help="ramp log CSV (contract.md)")
    add_valve(p, required=True)
    add_log_columns(p)
    p.add_argument("--no-offset", action="store_true", help="do not remove the mean residual (sensor offset)")
    add_out(p)
    p.set_defaults(run=run)
    return p


def compare_to(out, valve, logs, prefix="", offset=True):
    """Run `compare`, write comparison.json and figures; return (result, figures)."""
    c = compare(valve, logs, offset=offset)
    os.makedirs(out, exist_ok=True)
    write_json_atomic(os.path.join(out, f"{prefix}comparison.json"), dict(c.to_dict(), preprocessing=preprocessing(logs)))
    figs = []
    for k, lg in enumerate(logs):
        tag = f"{prefix}{os.path.splitext(os.path.basename(lg.path))[0]}"
        figs.append(plot_compare(c, os.path.join(out, f"{tag}_compare.png"), k, title=lg.path))
        figs.append(plot_regimes(c, os.path.join(out, f"{tag}_regimes.png"), k))
    return c, figs


def compare_closed_loop_to(out, axis, record):
    """`compare` on a closed-loop record: the benchmark's relative error per
    signal beside fit %, the force residual's whiteness and signature, and its
    RMS by regime (moving towards +q, towards -q, near rest); writes
    comparison.json and a figure. Returns (the dict written, figures)."""
    e = closed_loop_errors(axis, record)
    ru = np.asarray(record.u) - e["u_model"]
    white, share = whiteness(ru)
    v = np.gradient(np.convolve(np.asarray(record.q), np.ones(10) / 10, mode="same"), record.dt)
    gt = float(axis.gtau)
    regimes = {}
    for name, m in (("moving +q", v > REST_SPEED), ("moving -q", v < -REST_SPEED), ("near rest", np.abs(v) <= REST_SPEED)):
        regimes[name] = {"samples": int(m.sum()),
                         "force_residual_rms_N": float(np.sqrt(np.mean((gt * ru[m]) ** 2))) if m.any() else None,
                         "force_residual_mean_N": float(np.mean(gt * ru[m])) if m.any() else None}
    d = {"log": record.path, "closed_loop": True, "relerr_pct": e["relerr_pct"], "fit_pct": e["fit_pct"],
         "model_ok": e["ok"], "residual_white": white, "autocorrelation_outside_fraction": share,
         "regimes": regimes, "regime_speed_m_s": REST_SPEED,
         "residual_signature": closed_loop_signature(record, ru, gt), "preprocessing": list(record.notes)}
    os.makedirs(out, exist_ok=True)
    write_json_atomic(os.path.join(out, "comparison.json"), d)
    tag = os.path.splitext(os.path.basename(record.path))[0]
    fig = plot_closed_loop(record, e["u_model"], e["q_model"], os.path.join(out, f"{tag}_closed_loop.png"), gt,
                           title=f"{record.path}: relative error q {e['relerr_pct']['q']:.3g} %, "
                                 f"u {e['relerr_pct']['u']:.3g} %")
    return d, [fig]


REST_SPEED = 0.005
"""Speed (m/s) below which a closed-loop sample counts as near rest (`compare`'s regimes)."""


def run(args):
    valve = load_valve(args.valve)
    logs, errors = read_logs([args.log], args)
    if errors:
        raise LogError(errors[0])
    if isinstance(valve, Axis) or isinstance(logs[0], ClosedLoopLog):
        if not (isinstance(valve, Axis) and isinstance(logs[0], ClosedLoopLog)):
            raise LogError(f"{args.log}: a closed-loop record (q_ref column) needs a closed-loop valve file (preset "
                           "emps), and such a valve file a closed-loop record")
        d, _ = compare_closed_loop_to(args.out, valve, logs[0])
        print(f"{args.log}: relative error q {d['relerr_pct']['q']:.4g} %, u {d['relerr_pct']['u']:.4g} % (fit "
              f"{d['fit_pct']['q']:.2f} %, {d['fit_pct']['u']:.2f} %); force residual "
              f"{'white' if d['residual_white'] else 'NOT white'}; {d['residual_signature']} -> "
              f"{os.path.join(args.out, 'comparison.json')}")
        return 0
    c, figs = compare_to(args.out, valve, logs, offset=not args.no_offset)
    r = c["logs"][0]
    s = c["residual_signature"]
    print(f"{args.log}: fit {r['fit_pct']:.2f} %, hysteresis measured {r['measured']['hysteresis_pct']:.2f} % vs "
          f"model {r['model']['hysteresis_pct']:.2f} %; residual "
          f"{'white' if r['autocorrelation']['white'] else 'NOT white'} "
          f"({100 * r['autocorrelation']['outside_fraction']:.0f} % of lags outside the 99 % bound); "
          f"correlates most with {s['strongest_text']} -> {os.path.join(args.out, 'comparison.json')}")
    return 0
