"""Batched identification: one Levenberg-Marquardt fit per log, many logs at once.

`fit_many(valve, logs, params)` gives the same result per log as
`fit(valve, log, params)` called log by log, but the logs whose
least-squares problems have the same structure (equal padded length and
sampling, same drive kind and solver, same fitted names) are solved together:
each log is padded to its `bucket_length` (less than 1/8 more samples, held
drive and output, zero weight: `problem.pad_problem`), so that logs of
similar lengths share one structure, one batch and one set of compiled
programs (the scans, the probe and the finish's simulations run on the
padded problems too, with the same costs and results on the log's own
samples); their problems are stacked along a batch axis and the whole LM solve
(`lm_solve`: residual, forward-mode Jacobian, damping loop) is
`jax.vmap`ped inside one `eqx.filter_jit`. On a CPU this amortises the
per-step overhead of the fixed-step solver's loop over the batch
(benchmarks/results/bench_identify.md); the batched solve compiles once per
structure and batch size. The batch runs until its slowest element stops (finished
elements idle along), so batches are best of similar logs. Simulations run
with `throw=False`; each element keeps its own LM status code, so one
failing log does not stop the others: it comes back as not converged (or,
if its problem cannot even be built, as the exception, in its slot of the
returned list). There is one CPU device here: the batch is not sharded
across devices.

Starts and multi-start follow `fit`: each log's start is its loop-geometry
guess refined by `scan_starts` (per log, one vmapped batch of
simulations per line scan); the global phase (`search`, default
`DEFAULT_RANGE`: `starts.global_starts_many`, its vs x sigma0 grid batched
across logs of equal structure) adds its starts, batched with the first;
`multistart=k` batches the k extra starts with the first; for the logs
without the global phase's starts, `multistart=None` runs the second
opinion and retries, round by round, only the logs that are not good
(`is_good`: not converged, fit below `min_fit_pct`, or
cost above the noise-floor limit), with the scan's other minima and then
`fit`'s seeded points, and keeps the best start, exactly as `fit` does.
Each log is finished (probe, covariance, status) as soon as it needs no more
starts, and `on_result` hears of it then, while the batch's other logs go on.
"""

from __future__ import annotations

import time as _time
from collections.abc import Callable, Sequence
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._exported import exported_jit
from .._jit_cache import release_if_needed
from .._data.log import Log
from .._data.preprocess import AutoCutoff, Cutoff, as_cutoff
from .._model.params import LUGRE, get_param, set_params
from .._model.valve import Valve
from .._solve.methods import FixedStep
from .fit import FitResult, finish, fit_stages, is_good, probe_and_restart, state_cost
from .lm import jacobian_broken, lm_continued, lm_solve, secant_problem, unpadded_state
from .problem import (make_problem, make_transform, pad_problem, residual, restate, stack_problems, structure_key,
                      windowed, with_bounds)
from .starts import (DEFAULT_RANGE, N_RESTARTS, GlobalRange, global_starts_many, initial_guess,
                     multistart_points, scan_starts, second_opinion)

N_FALLBACK_STARTS = N_RESTARTS  # fit's seeded retries when the first start is not good


@exported_jit
def _lm_batch(batched, shared, theta0s, max_iter: int, ftol: float, xtol: float, gtol: float, se_tol: float):
    """`lm_solve` vmapped over the leading axis of `batched` and `theta0s`."""

    def one(b, th):
        return lm_solve(eqx.combine(b, shared), th, max_iter, ftol, xtol, gtol, se_tol)

    return jax.vmap(one)(batched, theta0s)


@exported_jit
def _start_ok_batch(batched, shared, theta0s):
    """Whether each element's residual at its start is finite (primal only)."""

    def one(b, th):
        return jnp.all(jnp.isfinite(residual(eqx.combine(b, shared), th)))

    return jax.vmap(one)(batched, theta0s)


def _index(tree, k):
    return jax.tree.map(lambda x: x[k], tree)


def _run_chunk(probs, th0, max_iter, ftol, xtol, gtol, smoothing_s, se_tol=0.0):
    """`fit`'s `solve` (continuation stages, then the raw outputs) for a list
    of problems of one structure and finite starts `th0` (internal
    coordinates); a single problem is solved unbatched, as by `fit`."""
    lm = (jnp.asarray(int(max_iter)), *(jnp.asarray(float(x)) for x in (ftol, xtol, gtol, se_tol)))  # arrays: one
    # compilation serves every limit (`lm.lm_solve`)
    th = [jnp.asarray(t) for t in th0]
    n_it = np.zeros(len(probs), int)
    sts = [None] * len(probs)
    ws = tuple(float(w) for w in smoothing_s)
    for w in ws + (0.0,):
        pw = [windowed(p, w, smoothed=any(x > 0 for x in ws)) for p in probs]  # (one program for all runs)
        if len(pw) == 1:
            out = [lm_solve(pw[0], th[0], *lm)]
        else:
            batched, shared = stack_problems(pw)
            ok = np.asarray(_start_ok_batch(batched, shared, jnp.stack(th)))
            out = [None] * len(pw)
            # an element whose model fails at its start would make every LM iteration of the batch
            # run its failing simulation: it is solved alone (it stops at once, code 6) and its
            # slot in the batch is filled with a copy of a good element (same batch size, no recompile)
            for k in np.flatnonzero(~ok):
                out[k] = lm_solve(pw[k], th[k], *lm)
            if ok.any():
                use = [k if ok[k] else int(np.flatnonzero(ok)[0]) for k in range(len(pw))]
                if not ok.all():
                    batched, shared = stack_problems([pw[k] for k in use])
                st = _lm_batch(batched, shared, jnp.stack([th[k] for k in use]), *lm)
                for k in np.flatnonzero(ok):
                    out[k] = _index(st, int(k))
        for k, st in enumerate(out):
            sts[k] = st
            n_it[k] += int(st.it)
            if np.isfinite(float(st.cost)):
                th[k] = st.theta
    # a broken forward-mode Jacobian (`lm.jacobian_broken`): that log's runs again with the secant one, as `fit`
    for k, p in enumerate(probs):
        if p.jac_rel_step == 0 and jacobian_broken(p, sts[k]):
            st = lm_continued(secant_problem(p), th[k], smoothing_s, max_iter=int(max_iter),
                              ftol=float(ftol), xtol=float(xtol), gtol=float(gtol), se_tol=float(se_tol))
            n_it[k] += int(st.it)
            sts[k] = st
    return [eqx.tree_at(lambda x: x.it, st, jnp.asarray(int(n))) for st, n in zip(sts, n_it)]


def _solve_grouped(probs, th0, lm_kw, batch, max_batch, pad=True):
    """`_run_chunk` over problems grouped by structure, in equal chunks of at
    most `max_batch` (the last padded: one compilation per group). With
    `batch` and `pad`, each log is first padded to its `bucket_length`
    (`pad_problem`), so that logs of similar length share a group. Returns (states with the
    rows of `probs`, wall seconds per problem)."""
    states, wall = [None] * len(probs), [0.0] * len(probs)
    if batch and pad:
        probs = [pad_problem(p) for p in probs]
    groups = {}
    for j, p in enumerate(probs):
        groups.setdefault(structure_key(p) if batch else j, []).append(j)
    for idx in groups.values():
        n_chunks = -(-len(idx) // max_batch) if max_batch else 1
        size = -(-len(idx) // n_chunks)
        for c0 in range(0, len(idx), size):
            real = idx[c0:c0 + size]
            chunk = real + real[:1] * (size - len(real)) if n_chunks > 1 else real
            t0 = _time.perf_counter()
            sts = _run_chunk([probs[j] for j in chunk], [th0[j] for j in chunk], **lm_kw)
            dt = (_time.perf_counter() - t0) / len(real)
            for j, st in zip(real, sts):
                states[j], wall[j] = unpadded_state(probs[j], st), dt
    return states, wall


class _Start(NamedTuple):
    """One LM run to do: the log's index and a start (physical values)."""

    k: int
    start: dict
    bounds: dict | None = None  # bounds replaced (`problem.with_bounds`); the final state restated


def _run_starts(items, subs, names, stages, n_off, lm_kw, batch, max_batch, pad=True):
    """`fit`'s `run` (the stages of `fit_stages`, each from the last) for many
    (log, start) items at once: each stage is one grouped, batched solve.
    Returns (final states with the total iteration count, wall s per item)."""
    ds = [dict(it.start) for it in items]
    offs = [np.zeros(n_off) for _ in items]
    n_it = np.zeros(len(items), int)
    sts = [None] * len(items)
    wall = np.zeros(len(items))
    for names_k in stages:
        idx = list(range(len(items)))
        probs, th0 = [], []
        for j in idx:
            full, pr = subs[items[j].k][names], with_bounds(subs[items[j].k][names_k], items[j].bounds)
            fixed = {n: v for n, v in ds[j].items() if n not in names_k}
            if fixed:
                pr = eqx.tree_at(lambda q: q.valve, pr, set_params(full.valve, fixed))
            probs.append(pr)
            th0.append(np.concatenate([pr.transform.to_theta([ds[j][n] for n in names_k]), offs[j]]))
        states, ws = _solve_grouped(probs, th0, lm_kw, batch, max_batch, pad)
        for j, st, w, pr in zip(idx, states, ws, probs):
            sts[j] = st
            n_it[j] += int(st.it)
            wall[j] += w
            if not np.isfinite(float(st.cost)):  # as `fit`: the later stages from the same point, so that the
                continue  # last state (of every fitted parameter, not finite) ends as `failed`
            ph = np.asarray(pr.transform.to_phys(st.theta[:len(names_k)]))
            ds[j].update({n: float(ph[m]) for m, n in enumerate(names_k)})
            offs[j] = np.asarray(st.theta[len(names_k):])
    for j, it in enumerate(items):  # a constrained run's state in the fit's own coordinates
        if it.bounds:
            full = subs[it.k][names]
            sts[j] = restate(pad_problem(full) if batch and pad else full, sts[j],
                             with_bounds(full, it.bounds).transform)
    return [eqx.tree_at(lambda x: x.it, st, jnp.asarray(int(n))) for st, n in zip(sts, n_it)], list(wall)


def fit_many(valve: Valve, logs: Log | Sequence[Log], params: Sequence[str] = LUGRE, *, offsets: bool = True,
             multistart: int | None = None, max_iter: int = 60, guess: bool = True, ftol: float = 1e-6,
             xtol: float = 1e-8, gtol: float = 1e-10, current_cutoff_hz: Cutoff = AutoCutoff(),
             min_fit_pct: float = 90.0, smoothing_s: Sequence[float] = (), staged: bool = True,
             se_tol: float = 0.05, method: FixedStep | None = None, batch: bool = True,
             max_batch: int | None = 64, scan: bool = True, dt_max_s: float | None = None,
             search: GlobalRange | None = DEFAULT_RANGE,
             on_result: Callable[[int, FitResult | Exception], None] | None = None,
             progress: bool = False, pad: bool = True) -> list[FitResult | Exception]:
    """Fit `params` of `valve` to each log separately (not jointly), batching
    the logs of equal structure (see the module docstring).

    **Arguments:** as `fit`, plus `batch` (False: log by log, for comparison)
    and `max_batch` (the largest batch, for memory), `pad` (default True:
    with `batch`, each log is padded to its `bucket_length` for the solves,
    scans, probe and finish, `pad_problem`, so that logs of similar lengths
    share one batch and one set of compiled programs; False: only logs of
    equal length do); `search`: the global phase's range (`GlobalRange`,
    None: the local start only), its grid batched across logs of equal
    structure (`global_starts_many`);
    `on_result(k, result)` is called as soon as log k's result is final (its
    exception when the log is found unusable, else after its finish), so that a
    caller can write each result at once (the command line does, atomically);
    `progress=True` reports every LM iteration to `lm.progress_to`'s sink.

    **Returns:** one item per log, in order: a `FitResult` (read `.status`), or
    the exception (`LogError`, `ValueError`, ...) that made that log unusable.
    `FitResult.time_s` is the log's share of its batches' wall time plus its
    own post-processing.
    """
    release_if_needed()  # a long run of many compilations stays below the memory-map limit
    current_cutoff_hz = as_cutoff(current_cutoff_hz)
    if isinstance(logs, Log):
        logs = [logs]
    logs = list(logs)
    names = tuple(params)
    stages = fit_stages(names) if staged else [names]
    out = [None] * len(logs)
    subs, bases, scanned, geom = {}, {}, {}, {}
    for k, lg in enumerate(logs):
        try:
            if not isinstance(lg, Log):
                raise TypeError(f"item {k} is not a Log but {type(lg).__name__}")
            pk = dict(offsets=offsets, current_cutoff_hz=current_cutoff_hz, method=method, dt_max_s=dt_max_s,
                      progress=progress)
            sub = {names: make_problem(valve, [lg], names, **pk)}
            for st in stages[:-1]:
                sub[st] = make_problem(valve, [lg], st, **pk)
            _, starts_null = make_transform(valve, names)
            g0 = initial_guess(valve, [lg], names) if guess else {}
            base = {n: g0.get(n, starts_null.get(n, float(get_param(valve, n)))) for n in names}
            bad = [n for n, v in base.items() if not np.isfinite(v)]
            if bad:
                raise ValueError(f"{lg.path}: non-finite starting value for {bad} (from the loop geometry); "
                                 "start from a valve file (--valve) without the guess")
            sk = dict(offsets=offsets, current_cutoff_hz=current_cutoff_hz, method=method, dt_max_s=dt_max_s)
            scanned[k] = scan_starts(valve, [lg], names, base, pad=batch and pad, **sk)[0] if scan else [base]
            bases[k] = scanned[k][0]
            subs[k], geom[k] = sub, base
        except Exception as exc:  # a bad log is reported in its slot; the others go on
            out[k] = exc
            if on_result is not None:
                on_result(k, exc)
    extra = {k: [] for k in subs}  # the global phase's starts per log (none where it does not apply)
    if scan and search is not None and subs:  # the global phase, its grid batched across logs
        ks = list(subs)
        sk = dict(offsets=offsets, current_cutoff_hz=current_cutoff_hz, method=method, dt_max_s=dt_max_s,
                  pad=batch and pad)
        gs = global_starts_many(valve, [logs[k] for k in ks], names, [geom[k] for k in ks], search, **sk)
        for k, g in zip(ks, gs):
            if isinstance(g, Exception):
                out[k] = g
                del subs[k]
                if on_result is not None:
                    on_result(k, g)
            else:
                extra[k] = g[0]
    lm_kw = dict(max_iter=max_iter, ftol=ftol, xtol=xtol, gtol=gtol, smoothing_s=tuple(smoothing_s),
                 se_tol=se_tol)
    run = dict(subs=subs, names=names, stages=stages, n_off=1 if offsets else 0, lm_kw=lm_kw, batch=batch,
               max_batch=max_batch, pad=pad)
    items = []
    for k in subs:
        items.append(_Start(k, bases[k]))
        items += [_Start(k, d) for d in extra[k]]
        if isinstance(multistart, int) and multistart > 0:
            items += [_Start(k, d) for d in multistart_points(names, bases[k], multistart)]
    states, wall = _run_starts(items, **run)
    tried = {k: [] for k in subs}
    spent = {k: 0.0 for k in subs}
    for it, st, w in zip(items, states, wall):
        tried[it.k].append(st)
        spent[it.k] += w
    local = [k for k in subs if not extra[k]]  # the logs without the global phase's starts
    if multistart is None and local:  # as `fit`: the second opinion, a round of its own (the same batch sizes as
        # the first round's, so the same compiled programs)
        sts, ws = _run_starts([_Start(k, second_opinion(names, bases[k])) for k in local], **run)
        for k, st, w in zip(local, sts, ws):
            tried[k].append(st)
            spent[k] += w
    best = {k: min(v, key=state_cost) for k, v in tried.items()}

    sk = dict(offsets=offsets, current_cutoff_hz=current_cutoff_hz, method=method, dt_max_s=dt_max_s)

    def final(k):  # log k's probe and finish; its result is final (and reported) at once
        t0 = _time.perf_counter()
        try:
            def run_one(d, bounds=None, k=k):
                return _run_starts([_Start(k, d, bounds)], **run)[0][0]

            sim = pad_problem(subs[k][names]) if batch and pad else None  # (its probe and finish: the padded length's
            # compiled programs)
            best[k], pr = probe_and_restart(
                subs[k][names], names, best[k], tried[k], run_one, sim=sim,
                scan=lambda b: scan_starts(valve, [logs[k]], names, b, pad=batch and pad, **sk)[0] if scan else [b])
            res = finish(subs[k][names], [logs[k]], names, best[k], len(tried[k]), geom[k], t0,
                         max_iter, cutoff_hz=current_cutoff_hz, start_costs=[state_cost(st) for st in tried[k]],
                         probe=pr, sim=sim)
            out[k] = eqx.tree_at(lambda r: r.time_s, res, res.time_s + spent[k])
        except Exception as exc:
            out[k] = exc
        if on_result is not None:
            on_result(k, out[k])

    pending = list(subs)
    if multistart is None:  # fit's retries: round r for the logs still not good after round r - 1
        pts = {k: (scanned[k][1:] if scan else scan_starts(valve, [logs[k]], names, bases[k], pad=batch and pad,
                                                          **sk)[0])
               + multistart_points(names, bases[k], N_FALLBACK_STARTS) if not extra[k] else [] for k in subs}
        for r in range(max([len(v) for v in pts.values()], default=0)):
            todo = [k for k in subs if r < len(pts[k]) and not is_good(best[k], subs[k][names], min_fit_pct)]
            for k in [k for k in pending if k not in todo]:  # good, or out of starts: never retried again
                final(k)
                pending.remove(k)
            if not todo:
                break
            sts, ws = _run_starts([_Start(k, pts[k][r]) for k in todo], **run)
            for k, st, w in zip(todo, sts, ws):
                tried[k].append(st)
                spent[k] += w
                best[k] = min(tried[k], key=state_cost)
    for k in pending:
        final(k)
    return out


def failed(results) -> list[int]:
    """Indices of `fit_many` results that are exceptions or did not converge."""
    return [k for k, r in enumerate(results) if not isinstance(r, FitResult) or not r.converged]
