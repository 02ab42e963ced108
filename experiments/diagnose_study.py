"""Diagnosis on logs with a hidden effect: for each library effect (and the
null case), generate a voltage-driven thesis-exp log (scale 0.2, 500 Hz,
0.5 % noise through a 50 Hz first-order filter) from the thesis valve with
the effect at its typical strength, fit the baseline (LuGre + offset) from
the thesis values, diagnose, and print the rank of the hidden effect, the
verdict and the NRMSE before / after against the noise floor.

    python experiments/diagnose_study.py [--effects a,b,...] [--seeds 0,1] [--null-seeds N] [--out F.json]
"""

import argparse
import json
import time

import valvejax as vj
from valvejax import diagnose as D
from valvejax.effects import LIBRARY


def one(effect, seed, n_confirm=4):
    t0 = time.perf_counter()
    lg = D.hidden_effect_log(effect, seed=seed)
    base = D.refit(vj.thesis(), lg, max_iter=60)
    dg = D.diagnose(base.valve, lg, baseline=base, n_confirm=n_confirm)
    names = [r["effect"] for r in dg.ranking]
    rank = names.index(effect) + 1 if effect in names else None
    top = dg.ranking[0]
    return {"effect": effect, "seed": seed, "rank": rank, "verdict": dg.verdict, "leader": top["effect"],
            "statistic": top["statistic"], "nrmse_before": top["nrmse_before"],
            "nrmse_after": (dg.best_fit and D._total_nrmse(dg.best_fit, [lg])),
            "noise_floor": D.noise_floor(lg, 0.5), "verdict_text": dg.verdict_text,
            "ranking": [(r["effect"], round(r["statistic"], 1), r["nrmse_after"]) for r in dg.ranking[:4]],
            "time_s": time.perf_counter() - t0}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--effects", default=",".join(LIBRARY))
    ap.add_argument("--seeds", default="3")
    ap.add_argument("--null-seeds", type=int, default=0)
    ap.add_argument("--out", default=None)
    a = ap.parse_args()
    rows = []
    for seed in [int(s) for s in a.seeds.split(",")]:
        for eff in [e for e in a.effects.split(",") if e]:
            r = one(eff, seed)
            rows.append(r)
            print(f"{eff:20s} seed {seed}: rank {r['rank']}, verdict {r['verdict']}, NRMSE "
                  f"{100 * r['nrmse_before']:.2f} % -> {100 * r['nrmse_after']:.2f} % (floor "
                  f"{100 * r['noise_floor']:.2f} %), {r['time_s']:.0f} s; top {r['ranking']}", flush=True)
    fp = 0
    for s in range(a.null_seeds):
        r = one(None, 1000 + s)
        rows.append(r)
        fp += r["verdict"] is not None
        print(f"null seed {1000 + s}: verdict {r['verdict']}, leader {r['leader']} ({r['statistic']:.1f})", flush=True)
    if a.null_seeds:
        print(f"false positives: {fp}/{a.null_seeds}")
    if a.out:
        with open(a.out, "w") as fh:
            json.dump(rows, fh, indent=1, default=str)


if __name__ == "__main__":
    main()
