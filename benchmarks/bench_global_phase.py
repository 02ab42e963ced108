"""Benchmark: the global phase's grid in two passes (`GlobalRange()`, the default: every
`coarse_stride`-th point of each line, then the whole lines of the `n_fine` best levels) against the
whole grid in one pass (`GlobalRange(coarse_stride=1)`, the grid before the two passes), side by side
in one process, end to end: `vj.fit_many(vj.thesis(), [log], vj.LUGRE, search=...)`.

    taskset -c 0 python benchmarks/bench_global_phase.py [--seeds 200,201,202] [--rounds 3]

Logs: `tests/reference.py` (independent simulator), `random_identification_case(seed)` with the
protocol of `experiments/bench_identify.py` (thesis-exp 30 s at 1 kHz, no dither). After one cold call
of each variant, `--rounds` rounds of (one-pass fit, two-pass fit), alternated so that both see the
same load; medians. Also the grid's simulations and whether the two fits' estimates are equal bit for
bit. Writes benchmarks/results/bench_global_phase.md.
"""

import argparse
import dataclasses
import datetime
import os
import platform
import sys
import tempfile
import time

import numpy as np

from valvejax._cli.fleet import use_one_thread_xla
from valvejax._data.io import write_text_atomic

use_one_thread_xla()  # as the command line (one thread per process)

import valvejax as vj  # noqa: E402
from valvejax._fit import starts as S  # noqa: E402

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.join(HERE, "..", "tests"))
import reference as R  # noqa: E402

ONE_PASS = S.GlobalRange(coarse_stride=1)
TWO_PASS = S.DEFAULT_RANGE


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", default="200,201,202")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--out", default=os.path.join(HERE, "results", "bench_global_phase.md"))
    a = ap.parse_args()
    seeds = [int(s) for s in a.seeds.split(",")]
    t_start = time.time()
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for seed in seeds:
            case0 = R.random_identification_case(seed)
            case = dataclasses.replace(case0, knots=R.thesis_exp_knots(30.0, 12.0), protocol="thesis_exp",
                                       fs=1000.0, dither=None)
            log = vj.read_log(R.write_csv(os.path.join(tmp, f"g_{seed}.csv"), R.make_log(case)))
            t = {"one": [], "two": []}
            res = {}
            for key, search in (("one", ONE_PASS), ("two", TWO_PASS)):  # cold
                t0 = time.perf_counter()
                res[key] = vj.fit_many(vj.thesis(), [log], vj.LUGRE, search=search)[0]
                t[key + "_cold"] = time.perf_counter() - t0
            for _ in range(a.rounds):
                for key, search in (("one", ONE_PASS), ("two", TWO_PASS)):
                    t0 = time.perf_counter()
                    res[key] = vj.fit_many(vj.thesis(), [log], vj.LUGRE, search=search)[0]
                    t[key].append(time.perf_counter() - t0)
            same = all(float(res["one"].values[n]) == float(res["two"].values[n]) for n in vj.LUGRE)
            rows.append(dict(seed=seed, one=float(np.median(t["one"])), two=float(np.median(t["two"])),
                             one_cold=t["one_cold"], two_cold=t["two_cold"], same=same,
                             status=(res["one"].status, res["two"].status)))
            r = rows[-1]
            print(f"seed {seed}: one pass {r['one']:.1f} s, two passes {r['two']:.1f} s (warm medians), "
                  f"ratio {r['one'] / r['two']:.2f}x; estimates equal: {same}", flush=True)
    n_full = 7 * 7 * 71
    n_first = 7 * 7 * len(range(0, 71, TWO_PASS.coarse_stride))
    n_second = min(TWO_PASS.n_fine, 49) * (71 - len(range(0, 71, TWO_PASS.coarse_stride)))
    lines = [
        "# The global phase's grid: two passes against one (issue 12)", "",
        f"Run {datetime.datetime.now():%Y-%m-%d %H:%M}: `taskset -c 0 python benchmarks/bench_global_phase.py "
        f"--seeds {a.seeds} --rounds {a.rounds}`; total {(time.time() - t_start) / 60:.1f} min. Machine: "
        f"{platform.machine()}, {os.cpu_count()} cores (shared), affinity {sorted(os.sched_getaffinity(0))}; "
        "XLA single-threaded (the command line's options).", "",
        "End to end: `vj.fit_many(vj.thesis(), [log], vj.LUGRE, search=...)` (the CLI default but for `search`), "
        "from the thesis preset. One pass: `GlobalRange(coarse_stride=1)` (every point of the 7 x 7 levels' "
        f"71-point lines, {n_full} simulations). Two passes (the default): every {TWO_PASS.coarse_stride}nd point "
        f"of each line ({n_first}), then the rest of the lines of the {TWO_PASS.n_fine} best levels "
        f"({n_second}): {n_first + n_second} simulations. Logs: `tests/reference.py`, "
        "`random_identification_case(seed)` with thesis-exp 30 s at 1 kHz and no dither (as "
        "`experiments/bench_identify.py`). Warm: medians of the rounds, the variants alternated. Cold: the first call of each, the one pass first, so its compilations (all but the second pass's batch) serve the two passes' cold call too: compare only the warm times.", "",
        "| seed | one pass warm (s) | two passes warm (s) | one / two | one pass cold (s) | two passes cold (s) "
        "| estimates equal | status |",
        "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['seed']} | {r['one']:.1f} | {r['two']:.1f} | {r['one'] / r['two']:.2f}x | "
                     f"{r['one_cold']:.1f} | {r['two_cold']:.1f} | {'yes' if r['same'] else 'no'} | "
                     f"{r['status'][0]} / {r['status'][1]} |")
    ratios = [r["one"] / r["two"] for r in rows]
    lines += ["", f"Median ratio one / two passes (warm): {np.median(ratios):.2f}x "
              f"(range {min(ratios):.2f}-{max(ratios):.2f}x). Median warm time of a 30 s log: one pass "
              f"{np.median([r['one'] for r in rows]):.1f} s, two passes {np.median([r['two'] for r in rows]):.1f} s "
              "(issue 12's target: 3 s)."]
    write_text_atomic(a.out, "\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
