"""Blind diagnosis (issue 13): logs whose hidden effect, strength and friction
valvejax does not know, from the independent simulator `tests/reference.py`.

For each (effect, seed) the reference draws a `random_diagnosis_case`: friction
over the identification range (Fc 0.02-0.5 N, Fs/Fc 1.05-3, vs 1e-5-1e-3 m/s,
sigma0 1e4-1e6 N/m), the effect at a strength log-uniform in 0.3-3x its typical
value (its own implementation of the effect, written from the physics), a
thesis-exp 30 s or a fast 4-8 s ramp, dither on 40 % of the logs, 500 Hz-2 kHz,
noise 0.3-2 % of the clean span through a 20-100 Hz sensor filter. The effects
are the ten of the library, two outside it (supply-pressure ripple on the flow,
friction periodic in position) and none (null).

valvejax then runs what `valvejax diagnose LOG --valve thesis.json` runs, with
the CLI defaults (and, since 2026-12-25, its one-thread XLA and persistent compilation cache): `diagnose(thesis(), [log])` (the baseline LuGre refitted from
the thesis preset, score tests and secant screen of every library effect, the
3 + 3 leaders refitted, alpha 0.01, 40 LM iterations per refit).

Judged against the truth: rank 1 (the hidden effect leads the ranking), a right
verdict (the hidden effect, `supported`), a wrong verdict (any other effect,
`supported`; for null and outside logs any `supported` verdict), and the error
after the hidden effect's refit over the noise floor, both computed from the
reference's clean output (RMS residual / clean span against RMS noise / clean
span), never from valvejax's estimates.

    python experiments/diagnose_blind.py [--per-effect 20] [--seed0 0] [--effects a,b,none]
        [--shard K/N] [--out experiments/results/diagnose_blind.md] [--summarise]

Rows go to OUT.jsonl as they finish (one JSON line each; a rerun skips the
(effect, seed) pairs already there, so the study resumes and can be split into
shards run as separate processes); the markdown summary is rewritten from all
rows after each one (atomic write).
"""

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time

import numpy as np

import valvejax as vj
from valvejax._cli.fleet import use_one_thread_xla
from valvejax._data.io import write_text_atomic
from valvejax._jit_cache import cache_root, enable_persistent_cache

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.join(HERE, "..", "tests"))
import reference as R  # noqa: E402

EFFECTS = tuple(R.LIBRARY) + tuple(R.OUTSIDE) + ("none",)
BANDS = ((0.3, 1.0), (1.0, 3.0))  # strength / typical; the last band includes 3


def _rms(a):
    a = np.asarray(a, float)
    return float(np.sqrt(np.mean(a * a)))


def one(effect: str, seed: int, tmp: str) -> dict:
    eff = None if effect == "none" else effect
    case = R.random_diagnosis_case(seed, eff)
    lg_d = R.make_log(case)
    path = os.path.join(tmp, f"blind_{effect}_{seed:03d}.csv")
    R.write_csv(path, lg_d)
    span = float(lg_d["span"])
    noise = np.asarray(lg_d["q"]) - np.asarray(lg_d["q_clean"]) - case.offset_q
    floor = _rms(noise) / span
    row = dict(effect=effect, seed=seed, strength=case.strength, protocol=case.protocol, duration=case.duration,
               fs=case.fs, dither=case.dither, noise_pct=case.noise_pct, noise_filter_hz=case.noise_filter_hz,
               friction={k: float(case.params[k]) for k in R.FRICTION_NAMES}, floor=floor)
    t0 = time.perf_counter()
    try:
        log = vj.read_log(path)
        dg = vj.diagnose(vj.thesis(), [log])
    except Exception as exc:  # reported as a row, the study goes on
        row.update(error=f"{type(exc).__name__}: {exc}", time_s=time.perf_counter() - t0)
        return row
    ranking = [r["effect"] for r in dg.ranking]

    def after(fit):
        return _rms(np.concatenate([np.asarray(r, float) for r in fit.residuals])) / span / floor

    row.update(time_s=time.perf_counter() - t0, leader=ranking[0] if ranking else None,
               rank=ranking.index(effect) + 1 if effect in ranking else None,
               verdict=dg.verdict, verdict_kind=dg.verdict_kind, partial=dg.partial,
               explained_pct=dg.explained_pct, floor_estimated=float(dg.noise_floor_nrmse),
               baseline_over_floor=after(dg.baseline),
               hidden_refit_over_floor=after(dg.refits[effect]) if effect in dg.refits else None,
               best_over_floor=after(dg.best_fit), refitted=sorted(dg.refits),
               verdict_text=dg.verdict_text, notes=list(dg.notes), commit=_commit())
    return row


def _commit() -> str | None:
    """The checkout's commit (and '+' when the tree has changes), or None outside git."""
    try:
        c = subprocess.run(["git", "-C", HERE, "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                           check=True).stdout.strip()
        dirty = subprocess.run(["git", "-C", HERE, "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, check=True).stdout.strip()
        return c + ("+" if dirty else "")
    except (OSError, subprocess.CalledProcessError):
        return None


def rows_of(out: str):
    """(the rows' file OUT.jsonl, its rows so far): one JSON object per line, [] before the first."""
    jl = out + ".jsonl"
    return jl, [json.loads(x) for x in open(jl)] if os.path.exists(jl) else []


def _pct(k, n):
    return f"{k}/{n} = {100.0 * k / n:.0f} %" if n else "-"


def summarise(rows, out, header):
    failed = [r for r in rows if "error" in r]
    rows = [r for r in rows if "error" not in r]
    lines = [header, ""]
    if failed:
        lines += [f"Diagnoses that raised instead of answering: {len(failed)} ("
                  + "; ".join(f"{r['effect']} seed {r['seed']}: {r['error'][:80]}" for r in failed) + ").", ""]
    lines.append("| effect | strength | logs | rank 1 | right verdict | wrong verdict | partial | "
                 "hidden refit / floor (median, max) | time s (median) |")
    lines.append("|---|---|---|---|---|---|---|---|---|")
    wrong_all, n_all = 0, 0
    for eff in EFFECTS:
        er = [r for r in rows if r["effect"] == eff]
        groups = [("all", er)] if eff in ("none",) + tuple(R.OUTSIDE) else \
            [(f"{lo:g}-{hi:g}x", [r for r in er if lo <= r["strength"] < hi or (hi == BANDS[-1][1] and r["strength"] == hi)])
             for lo, hi in BANDS]
        for band, g in groups:
            if not g:
                continue
            n = len(g)
            lib = eff in R.LIBRARY
            r1 = sum(r["leader"] == eff for r in g) if lib else None
            right = sum(r["verdict"] == eff and r["verdict_kind"] == "supported" for r in g) if lib else None
            wrong = sum(r["verdict"] is not None and r["verdict"] != eff and r["verdict_kind"] == "supported"
                        for r in g)
            part = sum(r["verdict_kind"] == "partial" for r in g)
            wrong_all += wrong
            n_all += n
            hr = [r["hidden_refit_over_floor"] for r in g if r.get("hidden_refit_over_floor") is not None]
            hrs = f"{np.median(hr):.2f}, {np.max(hr):.2f} ({len(hr)} refitted)" if hr else "not refitted"
            lines.append(f"| {eff} | {band} | {n} | {_pct(r1, n) if lib else '-'} | "
                         f"{_pct(right, n) if lib else '-'} | {_pct(wrong, n)} | {part} | {hrs} | "
                         f"{np.median([r['time_s'] for r in g]):.0f} |")
    nulls = [r for r in rows if r["effect"] == "none"]
    lines += ["", f"Wrong `supported` verdicts over all blind logs: {_pct(wrong_all, n_all)}. "
              f"Null logs with any verdict: {_pct(sum(r['verdict'] is not None for r in nulls), len(nulls))}."]
    t = [r["time_s"] for r in rows]
    t30 = [r["time_s"] for r in rows if r["duration"] >= 29]
    if t:
        lines.append(f"Time per log (s): median {np.median(t):.0f}, max {np.max(t):.0f}; 30 s logs: "
                     + (f"median {np.median(t30):.0f}, max {np.max(t30):.0f}" if t30 else "none yet") + ".")
    lines += ["", "## Every log", "",
              "| effect | seed | strength | protocol | fs | dither | noise % | leader (rank of hidden) | verdict "
              "(kind) | baseline / floor | hidden refit / floor | s | commit |",
              "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in sorted(rows, key=lambda r: (EFFECTS.index(r["effect"]), r["seed"])):
        hr = r.get("hidden_refit_over_floor")
        lines.append(f"| {r['effect']} | {r['seed']} | {r['strength']:.2f} | {r['protocol']} {r['duration']:.0f} s | "
                     f"{r['fs']:.0f} | {'yes' if r['dither'] else 'no'} | {r['noise_pct']:.2f} | "
                     f"{r['leader']} ({r['rank']}) | {r['verdict'] or r['partial'] or '-'} ({r['verdict_kind']}) | "
                     f"{r['baseline_over_floor']:.2f} | {'-' if hr is None else f'{hr:.2f}'} | {r['time_s']:.0f} | "
                     f"{r.get('commit') or '-'} |")
    write_text_atomic(out, "\n".join(lines) + "\n")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--per-effect", type=int, default=20)
    ap.add_argument("--seed0", type=int, default=0)
    ap.add_argument("--effects", default=",".join(EFFECTS))
    ap.add_argument("--shard", default="0/1", help="K/N: run the tasks whose index mod N is K")
    ap.add_argument("--out", default=os.path.join(HERE, "results", "diagnose_blind.md"))
    ap.add_argument("--summarise", action="store_true", help="only rewrite the markdown from the rows")
    ap.add_argument("--header", default=None, help="the markdown's first paragraph (default: the setup)")
    a = ap.parse_args()
    jl, rows = rows_of(a.out)
    header = a.header or ("# Blind diagnosis: hidden effects the code does not know (issue 13)\n\n"
                          "`python experiments/diagnose_blind.py` (see its docstring): logs from "
                          "`tests/reference.py` (`random_diagnosis_case`), diagnosed as `valvejax diagnose LOG "
                          "--valve thesis.json` does with the CLI defaults. Right verdict: the hidden effect, "
                          "`supported`; wrong verdict: another effect `supported` (for none / outside logs: any). "
                          "Error over the floor from the reference's clean output.")
    if a.summarise:
        summarise(rows, a.out, header)
        return
    # as `valvejax diagnose` runs (since 2026-12-25): one-thread XLA, the persistent compilation cache and the
    # exported programs ($VALVEJAX_CACHE_DIR, default ~/.cache/valvejax/jax), so that a study process loads what an
    # earlier one compiled (a first diagnosis spent about 45 % of its time compiling: benchmarks/README.md)
    use_one_thread_xla()
    enable_persistent_cache(cache_root(), exported=True)
    k, n = (int(v) for v in a.shard.split("/"))
    effects = [e for e in a.effects.split(",") if e]
    done = {(r["effect"], r["seed"]) for r in rows}
    tasks = [(e, s) for s in range(a.seed0, a.seed0 + a.per_effect) for e in effects]
    tasks = [t for i, t in enumerate(tasks) if i % n == k and t not in done]
    tmp = tempfile.mkdtemp()
    for eff, seed in tasks:
        row = one(eff, seed, tmp)
        with open(jl, "a", encoding="utf-8") as fh:  # one line per row: a crash loses at most the row in progress
            fh.write(json.dumps(row) + "\n")
            fh.flush()
            os.fsync(fh.fileno())
        rows = [json.loads(x) for x in open(jl)]
        summarise(rows, a.out, header)
        print(f"{eff} seed {seed}: leader {row.get('leader')}, verdict {row.get('verdict')} "
              f"({row.get('verdict_kind')}), {row.get('time_s', 0):.0f} s {row.get('error', '')}", flush=True)


if __name__ == "__main__":
    main()
