"""Closed-loop records (the EMPS axis): simulation and fit cost, side by side in one run.

    python benchmarks/bench_closed_loop.py [--out benchmarks/results/bench_closed_loop.md]

- the RK4 substeps of a sample written out (unrolled) against a `fori_loop`: compile time and run
  time of one forward-mode Jacobian of the full record;
- valvejax's closed loop (jit, warm) against tests/reference.py's NumPy one on the full record;
- the default `identify` fits (Coulomb + viscous; LuGre) on the full record from the `emps`
  preset: first call (compile included) and warm, medians of 3.
"""

import argparse
import os
import statistics
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.join(HERE, "..", "tests"))

import reference as R  # noqa: E402

import valvejax as vj  # noqa: E402
from valvejax._data.io import write_text_atomic  # noqa: E402
from valvejax._solve import closed_loop as cl  # noqa: E402
from valvejax._solve.rk4 import rk4  # noqa: E402


def unrolled_simulate(axis, ts, q_ref, q0, v0, n_sub=4):
    """The same closed loop with the substeps written out (the alternative measured)."""
    hs = jnp.concatenate([jnp.diff(ts), jnp.zeros((1,))])

    def body(carry, xs):
        y, mem = carry
        qr, h = xs
        u, mem = axis.controller.control(qr, y[0], mem, 0.0)
        for _ in range(n_sub):
            y = rk4(lambda t, yy: axis.rhs(yy, u), 0.0, y, h / n_sub)
        return (y, mem), u

    _, u = jax.lax.scan(body, (axis.init_state(q0, v0), axis.controller.init_memory(q0, v0)), (q_ref, hs))
    return u


def timed(f, *a):
    t0 = time.perf_counter()
    out = f(*a)
    jax.block_until_ready(out)
    return time.perf_counter() - t0, out


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default=os.path.join(HERE, "results", "bench_closed_loop.md"))
    args = ap.parse_args(argv)
    rec = vj.shipped_log("emps_estimation.csv.gz")
    t, qr = jnp.asarray(rec.t), jnp.asarray(rec.q_ref)
    q0, v0 = float(rec.q[0]), vj._solve.closed_loop.start_velocity(rec.t, rec.q)
    ax = vj.valve_from_dict({"preset": "emps", "friction": "lugre"})
    names = ("M", "Fv", "Fc", "sigma0", "sigma1")
    p0 = jnp.array([vj.get_param(ax, n) for n in names])
    rows = []
    for label, sim in (("fori_loop (valvejax)", lambda a: cl.simulate_closed_loop(a, t, qr, q0=q0, v0=v0).u),
                       ("written out", lambda a: unrolled_simulate(a, t, qr, q0, v0))):
        f = jax.jit(jax.jacfwd(lambda p: jnp.sum(sim(vj.set_params(ax, dict(zip(names, p)))) ** 2)))
        first, _ = timed(f, p0)
        runs = [timed(f, p0)[0] for _ in range(3)]
        rows.append((label, first, statistics.median(runs)))
    sim = jax.jit(lambda a: cl.simulate_closed_loop(a, t, qr, q0=q0, v0=v0).u)
    timed(sim, ax)
    vj_run = statistics.median(timed(sim, ax)[0] for _ in range(3))
    ref_run = statistics.median(R.emps_closed_loop(None, rec.t, rec.q_ref, q0=q0, v0=v0).wall_s for _ in range(3))
    fits = []
    for fr, label in (("coulomb", "Coulomb + viscous: M, Fv, offset, Fc"),
                      ("lugre", "LuGre (the contract's emps file): M, Fv, offset, Fc, Fs, vs, sigma0, sigma1")):
        a0 = vj.valve_from_dict({"preset": "emps", "friction": fr})
        first, r = timed(lambda: vj.fit_closed_loop(a0, rec))
        warm = [timed(lambda: vj.fit_closed_loop(a0, rec))[0] for _ in range(3)]
        fits.append((label, first, statistics.median(warm), r.n_iter, r.relerr_pct[0]["u"]))
    lines = ["# Closed-loop records: simulation and fit cost", "",
             f"`python benchmarks/bench_closed_loop.py`, {time.strftime('%Y-%m-%d %H:%M')}, this project's 2-core "
             "x86_64 CPU, no GPU, one process. The EMPS record (24 841 samples at 1 kHz), 4 RK4 substeps per sample.",
             "", "| substeps of a sample | compile + first Jacobian (s) | warm Jacobian, median of 3 (s) |",
             "|---|---|---|"]
    lines += [f"| {a} | {b:.2f} | {c:.3f} |" for a, b, c in rows]
    lines += ["", f"Ratio written out / loop: compile {rows[1][1] / rows[0][1]:.2f}x, run {rows[1][2] / rows[0][2]:.2f}x "
              f"(forward-mode Jacobian in {len(names)} LuGre parameters).", "",
              "| simulation of the full record (LuGre in valvejax; exact Coulomb in the reference) | median of 3 (s) |",
              "|---|---|", f"| valvejax, jit, warm (LuGre, RK4) | {vj_run:.3f} |",
              f"| tests/reference.py, NumPy (Coulomb, closed form) | {ref_run:.3f} |", "",
              "| fit on the full record from the emps preset | first call, compile included (s) | warm, median of 3 (s) "
              "| LM iterations | force error % |", "|---|---|---|---|---|"]
    lines += [f"| {a} | {b:.1f} | {c:.1f} | {d} | {e:.3f} |" for a, b, c, d, e in fits]
    lines += ["", "Target: the fit on the full record in at most 30 s warm on one core."]
    text = "\n".join(lines) + "\n"
    os.makedirs(os.path.dirname(args.out), exist_ok=True)
    write_text_atomic(args.out, text)
    print(text)


if __name__ == "__main__":
    main()
