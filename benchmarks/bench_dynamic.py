"""Benchmark: a valve's fixed parameters and the LM's limits as arrays (what
valvejax does, `_jit_cache.dynamic`) against the same numbers compiled in as
constants (what `eqx.filter_jit` does with Python floats), side by side in one
process: the run time of one Levenberg-Marquardt solve, and what a second valve
that differs in one fixed parameter, solved with another `max_iter`, costs.

    python benchmarks/bench_dynamic.py

Writes benchmarks/results/bench_dynamic.md.
"""

import os
import platform
import time

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

import valvejax as vj
from valvejax._data.io import read_log, write_text_atomic
from valvejax._fit import lm
from valvejax._fit.problem import make_problem

HERE = os.path.dirname(os.path.abspath(__file__))
DATA = os.path.join(os.path.dirname(vj.__file__), "data")
REPEATS = 5


def _timed(f):
    t = time.perf_counter()
    s = f()
    s.cost.block_until_ready()
    return time.perf_counter() - t, s


def main():
    lg = read_log(os.path.join(DATA, "ramp_valve_A.csv"))
    valves = [vj.thesis(), vj.set_params(vj.thesis(), {"m": 1.1 * float(vj.get_param(vj.thesis(), "m"))})]
    dyn = [make_problem(v, [lg], ("Fc", "Fs")) for v in valves]  # as valvejax makes them: numbers as arrays
    sta = [eqx.tree_at(lambda p: p.valve, d, v) for d, v in zip(dyn, valves)]  # the valve's numbers as constants
    th = jnp.asarray(list(dyn[0].transform.to_theta(np.array([0.1, 0.2]))) + [0.0])
    tol = (1e-12, 1e-14, 0.0, 0.0)  # no early stop: every run takes max_iter iterations

    def run(mode, k, max_iter):
        if mode == "arrays":
            return lambda: lm._lm_solve(dyn[k], th, jnp.asarray(max_iter), *(jnp.asarray(x) for x in tol))
        return lambda: lm._lm_solve(sta[k], th, max_iter, *tol)

    rows, costs = {}, {}
    for mode in ("arrays", "constants"):
        first, s1 = _timed(run(mode, 0, 20))
        second, s2 = _timed(run(mode, 1, 15))  # another valve (m 10 % larger), another max_iter
        rows[mode] = {"first": first, "second": second}
        costs[mode] = (float(s1.cost), float(s2.cost), int(s1.it), int(s2.it))
    warm = {"arrays": [], "constants": []}
    for _ in range(REPEATS):  # alternating, so that the machine's drift hits both
        for mode in warm:
            warm[mode].append(_timed(run(mode, 0, 20))[0])
    med = {m: float(np.median(x)) for m, x in warm.items()}
    lines = [
        "# Numbers as arrays or as compiled-in constants (`benchmarks/bench_dynamic.py`)", "",
        f"Machine: {platform.machine()}, {os.cpu_count()} cores (shared), jax {jax.__version__}. Problem: Fc, Fs and "
        f"one offset of the thesis valve on the shipped `ramp_valve_A.csv` ({lg.n} samples), 20 LM iterations "
        "(tolerances that never stop early), one process, the modes side by side.", "",
        "| numbers | first solve (compiles) s | second valve (m x 1.1), max_iter 15 s | warm solve, median of "
        f"{REPEATS} s | costs (first, second) | iterations |",
        "|---|---:|---:|---:|---|---|"]
    for m in ("arrays", "constants"):
        c = costs[m]
        lines.append(f"| {m} | {rows[m]['first']:.2f} | {rows[m]['second']:.2f} | {med[m]:.3f} | {c[0]:.10g}, "
                     f"{c[1]:.10g} | {c[2]}, {c[3]} |")
    lines += ["", f"Warm run time, arrays over constants: {med['arrays'] / med['constants']:.3f}. The second valve "
              f"costs {rows['arrays']['second']:.2f} s with arrays (the first program serves it) against "
              f"{rows['constants']['second']:.2f} s with constants (a new compilation). Equal costs in both modes: "
              f"{'yes' if costs['arrays'][:2] == costs['constants'][:2] else 'NO'}.", ""]
    text = "\n".join(lines)
    print(text)
    write_text_atomic(os.path.join(HERE, "results", "bench_dynamic.md"), text)


if __name__ == "__main__":
    main()
