"""Which effect does a closed-loop model miss? (contract.md, "Closed-loop
records"; `diagnose` on a record with `q_ref`.)

Each candidate (`AXIS_LIBRARY`, or any registered stateless effect) is added
at its null value and the model refitted with it (`fit_closed_loop`, the
baseline's parameters and the effect's, started from the baseline fit and
the effect off: never from a known answer; the baseline's parameters that the
record does not determine are held, `HOLD_REL_SE`). Its evidence:

- the Wald statistic of the effect's parameters with the HAC covariance
  (the residual of a closed loop is strongly autocorrelated; the iid one
  would overstate significance), and its p-value;
- the share of the baseline's excess cost over the noise floor it removes;
- on held-out records, when given, the force (u) relative error before and
  after.

Verdict (the same rules as the valve's diagnosis): `supported` when the best
candidate is significant, beats every other one, and brings the cost within
`FLOOR_RATIO` of the noise floor or leaves a white residual; `partial` when it
is significant and best but something remains (then `remaining` gives the
signature of the rest); `none` when no candidate is significant or none
removes at least `MIN_SHARE` of the excess.
"""

from collections.abc import Callable, Sequence

import equinox as eqx
import numpy as np
from scipy import stats

from .._custom_types import ArrayLike, Float
from .._data.log import ClosedLoopLog
from .._fit.closed_loop import ClosedLoopFit, closed_loop_errors, fit_closed_loop
from .._model.axis import Axis
from .._model.axis_library import AXIS_LIBRARY
from .._model.effects import EFFECTS
from .._model.params import param_names
from .._results import ValvejaxError

ALPHA = 0.01
"""Significance level of a candidate's Wald test."""
FLOOR_RATIO = 1.3
"""A refit within this factor of the noise floor explains the record (`supported`)."""
HOLD_REL_SE = 1.0
"""Baseline parameters at a bound, or with a relative standard error above this, are held at their baseline
values in the candidates' refits (the record does not determine them; refitted, their flat directions stall
the LM: a LuGre baseline's Stribeck velocity at its bound did)."""
MIN_SHARE = 0.1
"""A candidate must remove at least this share of the baseline's excess cost to be named at all."""


class ClosedLoopDiagnosis(eqx.Module):
    """The result of `diagnose_closed_loop`.

    **Arguments:**

    - `ranking`: per candidate, best first (by cost after the refit), a dict of `effect`, `statistic` (Wald,
      HAC), `p_value`, `values` (the effect's fitted parameters), `relerr_u_before`, `relerr_u_after` (% on the
      fitted records), `heldout_relerr_u_before` / `_after` (% on held-out records, or None), `excess_share`.
    - `verdict`: the effect named, or None; `verdict_kind`: "supported", "partial" or "none".
    - `remaining`: the signature of the force residual that is left (after the verdict's refit, or the baseline's).
    - `baseline`: the baseline `ClosedLoopFit`; `refits`: effect name -> its `ClosedLoopFit`.
    """

    ranking: list[dict]
    verdict: str | None
    verdict_kind: str
    remaining: str
    baseline: ClosedLoopFit
    refits: dict

    def to_dict(self) -> dict:
        """`diagnosis.json`'s content (contract.md)."""
        rk = [{"effect": r["effect"], "statistic": r["statistic"], "p_value": r["p_value"],
               "nrmse_before": r["relerr_u_before"], "nrmse_after": r["relerr_u_after"],
               **{k: v for k, v in r.items() if k not in ("effect", "statistic", "p_value")}} for r in self.ranking]
        return {"ranking": rk, "verdict": self.verdict, "verdict_kind": self.verdict_kind, "remaining": self.remaining,
                "error_measure": "nrmse_before/after are the force (u) relative errors 100 ||u - u_model|| / ||u|| "
                                 "(%) of a closed-loop record",
                "baseline": {"status": self.baseline.status, "status_reason": self.baseline.status_reason,
                             "values": self.baseline.values, "relerr_pct": self.baseline.relerr_pct}}


def closed_loop_signature(record: ClosedLoopLog, u_residual: Float[ArrayLike, " n"], gtau: float) -> str:
    """What the force residual gtau (u - u_model) follows, in words.

    **Arguments:**

    - `record`: the `ClosedLoopLog`.
    - `u_residual`: measured minus model control voltage at its samples (V).
    - `gtau`: the drive gain (N/V).

    **Returns:** its RMS (N) and its correlation with the speed |q'|, the velocity q', the position q and
    the acceleration q'' (derivatives of the measured position, smoothed over 10 samples), strongest first.
    """
    q = np.asarray(record.q)
    k = 10
    qs = np.convolve(q, np.ones(k) / k, mode="same")
    v = np.gradient(qs, record.dt)
    a = np.gradient(np.convolve(v, np.ones(k) / k, mode="same"), record.dt)
    r = gtau * np.asarray(u_residual)
    sl = slice(2 * k, -2 * k)
    feats = {"the speed |q'|": np.abs(v), "the velocity q'": v, "the position q": q, "the acceleration q''": a}
    cs = {n: float(np.corrcoef(r[sl], f[sl])[0, 1]) for n, f in feats.items()}
    order = sorted(cs, key=lambda n: -abs(cs[n]))
    rms = float(np.sqrt(np.mean(r[sl] ** 2)))
    return (f"force residual {rms:.3g} N RMS; it correlates with " +
            ", ".join(f"{n} (r = {cs[n]:+.2f})" for n in order))


def diagnose_closed_loop(fit: ClosedLoopFit, records: ClosedLoopLog | Sequence[ClosedLoopLog],
                         candidates: Sequence[str] = AXIS_LIBRARY, *,
                         heldout: ClosedLoopLog | Sequence[ClosedLoopLog] = (), max_iter: int = 60,
                         map_fn: Callable | None = None) -> ClosedLoopDiagnosis:
    """Rank candidate effects for what the fitted closed-loop model misses
    (module docstring).

    **Arguments:**

    - `fit`: the baseline `ClosedLoopFit` (e.g. Coulomb+viscous) on `records`.
    - `records`: the `ClosedLoopLog`(s) it was fitted on.
    - `candidates`: effect names (`AXIS_LIBRARY` by default; a user's own registered stateless effects too).
    - `heldout`: records not fitted, to report the force error on data the refits did not see.
    - `max_iter`: the LM's iterations per refit.
    - `map_fn`: `map_fn(fn, items)` runs the refits (default in this process; a cluster's map).

    **Returns:** a `ClosedLoopDiagnosis`.
    """
    recs = [records] if isinstance(records, ClosedLoopLog) else list(records)
    held = [heldout] if isinstance(heldout, ClosedLoopLog) else list(heldout)
    unknown = [c for c in candidates if c not in EFFECTS]
    if unknown:
        raise ValvejaxError(f"unknown candidate effect(s) {unknown}; known: {sorted(EFFECTS)}")
    base: Axis = fit.axis
    cost0 = fit.cost
    floor = cost0 / fit.noise_ratio if fit.noise_ratio > 0 else 0.0
    excess = max(cost0 - floor, 1e-300)
    u0 = float(np.mean([e["u"] for e in fit.relerr_pct]))
    h0 = float(np.mean([closed_loop_errors(base, h)["relerr_pct"]["u"] for h in held])) if held else None

    held_fixed = tuple(n for n in fit.names if n in fit.at_bound or not fit.rel_stderr[n] <= HOLD_REL_SE)
    kept = tuple(n for n in fit.names if n not in held_fixed)

    def refit(name):
        ax = base.with_effect(EFFECTS[name].null())
        enames = [n for n in param_names(ax) if n.startswith(name + ".")]
        return fit_closed_loop(ax, recs, kept + tuple(enames), max_iter=max_iter, staged=False)

    results = list(map_fn(refit, list(candidates))) if map_fn is not None else [refit(c) for c in candidates]
    rows, refits = [], {}
    for name, res in zip(candidates, results):
        refits[name] = res
        idx = [k for k, n in enumerate(res.names) if n.startswith(name + ".")]
        th = np.array([res.values[res.names[k]] for k in idx])
        C = None if res.cov is None else res.cov[np.ix_(idx, idx)]
        if C is not None and np.all(np.isfinite(C)) and np.all(np.isfinite(th)):
            W = float(th @ np.linalg.pinv(C) @ th)
            p = float(stats.chi2.sf(W, len(idx)))
        else:
            W, p = float("nan"), 1.0
        row = {"effect": name, "statistic": W, "p_value": p,
               "values": {res.names[k]: res.values[res.names[k]] for k in idx},
               "relerr_u_before": u0, "relerr_u_after": float(np.mean([e["u"] for e in res.relerr_pct])),
               "excess_share": float((cost0 - res.cost) / excess), "noise_ratio_after": res.noise_ratio,
               "status_after": res.status, "held_fixed": list(held_fixed),
               "heldout_relerr_u_before": h0,
               "heldout_relerr_u_after": (float(np.mean([closed_loop_errors(res.axis, h)["relerr_pct"]["u"]
                                                         for h in held])) if held else None)}
        rows.append(row)
    rows.sort(key=lambda r: refits[r["effect"]].cost)
    verdict, kind = None, "none"
    if rows:
        b = rows[0]
        res = refits[b["effect"]]
        significant = b["p_value"] < ALPHA and b["excess_share"] >= MIN_SHARE
        if significant:
            verdict = b["effect"]
            kind = "supported" if (res.noise_ratio <= FLOOR_RATIO or res.white) else "partial"
    last = refits[verdict] if verdict else fit
    rem = "; ".join(closed_loop_signature(rc, res_u["u"], float(last.axis.gtau))
                    for rc, res_u in zip(recs, last.residuals or []))
    if kind == "partial":
        rem = (f"{verdict} explains {100 * rows[0]['excess_share']:.0f} % of the excess error over the noise floor; "
               f"something remains ({last.noise_ratio:.3g} x the floor): " + rem)
    elif kind == "none":
        rem = "none of the candidates is supported by the data: " + rem
    return ClosedLoopDiagnosis(ranking=rows, verdict=verdict, verdict_kind=kind, remaining=rem, baseline=fit,
                               refits=refits)
