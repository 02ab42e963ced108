"""Benchmark: the cost of a long log, and whether more of the same ramps fit as well (issue 16).

The logs come from the independent reference simulator (`tests/reference.py`, never valvejax): the
thesis-exp protocol scaled to 15 s, repeated 1, 3 and 10 times as one continuous record (15 k to 150 k
samples at 1 kHz), friction away from the preset (Fc 0.12 N, Fs 0.25 N, the other LuGre parameters the
thesis's), current-controlled amplifier, output noise 0.5 % of the span. Each log is fitted with the
command line's defaults (`fit_many` of the six LuGre parameters from the thesis preset,
`multistart=None`, 60 iterations), one after another in one process; beside it, the fit % of the model
at the truth (what the log allows). Linear cost means the wall time per sample stays flat.

    taskset -c 0 python benchmarks/bench_long_logs.py [--repeats 1,3,10]

Prints a markdown table and saves it to benchmarks/results/bench_long_logs.md.
"""

import argparse
import os
import platform
import sys
import time

import numpy as np

import valvejax as vj

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.join(HERE, "..", "tests"))
import reference as R  # noqa: E402

TRUTH = R.full_params(dict(Fc=0.12, Fs=0.25))
BASE_S = 15.0


def case(k):
    one = R.thesis_exp_knots(BASE_S)
    knots = list(one)
    for j in range(1, k):
        knots += [(a + j * BASE_S, b) for a, b in one[1:]]
    return R.IdentificationCase(seed=16, params=TRUTH, knots=knots, protocol=f"thesis-exp 15 s x{k}", fs=1000.0,
                                noise_pct=0.5, current_noise_A=2e-5)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeats", default="1,3,10")
    ap.add_argument("--out", default=os.path.join(HERE, "results", "bench_long_logs.md"))
    a = ap.parse_args()
    rows = []
    for k in (int(x) for x in a.repeats.split(",")):
        d = R.make_log(case(k))
        lg = vj.log_from_arrays(d["t"], d["u"], d["q"], i=d["i"], path=f"reference x{k}")
        at_truth = vj.compare(vj.set_params(vj.thesis(), {n: TRUTH[n] for n in vj.LUGRE}), [lg])["logs"][0]["fit_pct"]
        t0 = time.perf_counter()
        res = vj.fit_many(vj.thesis(), [lg], vj.LUGRE)[0]
        wall = time.perf_counter() - t0
        rows.append((k, lg.n, wall, res, at_truth, d["wall_s"]))
        print(f"x{k}: {lg.n} samples, {wall:.1f} s, {1e6 * wall / lg.n:.0f} us/sample, fit {res.fit_pct[0]:.2f} % "
              f"(truth {at_truth:.2f} %), {res.status}, {res.n_iter} it, Fc {res.values['Fc']:.4g}, "
              f"Fs {res.values['Fs']:.4g}", flush=True)
    w1 = rows[0][2] / rows[0][1]
    lines = ["# The cost of a long log", "",
             f"`python benchmarks/bench_long_logs.py --repeats {a.repeats}` on {platform.machine()} "
             f"({os.cpu_count()} CPUs visible; other jobs shared the cores), one process, the fits one after "
             "another (each length compiles its own programs, included). Logs from `tests/reference.py`: "
             "thesis-exp 15 s repeated as one continuous record, 1 kHz, Fc 0.12 N, Fs 0.25 N, noise 0.5 % of "
             "span; fitted with the CLI defaults (six LuGre parameters from the thesis preset).", "",
             "| repeats | samples | fit wall (s) | us per sample | per sample / x1 | fit % | fit % at the truth | "
             "status | LM iterations | Fc (N) | Fs (N) | reference sim (s) |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for k, n, wall, res, tr, ws in rows:
        lines.append(f"| {k} | {n} | {wall:.1f} | {1e6 * wall / n:.0f} | {wall / n / w1:.2f} | {res.fit_pct[0]:.2f} | "
                     f"{tr:.2f} | {res.status} | {res.n_iter} | {res.values['Fc']:.4g} | {res.values['Fs']:.4g} | "
                     f"{ws:.0f} |")
    lines += ["", "Status reasons:", ""] + [f"- x{k}: {res.status_reason}" for k, _, _, res, _, _ in rows]
    os.makedirs(os.path.dirname(a.out), exist_ok=True)
    with open(a.out, "w") as fh:
        fh.write("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
