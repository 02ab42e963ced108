"""Benchmark: the Levenberg-Marquardt program (`_fit/lm.py`, `_lm_solve`) at
three versions of the code, side by side in one run, each in a fresh process
without a compilation cache, the package imported from a git worktree of the
commit (the last one from the working tree):

- ae7d84e: the start's residual and Jacobian evaluated before the loop (three
  copies of the simulation in the program: the start, the trial residual, the
  accepted step's Jacobian), and the continuation's moving average in every
  program (switched off at run time by a window of 0);
- ad39014: the start evaluated by the loop's first pass through the accepted
  step's branch (two copies);
- the working tree: also no moving average in the program unless the problem
  is `windowed` (a continuation).

Measured: lowering and XLA compile time (`.lower()`, `.compile()`), warm run
time (median of REPEATS), iterations, cost, stop code, and the largest
difference between the versions' solutions. Logs: the independent reference
simulator (tests/reference.py), the default suite's four random identification
cases (seeds 300-303, 6 s, at most 1 kHz, current-driven;
`tests/test_identify_reference.py`), fitted in (Fc, Fs) and in the six LuGre
parameters from the thesis friction, 30 iterations at most.

    python benchmarks/bench_lm_program.py

Writes benchmarks/results/bench_lm_program.md.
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

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
VERSIONS = (("ae7d84e", "start before the loop, average compiled"),
            ("ad39014", "start in the first pass, average compiled"),
            ("working tree", "start in the first pass, average only when windowed"))
SEEDS = (300, 301, 302, 303)
FITS = (("Fc", "Fs"), ("Fc", "Fs", "vs", "sigma0", "sigma1", "sigma2"))
REPEATS = 3


def _worker(seed, version, package_root):
    sys.path.insert(0, package_root)  # the version's valvejax (a worktree), before anything imports it
    sys.path.insert(1, os.path.join(ROOT, "tests"))
    from valvejax._cli.fleet import use_one_thread_xla

    use_one_thread_xla()
    import jax
    import jax.numpy as jnp

    jax.config.update("jax_enable_x64", True)
    import reference as R
    from helpers import reference_log, short_identification_case

    import valvejax as vj
    from valvejax._fit import lm as L
    from valvejax._fit import problem as P
    from valvejax._jit_cache import dynamic

    assert os.path.dirname(os.path.dirname(os.path.abspath(vj.__file__))) == os.path.abspath(package_root)
    case = short_identification_case(R, seed, duration=6.0, fs_max=1000.0)
    lg = reference_log(R, case, os.path.join(tempfile.mkdtemp(), f"id_{seed}.csv"))
    v = vj.thesis()
    for names in FITS:
        prob = P.pad_problem(P.make_problem(v, [lg], names))
        th = jnp.asarray(list(prob.transform.to_theta([float(getattr(v.friction, k)) for k in names])) + [0.0])
        args = lm_args(dynamic, prob, th)
        lower_s, compile_s, comp = lower_and_compile(L._lm_solve, *args)
        st = jax.block_until_ready(comp(*args))
        ts = []
        for _ in range(REPEATS):
            t3 = time.perf_counter()
            jax.block_until_ready(comp(*args))
            ts.append(time.perf_counter() - t3)
        print(json.dumps({"seed": seed, "version": version, "p": len(names), "n": lg.n, "fs": lg.fs,
                          "lower_s": lower_s, "compile_s": compile_s, "run_s": float(np.median(ts)), "it": int(st.it),
                          "cost": float(st.cost), "code": int(st.code), "theta": [float(x) for x in st.theta]}))


def main():
    sys.path.insert(0, ROOT)
    from valvejax._data.io import write_text_atomic

    env = dict(os.environ)
    env.pop("JAX_COMPILATION_CACHE_DIR", None)
    env.pop("PYTHONPATH", None)
    rows = []
    with tempfile.TemporaryDirectory() as d:
        roots = {}
        for commit, _ in VERSIONS:
            if commit == "working tree":
                roots[commit] = ROOT
                continue
            roots[commit] = os.path.join(d, commit)
            subprocess.run(["git", "-C", ROOT, "worktree", "add", "--detach", "-q", roots[commit], commit], check=True)
        try:
            for seed in SEEDS:
                for commit, _ in VERSIONS:
                    out = subprocess.run([sys.executable, __file__, "--worker", str(seed), commit, roots[commit]],
                                         env=env, capture_output=True, text=True, check=True, cwd=d).stdout
                    for line in out.strip().splitlines():
                        if line.startswith("{"):
                            rows.append(json.loads(line))
                            print(rows[-1], flush=True)
        finally:
            for commit, _ in VERSIONS:
                if commit != "working tree":
                    subprocess.run(["git", "-C", ROOT, "worktree", "remove", "--force", roots[commit]], check=False)
    by = {(r["seed"], r["version"], r["p"]): r for r in rows}
    names = [c for c, _ in VERSIONS]
    lines = ["# The LM program at three versions of the code", "",
             f"`python benchmarks/bench_lm_program.py`, {time.strftime('%Y-%m-%d %H:%M')}, {platform.machine()}, "
             f"{os.cpu_count()} cores (shared), one process per version and log, no compilation cache, XLA "
             "single-threaded (the command line's options), the package imported from a git worktree of each commit. "
             + "; ".join(f"{c}: {t}" for c, t in VERSIONS) + ". Logs: tests/reference.py, the default suite's random "
             "identification cases (seeds 300-303, 6 s, at most 1 kHz), fitted from the thesis friction in "
             f"(Fc, Fs) and in the six LuGre parameters, 30 iterations at most; warm times are medians of {REPEATS}.",
             "", "| seed | samples, Hz | parameters | version | lower (s) | XLA compile (s) | run (s) | iterations "
             "| stop code | cost |", "|---|---|---|---|---|---|---|---|---|---|"]
    for seed in SEEDS:
        for fit in FITS:
            for c in names:
                r = by[(seed, c, len(fit))]
                lines.append(f"| {seed} | {r['n']}, {r['fs']:g} | {len(fit)} | {c} | {r['lower_s']:.2f} | "
                             f"{r['compile_s']:.2f} | {r['run_s']:.3f} | {r['it']} | {r['code']} | {r['cost']:.12g} |")
    keys = [(s, len(f)) for s in SEEDS for f in FITS]
    for a, b in ((names[0], names[1]), (names[1], names[2]), (names[0], names[2])):
        lines += ["", f"Ratios {a} / {b} (medians over the four logs and two fits, range):", ""]
        for col in ("lower_s", "compile_s", "run_s"):
            rat = [by[(s, a, p)][col] / by[(s, b, p)][col] for s, p in keys]
            lines.append(f"- {col}: {np.median(rat):.2f}x (range {min(rat):.2f}-{max(rat):.2f})")
    ref = names[0]
    dif = max(abs(x - y) for c in names[1:] for s, p in keys
              for x, y in zip(by[(s, ref, p)]["theta"], by[(s, c, p)]["theta"]))
    same = all(by[(s, ref, p)][k] == by[(s, c, p)][k] for c in names[1:] for s, p in keys for k in ("it", "code"))
    dc = max(abs(by[(s, c, p)]["cost"] / by[(s, ref, p)]["cost"] - 1.0) for c in names[1:] for s, p in keys)
    lines += ["", f"Iterations and stop codes equal in every case: {same}; largest relative difference of the costs "
              f"from {ref}'s: {dc:.2g}; of the solutions (fit coordinates): {dif:.3g}.", ""]
    write_text_atomic(os.path.join(HERE, "results", "bench_lm_program.md"), "\n".join(lines))
    print("\n".join(lines))


if __name__ == "__main__":
    if len(sys.argv) > 1 and sys.argv[1] == "--worker":
        _worker(int(sys.argv[2]), sys.argv[3], sys.argv[4])
    else:
        main()
