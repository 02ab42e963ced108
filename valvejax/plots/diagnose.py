"""Figures of comparison and diagnosis (they take results and compute
nothing new): measured vs model, residual tests, the effect ranking, and
the model journal's error falling step by step."""


import matplotlib.pyplot as plt
import numpy as np

from . import save_figure


def _save(fig, path):
    return save_figure(fig, path, dpi=100)


def plot_compare(comparison, path, k: int = 0, title: str = ""):
    """Six panels for log k of `compare(...)`: time series, loop, residual,
    autocorrelation and command cross-correlation (99 % bounds), spectrum."""
    a = comparison.arrays[k]
    c = comparison["logs"][k]
    unit = comparison.output_unit
    fig, ax = plt.subplots(2, 3, figsize=(13, 6.5))
    ax[0, 0].plot(a["t"], a["y"], lw=0.7, label="measured")
    ax[0, 0].plot(a["t"], a["y_model"], lw=0.9, label="model")
    ax[0, 0].set(xlabel="t (s)", ylabel=f"output ({unit})", title=f"fit {c['fit_pct']:.1f} %")
    ax[0, 0].legend()
    ax[0, 1].plot(a["u"], a["y"], lw=0.6, label=f"measured (hyst. {c['measured']['hysteresis_pct'] or 0:.1f} %)")
    ax[0, 1].plot(a["u"], a["y_model"], lw=0.8, label=f"model (hyst. {c['model']['hysteresis_pct'] or 0:.1f} %)")
    ax[0, 1].set(xlabel="command u (V)", ylabel=f"output ({unit})", title="hysteresis loop")
    ax[0, 1].legend(fontsize=8)
    ax[0, 2].plot(a["t"], a["e"], lw=0.6, color="C3")
    ax[0, 2].axhline(0, color="k", lw=0.5)
    ax[0, 2].set(xlabel="t (s)", ylabel=f"residual ({unit})", title="measured - model")
    for axx, lags, vals, ttl in ((ax[1, 0], a["lags"], a["ac"], "residual autocorrelation"),
                                 (ax[1, 1], a["xlags"], a["xc"], "command-residual cross-correlation")):
        axx.bar(lags, vals, width=0.8, color="C0")
        axx.axhline(a["bound"], color="C3", ls="--", lw=0.8, label="99 % bound")
        axx.axhline(-a["bound"], color="C3", ls="--", lw=0.8)
        axx.set(xlabel="lag (samples)", title=ttl)
        axx.legend(fontsize=8)
    ax[1, 2].semilogy(a["f"], a["psd"] + 1e-300, lw=0.8)
    ax[1, 2].set(xlabel="frequency (Hz)", ylabel="PSD", title="residual spectrum")
    if title:
        fig.suptitle(title)
    return _save(fig, path)


def plot_regimes(comparison, path, k: int = 0):
    """Residual RMS (% of span) and mean per regime for log k."""
    reg = comparison["logs"][k]["regimes"]
    names = list(reg)
    span = comparison["logs"][k]["span"]
    fig, ax = plt.subplots(figsize=(8, 4))
    x = np.arange(len(names))
    ax.bar(x - 0.2, [reg[n]["rms_pct_span"] for n in names], 0.4, label="RMS")
    ax.bar(x + 0.2, [100 * reg[n]["mean"] / span for n in names], 0.4, label="mean")
    ax.set_xticks(x, names, rotation=45, ha="right", fontsize=8)
    ax.set_ylabel("residual (% of span)")
    ax.axhline(0, color="k", lw=0.5)
    ax.legend()
    ax.set_title("residual by regime")
    return _save(fig, path)


def plot_ranking(diagnosis, path):
    """Score statistics of the candidates (log scale) with the Bonferroni
    critical value, and the NRMSE before and after the confirming refits."""
    from scipy import stats

    d = diagnosis.to_dict() if hasattr(diagnosis, "to_dict") else diagnosis
    rk = d["ranking"]
    names = [r["effect"] for r in rk][::-1]
    st = [max(r["statistic"], 1e-2) for r in rk][::-1]
    m = len(rk)
    crit = stats.chi2.isf(d["alpha"] / max(m, 1), 1)
    fig, ax = plt.subplots(1, 2, figsize=(12, 4.5))
    colors = ["C2" if n == d["verdict"] else "C0" for n in names]
    ax[0].barh(names, st, color=colors)
    ax[0].set_xscale("log")
    ax[0].axvline(crit, color="C3", ls="--", label=f"critical value (alpha {d['alpha']}, Bonferroni, 1 dof)")
    ax[0].set(xlabel="score (LM) statistic, prewhitened", title=f"verdict: {d['verdict']}")
    ax[0].legend(fontsize=8)
    done = [r for r in rk if r["nrmse_after"] is not None]
    if done:
        x = np.arange(len(done))
        ax[1].bar(x - 0.2, [100 * r["nrmse_before"] for r in done], 0.4, label="before")
        ax[1].bar(x + 0.2, [100 * r["nrmse_after"] for r in done], 0.4, label="after refit with the effect")
        ax[1].set_xticks(x, [r["effect"] for r in done], rotation=20, ha="right")
        ax[1].set(ylabel="NRMSE (%)", title="confirmation by refitting")
        ax[1].legend(fontsize=8)
    return _save(fig, path)


def plot_journal(journal, path):
    """NRMSE (fit logs and held-out logs) and BIC of each model version."""
    ent = journal.entries if hasattr(journal, "entries") else journal
    labels = [e["label"] for e in ent]
    x = np.arange(len(ent))
    fig, ax = plt.subplots(1, 2, figsize=(11, 4))
    ax[0].plot(x, [100 * e["nrmse"] for e in ent], "o-", label="fit logs")
    if any(e.get("heldout_nrmse") is not None for e in ent):
        ax[0].plot(x, [100 * e["heldout_nrmse"] if e.get("heldout_nrmse") is not None else np.nan for e in ent],
                   "s--", label="held-out logs")
    floor = [e.get("noise_floor") for e in ent if e.get("noise_floor") is not None]
    if floor:
        ax[0].axhline(100 * floor[0], color="k", ls=":", label="noise floor")
    ax[0].set_xticks(x, labels, rotation=20, ha="right")
    ax[0].set(ylabel="NRMSE (%)", title="error, step by step")
    ax[0].legend(fontsize=8)
    ax[1].plot(x, [e["bic"] for e in ent], "o-")
    ax[1].set_xticks(x, labels, rotation=20, ha="right")
    ax[1].set(ylabel="BIC", title="BIC (lower is better)")
    return _save(fig, path)
