"""One blind diagnosis (`experiments/diagnose_blind.py`'s `one`: a log of
`tests/reference.py`, diagnosed with the CLI defaults) at two commits side by
side: for each (effect, seed) the two commits run at the same time, one per
core (the cores swapped from one log to the next), each from its own git
worktree, so that both see the same host. Prints each log's times, verdicts
and NRMSE after the hidden effect's refit, and the median time ratio.

    python benchmarks/diagnose_two_commits.py OLD NEW effect:seed [effect:seed ...] [--work /tmp/d2c]

Kept as it ran for benchmarks/README.md ("Diagnosis searches stop at the noise floor").
"""

import argparse
import json
import os
import subprocess
import sys

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
REPO = os.path.dirname(HERE)

RUN = """
import json, sys, tempfile
sys.path.insert(0, {wt!r} + "/experiments")
import valvejax
assert valvejax.__file__.startswith({wt!r}), valvejax.__file__
import diagnose_blind as B
with tempfile.TemporaryDirectory() as tmp:
    row = B.one({effect!r}, {seed}, tmp)
print("ROW " + json.dumps(row, default=str))
"""


def worktree(work: str, commit: str) -> str:
    wt = os.path.join(work, f"wt_{commit}")
    if not os.path.isdir(wt):
        subprocess.run(["git", "-C", REPO, "worktree", "add", "--detach", "-q", wt, commit], check=True)
    return wt


def start(wt: str, core: int, effect: str, seed: int):
    env = dict(os.environ, PYTHONPATH=wt)
    code = RUN.format(wt=wt, effect=effect, seed=seed)
    # (cwd = the worktree: `python -c` puts the working directory first on sys.path, before PYTHONPATH)
    return subprocess.Popen(["taskset", "-c", str(core), sys.executable, "-c", code], env=env, cwd=wt,
                            stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)


def row_of(proc) -> dict:
    out, _ = proc.communicate()
    for line in out.splitlines():
        if line.startswith("ROW "):
            return json.loads(line[4:])
    return {"error": f"no result (exit {proc.returncode})"}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("old")
    ap.add_argument("new")
    ap.add_argument("cases", nargs="+", help="effect:seed")
    ap.add_argument("--work", default="/tmp/d2c")
    a = ap.parse_args()
    os.makedirs(a.work, exist_ok=True)
    wts = {c: worktree(a.work, c) for c in (a.old, a.new)}
    ratios = []
    print(f"| log | {a.old} s | {a.new} s | new / old | verdict {a.old} | verdict {a.new} | "
          f"hidden refit / floor {a.old} | {a.new} |")
    print("|---|---:|---:|---:|---|---|---:|---:|")
    for k, case in enumerate(a.cases):
        effect, seed = case.split(":")
        cores = (0, 1) if k % 2 == 0 else (1, 0)
        procs = {c: start(wts[c], core, effect, int(seed)) for c, core in zip((a.old, a.new), cores)}
        rows = {c: row_of(p) for c, p in procs.items()}
        o, n = rows[a.old], rows[a.new]
        with open(os.path.join(a.work, "rows.jsonl"), "a") as fh:
            for c in (a.old, a.new):
                fh.write(json.dumps({"commit": c, **rows[c]}, default=str) + "\n")
        if "error" in o or "error" in n:
            print(f"| {case} | {o.get('error', '')} | {n.get('error', '')} | | | | | |")
            continue
        ratios.append(n["time_s"] / o["time_s"])

        def hr(r):
            x = r.get("hidden_refit_over_floor")
            return "-" if x is None else f"{x:.3f}"

        print(f"| {case} ({o['protocol']} {o['duration']:.0f} s, {o['fs']:.0f} Hz) | {o['time_s']:.0f} | "
              f"{n['time_s']:.0f} | {ratios[-1]:.2f} | {o['verdict'] or '-'} ({o['verdict_kind']}) | "
              f"{n['verdict'] or '-'} ({n['verdict_kind']}) | {hr(o)} | {hr(n)} |", flush=True)
    if ratios:
        print(f"\nmedian new / old time: {np.median(ratios):.2f} over {len(ratios)} logs")


if __name__ == "__main__":
    main()
