"""Benchmark: valvejax identification (LM in one jit, forward-mode Jacobians) vs SciPy
(`least_squares` + `solve_ivp` + 2-point finite-difference Jacobian) on the same logs,
parameters and start, and batched fitting (`valvejax.vj.fit_many`, vmap over logs)
vs fitting the same logs one by one.

    taskset -c 0 python benchmarks/bench_identify.py [--quick] [--n-batch 20] [--no-long-scipy]

Prints markdown tables and saves them to benchmarks/results/bench_identify.md. Wall-clock
times on this machine; run under `taskset -c 0` for one core.
"""

import argparse
import os
import platform
import time

import numpy as np
from scipy.integrate import solve_ivp
from scipy.optimize import least_squares

import valvejax as vj
from valvejax._data.preprocess import current_spline
from valvejax._data import preprocess as _dprep
from valvejax._fit import starts as _fstarts

HERE = os.path.dirname(os.path.abspath(__file__))
NAMES = ("Fc", "Fs")
TRUTH = {"Fc": 0.12, "Fs": 0.25}


SCIPY_LADDER = (("RK45", 1e-6, (1e-10, 1e-9, 1e-12)), ("RK45", 1e-8, (1e-12, 1e-11, 1e-14)),
                ("DOP853", 1e-8, (1e-12, 1e-11, 1e-14)), ("DOP853", 1e-10, (1e-14, 1e-13, 1e-16)))


def scipy_model(lg, solver=SCIPY_LADDER[0]):
    """The same model in NumPy (current-driven spool + LuGre, thesis eq. 5-7, |v| smoothed as in
    valvejax), `solve_ivp` with `solver` = (method, rtol, atol per state), driven by the same current
    as valvejax: the C2 spline of `_dprep.current_spline` (the fit to the command plus the low-passed
    rest), evaluated from its coefficients. (With np.interp of the same samples instead, the 30 s
    log's model at the truth was 200x the noise: its slow ramps and long holds make the stick-slip
    sequence sensitive to the drive's interpolation.)"""
    p = dict(vj._model.params.THESIS)
    t = np.asarray(lg.t)
    sp = current_spline(lg, np.asarray(lg.i))
    coef, t0, h, n = np.asarray(sp.coef), float(t[0]), float(t[1] - t[0]), t.shape[0]
    eps = float(vj.thesis().friction.eps_v)
    method, rtol, atol = solver

    def current(tt):
        k = min(max(int((tt - t0) / h), 0), n - 2)
        d = tt - t[k]
        c = coef[:, k]
        return ((c[0] * d + c[1]) * d + c[2]) * d + c[3]

    def simulate(vals):
        q = dict(p, **vals)
        m, k, C, a = q["m"], q["k"], q["C"], q["alpha"]
        Fc, Fs, vs, s0, s1, s2 = (q[n] for n in vj.LUGRE)

        def rhs(tt, y):
            x, v, z = y
            g = Fc + (Fs - Fc) * np.exp(-(v / vs) ** 2)
            zd = v - s0 * (np.sqrt(v * v + eps * eps) - eps) * z / g
            F = s0 * z + s1 * zd + s2 * v
            return [v, (a * current(tt) - k * x - C * v - F) / m, zd]

        # valvejax's init_state(i0): spool at x = 0, at rest, bristles relaxed
        sol = solve_ivp(rhs, (t[0], t[-1]), [0.0, 0.0, 0.0], t_eval=t, rtol=rtol, atol=list(atol), method=method)
        if not sol.success:
            return np.full_like(t, np.nan)
        return q["Kq"] * sol.y[0]

    return simulate


def scipy_solver_for(lg):
    """The loosest solver of SCIPY_LADDER whose model reproduces valvejax's at the truth (SSE
    within 1 %): "equal accuracy" (set up on the synthetic truth, not timed)."""
    target = sse_valvejax(lg, TRUTH)
    tried = []
    for sv in SCIPY_LADDER:
        e = float(np.sum((scipy_model(lg, sv)(TRUTH) - np.asarray(lg.y)) ** 2))
        tried.append((sv, e))
        if e <= 1.01 * target:
            return sv, tried
    return SCIPY_LADDER[-1], tried


def scipy_fit(lg, start, names=NAMES, max_nfev=100, solver=SCIPY_LADDER[0]):
    span = np.percentile(lg.y, 99.5) - np.percentile(lg.y, 0.5)
    simulate = scipy_model(lg, solver)
    n_sim = [0]

    def res(logp):
        n_sim[0] += 1
        ym = simulate({n: float(np.exp(v)) for n, v in zip(names, logp)})
        return (ym - lg.y) / span

    # diff_step 1e-3 (relative): the default (~1.5e-8) differentiates the adaptive solver's error
    # control noise and stops at the start (measured: 9 nfev, no progress)
    with Timer() as tm:
        out = least_squares(res, np.log([start[n] for n in names]), method="trf", jac="2-point",
                            max_nfev=max_nfev, diff_step=1e-3)
    vals = {n: float(np.exp(v)) for n, v in zip(names, out.x)}
    return dict(time=tm.wall, cpu=tm.cpu, values=vals, sse=float(np.sum((out.fun * span) ** 2)), nfev=out.nfev,
                n_sim=n_sim[0], status=out.status, message=out.message)


class Timer:
    """Wall-clock and CPU time (this process, all threads) of a block. On this shared machine the
    CPU time of a run pinned to one core is the better measure of the work done."""

    def __enter__(self):
        self.w0, self.c0 = time.perf_counter(), time.process_time()
        return self

    def __exit__(self, *exc):
        self.wall, self.cpu = time.perf_counter() - self.w0, time.process_time() - self.c0


def sse_valvejax(lg, vals):
    """Sum of squared output errors of valvejax's model (the fit's solver) at `vals`."""

    v = vj.set_params(vj.thesis(), vals)
    q = np.asarray(vj.simulate_log(v, lg, method=vj.STEP_POLICY.for_fit(lg.fs, lg.dither_hz)).q)
    return float(np.sum((q - np.asarray(lg.y)) ** 2))


def fit_pct(lg, sse):
    y = np.asarray(lg.y)
    return 100.0 * (1.0 - np.sqrt(sse) / np.linalg.norm(y - y.mean()))


def single(scale, n_warm, run_scipy, scipy_from_scan=False):
    lg = vj.synthetic_log(vj.set_params(vj.thesis(), TRUTH), vj.thesis_exp(scale=scale), fs=1000.0,
                          noise_i_A=2e-5, noise_y=0.03, seed=1, path=f"thesis-exp-{scale}")
    start = _fstarts.initial_guess(vj.thesis(), [lg], NAMES)
    walls, cpus = [], []
    for _ in range(1 + n_warm):
        with Timer() as tm:
            res = vj.fit(vj.thesis(), lg, NAMES, multistart=0, offsets=False)
        walls.append(tm.wall)
        cpus.append(tm.cpu)
    out = {"log": lg, "start": start, "vj": res, "vj_cold": walls[0], "vj_warm": float(np.median(walls[1:])),
           "vj_cold_cpu": cpus[0], "vj_warm_cpu": float(np.median(cpus[1:])), "vj_sse_own": sse_valvejax(lg, res.values),
           "sse_truth": sse_valvejax(lg, TRUTH), "sse_noise": float(lg.n * 0.03 ** 2)}
    with Timer() as tsc:
        scanned, info = _fstarts.scan_starts(vj.thesis(), [lg], NAMES, start, offsets=False, pad=True)  # (as `vj.fit` scans)
    out["scan"] = dict(cpu=tsc.cpu, wall=tsc.wall, start=scanned[0], n_sim=info.get("n_sim", 0))
    # valvejax's LM from the scanned start (no guess, no scan): the start SciPy also gets below
    # (with and without the drive-noise covariance in alternation, so that both see the same host speed)
    v0 = vj.set_params(vj.thesis(), scanned[0])
    tms = {False: [], True: []}
    for k in range(1 + max(n_warm, 3)):
        for dn in (False, True):
            with Timer() as tm:
                r0 = vj.fit(v0, lg, NAMES, multistart=0, offsets=False, guess=False, scan=False, drive_noise=dn)
            if k:  # the first round compiles
                tms[dn].append((tm.wall, tm.cpu))
            out["vj_scan_dn" if dn else "vj_scan"] = dict(res=r0, sse=sse_valvejax(lg, r0.values))
    for dn, w in tms.items():
        out["vj_scan_dn" if dn else "vj_scan"].update(wall=float(np.median([a for a, _ in w])),
                                                      cpu=float(np.median([b for _, b in w])))
    if run_scipy:
        solver, tried = scipy_solver_for(lg)
        out["scipy_solver"], out["scipy_tried"] = solver, tried
        sp = scipy_fit(lg, start, solver=solver)
        sp["sse_vj_model"] = sse_valvejax(lg, sp["values"])
        sim = scipy_model(lg, solver)
        sp["vj_params_sse_scipy_model"] = float(np.sum((sim(res.values) - np.asarray(lg.y)) ** 2))
        out["scipy"] = sp
        if scipy_from_scan:  # SciPy's LM engine from valvejax's scanned start (the scan's value apart)
            s2 = scipy_fit(lg, scanned[0], solver=solver)
            s2["sse_vj_model"] = sse_valvejax(lg, s2["values"])
            out["scipy_scan"] = s2
    return out


def batched(n, scale, fs, n_fit, unbatched=True):
    logs = []
    for s in range(n):
        tr = {"Fc": 0.10 + 0.04 * (s % 5) / 4, "Fs": 0.22 + 0.06 * (s % 4) / 3}
        logs.append(vj.synthetic_log(vj.set_params(vj.thesis(), tr), vj.thesis_exp(scale=scale), fs=fs,
                                     noise_i_A=2e-5, noise_y=0.03, seed=100 + s, path=f"log{s:03d}"))
    with Timer() as c:
        rb = vj.fit_many(vj.thesis(), logs, NAMES, multistart=0)
    with Timer() as w:
        rb = vj.fit_many(vj.thesis(), logs, NAMES, multistart=0)
    if unbatched:
        vj.fit_many(vj.thesis(), logs[:1], NAMES, multistart=0, batch=False)  # compile the unbatched solve
        with Timer() as u:
            ru = vj.fit_many(vj.thesis(), logs, NAMES, multistart=0, batch=False)
    else:
        u, ru = Timer(), rb
        u.cpu = u.wall = float("nan")
    vj.fit(vj.thesis(), logs[0], NAMES, multistart=0)  # compile vj.fit's solve for the first log
    with Timer() as s:
        [vj.fit(vj.thesis(), lg, NAMES, multistart=0) for lg in logs[1:n_fit + 1]]
    tb_cold, tb, tu, ts = c.cpu, w.cpu, u.cpu, s.cpu * n / n_fit
    wb_cold, wb, wu, ws = c.wall, w.wall, u.wall, s.wall * n / n_fit
    dfc = [abs(a.values["Fc"] - b.values["Fc"]) / b.values["Fc"] for a, b in zip(rb, ru)]
    dfs = [abs(a.values["Fs"] - b.values["Fs"]) / b.values["Fs"] for a, b in zip(rb, ru)]
    return dict(n=n, n_fit=n_fit, duration=logs[0].duration, fs=fs, tb_cold=tb_cold, tb=tb, ts=ts, tu=tu,
                wb_cold=wb_cold, wb=wb, wu=wu, ws=ws,
                fit_b=float(np.mean([r.fit_pct[0] for r in rb])), fit_u=float(np.mean([r.fit_pct[0] for r in ru])),
                conv_b=sum(r.converged for r in rb), conv_u=sum(r.converged for r in ru),
                it_b=int(sum(r.n_iter for r in rb)), it_u=int(sum(r.n_iter for r in ru)),
                dfc=float(np.max(dfc)), dfs=float(np.max(dfs)))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true", help="6 s log only, batch of 4")
    ap.add_argument("--n-batch", type=int, default=20)
    ap.add_argument("--no-long-scipy", action="store_true", help="skip SciPy on the 30 s log (minutes)")
    ap.add_argument("--no-unbatched", action="store_true", help="batch: skip the one-by-one comparison")
    args = ap.parse_args()
    lines = [f"# bench_identify ({time.strftime('%Y-%m-%d %H:%M')})", "",
             f"Machine: {platform.machine()} CPU, {os.cpu_count()} cores, shared with other agents; "
             f"affinity {sorted(os.sched_getaffinity(0))} (one core = `taskset -c 0`); jax {vj._jax.__version__}, "
             f"{vj._jax.devices()}. Synthetic thesis-exp logs (valve A: Fc {TRUTH['Fc']}, Fs {TRUTH['Fs']} N; "
             "2e-5 A current noise, 0.03 L/min flow noise), fit Fc, Fs from the loop-geometry start "
             "(`_fstarts.initial_guess`) and, for both solvers, from valvejax's scanned start (rows 'from the scanned "
             "start': the same start, where both reach the same minimum), no offsets, multistart=0. valvejax: `vj.fit` (start scan "
             "`_fstarts.scan_starts` at RK4 1 ms, included in its time; own LM, fixed-step RK4 model at 5e-4 s (`STEP_POLICY.for_fit`), "
             "forward-mode Jacobian); SciPy: `least_squares(trf, jac='2-point', diff_step=1e-3)` on `solve_ivp` of the same "
             "equations driven by the same current spline, with the loosest of RK45 rtol 1e-6, 1e-8, DOP853 rtol 1e-8, "
             "1e-10 whose model at the truth is within 1 % of valvejax's SSE (equal accuracy; row 'SciPy's solver'). valvejax times: median of "
             "the warm runs (compile excluded) and the first (cold) call.", ""]
    scales = [0.2] if args.quick else [0.2, 1.0]
    lines += ["## One log, valvejax vs SciPy (same log, parameters, start)", "",
              "| log | method | CPU s | wall s | cold CPU s / wall s | Fc | Fs | iterations / nfev (simulations) "
              "| SSE own model | SSE valvejax model | fit % (valvejax model) | speed-up CPU / wall |",
              "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    singles = {}
    for sc in scales:
        run_sp = not (sc == 1.0 and args.no_long_scipy)
        r = singles[sc] = single(sc, 1 if sc == 1.0 else 3, run_sp, scipy_from_scan=run_sp)
        lg, res = r["log"], r["vj"]
        name = f"{lg.duration:g} s @ 1 kHz ({lg.n} samples)"
        sp = r.get("scipy")
        ratio = f"{sp['cpu'] / r['vj_warm_cpu']:.1f}x / {sp['time'] / r['vj_warm']:.1f}x" if sp else ""
        lines.append(f"| {name} | valvejax | {r['vj_warm_cpu']:.2f} | {r['vj_warm']:.2f} | {r['vj_cold_cpu']:.1f} / "
                     f"{r['vj_cold']:.1f} | {res.values['Fc']:.5f} | {res.values['Fs']:.5f} | {res.n_iter} "
                     f"| {r['vj_sse_own']:.4g} | {r['vj_sse_own']:.4g} | {fit_pct(lg, r['vj_sse_own']):.2f} | {ratio} |")
        if sp:
            lines.append(f"| {name} | SciPy | {sp['cpu']:.2f} | {sp['time']:.2f} | (no compile) "
                         f"| {sp['values']['Fc']:.5f} | {sp['values']['Fs']:.5f} | {sp['nfev']} ({sp['n_sim']}) "
                         f"| {sp['sse']:.4g} | {sp['sse_vj_model']:.4g} | {fit_pct(lg, sp['sse_vj_model']):.2f} | 1 |")
            lines.append(f"| {name} | valvejax's estimate in SciPy's model | | | | | | | "
                         f"{sp['vj_params_sse_scipy_model']:.4g} | | | |")
        s2 = r.get("scipy_scan")
        for key, what in (("vj_scan", "valvejax from the scanned start (LM and Gauss-Newton errors)"),
                          ("vj_scan_dn", "valvejax from the scanned start, + drive-noise covariance (the default)")):
            v = r[key]
            rt = f"{s2['cpu'] / v['cpu']:.1f}x / {s2['time'] / v['wall']:.1f}x" if s2 else ""
            lines.append(f"| {name} | {what} | {v['cpu']:.3f} | {v['wall']:.3f} | | {v['res'].values['Fc']:.5f} "
                         f"| {v['res'].values['Fs']:.5f} | {v['res'].n_iter} | {v['sse']:.4g} | {v['sse']:.4g} "
                         f"| {fit_pct(lg, v['sse']):.2f} | {rt} |")
        if s2:
            lines.append(f"| {name} | SciPy from valvejax's scanned start | {s2['cpu']:.2f} | {s2['time']:.2f} | "
                         f"| {s2['values']['Fc']:.5f} | {s2['values']['Fs']:.5f} | {s2['nfev']} ({s2['n_sim']}) "
                         f"| {s2['sse']:.4g} | {s2['sse_vj_model']:.4g} | {fit_pct(lg, s2['sse_vj_model']):.2f} | 1 |")
        sc_ = r["scan"]
        lines.append(f"| {name} | valvejax's start scan alone (part of the valvejax row) | {sc_['cpu']:.2f} "
                     f"| {sc_['wall']:.2f} | | {sc_['start']['Fc']:.5f} | {sc_['start']['Fs']:.5f} "
                     f"| ({sc_['n_sim']}) | | | | |")
        lines.append(f"| {name} | start | | | | {r['start']['Fc']:.5f} | {r['start']['Fs']:.5f} | | | | | |")
        if "scipy_solver" in r:
            tried = "; ".join(f"{m} rtol {rt:g}: {e:.4g}" for (m, rt, _), e in r["scipy_tried"])
            lines.append(f"| {name} | SciPy's solver: {r['scipy_solver'][0]} rtol {r['scipy_solver'][1]:g} (SSE at the "
                         f"truth, tried: {tried}) | | | | | | | | | | |")
        lines.append(f"| {name} | truth (SSE of the flow noise alone: n x 0.03^2 = {r['sse_noise']:.4g}) | | | "
                     f"| {TRUTH['Fc']:.5f} | {TRUTH['Fs']:.5f} | | | {r['sse_truth']:.4g} | "
                     f"{fit_pct(lg, r['sse_truth']):.2f} | |")
        print("\n".join(lines[-4:]), flush=True)
    nb = 4 if args.quick else args.n_batch
    b = batched(nb, 0.2, 1000.0, min(nb, 3), unbatched=not args.no_unbatched)
    lines += ["", f"## Batch of {b['n']} logs ({b['duration']:g} s @ {b['fs']:g} Hz each, different truths and "
              "noise), `vj.fit_many` (vmap over logs in one jit) vs one by one", "",
              "| method | CPU s | wall s | logs per minute (CPU / wall) | mean fit % | converged | total LM iterations |",
              "|---|---|---|---|---|---|---|",
              f"| fit_many, batched (warm) | {b['tb']:.1f} | {b['wb']:.1f} | {60 * b['n'] / b['tb']:.1f} / "
              f"{60 * b['n'] / b['wb']:.1f} | {b['fit_b']:.3f} | {b['conv_b']}/{b['n']} | {b['it_b']} |",
              f"| fit_many, batched (cold, incl. compile) | {b['tb_cold']:.1f} | {b['wb_cold']:.1f} "
              f"| {60 * b['n'] / b['tb_cold']:.1f} / {60 * b['n'] / b['wb_cold']:.1f} | | | |",
              ] + ([] if args.no_unbatched else [
              f"| fit_many(batch=False): one by one, no recompilation (warm) | {b['tu']:.1f} | {b['wu']:.1f} "
              f"| {60 * b['n'] / b['tu']:.1f} / {60 * b['n'] / b['wu']:.1f} | {b['fit_u']:.3f} "
              f"| {b['conv_u']}/{b['n']} | {b['it_u']} |"]) + [
              f"| vj.fit one by one as it is ({b['n_fit']} logs timed, scaled to {b['n']}) | {b['ts']:.1f} "
              f"| {b['ws']:.1f} | {60 * b['n'] / b['ts']:.1f} / {60 * b['n'] / b['ws']:.1f} | | | |", "",
              ("" if args.no_unbatched else
               f"Batched vs one by one without recompilation: {b['tu'] / b['tb']:.2f}x CPU ({b['wu'] / b['wb']:.2f}x "
               f"wall); largest relative difference of the estimates, batched vs unbatched: Fc {b['dfc']:.2g}, "
               f"Fs {b['dfs']:.2g}. ")
              + f"Batched vs `vj.fit` per log: {b['ts'] / b['tb']:.2f}x CPU ({b['ws'] / b['wb']:.2f}x wall). "
              + ("(One-by-one `fit_many(batch=False)` run skipped: --no-unbatched.) " if args.no_unbatched else "")
              + "All with multistart=0 (no restarts)."]
    lines += ["", "## Targets", "", "| target | measured | met |", "|---|---|---|"]
    for sc, r in singles.items():
        if "scipy_scan" in r:  # the same start for both, where both reach the same minimum
            s2, v, vd = r["scipy_scan"], r["vj_scan"], r["vj_scan_dn"]
            q, qd = s2["cpu"] / v["cpu"], s2["cpu"] / vd["cpu"]
            eq = v["sse"] <= s2["sse_vj_model"] * 1.001
            lines.append(f"| >= 40x faster than SciPy at equal or better error ({r['log'].duration:g} s log, same "
                         f"scanned start) | {q:.1f}x CPU ({qd:.1f}x with the drive-noise covariance, which SciPy's row "
                         f"does not compute), SSE {v['sse']:.4g} vs {s2['sse_vj_model']:.4g} "
                         f"| {'yes' if q >= 40 and eq else 'no'} |")
        if "scipy" in r:
            q = r["scipy"]["cpu"] / r["vj_warm_cpu"]
            eq = r["vj_sse_own"] <= r["scipy"]["sse_vj_model"] * 1.001
            lines.append(f"| end to end from the loop-geometry start ({r['log'].duration:g} s log): valvejax's scan + "
                         f"fit vs SciPy's LM | {q:.1f}x CPU, SSE {r['vj_sse_own']:.4g} vs {r['scipy']['sse_vj_model']:.4g}"
                         f"{'' if eq else ' (SciPy ends in a worse minimum: no equal-error time exists)'} | (reported) |")
    if 1.0 in singles:
        r = singles[1.0]
        lines.append(f"| 30 s log at 1 kHz identified in <= 5 s on one core | {r['vj_warm_cpu']:.1f} s CPU warm "
                     f"({r['vj_warm']:.1f} s wall), {r['vj_cold_cpu']:.1f} s CPU with compilation "
                     f"| {'yes' if r['vj_warm_cpu'] <= 5 else 'no'} |")
    lines.append(f"| logs per minute, batch (timed: {b['n']} logs of {b['duration']:g} s) | "
                 f"{60 * b['n'] / b['tb']:.1f} per CPU-minute warm, {60 * b['n'] / b['tb_cold']:.1f} with "
                 "compilation | (no number set) |")
    text = "\n".join(lines)
    print(text)
    os.makedirs(os.path.join(HERE, "results"), exist_ok=True)
    tmp = os.path.join(HERE, "results", ".bench_identify.md.tmp")
    with open(tmp, "w") as fh:
        fh.write(text + "\n")
    os.replace(tmp, os.path.join(HERE, "results", "bench_identify.md"))


if __name__ == "__main__":
    main()
