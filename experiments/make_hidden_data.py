"""Write the shipped logs with a hidden effect (valvejax/data/hidden_*.csv).

Each is a voltage-driven log of the thesis valve (Table 1 friction) with one
library effect at its typical strength, simulated by RK4 at 5e-5 s and
sampled at 500 Hz, with 0.5 % (of span) Gaussian noise through a 50 Hz
first-order filter (`diagnose.hidden_effect_log`). The fit log is
thesis-exp at scale 0.2 (6 s); the held-out log (`*_heldout.csv`) is
thesis-sim at scale 0.3 (4.5 s) with another noise seed.

    python experiments/make_hidden_data.py
"""

import os

from valvejax._diagnose import diagnose as D
from valvejax import write_log
from valvejax import thesis_sim
import valvejax as vj

HERE = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "valvejax", "data")
SHIPPED = ("flow_force", "sensor_lag", "overlap", None)


def main():
    for eff in SHIPPED:
        tag = eff or "none"
        for suffix, kw in (("", dict(seed=11)), ("_heldout", dict(seed=12, cmd=thesis_sim(scale=0.3)))):
            path = os.path.join(HERE, f"hidden_{tag}{suffix}.csv")
            lg = vj.hidden_effect_log(eff, path=path, **kw)
            write_log(path, lg)
            print(f"wrote {path} ({lg.n} rows)")


if __name__ == "__main__":
    main()
