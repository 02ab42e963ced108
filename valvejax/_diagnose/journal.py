"""The model journal: each version of a model (its effects, parameters, fit
%, NRMSE, BIC and held-out error), so that a figure shows the error falling
step by step (`plots.diagnose.plot_journal`)."""

from __future__ import annotations

import os
from collections.abc import Sequence

from .._data.io import write_json_atomic
from .._metrics import nrmse_pooled
from .._data.log import Log, as_logs
from .._fit.fit import FitResult
from .._model.effects import effect_params
from .diagnose import evaluate_fit


class Journal:
    """A list of model versions (dicts), in the order they were made: add one
    with `record`, write them with `save`.

    **Arguments:** none (`Journal()` starts empty; `entries` holds the versions).
    """

    entries: list[dict]

    def __init__(self) -> None:
        self.entries: list[dict] = []

    def record(self, label: str, fit: FitResult, logs: Log | Sequence[Log], heldout: Log | Sequence[Log] | None = None,
               noise_floor: float | None = None, note: str = "") -> dict:
        """Add a version.

        **Arguments:**

        - `label`: the version's name.
        - `fit`: a `FitResult` (from `fit` or `refit`).
        - `logs`: the logs it was fitted on.
        - `heldout`: other logs of the same valve, scored with the offset
          re-estimated (their mean residual), or None.
        - `noise_floor`: the NRMSE a perfect model would reach, or None.
        - `note`: a remark.

        **Returns:** the entry (label, effects, params, fit %, NRMSE, BIC, held-out NRMSE).
        """
        logs = as_logs(logs)
        nr = nrmse_pooled([lg.y for lg in logs], fit.residuals)
        e = {"label": label, "effects": {ef.name: effect_params(ef) for ef in fit.valve.effects},
             "params": {k: float(v) for k, v in fit.values.items()}, "fit_pct": [float(f) for f in fit.fit_pct],
             "nrmse": nr, "bic": float(fit.bic), "heldout_nrmse": None, "noise_floor": noise_floor, "note": note}
        if heldout is not None:
            ho = as_logs(heldout)
            ev = evaluate_fit(fit.valve, ho)
            e["heldout_nrmse"] = nrmse_pooled([lg.y for lg in ho], ev["residuals"])
        self.entries.append(e)
        return e

    def to_dict(self) -> dict:
        """The json-able journal: `{"versions": [...]}`."""
        return {"versions": list(self.entries)}

    def save(self, path: str | os.PathLike) -> None:
        write_json_atomic(path, self.to_dict())

    def table(self) -> str:
        """One line per version, for humans."""
        lines = [f"{'version':28s} {'NRMSE %':>8s} {'held-out %':>10s} {'BIC':>10s}  effects"]
        for e in self.entries:
            ho = "" if e["heldout_nrmse"] is None else f"{100 * e['heldout_nrmse']:.2f}"
            lines.append(f"{e['label']:28s} {100 * e['nrmse']:8.2f} {ho:>10s} {e['bic']:10.1f}  "
                         f"{', '.join(e['effects']) or '-'}")
        return "\n".join(lines)
