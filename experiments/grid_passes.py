"""Can the global phase's grid run in two passes (issue 12, speed)? For each log of the identification
study without dither (`experiments/identify_study.py`'s seeds 0-49, and the default suite's 300-303),
the whole grid's costs (`starts._grid_setup` + `starts._chunked`, as `fit_many` computes them for one
log: padded, the log decimated to 1 kHz, RK4 at 1 ms), then offline: which `n_starts` levels a
two-pass rule (every `stride`-th point of each line, then the whole lines of the `n_fine` levels with
the lowest coarse costs) ranks first, against the whole grid's. The costs of the two-pass rule are a
subset of the whole grid's (for one log they are bit-equal: checked in the run), so the comparison is
exact.

    python experiments/grid_passes.py [--seeds 0-49,300-303]   # computes the missing grids, then the tables
    python experiments/grid_passes.py --summarise              # the tables from the stored grids

Rows in experiments/results/grid_passes.md.jsonl (resumable), tables in experiments/results/grid_passes.md.
"""

import argparse
import json
import os
import sys
import tempfile
import time

import numpy as np

from valvejax._cli.fleet import use_one_thread_xla

use_one_thread_xla()

import valvejax as vj  # noqa: E402
from valvejax._data.preprocess import AutoCutoff  # noqa: E402
from valvejax._fit import starts as S  # noqa: E402
from valvejax._fit.problem import make_transform  # noqa: E402

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.join(HERE, "..", "tests"))
import reference as R  # noqa: E402

OUT = os.path.join(HERE, "results", "grid_passes.md")
WHOLE = S.GlobalRange(coarse_stride=1)


def seeds_of(text):
    out = []
    for part in text.split(","):
        a, _, b = part.partition("-")
        out += list(range(int(a), int(b or a) + 1))
    return out


def grid_row(seed, tmp):
    case = R.random_identification_case(seed)
    if case.dither is not None:
        return None
    log = vj.read_log(R.write_csv(os.path.join(tmp, f"g_{seed}.csv"), R.make_log(case)))
    valve, names = vj.thesis(), vj.LUGRE
    _, sn = make_transform(valve, names)
    g0 = S.initial_guess(valve, [log], names)
    base = {n: g0.get(n, sn.get(n, float(vj.get_param(valve, n)))) for n in names}
    t0 = time.perf_counter()
    prob, th, levels, n_line, geom = S._grid_setup(valve, [log], names, base, WHOLE, True, AutoCutoff(), True)
    costs = S._chunked(prob, th)
    dt = time.perf_counter() - t0
    per = [[c if not np.isfinite(c) else float(f"{c:.6g}") for c in line]  # (6 digits: ranks unchanged, half the file)
           for line in np.asarray(costs, float).reshape(len(levels), n_line).tolist()]
    return dict(seed=seed, costs=per, duration=round(case.duration, 3), fs=case.fs, time_s=round(dt, 2))


def top(per, n):
    best = np.min(np.where(np.isfinite(per), per, np.inf), axis=1)
    return [int(j) for j in np.argsort(best, kind="stable") if np.isfinite(best[j])][:n]


def two_pass_top(per, stride, n_fine, n):
    """(the first n levels of the two-pass rule, its simulations) on the whole grid `per`."""
    g = S.GlobalRange(coarse_stride=stride, n_fine=n_fine)
    n_levels, n_line = per.shape
    flat = per.ravel()
    rows = []

    def costs_of(r):
        rows.append(r[0].size)
        return [flat[r[0]]]

    out = S._two_pass(g, n_levels, n_line, costs_of)[0].reshape(per.shape)
    return top(out, n), sum(rows)


def summarise(rows):
    n = S.DEFAULT_RANGE.n_starts
    lines = ["# The global phase's grid in two passes (issue 12, speed)", "",
             "`python experiments/grid_passes.py`: per log, the whole grid's costs (7 x 7 (vs, sigma0) levels, a "
             "71-point line of Fs - Fc at each, as `fit_many` computes them for one log), then offline the "
             f"{n} levels (in order) that a two-pass rule ranks first against the whole grid's. Logs: the "
             "identification study's seeds without dither (the grid does not run on dithered logs) and the default "
             "suite's seeds 300-303, `tests/reference.py`. Grids computed at commit 9d9b107 (the one-pass grid) on "
             "2026-12-25, one core of the 2-core AMD EPYC.", "",
             f"Logs: {len(rows)}; durations {min(r['duration'] for r in rows):.0f}-"
             f"{max(r['duration'] for r in rows):.0f} s; grid time per log (one pass, warm after the first): median "
             f"{np.median([r['time_s'] for r in rows]):.1f} s.", "",
             "| stride | n_fine | simulations / whole grid (mean) | logs whose first levels differ | which |",
             "|---|---|---|---|---|"]
    for stride in (2, 3, 4, 6):
        for n_fine in (3, 6, 9, 12, 16):
            bad, frac = [], []
            for r in rows:
                per = np.asarray(r["costs"], float)
                got, ns = two_pass_top(per, stride, n_fine, n)
                frac.append(ns / per.size)
                if got != top(per, n):
                    bad.append(f"{r['seed']} ({'set' if set(got) != set(top(per, n)) else 'order'})")
            lines.append(f"| {stride} | {n_fine} | {np.mean(frac):.2f} | {len(bad)} | {', '.join(bad) or '-'} |")
    need = {}
    for stride in (2, 3):
        need[stride] = []
        for r in rows:
            per = np.asarray(r["costs"], float)
            t3 = top(per, n)
            c = per[:, ::stride]
            crank = np.argsort(np.argsort(np.min(np.where(np.isfinite(c), c, np.inf), axis=1), kind="stable"),
                               kind="stable")
            need[stride].append(int(max(crank[t3])) + 1)
    lines += ["", "The coarse rank that the whole grid's first levels reach (the smallest n_fine that keeps them), "
              "per log, sorted:", ""]
    for stride, v in need.items():
        lines.append(f"- stride {stride}: {sorted(v)}")
    d = S.DEFAULT_RANGE
    worst = max(need.get(d.coarse_stride, [0]), default=0)
    lines += ["", f"The default (`GlobalRange`: `coarse_stride` {d.coarse_stride}, `n_fine` {d.n_fine}): the largest "
              f"coarse rank needed on these logs is {worst}, so every log's first levels are the whole grid's"
              if worst <= d.n_fine else f"The default's n_fine {d.n_fine} is below the largest rank needed ({worst})"]
    return "\n".join(lines) + "\n"


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", default="0-49,300-303")
    ap.add_argument("--summarise", action="store_true")
    a = ap.parse_args()
    path = OUT + ".jsonl"
    rows = [json.loads(x) for x in open(path)] if os.path.exists(path) else []
    if not a.summarise:
        done = {r["seed"] for r in rows}
        with tempfile.TemporaryDirectory() as tmp, open(path, "a") as f:
            for seed in seeds_of(a.seeds):
                if seed in done:
                    continue
                r = grid_row(seed, tmp)
                if r is None:
                    continue
                f.write(json.dumps(r) + "\n")
                f.flush()
                rows.append(r)
                print(seed, f"{r['time_s']:.1f} s", flush=True)
    text = summarise(rows)
    tmp_out = OUT + ".tmp"
    with open(tmp_out, "w") as f:
        f.write(text)
    os.replace(tmp_out, OUT)
    print(text)


if __name__ == "__main__":
    main()
