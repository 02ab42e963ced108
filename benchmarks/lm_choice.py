"""Which least-squares solver `vj.fit` uses: its own Levenberg-Marquardt
(`_flm.lm_solve`, one while_loop, forward-mode Jacobian) vs
`optimistix.LevenbergMarquardt` and `optimistix.GaussNewton` (jac="fwd"), on
the same scaled residual (internal coordinates), log, parameters and start.

    python benchmarks/lm_choice.py [--quick]

Each solver is called twice; the table shows the first call (compile + solve)
and the second (solve only), the final cost (sum of squared scaled residuals),
the number of steps and Fc, Fs. Writes benchmarks/results/lm_choice.md.
"""

import argparse
import os
import platform
import time

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx

import valvejax as vj
import valvejax as vj
from valvejax._fit import lm as _flm
from valvejax._fit import problem as _fproblem
from valvejax._fit import starts as _fstarts

HERE = os.path.dirname(os.path.abspath(__file__))


def problem(quick):
    truth = vj.set_params(vj.thesis(), {"Fc": 0.12, "Fs": 0.25})
    lg = vj.synthetic_log(truth, vj.thesis_exp(scale=0.3 if quick else 0.5), fs=500.0 if quick else 1000.0,
                          noise_i_A=2e-5, noise_y=0.03, seed=7, path="<lm_choice>")
    names = ("Fc", "Fs")
    prob = _fproblem.make_problem(vj.thesis(), lg, names, offsets=True)
    g = _fstarts.initial_guess(vj.thesis(), [lg], names)
    th0 = jnp.asarray(np.concatenate([prob.transform.to_theta([g[n] for n in names]), [0.0]]))
    sc = _fstarts.scan_starts(vj.thesis(), [lg], names, g)[0][0]  # the start `vj.fit` uses
    th1 = jnp.asarray(np.concatenate([prob.transform.to_theta([sc[n] for n in names]), [0.0]]))
    return prob, {"loop geometry": th0, "start scan (as vj.fit)": th1}, names


def own(prob, th0, max_steps):
    s = _flm.lm_solve(prob, th0, max_steps, 1e-6, 1e-8, 1e-10)
    return s.theta, float(s.cost), int(s.it), _flm.code_message(int(s.code))


def make_optx(solver):
    @eqx.filter_jit
    def run(prob, th0, max_steps):
        sol = optx.least_squares(lambda th, pr: _fproblem.residual(pr, th), solver, th0, args=prob,
                                 options={"jac": "fwd"}, max_steps=max_steps, throw=False)
        r = _fproblem.residual(prob, sol.value)
        return sol.value, jnp.sum(r * r), sol.stats["num_steps"], sol.result

    def call(prob, th0, max_steps):
        th, c, n, res = run(prob, th0, max_steps)
        return th, float(c), int(n), "successful" if res == optx.RESULTS.successful else str(res)

    return call


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    a = ap.parse_args()
    prob, starts, names = problem(a.quick)
    solvers = {
        "own LM (_flm.lm_solve)": own,
        "optimistix.LevenbergMarquardt(rtol=atol=1e-6)": make_optx(optx.LevenbergMarquardt(rtol=1e-6, atol=1e-6)),
        "optimistix.GaussNewton(rtol=atol=1e-6)": make_optx(optx.GaussNewton(rtol=1e-6, atol=1e-6)),
    }
    rows = []
    for sname, th0 in starts.items():
        for label, f in solvers.items():
            times = []
            for _ in range(2):
                t0 = time.perf_counter()
                th, cost, n, msg = f(prob, th0, 60)
                times.append(time.perf_counter() - t0)
            p = np.asarray(prob.transform.to_phys(jnp.asarray(th[:2])))
            rows.append((sname, label, times[0], times[1], cost, n, msg, p[0], p[1]))
            print(rows[-1], flush=True)
    c0 = {k: float(jnp.sum(_fproblem.residual(prob, v) ** 2)) for k, v in starts.items()}
    floor = _fproblem.noise_floor(prob)
    lines = ["# Least-squares solver for vj.fit", "",
             f"Machine: {platform.processor() or platform.machine()}, {os.cpu_count()} CPU cores (shared), jax "
             f"{jax.__version__}, optimistix {optx.__version__ if hasattr(optx, '__version__') else '?'}. "
             f"Problem: Fc, Fs and one offset of the thesis valve from a synthetic log "
             f"({'thesis-exp scale 0.3 at 500 Hz' if a.quick else 'thesis-exp scale 0.5 at 1 kHz'}, truth Fc 0.12, "
             f"Fs 0.25, current noise 2e-5 A, flow noise 0.03 L/min), two starts: the loop geometry "
             f"(`_fstarts.initial_guess`, cost {c0['loop geometry']:.4g}) and the start scan that `vj.fit` uses "
             f"(`_fstarts.scan_starts`, cost {c0['start scan (as vj.fit)']:.4g}); noise floor of the data {floor:.4g}; "
             f"max 60 steps; FixedStep RK4 model (`STEP_POLICY.for_fit`); wall-clock seconds in one process, one solver "
             f"after the other.", "",
             "| start | solver | 1st call (s) | 2nd call (s) | final cost | steps | result | Fc | Fs |",
             "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r[0]} | {r[1]} | {r[2]:.1f} | {r[3]:.2f} | {r[4]:.6g} | {r[5]} | {r[6]} | {r[7]:.5f} "
                     f"| {r[8]:.5f} |")
    by = {(r[0], r[1].split("(")[0].strip()): r for r in rows}
    sc = "start scan (as vj.fit)"
    own_, lm_, gn_ = (by[(sc, "own LM")], by[(sc, "optimistix.LevenbergMarquardt")], by[(sc, "optimistix.GaussNewton")])
    costs = [r[4] for r in rows]
    lines += ["", f"Final costs: {min(costs):.6g} to {max(costs):.6g} over all rows (noise floor {floor:.4g}). From the "
              f"scanned start (what `vj.fit` runs) the second calls took {own_[3]:.2f} s (own LM, {own_[5]} steps), "
              f"{lm_[3]:.2f} s (optimistix LM, {lm_[5]}) and {gn_[3]:.2f} s (optimistix Gauss-Newton, {gn_[5]}).",
              "",
              "Kept: the own LM. Where the solvers reach the same cost the choice is about what the fit needs "
              "beyond the minimum: damping for starts outside the stick-slip basin (undamped Gauss-Newton has no "
              "safeguard there), stopping rules in standard errors and against the data's noise floor (ftol and "
              "se_tol over N_SMALL steps, GN_REJECT_SE on rejected steps), and a reason code for the report; "
              "optimistix's solvers stop on its Cauchy test (rtol, atol on the step and the cost) only. "
              "Times are single wall-clock runs on a shared machine: differences below ~30 % are noise."]
    out = os.path.join(HERE, "results", "lm_choice_quick.md" if a.quick else "lm_choice.md")
    with open(out, "w") as fh:
        fh.write("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
