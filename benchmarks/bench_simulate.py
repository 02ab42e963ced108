"""Benchmark: valvejax vs SciPy solve_ivp (LSODA) at equal accuracy on the
thesis valve, thesis-sim (15 s), side by side in one run.

Accuracy is the max flow error against a DOP853 reference (rtol 1e-10), as a
fraction of the flow span. LSODA's rtol is swept and the loosest setting whose
error is at most valvejax's is timed. The gradient row is d(loss)/d(amplitude,
frequency) of the dithered run: jacfwd in valvejax, central differences
(4 extra solves) with SciPy. Medians of repeated runs after compilation.
Run: python benchmarks/bench_simulate.py [--quick]
"""

import os
import platform
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
from scipy.integrate import solve_ivp

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "tests"))
import reference as R  # noqa: E402

import valvejax as vj  # noqa: E402
from valvejax import _metrics as metrics  # noqa: E402

OUT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "results")
FS = 1000.0


def median_time(f, n):
    ts = []
    for _ in range(n):
        t0 = time.perf_counter()
        f()
        ts.append(time.perf_counter() - t0)
    return float(np.median(ts))


def interleaved_medians(fa, fb, n_a, n_b):
    """Median times (s) of fa and fb measured in alternating blocks (n_a
    back-to-back runs of fa, then one of fb; n_b rounds), so that both see the
    same machine load (this machine is shared and noisy) while fa runs warm,
    as repeated simulations do (a fb run in between evicts fa's caches)."""
    ta, tb = [], []
    for _ in range(n_b):
        ta.append(median_time(fa, n_a))
        tb.append(median_time(fb, 1))
    return float(np.median(ta)), float(np.median(tb))


def lsoda(knots, t_eval, dither, rtol):
    u_of_t, corners = R.ramp_command(knots)
    rhs = R.rhs_factory(R.P, u_of_t, dither)
    y = np.zeros(4)
    out = []
    atol = rtol * np.array([0.1, 1e-4, 1e-3, 1e-6])
    for a, b in zip(corners[:-1], corners[1:]):
        last = b == corners[-1]
        te = t_eval[(t_eval >= a) & ((t_eval <= b) if last else (t_eval < b))]
        te = np.append(te, b) if not last else te
        sol = solve_ivp(rhs, (a, b), y, method="LSODA", rtol=rtol, atol=atol, t_eval=te)
        out.append(sol.y[:, :-1] if not last else sol.y)
        y = sol.y[:, -1]
    return R.P["Kq"] * np.concatenate(out, axis=1)[1]


def main(quick=False):
    os.makedirs(OUT, exist_ok=True)
    n_rep = 3 if quick else 7
    ts = vj._solve.methods.output_times(15.0, FS)
    global CMD_NP
    CMD_NP = np.interp(ts, [0, 5, 7.5, 12.5, 15], [0, 12, 12, 0, 0])
    knots = R.thesis_sim_knots(1.0)
    jnp.sin(jnp.ones(3)).block_until_ready()  # JAX start-up is not compile time
    rows = []
    cases = [("no dither", None), ("2 % 100 Hz", (2.0, 100.0)), ("2 % 300 Hz", (2.0, 300.0))]
    for label, d in cases:
        _, _, _, q_ref = R.reference(knots, ts, d)
        span = np.ptp(q_ref)
        drive = vj.VoltageDrive(vj.thesis_sim(), vj.SineDither(*d) if d else None)
        t0 = time.perf_counter()
        sol = vj.simulate(vj.thesis(), drive, fs=FS)
        sol.q.block_until_ready()
        t_compile = time.perf_counter() - t0
        err_vj = float(np.max(np.abs(np.asarray(sol.q) - q_ref)) / span)
        valve = vj.thesis()  # built once, as a user simulating repeatedly would
        chosen = None
        for rtol in (1e-4, 1e-5, 1e-6, 1e-7, 1e-8, 1e-9, 1e-10, 1e-11, 1e-12):
            q = lsoda(knots, ts, d, rtol)
            err = float(np.max(np.abs(q - q_ref)) / span)
            if err <= max(err_vj, 1e-5):  # equal accuracy (1e-5 of span: the reference's own level)
                chosen = (rtol, err)
                break
        if chosen is None:
            chosen = (rtol, err)
        t_vj, t_ls = interleaved_medians(lambda: vj.simulate(valve, drive, fs=FS).q.block_until_ready(),
                                         lambda: lsoda(knots, ts, d, chosen[0]), n_rep, 3)
        rows.append(dict(case=f"forward, {label}", vj_ms=t_vj * 1e3, vj_err=err_vj, compile_s=t_compile,
                         sp_ms=t_ls * 1e3, sp_err=chosen[1], sp_rtol=chosen[0],
                         note=f"{vj.STEP_POLICY.for_drive(drive)}, {int(sol.n_steps)} steps"))
        if d is None:
            # the same adaptive Tsit5 through diffrax's own loop (the engine choice), and at rtol 1e-7
            for label2, m2 in [("diffrax diffeqsolve loop", vj.Adaptive(engine="diffeqsolve")),
                               ("rtol = atol = 1e-7", vj.Adaptive(rtol=1e-7, atol=1e-7))]:
                s2 = vj.simulate(valve, drive, fs=FS, method=m2)
                err2 = float(np.max(np.abs(np.asarray(s2.q) - q_ref)) / span)
                t2 = median_time(lambda: vj.simulate(valve, drive, fs=FS, method=m2).q.block_until_ready(), n_rep)
                rows.append(dict(case=f"forward, no dither, {label2}", vj_ms=t2 * 1e3, vj_err=err2,
                                 compile_s=float("nan"), sp_ms=t_ls * 1e3, sp_err=chosen[1], sp_rtol=chosen[0],
                                 note=f"{int(s2.n_steps)} steps; default / this = {t_vj / t2:.2f}"))
        if label == "2 % 100 Hz":
            # the forward run's step size (choose_method sizes it for 350 Hz when
            # the frequency is traced, so pass the concrete choice)
            m = vj.STEP_POLICY.for_drive(drive)

            def loss(theta):
                dr = vj.VoltageDrive(vj.thesis_sim(), vj.SineDither(theta[0], theta[1]))
                s = vj.simulate(vj.thesis(), dr, fs=FS, method=m, throw=False)
                return metrics.hysteresis_smooth(s.ts, CMD_NP, s.q, None)
            g = jax.jit(jax.jacfwd(loss))
            th = jnp.asarray([2.0, 100.0])
            t0 = time.perf_counter()
            g(th).block_until_ready()
            t_gc = time.perf_counter() - t0
            # gradient and forward timed in alternating blocks (3 rounds of n_rep each), so that their ratio
            # does not depend on when the host was fast (a separately timed pair once gave 3.3, then 1.6)
            t_gs, t_fs = [], []
            for _ in range(3):
                t_gs.append(median_time(lambda: g(th).block_until_ready(), n_rep))
                t_fs.append(median_time(lambda: vj.simulate(valve, drive, fs=FS).q.block_until_ready(), n_rep))
            t_g, t_f = float(np.median(t_gs)), float(np.median(t_fs))
            rows.append(dict(case="gradient (amplitude, frequency), 2 % 100 Hz", vj_ms=t_g * 1e3, vj_err=float("nan"),
                             compile_s=t_gc, sp_ms=5 * t_ls * 1e3, sp_err=float("nan"), sp_rtol=chosen[0],
                             note=f"gradient / forward = {t_g / t_f:.2f} (forward {t_f * 1e3:.1f} ms, timed "
                                  f"alternately with the gradient); SciPy: 1 + 4 solves for central FD"))
    L = ["# Simulation benchmark: valvejax vs SciPy LSODA at equal accuracy", "",
         f"Machine: {platform.machine()} CPU, {os.cpu_count()} cores (shared); jax {jax.__version__}; "
         f"thesis-sim 15 s, outputs at {FS:g} Hz; after compilation, 3 rounds of ({n_rep} valvejax runs, "
         f"1 LSODA run), medians (so that both see the same load); "
         f"load average at the start {os.getloadavg()[0]:.1f}.", "",
         "| case | valvejax (ms) | error / span | compile (s) | LSODA (ms) | LSODA rtol | LSODA error / span | speed-up | notes |",
         "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        L.append(f"| {r['case']} | {r['vj_ms']:.1f} | {r['vj_err']:.1e} | {r['compile_s']:.2f} | {r['sp_ms']:.0f} | "
                 f"{r['sp_rtol']:.0e} | {r['sp_err']:.1e} | {r['sp_ms'] / r['vj_ms']:.0f}x | {r.get('note', '')} |")
    text = "\n".join(L) + "\n"
    print(text)
    if not quick:
        with open(os.path.join(OUT, "bench_simulate.md"), "w") as fh:
            fh.write(text)


if __name__ == "__main__":
    main(quick="--quick" in sys.argv)
