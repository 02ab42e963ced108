"""Identification on logs valvejax did not make (issue 12): a study over random
logs from the independent simulator `tests/reference.py`.

For each seed: the reference draws friction over the global range (Fc 0.02-0.5 N,
Fs/Fc 1.05-3, vs 1e-5-1e-3 m/s, sigma0 1e4-1e6 N/m), a protocol (10-60 s ramps
of four shapes), sampling (500 Hz-5 kHz), noise, drive and dither, and writes the
log as a CSV. valvejax then

1. fits from the TRUE parameters (no guess, no scan): the relative standard errors
   there say which parameters the log determines (rel. SE <= 5 %: "determined");
2. fits from the thesis preset with the CLI defaults (`valvejax identify LOG`:
   `fit_many(thesis, [log], LUGRE)`), never from the truth.

Reported: the success rate on the determined parameters (within 10 % and 5 % of
the truth), SE coverage (truth within 3 SE, all estimates), the status counts,
the undetermined parameters flagged, the worst cases, the time per log.

    python experiments/identify_study.py [--n 50] [--seed0 0] [--out experiments/results/identify_study.md]
        [--truth-from OLD.jsonl]   (step 1 copied from an earlier run's rows of the same seeds)
        [--seeds S ...]            (these seeds only; the rows already in OUT.jsonl are kept)
"""

import argparse
import json
import os
import sys
import tempfile
import time

import jax
import numpy as np

import valvejax as vj

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.join(HERE, "..", "tests"))
import reference as R  # noqa: E402

NAMES = vj.LUGRE
DETERMINED_REL_SE = 0.05


TRUTH_KEYS = ("conditioning", "rel_se_at_truth", "cost_over_floor_at_truth", "truth_error", "determined")
"""What `at_truth` computes (the same for a seed whatever the search does); `--truth-from` copies them."""


def at_truth(case, log, truth, truth_valve) -> dict:
    """The conditioning and the fit from the TRUE parameters: which parameters the log determines."""
    row = {}
    try:
        row["conditioning"] = float(R.conditioning(case)) if case.dither is None and case.duration <= 35 else None
    except Exception:
        row["conditioning"] = None
    try:
        at = vj.fit(truth_valve, log, NAMES, guess=False, scan=False, multistart=0)
        row["rel_se_at_truth"] = {k: float(at.stderr[k] / max(abs(truth[k]), 1e-300)) for k in NAMES}
        row["cost_over_floor_at_truth"] = float(getattr(at, "noise_ratio", np.nan))
    except Exception as exc:  # the truth itself may fail to simulate (reported)
        row["rel_se_at_truth"] = {k: np.inf for k in NAMES}
        row["truth_error"] = str(exc)
    row["determined"] = [k for k in NAMES if row["rel_se_at_truth"][k] <= DETERMINED_REL_SE]
    return row


def one(seed: int, tmp: str, prior: dict | None = None) -> dict:
    """One seed's row; `prior`: an earlier row of the seed whose `TRUTH_KEYS` are reused (same log)."""
    case = R.random_identification_case(seed)
    t0 = time.perf_counter()
    lg_d = R.make_log(case)
    t_gen = time.perf_counter() - t0
    path = os.path.join(tmp, f"id_{seed:03d}.csv")
    R.write_csv(path, lg_d)
    log = vj.read_log(path)
    truth = {k: float(case.params[k]) for k in NAMES}
    base = vj.thesis()
    truth_valve = vj.set_params(base, {k: float(case.params[k]) for k in case.params if k in vj.param_names(base)})
    row = dict(seed=seed, protocol=case.protocol, duration=case.duration, fs=case.fs, drive=case.drive,
               log_current=case.log_current, dither=case.dither, noise_pct=case.noise_pct, truth=truth,
               gen_s=t_gen)
    if prior is not None:
        if json.loads(json.dumps(prior["truth"])) != json.loads(json.dumps(truth)):
            raise ValueError(f"seed {seed}: the --truth-from row has another truth")
        row.update({k: prior[k] for k in TRUTH_KEYS if k in prior}, truth_from=True)
    else:
        row.update(at_truth(case, log, truth, truth_valve))
    t1 = time.perf_counter()
    res = vj.fit_many(base, [log], NAMES)[0]
    row["fit_s"] = time.perf_counter() - t1
    if isinstance(res, Exception):
        row.update(status="failed", reason=str(res), values={}, stderr={})
        return row
    row.update(values={k: float(res.values[k]) for k in NAMES}, stderr={k: float(res.stderr[k]) for k in NAMES},
               identifiable={k: bool(res.identifiable[k]) for k in NAMES}, fit_pct=float(res.fit_pct[0]),
               status=getattr(res, "status", "ok" if res.converged else "suspect"),
               reason=getattr(res, "status_reason", res.message), noise_ratio=float(getattr(res, "noise_ratio", np.nan)),
               converged=bool(res.converged), advice=list(res.advice), n_starts=int(res.n_starts))
    return row


def summarise(rows, note: str = "") -> str:
    def rel(r, k):
        return abs(r["values"][k] / r["truth"][k] - 1.0) if k in r.get("values", {}) else np.inf

    det = [(r, k) for r in rows for k in r["determined"]]
    w10 = sum(rel(r, k) <= 0.10 for r, k in det)
    w5 = sum(rel(r, k) <= 0.05 for r, k in det)
    est = [(r, k) for r in rows for k in NAMES if k in r.get("values", {})]
    cov = sum(abs(r["values"][k] - r["truth"][k]) <= 3 * r["stderr"][k] for r, k in est)
    conf_wrong = [(r, k) for r, k in est if r["status"] == "ok" and r["stderr"][k] / abs(r["values"][k]) <= 0.05
                  and rel(r, k) > 0.10]
    undet = [(r, k) for r in rows for k in NAMES if k not in r["determined"] and k in r.get("identifiable", {})]
    undet_flagged = sum(not r["identifiable"][k] for r, k in undet)
    status = {}
    for r in rows:
        status[r["status"]] = status.get(r["status"], 0) + 1
    lines = ["# Identification study: random logs from the independent reference simulator", "",
             f"`python experiments/identify_study.py --n {len(rows)}` (CLI defaults: `fit_many(thesis, [log], LUGRE)`, "
             "started from the thesis preset, never from the truth). Logs from `tests/reference.py`; a parameter is "
             f"*determined* by a log when valvejax's relative standard error, fitting from the truth, is at most "
             f"{100 * DETERMINED_REL_SE:.0f} %.", "", *([note, ""] if note else []),
             "| measure | value |", "|---|---|",
             f"| logs | {len(rows)} ({sum(r['dither'] is not None for r in rows)} with dither) |",
             f"| determined parameters | {len(det)} |",
             f"| determined within 10 % of the truth | {w10} / {len(det)} = {100 * w10 / max(len(det), 1):.1f} % |",
             f"| determined within 5 % of the truth | {w5} / {len(det)} = {100 * w5 / max(len(det), 1):.1f} % |",
             f"| all estimates with the truth within 3 SE | {cov} / {len(est)} = {100 * cov / max(len(est), 1):.1f} % |",
             f"| estimates `ok` with rel. SE <= 5 % but > 10 % off | {len(conf_wrong)} |",
             f"| undetermined parameters flagged not identifiable | {undet_flagged} / {len(undet)} |",
             f"| status | {', '.join(f'{k}: {v}' for k, v in sorted(status.items()))} |",
             f"| fit time per log (s): median, max | {np.median([r['fit_s'] for r in rows]):.2f}, "
             f"{max(r['fit_s'] for r in rows):.2f} |",
             "| cost / noise floor at the truth (fit from the truth): median, 5-95 % | "
             + ", ".join(f"{v:.3f}" for v in np.nanpercentile([r.get("cost_over_floor_at_truth", np.nan) for r in rows],
                                                                [50, 5, 95])) + " |",
             f"| fit time per 30 s of log (s): median, max | {np.median([30 * r['fit_s'] / r['duration'] for r in rows]):.2f}, "
             f"{max(30 * r['fit_s'] / r['duration'] for r in rows):.2f} |", ""]
    worst = sorted(det, key=lambda rk: -rel(*rk))[:8]
    lines += ["## Worst determined estimates", "", "| seed | param | truth | estimate | rel. error | SE | status | log |",
              "|---|---|---|---|---|---|---|---|"]
    for r, k in worst:
        lines.append(f"| {r['seed']} | {k} | {r['truth'][k]:.4g} | {r['values'].get(k, float('nan')):.4g} | "
                     f"{100 * rel(r, k):.1f} % | {r['stderr'].get(k, float('nan')):.2g} | {r['status']} | "
                     f"{r['protocol']} {r['duration']:.0f} s, {r['fs']:.0f} Hz, {r['drive']}, "
                     f"{'dither' if r['dither'] else 'no dither'}, noise {r['noise_pct']:.2g} % |")
    lines += ["", "## Every log", "", "| seed | log | determined | Fc truth / est | Fs truth / est | status | reason | fit s |",
              "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        v = r.get("values", {})
        lines.append(f"| {r['seed']} | {r['protocol']} {r['duration']:.0f} s {r['fs']:.0f} Hz {r['drive']}"
                     f"{' dither' if r['dither'] else ''} | {','.join(r['determined']) or '-'} | "
                     f"{r['truth']['Fc']:.4g} / {v.get('Fc', float('nan')):.4g} | "
                     f"{r['truth']['Fs']:.4g} / {v.get('Fs', float('nan')):.4g} | {r['status']} | "
                     f"{str(r.get('reason', ''))[:80]} | {r['fit_s']:.1f} |")
    return "\n".join(lines) + "\n"


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--n", type=int, default=50)
    ap.add_argument("--seed0", type=int, default=0)
    ap.add_argument("--seeds", type=int, nargs="*", default=None,
                    help="run these seeds (instead of seed0 .. seed0 + n - 1)")
    ap.add_argument("--out", default=os.path.join(HERE, "results", "identify_study.md"))
    ap.add_argument("--note", default="", help="a paragraph for the results file (machine, commit, load)")
    ap.add_argument("--truth-from", default=None, metavar="JSONL",
                    help="reuse the truth's part (conditioning, fit from the truth) of the seeds in this earlier "
                         "study's rows (the same logs: the reference is seeded)")
    a = ap.parse_args(argv)
    prior = {}
    if a.truth_from:
        with open(a.truth_from) as fh:
            prior = {r["seed"]: r for r in map(json.loads, filter(str.strip, fh))}
    rows, done = [], {}
    jl = a.out + ".jsonl"  # one row per log, appended as each finishes: a re-run resumes
    if os.path.exists(jl):
        with open(jl) as fh:
            for line in fh:
                if line.strip():
                    r = json.loads(line)
                    done[r["seed"]] = r
    with tempfile.TemporaryDirectory() as tmp:
        for s in (a.seeds if a.seeds else range(a.seed0, a.seed0 + a.n)):
            if s in done:
                rows.append(done[s])
                continue
            r = json.loads(json.dumps(one(s, tmp, prior.get(s)), default=str))
            jax.clear_caches()  # each log has its own shapes: its compiled programs are not reused (memory)
            rows.append(r)
            with open(jl, "a") as fh:
                fh.write(json.dumps(r) + "\n")
            print(f"seed {s}: {r['status']} det={r['determined']} fit {r['fit_s']:.1f} s "
                  + " ".join(f"{k} {r['truth'][k]:.3g}/{r.get('values', {}).get(k, float('nan')):.3g}" for k in ("Fc", "Fs")),
                  flush=True)
    vj._data.io.write_text_atomic(a.out, summarise(rows, a.note))
    print(summarise(rows, a.note))


if __name__ == "__main__":
    main()
