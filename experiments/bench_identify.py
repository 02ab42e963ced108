"""Speed against SciPy, end to end (issue 12): the six LuGre friction parameters fitted on logs from
the independent reference simulator `tests/reference.py`, by valvejax and by SciPy, each with its
best global strategy, side by side in one run.

For each seed the random identification case of `tests/reference.py` is shortened to a thesis-exp
ramp of D s at 1 kHz without dither (friction, noise, offset and drive of the random case kept),
simulated by the reference (its tight default integration), written as the contract's CSV and read
back with `vj.read_log`. Then

- valvejax: `vj.fit_many(vj.thesis(), [log], vj.LUGRE)[0]`, the CLI default (`valvejax identify LOG`),
  from the thesis preset. Run twice on the same log: the first call (compilation included) is the
  cold time, the second the warm one.
- SciPy: `least_squares(method="trf", jac="2-point")` on the reference's own model
  (`R.simulate_valve(..., method="odeint")`, the reference's fastest integrator, at the loosest rtol
  of a ladder whose SSE at the truth is within 1 % of the tight one's), in log-parameters
  (Fs = Fc * ratio) plus one output offset, bounded to the issue's range. Global strategy: a
  Latin-hypercube screen of the range (offset profiled out: the mean residual), then
  least_squares from the best few distinct points, the lowest cost kept. Budget: at most
  `--max-sims` simulations per start (Jacobian columns included) and a total wall cap per log.

The SciPy model is driven from the command's knots exactly as the log was made (it knows the
command; valvejax reads u / i from the CSV): an advantage for SciPy. Neither starts at the truth.
The truth is used only to choose SciPy's rtol and to compute the noise floor (not timed).

    nice -n 10 taskset -c 1 python experiments/bench_identify.py [--quick] [--seeds 200 201 202]
        [--durations 10 30 30] [--n-lhs 512] [--n-starts 8] [--max-sims 500] [--cap-s 300]

Writes experiments/results/bench_identify.md (atomically) and prints the same.
"""

import argparse
import dataclasses
import datetime
import os
import platform
import sys
import tempfile
import time

import numpy as np
import scipy
from scipy.optimize import least_squares
from scipy.stats import qmc

import valvejax as vj

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.join(HERE, "..", "tests"))
import reference as R  # noqa: E402

NAMES = vj.LUGRE  # Fc, Fs, vs, sigma0, sigma1, sigma2
# the issue's physical range; SciPy's coordinates: log Fc, log(Fs/Fc), log vs, log sigma0, log sigma1, log sigma2
RANGE = dict(Fc=(0.02, 0.5), ratio=(1.05, 3.0), vs=(1e-5, 1e-3), sigma0=(1e4, 1e6), sigma1=(10.0, 1e4),
             sigma2=(1e-3, 10.0))
COORDS = ("Fc", "ratio", "vs", "sigma0", "sigma1", "sigma2")
LO = np.log([RANGE[k][0] for k in COORDS])
HI = np.log([RANGE[k][1] for k in COORDS])
# from 1e-6 down: at rtol 1e-4 (which passes the 1 % test at the truth) the quick run's fit exploited the
# solver's error (own-model SSE 32.5, the same estimate re-simulated at rtol 1e-12: 40.5, floor 29.5)
RTOL_LADDER = (1e-6, 1e-7, 1e-8, 1e-9, 1e-10)


class Timer:
    """CPU (`time.process_time`, this process, all threads) and wall time of a block."""

    def __enter__(self):
        self.w0, self.c0 = time.perf_counter(), time.process_time()
        return self

    def __exit__(self, *exc):
        self.wall, self.cpu = time.perf_counter() - self.w0, time.process_time() - self.c0


def to_params(u):
    """SciPy's coordinates (6 log values) -> the six friction parameters."""
    e = np.exp(np.asarray(u[:6], float))
    return dict(Fc=e[0], Fs=e[0] * e[1], vs=e[2], sigma0=e[3], sigma1=e[4], sigma2=e[5])


class RefModel:
    """The reference simulator at `case`'s drive, knots and sample times; counts simulations."""

    def __init__(self, case, t, rtol):
        self.case, self.t, self.rtol, self.n_sim = case, t, rtol, 0

    def q(self, fric, rtol=None):
        self.n_sim += 1
        p = dict(self.case.params, **{k: float(v) for k, v in fric.items()})
        with np.errstate(all="ignore"):
            try:
                sim = R.simulate_valve(p, self.case.knots, self.t, drive=self.case.drive, dither=self.case.dither,
                                       rtol=rtol or self.rtol, method="odeint")
            except Exception:  # a failed integration: no output
                return None
        return sim.q if np.all(np.isfinite(sim.q)) else None


def sse_offset(qm, y):
    """SSE of y - qm with the optimal output offset (the mean residual), and that offset."""
    if qm is None:
        return np.inf, 0.0
    r = y - qm
    off = float(r.mean())
    r = r - off
    return float(r @ r), off


def choose_rtol(case, t, y):
    """The loosest rtol of RTOL_LADDER whose SSE at the truth (optimal offset) is within 1 % of the
    reference's tight integration's (the case's own rtol), and the list tried."""
    truth = {k: case.params[k] for k in NAMES}
    m = RefModel(case, t, case.integration_rtol())
    tight = sse_offset(m.q(truth), y)[0]
    tried = []
    for rt in RTOL_LADDER:
        with Timer() as tm:
            e = sse_offset(m.q(truth, rt), y)[0]
        tried.append((rt, e / tight - 1.0, tm.cpu))
        if abs(e / tight - 1.0) <= 0.01:
            return rt, tried
    return RTOL_LADDER[-1], tried


class Budget(Exception):
    pass


def scipy_fit(case, t, y, rtol, n_lhs, n_starts, max_sims, cap_s, seed):
    """SciPy's global strategy: LHS screen, then least_squares from the best `n_starts` points."""
    m = RefModel(case, t, rtol)
    span = float(np.percentile(y, 99.5) - np.percentile(y, 0.5))
    diff_step = max(1e-3, float(np.sqrt(rtol)))  # FD step ~ sqrt(solver noise), at least 1e-3 (log units)
    x_scale = np.concatenate([(HI - LO) / 10.0, [0.01 * span]])
    off_b = 0.25 * span
    w0 = time.perf_counter()
    hit_cap = False
    with Timer() as tm:
        pts = LO + (HI - LO) * qmc.LatinHypercube(d=6, seed=seed).random(n_lhs)
        screen = []
        for u in pts:
            if time.perf_counter() - w0 > cap_s:
                hit_cap = True
                break
            c, off = sse_offset(m.q(to_params(u)), y)
            screen.append((c, off, u))
        n_screen = m.n_sim
        screen.sort(key=lambda r: r[0])
        # the best n_starts points at least 0.1 of the range apart (in each coordinate's range units)
        chosen = []
        for c, off, u in screen:
            if not np.isfinite(c):
                continue
            if all(np.max(np.abs((u - v) / (HI - LO))) > 0.1 for _, _, v in chosen):
                chosen.append((c, off, u))
            if len(chosen) == n_starts:
                break
        runs = []
        best = dict(cost=np.inf, x=None)
        for c0, off0, u0 in chosen:
            if hit_cap or time.perf_counter() - w0 > cap_s:
                hit_cap = True
                break
            n0 = m.n_sim
            seen = dict(cost=np.inf, x=None)

            def res(x):
                if m.n_sim - n0 >= max_sims or time.perf_counter() - w0 > cap_s:
                    raise Budget
                qm = m.q(to_params(x))
                if qm is None:
                    return np.full(y.shape, 1e3)
                r = (qm + x[6] - y) / span
                cc = float(r @ r)
                if cc < seen["cost"]:
                    seen.update(cost=cc, x=np.array(x))
                return r

            x0 = np.concatenate([np.clip(u0, LO + 1e-9, HI - 1e-9), [np.clip(off0, -off_b + 1e-9, off_b - 1e-9)]])
            lb = np.concatenate([LO, [-off_b]])
            ub = np.concatenate([HI, [off_b]])
            try:
                out = least_squares(res, x0, method="trf", jac="2-point", diff_step=diff_step, x_scale=x_scale,
                                    bounds=(lb, ub), max_nfev=10 ** 6)
                stop, nfev, msg = out.status, out.nfev, out.message
            except Budget:
                stop, nfev, msg = "budget", None, "stopped by the budget (best point seen kept)"
                if time.perf_counter() - w0 > cap_s:
                    hit_cap = True
            x = seen["x"]
            cost = seen["cost"] * span ** 2
            runs.append(dict(start_sse=c0, sse=cost, sims=m.n_sim - n0, status=stop, message=msg, nfev=nfev, x=x))
            if cost < best["cost"]:
                best = dict(cost=cost, x=x)
    if best["x"] is None:  # no local run finished a step: the best screened point
        c, off, u = screen[0]
        best = dict(cost=c, x=np.concatenate([u, [off]]))
    return dict(cpu=tm.cpu, wall=tm.wall, values=to_params(best["x"]), offset=float(best["x"][6]),
                sse=float(best["cost"]), n_sim=m.n_sim, n_screen=n_screen, runs=runs, hit_cap=hit_cap,
                diff_step=diff_step, n_local=len(runs))


def valvejax_fit(path):
    log = vj.read_log(path)
    out = {}
    for key in ("cold", "warm"):
        with Timer() as tm:
            res = vj.fit_many(vj.thesis(), [log], NAMES)[0]
        out[key] = dict(cpu=tm.cpu, wall=tm.wall)
    if isinstance(res, Exception):
        raise res
    out.update(res=res, values={k: float(res.values[k]) for k in NAMES}, log=log)
    return out


def one(seed, duration, args, tmp):
    case0 = R.random_identification_case(seed)
    case = dataclasses.replace(case0, knots=R.thesis_exp_knots(duration, 12.0), protocol="thesis_exp", fs=1000.0,
                               dither=None)
    lgd = R.make_log(case)
    path = R.write_csv(os.path.join(tmp, f"bench_{seed}.csv"), lgd)
    t, y = np.asarray(lgd["t"]), np.asarray(lgd["q"])
    truth = {k: float(case.params[k]) for k in NAMES}
    tight = RefModel(case, t, case.integration_rtol())
    floor, off_truth = sse_offset(tight.q(truth), y)
    rtol, tried = choose_rtol(case, t, y)
    print(f"seed {seed}: {duration:g} s, {case.drive} drive, log current {case.log_current}, noise "
          f"{case.noise_pct:.3g} %; SciPy rtol {rtol:g}", flush=True)
    v = valvejax_fit(path)
    r = v["res"]
    print(f"  valvejax: {r.status}, cold {v['cold']['cpu']:.1f} s CPU, warm {v['warm']['cpu']:.1f} s CPU", flush=True)
    s = scipy_fit(case, t, y, rtol, args.n_lhs, args.n_starts, args.max_sims, args.cap_s, seed)
    print(f"  SciPy: {s['cpu']:.1f} s CPU, {s['n_sim']} simulations, cap hit {s['hit_cap']}", flush=True)
    # both estimates in the same yardstick: the reference at its tight rtol, optimal offset
    v["sse_ref"] = sse_offset(tight.q(v["values"]), y)[0]
    s["sse_ref"] = sse_offset(tight.q(s["values"]), y)[0]
    return dict(seed=seed, duration=duration, case=case, truth=truth, floor=floor, off_truth=off_truth,
                rtol=rtol, tried=tried, vj=v, sp=s, n=len(t), noise_std=lgd["noise_std"])


def rel(a, b):
    return (a - b) / b


def report(rows, args, total_s):
    L = []
    L.append("# Identification speed: valvejax vs SciPy, end to end (issue 12)")
    L.append("")
    L.append(f"Run {datetime.datetime.now().strftime('%Y-%m-%d %H:%M')}: `python "
             f"experiments/bench_identify.py {' '.join(sys.argv[1:])}`; total {total_s / 60:.1f} min. Machine: "
             f"{platform.machine()} CPU, {os.cpu_count()} cores, shared with other jobs; CPU affinity "
             f"{sorted(os.sched_getaffinity(0))}, niceness {os.nice(0)}. jax {vj._jax.__version__}, scipy "
             f"{scipy.__version__}, numpy {np.__version__}, Python {platform.python_version()}.")
    L.append("")
    L.append("**Logs.** `tests/reference.py` (independent simulator), `random_identification_case(seed)` with the "
             "protocol replaced: `dataclasses.replace(case, knots=thesis_exp_knots(D, 12.0), protocol='thesis_exp', "
             "fs=1000.0, dither=None)`; friction, noise, output offset and drive of the random case kept; simulated "
             "at the reference's tight default (odeint rtol 1e-12), written as CSV, read with `vj.read_log`.")
    L.append("")
    L.append("**valvejax.** `vj.fit_many(vj.thesis(), [log], vj.LUGRE)[0]` = the CLI default (`valvejax identify "
             "LOG`: guess, start scan, staged LM, restarts, one output offset), from the thesis preset. Cold = first "
             "call (compilation included), warm = a second call on the same log.")
    L.append("")
    L.append(f"**SciPy.** `least_squares(method='trf', jac='2-point', diff_step=max(1e-3, sqrt(rtol)), x_scale=range/10 "
             f"(offset: 1 % of span))` on `R.simulate_valve(..., method='odeint')` in coordinates log Fc, log(Fs/Fc), "
             f"log vs, log sigma0, log sigma1, log sigma2 plus one output offset (+-25 % of span), bounds Fc 0.02-0.5 N, "
             f"Fs/Fc 1.05-3, vs 1e-5-1e-3 m/s, sigma0 1e4-1e6 N/m, sigma1 10-1e4 N s/m, sigma2 1e-3-10 N s/m; "
             f"residual (model + offset - measured) / span. rtol: the loosest of {', '.join(f'{x:g}' for x in RTOL_LADDER)} "
             f"whose SSE at the truth is within 1 % of the tight one's (chosen per log, on the truth, not timed; the ladder "
             f"starts at 1e-6 because a trial at rtol 1e-4, which passes that test, let the fit exploit the solver "
             f"error: own-model SSE 32.5 vs 40.5 re-simulated at 1e-12, floor 29.5, seed 200, 10 s). "
             f"Global strategy: Latin hypercube of {args.n_lhs} points over the range (offset profiled: mean "
             f"residual), then least_squares from the best {args.n_starts} points at least 0.1 range apart, the "
             f"lowest cost kept. Budget: {args.max_sims} simulations per start (Jacobian columns included), "
             f"{args.cap_s:g} s wall per log in all.")
    L.append("")
    L.append("**Difference in what each tool is given.** SciPy's model is driven exactly as the log was made (the "
             "reference's drive from the command's knots, drive type known, no current noise): it knows the "
             "command. valvejax reads the command / measured current from the CSV (the current noisy, or absent on "
             "a voltage-driven log without the `i` column) and uses its own model and integrator. Neither starts at "
             "the truth. SSE are on the measured output (L/min^2); 'SSE (ref.)' re-simulates each estimate with the "
             "reference at rtol 1e-12 and the optimal offset, the same yardstick as the noise floor (the truth).")
    L.append("")
    L.append("## Per log")
    L.append("")
    L.append("| seed | log | tool | CPU s (valvejax warm) | wall s | cold CPU / wall s | Fc | Fs | vs | sigma0 | sigma1 | sigma2 "
             "| SSE own | SSE (ref.) | floor (truth) | SSE (ref.) / floor | notes |")
    L.append("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        c, v, s = r["case"], r["vj"], r["sp"]
        lg = f"{r['duration']:g} s, {c.drive}{' + i' if c.log_current else ', no i'}, noise {c.noise_pct:.2g} %"
        res = v["res"]
        errs = " | ".join(f"{100 * rel(v['values'][k], r['truth'][k]):+.1f} %" for k in NAMES)
        L.append(f"| {r['seed']} | {lg} | valvejax | {v['warm']['cpu']:.1f} | {v['warm']['wall']:.1f} | "
                 f"{v['cold']['cpu']:.1f} / {v['cold']['wall']:.1f} | {errs} | {res.cost:.4g} | {v['sse_ref']:.4g} | "
                 f"{r['floor']:.4g} | {v['sse_ref'] / r['floor']:.3f} | {res.status} ({res.status_reason}); "
                 f"noise_ratio {res.noise_ratio:.3g}; {res.n_iter} it, {res.n_starts} starts |")
        errs = " | ".join(f"{100 * rel(s['values'][k], r['truth'][k]):+.1f} %" for k in NAMES)
        n_budget = sum(1 for q in s["runs"] if q["status"] == "budget")
        note = (f"rtol {r['rtol']:g}, diff_step {s['diff_step']:.2g}; {s['n_sim']} sims ({s['n_screen']} screen); "
                f"{s['n_local']} local runs" + (f", {n_budget} stopped by the per-start budget" if n_budget else "")
                + ("; **wall cap hit**" if s["hit_cap"] else ""))
        L.append(f"| {r['seed']} | {lg} | SciPy | {s['cpu']:.1f} | {s['wall']:.1f} | (no compile) | {errs} | "
                 f"{s['sse']:.4g} | {s['sse_ref']:.4g} | {r['floor']:.4g} | {s['sse_ref'] / r['floor']:.3f} | {note} |")
        L.append(f"| {r['seed']} | | SciPy / valvejax | {s['cpu'] / v['warm']['cpu']:.2f}x | "
                 f"{s['wall'] / v['warm']['wall']:.2f}x | {s['cpu'] / v['cold']['cpu']:.2f}x / "
                 f"{s['wall'] / v['cold']['wall']:.2f}x (vs cold) | | | | | | | | | | | |")
    L.append("")
    L.append("Parameter columns: relative error of the estimate vs the truth (`case.params`).")
    L.append("")
    L.append("Truth and SciPy's rtol choice:")
    L.append("")
    L.append("| seed | Fc | Fs | vs | sigma0 | sigma1 | sigma2 | rtol tried: SSE / tight - 1 (CPU s per simulation) |")
    L.append("|---|---|---|---|---|---|---|---|")
    for r in rows:
        tr = "; ".join(f"{rt:g}: {d:+.2g} ({cp:.3f} s)" for rt, d, cp in r["tried"])
        L.append(f"| {r['seed']} | " + " | ".join(f"{r['truth'][k]:.4g}" for k in NAMES) + f" | {tr} |")
    L.append("")
    L.append("SciPy local runs (start SSE -> final SSE, simulations, stop):")
    L.append("")
    for r in rows:
        L.append(f"- seed {r['seed']}: " + "; ".join(
            f"{q['start_sse']:.4g} -> {q['sse']:.4g} ({q['sims']} sims, {q['status']})" for q in r["sp"]["runs"]))
    L.append("")
    # summary
    med = lambda xs: float(np.median(xs))  # noqa: E731
    vw = [r["vj"]["warm"]["cpu"] for r in rows]
    vc = [r["vj"]["cold"]["cpu"] for r in rows]
    sc = [r["sp"]["cpu"] for r in rows]
    ratio_w = [s / v for s, v in zip(sc, vw)]
    ratio_c = [s / v for s, v in zip(sc, vc)]
    qv = [r["vj"]["sse_ref"] / r["floor"] for r in rows]
    qs = [r["sp"]["sse_ref"] / r["floor"] for r in rows]
    ev = [max(abs(rel(r["vj"]["values"][k], r["truth"][k])) for k in NAMES) for r in rows]
    es = [max(abs(rel(r["sp"]["values"][k], r["truth"][k])) for k in NAMES) for r in rows]
    L.append("## Summary (medians over the logs)")
    L.append("")
    L.append("| measure | valvejax | SciPy | SciPy / valvejax |")
    L.append("|---|---|---|---|")
    L.append(f"| CPU s (valvejax warm; SciPy has no compilation) | {med(vw):.1f} | {med(sc):.1f} | {med(ratio_w):.2f}x |")
    L.append(f"| CPU s (valvejax cold, incl. compilation) | {med(vc):.1f} | {med(sc):.1f} | {med(ratio_c):.2f}x |")
    L.append(f"| SSE (ref.) / noise floor | {med(qv):.3f} | {med(qs):.3f} | |")
    L.append(f"| largest relative parameter error | {100 * med(ev):.1f} % | {100 * med(es):.1f} % | |")
    L.append(f"| logs where SciPy hit the wall cap | | {sum(r['sp']['hit_cap'] for r in rows)} / {len(rows)} | |")
    L.append("")
    n_cap = sum(r["sp"]["hit_cap"] for r in rows)
    faster = "faster" if med(ratio_w) > 1 else "slower"
    L.append("## Reading")
    L.append("")
    L.append(
        f"Over {len(rows)} log(s), SciPy's global strategy took a median {med(ratio_w):.2f}x valvejax's warm CPU time "
        f"({med(ratio_c):.2f}x its cold time, compilation included): warm, valvejax is {faster} end to end here. "
        f"Fit quality on the common yardstick (reference re-simulation, SSE / noise floor, median): valvejax "
        f"{med(qv):.3f}, SciPy {med(qs):.3f}; median largest relative parameter error valvejax {100 * med(ev):.1f} %, "
        f"SciPy {100 * med(es):.1f} %. Logs fitted to within 1 % of the noise floor: valvejax "
        f"{sum(q <= 1.01 for q in qv)} / {len(rows)}, SciPy {sum(q <= 1.01 for q in qs)} / {len(rows)}; the parameter "
        f"errors are large for both where the log does not determine a parameter (the SSE is at the floor while "
        f"vs, sigma1 or sigma2 are far off). "
        + (f"SciPy hit its wall cap on {n_cap} log(s), so its time there is the cap, not a converged fit. " if n_cap
           else "SciPy stayed within its wall cap on every log. ")
        + "SciPy has the advantage of the exact drive and of the data-generating model itself; valvejax fits "
        "its own implementation of the same equations, driven by the logged signals. One core, shared machine: the times "
        "carry the load of other jobs.")
    return "\n".join(L)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[200, 201, 202])
    ap.add_argument("--durations", type=float, nargs="+", default=[10.0, 30.0, 30.0])
    ap.add_argument("--n-lhs", type=int, default=512)
    ap.add_argument("--n-starts", type=int, default=8)
    ap.add_argument("--max-sims", type=int, default=500)
    ap.add_argument("--cap-s", type=float, default=300.0)
    ap.add_argument("--quick", action="store_true", help="one 10 s log, 48 LHS points, 2 SciPy starts")
    ap.add_argument("--out", default=os.path.join(HERE, "results", "bench_identify.md"))
    args = ap.parse_args()
    if args.quick:
        args.seeds, args.durations, args.n_lhs, args.n_starts, args.max_sims, args.cap_s = \
            args.seeds[:1], [10.0], 48, 2, 200, 60.0
    durs = (list(args.durations) * len(args.seeds))[:len(args.seeds)] if len(args.durations) < len(args.seeds) \
        else list(args.durations)[:len(args.seeds)]
    w0 = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        rows = [one(s, d, args, tmp) for s, d in zip(args.seeds, durs)]
    text = report(rows, args, time.perf_counter() - w0)
    print(text)
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    tmpf = args.out + ".tmp"
    with open(tmpf, "w") as fh:
        fh.write(text + "\n")
    os.replace(tmpf, args.out)


if __name__ == "__main__":
    main()
