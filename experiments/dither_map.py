"""The acceptability map of thesis Table 3 for the model (thesis valve, full
15 s thesis-sim, 2 dither phases): hysteresis, vibration, acceptable or not
by the vibration limit; CSV, heat map and a markdown table next to the
thesis's measured Table 3 and simulated Table 2.

    /work/venv/bin/python experiments/dither_map.py
"""

import os


import valvejax as vj
from valvejax._optimise import optimise as O
from valvejax._optimise.loss import LossConfig
from valvejax.plots.optimise import plot_map

HERE = os.path.dirname(os.path.abspath(__file__))
RES = os.path.join(HERE, "results")

# thesis Table 3 (measured, a real AP04G2YR relief valve): + acceptable, - unacceptable
THESIS_T3 = {300: "+++++", 250: "+----", 200: "+----", 150: "+----", 100: "+----", 50: "++---"}
THESIS_T2 = {"no dither": 8, "2 % 100 Hz": 5, "5 % 100 Hz": 3, "5 % 200 Hz": 7}


def main():
    vl = vj.thesis()
    cfg = LossConfig(protocol_scale=1.0, n_phases=2)
    amps = [2.0, 4.0, 6.0, 8.0, 10.0]
    freqs = [50.0, 100.0, 150.0, 200.0, 250.0, 300.0, 350.0]
    mp = O.dither_map(vl, amps, freqs, cfg=cfg)
    lim = cfg.vibration_limit_pct
    os.makedirs(RES, exist_ok=True)
    with open(os.path.join(RES, "dither_map_full.csv"), "w", encoding="utf-8") as fh:
        fh.write("amplitude_pct,frequency_hz,hysteresis_pct,vibration_pct,loss,acceptable\n")
        for i, f in enumerate(freqs):
            for j, a in enumerate(amps):
                fh.write(f"{a:g},{f:g},{mp['hysteresis'][i, j]:.4f},{mp['vibration'][i, j]:.5f},"
                         f"{mp['loss'][i, j]:.4f},{'+' if mp['vibration'][i, j] <= lim else '-'}\n")
    plot_map(mp, os.path.join(RES, "dither_map_full.png"), vibration_limit_pct=lim)
    lines = [f"Model map, thesis-sim 15 s, 2 phases, locked integrator ({mp['seconds']:.1f} s). "
             f"Cells: hysteresis % / vibration % RMS, then model acceptability (limit {lim:g} %) and the thesis's "
             "measured Table 3 sign.", "",
             "| f (Hz) | " + " | ".join(f"{a:g} %" for a in amps) + " |", "|---" * (len(amps) + 1) + "|"]
    for i in range(len(freqs) - 1, -1, -1):
        f = int(freqs[i])
        t3 = THESIS_T3.get(f, "?????")
        cells = []
        for j in range(len(amps)):
            ok = "+" if mp["vibration"][i, j] <= lim else "-"
            cells.append(f"{mp['hysteresis'][i, j]:.2f} / {mp['vibration'][i, j]:.3f} model {ok} thesis {t3[j]}")
        lines.append(f"| {f} | " + " | ".join(cells) + " |")
    # Table 2 settings, core simulate on the full protocol
    lines += ["", "Thesis Table 2 settings re-simulated with the core `simulate` (15 s thesis-sim):", "",
              "| setting | model hysteresis (%) | model vibration (%) | thesis Table 2 (%) |", "|---|---|---|---|"]
    for name, (a, f) in {"no dither": (0.0, 1.0), "2 % 100 Hz": (2.0, 100.0), "5 % 100 Hz": (5.0, 100.0),
                         "5 % 200 Hz": (5.0, 200.0)}.items():
        _, m = O.resimulate(vl, a, f)
        lines.append(f"| {name} | {m['hysteresis_pct']:.2f} | {m['vibration_pct']:.3f} | {THESIS_T2[name]} |")
    text = "\n".join(lines) + "\n"
    with open(os.path.join(RES, "dither_map_full.md"), "w", encoding="utf-8") as fh:
        fh.write(text)
    print(text)


if __name__ == "__main__":
    main()
