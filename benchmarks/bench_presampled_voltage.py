"""Benchmark: a voltage-driven log without a current column, its voltage presampled before the RK4 loop
(`rk4.presampled`, the default since 2026-12-25) beside the loop that looks the log's voltage up at every
stage (`rk4._rk4_direct`, the path before), side by side in one process.

    taskset -c 0 python benchmarks/bench_presampled_voltage.py [--rounds 5] [--no-fit] [--no-diagnose]

1. The fit's residual and forward-mode Jacobian (`problem.residual_and_jacobian`, jitted) in (Fc, Fs) and
   in the six LuGre parameters: `tests/reference.py`'s random case 201 as thesis-exp 30 s at 1 kHz without
   dither, and the same with the case's dither in the voltage (the fit's RK4 then takes 40 steps per dither
   period). Warm medians of `--rounds` rounds, the two paths alternated; the outputs' largest differences.
2. End to end: `vj.fit_many(vj.thesis(), [log], vj.LUGRE)` (the CLI default) on the 30 s log without
   dither, each path cold then warm; estimates and costs compared.
3. `vj.diagnose(vj.thesis(), [log])` (the CLI default) on a blind log of `experiments/diagnose_blind.py`
   (`random_diagnosis_case(5, "coil_drift")`: a 4.7 s fast ramp at 1 kHz, voltage-driven, no current
   column), a first diagnosis with the new path, then each path once; switching the path clears JAX's
   caches (`use`), so every one of these times includes its compilations (no persistent cache here).

Writes benchmarks/results/bench_presampled_voltage.md.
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
from _timing import timed

from valvejax._cli.fleet import use_one_thread_xla
from valvejax._data.io import write_text_atomic

use_one_thread_xla()

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

import valvejax as vj  # noqa: E402
from valvejax._fit.problem import make_problem, residual_and_jacobian  # noqa: E402
from valvejax._solve import rk4  # noqa: E402

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.join(HERE, "..", "tests"))
import reference as R  # noqa: E402

PRESAMPLED = rk4.presampled


def in_loop(drive):
    """The path before: only current drives presampled."""
    return drive.current_driven


PATHS = (("in the loop", in_loop), ("presampled", PRESAMPLED))


def use(path_fn):
    """Select the path; the compiled programs are dropped (the package's inner `filter_jit`s would otherwise
    serve the programs traced with the other path)."""
    if rk4.presampled is not path_fn:
        rk4.presampled = path_fn
        jax.clear_caches()


def compiled(log, names, path_fn):
    use(path_fn)
    valve = vj.thesis()
    prob = make_problem(valve, [log], names, offsets=True)
    th = jnp.asarray(np.concatenate([prob.transform.to_theta([float(vj.get_param(valve, n)) for n in names]),
                                     [0.0]]))
    fr = jax.jit(lambda t: residual_and_jacobian(prob, t)[0]).lower(th).compile()
    fj = jax.jit(lambda t: residual_and_jacobian(prob, t)).lower(th).compile()
    use(PRESAMPLED)
    return fr, fj, th


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--no-fit", action="store_true")
    ap.add_argument("--no-diagnose", action="store_true")
    ap.add_argument("--out", default=os.path.join(HERE, "results", "bench_presampled_voltage.md"))
    a = ap.parse_args()
    t_start = time.time()
    lines = ["# A voltage log's drive presampled before the RK4 loop (`rk4.presampled`)", "",
             f"Run {datetime.datetime.now():%Y-%m-%d %H:%M}: `python benchmarks/bench_presampled_voltage.py "
             f"--rounds {a.rounds}`. Machine: {platform.machine()}, {os.cpu_count()} cores (shared), affinity "
             f"{sorted(os.sched_getaffinity(0))}; XLA single-threaded. 'in the loop': the log's voltage looked up "
             "at every RK4 stage (`rk4._rk4_direct`, the path before); 'presampled': sampled at every stage time "
             "beforehand, vectorised, and scanned as rows (`rk4._rk4_presampled`, as current drives were). "
             "Logs: `tests/reference.py`'s random case 201 (voltage-driven, no current column) as thesis-exp "
             "30 s at 1 kHz.", "",
             "## 1. The fit's residual and Jacobian", "",
             "| log | parameters | path | residual (ms) | Jacobian (ms) | residual speed-up | Jacobian speed-up "
             "| largest output difference / span | largest Jacobian difference / its largest entry |",
             "|---|---|---|---|---|---|---|---|---|"]
    with tempfile.TemporaryDirectory() as tmp:
        c0 = R.random_identification_case(201)
        base_case = dataclasses.replace(c0, knots=R.thesis_exp_knots(30.0, 12.0), protocol="thesis_exp",
                                        fs=1000.0, drive="voltage", log_current=False)
        cases = {"30 s, no dither": dataclasses.replace(base_case, dither=None),
                 "30 s, dither": dataclasses.replace(base_case, dither=c0.dither or (2.0, 150.0, 0.0))}
        logs = {}
        for label, case in cases.items():
            d = R.make_log(case)
            logs[label] = (vj.read_log(R.write_csv(os.path.join(tmp, f"v_{len(logs)}.csv"), d)), float(d["span"]))
        for label, (log, span) in logs.items():
            for names in (("Fc", "Fs"), vj.LUGRE):
                progs = {k: compiled(log, names, f) for k, f in PATHS}
                t = {k: ([], []) for k, _ in PATHS}
                out = {}
                for _ in range(a.rounds):
                    for k, _f in PATHS:
                        fr, fj, th = progs[k]
                        dr, r = timed(fr, th)
                        dj, rj = timed(fj, th)
                        t[k][0].append(dr)
                        t[k][1].append(dj)
                        out[k] = (np.asarray(r), np.asarray(rj[1]))
                b = "in the loop"
                for k, _f in PATHS:
                    dq = float(np.max(np.abs(out[k][0] - out[b][0])))  # residuals are (model - measured) / span
                    dJ = float(np.max(np.abs(out[k][1] - out[b][1])) / np.max(np.abs(out[b][1])))
                    rs, js = np.median(t[k][0]), np.median(t[k][1])
                    lines.append(f"| {label} | {len(names)} | {k} | {1e3 * rs:.1f} | {1e3 * js:.1f} | "
                                 f"{np.median(t[b][0]) / rs:.2f}x | {np.median(t[b][1]) / js:.2f}x | {dq:.1e} | "
                                 f"{dJ:.1e} |")
                    print(lines[-1], flush=True)
        if not a.no_fit:
            log = logs["30 s, no dither"][0]
            lines += ["", "## 2. End to end: `fit_many(thesis, [log], LUGRE)` on the 30 s log without dither", "",
                      "| path | cold (s) | warm (s) | status | cost / noise floor | Fc | Fs | vs | sigma0 | sigma1 "
                      "| sigma2 |", "|---|---|---|---|---|---|---|---|---|---|---|"]
            res = {}
            for k, f in PATHS:
                use(f)
                dc, _ = timed(lambda: vj.fit_many(vj.thesis(), [log], vj.LUGRE)[0])
                dw, r = timed(lambda: vj.fit_many(vj.thesis(), [log], vj.LUGRE)[0])
                use(PRESAMPLED)
                res[k] = r
                vals = " | ".join(f"{float(r.values[n]):.5g}" for n in vj.LUGRE)
                lines.append(f"| {k} | {dc:.1f} | {dw:.1f} | {r.status} | {float(r.noise_ratio):.4f} | {vals} |")
                print(lines[-1], flush=True)
            rel = {n: abs(float(res["presampled"].values[n]) / float(res["in the loop"].values[n]) - 1)
                   for n in vj.LUGRE}
            lines.append("\nLargest relative difference between the two estimates: " + ", ".join(
                f"{n} {100 * v:.2g} %" for n, v in rel.items()) + "; the truth: " + ", ".join(
                f"{n} {float(c0.params[n]):.4g}" for n in vj.LUGRE) + ".")
        if not a.no_diagnose:
            case = R.random_diagnosis_case(5, "coil_drift")
            path = R.write_csv(os.path.join(tmp, "blind_coil_drift_005.csv"), R.make_log(case))
            log = vj.read_log(path)
            lines += ["", f"## 3. `diagnose(thesis, [log])` on a blind log ({case.protocol}, {case.duration:.1f} s at "
                      f"{case.fs:g} Hz, coil_drift at {case.strength:.3g})", "",
                      "Every time includes the diagnosis's compilations (switching the path clears JAX's "
                      "caches; no persistent cache).", "",
                      "| path | time (s) | leader | verdict | verdict kind |", "|---|---|---|---|---|"]
            d0, _ = timed(lambda: vj.diagnose(vj.thesis(), [log]))
            lines.append(f"| presampled, the first call | {d0:.1f} | | | |")
            for k, f in PATHS:
                use(f)
                d, dg = timed(lambda: vj.diagnose(vj.thesis(), [log]))
                use(PRESAMPLED)
                leader = dg.ranking[0]['effect'] if dg.ranking else '-'
                lines.append(f"| {k} | {d:.1f} | {leader} | {dg.verdict} | "
                             f"{dg.verdict_kind} |")
                print(lines[-1], flush=True)
    lines.append(f"\nTotal {(time.time() - t_start) / 60:.1f} min.")
    write_text_atomic(a.out, "\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
