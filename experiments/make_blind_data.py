"""Write the shipped blind log (valvejax/data/blind.csv), a held-out log of the
same valve (blind_heldout.csv) and their answer (blind_answer.json), for the
demo and notebook 03 (issue 13, point 6: a log whose effect and strength were
drawn at random).

The log comes from the independent simulator `tests/reference.py`
(`random_diagnosis_case`): friction over the identification range, the effect
at a strength log-uniform in 0.3-3x typical, noise 0.3-2 % of the clean span
through a sensor filter. Which effect: drawn by `numpy.random.default_rng(DRAW)`
from the ten library effects, the two outside the library and none. Which
seed: the first from SEED0 whose log is a fast ramp without dither at 500 Hz
(the cheapest protocol to diagnose, so that the demo stays short); that rule
was fixed before any diagnosis ran. The CSV keeps the contract's `#` lines
about the protocol, drive and noise and drops those that name the truth (the
friction and the hidden effect); the answer file holds them and is read only
after the diagnosis, to say whether it was right.

    python experiments/make_blind_data.py
"""

import dataclasses
import json
import os
import sys

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.join(HERE, "..", "tests"))
import reference as R  # noqa: E402

DATA = os.path.join(HERE, "..", "valvejax", "data")
DRAW = 20261225
SEED0 = 1000
HELDOUT_SEED = 50000  # the held-out log's noise seed: the fit log's plus this
HIDDEN_KEYS = ("truth", "effects", "hidden effect", "case")  # the `#` lines that would give the answer away


def pick():
    """(effect or None, the case): the effect drawn at random, the first seed with the cheap protocol."""
    choices = tuple(R.LIBRARY) + tuple(R.OUTSIDE) + (None,)
    effect = choices[int(np.random.default_rng(DRAW).integers(len(choices)))]
    for seed in range(SEED0, SEED0 + 1000):
        case = R.random_diagnosis_case(seed, effect)
        if case.protocol == "fast_ramp" and case.dither is None and case.fs == 500.0:
            return effect, case
    raise RuntimeError("no seed with a fast ramp without dither at 500 Hz")


def write(case, name):
    """Simulate and write `case` as valvejax/data/`name` without the `#` lines that give the answer away."""
    lg = R.make_log(case)
    truth_meta = {k: lg["meta"].pop(k) for k in HIDDEN_KEYS if k in lg["meta"]}
    lg["meta"]["source"] = ("tests/reference.py (independent NumPy/SciPy simulator, not valvejax); synthetic; "
                            "the hidden effect and the friction are in blind_answer.json")
    return R.write_csv(os.path.join(DATA, name), lg), lg, truth_meta


def main():
    effect, case = pick()
    path, lg, truth_meta = write(case, "blind.csv")
    held = dataclasses.replace(case, seed=case.seed + HELDOUT_SEED, knots=R.triangle_knots(4.5, 12.0),
                               protocol="triangle")
    write(held, "blind_heldout.csv")
    answer = {"effect": effect, "strength_x_typical": float(case.strength), "seed": int(case.seed),
              "draw": DRAW, "friction": {k: float(case.params[k]) for k in R.FRICTION_NAMES},
              "effect_params": {n: {k: float(v) for k, v in p.items()} for n, p in case.effects.items()},
              "protocol": case.protocol, "duration_s": float(case.duration), "fs_hz": float(case.fs),
              "noise_pct_of_clean_span": float(case.noise_pct), "noise_filter_hz": float(case.noise_filter_hz),
              "noise_rms": float(np.sqrt(np.mean((np.asarray(lg["q"]) - np.asarray(lg["q_clean"])
                                                  - case.offset_q) ** 2))),
              "clean_span": float(lg["span"]), "meta": truth_meta}
    with open(os.path.join(DATA, "blind_answer.json"), "w", encoding="utf-8") as fh:
        json.dump(answer, fh, indent=1)
        fh.write("\n")
    print(f"wrote {path} ({len(lg['t'])} rows): hidden {effect} at {case.strength:.3g} x typical, seed {case.seed}")


if __name__ == "__main__":
    main()
