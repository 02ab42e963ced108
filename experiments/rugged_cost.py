"""The cost of a stick-slip log is rugged: why the forward-mode LM stops short of the truth (issue 12).

On study seed 31 (`experiments/identify_study.py`: updown2 21 s, 2500 Hz, current drive, noise 2.5 %), from
the point where the forward-mode LM stopped at commit a3157a8 (the third global start's end: Fc +6.8 %,
Fs +16.7 %, vs -6.0 %, sigma0 +20.2 %, sigma1 -24.1 %, sigma2 -29.1 % of the truth; an input here, taken from
that run), this prints

1. the cost along the straight line (log-space) from that point to the truth, and along Fs alone;
2. the LM from that point with the forward-mode Jacobian and with the secant Jacobian at steps of 3 % and
   10 % of each parameter (the reverted polish round of commit cae6b5c started with the 10 % secant).

Costs are in units of the noise floor (`problem.noise_floor`), each LM started at the stop's
least-squares output offset. Run: `python experiments/rugged_cost.py`.
"""

from __future__ import annotations

import dataclasses
import os
import sys
import tempfile
import time

import jax.numpy as jnp
import numpy as np

import valvejax as vj
from valvejax._fit.lm import lm_continued
from valvejax._fit.problem import make_problem, noise_floor, profiled_costs, residual

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.join(HERE, "..", "tests"))
import reference as R  # noqa: E402

NAMES = vj.LUGRE
SEED = 31
STOPPED = dict(Fc=1.068, Fs=1.167, vs=0.940, sigma0=1.202, sigma1=0.759, sigma2=0.709)  # factors of the truth
LM = dict(max_iter=60, ftol=1e-6, xtol=1e-8, gtol=1e-10, se_tol=0.05)  # `vj.fit`'s defaults


def main():
    case = R.random_identification_case(SEED)
    with tempfile.TemporaryDirectory() as tmp:
        path = os.path.join(tmp, "log.csv")
        R.write_csv(path, R.make_log(case))
        log = vj.read_log(path)
    truth = {k: float(case.params[k]) for k in NAMES}
    prob = make_problem(vj.thesis(), [log], NAMES)
    floor = noise_floor(prob)
    x0 = {k: truth[k] * STOPPED[k] for k in NAMES}

    def costs(points):
        th = np.stack([prob.transform.to_theta([p[n] for n in NAMES]) for p in points])
        return np.asarray(profiled_costs(prob, jnp.asarray(th))) / floor

    a = np.linspace(0.0, 1.0, 21)
    seg = costs([{k: x0[k] * (truth[k] / x0[k]) ** s for k in NAMES} for s in a])
    print("cost / floor along the line from the LM's stop (0) to the truth (1):")
    print("  " + " ".join(f"{s:.2f}:{c:.3f}" for s, c in zip(a, seg)))
    f = np.linspace(0.8, 1.05, 26)
    line = costs([dict(x0, Fs=x0["Fs"] * v) for v in f])
    print("cost / floor along Fs alone (Fs / truth):")
    print("  " + " ".join(f"{v * STOPPED['Fs']:.3f}:{c:.3f}" for v, c in zip(f, line)))
    th0 = jnp.asarray(np.concatenate([prob.transform.to_theta([x0[n] for n in NAMES]), [0.0]]))
    r0 = np.asarray(residual(prob, th0))  # every LM starts at the stop's least-squares offset (its profiled cost)
    th0 = th0.at[-1].set(-float(np.mean(r0)) * float(prob.spans[0]))
    runs = [("forward mode", lambda: lm_continued(prob, th0, **LM)),
            ("secant 3 %", lambda: lm_continued(dataclasses.replace(prob, jac_rel_step=0.03), th0, **LM)),
            ("secant 10 %", lambda: lm_continued(dataclasses.replace(prob, jac_rel_step=0.1), th0, **LM))]
    print("\n| LM from the stop | cost / floor | " + " | ".join(NAMES) + " | iterations | s |")
    print("|---|---|" + "---|" * len(NAMES) + "---|---|")
    print(f"| (the stop itself) | {costs([x0])[0]:.3f} | "
          + " | ".join(f"{100 * (STOPPED[k] - 1):+.1f} %" for k in NAMES) + " | | |")
    print(f"| (the truth) | {costs([truth])[0]:.3f} | " + " | ".join("0 %" for _ in NAMES) + " | | |")
    for name, go in runs:
        t0 = time.perf_counter()
        st = go()
        dt = time.perf_counter() - t0
        ph = prob.transform.to_phys(np.asarray(st.theta[:len(NAMES)]))
        print(f"| {name} | {float(st.cost) / floor:.3f} | "
              + " | ".join(f"{100 * (ph[i] / truth[k] - 1):+.1f} %" for i, k in enumerate(NAMES))
              + f" | {int(st.it)} | {dt:.0f} |", flush=True)


if __name__ == "__main__":
    main()
