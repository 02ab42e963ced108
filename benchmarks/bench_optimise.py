"""Benchmark: time to a recommendation for the thesis valve (coarse map +
optax refinement) against dense grid searches, side by side in one run, plus
the evidence behind the loss design (protocol ranking, gradient checks).

Writes benchmarks/results/bench_optimise.md and
benchmarks/results/optimise_gradients.md. Run:
    /work/venv/bin/python benchmarks/bench_optimise.py [--quick]
"""

import argparse
import os
import platform
import time

import jax
import jax.numpy as jnp
import numpy as np
from scipy.stats import spearmanr

import valvejax as vj
from valvejax import _metrics as metrics
from valvejax._optimise import optimise as O
from valvejax._optimise.loss import LossConfig, dither_drive, loss_terms, make_protocol

HERE = os.path.dirname(os.path.abspath(__file__))
RES = os.path.join(HERE, "results")


def naive_core_loss(valve, scale, dt=1e-4):
    """Hysteresis on the core FixedStep grid (the naive loss)."""
    cmd = vj.thesis_sim(scale=scale)
    ts = np.arange(int(round(cmd.t1 * 4000)) + 1) / 4000.0
    u = np.asarray(jax.vmap(cmd)(jnp.asarray(ts)))

    def h(x):
        sol = vj.simulate(valve, dither_drive(cmd, x[0], x[1]), ts=ts, method=vj.FixedStep(dt), throw=False)
        qa = metrics.period_average(ts, sol.q, 1.0 / x[1])
        return metrics.hysteresis_smooth(ts, u, qa, None)
    return jax.jit(h), jax.jit(jax.jacfwd(h))


def locked_loss(valve, scale, n_phases):
    cfg = LossConfig(protocol_scale=scale, n_phases=n_phases)
    proto = make_protocol(12.0, scale)

    def h(x):
        return loss_terms(valve, proto, cfg, x[0], x[1])["hysteresis"]
    return jax.jit(h), jax.jit(jax.jacfwd(h))


def gradient_table(valve, scale, points):
    rows = []
    for name, (f, J) in [("naive: core FixedStep 1e-4 s, 1 phase", naive_core_loss(valve, scale)),
                         ("locked grid, 1 phase", locked_loss(valve, scale, 1)),
                         ("locked grid, 4 phases", locked_loss(valve, scale, 4)), ("locked grid, 2 phases (default)", locked_loss(valve, scale, 2))]:
        for p in points:
            x = jnp.asarray(p)
            g = np.asarray(J(x))
            fds = []
            for h in (0.01, 1.0, 4.0):
                e = jnp.asarray([0.0, h])
                fds.append((float(f(x + e)) - float(f(x - e))) / (2 * h))
            e = jnp.asarray([0.1, 0.0])
            fda = (float(f(x + e)) - float(f(x - e))) / 0.2
            rows.append(f"| {name} | {p[0]:g} % {p[1]:g} Hz | {g[1]:+.4f} | {fds[0]:+.4f} | {fds[1]:+.4f} | "
                        f"{fds[2]:+.4f} | {g[0]:+.4f} | {fda:+.4f} |")
            print(rows[-1], flush=True)
    head = ["| loss | point | AD dH/df (%/Hz) | FD h=0.01 Hz | FD h=1 Hz | FD h=4 Hz | AD dH/da (%/%) | FD h=0.1 % |",
            "|---|---|---|---|---|---|---|---|"]
    return head + rows


PWM_SECTION = "## PWM branch: d/df_pwm of the PWM-locked loss, AD against central differences"


def pwm_gradient_table(valve, scale, points, phases=(1, 4)):
    """AD (one jax.jvp) vs central differences over 0.01, 1 and 4 Hz of the
    PWM-branch loss terms (no sine dither), default `pwm_config` (substeps
    from the 50 Hz bound), for 1 and 4 carrier phases."""
    rows = []
    for nph in phases:
        cfg = O.pwm_config(protocol_scale=scale, n_phases=nph)
        proto = make_protocol(12.0, scale)
        for fp in points:
            t0 = time.perf_counter()
            v, g, ok = O.pwm_value_and_grad(valve, fp, cfg=cfg, proto=proto)
            t_jvp = time.perf_counter() - t0
            fds = {}
            for h in (0.01, 1.0, 4.0):
                vp = O.pwm_value_and_grad(valve, fp + h, cfg=cfg, proto=proto)[0]
                vm = O.pwm_value_and_grad(valve, fp - h, cfg=cfg, proto=proto)[0]
                fds[h] = {k: (vp[k] - vm[k]) / (2 * h) for k in ("hysteresis", "vibration")}
            rows.append(f"| {nph} | {fp:g} | {v['hysteresis']:.3f} | {v['vibration']:.4f} | "
                        f"{g['hysteresis']:+.4f} | " + " | ".join(f"{fds[h]['hysteresis']:+.4f}" for h in fds)
                        + f" | {g['vibration']:+.5f} | " + " | ".join(f"{fds[h]['vibration']:+.5f}" for h in fds)
                        + f" | {t_jvp:.1f} |")
            print(rows[-1], flush=True)
    head = [PWM_SECTION, "",
            f"thesis valve, thesis-sim scale {scale:g}, no sine dither, FourierPWM (12 harmonics), grid locked to "
            "the carrier (16 samples x 7 RK4 substeps per PWM period), vibration over the ramps. "
            f"{platform.node()}, {os.cpu_count()} CPUs. H in %, vib in % RMS, slopes per Hz; last column: "
            "wall time of one value+slope (s, compiled).", "",
            "| phases | f_pwm (Hz) | H | vib | AD dH/df | FD 0.01 | FD 1 | FD 4 | AD dvib/df | FD 0.01 | FD 1 | FD 4 "
            "| s |", "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    return head + rows


def pwm_main(scale, points):
    vl = vj.thesis()
    g = pwm_gradient_table(vl, scale, points)
    path = os.path.join(RES, "optimise_gradients.md")
    text = open(path, encoding="utf-8").read() if os.path.exists(path) else ""
    if PWM_SECTION in text:
        text = text[:text.index(PWM_SECTION)].rstrip() + "\n"
    with open(path, "w", encoding="utf-8") as fh:
        fh.write(text + "\n" + "\n".join(g) + "\n")
    print("\n".join(g))
    # optimiser vs a dense 1-D grid, default PWM config (4 phases), side by side
    cfg = O.pwm_config(protocol_scale=scale)
    proto = make_protocol(12.0, scale)
    t0 = time.perf_counter()
    res = O.optimise(vl, pwm=True, cfg=cfg, proto=proto)
    t_opt = time.perf_counter() - t0
    t0 = time.perf_counter()
    grid = O.pwm_map(vl, np.arange(50.0, 400.01, 5.0), cfg=cfg, proto=proto)
    t_grid = time.perf_counter() - t0
    k = int(np.argmin(grid["objective"]))
    lines = ["", f"PWM optimiser (map {len(res.map['pwm_frequency_hz'])} cells + {res.n_grad_evals} Adam steps, "
             f"{t_opt:.1f} s): {res.pwm_frequency_hz:.2f} Hz, loss {res.loss:.4f}; dense grid 50-400 Hz step 5 Hz "
             f"({len(grid['objective'])} cells, {t_grid:.1f} s): {grid['pwm_frequency_hz'][k]:g} Hz, loss "
             f"{grid['objective'][k]:.4f}. Stop: " + "; ".join(res.stop_reasons)]
    with open(path, "a", encoding="utf-8") as fh:
        fh.write("\n".join(lines) + "\n")
    print("\n".join(lines))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--pwm-only", action="store_true", help="only the PWM-branch gradient table and grid check")
    args = ap.parse_args()
    if args.pwm_only:
        pwm_main(0.4, [80.0, 120.0, 230.0, 300.0, 360.0])
        return
    vl = vj.thesis()
    os.makedirs(RES, exist_ok=True)
    lines = [f"# bench_optimise ({platform.node()}, {os.cpu_count()} CPUs, jax {jax.__version__})", ""]

    # 1. does the short loss protocol rank settings like the full one?
    amps, freqs = [2.0, 4.0, 6.0, 8.0, 10.0], [50.0, 100.0, 150.0, 200.0, 250.0, 300.0, 350.0]
    maps = {}
    for scale in (0.2, 0.4, 1.0):
        cfg = LossConfig(protocol_scale=scale, n_phases=1)
        t0 = time.perf_counter()
        maps[scale] = O.dither_map(vl, amps, freqs, cfg=cfg)
        print(f"map scale {scale}: {time.perf_counter() - t0:.1f} s", flush=True)
    lines += ["## Loss protocol: ranking against the full thesis-sim (15 s)", "",
              "Table 3 grid (2-10 % x 50-350 Hz), 1 phase. Spearman rank correlation of hysteresis and of the loss "
              "(w = 10) with the full protocol; the cell of the minimum loss.", "",
              "| protocol | hysteresis rho | loss rho | argmin loss (%, Hz) | min hysteresis (%) |", "|---|---|---|---|---|"]
    for scale, mp in maps.items():
        rh = spearmanr(mp["hysteresis"].ravel(), maps[1.0]["hysteresis"].ravel())[0]
        rl = spearmanr(mp["loss"].ravel(), maps[1.0]["loss"].ravel())[0]
        fi, ai = np.unravel_index(np.argmin(mp["loss"]), mp["loss"].shape)
        lines.append(f"| thesis-sim scale {scale:g} ({15 * scale:g} s) | {rh:.3f} | {rl:.3f} | "
                     f"{amps[ai]:g}, {freqs[fi]:g} | {mp['hysteresis'].min():.2f} |")
    lines.append("")

    # 2. optimiser vs dense grids, same loss (default config), side by side
    cfg = LossConfig()
    proto = make_protocol(12.0, cfg.protocol_scale)
    runs = 1 if args.quick else 3
    t_opt, res = [], None
    for _ in range(runs):
        t0 = time.perf_counter()
        res = O.optimise(vl, cfg=cfg, proto=proto)
        t_opt.append(time.perf_counter() - t0)
    grids = [(11, 13), (21, 31)] if not args.quick else [(11, 13)]
    rows = []
    for na, nf in grids:
        t0 = time.perf_counter()
        g = O.dither_map(vl, np.linspace(0, 10, na), np.linspace(50, 350, nf), cfg=cfg, proto=proto)
        tg = time.perf_counter() - t0
        fi, ai = np.unravel_index(np.argmin(g["loss"]), g["loss"].shape)
        rows.append((f"grid {na} x {nf} ({na * nf} cells)", tg, float(g["loss"].min()),
                     float(g["amplitude_pct"][ai]), float(g["frequency_hz"][fi]), na * nf * cfg.n_phases))
    best_grid = min(r[2] for r in rows)
    lines += ["## Time to a recommendation (thesis valve, default loss: thesis-sim scale "
              f"{cfg.protocol_scale:g}, {cfg.n_phases} phases, w = {cfg.weight:g})", "",
              "| method | wall time (s, median) | min loss | amplitude (%) | frequency (Hz) | forward solves | "
              "within 2 % of the densest grid |", "|---|---|---|---|---|---|---|"]
    n_opt = (res.n_map_evals + res.n_grad_evals * 3) * cfg.n_phases
    lines.append(f"| coarse map {len(res.map['amplitude_pct'])} x {len(res.map['frequency_hz'])} + optax "
                 f"({res.n_grad_evals} gradient steps) | {np.median(t_opt):.1f} | {res.loss:.4f} | "
                 f"{res.amplitude_pct:.2f} | {res.frequency_hz:.1f} | ~{n_opt} (jacfwd ~ 3 solves) | "
                 f"{res.loss <= 1.02 * best_grid} |")
    for name, tg, lmin, a, f, n in rows:
        lines.append(f"| {name} | {tg:.1f} | {lmin:.4f} | {a:.2f} | {f:.1f} | {n} | {lmin <= 1.02 * best_grid} |")
    lines += ["", f"Optimiser: map {res.seconds_map:.1f} s + refinement {res.seconds_refine:.1f} s (last run, "
              "compilation included in the first run only); stop reasons: " + "; ".join(res.stop_reasons), ""]
    # full recommendation (characteristics + re-simulation on the full protocol)
    t0 = time.perf_counter()
    rec, _, _ = O.recommend(vl)
    t_rec = time.perf_counter() - t0
    lines += [f"`recommend(thesis)` end to end (characteristics, optimisation, full 15 s re-simulation): "
              f"{t_rec:.1f} s -> {rec['amplitude_pct']:.2f} % {rec['frequency_hz']:.1f} Hz, hysteresis "
              f"{rec['hysteresis_pct']:.2f} % (no dither {rec['baseline_hysteresis_pct']:.2f} %), vibration "
              f"{rec['vibration_pct']:.3f} %.", ""]
    with open(os.path.join(RES, "bench_optimise.md"), "w", encoding="utf-8") as fh:
        fh.write("\n".join(lines) + "\n")
    print("\n".join(lines))

    # 3. gradients: naive vs locked, AD vs central differences
    g = ["# Frequency gradient of the hysteresis term: AD against central differences", "",
         "thesis valve, thesis-sim scale 0.4 (6 s). A smooth loss has AD = FD at every step h.", ""]
    g += gradient_table(vl, 0.4, [(2.0, 100.0), (5.0, 150.0), (5.0, 60.0), (3.0, 250.0)])
    with open(os.path.join(RES, "optimise_gradients.md"), "w", encoding="utf-8") as fh:
        fh.write("\n".join(g) + "\n")
    print("\n".join(g))
    pwm_main(0.4, [80.0, 120.0, 230.0, 300.0, 360.0])


if __name__ == "__main__":
    main()
