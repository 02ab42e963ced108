"""Why a study log's estimate misses: the model, the solver, the drive or the search?

For each seed of `identify_study.py` (its log from `tests/reference.py`), the
RMS difference, in output noise stds (offset removed), between
- the reference's clean output and itself at other tolerances and methods
  (odeint rtol 1e-10, DOP853 rtol 1e-12, odeint rtol 1e-13): is the log
  well-conditioned at all?
- valvejax at the TRUE parameters (the fit's solver, `StepPolicy.for_fit`,
  and `StepPolicy.for_check`'s independent one) and the reference's clean
  output, with the log's drive (the filtered measured current when the log has
  one) and, when the log has a current, with the raw measured current and with
  the true current (sampled at the log's rate): does the model reproduce the
  log at the truth?
- valvejax at the study's estimate (`--rows`) and the clean output: is the
  estimate a different function, or an equally good one?

    python experiments/miss_causes.py SEED [SEED ...] [--rows experiments/results/identify_study.md.jsonl]

Prints one block per seed; the measurements are quoted in benchmarks/README.md
("Why the remaining misses").
"""

import argparse
import json
import os
import sys
import tempfile

import numpy as np

import valvejax as vj
from valvejax._solve.methods import STEP_POLICY

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.join(HERE, "..", "tests"))
import reference as R  # noqa: E402


def rms_sigma(a, b, sd):
    d = np.asarray(a) - np.asarray(b)
    d = d - np.mean(d)
    return float(np.sqrt(np.mean(d * d)) / sd)


def one(seed, rows, tmp):
    case = R.random_identification_case(seed)
    lg = R.make_log(case)
    path = os.path.join(tmp, f"id_{seed:03d}.csv")
    R.write_csv(path, lg)
    log = vj.read_log(path)
    sd, t = lg["noise_std"], lg["t"]
    truth = {k: float(case.params[k]) for k in vj.LUGRE}
    tv = vj.set_params(vj.thesis(), truth)
    fm = STEP_POLICY.for_fit(log.fs, log.dither_hz)
    ck = STEP_POLICY.for_check(log.dither_hz, fm)
    out = {"reference (default) vs": {}}
    for rt, meth in ((1e-10, "odeint"), (1e-12, "DOP853"), (1e-13, "odeint")):
        try:
            q = R.simulate_valve(case.params, case.knots, t, drive=case.drive, dither=case.dither,
                                 effects=case.effects, rtol=rt, method=meth).q
            out["reference (default) vs"][f"{meth} rtol {rt:.0e}"] = rms_sigma(q, lg["q_clean"], sd)
        except Exception as exc:  # noqa: BLE001 (reported)
            out["reference (default) vs"][f"{meth} rtol {rt:.0e}"] = f"failed: {exc}"
    vt = {}
    for lab, m in (("fit solver", fm), ("check solver", ck)):
        try:
            vt[lab] = rms_sigma(vj.simulate_log(tv, log, method=m).q, lg["q_clean"], sd)
        except Exception as exc:  # noqa: BLE001
            vt[lab] = f"failed: {exc}"
    if lg["i"] is not None:
        vt["fit solver, raw measured current"] = rms_sigma(
            vj.simulate_log(tv, log, method=fm, current_cutoff_hz=None).q, lg["q_clean"], sd)
        lt = vj.log_from_arrays(t, lg["u"], lg["q"], i=lg["sim"].i)
        vt["fit solver, true current"] = rms_sigma(vj.simulate_log(tv, lt, method=fm, current_cutoff_hz=None).q,
                                                    lg["q_clean"], sd)
    out["valvejax at the truth vs the reference"] = vt
    r = rows.get(seed)
    if r and r.get("values"):
        ev = vj.set_params(vj.thesis(), r["values"])
        out["valvejax at the estimate vs the reference (fit solver)"] = rms_sigma(
            vj.simulate_log(ev, log, method=fm).q, lg["q_clean"], sd)
        out["estimate's relative errors"] = {k: round(r["values"][k] / truth[k] - 1, 3) for k in vj.LUGRE}
    head = (f"seed {seed}: {case.protocol} {case.duration:.0f} s, {case.fs:.0f} Hz, {case.drive} drive, "
            f"{'current logged' if lg['i'] is not None else 'no current'}, {'dither' if case.dither else 'no dither'}, "
            f"N = {len(t)} samples")
    return head, out


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("seeds", type=int, nargs="+")
    ap.add_argument("--rows", default=os.path.join(HERE, "results", "identify_study.md.jsonl"))
    a = ap.parse_args(argv)
    rows = {}
    if os.path.exists(a.rows):
        with open(a.rows) as fh:
            rows = {r["seed"]: r for r in map(json.loads, filter(str.strip, fh))}
    with tempfile.TemporaryDirectory() as tmp:
        for s in a.seeds:
            head, out = one(s, rows, tmp)
            print(head)
            for k, v in out.items():
                if isinstance(v, dict):
                    v = ", ".join(f"{kk} {vv:.3f}" if isinstance(vv, float) else f"{kk} {vv}" for kk, vv in v.items())
                elif isinstance(v, float):
                    v = f"{v:.3f}"
                print(f"  {k}: {v}")
            print(flush=True)


if __name__ == "__main__":
    main()
