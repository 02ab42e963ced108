"""Benchmark: length padding in the batched fit (`fit_many(pad=True)`, the
default: each log padded to its `bucket_length`) beside no padding
(`pad=False`: only logs of equal length share a batch and its programs), side
by side on the same logs, each mode in a fresh process with its own empty
compilation cache (what a fresh worker or a first run meets):

- the cold run (tracing, compiling, running) and a warm re-run in the same
  process (the run time alone: padding simulates up to 1/8 more samples);
- how many XLA programs were compiled and the seconds XLA spent on them
  (`JAX_LOG_COMPILES`);
- the results: every log's estimates, standard errors, cost and status in
  both modes;
- what padding costs one `fit` of one log (the shipped `ramp_valve_A.csv`,
  15 001 samples padded to 15 360): warm run times of `fit(pad=True)` and
  `fit(pad=False)` alternating in one process, medians.

Logs: the independent reference simulator (tests/reference.py), triangle
ramps of `--n` durations drawn in 3.0-3.7 s at 200 Hz (601-741 samples: three
padded lengths, 640, 704 and 768), friction drawn over Fc 0.08-0.16 N, Fs
0.2-0.3 N, noise 0.5 % of span; fitted as the fleet test does (Fc, Fs, no
extra starts, 8 LM iterations).

    python benchmarks/bench_padding.py [--n 8]

Writes benchmarks/results/bench_padding.md.
"""

import argparse
import json
import os
import platform
import re
import subprocess
import sys
import tempfile
import time

import numpy as np

from valvejax._data.io import write_text_atomic

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
NAMES = ("Fc", "Fs")
REPEATS = 5


def _make_logs(d, n):
    sys.path.insert(0, os.path.join(ROOT, "tests"))
    import reference as R

    rng = np.random.default_rng(2026)
    durs = np.sort(rng.uniform(3.0, 3.7, n))
    paths = []
    for k, dur in enumerate(durs):
        r = np.random.default_rng([16, k])
        fr = {"Fc": float(r.uniform(0.08, 0.16)), "Fs": float(r.uniform(0.2, 0.3))}
        c = R.LogCase(seed=k, params=R.full_params(fr), knots=R.triangle_knots(float(dur)), protocol="triangle",
                      fs=200.0, noise_pct=0.5)
        paths.append(R.write_csv(os.path.join(d, f"log{k}.csv"), R.make_log(c)))
    return paths


def _child(mode, paths):
    import valvejax as vj
    from valvejax._fit.problem import bucket_length

    logs = [vj.read_log(p) for p in paths]
    out = {"n": [lg.n for lg in logs], "bucket": [bucket_length(lg.n) for lg in logs]}
    for tag in ("cold", "warm"):
        t0 = time.perf_counter()
        res = vj.fit_many(vj.thesis(), logs, NAMES, multistart=0, max_iter=8, pad=(mode == "padded"))
        out[tag] = time.perf_counter() - t0
    out["results"] = [{"values": r.values, "stderr": r.stderr, "cost": r.cost, "status": r.status} for r in res]
    print("RESULT " + json.dumps(out))


def _single():
    import valvejax as vj
    from valvejax._fit.problem import bucket_length

    lg = vj.read_log(os.path.join(os.path.dirname(vj.__file__), "data", "ramp_valve_A.csv"))
    t, res = {True: [], False: []}, {}
    for pad in (True, False, True, False):  # the first two compile
        t0 = time.perf_counter()
        res[pad] = vj.fit(vj.thesis(), lg, NAMES, pad=pad)
        t[pad].append(time.perf_counter() - t0)
    for _ in range(REPEATS - 1):
        for pad in (True, False):
            t0 = time.perf_counter()
            vj.fit(vj.thesis(), lg, NAMES, pad=pad)
            t[pad].append(time.perf_counter() - t0)
    out = {"n": lg.n, "bucket": bucket_length(lg.n), "padded": float(np.median(t[True][1:])),
           "unpadded": float(np.median(t[False][1:])),
           "dv": max(abs(res[True].values[n] / res[False].values[n] - 1) for n in NAMES)}
    print("RESULT " + json.dumps(out))


def _run(mode, paths):
    with tempfile.TemporaryDirectory() as cache:
        env = {**os.environ, "VALVEJAX_CACHE_DIR": cache, "JAX_COMPILATION_CACHE_DIR": os.path.join(cache, "jax"),
               "JAX_LOG_COMPILES": "1", "JAX_ENABLE_X64": "1"}
        env.setdefault("XLA_FLAGS", "--xla_cpu_multi_thread_eigen=false")  # the command line's options
        t0 = time.perf_counter()
        p = subprocess.run([sys.executable, __file__, "--child", mode, *paths], env=env, capture_output=True,
                           text=True, timeout=3600)
        wall = time.perf_counter() - t0
    if p.returncode != 0:
        raise RuntimeError(p.stderr[-3000:])
    res = json.loads(p.stdout.split("RESULT ", 1)[1])
    xla = [float(x) for x in re.findall(r"Finished XLA compilation of \S+ in ([0-9.e-]+) sec", p.stderr)]
    big = [float(x) for x in xla if float(x) >= 0.5]
    res.update(process_s=wall, n_xla=len(xla), xla_s=sum(xla), n_big=len(big), big_s=sum(big))
    return res


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--n", type=int, default=8)
    ap.add_argument("--child", default=None)
    ap.add_argument("paths", nargs="*")
    a = ap.parse_args()
    if a.child == "single":
        return _single()
    if a.child:
        return _child(a.child, a.paths)
    with tempfile.TemporaryDirectory() as d:
        paths = _make_logs(d, a.n)
        runs = {m: _run(m, paths) for m in ("padded", "unpadded")}
        one = _run("single", [])
    P, U = runs["padded"], runs["unpadded"]
    dv = max(abs(rp["values"][n] / ru["values"][n] - 1) for rp, ru in zip(P["results"], U["results"]) for n in NAMES)
    ds = max(abs(rp["stderr"][n] / ru["stderr"][n] - 1) for rp, ru in zip(P["results"], U["results"]) for n in NAMES)
    dc = max(abs(rp["cost"] / ru["cost"] - 1) for rp, ru in zip(P["results"], U["results"]))
    same_status = [rp["status"] for rp in P["results"]] == [ru["status"] for ru in U["results"]]
    lines = [
        "# Length padding in the batched fit (`benchmarks/bench_padding.py`)", "",
        f"Machine: {platform.machine()}, {os.cpu_count()} cores (shared). {a.n} reference logs of "
        f"{len(set(P['n']))} lengths ({min(P['n'])}-{max(P['n'])} samples at 200 Hz; padded lengths "
        f"{', '.join(str(b) for b in sorted(set(P['bucket'])))}), Fc and Fs, no extra starts, 8 LM iterations; "
        "each mode in a fresh process with an empty compilation cache, the modes one after the other.", "",
        "| mode | process s | cold fit_many s | warm fit_many s | XLA programs | XLA s | programs >= 0.5 s | their s |",
        "|---|---:|---:|---:|---:|---:|---:|---:|"]
    for m, r in runs.items():
        lines.append(f"| {m} | {r['process_s']:.1f} | {r['cold']:.1f} | {r['warm']:.2f} | {r['n_xla']} | "
                     f"{r['xla_s']:.1f} | {r['n_big']} | {r['big_s']:.1f} |")
    lines += ["", f"Cold run, padded over unpadded: {P['cold'] / U['cold']:.2f}; warm run: {P['warm'] / U['warm']:.2f} "
              "(padding simulates the added samples too). Results, padded against unpadded: largest relative "
              f"difference {dv:.1e} in the estimates, {ds:.1e} in the standard errors, {dc:.1e} in the cost; "
              f"statuses {'equal' if same_status else 'DIFFERENT'}.", "",
              f"One `fit` of one log (`ramp_valve_A.csv`, {one['n']} samples padded to {one['bucket']}, Fc and Fs, the "
              f"fit's defaults otherwise), warm, median of {REPEATS} alternating runs: padded {one['padded']:.2f} s, "
              f"unpadded {one['unpadded']:.2f} s, ratio {one['padded'] / one['unpadded']:.3f}; estimates equal to "
              f"{one['dv']:.1e}. (A log just above a padded length pays up to 1/8 more simulated samples.)", ""]
    text = "\n".join(lines)
    print(text)
    write_text_atomic(os.path.join(HERE, "results", "bench_padding.md"), text)


if __name__ == "__main__":
    main()
