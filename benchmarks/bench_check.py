"""Benchmark: what the fit's reproducibility check costs (`StepPolicy.for_check`,
run once in every fit's end state), side by side with the fit's own model.

For a few logs of the identification study (`tests/reference.py`, seeds of
`experiments/identify_study.py`), at the true parameters: the time of one
simulation of the log with the fit's solver (`for_fit`: fixed-step RK4) and
with the check's (adaptive Tsit5 at rtol 1e-9 without dither, a 4x finer RK4
step with), the first call (compilation included) and the median of three
warm calls, and their ratio.

Run: python benchmarks/bench_check.py [SEED ...]   (default 1 31 42 34)
Writes benchmarks/results/bench_check.md.
"""

import os
import platform
import sys
import tempfile
import time

import numpy as np

import valvejax as vj
from valvejax._data.io import write_text_atomic
from valvejax._solve.methods import STEP_POLICY

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.join(HERE, "..", "tests"))
import reference as R  # noqa: E402


def timed(f, n=3):
    t0 = time.perf_counter()
    f()
    first = time.perf_counter() - t0
    ts = []
    for _ in range(n):
        t0 = time.perf_counter()
        f()
        ts.append(time.perf_counter() - t0)
    return first, float(np.median(ts))


def main(argv=None):
    seeds = [int(s) for s in (argv if argv is not None else sys.argv[1:])] or [1, 31, 42, 34]
    lines = ["# The fit's reproducibility check against the fit's own model", "",
             f"`python benchmarks/bench_check.py {' '.join(map(str, seeds))}`; {platform.processor() or platform.machine()}, "
             f"{os.cpu_count()} CPUs, one process. One simulation of each log at the true parameters (s): the first "
             "call (compilation included), then the median of 3 warm calls.", "",
             "| seed | log | fit solver | first | warm | check solver | first | warm | warm ratio |",
             "|---|---|---|---|---|---|---|---|---|"]
    with tempfile.TemporaryDirectory() as tmp:
        for s in seeds:
            case = R.random_identification_case(s)
            lg = R.make_log(case)
            path = os.path.join(tmp, f"id_{s:03d}.csv")
            R.write_csv(path, lg)
            log = vj.read_log(path)
            tv = vj.set_params(vj.thesis(), {k: float(case.params[k]) for k in vj.LUGRE})
            fm = STEP_POLICY.for_fit(log.fs, log.dither_hz)
            ck = STEP_POLICY.for_check(log.dither_hz, fm)
            a = timed(lambda: np.asarray(vj.simulate_log(tv, log, method=fm).q))
            b = timed(lambda: np.asarray(vj.simulate_log(tv, log, method=ck).q))
            row = (f"| {s} | {case.protocol} {case.duration:.0f} s, {case.fs:.0f} Hz, {case.drive}"
                   f"{', dither' if case.dither else ''} | {fm} | {a[0]:.2f} | {a[1]:.3f} | {ck} | {b[0]:.2f} | "
                   f"{b[1]:.3f} | {b[1] / a[1]:.1f} |")
            print(row, flush=True)
            lines.append(row)
    out = os.path.join(HERE, "results", "bench_check.md")
    write_text_atomic(out, "\n".join(lines) + "\n")
    print("wrote", out)


if __name__ == "__main__":
    main()
