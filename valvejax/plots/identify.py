"""Figures of identification: measured vs model output, loops, residuals, correlation."""

import os

import matplotlib.pyplot as plt
import numpy as np


def plot_fit(log, res, path, k: int = 0):
    """Time series and hysteresis loop, measured vs identified model, plus
    residuals and the parameter correlation matrix, for log k of FitResult `res`."""
    y = np.asarray(log.y) - res.offsets[k]
    ym = np.asarray(res.y_model[k])
    t = np.asarray(log.t)
    x = np.asarray(log.i) if log.i is not None else np.asarray(log.u)
    fig, ax = plt.subplots(2, 2, figsize=(11, 7.5))
    ax[0, 0].plot(t, y, lw=0.6, label="measured (offset removed)")
    ax[0, 0].plot(t, ym, lw=0.9, label="model")
    ax[0, 0].set_xlabel("t (s)")
    ax[0, 0].set_ylabel(f"output {log.output}")
    ax[0, 0].legend(fontsize=8)
    ax[0, 0].set_title(f"{os.path.basename(log.path)}: fit {res.fit_pct[k]:.2f} %")
    ax[0, 1].plot(x, y, lw=0.5, label=f"measured, hysteresis {res.hysteresis_measured[k]:.1f} %")
    ax[0, 1].plot(x, ym, lw=0.9, label=f"model, hysteresis {res.hysteresis_model[k]:.1f} %")
    ax[0, 1].set_xlabel("current i (A)" if log.i is not None else "voltage u (V)")
    ax[0, 1].legend(fontsize=8)
    ax[1, 0].plot(t, np.asarray(res.residuals[k]), lw=0.5)
    ax[1, 0].set_xlabel("t (s)")
    ax[1, 0].set_ylabel("measured - model")
    n = len(res.names)
    im = ax[1, 1].imshow(np.asarray(res.corr), vmin=-1, vmax=1, cmap="RdBu_r")
    ax[1, 1].set_xticks(range(n), res.names, rotation=45, fontsize=8)
    ax[1, 1].set_yticks(range(n), [f"{nm} {'' if res.identifiable[nm] else '(n.i.)'}" for nm in res.names],
                        fontsize=8)
    ax[1, 1].set_title("parameter correlation")
    fig.colorbar(im, ax=ax[1, 1])
    for a in ax.flat[:3]:
        a.grid(alpha=0.3)
    fig.tight_layout()
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path
