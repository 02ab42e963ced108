"""Benchmark: valvejax identification (LM in one jit, forward-mode Jacobians) vs SciPy
(`least_squares` + `solve_ivp` + finite-difference Jacobian) on the same log, parameters and start.

    python experiments/bench_identify.py [--quick]

Prints a markdown table and saves it to experiments/results/bench_identify.md. Timings are
wall-clock on this machine (one process; JAX may use every core it is given: run under
`taskset -c 0` for one core).
"""

import argparse
import os
import time

import numpy as np
from scipy.integrate import solve_ivp
from scipy.optimize import least_squares

import valvejax as vj
from valvejax import identify
from valvejax.logs import current_for_drive

HERE = os.path.dirname(os.path.abspath(__file__))
NAMES = ("Fc", "Fs")


def scipy_fit(lg, start, names=NAMES, max_nfev=60):
    """The same model in NumPy (current-driven spool + LuGre, thesis eq. 5-7), solve_ivp RK45."""
    p = dict(vj.params.THESIS)
    t = np.asarray(lg.t)
    i_f = current_for_drive(lg)
    span = np.percentile(lg.y, 99.5) - np.percentile(lg.y, 0.5)

    def simulate(vals):
        q = dict(p, **vals)
        m, k, C, a = q["m"], q["k"], q["C"], q["alpha"]
        Fc, Fs, vs, s0, s1, s2 = (q[n] for n in identify.LUGRE)

        def rhs(tt, y):
            x, v, z = y
            i = np.interp(tt, t, i_f)
            g = Fc + (Fs - Fc) * np.exp(-(v / vs) ** 2)
            av = np.sqrt(v * v + 1e-18) - 1e-9
            zd = v - s0 * av * z / g
            F = s0 * z + s1 * zd + s2 * v
            return [v, (a * i - k * x - C * v - F) / m, zd]

        sol = solve_ivp(rhs, (t[0], t[-1]), [0.0, 0.0, 0.0], t_eval=t, rtol=1e-6, atol=[1e-10, 1e-9, 1e-12],
                        method="RK45")
        if not sol.success:
            return np.full_like(t, np.nan)
        return q["Kq"] * sol.y[0]

    def res(logp):
        ym = simulate({n: float(np.exp(v)) for n, v in zip(names, logp)})
        return (ym - lg.y) / span

    t0 = time.perf_counter()
    out = least_squares(res, np.log([start[n] for n in names]), method="trf", jac="2-point", max_nfev=max_nfev,
                        x_scale=1.0)
    dt = time.perf_counter() - t0
    vals = {n: float(np.exp(v)) for n, v in zip(names, out.x)}
    return dt, vals, float(np.sum((out.fun * span) ** 2)), out.nfev


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true", help="shorter log, no SciPy run longer than 10 min")
    args = ap.parse_args()
    truth = vj.set_params(vj.thesis(), {"Fc": 0.12, "Fs": 0.25})
    scale = 0.2 if args.quick else 1.0
    lg = vj.synthetic_log(truth, vj.thesis_exp(scale=scale), fs=1000.0, noise_i_A=2e-5, noise_y=0.03, seed=1)
    start = identify.initial_guess(vj.thesis(), [lg], NAMES)
    rows = []
    # valvejax: first call compiles; report the warm median of 3 and the compile-inclusive first call
    times = []
    for _ in range(4):
        t0 = time.perf_counter()
        res = vj.fit(vj.thesis(), lg, NAMES, multistart=0, offsets=False)
        times.append(time.perf_counter() - t0)
    rows.append(("valvejax LM (jacfwd, one jit)", float(np.median(times[1:])), times[0], res.values, res.cost,
                 res.n_iter))
    dt, vals, cost, nfev = scipy_fit(lg, start)
    rows.append(("SciPy least_squares + solve_ivp + 2-point FD", dt, dt, vals, cost, nfev))
    lines = [f"log: thesis-exp scale {scale} ({lg.duration:g} s) at 1 kHz, synthetic (Fc 0.12, Fs 0.25), "
             f"fit {', '.join(NAMES)} from the loop-geometry start {start}; machine: this CPU",
             "", "| method | time warm (s) | time incl. compile (s) | Fc | Fs | final SSE | iterations / nfev |",
             "|---|---|---|---|---|---|---|"]
    for name, tw, tc, v, c, it in rows:
        lines.append(f"| {name} | {tw:.2f} | {tc:.2f} | {v['Fc']:.5g} | {v['Fs']:.5g} | {c:.5g} | {it} |")
    lines.append("")
    lines.append(f"speed-up (warm): {rows[1][1] / rows[0][1]:.1f}x")
    text = "\n".join(lines)
    print(text)
    os.makedirs(os.path.join(HERE, "results"), exist_ok=True)
    with open(os.path.join(HERE, "results", "bench_identify.md"), "w") as fh:
        fh.write(text + "\n")


if __name__ == "__main__":
    main()
