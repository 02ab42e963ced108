"""Benchmark (issue 12, point 5): batch identification throughput at the CLI
defaults, `fit_many` batched (logs of equal structure vmapped in one jit)
beside the same logs one by one (`fit_many(batch=False)`), on logs from the
independent simulator `tests/reference.py`.

Logs: `reference.random_identification_case(seed)` for seeds 400, 401, ...
(friction, ramp shape, noise drawn at random over issue 12's range), its
command compressed to `--duration` s, sampled at 1 kHz, current-driven with
the current logged, no dither (equal structure, so one batch). Fit: the LuGre
six from the thesis preset, every other setting the CLI default (the second
opinion, the retries of logs that are not good, the likelihood probe, the
drive-noise covariance). Each mode runs twice; the second (warm) run is timed
and the first is reported as cold (compilation included).

    taskset -c 0 python benchmarks/bench_batch.py [--n 16] [--duration 6]

Prints a markdown table and writes benchmarks/results/bench_batch.md.
"""

import argparse
import dataclasses
import os
import platform
import sys
import tempfile
import time

import jax
import numpy as np

import valvejax as vj

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.join(HERE, "..", "tests"))
import reference as R  # noqa: E402


def make_logs(n, duration, tmp):
    logs, truths = [], []
    for k in range(n):
        c = R.random_identification_case(400 + k)
        f = float(duration) / float(c.knots[-1][0])
        c = dataclasses.replace(c, knots=[(round(t * f, 9), u) for t, u in c.knots], fs=1000.0, dither=None,
                                drive="current", log_current=True)
        path = os.path.join(tmp, f"b{k:03d}.csv")
        R.write_csv(path, R.make_log(c))
        logs.append(vj.read_log(path))
        truths.append({p: float(c.params[p]) for p in vj.LUGRE})
    return logs, truths


def timed(fn):
    c0, w0 = time.process_time(), time.perf_counter()
    out = fn()
    return out, time.process_time() - c0, time.perf_counter() - w0


def summary(res, truths):
    ok = sum(isinstance(r, vj.FitResult) and r.status == "ok" for r in res)
    errs = [abs(r.values["Fs"] / t["Fs"] - 1) for r, t in zip(res, truths) if isinstance(r, vj.FitResult)]
    return ok, float(np.median(errs)) if errs else float("nan")


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--n", type=int, default=16)
    ap.add_argument("--duration", type=float, default=6.0)
    ap.add_argument("--out", default=os.path.join(HERE, "results", "bench_batch.md"))
    a = ap.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        logs, truths = make_logs(a.n, a.duration, tmp)
    rows = {}
    for mode, kw in (("batched", {}), ("one by one", {"batch": False})):
        _, cc, wc = timed(lambda: vj.fit_many(vj.thesis(), logs, vj.LUGRE, **kw))
        res, cpu, wall = timed(lambda: vj.fit_many(vj.thesis(), logs, vj.LUGRE, **kw))
        rows[mode] = (cpu, wall, cc, wc, *summary(res, truths), res)
        print(mode, f"CPU {cpu:.1f} s, wall {wall:.1f} s (cold {cc:.1f} / {wc:.1f})", flush=True)
    same = max(max(abs(x.values[p] / y.values[p] - 1) for p in vj.LUGRE)
               for x, y in zip(rows["batched"][6], rows["one by one"][6])
               if isinstance(x, vj.FitResult) and isinstance(y, vj.FitResult))
    lines = [f"# bench_batch ({time.strftime('%Y-%m-%d %H:%M')})", "",
             f"Machine: {platform.machine()} CPU, {os.cpu_count()} cores, affinity {sorted(os.sched_getaffinity(0))}; "
             f"jax {jax.__version__}. {a.n} logs of {a.duration:g} s at 1 kHz from "
             "`tests/reference.py` (seeds 400-; current-driven, no dither), LuGre six fitted from the thesis preset "
             "with the CLI defaults (`benchmarks/bench_batch.py`). Warm: the second of two runs; cold: the first.", "",
             "| mode | CPU s | wall s | logs per CPU-minute (warm) | cold CPU s / wall s | logs per CPU-minute (cold) "
             "| `ok` | median Fs error |", "|---|---|---|---|---|---|---|---|"]
    for mode, (cpu, wall, cc, wc, ok, med, _) in rows.items():
        lines.append(f"| {mode} | {cpu:.1f} | {wall:.1f} | {60 * a.n / cpu:.1f} | {cc:.1f} / {wc:.1f} | "
                     f"{60 * a.n / cc:.1f} | {ok} / {a.n} | {100 * med:.2g} % |")
    b, o = rows["batched"], rows["one by one"]
    lines += ["", f"Batched over one by one: {o[0] / b[0]:.2f}x CPU warm ({o[1] / b[1]:.2f}x wall), "
              f"{o[2] / b[2]:.2f}x CPU cold. Largest relative difference of an estimate between the two modes: "
              f"{same:.2g}.", ""]
    vj._data.io.write_text_atomic(a.out, "\n".join(lines))
    print("\n".join(lines))


if __name__ == "__main__":
    main()
