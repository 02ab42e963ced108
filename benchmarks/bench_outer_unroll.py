"""Benchmark: the fixed-step RK4's outer loop over output samples unrolled (`rk4.OUTER_UNROLL`, the
`unroll` of its `lax.scan`) at 1, 2 and 4 samples per iteration, side by side in one process: compile
time and warm run time of the fit's residual and of its forward-mode Jacobian (`problem.residual_and_jacobian`,
jitted) in (Fc, Fs) and in the six LuGre parameters, on 30 s reference logs at 1 kHz, one voltage-driven
without a current column (the drive evaluated in the loop) and one current-driven (presampled); the
outputs compared bit for bit.

    taskset -c 0 python benchmarks/bench_outer_unroll.py [--rounds 5]

Writes benchmarks/results/bench_outer_unroll.md.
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

from valvejax._cli.fleet import use_one_thread_xla

use_one_thread_xla()

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

import valvejax as vj  # noqa: E402
from valvejax._fit.problem import make_problem, residual_and_jacobian  # noqa: E402
from valvejax._solve import rk4  # noqa: E402

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.join(HERE, "..", "tests"))
import reference as R  # noqa: E402

UNROLLS = (1, 2, 4)


def programs(log, names, unroll):
    """(residual fn, jacobian fn, theta, compile s of each) with `rk4.OUTER_UNROLL = unroll` at trace time."""
    rk4.OUTER_UNROLL = unroll
    jax.clear_caches()  # (the package's inner `filter_jit`s would otherwise serve programs traced at another unroll)
    valve = vj.thesis()
    prob = make_problem(valve, [log], names, offsets=True)
    th = jnp.asarray(np.concatenate([prob.transform.to_theta([float(vj.get_param(valve, n)) for n in names]),
                                     [0.0]]))
    fr = jax.jit(lambda t: residual_and_jacobian(prob, t)[0]).lower(th).compile
    t0 = time.perf_counter()
    fr = fr()
    c_r = time.perf_counter() - t0
    fj = jax.jit(lambda t: residual_and_jacobian(prob, t)).lower(th).compile
    t0 = time.perf_counter()
    fj = fj()
    c_j = time.perf_counter() - t0
    rk4.OUTER_UNROLL = 1
    jax.clear_caches()
    return fr, fj, th, c_r, c_j


def timed(f, th):
    t0 = time.perf_counter()
    out = jax.block_until_ready(f(th))
    return time.perf_counter() - t0, out


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--out", default=os.path.join(HERE, "results", "bench_outer_unroll.md"))
    a = ap.parse_args()
    t_start = time.time()
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for seed, drive, log_current in ((201, "voltage", False), (202, "current", True)):
            c0 = R.random_identification_case(seed)
            case = dataclasses.replace(c0, knots=R.thesis_exp_knots(30.0, 12.0), protocol="thesis_exp", fs=1000.0,
                                       dither=None, drive=drive, log_current=log_current)
            log = vj.read_log(R.write_csv(os.path.join(tmp, f"u_{seed}.csv"), R.make_log(case)))
            for names in (("Fc", "Fs"), vj.LUGRE):
                progs = {u: programs(log, names, u) for u in UNROLLS}
                t = {u: ([], []) for u in UNROLLS}
                outs = {}
                for _ in range(a.rounds):
                    for u in UNROLLS:
                        fr, fj, th = progs[u][:3]
                        dr, r = timed(fr, th)
                        dj, rj = timed(fj, th)
                        t[u][0].append(dr)
                        t[u][1].append(dj)
                        outs[u] = (np.asarray(r), np.asarray(rj[1]))
                for u in UNROLLS:
                    same = bool(np.array_equal(outs[u][0], outs[1][0], equal_nan=True)
                                and np.array_equal(outs[u][1], outs[1][1], equal_nan=True))
                    rows.append(dict(seed=seed, drive=f"{drive}{' + i' if log_current else ''}", p=len(names), u=u,
                                     res=float(np.median(t[u][0])), jac=float(np.median(t[u][1])),
                                     c_r=progs[u][3], c_j=progs[u][4], same=same))
                    r_ = rows[-1]
                    print(f"seed {seed} {drive} p={len(names)} unroll {u}: residual {1e3 * r_['res']:.1f} ms, "
                          f"jacobian {1e3 * r_['jac']:.1f} ms, compile {r_['c_r']:.2f} / {r_['c_j']:.2f} s, "
                          f"same as unroll 1: {same}", flush=True)
    lines = ["# The RK4's outer loop unrolled (`rk4.OUTER_UNROLL`)", "",
             f"Run {datetime.datetime.now():%Y-%m-%d %H:%M}: `python benchmarks/bench_outer_unroll.py --rounds "
             f"{a.rounds}`; total {(time.time() - t_start) / 60:.1f} min. Machine: {platform.machine()}, "
             f"{os.cpu_count()} cores (shared), affinity {sorted(os.sched_getaffinity(0))}; XLA single-threaded. "
             "Logs: `tests/reference.py`'s random cases 201 and 202 with thesis-exp 30 s at 1 kHz, no dither; the "
             "fit's model (RK4, 2 substeps per sample). Warm: medians of the rounds, the unrolls alternated; "
             "compile: XLA compile of the jitted function (lowering excluded).", "",
             "| log | parameters | unroll | residual (ms) | Jacobian (ms) | residual vs 1 | Jacobian vs 1 "
             "| compile residual (s) | compile Jacobian (s) | outputs equal to unroll 1 |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    base = {(r["seed"], r["p"]): r for r in rows if r["u"] == 1}
    for r in rows:
        b = base[(r["seed"], r["p"])]
        lines.append(f"| {r['seed']} ({r['drive']}) | {r['p']} | {r['u']} | {1e3 * r['res']:.1f} | "
                     f"{1e3 * r['jac']:.1f} | {b['res'] / r['res']:.2f}x | {b['jac'] / r['jac']:.2f}x | "
                     f"{r['c_r']:.2f} | {r['c_j']:.2f} | {'yes' if r['same'] else 'no'} |")
    for u in UNROLLS[1:]:
        rr = [base[(r["seed"], r["p"])]["res"] / r["res"] for r in rows if r["u"] == u]
        jj = [base[(r["seed"], r["p"])]["jac"] / r["jac"] for r in rows if r["u"] == u]
        cc = [r["c_j"] / base[(r["seed"], r["p"])]["c_j"] for r in rows if r["u"] == u]
        lines.append(f"\nUnroll {u} against 1 (medians over the four cases): residual {np.median(rr):.2f}x faster, "
                     f"Jacobian {np.median(jj):.2f}x faster, the Jacobian's compile {np.median(cc):.2f}x as long.")
    tmp_out = a.out + ".tmp"
    with open(tmp_out, "w") as f:
        f.write("\n".join(lines) + "\n")
    os.replace(tmp_out, a.out)
    print("\n".join(lines))


if __name__ == "__main__":
    main()
