"""A fleet's logs on Dask (issue 15): throughput of `valvejax identify` run
serially (one process, vmapped batches of up to BATCH_CHUNK logs), log by log
(no batching), and on a LocalCluster of 1 and 2 workers, side by side in one
run on this machine; the cost of a fresh worker's first work unit with and
without the shared compilation cache; Dask's per-task overhead; a projection
to 1000 logs.

Logs: the independent reference simulator (tests/reference.py), 4 s triangle
ramps at 250 Hz, friction drawn over the identification range, noise 0.3-1 %.
Two settings: the CLI defaults (LuGre, multi-start when needed, 60 LM
iterations) on `--n-default` logs, and a quick fit (`--fit Fc,Fs --multistart
0 --max-iter 8`) on `--n-quick` logs (200: the issue's batch). Every command
runs as a user runs it (a subprocess), all sharing one compilation cache that
a first run warmed (unless said otherwise), and every run's summary.csv and
valve files are compared with the serial run's.

    python benchmarks/bench_fleet.py [--n-quick 200] [--n-default 32] [--out benchmarks/results/bench_fleet.md]
    python benchmarks/bench_fleet.py --only-scale 200 [--pairs 2] --keep DIR    (CLI defaults, serial / 2 workers)
    python benchmarks/bench_fleet.py --only-chunks --keep DIR                   (--chunk 16 against --chunk 1)
"""

import argparse
import json
import os
import resource
import shutil
import subprocess
import sys
import tempfile
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.join(HERE, "..", "tests"))

import reference as R  # noqa: E402

QUICK = ["--fit", "Fc,Fs", "--multistart", "0", "--max-iter", "8"]


def make_logs(folder, n, seed0=150):
    os.makedirs(folder, exist_ok=True)
    paths = []
    for k in range(n):
        path = os.path.join(folder, f"log{k:04d}.csv")
        if os.path.exists(path):  # made by an earlier run with --keep (deterministic per seed)
            paths.append(path)
            continue
        rng = np.random.default_rng([seed0, k])
        c = R.LogCase(seed=k, params=R.full_params(R.random_friction(rng)), knots=R.triangle_knots(4.0),
                      protocol="triangle", fs=250.0, noise_pct=float(rng.uniform(0.3, 1.0)))
        paths.append(R.write_csv(path, R.make_log(c)))
    return paths


def n_entries(cache):
    return sum(len(fs) for _, _, fs in os.walk(cache)) if os.path.isdir(cache) else 0


def identify(logs, out, cache, *extra, xla_flags=None, env_extra=None):
    """Run the CLI; returns wall s, CPU s (this process's waited-for descendants), new cache entries, stderr."""
    env = {**os.environ, "VALVEJAX_CACHE_DIR": cache, **(env_extra or {})}
    env.pop("XLA_FLAGS", None)
    if xla_flags:
        env["XLA_FLAGS"] = xla_flags
    before = n_entries(cache)
    ru0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    p = subprocess.run([sys.executable, "-m", "valvejax", "identify", *logs, "--out", out, "--quiet", *extra],
                       env=env, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    ru1 = resource.getrusage(resource.RUSAGE_CHILDREN)
    if p.returncode not in (0, 1):
        raise RuntimeError(p.stderr[-3000:])
    cpu = (ru1.ru_utime - ru0.ru_utime) + (ru1.ru_stime - ru0.ru_stime)
    return {"wall": wall, "cpu": cpu, "new_entries": n_entries(cache) - before, "stderr": p.stderr}


def results(out):
    """summary.csv's text and every valve file without its wall time."""
    with open(os.path.join(out, "summary.csv")) as fh:
        summary = fh.read()
    files = {}
    for name in sorted(os.listdir(out)):
        if name.endswith(".valve.json"):
            with open(os.path.join(out, name)) as fh:
                d = json.load(fh)
            d["identification"].pop("time_s", None)
            files[name] = d
    return summary, files


def unit_times(out, size):
    """Mean per-log time_s of the first and of the later work units (a worker's logs in file order)."""
    ts = []
    for name in sorted(os.listdir(out)):
        if name.endswith(".valve.json"):
            with open(os.path.join(out, name)) as fh:
                ts.append(json.load(fh)["identification"]["time_s"])
    return float(np.mean(ts[:size])), float(np.mean(ts[size:]))


BATCH_CODE = """
import sys, time, json
import valvejax as vj
from valvejax._jit_cache import enable_persistent_cache
enable_persistent_cache(sys.argv[1])
logs = [vj.read_log(p) for p in sys.argv[3:]]
batch = sys.argv[2] == "batch"
kw = dict(multistart=0, max_iter=8)
vj.fit_many(vj.thesis(), logs[:16], ("Fc", "Fs"), batch=batch, **kw)  # compile (or load) first
t0 = time.perf_counter()
vj.fit_many(vj.thesis(), logs[16:], ("Fc", "Fs"), batch=batch, **kw)
print(json.dumps({"s": time.perf_counter() - t0, "n": len(logs) - 16}))
"""


def batch_vs_one_by_one(logs, cache):
    """Warm per-log cost of `fit_many` in one process: vmapped batches against log by log (quick fit)."""
    out = {}
    for mode in ("batch", "one"):
        env = {**os.environ}
        env.pop("XLA_FLAGS", None)
        p = subprocess.run([sys.executable, "-c", BATCH_CODE, os.path.join(cache, "..", "cache_batch"), mode, *logs],
                           env=env, capture_output=True, text=True)
        if p.returncode:
            raise RuntimeError(p.stderr[-3000:])
        d = json.loads(p.stdout.strip().splitlines()[-1])
        out[mode] = d["s"] / d["n"]
    return out


def task_overhead(n_tasks=1000):
    """Dask's round trip per task on a LocalCluster of 2 single-threaded workers (no-op tasks)."""
    import distributed

    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=":0",
                                  silence_logs=40) as cl, distributed.Client(cl) as client:
        client.gather(client.map(abs, range(10)))
        t0 = time.perf_counter()
        client.gather(client.map(abs, range(n_tasks), pure=False))
        return (time.perf_counter() - t0) / n_tasks


def eigen_threads(logs, work, cache):
    """The serial quick fit with XLA's default multithreaded Eigen against the command line's single-threaded
    one (each run twice: the first fills the cache for its options, the second is timed)."""
    out = {}
    for label, flags in (("single-threaded Eigen (the command line's)", None),
                         ("multithreaded Eigen (XLA's default)", "--xla_cpu_multi_thread_eigen=true")):
        walls = []
        for k in range(2):
            o = os.path.join(work, f"eigen_{flags is None}_{k}")
            shutil.rmtree(o, ignore_errors=True)
            walls.append(identify(logs, o, cache, *QUICK, xla_flags=flags)["wall"])
        out[label] = (walls[1], results(o))
    return out


def eigen_section(ev, n):
    (l1, (w1, r1)), (l2, (w2, r2)) = ev.items()
    return ["## XLA's Eigen threads (serial, quick fit, warm cache)", "",
            f"- {n} logs: {l1} {w1:.1f} s, {l2} {w2:.1f} s (ratio {w2 / w1:.2f}); results equal bit for bit: "
            f"{'yes' if r1 == r2 else 'no'}.", ""]


def append_section(path, lines):
    """Append a section's lines to the results file and print them."""
    with open(path, "a") as fh:
        fh.write("\n" + "\n".join(lines) + "\n")
    print("\n".join(lines))


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n-quick", type=int, default=200)
    ap.add_argument("--n-default", type=int, default=32)
    ap.add_argument("--out", default=os.path.join(HERE, "results", "bench_fleet.md"))
    ap.add_argument("--keep", default=None, help="keep the work folder here")
    ap.add_argument("--only-eigen", action="store_true",
                    help="only the Eigen-threads comparison, appended to --out (the work folder of --keep reused)")
    ap.add_argument("--only-scale", type=int, default=0, metavar="N",
                    help="only the CLI defaults on N logs, serial and 2 workers, with the cache of an earlier run "
                    "(--keep), appended to --out")
    ap.add_argument("--pairs", type=int, default=2, help="with --only-scale: serial / 2-worker pairs, in alternation")
    ap.add_argument("--only-chunks", action="store_true",
                    help="only --chunk 16 against --chunk 1 at the CLI defaults on --n-default logs, serial, appended to --out")
    a = ap.parse_args()
    if a.only_scale:
        work = a.keep or tempfile.mkdtemp(prefix="bench_fleet_")
        cache = os.path.join(work, "cache")
        logs = make_logs(os.path.join(work, "logs_200"), a.only_scale)  # the first N of the quick runs' logs
        runs, ref, same = [], None, "yes"
        # serial and 2 workers in alternation (the host's speed drifts: each 2-worker run is compared with the
        # serial runs beside it); the first serial run compiles what the cache lacks
        for k in range(2 * a.pairs):
            tag, opts = ("serial", []) if k % 2 == 0 else ("Dask, 2 workers", ["--workers", "2"])
            out = os.path.join(work, f"scale_{k}")
            shutil.rmtree(out, ignore_errors=True)
            r = identify(logs, out, cache, *opts)
            res = results(out)
            if ref is not None and res != ref:
                same = "NO"
            ref = ref or res
            runs.append((tag, r, time.strftime("%H:%M")))
            print(tag, r["wall"], r["cpu"], r["new_entries"], flush=True)
        lines = [f"## The issue's batch at the CLI defaults: {a.only_scale} logs, serial and 2 workers in alternation "
                 f"(units of 16; `--only-scale {a.only_scale} --pairs {a.pairs}`)", "",
                 "| run | ended | wall s | CPU s | logs/min | serial wall / this (2 workers: each serial run beside it) "
                 "| new cache entries |", "|---|---|---:|---:|---:|---|---:|"]
        for k, (tag, r, end) in enumerate(runs):
            ratio = ""
            if k % 2:
                beside = [runs[j][1]["wall"] for j in (k - 1, k + 1) if j < len(runs)]
                ratio = ", ".join(f"{w / r['wall']:.2f}" for w in beside)
            lines.append(f"| {tag} | {end} | {r['wall']:.0f} | {r['cpu']:.0f} | {60 * a.only_scale / r['wall']:.2f} | "
                         f"{ratio} | {r['new_entries']} |")
        lines += ["", f"Results equal to the first serial run's (summary.csv, valve files but their wall time): {same}.",
                  ""]
        return append_section(a.out, lines)
    if a.only_chunks:
        work = a.keep or tempfile.mkdtemp(prefix="bench_fleet_")
        cache = os.path.join(work, "cache")
        logs = make_logs(os.path.join(work, f"logs_{a.n_default}"), a.n_default)
        sizes = (16, 1)
        walls = {s: [] for s in sizes}
        for rep in range(3):  # rep 0 compiles what the cache lacks (not counted)
            for s in sizes:
                out = os.path.join(work, f"chunk_{s}")
                shutil.rmtree(out, ignore_errors=True)
                r = identify(logs, out, cache, "--chunk", str(s))
                if rep:
                    walls[s].append(r["wall"])
                print(rep, s, r["wall"], r["cpu"], r["new_entries"], flush=True)
        lines = [f"## Vmapped batch against log by log at the CLI defaults (`--only-chunks`, {a.n_default} logs, serial, "
                 "warm, in alternation)", "",
                 "| `--chunk` | wall s (each run) | median |", "|---:|---|---:|"]
        for s in sizes:
            lines.append(f"| {s} | {', '.join(f'{w:.1f}' for w in walls[s])} | {np.median(walls[s]):.1f} |")
        lines += ["", f"Log by log over batched: {np.median(walls[1]) / np.median(walls[16]):.2f}x the wall time.", ""]
        return append_section(a.out, lines)
    if a.only_eigen:
        work = a.keep or tempfile.mkdtemp(prefix="bench_fleet_")
        logs = make_logs(os.path.join(work, f"logs_{a.n_quick}"), a.n_quick)
        lines = eigen_section(eigen_threads(logs, work, os.path.join(work, "cache")), a.n_quick)
        return append_section(a.out, lines)
    work = a.keep or tempfile.mkdtemp(prefix="bench_fleet_")
    cache = os.path.join(work, "cache")
    rows = []
    t_start = time.perf_counter()
    for label, n, extra in (("quick fit (Fc, Fs; 8 iterations)", a.n_quick, QUICK),
                            ("CLI defaults (LuGre)", a.n_default, [])):
        logs = make_logs(os.path.join(work, f"logs_{n}"), n)
        tag = "quick" if extra else "default"
        runs = [("serial, cold cache (compiles)", []), ("serial (one process, vmapped batches)", []),
                ("Dask, 1 worker", ["--workers", "1"]), ("Dask, 2 workers", ["--workers", "2"])]
        if tag == "default":
            runs = [runs[0], runs[1], runs[3]]
        ref = None
        for i, (name, opts) in enumerate(runs):
            out = os.path.join(work, f"{tag}_{i}")
            shutil.rmtree(out, ignore_errors=True)
            r = identify(logs, out, cache, *extra, *opts)
            res = results(out)
            same = "reference" if ref is None else ("yes" if res == ref else "NO")
            ref = ref or res
            cores = int(opts[1]) if opts else 1
            rows.append({"setting": label, "run": name, "logs": n, "wall": r["wall"], "cpu": r["cpu"],
                         "per_min": 60 * n / r["wall"], "per_core_min": 60 * n / (r["wall"] * cores),
                         "same": same, "new": r["new_entries"]})
            print(rows[-1], flush=True)
    base = {s: next(r for r in rows if r["setting"] == s and r["run"].startswith("serial (one"))
            for s in {r["setting"] for r in rows}}
    # a fresh worker's first work unit against its later ones, with the warm shared cache and without a cache
    logs = make_logs(os.path.join(work, "logs_32"), 32, seed0=151)
    cold = {}
    no_store = {"VALVEJAX_EXPORTED": "off"}
    for label, c, env_extra, warm_up in (
            ("shared cache (warm) and its exported programs", cache, None, False),
            ("shared cache (warm), exported programs off (`VALVEJAX_EXPORTED=off`)", cache, no_store, True),
            ("no cache", "off", None, False)):
        out = os.path.join(work, f"first_{len(cold)}")
        if warm_up:  # the plain programs' compilations into the cache first (the store's runs compiled others)
            shutil.rmtree(out, ignore_errors=True)
            identify(logs, out, c, *QUICK, "--workers", "1", env_extra=env_extra)
        shutil.rmtree(out, ignore_errors=True)
        r = identify(logs, out, c, *QUICK, "--workers", "1", env_extra=env_extra)
        first, later = unit_times(out, 16)
        cold[label] = (first, later, r["new_entries"])
        print(label, first, later, flush=True)
    bvo = batch_vs_one_by_one(logs, cache)
    ovh = task_overhead()
    elapsed = time.perf_counter() - t_start

    q2 = next(r for r in rows if r["setting"].startswith("quick") and r["run"] == "Dask, 2 workers")
    per_log_2 = q2["wall"] / q2["logs"]
    lines = [
        "# A fleet on Dask: throughput, cache, overhead (`benchmarks/bench_fleet.py`)", "",
        f"Machine: {os.cpu_count()} cores (this project's shared CPU), no GPU. Measured in one run of "
        f"{elapsed / 60:.0f} min; every command a subprocess, as a user runs it. Logs from the independent reference "
        "simulator: 4 s triangle ramps at 250 Hz (1000 samples), friction drawn over the identification range.",
        "Work units of at most 16 logs of one length: 200 logs are 13 units (12 of 16, one of 8), 32 are 2.",
        "The command line keeps its programs exported (`valvejax/_exported.py`) beside the compilation cache: "
        "'cache entries' count both.", "",
        "| setting | run | logs | wall s | CPU s | logs/min | logs per core-minute | x serial | results = serial |"
        " new cache entries |", "|---|---|---:|---:|---:|---:|---:|---:|---|---:|"]
    for r in rows:
        lines.append(f"| {r['setting']} | {r['run']} | {r['logs']} | {r['wall']:.1f} | {r['cpu']:.0f} | "
                     f"{r['per_min']:.2f} | {r['per_core_min']:.2f} | "
                     f"{base[r['setting']]['wall'] / r['wall']:.2f} | {r['same']} | {r['new']} |")
    lines += ["", "Wall time includes starting the process (and the cluster: its workers import JAX and valvejax). "
              "The first row of each setting fills the shared cache; the others find every program in it. "
              "'x serial' is the warm serial run's wall time over this run's (throughput ratio, side by side). "
              "'results = serial': summary.csv byte for byte and every valve file but its wall time.", ""]
    lines += ["## A fresh worker's first work unit (1 worker, 32 logs in 2 units of 16, quick fit)", "",
              "| cache | per-log time, first unit s | later unit s | first / later | new cache entries |",
              "|---|---:|---:|---:|---:|"]
    for label, (first, later, new) in cold.items():
        lines.append(f"| {label} | {first:.2f} | {later:.2f} | {first / later:.2f} | {new} |")
    lines += ["", "## Vmapped batch against log by log (one process, `fit_many`, quick fit, warm)", "",
              f"- batched (16 logs per vmapped solve): {bvo['batch']:.3f} s per log; log by log: {bvo['one']:.3f} s "
              f"per log; ratio {bvo['one'] / bvo['batch']:.2f} (logs per core-minute {60 / bvo['batch']:.1f} against "
              f"{60 / bvo['one']:.1f}).", ""]
    lines += ["", "(per-log time: `identification.time_s`, the log's share of its unit's wall time, compilation or "
              "cache loading included.)", "",
              "## Overhead and projection", "",
              f"- Dask round trip per task (1000 no-op tasks, 2 workers): {1e3 * ovh:.2f} ms; a work unit holds up to "
              "16 logs, so this is negligible next to a fit.",
              f"- Projection to 1000 logs of this kind, 2 workers, quick fit: about {1000 * per_log_2 / 60:.0f} min "
              f"({per_log_2:.2f} s per log as measured at 200, startup included once there), plus "
              f"{-(-1000 // 16)} tasks x {1e3 * ovh:.1f} ms of scheduling; at the CLI defaults scale by the default "
              "rows' per-log cost. A warm shared cache adds no entries (the hit rate is 100 % once each length's "
              "programs exist).",
              "- No GPU was lent to this task: the vmapped batch was not timed on one.", ""]
    os.makedirs(os.path.dirname(a.out), exist_ok=True)
    with open(a.out, "w") as fh:
        fh.write("\n".join(lines) + "\n")
    print("\n".join(lines))
    if a.keep is None:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
