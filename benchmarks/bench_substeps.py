"""Benchmark: a current-driven log's RK4 substeps (`_solve/rk4.py`,
`_rk4_presampled`) written out as straight-line code (`UNROLL_SUBSTEPS = 8`,
the setting before commit 21b1d15) beside an inner `lax.scan` over them
(`UNROLL_SUBSTEPS = 0`, the default), side by side in one run, each variant in
a fresh process without a compilation cache:

- the residual (a simulation) and the residual with its forward-mode Jacobian
  in (Fc, Fs), jitted: first call (tracing + compiling + running) and the warm
  run time (median of REPEATS);
- one Levenberg-Marquardt solve (`_fit/lm.py`) in the six LuGre parameters from
  the thesis friction, 30 iterations at most: lowering and XLA compile time
  (`.lower().compile()`), warm run time (median of REPEATS), iterations, cost;
- the largest difference between the variants' residuals and Jacobians.

Logs: the independent reference simulator (tests/reference.py), the default
suite's four random identification cases (seeds 300-303, 6 s, at most 1 kHz,
current-driven; `tests/test_identify_reference.py`).

    python benchmarks/bench_substeps.py

Writes benchmarks/results/bench_substeps.md.
"""

import json
import os
import platform
import subprocess
import sys
import tempfile
import time

import numpy as np
from _timing import lower_and_compile, lm_args

from valvejax._data.io import write_text_atomic

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
SEEDS = (300, 301, 302, 303)
VARIANTS = (8, 0)
REPEATS = 5


def _worker(seed, unroll, out_npy):
    sys.path.insert(0, os.path.join(ROOT, "tests"))
    from valvejax._cli.fleet import use_one_thread_xla

    use_one_thread_xla()
    import equinox as eqx
    import jax
    import jax.numpy as jnp

    jax.config.update("jax_enable_x64", True)
    import reference as R
    from helpers import reference_log, short_identification_case

    import valvejax as vj
    from valvejax._fit import lm as L
    from valvejax._fit import problem as P
    from valvejax._jit_cache import dynamic
    from valvejax._solve import rk4

    rk4.UNROLL_SUBSTEPS = unroll
    case = short_identification_case(R, seed, duration=6.0, fs_max=1000.0)
    lg = reference_log(R, case, os.path.join(tempfile.mkdtemp(), f"id_{seed}.csv"))
    row = {"seed": seed, "unroll": unroll, "n": lg.n, "fs": lg.fs}

    def timed(f, *a):
        t0 = time.perf_counter()
        y = jax.block_until_ready(f(*a))
        first = time.perf_counter() - t0
        ts = []
        for _ in range(REPEATS):
            t0 = time.perf_counter()
            jax.block_until_ready(f(*a))
            ts.append(time.perf_counter() - t0)
        return y, first, float(np.median(ts))

    prob = P.pad_problem(P.make_problem(vj.thesis(), [lg], ("Fc", "Fs")))
    th = jnp.asarray(list(prob.transform.to_theta([0.1, 0.2])) + [0.0])
    _, row["res_first_s"], row["res_ms"] = timed(eqx.filter_jit(P.residual), prob, th)
    (r, J), row["jac_first_s"], row["jac_ms"] = timed(eqx.filter_jit(P.residual_and_jacobian), prob, th)
    row["res_ms"] *= 1e3
    row["jac_ms"] *= 1e3
    np.save(out_npy, np.concatenate([np.asarray(r)[:, None], np.asarray(J)], axis=1))

    v = vj.thesis()
    prob6 = P.pad_problem(P.make_problem(v, [lg], vj.LUGRE))
    th6 = jnp.asarray(list(prob6.transform.to_theta([float(getattr(v.friction, k)) for k in vj.LUGRE])) + [0.0])
    args = lm_args(dynamic, prob6, th6)
    lower_s, compile_s, comp = lower_and_compile(L._lm_solve, *args)
    st, _, run = timed(comp, *args)
    row.update(lm_lower_s=lower_s, lm_compile_s=compile_s, lm_run_s=run, lm_it=int(st.it), lm_cost=float(st.cost))
    print(json.dumps(row))


def main():
    env = dict(os.environ)
    env.pop("JAX_COMPILATION_CACHE_DIR", None)
    rows, diffs = [], {}
    with tempfile.TemporaryDirectory() as d:
        for seed in SEEDS:
            for u in VARIANTS:
                npy = os.path.join(d, f"{seed}_{u}.npy")
                out = subprocess.run([sys.executable, __file__, "--worker", str(seed), str(u), npy], env=env,
                                     capture_output=True, text=True, check=True).stdout
                rows.append(json.loads(out.strip().splitlines()[-1]))
                print(rows[-1], flush=True)
            a, b = (np.load(os.path.join(d, f"{seed}_{u}.npy")) for u in VARIANTS)
            diffs[seed] = (float(np.max(np.abs(a[:, 0] - b[:, 0]))), float(np.max(np.abs(a[:, 1:] - b[:, 1:]))),
                           float(np.max(np.abs(a[:, 0]))), float(np.max(np.abs(a[:, 1:]))))
    by = {(r["seed"], r["unroll"]): r for r in rows}
    cols = ("res_first_s", "res_ms", "jac_first_s", "jac_ms", "lm_compile_s", "lm_run_s")
    lines = ["# RK4 substeps of a current-driven log: written out vs an inner loop", "",
             f"`python benchmarks/bench_substeps.py`, {time.strftime('%Y-%m-%d %H:%M')}, {platform.machine()}, "
             f"{os.cpu_count()} cores (shared), one process per variant and log, no compilation cache, XLA "
             "single-threaded (the command line's options). Logs: tests/reference.py, the default suite's random "
             "identification cases (seeds 300-303, 6 s, at most 1 kHz). Residual and Jacobian in (Fc, Fs); the LM "
             f"solve in the six LuGre parameters from the thesis friction (30 iterations at most); warm times are "
             f"medians of {REPEATS}.", "",
             "| seed | samples, Hz | substeps | residual first call (s) | residual (ms) | +Jacobian first call (s) "
             "| +Jacobian (ms) | LM compile (s) | LM run (s) | LM iterations | LM cost |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for seed in SEEDS:
        for u in VARIANTS:
            r = by[(seed, u)]
            lines.append(f"| {seed} | {r['n']}, {r['fs']:g} | {'written out' if u else 'loop'} | "
                         f"{r['res_first_s']:.2f} | {r['res_ms']:.1f} | {r['jac_first_s']:.2f} | {r['jac_ms']:.1f} | "
                         f"{r['lm_compile_s']:.2f} | {r['lm_run_s']:.3f} | {r['lm_it']} | {r['lm_cost']:.10g} |")
    lines += ["", "Ratios written out / loop (medians over the four logs):", ""]
    for c in cols:
        rat = [by[(s, 8)][c] / by[(s, 0)][c] for s in SEEDS]
        lines.append(f"- {c}: {np.median(rat):.2f}x (range {min(rat):.2f}-{max(rat):.2f})")
    lines += ["", "Largest differences between the variants (float rounding):", ""]
    for seed, (dr, dj, mr, mj) in diffs.items():
        lines.append(f"- seed {seed}: residual {dr:.2g} (largest |residual| {mr:.3g}), Jacobian {dj:.2g} "
                     f"(largest |entry| {mj:.3g})")
    text = "\n".join(lines) + "\n"
    os.makedirs(os.path.join(HERE, "results"), exist_ok=True)
    write_text_atomic(os.path.join(HERE, "results", "bench_substeps.md"), text)
    print(text)


if __name__ == "__main__":
    if len(sys.argv) > 1 and sys.argv[1] == "--worker":
        _worker(int(sys.argv[2]), int(sys.argv[3]), sys.argv[4])
    else:
        main()
