"""Figures of simulations: hysteresis loops, time series, step responses."""

import os

import matplotlib.pyplot as plt
import numpy as np

from .._metrics import period_average


def plot_hysteresis(sols: dict, path, xlabel="command u (V)"):
    """Output vs command for {label: (Solution, dither_period_s or None)}."""
    fig, ax = plt.subplots(figsize=(6, 4.5))
    for label, (sol, period) in sols.items():
        q = np.asarray(sol.q if period is None else period_average(sol.ts, sol.q, period))
        ax.plot(np.asarray(sol.u_cmd), q, lw=1, label=label)
    ax.set_xlabel(xlabel)
    ax.set_ylabel("output")
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_timeseries(sol, path, fields=("i", "v", "F", "x"), t_range=None):
    """Stacked time series of solution fields (SI units)."""
    fig, axes = plt.subplots(len(fields), 1, figsize=(7, 1.8 * len(fields)), sharex=True)
    t = np.asarray(sol.ts)
    m = np.ones_like(t, bool) if t_range is None else (t >= t_range[0]) & (t <= t_range[1])
    for ax, f in zip(np.atleast_1d(axes), fields):
        ax.plot(t[m], np.asarray(getattr(sol, f))[m], lw=0.8)
        ax.set_ylabel(f)
        ax.grid(alpha=0.3)
    np.atleast_1d(axes)[-1].set_xlabel("t (s)")
    fig.tight_layout()
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
