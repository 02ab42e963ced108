"""Output-error identification of friction (and any other) parameters from
ramp logs, with uncertainty, an honest end state and identifiability advice.

The model is simulated over the whole log (driven by the measured current
referenced to the command, or by the voltage when the log has none:
`preprocess.log_drive`) and compared with the measured output; the problem
(`problem.py`: residuals scaled by each log's span, per-log offsets, bounds
by reparametrisation) is solved by the one Levenberg-Marquardt (`lm.py`) on
fixed-step RK4 (`STEP_POLICY.for_fit`: forward-mode Jacobians through the
adaptive solver are wrong where the spool sticks at rest, RK4's are exact
for its discrete scheme). With more than Fc, Fs the fit is staged
(`fit_stages`).

Starts: the loop geometry (`starts.initial_guess`), then line scans of the
cost over Fs - Fc and Fc (`starts.scan_starts`): with stick-slip the cost is
rough across Fs - Fc (the slip heights set the slip count) and its valleys
are narrow. The global phase over a `GlobalRange` (`starts.global_starts`,
the default) adds the starts of a vs x sigma0 grid; without it, a second
opinion (`starts.second_opinion`: vs, sigma0, sigma1 moved) runs, and when
the best is not "good" (converged, fit % >= min_fit_pct and its cost below
NOISE_RATIO_LIMIT times the noise floor estimated from the data,
`problem.noise_floor`) `fit` restarts from the scan's other minima and
seeded points. Every start that ends within `equivalent_cost_gap` of the
best widens the errors to span it (`probe_and_restart`). A fit that could
end `ok` while its vs lies well below the fastest slide (so that it reads Fc
from the slides) also fits the rival explanation, the Stribeck drop not passed
(`stribeck_alternative`: vs held above the slides), as one more start. When both Fc and
Fs are fitted, Fc is fitted as Fs / (Fs/Fc) with the ratio on `problem.FS_OVER_FC_BOUNDS` (eq. 6: a static
level at or above the sliding one).

Uncertainty (`uncertainty.py`), in physical coordinates (a parameter at its
bound keeps its Jacobian column): the larger of the Gauss-Newton covariance
and a Newey-West sandwich with Andrews' bandwidth (stick-slip residuals are
correlated in time), plus the covariance caused by noise in the measured
current that drives the model (errors in variables). The end state
(`status.py`): `ok`, `suspect` with the reason, or `failed`. Measurements
behind these choices: benchmarks/README.md and benchmarks/results/.
"""
from __future__ import annotations

import math
import time as _time
from collections.abc import Sequence

import equinox as eqx
import jax.numpy as jnp
import numpy as np
import scipy.special
from jaxtyping import Float

from .._jit_cache import release_if_needed
from .. import _metrics as metrics
from .._data.log import Log, as_logs
from .._data.preprocess import AutoCutoff, Cutoff, as_cutoff
from .._data.filters import lowpass
from .._model.params import LUGRE, get_param, param_names, set_params
from .._model.valve import Valve
from .._solve.methods import STEP_POLICY, FixedStep
from .lm import CONVERGED_CODES, code_message, lm_continued, unpadded_state
from .problem import (FitProblem, make_problem, make_transform, noise_floor, pad_problem, real_rows,
                      residual_and_jacobian_phys, restate, simulate_solutions, with_bounds)
from .starts import (DEFAULT_RANGE, N_RESTARTS, NOISE_RATIO_LIMIT, GlobalRange, global_starts, initial_guess, multistart_points,
                     second_opinion,
                     scan_starts)
from .status import DETERMINED_REL_SE, advice_for, at_floor, classify, whiteness
from .uncertainty import (Probe, correlation, covering_scale, drive_noise_covariance, hac_covariance, inv_psd,
                          likelihood_probe, solver_shift, unknown_as_inf)




ADVICE = {
    "Fc": "a slow full ramp up and down with holds (the loop width sets Fc)",
    "Fs": "a slow ramp with stick-slip, or a reversal from rest (breakaway sets Fs)",
    "vs": "ramps at several speeds (the Stribeck curve needs a range of spool velocities)",
    "sigma0": "small reversals (a few % of the range) or dither: pre-sliding stiffness shows only there",
    "sigma1": "dither or faster small reversals (bristle damping acts at high frequency)",
    "sigma2": "faster ramps (viscous friction grows with spool velocity)",
    "Kq": "a log whose output spans the full range",
    "Kp": "a log whose output spans the full range",
    "p0": "a log that starts from zero current",
}
AT_BOUND_SHARE = 0.005
"""A positive parameter within this share of its log-range counts as at its bound (e.g. within a factor
1.08 of Fc's 1e-5 N); a parameter on a linear range only at the bound itself."""
EQUIVALENT_CHI2 = 4.0
"""Two minima whose costs differ by at most this many noise variances are equally supported (their
interval spans both)."""
REL_SE_LIMIT = DETERMINED_REL_SE  # relative standard error above which a parameter is not determined by the logs


class FitResult(eqx.Module):
    """The result of `fit` (physical units; per-log lists in the order of the logs).

    **Arguments:**

    - `valve`: the fitted `Valve`.
    - `names`: the fitted parameters' flat names.
    - `values`, `stderr`: fitted values and standard errors (SI, `UNITS`).
    - `corr`: their correlation matrix (order of `names`).
    - `fit_pct`: 100 (1 - NRMSE) per log, % (MATLAB `compare`); `nrmse` the NRMSE per log.
    - `residuals`: measured minus model per log (output unit); `y_model` the model output per log.
    - `sigma`: the noise std (output unit, the first log's span).
    - `n_data`: the number of samples; `cost`: the sum of squared residuals (output units^2).
    - `converged`, `message`, `n_iter`: the optimiser's stop (`RESULTS` message) and iterations.
    - `identifiable`: name -> whether the logs determine it; `advice`: what test would determine the rest.
    - `hysteresis_measured`, `hysteresis_model`: the loop width per log, % of span.
    - `bic`: n log(cost / n) + p log n.
    - `offsets`, `offsets_stderr`: per-log sensor offsets and their standard errors (output unit).
    - `stderr_iid`, `stderr_hac`, `rel_stderr`: standard errors for white and
      for autocorrelated (Newey-West) residuals, and relative ones.
    - `initial`: the start values; `n_starts`: the starts tried; `time_s`: wall time (s).
    - `log_paths`: the logs' paths.
    - `stderr_conditional`: standard errors as if the non-identifiable parameters were known, or None.
    - `theta`, `jacobian`: the solution in the fit coordinates (`Transform`,
      offsets last) and d(scaled residual)/d theta there, or None.
    - `spans`: the output span per log (the residual's scale), or None.
    - `status`, `status_reason`: "ok", "suspect" or "failed" and why (`status.py`).
    - `noise_ratio`: cost / the noise floor estimated from the data.
    - `white`: whether every log's residual passes the whiteness test.
    - `reproducibility`: the model output of the fit's solver against an
      independent one (`StepPolicy.for_check`: adaptive Tsit5 without dither,
      a 4x finer step with): (RMS change / noise std, largest change / span,
      the largest shift of an estimate that the change causes / its
      statistical standard error), or None.
    - `stderr_solver`: name -> the shift of the estimate that the solver's
      error causes (the output change of `reproducibility` projected on the
      Jacobian, linearised; physical units), added in quadrature to `stderr`;
      None when not checked (a fit whose model is not fixed-step).
    """

    valve: Valve
    names: tuple[str, ...]
    values: dict[str, float]
    stderr: dict[str, float]
    corr: Float[np.ndarray, "p p"]
    fit_pct: list[float]
    nrmse: list[float]
    residuals: list[Float[np.ndarray, " n"]]
    y_model: list[Float[np.ndarray, " n"]]
    sigma: float
    n_data: int
    cost: float
    converged: bool
    message: str
    n_iter: int
    identifiable: dict[str, bool]
    advice: list[str]
    hysteresis_measured: list[float]
    hysteresis_model: list[float]
    bic: float
    offsets: list[float]
    offsets_stderr: list[float]
    stderr_iid: dict[str, float]
    stderr_hac: dict[str, float]
    rel_stderr: dict[str, float]
    initial: dict[str, float]
    n_starts: int
    time_s: float
    log_paths: list[str]
    stderr_conditional: dict[str, float] | None = None  # as if the non-identifiable parameters were known
    theta: Float[np.ndarray, " m"] | None = None  # the solution in the fit coordinates (`Transform`), offsets last
    jacobian: Float[np.ndarray, "n m"] | None = None  # d(scaled residual)/d theta at `theta` (score tests)
    spans: list[float] | None = None  # output span per log (the residual's scale)
    status: str = "ok"  # "ok", "suspect" or "failed" (status.py); see status_reason
    status_reason: str = ""
    noise_ratio: float = float("nan")  # cost / the noise floor estimated from the data
    white: bool = False  # every log's residual passes the whiteness test
    reproducibility: tuple[float, float, float] | None = None  # against STEP_POLICY.for_check: see the docstring
    stderr_solver: dict[str, float] | None = None  # name -> the estimate's shift the solver's error causes (in stderr)
    se_widening: dict[str, float] | None = None  # name -> factor the likelihood probe widened its linearised error by

    def summary(self) -> str:
        """A few lines for humans."""
        lines = [f"{self.status}: {self.status_reason}",
                 f"{'converged' if self.converged else 'NOT converged'}: {self.message} "
                 f"({self.n_iter} iterations, {self.n_starts} start(s), {self.time_s:.1f} s)"]
        for n in self.names:
            flag = "" if self.identifiable[n] else "  (not determined by this log)"
            flag += "" if self.status == "ok" else f"  [standard error of a {self.status} fit]"
            lines.append(f"  {n:>14s} = {self.values[n]:.5g} +- {self.stderr[n]:.2g}{flag}")
        for k, p in enumerate(self.log_paths):
            lines.append(f"  {p}: fit {self.fit_pct[k]:.2f} %, hysteresis measured "
                         f"{self.hysteresis_measured[k]:.2f} % vs model {self.hysteresis_model[k]:.2f} %, "
                         f"offset {self.offsets[k]:+.3g} +- {self.offsets_stderr[k]:.2g}")
        lines += [f"  advice: {a}" for a in self.advice]
        return "\n".join(lines)

    def to_dict(self) -> dict:
        """Standard errors and fit statistics (json-able), for the valve file."""
        return {
            "fitted": list(self.names), "stderr": dict(self.stderr), "stderr_iid": dict(self.stderr_iid),
            "stderr_hac": dict(self.stderr_hac),
            "correlation": np.asarray(self.corr).tolist(), "identifiable": dict(self.identifiable),
            "advice": list(self.advice), "fit_pct": list(self.fit_pct), "nrmse": list(self.nrmse),
            "sigma": self.sigma, "n_data": self.n_data, "cost": self.cost, "bic": self.bic,
            "converged": self.converged, "message": self.message, "n_iter": self.n_iter,
            "n_starts": self.n_starts, "hysteresis_measured_pct": list(self.hysteresis_measured),
            "hysteresis_model_pct": list(self.hysteresis_model), "offsets": list(self.offsets),
            "offsets_stderr": list(self.offsets_stderr), "initial": dict(self.initial),
            "logs": list(self.log_paths), "time_s": self.time_s,
            "stderr_conditional": dict(self.stderr_conditional or {}),
            "status": self.status, "status_reason": self.status_reason, "noise_ratio": self.noise_ratio,
            "white_residual": self.white, "stderr_valid": self.status == "ok",
            "reproducibility": None if self.reproducibility is None else list(self.reproducibility),
            "stderr_solver": dict(self.stderr_solver or {}),
            "se_widening": None if self.se_widening is None else
            {k: (v if np.isfinite(v) else None) for k, v in self.se_widening.items()},
        }



def fit_stages(names) -> list[tuple]:
    """The staged order of a fit (each stage starts from the last): the
    friction levels Fc, Fs with the other model parameters (Kq, ...) first
    (the loop width and jumps determine them from any start), then effect
    parameters ("effect.param", from their start value), then vs and sigma0,
    then all. Stages that add nothing are dropped. (Fitting an effect together
    with Fc, Fs from the start can end in a local minimum: benchmarks/README.md,
    "Measurements behind the code's choices".)"""
    names = tuple(names)
    first = {n for n in names if n in ("Fc", "Fs") or (n not in LUGRE and "." not in n)}
    effects = first | {n for n in names if "." in n}
    second = effects | {n for n in names if n in ("vs", "sigma0")}
    out = []
    for st in (first, effects, second, set(names)):
        t = tuple(n for n in names if n in st)
        if t and (not out or len(t) > len(out[-1])):
            out.append(t)
    return out


def fit(valve: Valve, logs: Log | Sequence[Log], params: Sequence[str] = LUGRE, *, offsets: bool = True,
        multistart: int | None = None, max_iter: int = 60, joint: bool | None = None, guess: bool = True, ftol: float = 1e-6,
        xtol: float = 1e-8, gtol: float = 1e-10, current_cutoff_hz: Cutoff = AutoCutoff(),
        min_fit_pct: float = 90.0, smoothing_s: Sequence[float] = (), staged: bool = True, se_tol: float = 0.05,
        method: FixedStep | None = None, drive_noise: bool = True, scan: bool = True,
        dt_max_s: float | None = None, search: GlobalRange | None = DEFAULT_RANGE, pad: bool = True,
        assess: bool = True) -> FitResult:
    """Fit parameters of `valve` to one log, or jointly to several logs of one
    valve (shared physics, a per-log output offset), by output-error
    Levenberg-Marquardt on the one least-squares problem (`problem.py`).

    **Arguments:**

    - `valve`: the model to start from (e.g. `thesis()` or a valve file).
    - `logs`: a `Log` or a list of logs of one valve.
    - `params`: flat parameter names (`param_names(valve)`; effect ones as
      "effect.param"); default the LuGre friction.
    - `offsets`: fit one output offset per log (a nuisance term, output unit).
    - `multistart`: None = extra starts only when the first is not good (not
      converged, fit below `min_fit_pct`, or cost above NOISE_RATIO_LIMIT
      times the noise floor): the scan's other minima, then seeded points; an
      int = that many extra seeded starts always; 0 = never. The best start wins.
    - `max_iter`, `ftol`, `xtol`, `gtol`, `se_tol`: per stage, the LM stops on a
      relative cost reduction below ftol, a step below xtol (internal
      coordinates), a gradient below gtol, or a step below se_tol standard errors.
    - `guess`: start from the loop geometry (`initial_guess`), else from `valve`.
    - `scan`: refine the start by the line scans of Fc, Fs around it
      (`scan_starts`); False: start from the guess (or `valve`) as it is.
    - `search`: a `GlobalRange` (default `DEFAULT_RANGE`): the global phase
      over that range adds its starts (`global_starts`: a grid of vs x sigma0
      levels, a line scan of Fs - Fc at each) to the scanned one, in place of
      the second opinion and the restarts; None: the local start only (the
      scanned start, the second opinion, restarts when not good). The phase
      applies when Fc, Fs and vs or sigma0 are fitted on logs without dither
      (`searches_globally`).
    - `staged`: fit in the stages of `fit_stages`, each from the last.
    - `current_cutoff_hz`: the drive current's low-pass (`filter_current`): a
      cut-off (Hz), `AutoCutoff()` (default) or None.
    - `method`, `dt_max_s`: the model's solver (default `STEP_POLICY.for_fit`).
    - `drive_noise`: add the covariance caused by noise in the measured
      current (`drive_noise_covariance`) to the standard errors.
    - `smoothing_s`: continuation windows (s, widest first; off by default).
    - `joint`: accepted for symmetry with the CLI (a list of logs is always joint).
    - `pad`: simulate each log padded to its `bucket_length` (`pad_problem`:
      less than 1/8 more samples, with zero weight; the same results), so that
      logs of similar lengths share compiled programs, with each other and
      with `fit_many`'s.
    - `assess`: check the result (the solver check against an independent
      solver, the model's outputs for the status and advice); False: the
      estimate, its linearised and probed errors and the status without those
      checks (for a caller that needs only the estimate, as `diagnose` does
      before its own refit).

    **Returns:** a `FitResult`: values and standard errors (SI), the status
    (`ok`, `suspect` or `failed` with its reason, `status.py`), which
    parameters the logs do not determine and the advice, fit %, residuals.
    """
    release_if_needed()  # a long run of many compilations stays below the memory-map limit
    t_start = _time.perf_counter()
    current_cutoff_hz = as_cutoff(current_cutoff_hz)
    logs = as_logs(logs)
    names = tuple(params)
    pk = dict(offsets=offsets, current_cutoff_hz=current_cutoff_hz, method=method, dt_max_s=dt_max_s)
    prob = make_problem(valve, logs, names, **pk)
    _, starts_null = make_transform(valve, names)
    g0 = initial_guess(valve, logs, names) if guess else {}
    base = {n: g0.get(n, starts_null.get(n, float(get_param(valve, n)))) for n in names}
    sk = dict(offsets=offsets, current_cutoff_hz=current_cutoff_hz, method=method, dt_max_s=dt_max_s)
    scanned = scan_starts(valve, logs, names, base, pad=pad, **sk)[0] if scan else [base]
    extra = global_starts(valve, logs, names, base, search, pad=pad, **sk)[0] if scan and search is not None else []
    starts = scanned[:1] + extra
    if isinstance(multistart, int) and multistart > 0:
        starts += multistart_points(names, starts[0], multistart)
    stages = fit_stages(names) if staged else [names]
    sub = {}  # stage names -> problem (built once; its valve is replaced per start)
    for st in stages[:-1]:
        sub[st] = make_problem(valve, logs, st, **pk)
    sub[names] = prob
    solve = {k: pad_problem(v) if pad else v for k, v in sub.items()}  # what the LM solves
    sim = solve[names]

    def run(d, bounds=None):  # (physical start, bounds replaced: `with_bounds`) -> final state
        d = dict(d)
        offs = np.zeros(prob.n_off)
        n_it, st = 0, None
        for names_k in stages:
            fixed = {n: v for n, v in d.items() if n not in names_k}
            pr = with_bounds(solve[names_k], bounds)
            if fixed:
                pr = eqx.tree_at(lambda q: q.valve, pr, set_params(prob.valve, fixed))
            th = jnp.asarray(np.concatenate([pr.transform.to_theta([d[n] for n in names_k]), offs]))
            st = unpadded_state(pr, lm_continued(pr, th, smoothing_s, max_iter=max_iter, ftol=ftol, xtol=xtol,
                                                 gtol=gtol, se_tol=se_tol))
            n_it += int(st.it)
            if not np.isfinite(float(st.cost)):  # the later stages from the same point: the last one's state
                continue  # (of every fitted parameter, not finite) ends as `failed`
            ph = pr.transform.to_phys(np.asarray(st.theta[:len(names_k)]))
            d.update({n: float(ph[k]) for k, n in enumerate(names_k)})
            offs = np.asarray(st.theta[len(names_k):])
        if bounds:
            st = restate(sim, st, pr.transform)
        return eqx.tree_at(lambda x: x.it, st, jnp.asarray(n_it))

    if multistart is None and not extra:  # (the global phase's starts are the second opinions)
        starts = starts + [second_opinion(names, starts[0])]
    results = [run(d) for d in starts]
    best = min(results, key=state_cost)
    if multistart is None and not extra and not is_good(best, prob, min_fit_pct):
        others = scanned[1:] if scan else scan_starts(valve, logs, names, base, pad=pad, **sk)[0]
        for d in others + multistart_points(names, starts[0], N_RESTARTS):
            results.append(run(d))
            best = min(results, key=state_cost)
            if is_good(best, prob, min_fit_pct):
                break
    best, pr = probe_and_restart(
        prob, names, best, results, run, sim=sim, rivals=assess,
        scan=lambda b: scan_starts(valve, logs, names, b, pad=pad, **sk)[0] if scan else [b])
    return finish(prob, logs, names, best, len(results), base, t_start, max_iter, current_cutoff_hz, drive_noise,
                  start_costs=[state_cost(st) for st in results], probe=pr, sim=sim, assess=assess)



def state_cost(s) -> float:
    """An LM state's cost, inf when it is not finite (for picking the best start)."""
    c = float(s.cost)
    return c if np.isfinite(c) else np.inf


def probe_and_restart(prob, names, best, results: list, run, sim=None, rivals: bool = True,
                      scan=None) -> tuple:
    """The likelihood probe at the best LM state (`probe_state`); a probed
    point below its cost is one more start (`run`: physical values -> final
    state, appended to `results`). After a restart that wins, the errors are
    the wider of the two probes'. They span every start in `results` whose
    cost is at most `equivalent_cost_gap` above the best's
    (`covering_scale`: equally supported minima). Used by `fit` and
    `fit_many`. `sim`: `prob` padded (`pad_problem`), whose costs are
    `prob`'s, to evaluate them on. With `rivals`, a candidate `ok` fit also
    runs the fit of the rival explanation `stribeck_alternative` (`run(start,
    bounds=...)`) from the best start of `scan` (physical start -> `scan_starts`'
    starts, best first) around its start, one more of `results`; where it wins,
    the fit from it with vs free too.
    Returns (best state, probe)."""
    sim = prob if sim is None else sim
    pr = probe_state(sim, best)
    first = None
    if pr is not None and pr.better_theta is not None:
        ph = prob.transform.to_phys(pr.better_theta)
        results.append(run({n: float(ph[k]) for k, n in enumerate(names)}))
        old, best = best, min(results, key=state_cost)
        if best is not old:
            first, pr = pr, probe_state(sim, best)
    alt = stribeck_alternative(prob, sim, names, best) if rivals else None
    if alt is not None:  # (before the covering: the alternative is one of the starts it spans)
        start, bounds = alt
        results.append(run((scan(start) if scan is not None else [start])[0], bounds))
        old, best = best, min(results, key=state_cost)
        if best is not old:  # the rival wins: its fit with vs free too (it was held)
            ph = prob.transform.to_phys(np.asarray(best.theta[:len(names)]))
            results.append(run({n: float(ph[k]) for k, n in enumerate(names)}))
            best = min(results, key=state_cost)
            first, pr = pr, probe_state(sim, best)
    if pr is None:
        return best, pr
    # the cost is rough at the scale of one standard error: the wider of the two probes, and intervals that
    # span every start that ended within EQUIVALENT_CHI2 noise variances of the best (equally supported)
    sc = pr.scale if first is None else np.maximum(pr.scale, first.scale)
    r = np.asarray(best.r)
    s2 = float(r @ r) / max(r.shape[0] - np.asarray(best.theta).shape[0], 1)
    tol = equivalent_cost_gap(prob, best, s2)
    for other in results:
        if other is not best and state_cost(other) - state_cost(best) <= tol:
            sc = np.maximum(sc, covering_scale(other.theta, best.theta, best.J, s2, len(names), prob.transform))
    return best, eqx.tree_at(lambda q: q.scale, pr, sc)


STRIBECK_SEEN = 3.0
"""The Stribeck drop counts as passed (Fc, the level beyond it, as seen) where the spool slides faster than this
many vs (as `status.advice_for` says)."""
STRIBECK_ALT_X = 0.25
"""The rival fit holds vs at v_max / STRIBECK_ALT_X (`stribeck_alternative`)."""
STRIBECK_ALT_BAND = 1e-3
"""... within this relative band (a narrow bound: the same compiled programs as the fit's)."""


def stribeck_alternative(prob, sim, names, best) -> tuple[dict, dict] | None:
    """The start of the rival explanation "the spool never passes the Stribeck
    drop", when the best state (physical values from `prob`'s transform) is a
    candidate `ok` fit (`status.at_floor`) whose vs lies below the fastest
    sliding velocity v_max (simulated on `sim`, the padded problem) over
    STRIBECK_SEEN: there the fit reads Fc, the friction beyond the drop, from
    the slides. A log whose slides stay slow shows the friction curve g(v)
    (eq. 6) only on [0, v_max]; a small vs with Fc near g(v_max), and a large
    vs with Fc far below, describe it alike. The rival's start keeps the best's
    values and holds vs at vs_r = v_max / STRIBECK_ALT_X (the drop not passed:
    g falls by 6 % of Fs - Fc at v_max), by bounds a relative
    STRIBECK_ALT_BAND wide: held, not only bounded below (why, and the case
    behind it: benchmarks/README.md, "The rival fit"). Returns (start, bounds)
    for `run`, or None when not applicable. Its end is one more of the fit's
    starts: where it ends within `equivalent_cost_gap` of the best the errors
    span it, where lower it wins.
    """
    if not {"Fc", "Fs", "vs"} <= set(names) or not np.isfinite(state_cost(best)):
        return None
    p = len(names)
    ph = prob.transform.to_phys(np.asarray(best.theta[:p]))
    d = {n: float(ph[k]) for k, n in enumerate(names)}
    r, k0, white = np.asarray(best.r), 0, True
    for y in prob.ys:
        white = white and whiteness(r[k0:k0 + y.shape[0]])[0]
        k0 += y.shape[0]
    if not at_floor(state_cost(best) / noise_floor(prob), white):
        return None
    v_max = max(float(np.max(np.abs(np.asarray(sl.v)[:y.shape[0]])))
                for sl, y in zip(simulate_solutions(sim, d), prob.ys))
    if not v_max > STRIBECK_SEEN * d["vs"]:
        return None
    vs_r = v_max / STRIBECK_ALT_X
    return dict(d, vs=vs_r), {"vs": (vs_r, vs_r * (1.0 + STRIBECK_ALT_BAND))}


def equivalent_cost_gap(prob, best, s2: float) -> float:
    """The largest cost gap (scaled cost units) over the best start's at which
    another start's minimum is equally supported: EQUIVALENT_CHI2 noise
    variances `s2`, or the best's own excess over the noise floor
    (`noise_floor`) when that is larger. The excess is the misfit that noise
    does not explain (the model's and the solver's error, the noise in the
    measured drive), and minima whose costs differ by less than it cannot be
    ranked by the data (the fits from the truth in
    experiments/results/identify_study.md show how far from the floor the
    truth itself ends)."""
    return max(EQUIVALENT_CHI2 * s2, state_cost(best) - noise_floor(prob))


def probe_state(prob, s) -> Probe | None:
    """`likelihood_probe` at an LM state (None when its cost is not finite)."""
    r = np.asarray(s.r)
    if not np.all(np.isfinite(r)) or not np.all(np.isfinite(np.asarray(s.J))):
        return None
    m = np.asarray(s.theta).shape[0]
    s2 = float(np.sum(r * r)) / max(r.shape[0] - m, 1)
    return likelihood_probe(prob, np.asarray(s.theta), np.asarray(s.J), s2)


def fit_pct_of_state(s, prob):
    r = np.asarray(s.r)
    out, k0 = [], 0
    for y, sp in zip(prob.ys, prob.spans):
        n = y.shape[0]
        rk = r[k0:k0 + n] * sp
        yk = np.asarray(y)
        out.append(metrics.fit_pct(yk, yk + rk))
        k0 += n
    return out


def is_good(s, prob, min_fit_pct, noise_ratio: float | None = None):
    """Converged, fit % >= min_fit_pct in every log, and cost <= noise_ratio
    (default NOISE_RATIO_LIMIT) times the noise floor (`noise_floor`)."""
    c = int(s.code)
    lim = NOISE_RATIO_LIMIT if noise_ratio is None else noise_ratio
    return c in CONVERGED_CODES and np.isfinite(float(s.cost)) and min(fit_pct_of_state(s, prob)) >= min_fit_pct \
        and float(s.cost) <= lim * noise_floor(prob)



def finish(prob, logs, names, s, n_starts, initial, t_start, max_iter, cutoff_hz: Cutoff = AutoCutoff(),
           drive_noise=True, start_costs=None, assess: bool = True, probe: Probe | None = None,
           sim: FitProblem | None = None) -> FitResult:
    """The result of a fit from its final LM state `s` on `prob`: covariances,
    likelihood probe, identifiability, fit statistics and status. `sim`:
    `prob` padded (`pad_problem`; `fit`'s and `fit_many`'s), on which the simulations
    run (the same values on `prob`'s samples; one compiled program per padded
    length instead of one per length)."""
    sim = prob if sim is None else sim
    p = len(names)
    theta = np.asarray(s.theta)
    J = np.asarray(s.J)
    r = np.asarray(s.r)
    n = r.shape[0]
    m = theta.shape[0]
    code = int(s.code)
    converged = code in CONVERGED_CODES
    tr = prob.transform
    phys = tr.to_phys(theta[:p])
    sig = scipy.special.expit(theta[:p])
    kind = np.asarray(tr.kind)
    share = np.where((kind == 0) | (kind == 3), AT_BOUND_SHARE, 1e-6)  # (linear kinds: the bound itself)
    at_bound = (sig < share) | (sig > 1 - share)
    # Jacobian in physical units (parameters, then offsets in output units): a parameter at
    # its bound keeps its column, so its correlation with the others inflates their errors
    offs_span = theta[p:]
    if np.any(at_bound) and np.all(np.isfinite(r)):
        _, Jph = residual_and_jacobian_phys(sim, jnp.asarray(phys), jnp.asarray(offs_span))
        Jph = np.asarray(Jph)[real_rows(sim)]
    elif tr.coupled:  # Fc = Fs / ratio: J_theta = J_phys dphys/dtheta, a full matrix (offsets: output units)
        Jph = np.concatenate([np.linalg.solve(tr.dphys_dtheta(theta[:p]).T, J[:, :p].T).T, J[:, p:]], axis=1)
    else:
        D = np.concatenate([tr.dphys_dtheta(theta[:p]), np.ones(prob.n_off)])  # offsets: output units already
        Jph = J / np.where(D == 0, 1e-300, D)
    cost_scaled = float(np.sum(r * r)) if np.all(np.isfinite(r)) else float("nan")
    s2 = cost_scaled / max(n - m, 1)
    ok = np.all(np.isfinite(Jph)) and np.isfinite(s2)
    H = Jph.T @ Jph if ok else None
    cov_iid_p = s2 * inv_psd(H) if ok else np.full((m, m), np.nan)
    segs, k0 = [], 0
    for y in prob.ys:
        segs.append((k0, k0 + y.shape[0]))
        k0 += y.shape[0]
    cov_hac_p = hac_covariance(Jph, r, None, segs) if ok else np.full((m, m), np.nan)
    cov_drive = drive_noise_covariance(sim, logs, phys, Jph, current_cutoff_hz=cutoff_hz) if ok and drive_noise \
        else np.zeros((m, m))
    cov_hac_p = cov_hac_p + cov_drive
    cov_iid_p = cov_iid_p + cov_drive
    se_iid = unknown_as_inf(np.sqrt(np.maximum(np.diag(cov_iid_p), 0)))
    se_hac = unknown_as_inf(np.sqrt(np.maximum(np.diag(cov_hac_p), 0)))
    se = np.maximum(se_iid, se_hac)
    # the likelihood probe widens the errors where the cost is not quadratic over +-1 SE (stick-slip)
    if assess and ok and probe is None:
        probe = probe_state(sim, s)
    widen = np.ones(m)
    if probe is not None:
        widen[:p] = probe.scale
        if probe.better_cost is not None and start_costs is not None:
            start_costs = list(start_costs) + [float(probe.better_cost)]
    with np.errstate(invalid="ignore"):
        se = unknown_as_inf(se * widen)  # (0 x inf: a zero error at a bound widened without limit)
    n_logs = [int(y.shape[0]) for y in prob.ys]
    values_all = {nm: float(phys[k]) for k, nm in enumerate(names)}

    def outputs(methods=None):  # (v, q, ok) of every log on its own samples (NumPy)
        return [(np.asarray(sl.v)[:nk], np.asarray(sl.q)[:nk], int(sl.status) == 0)
                for sl, nk in zip(simulate_solutions(sim, values_all, methods), n_logs)]

    sols = outputs() if assess and np.all(np.isfinite(r)) else None
    # the solver's own error: the fit's model against an independent solver (STEP_POLICY.for_check); its
    # output change, projected on the Jacobian, is the shift it would cause in each estimate, added to the errors
    repro, shift = None, np.zeros(m)
    if sols is not None and all(isinstance(mt, FixedStep) for mt in prob.methods):
        checks = tuple(STEP_POLICY.for_check(lg.dither_hz, mt) for lg, mt in zip(logs, prob.methods))
        fine = outputs(checks)
        if not all(fb[2] for fb in fine):  # the independent solver failed (max steps): the 4x finer step instead
            fine = outputs(tuple(FixedStep(mt.dt / 4.0) for mt in prob.methods))
        d_rms, d_max, dr = 0.0, 0.0, []
        for (_, qa, _), (_, qb, _), sg, sp in zip(sols, fine, prob.sigmas, prob.spans):
            dq = qb - qa
            d_rms = max(d_rms, float(np.sqrt(np.mean((dq - np.mean(dq)) ** 2)) / max(float(sg), 1e-300)))
            d_max = max(d_max, float(np.max(np.abs(dq - np.mean(dq))) / float(sp)))
            dr.append(dq / float(sp))
        dr = np.concatenate(dr)
        if ok:
            shift = solver_shift(Jph, dr)
        stat = np.where(se[:p] > 0, se[:p], np.inf)
        k_worst = int(np.argmax(shift[:p] / stat))
        repro = (d_rms, d_max, float(shift[k_worst] / stat[k_worst]), names[k_worst])
        with np.errstate(invalid="ignore"):
            se = unknown_as_inf(np.sqrt(se * se + shift * shift))
    # the correlations: the HAC ones
    corr = correlation(cov_hac_p)[:p, :p]
    values = {nm: float(phys[k]) for k, nm in enumerate(names)}
    stderr = {nm: float(se[k]) for k, nm in enumerate(names)}
    rel = {nm: float(se[k] / max(abs(phys[k]), 1e-300)) for k, nm in enumerate(names)}
    ident, advice = {}, []
    v_max = float(max(np.max(np.abs(v)) for v, _, _ in sols)) if sols is not None else None
    dithered = any(lg.dither_hz is not None for lg in logs)
    vs_now = values.get("vs", float(get_param(prob.valve, "vs")) if "vs" in param_names(prob.valve) else None)
    for k, nm in enumerate(names):
        okk = np.isfinite(rel[nm]) and rel[nm] <= REL_SE_LIMIT and not at_bound[k]
        ident[nm] = bool(okk)
        if not okk:
            why = "it sits at its bound" if at_bound[k] else f"relative standard error {rel[nm]:.2g}"
            if not at_bound[k] and not np.isfinite(widen[k]):
                why = "the cost stays within one noise variance of its minimum over +-30 linearised standard errors"
            elif not at_bound[k] and widen[k] > 1.5:
                why += (f", widened x{widen[k]:.2g} by the likelihood probe (the cost is not quadratic there) or to "
                        "span another start's equally good fit")
            what = advice_for(nm, dither=dithered, v_max=v_max, vs=vs_now,
                              base=ADVICE.get(nm, "a test that excites it"))
            advice.append(f"{nm} is not determined by these logs ({why}); to determine it, record {what}")
    # errors of the identifiable ones if the others were known (conditional), for comparison
    se_cond = dict(stderr)
    bad = [k for k in range(p) if not ident[names[k]]]
    keep = [k for k in range(m) if k not in bad]
    if bad and ok and keep:
        Jk = Jph[:, keep]
        ck = np.sqrt(np.maximum(np.diag(np.maximum(s2 * inv_psd(Jk.T @ Jk),
                                                   hac_covariance(Jk, r, None, segs))), 0))
        for j, k in enumerate(keep):
            if k < p:
                se_cond[names[k]] = float(ck[j])
        good = [names[k] for k in range(p) if ident[names[k]]]
        if good:
            advice.append(f"the standard errors of {', '.join(good)} include the uncertainty of "
                          f"{', '.join(names[k] for k in bad)} (marginal); `stderr_conditional` gives them as if "
                          "those were known")
    fixed = [nm for nm in LUGRE if nm not in names and nm in param_names(prob.valve)]
    if fixed:
        advice.append(f"all standard errors are conditional on the fixed {', '.join(fixed)}")
    for a in range(p):
        for b in range(a + 1, p):
            if abs(corr[a, b]) > 0.98 and ident[names[a]] and ident[names[b]]:
                advice.append(f"{names[a]} and {names[b]} are strongly correlated ({corr[a, b]:+.3f}); "
                              "their combination is better determined than either")
    vl = set_params(prob.valve, values)
    fitp, nrmse, resid, ymod, hm, hmod, offs, offs_se = [], [], [], [], [], [], [], []
    k0 = 0
    total_cost = 0.0
    for j, (lg, y, sp) in enumerate(zip(logs, prob.ys, prob.spans)):
        nk = y.shape[0]
        rk = r[k0:k0 + nk] * sp  # model + offset - measured
        k0 += nk
        yk = np.asarray(y)
        e = -rk
        resid.append(e)
        off = float(theta[p + j]) if prob.n_off else 0.0  # output units (r = (model + off - y)/span)
        offs.append(off)
        offs_se.append(float(se[p + j]) if prob.n_off else 0.0)
        ym = yk + rk - off  # the model without the offset
        ymod.append(ym)
        nr = metrics.nrmse(yk, yk + rk)
        nrmse.append(nr)
        fitp.append(100.0 * (1.0 - nr))
        total_cost += float(np.sum(rk * rk))
        hm.append(_hyst(lg, yk - off))
        hmod.append(_hyst(lg, ym))
    sigma = float(math.sqrt(s2) * prob.spans[0])
    bic = float(n * math.log(max(total_cost, 1e-300) / n) + m * math.log(n))
    msg = code_message(code)
    if not converged:
        msg = "did not converge: " + msg + " (try --fit with fewer parameters, a better --valve start, or more logs)"
    # the honest end state (status.py)
    floor = noise_floor(prob)
    ratio = cost_scaled / floor if floor > 0 else float("inf")
    white = all(whiteness(e)[0] for e in resid)
    finite = np.isfinite(cost_scaled) and all(np.isfinite(f) for f in fitp)
    status, reason = classify(converged=converged, finite=finite, at_bound=[tr.bound_text(k, names, sig[k] < 0.5) for k in range(p) if at_bound[k]],
                              noise_ratio=ratio, white=white,
                              start_costs=list(start_costs) if start_costs is not None else [cost_scaled],
                              reproducible=repro, values={**{n: float(get_param(prob.valve, n)) for n in ("Fc", "Fs")
                                                             if n in param_names(prob.valve)}, **values})
    if status != "ok":
        advice.insert(0, f"the fit is {status}: {reason}; its standard errors are those of a {status} fit and "
                         "understate the real uncertainty")
    return FitResult(valve=vl, names=names, values=values, stderr=stderr, corr=corr, fit_pct=fitp, nrmse=nrmse,
                     residuals=resid, y_model=ymod, sigma=sigma, n_data=int(n), cost=total_cost,
                     converged=converged, message=msg, n_iter=int(s.it), identifiable=ident, advice=advice,
                     hysteresis_measured=hm, hysteresis_model=hmod, bic=bic, offsets=offs, offsets_stderr=offs_se,
                     stderr_iid={nm: float(se_iid[k]) for k, nm in enumerate(names)},
                     stderr_hac={nm: float(se_hac[k]) for k, nm in enumerate(names)}, rel_stderr=rel,
                     initial=dict(initial), n_starts=int(n_starts), time_s=_time.perf_counter() - t_start,
                     log_paths=[lg.path for lg in logs], stderr_conditional=se_cond, theta=theta, jacobian=J,
                     spans=[float(sp) for sp in prob.spans], status=status, status_reason=reason,
                     noise_ratio=float(ratio), white=bool(white),
                     reproducibility=None if repro is None else (float(repro[0]), float(repro[1]), float(repro[2])),
                     stderr_solver=None if repro is None else {nm: float(shift[k]) for k, nm in enumerate(names)},
                     se_widening={nm: float(widen[k]) for k, nm in enumerate(names)})



def _corr_lags(r, max_lags: int = 200):
    """Newey-West lags: where the residual autocorrelation first drops below 0.1 (times 2)."""
    r = np.asarray(r) - np.mean(r)
    n = r.shape[0]
    if n < 10:
        return 0
    f = np.fft.rfft(r, 2 * n)
    ac = np.fft.irfft(f * np.conj(f))[:n]
    ac = ac / max(ac[0], 1e-300)
    below = np.flatnonzero(ac[: max_lags + 1] < 0.1)
    lag = int(below[0]) if below.size else max_lags
    return min(2 * lag, max_lags, n - 1)


def _hyst(lg: Log, y):
    """Hysteresis (% of span) of an output over the log's command, the output
    low-passed at 20 Hz (the thesis's processing) and averaged over the dither period."""
    try:
        yy = np.asarray(y)
        if lg.fs > 80:
            yy = lowpass(yy, lg.fs, 20.0)
        u = lowpass(np.asarray(lg.u), lg.fs, 5.0) if lg.fs > 20 else np.asarray(lg.u)
        return float(metrics.hysteresis_pct(np.asarray(lg.t), u, yy, lg.dither_period))
    except Exception:
        return float("nan")

