"""Figures of a closed-loop record: measured vs model position and force, the force residual against velocity."""

import matplotlib.pyplot as plt
import numpy as np


def plot_closed_loop(record, u_model, q_model, path, gtau: float, title: str = ""):
    """Position and force (gtau u) measured vs model over time, and the force
    residual against the measured velocity; written to `path` (PNG)."""
    t, q, u = np.asarray(record.t), np.asarray(record.q), np.asarray(record.u)
    v = np.gradient(np.convolve(q, np.ones(10) / 10, mode="same"), record.dt)
    fig, ax = plt.subplots(3, 1, figsize=(10, 9))
    ax[0].plot(t, q, lw=0.8, label="measured q")
    ax[0].plot(t, q_model, lw=0.8, ls="--", label="model q")
    ax[0].plot(t, record.q_ref, lw=0.5, alpha=0.6, label="q_ref")
    ax[0].set_ylabel("position (m)")
    ax[0].legend(fontsize=8)
    ax[0].set_title(title)
    ax[1].plot(t, gtau * u, lw=0.5, label="measured force gtau u")
    ax[1].plot(t, gtau * np.asarray(u_model), lw=0.7, label="model")
    ax[1].set_ylabel("force (N)")
    ax[1].set_xlabel("t (s)")
    ax[1].legend(fontsize=8)
    ax[2].plot(v[10:-10], gtau * (u - np.asarray(u_model))[10:-10], ".", ms=1, alpha=0.4)
    ax[2].set_xlabel("measured velocity (m/s)")
    ax[2].set_ylabel("force residual (N)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
