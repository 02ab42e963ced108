"""Reproduce thesis Fig. 21-22 (steps), Fig. 24-25 (staircase hysteresis,
stick-slip) and Fig. 27-30 / Table 2 (dither) with the thesis valve, side by
side with the thesis's numbers. Writes experiments/results/thesis_reproduce.md
and PNG figures. Run: python experiments/thesis_reproduce.py
"""

import os
import platform
import time

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from scipy.signal import butter, filtfilt  # noqa: E402

import valvejax as vj  # noqa: E402
from valvejax import _metrics as metrics  # noqa: E402

OUT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "results")
FS = 2000.0


def steps(valve):
    rows = []
    fig, ax = plt.subplots(figsize=(7, 4))
    for V in (1.0, 2.0, 4.0, 6.0, 12.0):
        sol = vj.simulate(valve, vj.VoltageDrive(vj.step(V, 0.0, 0.25)), fs=20000.0)
        m = metrics.step_metrics(sol.ts, sol.q)
        rows.append((V, m))
        ax.plot(np.asarray(sol.ts) * 1e3, sol.q, label=f"{V:g} V")
    ax.set_xlabel("t (ms)"); ax.set_ylabel("Q (L/min)"); ax.set_xlim(0, 150); ax.grid(alpha=.3); ax.legend()
    ax.set_title("Step responses (thesis Fig. 21-22)")
    fig.tight_layout(); fig.savefig(os.path.join(OUT, "fig21_22_steps.png"), dpi=110); plt.close(fig)
    return rows


def thesis_gap(sol, period, fs=FS):
    """Variants of the gap: Parker max vs command (ours), mean gap, max gap vs
    the coil current, and max gap after the thesis's 5th-order Butterworth
    filtfilt (Appendix 1: butter(5, 20/250), i.e. 20 Hz at 500 Hz sampling)."""
    ts, u, q, i = (np.asarray(a) for a in (sol.ts, sol.u_cmd, sol.q, sol.i))
    out = dict(max_vs_command=float(metrics.hysteresis_pct(ts, u, q, period)),
               mean_vs_command=float(metrics.mean_gap_pct(ts, u, q, period)))
    b, a = butter(5, 20.0 / (fs / 2))
    qf, i_f = filtfilt(b, a, q), filtfilt(b, a, i)
    out["max_filtered_20Hz"] = float(metrics.hysteresis_pct(ts, u, qf))
    # vs current: branches of the filtered current (monotone only after filtering)
    grid = np.linspace(0.05, 0.95, 181) * (i_f.max() - i_f.min()) + i_f.min()
    rising, falling, _ = metrics.segments(u)
    up = np.interp(grid, np.sort(i_f[rising]), qf[rising][np.argsort(i_f[rising])])
    dn = np.interp(grid, np.sort(i_f[falling]), qf[falling][np.argsort(i_f[falling])])
    out["max_vs_current_filtered"] = float(100 * np.max(np.abs(up - dn)) / np.ptp(qf))
    return out


def dither_runs(valve):
    settings = [("No dither", None, 8.0), ("2 % - 100 Hz", (2.0, 100.0), 5.0),
                ("5 % - 100 Hz", (5.0, 100.0), 3.0), ("5 % - 200 Hz", (5.0, 200.0), 7.0)]
    res = []
    fig, axes = plt.subplots(2, 2, figsize=(10, 8))
    for ax, (label, d, thesis_h) in zip(axes.ravel(), settings):
        drive = vj.VoltageDrive(vj.thesis_sim(), vj.SineDither(*d) if d else None)
        t0 = time.perf_counter()
        sol = vj.simulate(valve, drive, fs=FS)
        dt = time.perf_counter() - t0
        period = drive.dither_period
        g = thesis_gap(sol, period)
        vib = float(metrics.vibration_pct(sol.ts, sol.u_cmd, sol.q, period))
        res.append((label, thesis_h, g, vib, dt, sol))
        qa = np.asarray(sol.q if period is None else metrics.period_average(sol.ts, sol.q, period))
        ax.plot(np.asarray(sol.u_cmd), np.asarray(sol.q), lw=0.3, color="0.7", label="raw")
        ax.plot(np.asarray(sol.u_cmd), qa, lw=1.0, label="period-averaged")
        ax.set_title(f"{label}: {g['max_vs_command']:.1f} % (thesis {thesis_h:g} %)")
        ax.set_xlabel("u (V)"); ax.set_ylabel("Q (L/min)"); ax.grid(alpha=.3); ax.legend(fontsize=8)
    fig.tight_layout(); fig.savefig(os.path.join(OUT, "fig27_30_dither_loops.png"), dpi=110); plt.close(fig)
    return res


def staircase_figs(sol):
    ts = np.asarray(sol.ts)
    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    axes[0].plot(np.asarray(sol.u_cmd), np.asarray(sol.q), lw=0.8)
    axes[0].set_xlabel("u (V)"); axes[0].set_ylabel("Q (L/min)"); axes[0].set_title("Staircase hysteresis (Fig. 24)")
    m = (ts > 2.0) & (ts < 3.0)
    ax2 = axes[1]
    ax2.plot(ts[m], np.asarray(sol.v)[m] * 1e3, lw=0.8, label="v (mm/s)")
    ax2.plot(ts[m], np.asarray(sol.F)[m] * 10, lw=0.8, label="F friction x10 (N)")
    ax2.plot(ts[m], np.asarray(sol.x)[m] * 1e4, lw=0.8, label="x (0.1 mm)")
    ax2.set_xlabel("t (s)"); ax2.set_title("Stick-slip (Fig. 25)"); ax2.legend(fontsize=8)
    for a in axes:
        a.grid(alpha=.3)
    fig.tight_layout(); fig.savefig(os.path.join(OUT, "fig24_25_staircase_stickslip.png"), dpi=110); plt.close(fig)
    v = np.asarray(sol.v)
    ramp = (ts > 0.2) & (ts < 4.8)
    slips = int(np.sum(np.diff((v[ramp] > 5e-4).astype(int)) == 1))
    return slips


def pwm_figure():
    """Fig. 16-17: coil current of a ramp under high-frequency PWM (averaged),
    low-frequency switched PWM, and HF PWM + external dither; the ripple of
    the switched PWM depends on the duty cycle, the external dither does not."""
    valve = vj.thesis()
    cmd = vj.PiecewiseLinear((0.0, 1.0), np.asarray([0.0, 12.0]))
    cases = [("high-frequency PWM (averaged)", vj.VoltageDrive(cmd), vj.FixedStep(2.5e-5)),
             ("low-frequency PWM 100 Hz (switched)", vj.VoltageDrive(cmd, pwm=vj.SwitchedPWM(frequency_hz=100.0)),
              vj.FixedStep(2.5e-6)),
             ("HF PWM + 5 % 100 Hz dither", vj.VoltageDrive(cmd, vj.SineDither(5.0, 100.0)), vj.FixedStep(2.5e-5))]
    fig, ax = plt.subplots(figsize=(8, 4))
    rows = []
    for label, drive, m in cases:
        sol = vj.simulate(valve, drive, fs=20000.0, method=m)
        ax.plot(np.asarray(sol.ts), np.asarray(sol.i) * 1e3, lw=0.6, label=label)
        i = np.asarray(sol.i)
        t = np.asarray(sol.ts)
        pp = [float(np.ptp(i[(t > c - 0.05) & (t < c + 0.05)] - np.polyval(np.polyfit(
            t[(t > c - 0.05) & (t < c + 0.05)], i[(t > c - 0.05) & (t < c + 0.05)], 1),
            t[(t > c - 0.05) & (t < c + 0.05)]))) for c in (0.25, 0.5, 0.75)]
        rows.append((label, pp))
    ax.set_xlabel("t (s)"); ax.set_ylabel("i (mA)"); ax.grid(alpha=.3); ax.legend(fontsize=8)
    ax.set_title("Ramp current: PWM ripple vs external dither (Fig. 16-17)")
    fig.tight_layout(); fig.savefig(os.path.join(OUT, "fig16_17_pwm_ripple.png"), dpi=110); plt.close(fig)
    return rows


def main():
    os.makedirs(OUT, exist_ok=True)
    valve = vj.thesis()
    st = steps(valve)
    dres = dither_runs(valve)
    slips = staircase_figs(dres[0][5])
    pwm_rows = pwm_figure()
    L = ["# Thesis reproduction (valvejax vs Vo 2017)", "",
         f"Machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores; "
         f"generated by `experiments/thesis_reproduce.py`.", "",
         "## Step responses (Fig. 21-22)", "",
         "| step | rise 10-90 % (ms) | settling 2 % (ms) | overshoot (%) | final Q (L/min) | thesis |",
         "|---|---|---|---|---|---|"]
    for V, m in st:
        th = "rise ~10 ms, settling ~30 ms, little overshoot" if V == 2.0 else (
            "longer settling, more overshoot" if V > 2 else "")
        L.append(f"| {V:g} V | {m['rise_time_s']*1e3:.1f} | {m['settling_time_s']*1e3:.1f} | "
                 f"{m['overshoot_pct']:.1f} | {m['final']:.2f} | {th} |")
    L += ["", "![steps](fig21_22_steps.png)", "",
          "## Hysteresis with and without dither (Fig. 24, 27-30; Table 2)", "",
          f"thesis-sim (15 s), outputs at {FS:g} Hz. Stick-slip events on the rising ramp: {slips}.", "",
          "| dither | thesis Table 2 | valvejax: max gap vs command (Parker, contract) | mean gap | "
          "max gap after 20 Hz Butterworth (thesis filter) | max gap vs filtered current | vibration % | solve (s) |",
          "|---|---|---|---|---|---|---|---|"]
    for label, th, g, vib, dt, _ in dres:
        L.append(f"| {label} | {th:g} % | {g['max_vs_command']:.2f} % | {g['mean_vs_command']:.2f} % | "
                 f"{g['max_filtered_20Hz']:.2f} % | {g['max_vs_current_filtered']:.2f} % | {vib:.3f} | {dt:.2f} |")
    L += ["", "![loops](fig27_30_dither_loops.png)", "", "![staircase](fig24_25_staircase_stickslip.png)", ""]
    F_span = 20.0 * 12.0 / 100.0  # alpha * Vmax / R, N
    nod = dres[0][2]
    L += ["## Why the no-dither hysteresis differs from the thesis", "",
          f"- Bounds from the friction levels: a spool that slides on both branches lags by Fc, a gap of "
          f"2 Fc / (alpha Vmax / R) = {200 * 0.1 / F_span:.1f} % of the span; one that sticks until break-away "
          f"lags by up to Fs, {200 * 0.2 / F_span:.1f} %. Our staircase (stick-slip, {slips} slips per ramp) "
          f"reaches the break-away bound at the stair edges: max gap {nod['max_vs_command']:.1f} % "
          f"(above 2 Fs/F because the spool also sticks short of both ends, which shrinks the output span), mean gap {nod['mean_vs_command']:.1f} %.",
          "- The thesis's 8 % equals the sliding (Coulomb) bound. Neither its low-pass filter "
          f"({nod['max_filtered_20Hz']:.1f} % after the Appendix-1 Butterworth) nor plotting against the current "
          f"({nod['max_vs_current_filtered']:.1f} %) explains the difference; the thesis does not give its "
          "gap read-out, solver or tolerances. A gap read between the stair centre lines, or a simulation whose "
          "spool never fully sticks, would give about 2 Fc/F. We do not tune the model to match.",
          "- With dither: " + "; ".join(f"{lab} {g['max_vs_command']:.1f} % vs thesis {th:g} %"
                                         for lab, th, g, *_ in dres[1:])
          + ". The trends of Table 2 (more amplitude: less hysteresis; 200 Hz: more than 100 Hz at the same "
          "amplitude) are reproduced; absolute values at 5 % are smaller in the model.", ""]
    L += ["## PWM ripple as dither (Fig. 16-17)", "",
          "Peak-to-peak coil-current ripple (mA, detrended) on a 0-12 V ramp over 1 s, at duty 25 %, 50 %, 75 %; "
          "RL formula (`pwm_ripple_amplitude`, 100 Hz): " + ", ".join(
              f"{1e3 * float(vj.pwm_ripple_amplitude(D, 100.0, 100.0, 0.1)):.1f}" for D in (0.25, 0.5, 0.75)), "",
          "| drive | D = 25 % | D = 50 % | D = 75 % |", "|---|---|---|---|"]
    for label, pp in pwm_rows:
        L.append(f"| {label} | " + " | ".join(f"{1e3 * p:.2f}" for p in pp) + " |")
    L += ["", "![pwm](fig16_17_pwm_ripple.png)", ""]
    path = os.path.join(OUT, "thesis_reproduce.md")
    with open(path, "w") as fh:
        fh.write("\n".join(L) + "\n")
    print("\n".join(L))


if __name__ == "__main__":
    main()
