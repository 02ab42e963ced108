"""Regenerate the synthetic ramp logs shipped in valvejax/data/ from known parameters.

There are no real measurements in valvejax: these logs are simulated with
`valvejax.vj.synthetic_log` from the valve below ("valve A": the thesis
preset with different friction), plus measurement noise, and the generating
parameters are written into each file's '#' metadata lines.

    python experiments/make_data.py
"""

import os

import valvejax as vj
from valvejax import synthetic_log, write_log

HERE = os.path.dirname(os.path.abspath(__file__))
DATA = os.path.join(HERE, "..", "valvejax", "data")

# valve A: the thesis preset (Table 1) with more friction
VALVE_A = {"Fc": 0.12, "Fs": 0.25, "vs": 1e-4, "sigma0": 1e5, "sigma1": 470.0, "sigma2": 0.2}
NOISE_I_A = 2e-5  # current sensor noise std (A)
NOISE_Q = 0.03  # flow sensor noise std (L/min)


def valve_a():
    return vj.set_params(vj.thesis(), VALVE_A)


def logs_of_valve_a():
    """(file name, Log) of the three shipped logs of valve A."""
    va = valve_a()
    truth = ", ".join(f"{k}={v:g}" for k, v in VALVE_A.items())
    common = [f"# source: synthetic (valvejax experiments/make_data.py), not a measurement",
              f"# valve: thesis preset with {truth}",
              f"# noise: current std {NOISE_I_A:g} A, flow std {NOISE_Q:g} L/min, fs 1000 Hz"]
    out = []
    lg = synthetic_log(va, vj.thesis_exp(scale=0.5), fs=1000.0, noise_i_A=NOISE_I_A, noise_y=NOISE_Q, seed=1,
                       path="ramp_valve_A.csv",
                       meta=common + ["# protocol: thesis-exp scale 0.5 (15 s), current-controlled amplifier",
                                      "# offset: 0 L/min"])
    out.append(("ramp_valve_A.csv", lg))
    cmd2 = vj.ramp([(1.0, 0.0), (2.0, 12.0), (1.0, 12.0), (2.0, 0.0), (1.0, 0.0), (1.0, 12.0), (1.0, 12.0),
                    (1.0, 0.0), (1.0, 0.0)])
    lg = synthetic_log(va, cmd2, fs=1000.0, noise_i_A=NOISE_I_A, noise_y=NOISE_Q, offset_y=0.08, seed=2,
                       path="ramp_valve_A_fast.csv",
                       meta=common + ["# protocol: two ramps up and down, 2 s and 1 s each way (11 s)",
                                      "# offset: 0.08 L/min (sensor zero error)"])
    out.append(("ramp_valve_A_fast.csv", lg))
    lg = synthetic_log(va, vj.thesis_exp(scale=0.3), fs=1000.0, noise_i_A=NOISE_I_A, noise_y=NOISE_Q,
                       offset_y=-0.05, seed=3, dither=vj.SineDither(3.0, 100.0), path="ramp_valve_A_dither.csv",
                       meta=common + ["# protocol: thesis-exp scale 0.3 (9 s) with 3 % 100 Hz dither in the current",
                                      "# offset: -0.05 L/min (sensor zero error)"])
    out.append(("ramp_valve_A_dither.csv", lg))
    return out


def main():
    os.makedirs(DATA, exist_ok=True)
    for name, lg in logs_of_valve_a():
        p = os.path.join(DATA, name)
        write_log(p, lg, fmt="%.6g")
        print(f"wrote {p} ({os.path.getsize(p) / 1e3:.0f} kB, {lg.n} samples)")


if __name__ == "__main__":
    main()
