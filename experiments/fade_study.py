"""Where each library effect fades into the noise (issue 13's "below 1x, report where
each effect fades into the noise").

A diagnosis can name a missing effect only if the baseline without it (LuGre friction
refitted) leaves an error the effect can take away: `diagnose` needs the NRMSE down by
`min_gain` (10 %) and the effect's refit within 1.3x the noise floor, so a log whose
baseline is already within 1 / (1 - 0.1) = 1.11x the floor cannot carry a verdict (the
same bound as `diagnose`'s `reachable`). This study measures that property of the log,
not of the search:

- for each library effect and seed, the blind study's case (`tests/reference.py`,
  `random_diagnosis_case`: friction, protocol, sampling, dither and noise drawn at random,
  the same noise draw at every strength) is simulated by the reference at strengths
  STRENGTHS x typical, 0x the control (no effect: the refit should reach about 1.0x the floor);
- LuGre alone (the six friction parameters and the log's offset) is refitted with
  `vj.refit` from the **true** friction and from the friction fitted at the strength before
  (a continuation along the strengths), and, where both leave FADE or more, `diagnose`'s own
  baseline (`baseline_fit` from the thesis preset, as the CLI runs it) is tried too; the least
  is kept. A refit can stop above the best LuGre-only fit (the first run, refits from the
  truth only, put coil_drift 0 at 1.20x at 0.4x typical, where the diagnosis's baseline had
  found 1.01x at 0.47x), so each ratio is an upper bound of the best baseline's and each
  fade point a lower bound: below it no verdict is possible on that log;
- baseline / floor: the refit's RMS residual over the RMS of the reference's noise, both
  per clean span (as `diagnose_blind.py` computes it);
- the fade point: the strength where baseline / floor crosses FADE (1.11), interpolated
  log-linearly between the strengths that bracket it ("< 0.05" below the sweep, "> 3"
  above it).

Starting at the true friction is what makes this a measure of the log and not of the
search: the diagnosis itself never does it.

    python experiments/fade_study.py [--effects a,b] [--seeds 0,1,2] [--out experiments/results/fade_study.md]

The strengths of a case run in ascending order and stop once two are at or above FADE
(the fade point is then bracketed; "-" in the table). Rows go to OUT.jsonl as they finish
(a rerun skips the (effect, seed, strength) triples already there); the markdown is
rewritten from all rows after each case (atomic write).
"""

import argparse
import dataclasses
import json
import os
import sys
import tempfile
import time

import numpy as np

import valvejax as vj
from valvejax._data.io import write_text_atomic
from valvejax._diagnose import diagnose as D

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.join(HERE, "..", "tests"))
import reference as R  # noqa: E402
from diagnose_blind import _commit, _rms, rows_of  # noqa: E402  (the blind study's helpers: the same error measure)

STRENGTHS = (0.0, 0.05, 0.1, 0.2, 0.4, 0.8, 1.6, 3.0)  # x typical; 0: the control (no effect: about 1.0 expected)
FADE = 1.0 / (1.0 - 0.1)  # `diagnose`'s min_gain 0.1: a baseline below this x the floor carries no verdict


def one(effect: str, seed: int, k: float, tmp: str, prev: dict | None = None) -> dict:
    """The baseline / floor of (effect, seed) at k x typical: the least of LuGre refitted
    from the true friction, from `prev` (the friction fitted at the strength before, when
    given), and, where both leave FADE or more, `diagnose`'s own baseline (`baseline_fit`
    from the thesis preset, the CLI's: its refit, local fit and global phase)."""
    case0 = R.random_diagnosis_case(seed, effect)
    case = dataclasses.replace(case0, effects={effect: R.effect_at(effect, k)}, strength=float(k))
    lg_d = R.make_log(case)
    path = os.path.join(tmp, f"fade_{effect}_{seed:03d}_{k:g}.csv")
    R.write_csv(path, lg_d)
    span = float(lg_d["span"])
    floor = _rms(np.asarray(lg_d["q"]) - np.asarray(lg_d["q_clean"]) - case.offset_q) / span
    row = dict(effect=effect, seed=seed, strength=float(k), protocol=case.protocol, duration=case.duration,
               fs=case.fs, dither=case.dither is not None, noise_pct=case.noise_pct, floor=floor,
               drawn_strength=case0.strength)
    t0 = time.perf_counter()

    def ratio(rf):
        return _rms(np.concatenate([np.asarray(r, float) for r in rf.residuals])) / span / floor

    try:
        log = vj.read_log(path)
        truth = {n: float(case.params[n]) for n in R.FRICTION_NAMES}
        fits, failed = {}, {}
        starts = {"truth": lambda: vj.refit(vj.set_params(vj.thesis(), truth), [log], vj.LUGRE)}
        if prev:
            starts["previous"] = lambda: vj.refit(vj.set_params(vj.thesis(), prev), [log], vj.LUGRE)
        starts["cli_baseline"] = lambda: D.baseline_fit(vj.thesis(), [log], vj.LUGRE,
                                                        floor_nrmse=D.noise_floor_nrmse([log]))
        for name, run in starts.items():
            if name == "cli_baseline" and fits and min(ratio(f) for f in fits.values()) < FADE:
                break
            try:  # a start whose model fails is reported, the others count
                fits[name] = run()
            except ValueError as exc:
                failed[name] = str(exc)
        if not fits:
            raise ValueError("; ".join(f"{k}: {v}" for k, v in failed.items()))
        ratios = {n: ratio(f) for n, f in fits.items()}
        best = min(ratios, key=ratios.get)
        row.update(baseline_over_floor=ratios[best], ratios=ratios, best_start=best, failed_starts=failed,
                   fit_values={n: float(fits[best].values[n]) for n in vj.LUGRE},
                   time_s=time.perf_counter() - t0, commit=_commit())
    except Exception as exc:  # a row, the study goes on
        row.update(error=f"{type(exc).__name__}: {exc}", time_s=time.perf_counter() - t0)
    return row


def fade_point(ks, ratios):
    """The strength (x typical) where baseline / floor crosses FADE, log-linear between
    the bracketing strengths; a string outside the sweep."""
    ks, rs = np.asarray(ks, float), np.asarray(ratios, float)
    ks, rs = ks[ks > 0], rs[ks > 0]  # the control (0x) is not part of the sweep
    o = np.argsort(ks)
    ks, rs = ks[o], rs[o]
    above = rs >= FADE
    if not above.any():
        return f"> {ks[-1]:g}"
    j = int(np.argmax(above))  # the first strength at or above FADE
    if j == 0:
        return f"< {ks[0]:g}"
    x0, x1, y0, y1 = np.log(ks[j - 1]), np.log(ks[j]), rs[j - 1], rs[j]
    return float(np.exp(x0 + (FADE - y0) / (y1 - y0) * (x1 - x0))) if y1 > y0 else float(ks[j])


def summarise(rows, out, header):
    ok = [r for r in rows if "error" not in r]
    failed = [r for r in rows if "error" in r]
    lines = [header, ""]
    if failed:
        lines += [f"Refits that raised: {len(failed)} (" + "; ".join(
            f"{r['effect']} seed {r['seed']} at {r['strength']:g}x: {r['error'][:80]}" for r in failed) + ").", ""]
    lines += ["## Fade point per effect (strength x typical where LuGre alone leaves 1.11x the noise floor; "
              "a lower bound: see the docstring)", "",
              "| effect | cases | fade points (per case) | median | cases fading above 1x |",
              "|---|---|---|---|---|"]
    per_case = {}
    for r in ok:
        per_case.setdefault((r["effect"], r["seed"]), []).append(r)
    for eff in R.LIBRARY:
        cases = sorted(s for (e, s) in per_case if e == eff)
        if not cases:
            continue
        fps, unfinished = [], 0
        for s in cases:
            rr = per_case[(eff, s)]
            ks, rs = [r["strength"] for r in rr], [r["baseline_over_floor"] for r in rr]
            if max(ks) < STRENGTHS[-1] and not any(k > 0 and v >= FADE for k, v in zip(ks, rs)):
                unfinished += 1  # stopped before its crossing and before the last strength: no fade point yet
                continue
            fps.append(fade_point(ks, rs))
        if not fps:
            continue
        num = [f if isinstance(f, float) else (0.0 if f.startswith("<") else np.inf) for f in fps]
        txt = ", ".join(f"{f:.2g}" if isinstance(f, float) else f for f in fps)
        txt += f" ({unfinished} unfinished)" if unfinished else ""
        lines.append(f"| {eff} | {len(fps)} | {txt} | {np.median(num):.2g} | {sum(v > 1.0 for v in num)} |")
    lines += ["", "## Every case: baseline / floor at each strength", "",
              "The least of the refits (see the docstring); p: the refit from the friction fitted at the strength "
              "before was least, c: `diagnose`'s baseline (`baseline_fit`) was; otherwise the refit from the true "
              "friction. \"-\": not run (the case stops two strengths after its crossing).", "",
              "| effect | seed | protocol | fs | dither | noise % | drawn strength | "
              + " | ".join(f"{k:g}x" for k in STRENGTHS) + " | s (median) |",
              "|---|---|---|---|---|---|---|" + "---|" * len(STRENGTHS) + "---|"]
    for (eff, s), rr in sorted(per_case.items(), key=lambda kv: (list(R.LIBRARY).index(kv[0][0]), kv[0][1])):
        tag = {"truth": "", "previous": "p", "cli_baseline": "c"}
        by = {r["strength"]: f"{r['baseline_over_floor']:.3f}{tag[r.get('best_start', 'truth')]}" for r in rr}
        r0 = rr[0]
        lines.append(f"| {eff} | {s} | {r0['protocol']} {r0['duration']:.0f} s | {r0['fs']:.0f} | "
                     f"{'yes' if r0['dither'] else 'no'} | {r0['noise_pct']:.2f} | {r0['drawn_strength']:.2f} | "
                     + " | ".join(by.get(k, "-") for k in STRENGTHS)
                     + f" | {np.median([r['time_s'] for r in rr]):.0f} |")
    write_text_atomic(out, "\n".join(lines) + "\n")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--effects", default=",".join(R.LIBRARY))
    ap.add_argument("--seeds", default="0,1,2")
    ap.add_argument("--out", default=os.path.join(HERE, "results", "fade_study.md"))
    ap.add_argument("--summarise", action="store_true")
    ap.add_argument("--header", default=None)
    a = ap.parse_args()
    jl, rows = rows_of(a.out)
    header = a.header or ("# Where each effect fades into the noise (issue 13)\n\n"
                          "`python experiments/fade_study.py` (see its docstring): the blind study's cases of "
                          "`tests/reference.py` at strengths 0.05-3x typical (0x: the control), LuGre alone "
                          "refitted: the least of the refits from the true friction and from the strength before, and "
                          "`diagnose`'s baseline where both leave 1.11x; baseline / floor from the reference's clean "
                          "output and noise. Below 1.11x no verdict is possible (`diagnose`'s min_gain), so a fade "
                          "point is a lower bound.")
    if a.summarise:
        summarise(rows, a.out, header)
        return
    tmp = tempfile.mkdtemp()
    for seed in [int(s) for s in a.seeds.split(",") if s]:
        for eff in [e for e in a.effects.split(",") if e]:
            n_above, last = 0, None
            for k in STRENGTHS:  # ascending; stop once two strengths are at or above FADE (the point is bracketed)
                if n_above >= 2:
                    break
                had = [r for r in rows if (r["effect"], r["seed"], r["strength"]) == (eff, seed, float(k))]
                row = had[0] if had else one(eff, seed, k, tmp, prev=last)
                last = row.get("fit_values")
                if not had:
                    with open(jl, "a", encoding="utf-8") as fh:
                        fh.write(json.dumps(row) + "\n")
                        fh.flush()
                        os.fsync(fh.fileno())
                    print(f"{eff} seed {seed} {k:g}x: {row.get('baseline_over_floor', row.get('error'))} "
                          f"({row['time_s']:.0f} s)", flush=True)
                n_above += k > 0 and row.get("baseline_over_floor", 0.0) >= FADE
            rows = [json.loads(x) for x in open(jl)]
            summarise(rows, a.out, header)


if __name__ == "__main__":
    main()
