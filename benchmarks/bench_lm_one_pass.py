"""Benchmark: the LM loop's trial point evaluated in one pass (residual and forward-mode Jacobian together,
`lm_solve(one_pass=True)`, what `batch._lm_batch` uses since 2026-12-25) beside the default two branches (the
trial residual, then the Jacobian only for an accepted step), batched (vmapped, as `fit_many` runs a log's
starts) and alone, side by side in one process.

    taskset -c 0 python benchmarks/bench_lm_one_pass.py [--rounds 3] [--max-iter 20]

Under `jax.vmap` a `lax.cond` whose predicate is batched becomes a select that runs both branches for every
element, so the batched default pays the trial residual and the Jacobian at every iteration; one pass pays
the Jacobian only. Alone, `lax.cond` skips the Jacobian of a rejected step, so there the default can win.

Log: `tests/reference.py`'s random case 201 as thesis-exp 30 s at 1 kHz, voltage-driven without a current
column, no dither; LuGre six from four starts (the thesis preset's values times 0.6, 0.8, 1.25, 1.6), the
final stage's problem of `fit_many` (`windowed(prob, 0.0)`), `--max-iter` iterations at tolerances that stop
only by a converged test (`_timing.LM_LIMITS`). Warm medians of `--rounds` rounds, the two paths alternated;
compilations timed apart. Writes benchmarks/results/bench_lm_one_pass.md.
"""

import argparse
import dataclasses
import datetime
import os
import platform
import statistics
import sys
import tempfile
import time

import numpy as np
from _timing import timed

from valvejax._cli.fleet import use_one_thread_xla
from valvejax._data.io import write_text_atomic

use_one_thread_xla()

import equinox as eqx  # noqa: E402
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

import valvejax as vj  # noqa: E402
from valvejax._fit.lm import lm_solve  # noqa: E402
from valvejax._fit.problem import make_problem, stack_problems, windowed  # noqa: E402

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.join(HERE, "..", "tests"))
import reference as R  # noqa: E402

FACTORS = (0.6, 0.8, 1.25, 1.6)
LIMITS = (1e-10, 1e-10, 1e-10, 0.0)  # ftol, xtol, gtol, se_tol (as `_timing.LM_LIMITS`)


@eqx.filter_jit
def batched_lm(batched, shared, theta0s, max_iter, one_pass: bool):
    def one(b, th):
        return lm_solve(eqx.combine(b, shared), th, max_iter, *LIMITS, one_pass=one_pass)

    return jax.vmap(one)(batched, theta0s)


@eqx.filter_jit
def single_lm(prob, theta0, max_iter, one_pass: bool):
    return lm_solve(prob, theta0, max_iter, *LIMITS, one_pass=one_pass)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--max-iter", type=int, default=20)
    ap.add_argument("--out", default=os.path.join(HERE, "results", "bench_lm_one_pass.md"))
    a = ap.parse_args()
    t_start = time.time()
    with tempfile.TemporaryDirectory() as tmp:
        c0 = R.random_identification_case(201)
        case = dataclasses.replace(c0, knots=R.thesis_exp_knots(30.0, 12.0), protocol="thesis_exp", fs=1000.0,
                                   drive="voltage", log_current=False, dither=None)
        log = vj.read_log(R.write_csv(os.path.join(tmp, "log.csv"), R.make_log(case)))
    valve = vj.thesis()
    prob = windowed(make_problem(valve, [log], vj.LUGRE, offsets=True), 0.0, smoothed=False)
    p0 = np.array([float(vj.get_param(valve, n)) for n in vj.LUGRE])
    ths = [jnp.asarray(np.concatenate([prob.transform.to_theta(list(p0 * f)), [0.0]])) for f in FACTORS]
    batched, shared = stack_problems([prob] * len(ths))
    th_b = jnp.stack(ths)
    mi = jnp.asarray(a.max_iter)
    runs = {("batched", False): lambda: batched_lm(batched, shared, th_b, mi, False),
            ("batched", True): lambda: batched_lm(batched, shared, th_b, mi, True),
            ("alone", False): lambda: single_lm(prob, ths[0], mi, False),
            ("alone", True): lambda: single_lm(prob, ths[0], mi, True)}
    cold, warm, outs = {}, {k: [] for k in runs}, {}
    for k, f in runs.items():
        cold[k], outs[k] = timed(f)
        print(k, "cold", round(cold[k], 1), flush=True)
    for _ in range(a.rounds):
        for k, f in runs.items():
            dt, outs[k] = timed(f)
            warm[k].append(dt)
            print(k, "warm", round(dt, 2), flush=True)
    lines = ["# The LM's trial point in one pass (`lm_solve(one_pass=True)`) against two branches", "",
             f"Run {datetime.datetime.now():%Y-%m-%d %H:%M}: `python benchmarks/bench_lm_one_pass.py --rounds "
             f"{a.rounds} --max-iter {a.max_iter}`. Machine: {platform.machine()}, {os.cpu_count()} cores "
             f"(shared), affinity {sorted(os.sched_getaffinity(0))}; XLA single-threaded; jax {jax.__version__}. "
             "Log: `tests/reference.py`'s case 201 as thesis-exp 30 s at 1 kHz, voltage-driven, no current "
             f"column, no dither; LuGre six plus the offset from {len(FACTORS)} starts (the thesis preset times "
             f"{', '.join(map(str, FACTORS))}; 'alone': the first). Cold: the first call (compilation included); "
             f"warm: the median of {a.rounds}.", "",
             "| run | path | cold (s) | warm (s) | warm speed-up | iterations (per start) | largest relative "
             "cost difference | largest relative theta difference |", "|---|---|---|---|---|---|---|---|"]
    for mode in ("batched", "alone"):
        base = outs[(mode, False)]
        for op in (False, True):
            o = outs[(mode, op)]
            w = statistics.median(warm[(mode, op)])
            w0 = statistics.median(warm[(mode, False)])
            dth = float(jnp.max(jnp.abs(o.theta - base.theta) / jnp.maximum(jnp.abs(base.theta), 1e-12)))
            dc = float(jnp.max(jnp.abs(o.cost - base.cost) / jnp.abs(base.cost)))
            its = np.atleast_1d(np.asarray(o.it)).tolist()
            lines.append(f"| {mode} | {'one pass' if op else 'two branches'} | {cold[(mode, op)]:.1f} | {w:.2f} | "
                         f"{w0 / w:.2f}x | {its} | {dc:.1e} | {dth:.1e} |")
    lines.append(f"\nTotal {(time.time() - t_start) / 60:.1f} min.")
    write_text_atomic(a.out, "\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
