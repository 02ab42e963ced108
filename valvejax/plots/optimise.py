"""Figures of the dither optimisation: the acceptability map with the
optimiser's path, hysteresis loops before and after, loss landscape."""


import matplotlib.pyplot as plt
import numpy as np

from . import save_figure

from .._metrics import period_average


def _save(fig, path):
    return save_figure(fig, path, dpi=110)


def plot_map(mp: dict, path, paths=(), best=None, vibration_limit_pct=None, term="hysteresis"):
    """Heat map of `term` over amplitude x frequency (a `dither_map` /
    `OptimiseResult.map` dict), unacceptable cells (vibration above the
    limit) hatched, the optimiser's paths and the optimum drawn on it."""
    a = np.asarray(mp["amplitude_pct"])
    f = np.asarray(mp["frequency_hz"])
    z = np.asarray(mp[term])
    fig, ax = plt.subplots(figsize=(7, 5))
    da = (a[1] - a[0]) / 2 if len(a) > 1 else 0.5
    df = (f[1] - f[0]) / 2 if len(f) > 1 else 5
    im = ax.imshow(z, origin="lower", aspect="auto", cmap="viridis",
                   extent=[a[0] - da, a[-1] + da, f[0] - df, f[-1] + df])
    fig.colorbar(im, ax=ax, label=f"{term} (%)")
    if vibration_limit_pct is not None:
        vib = np.asarray(mp["vibration"])
        for i in range(len(f)):
            for j in range(len(a)):
                ok = vib[i, j] <= vibration_limit_pct
                ax.text(a[j], f[i], "+" if ok else "-", ha="center", va="center",
                        color="white" if ok else "red", fontsize=12, fontweight="bold")
    for k, p in enumerate(paths):
        p = np.asarray(p)
        ax.plot(p[:, 0], p[:, 1], "-o", ms=3, lw=1.2, color="orange", label="optimiser path" if k == 0 else None)
    if best is not None:
        ax.plot([best[0]], [best[1]], "*", ms=16, color="red", label="recommendation")
    ax.set_xlabel("dither amplitude (% of Vmax)")
    ax.set_ylabel("dither frequency (Hz)")
    title = f"{term}; + acceptable, - vibration > {vibration_limit_pct:g} %" if vibration_limit_pct else term
    ax.set_title(title, fontsize=10)
    if paths or best is not None:
        ax.legend(loc="upper right", fontsize=8)
    return _save(fig, path)


def plot_loops(before, after, path, labels=("no dither", "recommended")):
    """Hysteresis loops (output vs command) before and after: (Solution,
    period_s or None) pairs."""
    fig, ax = plt.subplots(figsize=(6, 4.5))
    for (sol, period), lab in zip((before, after), labels):
        q = np.asarray(sol.q if period is None else period_average(sol.ts, sol.q, period))
        ax.plot(np.asarray(sol.u_cmd), q, lw=1, label=lab)
    ax.set_xlabel("command u (V)")
    ax.set_ylabel("output")
    ax.grid(alpha=0.3)
    ax.legend()
    return _save(fig, path)


def plot_landscape(freqs, values, path, ylabel="loss", labels=None):
    """Loss against frequency (one or more curves), e.g. a naive and the
    phase-averaged, dither-locked loss."""
    fig, ax = plt.subplots(figsize=(6, 4))
    values = np.atleast_2d(values)
    for k, v in enumerate(values):
        ax.plot(freqs, v, lw=1, label=None if labels is None else labels[k])
    ax.set_xlabel("dither frequency (Hz)")
    ax.set_ylabel(ylabel)
    ax.grid(alpha=0.3)
    if labels:
        ax.legend()
    return _save(fig, path)


def plot_pwm_map(mp: dict, path, paths=(), best=None, vibration_limit_pct=None):
    """The PWM branch's 1-D map (a `pwm_map` / `OptimiseResult.map` dict):
    hysteresis and vibration (ramp ripple) against the PWM frequency, cells
    above the vibration limit marked, the optimiser's paths and the optimum."""
    f = np.asarray(mp["pwm_frequency_hz"])
    h = np.asarray(mp["hysteresis"])
    vib = np.asarray(mp["vibration"])
    fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(7, 6), sharex=True)
    ax1.plot(f, h, "o-", lw=1, label="hysteresis (loss protocol)")
    ax2.semilogy(f, vib, "o-", lw=1, color="C1", label="vibration over the ramps")
    if vibration_limit_pct is not None:
        ax2.axhline(vibration_limit_pct, color="red", lw=1, ls="--", label=f"limit {vibration_limit_pct:g} %")
        bad = vib > vibration_limit_pct
        ax1.plot(f[bad], h[bad], "x", color="red", ms=9, label="vibration above the limit")
    for k, p in enumerate(paths):
        p = np.asarray(p)[:, 0]
        ax1.plot(p, np.interp(p, f, h), "-o", ms=3, lw=1.2, color="orange",
                 label="optimiser path (interpolated)" if k == 0 else None)
    if best is not None:
        for ax in (ax1, ax2):
            ax.axvline(best, color="red", lw=1.5, alpha=0.6, label="recommendation" if ax is ax1 else None)
    ax1.set_ylabel("hysteresis (%)")
    ax2.set_ylabel("vibration (% RMS)")
    ax2.set_xlabel("PWM frequency (Hz), no external dither")
    for ax in (ax1, ax2):
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    return _save(fig, path)
