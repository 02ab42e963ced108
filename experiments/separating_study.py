"""Does the separating experiment separate? (issue 13, point 4)

`diagnose` answers "cannot tell them apart" when two candidates fit a log about
equally well, and its advice names the experiment that would separate them
(`SEPARATING_EXPERIMENT`: ramps at two or more rates, reversals at several
amplitudes, holds at several levels). This study checks that advice on logs
from the independent simulator `tests/reference.py`, for the pairs that act
alike on one ramp:

- sensor_lag vs magnetic_hysteresis (both widen the loop: a lag widens it in
  proportion to the ramp rate, a play by a fixed current);
- position_friction vs pressure_friction (both make friction grow along the
  stroke: exp(kx x) against exp(kp p(x)), p growing with x^2).

For each pair and each of its two effects hidden at 1.5x its typical strength
(friction drawn at random over the identification range, a fixed seed), the
reference simulates

(a) one thesis-exp ramp of 30 s (the usual log), and
(b) the separating set: that ramp, the same ramp 5x faster (6 s), and a log
    of reversals at 1, 3 and 6 V around a hold at 6 V;

valvejax diagnoses each with `diagnose(thesis(), logs, candidates=pair)` (the
CLI defaults otherwise; the baseline friction refitted from the thesis preset,
never from the truth). Reported: each candidate's NRMSE after its refit against
the noise floor, the likelihood-ratio statistic of the runner-up against the
leader, and the verdict.

    python experiments/separating_study.py [--out experiments/results/separating_study.md] [--only EFFECT]
"""

import argparse
import json
import os
import sys
import tempfile
import time

import numpy as np

import valvejax as vj
from valvejax._data.io import write_text_atomic

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.join(HERE, "..", "tests"))
import reference as R  # noqa: E402

PAIRS = (("sensor_lag", "magnetic_hysteresis"), ("position_friction", "pressure_friction"))
STRENGTH = 1.5
FS = 1000.0
NOISE_PCT = 0.5
FILTER_HZ = 50.0


def reversal_knots(level=6.0, amplitudes=(1.0, 3.0, 6.0), rate=2.4, hold=2.0):
    """0 -> level, hold, then for each amplitude a: level + a -> level - a ->
    level at `rate` V/s, a hold between; back to 0 (knots [(t s, u V)])."""
    k = [(0.0, 0.0), (2.0, 0.0)]
    t = 2.0 + level / rate
    k.append((t, level))
    for a in amplitudes:
        hi, lo = min(level + a, 12.0), max(level - a, 0.0)
        t += hold
        k.append((t, level))
        t += (hi - level) / rate
        k.append((t, hi))
        t += (hi - lo) / rate
        k.append((t, lo))
        t += (level - lo) / rate
        k.append((t, level))
    t += hold
    k.append((t, level))
    t += level / rate
    k.append((t, 0.0))
    k.append((t + 2.0, 0.0))
    return k


def logs_for(effect, seed, protocol, tmp):
    rng = np.random.default_rng([1304, int(seed)])
    params = R.full_params(R.random_friction(rng))
    knot_sets = [("thesis_exp", R.thesis_exp_knots(30.0, 12.0))]
    if protocol == "separating":
        knot_sets += [("thesis_exp_fast", R.thesis_exp_knots(6.0, 12.0)), ("reversals", reversal_knots())]
    out, floors = [], []
    for j, (name, knots) in enumerate(knot_sets):
        case = R.DiagnosisCase(seed=int(seed) * 10 + j, params=params, knots=knots, protocol=name, fs=FS,
                               drive="voltage", log_current=False, dither=None,
                               effects={effect: R.effect_at(effect, STRENGTH)}, noise_pct=NOISE_PCT,
                               noise_filter_hz=FILTER_HZ, offset_q=0.05, effect=effect, strength=STRENGTH)
        d = R.make_log(case)
        path = os.path.join(tmp, f"sep_{effect}_{protocol}_{name}.csv")
        R.write_csv(path, d)
        out.append(vj.read_log(path))
        noise = np.asarray(d["q"]) - np.asarray(d["q_clean"]) - case.offset_q
        floors.append((float(np.sum(noise ** 2)), float(d["span"]), len(noise)))
    return out, floors, params


def one(pair, effect, protocol, seed, tmp):
    logs, floors, params = logs_for(effect, seed, protocol, tmp)
    t0 = time.perf_counter()
    dg = vj.diagnose(vj.thesis(), logs, candidates=list(pair))
    row = dict(pair=list(pair), effect=effect, protocol=protocol, seed=seed, n_logs=len(logs),
               friction={k: float(params[k]) for k in R.FRICTION_NAMES}, time_s=time.perf_counter() - t0,
               verdict=dg.verdict, verdict_kind=dg.verdict_kind, partial=dg.partial, verdict_text=dg.verdict_text)
    # error over the floor from the reference's clean output: RMS residual / RMS noise, pooled over the logs
    noise_ss = sum(f[0] for f in floors)
    for name in pair:
        fit = dg.refits.get(name)
        row[f"{name}_over_floor"] = None if fit is None else float(np.sqrt(
            sum(float(np.sum(np.asarray(r) ** 2)) for r in fit.residuals) / noise_ss))
    row["baseline_over_floor"] = float(np.sqrt(sum(float(np.sum(np.asarray(r) ** 2))
                                                   for r in dg.baseline.residuals) / noise_ss))
    rk = {r["effect"]: r for r in dg.ranking}
    row["lr_vs_leader"] = {n: rk[n].get("lr_vs_leader") for n in pair if n in rk}
    row["leader"] = dg.ranking[0]["effect"] if dg.ranking else None
    return row


def write_md(rows, out):
    lines = ["# Does the separating experiment separate? (issue 13, point 4)", "",
             "`python experiments/separating_study.py` (see its docstring): reference logs with one of the two "
             f"effects of a pair hidden at {STRENGTH}x typical, {FS:.0f} Hz, {NOISE_PCT} % noise through a "
             f"{FILTER_HZ:.0f} Hz sensor filter; `diagnose(thesis(), logs, candidates=pair)`. Error over the floor: "
             "RMS residual / RMS of the noise the reference added (pooled over the logs).", "",
             "| hidden | protocol | logs | baseline / floor | candidate A / floor | candidate B / floor | "
             "runner-up LR vs leader | verdict (kind) | s |", "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        a, b = r["pair"]
        fa, fb = r.get(f"{a}_over_floor"), r.get(f"{b}_over_floor")
        lr = ", ".join(f"{k} {v:.1f}" for k, v in (r.get("lr_vs_leader") or {}).items() if v is not None) or "-"
        lines.append(f"| {r['effect']} | {r['protocol']} | {r['n_logs']} | {r['baseline_over_floor']:.2f} | "
                     f"{a} {'-' if fa is None else f'{fa:.2f}'} | {b} {'-' if fb is None else f'{fb:.2f}'} | {lr} | "
                     f"{r['verdict'] or r['partial'] or '-'} ({r['verdict_kind']}) | {r['time_s']:.0f} |")
    write_text_atomic(out, "\n".join(lines) + "\n")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default=os.path.join(HERE, "results", "separating_study.md"))
    ap.add_argument("--only", default=None, help="only this hidden effect")
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args()
    jl = a.out + ".jsonl"
    rows = [json.loads(x) for x in open(jl)] if os.path.exists(jl) else []
    done = {(r["effect"], r["protocol"]) for r in rows}
    tmp = tempfile.mkdtemp()
    for pair in PAIRS:
        for effect in pair:
            if a.only and effect != a.only:
                continue
            for protocol in ("ramp", "separating"):
                if (effect, protocol) in done:
                    continue
                row = one(pair, effect, protocol, a.seed, tmp)
                with open(jl, "a", encoding="utf-8") as fh:
                    fh.write(json.dumps(row) + "\n")
                rows.append(row)
                write_md(rows, a.out)
                print(json.dumps({k: row[k] for k in row if k not in ("friction", "verdict_text")}), flush=True)


if __name__ == "__main__":
    main()
