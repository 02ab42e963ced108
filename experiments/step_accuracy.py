"""How far the fit's and the diagnosis's fixed RK4 steps are from a fine one on blind diagnosis logs.

For each library effect and seed, the log of `tests/reference.py`'s `random_diagnosis_case` (friction drawn
over the identification range, the effect at its drawn strength) drives valvejax's model with the case's
friction and the effect at the same strength times its typical value; the outputs at the fit's step
(`STEP_POLICY.for_fit`), at the diagnosis's (`STEP_POLICY.for_diagnosis`, 2.5e-4 s) and at 2.5e-5 s are
compared: RMS difference in output noise stds, and the largest difference over the span.

    python experiments/step_accuracy.py SEED[,SEED...]

Prints one line per (effect, seed); quoted in benchmarks/README.md ("Diagnosis searches stop at the noise floor").
"""

import os
import sys
import tempfile

import numpy as np

import valvejax as vj
from valvejax._data.preprocess import simulate_log
from valvejax._model.library import typical_effect
from valvejax._solve.methods import STEP_POLICY, FixedStep

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.join(HERE, "..", "tests"))
import reference as R  # noqa: E402


def main():
    seeds = [int(s) for s in sys.argv[1].split(",")]
    with tempfile.TemporaryDirectory() as tmp:
        for eff in R.LIBRARY:
            for seed in seeds:
                case = R.random_diagnosis_case(seed, eff)
                lg = R.make_log(case)
                path = os.path.join(tmp, f"{eff}_{seed}.csv")
                R.write_csv(path, lg)
                log = vj.read_log(path)
                v = vj.set_params(vj.thesis(), {k: float(case.params[k]) for k in vj.LUGRE}).with_effect(
                    typical_effect(eff, case.strength))
                sd = float(np.std(np.asarray(lg["q"]) - np.asarray(lg["q_clean"])))
                span = float(lg["span"])
                fit_m = STEP_POLICY.for_fit(log.fs, log.dither_hz)
                out = {lab: np.asarray(simulate_log(v, log, method=m).q) for lab, m in
                       (("fit", fit_m), ("diag", STEP_POLICY.for_diagnosis()), ("fine", FixedStep(2.5e-5)))}

                def d(a, b):
                    x = out[a] - out[b]
                    return np.sqrt(np.mean(x * x)) / sd, np.max(np.abs(x)) / span

                (fr, fm), (dr, dm) = d("fit", "fine"), d("diag", "fine")
                print(f"{eff:20s} {seed} {case.protocol:10s} {case.duration:5.1f} s {log.fs:6.0f} Hz "
                      f"dither={'yes' if log.dither_hz else 'no'} Fs/Fc={case.params['Fs'] / case.params['Fc']:.2f} "
                      f"sigma0={case.params['sigma0']:.3g} fit dt={fit_m.dt:.2e}: fit-fine {fr:.3f} noise stds "
                      f"RMS, max {fm:.2e} of span | diagnosis-fine {dr:.3f}, {dm:.2e}", flush=True)


if __name__ == "__main__":
    main()
