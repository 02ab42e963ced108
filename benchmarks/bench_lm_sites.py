"""Benchmark: the Levenberg-Marquardt program (`_fit/lm.py`, `_lm_solve`)
with the start's residual and Jacobian evaluated before the loop (three
copies of the simulation in the program: the start, the trial residual, the
accepted step's Jacobian; the code before this change, read from git) beside
the loop's first pass evaluating it through the accepted step's branch (two
copies; the default), side by side in one run, each variant in a fresh
process without a compilation cache:

- lowering and XLA compile time (`.lower()`, `.compile()`), warm run time
  (median of REPEATS), iterations, cost, stop code;
- the largest difference between the variants' solutions.

Logs: the independent reference simulator (tests/reference.py), the default
suite's four random identification cases (seeds 300-303, 6 s, at most 1 kHz,
current-driven; `tests/test_identify_reference.py`), fitted in (Fc, Fs) and in
the six LuGre parameters from the thesis friction, 30 iterations at most.

    python benchmarks/bench_lm_sites.py [BASELINE_COMMIT]

Writes benchmarks/results/bench_lm_sites.md.
"""

import importlib.util
import json
import os
import platform
import subprocess
import sys
import tempfile
import time

import numpy as np

from valvejax._data.io import write_text_atomic

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
BASELINE = "ae7d84e"  # the last commit with the start evaluated before the loop
SEEDS = (300, 301, 302, 303)
FITS = (("Fc", "Fs"), ("Fc", "Fs", "vs", "sigma0", "sigma1", "sigma2"))
VARIANTS = ("before", "first pass")
REPEATS = 3


def _worker(seed, variant, baseline_file):
    sys.path.insert(0, os.path.join(ROOT, "tests"))
    from valvejax._cli.fleet import use_one_thread_xla

    use_one_thread_xla()
    import jax
    import jax.numpy as jnp

    jax.config.update("jax_enable_x64", True)
    import reference as R
    from helpers import reference_log, short_identification_case

    import valvejax as vj
    from valvejax._fit import problem as P
    from valvejax._jit_cache import dynamic

    if variant == "before":  # the baseline's lm.py, as a module of the package (its relative imports)
        spec = importlib.util.spec_from_file_location("valvejax._fit._lm_baseline", baseline_file)
        L = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(L)
    else:
        from valvejax._fit import lm as L
    case = short_identification_case(R, seed, duration=6.0, fs_max=1000.0)
    lg = reference_log(R, case, os.path.join(tempfile.mkdtemp(), f"id_{seed}.csv"))
    v = vj.thesis()
    for names in FITS:
        prob = P.pad_problem(P.make_problem(v, [lg], names))
        th = jnp.asarray(list(prob.transform.to_theta([float(getattr(v.friction, k)) for k in names])) + [0.0])
        args = (dynamic(prob), th, jnp.asarray(30), *(jnp.asarray(x, dtype=jnp.float64) for x in (1e-10, 1e-10, 1e-10, 0.0)))
        t0 = time.perf_counter()
        low = L._lm_solve.lower(*args)
        t1 = time.perf_counter()
        comp = low.compile()
        t2 = time.perf_counter()
        st = jax.block_until_ready(comp(*args))
        ts = []
        for _ in range(REPEATS):
            t3 = time.perf_counter()
            jax.block_until_ready(comp(*args))
            ts.append(time.perf_counter() - t3)
        print(json.dumps({"seed": seed, "variant": variant, "p": len(names), "n": lg.n, "fs": lg.fs,
                          "lower_s": t1 - t0, "compile_s": t2 - t1, "run_s": float(np.median(ts)), "it": int(st.it),
                          "cost": float(st.cost), "code": int(st.code), "theta": [float(x) for x in st.theta]}))


def main(baseline=BASELINE):
    env = dict(os.environ)
    env.pop("JAX_COMPILATION_CACHE_DIR", None)
    rows = []
    with tempfile.TemporaryDirectory() as d:
        base_file = os.path.join(d, "lm_baseline.py")
        src = subprocess.run(["git", "-C", ROOT, "show", f"{baseline}:valvejax/_fit/lm.py"], capture_output=True,
                             text=True, check=True).stdout
        with open(base_file, "w") as fh:
            fh.write(src)
        for seed in SEEDS:
            for variant in VARIANTS:
                out = subprocess.run([sys.executable, __file__, "--worker", str(seed), variant, base_file], env=env,
                                     capture_output=True, text=True, check=True).stdout
                for line in out.strip().splitlines():
                    if line.startswith("{"):
                        rows.append(json.loads(line))
                        print(rows[-1], flush=True)
    by = {(r["seed"], r["variant"], r["p"]): r for r in rows}
    lines = ["# The LM program: the start evaluated before the loop vs in its first pass", "",
             f"`python benchmarks/bench_lm_sites.py`, {time.strftime('%Y-%m-%d %H:%M')}, {platform.machine()}, "
             f"{os.cpu_count()} cores (shared), one process per variant and log, no compilation cache, XLA "
             f"single-threaded (the command line's options). Before: `valvejax/_fit/lm.py` at {baseline} (the "
             "start's residual and Jacobian computed before the `while_loop`: three copies of the simulation in "
             "the program); first pass: the current code (the loop's first pass evaluates the start through the "
             "accepted step's branch: two copies). Logs: tests/reference.py, the default suite's random "
             "identification cases (seeds 300-303, 6 s, at most 1 kHz), fitted from the thesis friction in "
             f"(Fc, Fs) and in the six LuGre parameters, 30 iterations at most; warm times are medians of {REPEATS}.",
             "", "| seed | samples, Hz | parameters | variant | lower (s) | XLA compile (s) | run (s) | iterations "
             "| stop code | cost |", "|---|---|---|---|---|---|---|---|---|---|"]
    for seed in SEEDS:
        for names in FITS:
            for variant in VARIANTS:
                r = by[(seed, variant, len(names))]
                lines.append(f"| {seed} | {r['n']}, {r['fs']:g} | {len(names)} | {variant} | {r['lower_s']:.2f} | "
                             f"{r['compile_s']:.2f} | {r['run_s']:.3f} | {r['it']} | {r['code']} | {r['cost']:.12g} |")
    lines += ["", "Ratios before / first pass (medians over the four logs and two fits, range):", ""]
    keys = [(s, len(n)) for s in SEEDS for n in FITS]
    for c in ("lower_s", "compile_s", "run_s"):
        rat = [by[(s, "before", p)][c] / by[(s, "first pass", p)][c] for s, p in keys]
        lines.append(f"- {c}: {np.median(rat):.2f}x (range {min(rat):.2f}-{max(rat):.2f})")
    dif = [max(abs(a - b) for a, b in zip(by[(s, 'before', p)]["theta"], by[(s, 'first pass', p)]["theta"]))
           for s, p in keys]
    same = all(by[(s, "before", p)][k] == by[(s, "first pass", p)][k] for s, p in keys for k in ("it", "code", "cost"))
    lines += ["", f"Iterations, stop codes and costs equal in every case: {same}; largest difference of the "
              f"solutions (fit coordinates): {max(dif):.3g}.", ""]
    write_text_atomic(os.path.join(HERE, "results", "bench_lm_sites.md"), "\n".join(lines))
    print("\n".join(lines))


if __name__ == "__main__":
    if len(sys.argv) > 1 and sys.argv[1] == "--worker":
        _worker(int(sys.argv[2]), sys.argv[3], sys.argv[4])
    else:
        main(*sys.argv[1:2])
