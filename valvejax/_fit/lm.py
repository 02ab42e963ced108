"""The one Levenberg-Marquardt solver (Nielsen's damping update, Marquardt
scaling), written as one `lax.while_loop` under one `eqx.filter_jit`: each
iteration takes the residual and its forward-mode Jacobian (`jax.jacfwd`) in
one pass (or the secant one, `FitProblem.jac_rel_step`, when the forward-mode
one is broken: `jacobian_broken`); rejected steps cost a primal residual only
(in a vmapped batch a `lax.cond` runs both branches; `lm_solve(one_pass=True)`
evaluates the trial point in one pass instead, measured but not the default:
see its docstring).
The start is evaluated by the loop's first pass, through the accepted step's
branch, so that the compiled program holds two copies of the simulation (the
trial residual; the residual with its Jacobian), not three
(benchmarks/results/bench_lm_program.md). Its stop reasons are
`RESULTS` items (`LM_RESULTS`, `CONVERGED`). It was measured against
`optimistix.LevenbergMarquardt` and `GaussNewton` (benchmarks/lm_choice.py,
benchmarks/results/lm_choice.md)."""

from __future__ import annotations

import contextlib
import dataclasses
from collections.abc import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._exported import exported_jit
from .._jit_cache import dynamic
from .._results import CONVERGED, LM_RESULTS, message
from .least_squares import AbstractLeastSquares
from .problem import FitProblem, real_rows, windowed


class LMState(eqx.Module):
    theta: jnp.ndarray
    r: jnp.ndarray
    J: jnp.ndarray
    cost: jnp.ndarray
    lam: jnp.ndarray
    nu: jnp.ndarray
    it: jnp.ndarray
    code: jnp.ndarray  # 0 running, 1 ftol, 2 xtol, 3 gtol, 4 max_iter, 5 stuck, 6 bad start, 7 step < se_tol SE
    n_small: jnp.ndarray = 0  # accepted steps in a row that met the ftol or se_tol test
    ready: jnp.ndarray = True  # False before the first pass of the loop has evaluated the start


_PROGRESS = []  # the active progress sinks (`progress_to`); the innermost gets every LM iteration


def _tick(it, cost, first):
    # (not on the first pass, which evaluates the start; a batch's elements take it together)
    if _PROGRESS and not np.any(np.asarray(first)):
        _PROGRESS[-1](np.asarray(it), np.asarray(cost))


@contextlib.contextmanager
def progress_to(sink: Callable[[np.ndarray, np.ndarray], None]):
    """Within the block, `sink(iteration, cost)` is called after every LM
    iteration of every fit whose problem was made with `progress=True` (from
    inside the compiled loop, through `jax.debug.callback`; batched fits pass
    arrays), so that a long fit shows progress (the command line's bar).

    **Arguments:**

    - `sink`: called with the iteration number(s) and the cost(s) reached.
    """
    _PROGRESS.append(sink)
    try:
        yield
    finally:
        _PROGRESS.remove(sink)


CONVERGED_CODES = tuple([message(x) for x in LM_RESULTS].index(message(r)) for r in CONVERGED)
"""The LM loop's codes (indices into `LM_RESULTS`) that count as converged."""


def code_message(code: int) -> str:
    """The message of an LM loop code."""
    return message(LM_RESULTS[int(code)])
N_SMALL = 3
GN_REJECT_SE = 0.2  # see code 9
GN_REJECT_FLOOR_SE = 1.0  # see code 9


def lm_solve(prob: AbstractLeastSquares, theta0, max_iter: int, ftol: float, xtol: float, gtol: float,
             se_tol: float = 0.0, *, one_pass: bool = False) -> LMState:
    """Levenberg-Marquardt in one while_loop (Nielsen 1999 damping update)
    on any `AbstractLeastSquares` problem, from `theta0`. The limits
    (`max_iter`; `ftol`, `xtol`, `gtol`, `se_tol`, see the stop codes in
    `LMState`) and the problem's numeric Python scalars (the valve's fixed
    parameters, each log's span: `_jit_cache.dynamic`) enter the compiled loop as
    arrays, not as static values, so one compilation serves every problem of
    one structure: every limit (a refit, a fit's stage, another `max_iter`)
    and every valve of one preset and effects, whatever its values.

    `one_pass=True` (static): every iteration evaluates the residual and its
    Jacobian at the trial point in one pass, accepted or not, where the default
    evaluates the trial residual alone and the Jacobian only for an accepted
    step. The same iterates in exact arithmetic; for a vmapped batch, where
    both branches of a `lax.cond` with a batched predicate run for every
    element, it saves the separate primal simulation
    (benchmarks/bench_lm_one_pass.py). Not used by default: its rounding
    differs, and a batched fit can end at another minimum of equal cost
    (benchmarks/README.md, "The LM's trial point in a vmapped batch")."""
    return _lm_solve(dynamic(prob), theta0, jnp.asarray(max_iter, dtype=jnp.int64), *(
        jnp.asarray(x, dtype=jnp.float64) for x in (ftol, xtol, gtol, se_tol)), bool(one_pass))  # (positional: `exported_jit` stores calls without keywords)


@exported_jit
def _lm_solve(prob, theta0, max_iter, ftol, xtol, gtol, se_tol, one_pass: bool = False):
    # One site of each evaluation in the program (XLA compiles every copy of the simulation): the first
    # pass of the loop (`ready` False) evaluates the residual and Jacobian at theta0 through the same
    # `lax.cond` branch that later passes use for an accepted step, and skips the trial residual.
    r_shape, J_shape = jax.eval_shape(prob.residual_and_jacobian, theta0)
    zero = jnp.zeros((), dtype=jnp.float64)
    s0 = LMState(theta0, jnp.zeros(r_shape.shape, r_shape.dtype), jnp.zeros(J_shape.shape, J_shape.dtype), zero,
                 jnp.full_like(zero, 1e-3), jnp.asarray(2.0), jnp.asarray(0), jnp.asarray(0), jnp.asarray(0),
                 jnp.asarray(False))
    floor = prob.noise_floor()
    # the degrees of freedom of the stop rules (traced for a padded problem)
    dof = prob.n_data(s0.r) - theta0.shape[0]
    dof = max(dof, 1) if isinstance(dof, int) else jnp.maximum(dof, 1)

    def cond(s):
        return s.code == 0

    def body(s):
        first = ~s.ready
        g = s.J.T @ s.r
        H = s.J.T @ s.J
        D = jnp.maximum(jnp.diag(H), 1e-12 * jnp.max(jnp.diag(H)) + 1e-300)
        A = H + s.lam * jnp.diag(D)
        delta = jnp.where(first, 0.0, -jnp.linalg.solve(jnp.where(first, jnp.eye(A.shape[0]), A), g))
        th_t = s.theta + delta
        pred = -(2.0 * g @ delta + delta @ H @ delta)
        if one_pass:  # (static) the residual with its Jacobian at every trial point (on the first pass, theta0)
            r_t, J_t = prob.residual_and_jacobian(th_t)
            c_t = c_j = jnp.sum(r_t * r_t)
            rho = (s.cost - c_t) / jnp.maximum(pred, 1e-300)
            acc0 = first | (jnp.isfinite(c_t) & (rho > 1e-4))
        else:  # primal only (the Jacobian only for accepted steps); none on the first pass
            r_t = jax.lax.cond(first, lambda: s.r, lambda: prob.residual(th_t))
            c_t = jnp.sum(r_t * r_t)
            rho = (s.cost - c_t) / jnp.maximum(pred, 1e-300)
            acc0 = first | (jnp.isfinite(c_t) & (rho > 1e-4))
            r_t, J_t = jax.lax.cond(acc0, lambda: prob.residual_and_jacobian(th_t), lambda: (s.r, s.J))
            c_j = jnp.sum(r_t * r_t)
        # the first pass: the starting state (code 6 when the start is not finite)
        # the damping multiplies diag(H) (Marquardt scaling), so lam is dimensionless: 1e-3 (it was
        # 1e-3 max diag(H), ~800 on a 15 s log: the first ~8 iterations were near-zero steps)
        ok0 = jnp.isfinite(c_j) & jnp.all(jnp.isfinite(J_t))
        start = LMState(theta0, r_t, J_t, c_j, s.lam, s.nu, s.it, jnp.where(ok0, 0, 6), s.n_small, jnp.asarray(True))
        acc = acc0 & jnp.all(jnp.isfinite(J_t)) & jnp.all(jnp.isfinite(r_t))
        lam_acc = s.lam * jnp.maximum(1.0 / 3.0, 1.0 - (2.0 * rho - 1.0) ** 3)
        lam = jnp.where(acc, lam_acc, s.lam * s.nu)
        nu = jnp.where(acc, 2.0, 2.0 * s.nu)
        theta = jnp.where(acc, th_t, s.theta)
        r = jnp.where(acc, r_t, s.r)
        J = jnp.where(acc, J_t, s.J)
        cost = jnp.where(acc, c_t, s.cost)
        it = s.it + 1
        small_f = acc & ((s.cost - c_t) <= ftol * s.cost)
        small_x = acc & (jnp.linalg.norm(delta) <= xtol * (jnp.linalg.norm(s.theta) + xtol))
        g_new = J.T @ r
        small_g = jnp.max(jnp.abs(g_new)) <= gtol * jnp.maximum(cost, 1e-300)
        # a step shorter than se_tol standard errors (in the Gauss-Newton metric, noise from the cost)
        # (and a relative cost reduction below 1e-4: early on the cost overstates the noise)
        # ... or, whatever the cost does, a step below se_tol standard errors with the noise at most the
        # data's noise floor (far from the fit the cost overstates it): on a stick-slip log such steps
        # keep lowering the cost by % (slips flip) without moving the estimate
        step2 = delta @ H @ delta
        small_se = acc & (((step2 <= se_tol ** 2 * s.cost / dof) & ((s.cost - c_t) <= 1e-4 * s.cost))
                          | (step2 <= se_tol ** 2 * jnp.minimum(s.cost, floor) / dof))
        # ftol and se_tol count only after N_SMALL such steps in a row: on a stick-slip cost surface a
        # single tiny step is often a kink (measured: stopping there left Fc 6 % off, 6 SE)
        n_small = jnp.where(acc, jnp.where(small_f | small_se, s.n_small + 1, 0), s.n_small)
        many = n_small >= N_SMALL
        code = jnp.where(small_f & many, 1, jnp.where(small_x, 2, jnp.where(small_g, 3,
                                                                            jnp.where(small_se & many, 7, 0))))
        # six rejections in a row: converged (1) if the model predicts < ftol relative gain, else stuck (5)
        flat = pred <= 1e-3 * s.cost  # the quadratic model promises < 0.1 %: rough at this scale, done
        # ... or converged (8) if the undamped Gauss-Newton step is below 0.5 standard errors
        gn2 = g @ jnp.linalg.solve(H + 1e-12 * jnp.diag(D), g)  # (undamped Gauss-Newton step)^2 in the H metric
        gn_small = gn2 <= 0.25 * s.cost / dof
        code = jnp.where((code == 0) & (nu > 100.0), jnp.where(flat, 1, jnp.where(gn_small, 8, 5)), code)
        # a rejected step where even the undamped Gauss-Newton step is below GN_REJECT_SE standard errors:
        # the cost is rough at that scale and the estimate cannot move by more, so stop (measured on a 6 s
        # log: after 2 iterations the fit sat at the noise floor with a Gauss-Newton step of 0.14 SE, and 14
        # more iterations, 9 of them rejected, moved it by < 0.02 SE)
        # ... or below GN_REJECT_FLOOR_SE (1) standard errors with the noise at most the data's noise floor (as
        # for se_tol, far from the fit the cost overstates the noise): what the quadratic model still promises
        # is then below one noise variance (a chi-square change below 1: the point lies within one standard
        # error of the model's minimum), and the rejection shows that the cost is rough at that scale
        # (benchmarks/README.md: the LM's trace on a 30 s log)
        gn_tiny = ((gn2 <= GN_REJECT_SE ** 2 * s.cost / dof)
                   | (gn2 <= GN_REJECT_FLOOR_SE ** 2 * jnp.minimum(s.cost, floor) / dof))
        code = jnp.where((code == 0) & ~acc & gn_tiny, 9, code)
        code = jnp.where((code == 0) & (it >= max_iter), 4, code)
        if prob.progress:  # static: only such problems carry the host callback
            jax.debug.callback(_tick, it, cost, first)
        step = LMState(theta, r, J, cost, lam, nu, it, code, n_small, jnp.asarray(True))
        return jax.tree.map(lambda a, b: jnp.where(first, a, b), start, step)

    return jax.lax.while_loop(cond, body, s0)




JAC_REL_STEP = 0.03
"""The secant Jacobian's step (a fraction of each parameter, `residual_and_jacobian`) of the fallback."""

JAC_BROKEN_SE = 1e-6
"""A forward-mode Jacobian is broken when it gives a parameter a Gauss-Newton standard error below
this in the fit coordinates (a relative error of a few ppm, which no log supports)."""


def jacobian_broken(prob: AbstractLeastSquares, st: LMState) -> bool:
    """Whether the state's Jacobian is useless for the search: not finite, or
    so large (forward-mode tangents grown through many slips) that it
    gives some parameter a standard error below JAC_BROKEN_SE in the fit
    coordinates. Then the LM cannot move (its steps shrink to nothing) and
    a covariance from it is meaningless."""
    J, r = np.asarray(st.J), np.asarray(st.r)
    p = len(prob.names)
    if not (np.all(np.isfinite(J)) and np.all(np.isfinite(r))):
        return True
    m = J.shape[1]
    n = int(np.asarray(prob.n_data(r)))
    s2 = float(r @ r) / max(n - m, 1)
    with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
        H = J.T @ J
        d = np.sqrt(np.maximum(np.diag(H), 1e-300))
        if not np.all(np.isfinite(d)):
            return True
        w, V = np.linalg.eigh(H / np.outer(d, d))
        w = np.maximum(w, 1e-13 * max(float(w.max()), 1e-300))
        var = np.diag((V / w) @ V.T) / d ** 2 * s2
    return bool(np.min(np.sqrt(np.maximum(var[:p], 0.0))) < JAC_BROKEN_SE)


def unpadded_state(prob: FitProblem, st: LMState) -> LMState:
    """A state solved on a padded problem (`problem.pad_problem`) with its
    residual and Jacobian reduced to the logs' own rows (`real_rows`): the
    state of the unpadded problem (the cost is the same)."""
    if not prob.weights:
        return st
    rows = real_rows(prob)  # (NumPy: no compiled program per length)
    return eqx.tree_at(lambda x: (x.r, x.J), st, (jnp.asarray(np.asarray(st.r)[rows]),
                                                  jnp.asarray(np.asarray(st.J)[rows])))


def secant_problem(prob: FitProblem) -> FitProblem:
    """`prob` with the secant Jacobian (steps of JAC_REL_STEP of each parameter)."""
    return dataclasses.replace(prob, jac_rel_step=JAC_REL_STEP)


def lm_continued(prob: FitProblem, theta0, smoothing_s=(), *, max_iter: int, ftol: float, xtol: float,
                 gtol: float, se_tol: float = 0.0) -> LMState:
    """`lm_solve` first on model and data averaged over each window of
    `smoothing_s` (s, widest first; the continuation), each run from the
    last, then on the raw outputs. Returns the last run's state with `it` the
    iterations of all runs. When the forward-mode Jacobian is broken at the
    end (`jacobian_broken`), the runs are redone from the last finite point
    with the secant Jacobian (`secant_problem`), and their state is returned."""
    st = _continued(prob, theta0, smoothing_s, max_iter=max_iter, ftol=ftol, xtol=xtol, gtol=gtol, se_tol=se_tol)
    if prob.jac_rel_step == 0 and jacobian_broken(prob, st):
        th = st.theta if np.all(np.isfinite(np.asarray(st.theta))) and np.isfinite(float(st.cost)) else theta0
        st2 = _continued(secant_problem(prob), th, smoothing_s, max_iter=max_iter, ftol=ftol, xtol=xtol, gtol=gtol,
                         se_tol=se_tol)
        st = eqx.tree_at(lambda x: x.it, st2, jnp.asarray(int(st.it) + int(st2.it)))
    return st


def _continued(prob, theta0, smoothing_s, *, max_iter, ftol, xtol, gtol, se_tol):
    theta, n_it, st = jnp.asarray(theta0), 0, None
    ws = tuple(float(w) for w in smoothing_s if w > 0)
    for w in ws + (0.0,):
        pw = windowed(prob, w, smoothed=bool(ws))  # (one program for the windows and the raw run)
        st = lm_solve(pw, theta, int(max_iter), float(ftol), float(xtol), float(gtol), float(se_tol))
        n_it += int(st.it)
        if np.isfinite(float(st.cost)):
            theta = st.theta
    return eqx.tree_at(lambda x: x.it, st, jnp.asarray(n_it))
