"""Diagnosis on logs with a hidden effect: for each library effect (and the
null case), generate a voltage-driven thesis-exp log (scale 0.2, 500 Hz,
0.5 % noise through a 50 Hz first-order filter) from the thesis valve with
the effect at its typical strength (or --strength x it), fit the baseline
(`baseline_fit`, LuGre + offset) from the thesis preset, diagnose with the CLI defaults, and print the rank of the hidden effect, the
verdict and the NRMSE before / after against the noise floor.

    python experiments/diagnose_study.py [--effects a,b,...] [--seeds 0,1] [--null-seeds N] [--out F.json]
        [--names Fc,Fs] [--n-confirm 3] [--null-seed0 1000] [--md F.md]
    python experiments/diagnose_study.py --from-json F.json [F2.json ...] --md F.md

--md writes the per-effect markdown table of the rows (this run's, or those of --from-json files).
"""

import argparse
import json
import os
import time

import valvejax as vj
from valvejax._diagnose import diagnose as D
from valvejax import LIBRARY, typical_effect
from valvejax._data import synthetic as _dsyn


def one(effect, seed, n_confirm=3, names=vj.LUGRE, strength=1.0):
    t0 = time.perf_counter()
    hidden = typical_effect(effect, strength) if effect and strength != 1.0 else effect
    lg = vj.hidden_effect_log(hidden, seed=seed)
    dg = D.diagnose(vj.thesis(), lg, names=names, n_confirm=n_confirm)
    names = [r["effect"] for r in dg.ranking]
    rank = names.index(effect) + 1 if effect in names else None
    top = dg.ranking[0]
    return {"effect": effect, "seed": seed, "strength": strength, "rank": rank, "verdict": dg.verdict,
            "leader": top["effect"],
            "statistic": top["statistic"], "nrmse_before": top["nrmse_before"],
            "nrmse_after": (dg.best_fit and D._total_nrmse(dg.best_fit, [lg])),
            "noise_floor": _dsyn.hidden_noise_floor(lg, 0.5), "verdict_text": dg.verdict_text,
            "ranking": [(r["effect"], round(r["statistic"], 1), r["nrmse_after"]) for r in dg.ranking[:4]],
            "time_s": time.perf_counter() - t0}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--effects", default=",".join(LIBRARY))
    ap.add_argument("--seeds", default="3")
    ap.add_argument("--null-seeds", type=int, default=0)
    ap.add_argument("--out", default=None)
    ap.add_argument("--names", default=",".join(vj.LUGRE), help="fitted parameters (default all of LuGre)")
    ap.add_argument("--n-confirm", type=int, default=3)
    ap.add_argument("--null-seed0", type=int, default=1000)
    ap.add_argument("--strength", type=float, default=1.0, help="hidden effect at this x its typical strength")
    ap.add_argument("--md", default=None, help="write the per-effect markdown table here")
    ap.add_argument("--from-json", nargs="*", default=None, help="tabulate these --out files instead of running")
    a = ap.parse_args()
    if a.from_json:
        rows = [r for f in a.from_json for r in json.load(open(f))]
        write_md(a.md, rows)
        return
    rows = []
    names = tuple(n for n in a.names.split(",") if n)
    for seed in [int(s) for s in a.seeds.split(",")]:
        for eff in [e for e in a.effects.split(",") if e]:
            r = one(eff, seed, a.n_confirm, names, a.strength)
            rows.append(r)
            print(f"{eff:20s} seed {seed}: rank {r['rank']}, verdict {r['verdict']}, NRMSE "
                  f"{100 * r['nrmse_before']:.2f} % -> {100 * r['nrmse_after']:.2f} % (floor "
                  f"{100 * r['noise_floor']:.2f} %), {r['time_s']:.0f} s; top {r['ranking']}", flush=True)
    fp = 0
    for s in range(a.null_seeds):
        r = one(None, a.null_seed0 + s, a.n_confirm, names)
        rows.append(r)
        fp += r["verdict"] is not None
        print(f"null seed {a.null_seed0 + s}: verdict {r['verdict']}, leader {r['leader']} ({r['statistic']:.1f}), "
              f"NRMSE {100 * r['nrmse_before']:.2f} % -> {100 * r['nrmse_after']:.2f} % (floor "
              f"{100 * r['noise_floor']:.2f} %), {r['time_s']:.0f} s", flush=True)
    if a.null_seeds:
        print(f"false positives: {fp}/{a.null_seeds}")
    if a.out:
        with open(a.out, "w") as fh:
            json.dump(rows, fh, indent=1, default=str)
    if a.md:
        write_md(a.md, rows)


def md_table(rows) -> str:
    """The per-effect table: rank, verdict, NRMSE before -> after, floor, bar (rank 1, verdict, after < 1.3 x
    floor), the top refitted alternatives and the time."""
    out = ["| hidden | strength | seed | rank | verdict | NRMSE before -> after | floor | after / floor | meets bar | "
           "leaders (LM statistic, NRMSE after its refit) | time |",
           "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        if r["effect"] is None:
            continue
        ratio = r["nrmse_after"] / r["noise_floor"]
        ok = r["rank"] == 1 and r["verdict"] == r["effect"] and ratio < 1.3
        lead = "; ".join(f"{e} ({s}, {'-' if a is None else f'{100 * a:.2f} %'})" for e, s, a in r["ranking"][:3])
        out.append(f"| {r['effect']} | {r.get('strength', 1.0):g} x typical | {r['seed']} | {r['rank']} | "
                   f"{r['verdict']} | {100 * r['nrmse_before']:.2f} -> "
                   f"{100 * r['nrmse_after']:.2f} % | {100 * r['noise_floor']:.2f} % | {ratio:.2f} | "
                   f"{'yes' if ok else 'no'} | {lead} | {r['time_s']:.0f} s |")
    return "\n".join(out) + "\n"


def write_md(path, rows):
    text = md_table(rows)
    if path:
        os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
        with open(path, "w") as fh:
            fh.write(text)
    print(text)


if __name__ == "__main__":
    main()
