"""Anatomy of the identification study's misses (issue 12): where the global phase's grid ranks the level
nearest the truth, and where the LM goes from each start.

For each seed of `experiments/identify_study.py`: the loop geometry, the grid's cost at the truth (on the
grid's model: the log decimated to 1 kHz, RK4 at 1 ms) against its best level, the rank of the (vs, sigma0)
level nearest the truth, and the starts the phase gives. With `--lm`, the LM (`vj.fit` without starts or
scans, from each start as it is) from the truth, the local start and each global start.

Run: `python experiments/miss_anatomy.py 31 24 42 32 49 6 [--lm]`.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time

import jax.numpy as jnp
import numpy as np

import valvejax as vj
from valvejax._fit import starts as S
from valvejax._fit.problem import profiled_cost

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.join(HERE, "..", "tests"))
import reference as R  # noqa: E402

NAMES = vj.LUGRE


def pct(d, truth):
    return " ".join(f"{k} {100 * (d[k] / truth[k] - 1):+.1f}" for k in NAMES)


def one(seed: int, lm: bool, tmp: str) -> None:
    case = R.random_identification_case(seed)
    path = os.path.join(tmp, f"id_{seed:03d}.csv")
    R.write_csv(path, R.make_log(case))
    log = vj.read_log(path)
    truth = {k: float(case.params[k]) for k in NAMES}
    valve = vj.thesis()
    g0 = S.initial_guess(valve, [log], NAMES)
    base = {n: g0.get(n, float(vj.get_param(valve, n))) for n in NAMES}
    starts, info = S.global_starts(valve, [log], NAMES, base)
    lv, lc = info["levels"], np.asarray(info["level_costs"])
    order = list(np.argsort(lc))
    near = int(np.argmin([abs(np.log(a / truth["vs"])) + abs(np.log(b / truth["sigma0"])) for a, b in lv]))
    prob, _, _, _, geom = S._grid_setup(valve, [log], NAMES, base, S.DEFAULT_RANGE, True, S.AutoCutoff(), False)
    gn = ("Fc", "Fs", "vs", "sigma0")
    c_truth = float(profiled_cost(prob, jnp.asarray(prob.transform.to_theta([truth[n] for n in gn]))))
    print(f"## seed {seed}: truth Fc {truth['Fc']:.4g} Fs {truth['Fs']:.4g} vs {truth['vs']:.3g} "
          f"sigma0 {truth['sigma0']:.3g}; geometry Fc {geom[0]:.4g} Fs {geom[1]:.4g}")
    print(f"- grid cost at the truth {c_truth:.4g}; best level {lc[order[0]]:.4g}; the level nearest the truth "
          f"(vs {lv[near][0]:.3g}, sigma0 {lv[near][1]:.3g}) {lc[near]:.4g}, rank {order.index(near)} of {len(lv)}")
    for j, d in enumerate(starts):
        print(f"- global start {j}: {pct(d, truth)}")
    if lm:
        local = S.scan_starts(valve, [log], NAMES, base)[0][0]
        for name, d in [("truth", truth), ("local", local)] + [(f"global {j}", d) for j, d in enumerate(starts)]:
            t0 = time.perf_counter()
            r = vj.fit(vj.set_params(valve, d), log, NAMES, guess=False, scan=False, multistart=0, search=None)
            print(f"- LM from {name}: {r.noise_ratio:.4f}x the floor, {pct(r.values, truth)} "
                  f"({time.perf_counter() - t0:.0f} s)", flush=True)


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("seeds", type=int, nargs="+")
    ap.add_argument("--lm", action="store_true", help="also the LM from each start (slower)")
    a = ap.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        for s in a.seeds:
            one(s, a.lm, tmp)


if __name__ == "__main__":
    main()
