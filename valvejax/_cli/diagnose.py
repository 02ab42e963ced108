"""`valvejax diagnose LOG... --valve F`: rank the candidate effects by score
tests, confirm the leaders by refitting, give a verdict. Writes
diagnosis.json (contract: `ranking` of {effect, statistic, p_value,
nrmse_before, nrmse_after}, best first, and `verdict`), the valve with the
verdict's effect added (diagnosed.valve.json) and figures into --out."""

import os
import sys
import time

from .._data.io import load_valve, save_valve, write_json_atomic
from .._data.io import read_json, read_log, shipped_path
from .._diagnose.diagnose import diagnose, refit
from .._diagnose.journal import Journal
from .._data.log import ClosedLoopLog
from .._diagnose.closed_loop import diagnose_closed_loop
from .._fit.closed_loop import default_names, fit_closed_loop
from .._model.axis import Axis
from .._model.axis_library import AXIS_LIBRARY
from .._model.params import LUGRE, thesis
from ..plots.diagnose import plot_journal, plot_ranking
from .._results import LogError
from .common import add_out, add_valve, check_number
from .compare import add_log_columns, compare_to, preprocessing, read_logs
from .fleet import Cluster, add_cluster_options, wants_cluster


def add_parser(sub):
    p = sub.add_parser("diagnose", help="find the physical effect a fitted model is missing",
                       description="Score (Lagrange-multiplier) tests of every candidate effect at the fitted "
                       "model (residuals prewhitened by an AR model), refits of the leaders with the effect on "
                       "(likelihood ratio, Delta BIC, NRMSE after) and a verdict. Writes diagnosis.json, "
                       "diagnosed.valve.json and figures into --out.")
    p.add_argument("logs", nargs="+", metavar="LOG", help="ramp log CSV files of one valve (fitted jointly)")
    add_valve(p, required=True)
    add_log_columns(p)
    p.add_argument("--fit", default=None,
                   help="parameters refitted with each candidate (default: LuGre's Fc,Fs,vs,sigma0,sigma1,sigma2; "
                   "for a closed-loop valve file M, Fv, offset and the friction's)")
    p.add_argument("--candidates", default="", help="comma-separated effects to test (default: all registered)")
    p.add_argument("--confirm", type=int, default=3,
                   help="refit the N candidates with the largest score statistics and the N with the largest share "
                   "of the residual along their secant (default 3)")
    p.add_argument("--alpha", type=float, default=0.01, help="family-wise significance level (default 0.01)")
    p.add_argument("--max-iter", type=int, default=40, help="Levenberg-Marquardt iterations per refit")
    add_out(p)
    add_cluster_options(p)  # the confirmation refits of the leaders run on the cluster's workers
    p.set_defaults(run=run)
    return p


def diagnose_to(out, valve, logs, *, names, candidates=None, n_confirm=3, alpha=0.01, max_iter=40,
                full_fit=True, baseline=None, map_fn=None):
    """Run `diagnose`, write diagnosis.json, diagnosed.valve.json and figures
    (`full_fit`: `diagnose`'s identification run of the leaders;
    `baseline`: a baseline refit already done, None = `baseline_fit`;
    `map_fn`: where the confirmation refits run, see `diagnose`)."""
    dg = diagnose(valve, logs, names=names, candidates=candidates, n_confirm=n_confirm, alpha=alpha,
                  max_iter=max_iter, full_fit=full_fit, baseline=baseline, map_fn=map_fn)
    os.makedirs(out, exist_ok=True)
    d = dg.to_dict()
    d["logs"] = [lg.path for lg in logs]
    d["preprocessing"] = preprocessing(logs)
    write_json_atomic(os.path.join(out, "diagnosis.json"), d)
    save_valve(dg.best_fit.valve, os.path.join(out, "diagnosed.valve.json"),
               extra={"diagnosis": {"verdict": dg.verdict, "verdict_kind": dg.verdict_kind, "partial": dg.partial,
                                "fit": dg.best_fit.to_dict()}})
    figs = [plot_ranking(dg, os.path.join(out, "ranking.png"))]
    return dg, figs


def run(args):
    check_number(args.confirm, "--confirm", low=0)
    check_number(args.alpha, "--alpha", low=0.0, low_open=True, high=0.5)
    check_number(args.max_iter, "--max-iter", low=1)
    cluster = wants_cluster(args)
    valve = load_valve(args.valve)
    logs, errors = read_logs(args.logs, args)
    for e in errors:
        print(f"skipped: {e}", file=sys.stderr)
    if not logs:
        raise LogError("no readable log" + (f": {errors[0]}" if len(errors) == 1 else ""))
    cands = [c.strip() for c in args.candidates.split(",") if c.strip()] or None
    if isinstance(valve, Axis):
        return _run_closed_loop(args, valve, logs, errors, cands, cluster)
    names = tuple(n.strip() for n in (args.fit or ",".join(LUGRE)).split(",") if n.strip())
    t0 = time.perf_counter()
    kw = dict(names=names, candidates=cands, n_confirm=args.confirm, alpha=args.alpha, max_iter=args.max_iter)
    if cluster:
        with Cluster(args, preload=__name__) as cl:
            dg, _ = diagnose_to(args.out, valve, logs, map_fn=cl.map, **kw)
    else:
        dg, _ = diagnose_to(args.out, valve, logs, **kw)
    print(f"diagnosed {len(logs)} log(s) in {time.perf_counter() - t0:.0f} s: {dg.verdict_text}")
    for r in dg.ranking[:5]:
        after = "" if r["nrmse_after"] is None else f", NRMSE after {100 * r['nrmse_after']:.2f} %"
        print(f"  {r['effect']:20s} LM {r['statistic']:9.1f}  p {r['p_value']:.2g}{after}")
    print(f"-> {os.path.join(args.out, 'diagnosis.json')}")
    return 1 if errors else 0


def _run_closed_loop(args, axis, recs, errors, cands, cluster):
    """`diagnose` on closed-loop records (a valve file with preset emps): the baseline refitted from the valve
    file's values, then each candidate of the axis library refitted with it (`diagnose_closed_loop`)."""
    bad = [r.path for r in recs if not isinstance(r, ClosedLoopLog)]
    if bad:
        raise LogError(f"{bad[0]}: not a closed-loop record (no 'q_ref' column), but the valve file is a closed-loop "
                       "one (preset emps)")
    names = default_names(axis) if args.fit is None else tuple(n.strip() for n in args.fit.split(",") if n.strip())
    t0 = time.perf_counter()
    base = fit_closed_loop(axis, recs, names, max_iter=args.max_iter)
    if cluster:
        with Cluster(args, preload=__name__) as cl:
            dg = diagnose_closed_loop(base, recs, cands or AXIS_LIBRARY, max_iter=args.max_iter, map_fn=cl.map)
    else:
        dg = diagnose_closed_loop(base, recs, cands or AXIS_LIBRARY, max_iter=args.max_iter)
    os.makedirs(args.out, exist_ok=True)
    d = dg.to_dict()
    d["logs"] = [r.path for r in recs]
    write_json_atomic(os.path.join(args.out, "diagnosis.json"), d)
    best = dg.refits[dg.verdict] if dg.verdict else base
    save_valve(best.axis, os.path.join(args.out, "diagnosed.valve.json"),
               extra={"diagnosis": {"verdict": dg.verdict, "verdict_kind": dg.verdict_kind,
                                    "fit": best.to_dict()}})
    print(f"diagnosed {len(recs)} closed-loop record(s) in {time.perf_counter() - t0:.0f} s: "
          f"{dg.verdict or 'no verdict'} ({dg.verdict_kind}); {dg.remaining}")
    for r in dg.ranking:
        print(f"  {r['effect']:20s} Wald {r['statistic']:9.1f}  p {r['p_value']:.2g}  force error "
              f"{r['relerr_u_before']:.3f} -> {r['relerr_u_after']:.3f} %")
    print(f"-> {os.path.join(args.out, 'diagnosis.json')}")
    return 1 if errors else 0


DEMO_LOG = "blind"
"""The demo's shipped log: `blind.csv` (and `blind_heldout.csv`), from the independent reference simulator with its
friction and a hidden effect drawn at random (`experiments/make_blind_data.py`); the answer, `blind_answer.json`,
is read only after the diagnosis."""


def demo_step(out_dir, ctx):
    """Compare the thesis valve, refitted, with the shipped blind log, diagnose
    it, add the supported effect, refit, show the error falling on the log and
    on a held-out log, then read the answer and say whether the verdict is right.
    The leaders are refitted from the baseline (`full_fit=False`; `valvejax
    diagnose` runs the full search): one leader by each screen when quick, two
    otherwise."""
    quick = bool(ctx.get("quick"))
    sub = os.path.join(out_dir, "diagnose")
    lg = read_log(shipped_path(f"{DEMO_LOG}.csv"))
    ho = read_log(shipped_path(f"{DEMO_LOG}_heldout.csv"))
    valve = thesis()  # the model the user has: the thesis valve (its friction is refitted below)
    names = LUGRE  # the friction was drawn at random: all six are refitted
    max_iter = 20 if quick else 40
    base = refit(valve, lg, names, max_iter=max_iter)
    c, figs = compare_to(sub, base.valve, [lg], prefix="before_")
    dg, f2 = diagnose_to(sub, base.valve, [lg], names=names, n_confirm=1 if quick else 2, max_iter=max_iter,
                         full_fit=False, baseline=base)
    j = Journal()
    j.record("baseline (LuGre)", base, lg, heldout=ho)
    if dg.verdict or dg.partial:
        j.record(f"+ {dg.verdict or dg.partial}" + ("" if dg.verdict else " (partial)"), dg.best_fit, lg, heldout=ho)
    j.save(os.path.join(sub, "journal.json"))
    figs = figs + f2 + [plot_journal(j, os.path.join(sub, "journal.png"))]
    rel = [os.path.relpath(f, out_dir) for f in figs]
    answer = read_json(shipped_path(f"{DEMO_LOG}_answer.json"))  # read only now, after the diagnosis
    hidden = answer["effect"]
    if dg.verdict is not None:
        judged = "right" if dg.verdict == hidden else "wrong"
    elif dg.partial is not None:
        judged = "partial on the hidden effect" if dg.partial == hidden else "partial on another effect"
    else:
        judged = "right (none named)" if hidden is None else "no effect named"
    lines = [f"shipped log {DEMO_LOG}.csv (independent simulator, friction and hidden effect drawn at random) vs the "
             f"thesis valve refitted: fit {c['logs'][0]['fit_pct']:.2f} %, residual correlates with "
             f"{c['residual_signature']['strongest_text']}",
             f"diagnosis: {dg.verdict_text}"]
    lines += [f"journal: {e['label']}: NRMSE {100 * e['nrmse']:.2f} %, held-out {100 * e['heldout_nrmse']:.2f} %"
              for e in j.entries]
    lines.append(f"the answer ({DEMO_LOG}_answer.json, read after the diagnosis): {hidden or 'none'} at "
                 f"{answer['strength_x_typical']:.2f} x typical; the verdict: {judged}")
    ctx["diagnosed_valve"] = dg.best_fit.valve
    return {"summary": lines, "figures": rel,
            "results": {"verdict": dg.verdict, "verdict_kind": dg.verdict_kind, "hidden": hidden,
                        "hidden_strength_x_typical": answer["strength_x_typical"], "judged": judged,
                        "ranking": [{k: r[k] for k in ("effect", "statistic", "p_value", "nrmse_before",
                                                       "nrmse_after")} for r in dg.ranking],
                        "journal": j.to_dict()}}
