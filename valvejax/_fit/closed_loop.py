"""Output-error identification of an `Axis` from closed-loop records
(contract.md, "Closed-loop records").

The model is simulated in closed loop from each record's `q_ref`
(`simulate_closed_loop`, started at the record's first position and first
sample step's velocity), and both the position `q` and the control voltage
`u` are outputs. The weighting: each signal's residual is divided by the
signal's norm, so that the cost is the sum of the squared relative errors of
the benchmark (100 ||y - yhat|| / ||y|| per signal, `relerr_pct`):

    r = [(q_model - q) / ||q||, (u_model - u) / ||u||]

The tight position loop makes q's relative error tiny (1e-4) against u's
(1e-2), so in effect the fit minimises the force error, which is what the
benchmark judges. The problem is an `AbstractLeastSquares` solved by the
one LM (`lm.lm_solve`), with the same bounds transform, covariance and
status rules as the valve's fits.
"""

import dataclasses
import time
from collections.abc import Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import scipy.special

from .. import _metrics as metrics
from .._custom_types import Float
from .._data.filters import second_difference_std
from .._data.log import ClosedLoopLog
from .._jit_cache import dynamic
from .._model.axis import Axis
from .._model.friction import Coulomb
from .._model.params import AXIS_CORE, EMPS_EPS_V, get_param, param_names, set_params
from .._results import ValvejaxError
from .._solve.closed_loop import ClosedLoopSolution, simulate_closed_loop, start_velocity
from .least_squares import AbstractLeastSquares
from .lm import CONVERGED_CODES, JAC_REL_STEP, code_message, jacobian_broken, lm_solve
from .fit import AT_BOUND_SHARE
from .problem import Transform, make_transform
from .status import DETERMINED_REL_SE, classify, whiteness
from .uncertainty import hac_covariance

STAGE_ONE = ("M", "Fv", "gtau", "offset", "Fc")
"""Fitted first on a Coulomb law of the same Fc (a friction with states, LuGre, is replaced by it): the levels
that a rough start is far from; then the friction's dynamics start from the best point of `DYNAMICS_GRID` and
everything is fitted (from the rough start the whole LuGre fit stalled at 11-20 % force error on the EMPS
record, against 4.4 % for Coulomb + viscous)."""
DYNAMICS_GRID = {"Fs": (1.05, 1.3, 1.8), "vs": (1e-3, 1e-2), "sigma0": (1e5, 1e6, 1e7), "sigma1": (1e2, 1e3, 1e4)}
"""After the first stage, the friction's dynamics start at the best point of this grid (the closed loop's
cost at each, vmapped): Fs as a multiple of the Fc found (1/1), vs (m/s), sigma0 (N/m), sigma1 (N s/m)."""

STUCK_CODES = (5, 6)
"""LM codes (`LM_RESULTS`: no acceptable step; the model failed at the start) after which the fit is redone
with the secant Jacobian."""

SIGNALS = ("q", "u")
"""The outputs of a closed-loop record, in the residual's order."""


def default_names(axis: Axis) -> tuple[str, ...]:
    """What `identify` fits on a closed-loop record by default: M, Fv, offset
    and the friction's parameters but its viscous term (`Fv` is it)."""
    fr = [n for n in param_names(axis) if n not in AXIS_CORE and n != "sigma2"]
    return ("M", "Fv", "offset", *fr)


class ClosedLoopProblem(AbstractLeastSquares):
    """The residual of closed-loop records (module docstring) in fit
    coordinates (`Transform` of the named parameters' `BOUNDS`)."""

    axis: Axis
    ts: tuple
    q_refs: tuple
    pulses: tuple
    qs: tuple
    us: tuple
    starts: tuple  # (q0, v0) per record
    scales: tuple  # (||q||, ||u||) per record
    sigmas: tuple  # (noise std of q, of u) per record
    transform: Transform
    names: tuple = eqx.field(static=True)
    progress: bool = eqx.field(static=True, default=False)
    jac_rel_step: float = eqx.field(static=True, default=0.0)  # 0: forward mode; > 0: the secant Jacobian

    def solutions(self, values: dict) -> list[ClosedLoopSolution]:
        ax = set_params(self.axis, values)
        return [simulate_closed_loop(ax, t, qr, pu, q0=s[0], v0=s[1])
                for t, qr, pu, s in zip(self.ts, self.q_refs, self.pulses, self.starts)]

    def _model(self, theta):
        p = self.transform.to_phys(theta)
        sols = self.solutions({n: p[k] for k, n in enumerate(self.names)})
        bad = jnp.asarray(False)
        parts = []
        for sol, sc in zip(sols, self.scales):
            bad = bad | (sol.status != 0)
            parts += [sol.q / sc[0], sol.u / sc[1]]
        return jnp.concatenate(parts), bad

    def _data(self):
        return jnp.concatenate([x for q, u, sc in zip(self.qs, self.us, self.scales) for x in (q / sc[0], u / sc[1])])

    def residual(self, theta):
        m, bad = self._model(theta)
        return jnp.where(bad, jnp.nan, m - self._data())

    def residual_and_jacobian(self, theta):
        if self.jac_rel_step > 0:  # central differences over +-jac_rel_step of each parameter (lm.JAC_REL_STEP)
            p = theta.shape[0]
            h = self.transform.rel_step(theta, self.jac_rel_step)
            E = jnp.diag(h)
            Ms = jax.vmap(lambda th: self._model(th)[0])(jnp.concatenate([theta + E, theta - E]))
            J = ((Ms[:p] - Ms[p:]) / (2.0 * h[:, None])).T
            m, bad = self._model(theta)
        else:
            J, (m, bad) = jax.jacfwd(lambda th: (lambda mb: (mb[0], mb))(self._model(th)), has_aux=True)(theta)
        return jnp.where(bad, jnp.nan, m - self._data()), J

    def noise_floor(self):
        tot = 0.0
        for q, sc, sg in zip(self.qs, self.scales, self.sigmas):
            n = q.shape[0]
            tot = tot + n * ((sg[0] / sc[0]) ** 2 + (sg[1] / sc[1]) ** 2)
        return jnp.asarray(tot)


def _best_dynamics(axis, recs, dyn):
    """`axis` with the parameters `dyn` (of `DYNAMICS_GRID`) at the grid point of lowest cost."""
    grid = np.array(np.meshgrid(*[DYNAMICS_GRID[n] for n in dyn], indexing="ij")).reshape(len(dyn), -1).T
    fc = float(get_param(axis, "Fc"))
    vals = np.where(np.array(dyn) == "Fs", grid * fc, grid)
    prob = make_closed_loop_problem(axis, recs, tuple(dyn))
    ths = jnp.asarray(prob.transform.to_theta(vals))
    costs = np.asarray(_grid_costs(prob, ths))
    costs = np.where(np.isfinite(costs), costs, np.inf)
    if not np.any(np.isfinite(costs)):
        return axis
    best = vals[int(np.argmin(costs))]
    return set_params(axis, {n: float(best[k]) for k, n in enumerate(dyn)})


@eqx.filter_jit
def _grid_costs(prob, thetas):
    return jax.lax.map(lambda th: jnp.sum(prob.residual(th) ** 2), thetas)


def make_closed_loop_problem(axis: Axis, records, names) -> ClosedLoopProblem:
    """The problem of fitting `names` of `axis` to `records` (`ClosedLoopLog`s)."""
    records = [records] if isinstance(records, ClosedLoopLog) else list(records)
    known = param_names(axis)
    bad = [n for n in names if n not in known]
    if bad:
        raise ValueError(f"cannot fit unknown parameter(s) {bad}; this axis has {known}")
    for r in records:
        if abs(r.dt - axis.controller.dt) > 0.01 * axis.controller.dt:
            raise ValvejaxError(f"{r.path}: column 't': the record is sampled every {r.dt:g} s but the controller "
                                f"runs every dt = {axis.controller.dt:g} s (valve file 'controller'); they must agree")
        if not (np.linalg.norm(r.u) > 0 and np.linalg.norm(r.q) > 0):
            raise ValvejaxError(f"{r.path}: column 'q' or 'u' is all zero: nothing to identify")
    tr, _ = make_transform(axis, names)  # (Fc as Fs / ratio when both are fitted)
    return dynamic(ClosedLoopProblem(  # (numeric scalars as arrays: one compilation per structure)
        axis=axis, ts=tuple(jnp.asarray(r.t) for r in records), q_refs=tuple(jnp.asarray(r.q_ref) for r in records),
        pulses=tuple(jnp.zeros(r.n) if r.pulse is None else jnp.asarray(r.pulse) for r in records),
        qs=tuple(jnp.asarray(r.q) for r in records), us=tuple(jnp.asarray(r.u) for r in records),
        starts=tuple((float(r.q[0]), start_velocity(r.t, r.q)) for r in records),
        scales=tuple((float(np.linalg.norm(r.q)), float(np.linalg.norm(r.u))) for r in records),
        sigmas=tuple((second_difference_std(r.q), second_difference_std(r.u)) for r in records),
        transform=tr, names=tuple(names)))


def closed_loop_outputs(axis: Axis, record: ClosedLoopLog) -> ClosedLoopSolution:
    """`axis` simulated in closed loop from `record`'s reference (and pulse).

    **Arguments:**

    - `axis`: the `Axis`.
    - `record`: the `ClosedLoopLog`; the run starts at its first position and first step's velocity.

    **Returns:** the `ClosedLoopSolution` at the record's sample times (jitted; cached per structure).
    """
    pulse = np.zeros(record.n) if record.pulse is None else record.pulse
    return _simulate(dynamic(axis), jnp.asarray(record.t), jnp.asarray(record.q_ref), jnp.asarray(pulse),
                     jnp.asarray(float(record.q[0])), jnp.asarray(start_velocity(record.t, record.q)))


@eqx.filter_jit
def _simulate(axis, t, q_ref, pulse, q0, v0):
    return simulate_closed_loop(axis, t, q_ref, pulse, q0=q0, v0=v0)


def closed_loop_errors(axis: Axis, record: ClosedLoopLog) -> dict:
    """The benchmark's errors of `axis` on `record`.

    **Arguments:**

    - `axis`: the `Axis`.
    - `record`: the `ClosedLoopLog` (simulated by `closed_loop_outputs`).

    **Returns:** a dict of `relerr_pct` and `fit_pct` ({"q": .., "u": ..}, %: 100 ||y - yhat|| / ||y|| and
    100 (1 - NRMSE)), `q_model` (m) and `u_model` (V) (NumPy), and `ok` (the simulation succeeded).
    """
    sol = closed_loop_outputs(axis, record)
    q, u = np.asarray(sol.q), np.asarray(sol.u)
    return {"relerr_pct": {"q": metrics.relerr_pct(record.q, q), "u": metrics.relerr_pct(record.u, u)},
            "fit_pct": {"q": metrics.fit_pct(record.q, q), "u": metrics.fit_pct(record.u, u)},
            "q_model": q, "u_model": u, "ok": bool(int(sol.status) == 0)}


class ClosedLoopFit(eqx.Module):
    """The result of `fit_closed_loop` (SI units; per-record lists in the records' order).

    **Arguments:**

    - `axis`: the fitted `Axis`; `names`, `values`, `stderr`, `rel_stderr`: the fitted parameters.
    - `relerr_pct`, `fit_pct`: per record, {"q": .., "u": ..} (%).
    - `cost`, `noise_ratio`: the final cost and its ratio to the noise floor.
    - `white`: whether the u residual of every record is white.
    - `converged`, `message`, `n_iter`: the LM's stop.
    - `identifiable`: name -> relative standard error at most 5 %.
    - `status`, `status_reason`: "ok", "suspect" or "failed" and why (`status.classify`).
    - `initial`: the start values; `time_s`: wall time (s); `record_paths`: the records.
    - `cov`: the HAC covariance of the values; `at_bound`: the names at a bound; `residuals`: per record,
      measured minus model `q` and `u`.
    """

    axis: Axis
    names: tuple[str, ...]
    values: dict[str, float]
    stderr: dict[str, float]
    rel_stderr: dict[str, float]
    relerr_pct: list[dict]
    fit_pct: list[dict]
    cost: float
    noise_ratio: float
    white: bool
    converged: bool
    message: str
    n_iter: int
    identifiable: dict[str, bool]
    status: str
    status_reason: str
    initial: dict[str, float]
    time_s: float
    record_paths: list[str]
    cov: Float[np.ndarray, "p p"] | None = None  # HAC covariance of the fitted values (order of `names`)
    at_bound: tuple[str, ...] = ()  # fitted parameters that ended at a bound of their range
    residuals: list | None = None  # per record {"q": measured - model, "u": ...}

    def summary(self) -> str:
        """A few lines for humans."""
        lines = [f"{self.status}: {self.status_reason}",
                 f"{'converged' if self.converged else 'NOT converged'}: {self.message} ({self.n_iter} iterations, "
                 f"{self.time_s:.1f} s)"]
        for n in self.names:
            flag = "" if self.identifiable[n] else "  (not determined by this record)"
            flag += "" if self.status == "ok" else f"  [standard error of a {self.status} fit]"
            lines.append(f"  {n:>8s} = {self.values[n]:.6g} +- {self.stderr[n]:.2g}{flag}")
        for p, e in zip(self.record_paths, self.relerr_pct):
            lines.append(f"  {p}: relative error q {e['q']:.4g} %, u {e['u']:.4g} %")
        return "\n".join(lines)

    def to_dict(self) -> dict:
        """Standard errors and fit statistics (json-able), for the valve file."""
        return {"fitted": list(self.names), "stderr": dict(self.stderr), "rel_stderr": dict(self.rel_stderr),
                "identifiable": dict(self.identifiable), "relerr_pct": list(self.relerr_pct),
                "fit_pct": list(self.fit_pct), "cost": self.cost, "noise_ratio": self.noise_ratio,
                "white_residual": self.white, "converged": self.converged, "message": self.message,
                "n_iter": self.n_iter, "status": self.status, "status_reason": self.status_reason,
                "stderr_valid": self.status == "ok", "initial": dict(self.initial), "logs": list(self.record_paths),
                "time_s": self.time_s, "weighting": "residual of q and u each divided by the signal's norm"}


def fit_closed_loop(axis: Axis, records: ClosedLoopLog | list[ClosedLoopLog], names: Sequence[str] | None = None, *, max_iter: int = 60,
                    ftol: float = 1e-8, xtol: float = 1e-10, gtol: float = 1e-12, staged: bool = True) -> ClosedLoopFit:
    """Fit parameters of `axis` to closed-loop records by output error
    (module docstring), from the values in `axis`.

    **Arguments:**

    - `axis`: the `Axis` to start from (e.g. `emps()`, or a valve file's).
    - `records`: one `ClosedLoopLog` or several of the same axis (fitted jointly).
    - `names`: the flat names to fit; default `default_names(axis)` (M, Fv, offset, the friction).
    - `max_iter`, `ftol`, `xtol`, `gtol`: the LM's limits (`lm.lm_solve`).
    - `staged`: from a rough start, fit the levels (`STAGE_ONE`) first on a Coulomb law and start the
      friction's dynamics from the best point of `DYNAMICS_GRID`; False starts every name from `axis`
      (a start that is already a fit, e.g. the diagnosis's refits).

    **Returns:** a `ClosedLoopFit`.
    """
    t0 = time.perf_counter()
    names = default_names(axis) if names is None else tuple(names)
    recs = [records] if isinstance(records, ClosedLoopLog) else list(records)
    initial = {n: float(get_param(axis, n)) for n in names}
    n_it = 0
    first = tuple(n for n in names if n in STAGE_ONE)
    dyn = [n for n in names if n in DYNAMICS_GRID]
    if staged and len(first) < len(names) and first:  # the levels first (on a Coulomb law), the friction's dynamics then
        coul = eqx.tree_at(lambda a: a.friction, axis, Coulomb(Fc=axis.friction.Fc, eps_v=EMPS_EPS_V)) \
            if hasattr(axis.friction, "Fc") and axis.friction.n_states else axis
        p1 = make_closed_loop_problem(coul, recs, first)
        s1 = lm_solve(p1, jnp.asarray(p1.transform.to_theta(np.array([initial[n] for n in first]))), int(max_iter),
                      float(ftol), float(xtol), float(gtol), 0.0)
        n_it += int(s1.it)
        if np.isfinite(float(s1.cost)):
            v1 = np.asarray(p1.transform.to_phys(np.asarray(s1.theta)))
            axis = set_params(axis, {n: float(v1[k]) for k, n in enumerate(first)})
        if dyn:
            axis = _best_dynamics(axis, recs, dyn)
    prob = make_closed_loop_problem(axis, recs, names)
    th0 = jnp.asarray(prob.transform.to_theta(np.array([float(get_param(axis, n)) for n in names])))
    st = lm_solve(prob, th0, int(max_iter), float(ftol), float(xtol), float(gtol), 0.0)
    n_it += int(st.it)
    if int(st.code) in STUCK_CODES or jacobian_broken(prob, st):
        # the forward-mode Jacobian misleads here (a stiff friction law through sticking): the secant one
        prob_s = dataclasses.replace(prob, jac_rel_step=JAC_REL_STEP)
        th1 = st.theta if np.isfinite(float(st.cost)) else th0
        st2 = lm_solve(prob_s, th1, int(max_iter), float(ftol), float(xtol), float(gtol), 0.0)
        n_it += int(st2.it)
        if np.isfinite(float(st2.cost)) and float(st2.cost) <= float(st.cost):
            st, prob = st2, prob_s
    theta = np.asarray(st.theta)
    p = np.asarray(prob.transform.to_phys(theta))
    values = {n: float(p[k]) for k, n in enumerate(names)}
    fitted = set_params(axis, values)
    r, J = (np.asarray(x) for x in (st.r, st.J))
    cost = float(np.sum(r * r))
    finite = bool(np.isfinite(cost) and np.all(np.isfinite(J)))
    # the covariance in physical units: d r / d p = J (d theta / d p); HAC for the autocorrelated residual
    stderr = {n: float("nan") for n in names}
    cov = np.full((len(names), len(names)), np.nan)
    if finite:
        D = np.asarray(prob.transform.dphys_dtheta(theta))
        Jp = J / D[None, :] if D.ndim == 1 else J @ np.linalg.inv(D)
        segs = np.cumsum([0] + [rc.n for rc in recs for _ in SIGNALS])  # q and u of each record: own series
        cov = hac_covariance(Jp, r, segments=[(int(a), int(b)) for a, b in zip(segs[:-1], segs[1:])])
        stderr = {n: float(np.sqrt(max(cov[k, k], 0.0))) for k, n in enumerate(names)}
    rel = {n: (stderr[n] / abs(values[n]) if values[n] != 0 else float("inf")) for n in names}
    errs = [closed_loop_errors(fitted, rc) for rc in recs]
    white = all(whiteness(rc.u - e["u_model"])[0] for rc, e in zip(recs, errs))
    floor = float(prob.noise_floor())
    ratio = cost / floor if floor > 0 else float("inf")
    sig = scipy.special.expit(theta)
    kind = np.asarray(prob.transform.kind)
    share = np.where((kind == 0) | (kind == 3), AT_BOUND_SHARE, 1e-6)
    at_bound = [n for k, n in enumerate(names) if sig[k] < share[k] or sig[k] > 1 - share[k]]
    status, reason = classify(converged=int(st.code) in CONVERGED_CODES, finite=finite, at_bound=at_bound,
                              noise_ratio=ratio, white=white, start_costs=[cost], reproducible=None)
    return ClosedLoopFit(
        axis=fitted, names=names, values=values, stderr=stderr, rel_stderr=rel,
        relerr_pct=[e["relerr_pct"] for e in errs], fit_pct=[e["fit_pct"] for e in errs], cost=cost,
        noise_ratio=ratio, white=white, converged=int(st.code) in CONVERGED_CODES, message=code_message(int(st.code)),
        n_iter=n_it, identifiable={n: bool(rel[n] <= DETERMINED_REL_SE) for n in names}, status=status,
        status_reason=reason, initial=initial, time_s=time.perf_counter() - t0, record_paths=[rc.path for rc in recs],
        cov=cov, at_bound=tuple(at_bound), residuals=[{"q": rc.q - e["q_model"], "u": rc.u - e["u_model"]} for rc, e in zip(recs, errs)])

