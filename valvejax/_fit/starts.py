"""Starting points of a fit: the hysteresis loop's geometry, seeded spreads,
and the vmapped line scans of the stick-slip valley."""

from __future__ import annotations

import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._exported import exported_jit
from .._data.log import Log
from .._data.preprocess import AutoCutoff, Cutoff
from .._data.filters import detect_segments, lowpass
from .._model.params import get_param, set_params
from .._solve.methods import STEP_POLICY
from .problem import (make_problem, noise_floor, pad_problem, profiled_cost, profiled_costs,
                      stack_problems, structure_key)

JUMP_GAP_SHARE = 0.25  # share of Fs - Fc in the loop's half-width (initial_guess)


def drive_signal(log: Log):
    """The drive variable of the loop: current (A) if logged, else u/R-like command (V)."""
    return (np.asarray(log.i), "i") if log.i is not None else (np.asarray(log.u), "u")


def loop_geometry(log: Log, valve) -> dict:
    """Hysteresis-loop geometry from a log: the horizontal gap between the
    rising and falling branches (in the drive variable, A or V), the
    branches' slope (output per A or V) and intercept, and the median
    stick-slip jump height (output units) on the rising branch."""
    fs = log.fs
    x, var = drive_signal(log)
    xf = lowpass(x, fs, 5.0) if fs > 20 else x
    yf = lowpass(np.asarray(log.y), fs, 20.0) if fs > 80 else np.asarray(log.y)
    segs = detect_segments(log.t, log.u)
    up = np.zeros(log.n, bool)
    dn = np.zeros(log.n, bool)
    for s in segs:
        if s.kind == "rising":
            up[s.start:s.stop] = True
        elif s.kind == "falling":
            dn[s.start:s.stop] = True
    ylo, yhi = np.percentile(yf, 1), np.percentile(yf, 99)
    span = max(yhi - ylo, 1e-300)
    levels = ylo + span * np.linspace(0.25, 0.75, 21)

    def branch_x(mask):
        yy, xx = yf[mask], xf[mask]
        o = np.argsort(yy)
        return np.interp(levels, yy[o], xx[o])

    out = {"variable": var, "gap": None, "slope": None, "intercept": None, "jump": None}
    if up.any() and dn.any():
        xu, xd = branch_x(up), branch_x(dn)
        out["gap"] = float(np.median(xu - xd))  # the rising branch needs more drive (+Fc) for equal output
        xm = 0.5 * (xu + xd)
        A = np.vstack([xm, np.ones_like(xm)]).T
        sl, ic = np.linalg.lstsq(A, levels, rcond=None)[0]
        out["slope"], out["intercept"] = float(sl), float(ic)
    # stick-slip jumps: increments over 20 ms on the rising branch far above the median rise
    y = np.asarray(log.y)
    w = max(1, int(round(0.02 * fs)))
    if up.sum() > 4 * w:
        idx = np.flatnonzero(up)
        dy = y[np.minimum(idx + w, log.n - 1)] - y[idx]
        med = np.median(np.abs(dy)) + 1e-300
        big = dy > max(10 * med, 0.05 * span)
        if big.any():
            # one height per jump: the max of each run of flagged samples
            runs = np.split(dy[big], np.flatnonzero(np.diff(idx[big]) > w) + 1)
            out["jump"] = float(np.median([r.max() for r in runs]))
            out["n_jumps"] = len(runs)
    return out


def initial_guess(valve, logs, names) -> dict:
    """Starting values from the loop geometry (per log, then the median):
    the loop's mean half-width as a force F_gap = alpha * gap / 2 (the gap
    in V is divided by R), Fs - Fc = k * jump / (2 dy/dx) from the
    stick-slip jump height (a released spring-mass jumps by about
    2 (Fs - Fc)/k), and Fc = F_gap - JUMP_GAP_SHARE (Fs - Fc): with stick-slip
    the loop is wider than 2 Fc/alpha because the spool sticks while the
    force climbs towards Fs (the share 0.25 was measured on simulated
    thesis-valve ramps, experiments/make_data.py). Kq or Kp from the
    branch slope, p0 from the intercept. Others stay at the valve's value."""
    alpha, k, R = float(valve.alpha), float(valve.k), float(valve.R)
    dydx = float(jax.grad(lambda xx: valve.output(xx))(jnp.asarray(1e-5)))
    fcs, fss, slopes, ics = [], [], [], []
    for lg in logs:
        try:
            g = loop_geometry(lg, valve)
        except Exception:  # geometry is a guess only
            continue
        if g["gap"] is None or not np.isfinite(g["gap"]) or g["gap"] <= 0:
            continue
        gap_A = g["gap"] if g["variable"] == "i" else g["gap"] / R
        f_gap = alpha * gap_A / 2.0  # the mean half-width of the loop, as a force (N)
        if g.get("jump"):
            d = k * g["jump"] / (2.0 * abs(dydx))  # Fs - Fc from the jump height
            fc = max(f_gap - JUMP_GAP_SHARE * d, 0.2 * f_gap)
            fss.append(fc + d)
        else:
            fc = f_gap
        fcs.append(fc)
        sl = g["slope"] if g["variable"] == "i" else g["slope"] * R
        slopes.append(sl)
        ics.append(g["intercept"])
    guess = {}
    if fcs:
        fc = float(np.median(fcs))
        guess["Fc"] = fc
        guess["Fs"] = float(np.median(fss)) if fss else 1.5 * fc
        if guess["Fs"] <= fc * 1.05:
            guess["Fs"] = 1.2 * fc
    if slopes:
        gain = float(np.median(slopes))  # output per A = dydx * alpha / k
        if "Kq" in names:
            guess["Kq"] = abs(gain) * k / alpha
        if "Kp" in names:
            guess["Kp"] = abs(gain) * k / alpha
        if "p0" in names:
            guess["p0"] = float(np.median(ics))
    return {n: v for n, v in guess.items() if n in names or n in ("Fc", "Fs")}



def start_theta(prob, valve, names, guess, starts_null):
    vals = []
    for n in names:
        v = guess.get(n, starts_null.get(n, float(get_param(valve, n))))
        vals.append(v)
    return np.asarray(prob.transform.to_theta(vals))


def multistart_points(names, base: dict, n: int, seed: int = 0):
    """Deterministic spread of starts: factors of 1/3..3 on vs, sigma0, sigma1
    (log-uniform, seeded) and 0.7..1.4 on Fc, Fs."""
    rng = np.random.default_rng(seed)
    pts = []
    for _ in range(n):
        d = dict(base)
        for nm in names:
            if nm in ("vs", "sigma0", "sigma1", "sigma2") and nm in d:
                d[nm] = d[nm] * float(np.exp(rng.uniform(np.log(1 / 3), np.log(3))))
            elif nm in ("Fc", "Fs") and nm in d:
                d[nm] = d[nm] * float(np.exp(rng.uniform(np.log(0.7), np.log(1.4))))
        if "Fs" in d and "Fc" in d and d["Fs"] < d["Fc"]:
            d["Fs"] = 1.1 * d["Fc"]
        pts.append(d)
    return pts


SECOND_OPINION = {"vs": 3.0, "sigma0": 1 / 3, "sigma1": 2.0}
"""Factors on the start's values for the second-opinion start (`second_opinion`)."""


def second_opinion(names, base: dict) -> dict:
    """The start that `fit` and `fit_many` always run besides the first:
    `base` with vs, sigma0 and sigma1 (those the scans do not search) moved
    by the SECOND_OPINION factors. Where both end at equally good costs in
    different places, the standard errors span both (`covering_scale`): the
    later stages can stop at their start values with small linearised errors
    while an equally good fit lies far away (experiments/results/identify_study.md)."""
    return {n: (v * SECOND_OPINION[n] if n in SECOND_OPINION and n in names else v) for n, v in base.items()}


# ------------------------------------------------------ start scan, noise floor

SCAN_D = (0.5, 2.0, 71)  # Fs - Fc scanned over these factors of the start's (log-spaced), number
SCAN_FC = (0.7, 1.4, 15)  # then Fc over these factors at the best Fs - Fc
SCAN_BATCH = 16  # simulations per vmapped call of the scan (per simulation on a 6 s log: 0.53 ms at 16, 0.42 at
# 32, 0.39 at 64; 16 wastes least on the padding of the three short scans after the first)
N_RERANK = 16  # the scan's best points simulated again on the fit's model
SCAN_SECOND_LINE = 3.0  # see scan_starts (the 1 ms model costs 1.0-1.2x the floor at the truth)
# cost / noise floor above which a fit is not "good" (multi-start, `_good`). Measured (Fc 0.12, Fs 0.25,
# 2e-5 A current and 0.03 L/min flow noise): 2.0-7.5 at the truth or the fit of 15 s logs (500 Hz, 1 kHz;
# noise in the current that drives the model moves slips, so the truth is above the floor), 10.5 at
# the best fit of a 6 s log; 62-320 in wrong slip-count minima that still fit > 90 %.
NOISE_RATIO_LIMIT = 3.0
N_RESTARTS = 2  # seeded restarts (after the scan's other minima) when the first start is not good


scan_costs = profiled_costs  # the line scans' costs (`problem.profiled_costs`; no window there)


def scan_starts(valve, logs, names, base: dict, *, offsets=True, current_cutoff_hz: Cutoff = AutoCutoff(), n_keep: int = 4,
                prob=None, method=None, dt_max_s=None, d_factors=None, rerank: bool = True, pad: bool = False):
    """Better starts for Fc, Fs by two cheap line scans of the cost (one
    vmapped batch of simulations each, RK4 at SCAN_DT_S, the other
    parameters at `base`): Fs - Fc over SCAN_D factors of the start's at the
    start's Fc, then Fc over SCAN_FC factors at the best Fs - Fc, then both
    again in finer steps (1 % in Fc, 0.5 % in Fs - Fc) around the best.

    Why: with stick-slip the output is a staircase and the cost is rough
    across Fs - Fc (which sets the slip heights and so the slip count and
    phase): on a 15 s thesis-exp log the basin of the true minimum is about
    +-3 % wide in Fs - Fc, while the loop geometry guesses it only within
    10-35 %; along Fc at the right Fs - Fc the cost is smooth. The start and
    the N_RERANK - 1 best distinct points are then simulated once more on
    the fit's model (`method`, `dt_max_s` as in `fit`) and ranked by that
    cost. Returns (starts, info): `base` with (Fc, Fs) replaced by the best
    point, then the next ones (best first, up to n_keep in all, for
    restarts); info has the scan's costs. Unchanged `[base]` when Fc or Fs
    is not fitted. d_factors: (lo, hi, n) in place of SCAN_D (the global
    phase scans Fs - Fc over its whole Fs/Fc range). rerank=False: the
    candidates ranked by the scan's own costs (when `prob` already is the
    model to rank on). pad: the scans' problems padded to the logs'
    `bucket_length`s (`pad_problem`; the same costs), so that logs of similar
    lengths share the compiled scans (`fit_many`)."""
    if "Fc" not in names or "Fs" not in names:
        return [dict(base)], {}
    fixed = {n: v for n, v in base.items() if n not in ("Fc", "Fs")}
    if prob is None:
        prob = make_problem(set_params(valve, fixed) if fixed else valve, logs, ("Fc", "Fs"), offsets=offsets,
                            current_cutoff_hz=current_cutoff_hz, dt_max_s=STEP_POLICY.scan_dt_s)
    elif fixed:
        prob = eqx.tree_at(lambda q: q.valve, prob, set_params(prob.valve, fixed))
    if pad and not prob.weights:
        prob = pad_problem(prob)
    fc0, fs0 = float(base["Fc"]), float(base["Fs"])
    d0 = max(fs0 - fc0, 0.05 * fc0)
    tr = prob.transform

    def costs(pts):  # in chunks of SCAN_BATCH (the last one padded): one compilation per problem structure
        th = np.stack([tr.to_theta([a, b]) for a, b in pts])
        n = th.shape[0]
        m = -(-n // SCAN_BATCH) * SCAN_BATCH
        th = np.concatenate([th, np.repeat(th[-1:], m - n, axis=0)])
        return np.concatenate([np.asarray(scan_costs(prob, jnp.asarray(th[k:k + SCAN_BATCH])))
                               for k in range(0, m, SCAN_BATCH)])[:n]

    dl, dh, dn = SCAN_D if d_factors is None else d_factors
    ds = d0 * np.exp(np.linspace(np.log(dl), np.log(dh), int(dn)))
    # Fs - Fc along two lines: at the start's Fc and at the start's Fs (measured on a 30 s log: the
    # geometry's Fc was 14 % low and its Fs 0.4 % off; at the start's Fc the best Fs - Fc was 19 % off,
    # a wrong valley at 29x the noise floor, while the line at the start's Fs crosses the true valley)
    # (the second line only when the first one's best costs more than SCAN_SECOND_LINE x the noise floor)
    pts_d = [(fc0, fc0 + d) for d in ds]
    c_all_d = costs([(fc0, fs0)] + pts_d)
    c_base, c_d = float(c_all_d[0]), c_all_d[1:]
    if not np.min(c_d) <= SCAN_SECOND_LINE * noise_floor(prob):
        pts_2 = [(fs0 - d, fs0) for d in ds if fs0 - d > 0.05 * fc0]
        pts_d = pts_d + pts_2
        c_d = np.concatenate([c_d, costs(pts_2)])
    kk = int(np.argmin(c_d))
    k = kk % len(ds)
    fc0 = pts_d[kk][0]  # the Fc of the best point (its line's)
    fcs = fc0 * np.exp(np.linspace(np.log(SCAN_FC[0]), np.log(SCAN_FC[1]), SCAN_FC[2]))
    c_f = costs([(f, f + ds[k]) for f in fcs])
    j = int(np.argmin(c_f))
    # refine: Fc at 1 % steps around the best, then Fs - Fc at 0.5 % steps
    fcs2 = fcs[j] * np.linspace(0.95, 1.05, 11)
    c_f2 = costs([(f, f + ds[k]) for f in fcs2])
    j2 = int(np.argmin(c_f2))
    ds2 = ds[k] * np.linspace(0.975, 1.025, 11)
    c_d2 = costs([(fcs2[j2], fcs2[j2] + d) for d in ds2])
    k2 = int(np.argmin(c_d2))
    # check: the N_RERANK best points (the start included) again on the fit's own model (its RK4
    # step): where slips are marginal the 1 ms model can be far off (measured on a 30 s log: the
    # scan's best point cost 30 at 1 ms and 248 at 2.5e-4 s, the second best 35 and 30)
    pts = [(float(base["Fc"]), fs0)] + pts_d + [(f, f + ds[k]) for f in fcs] \
        + [(f, f + ds[k]) for f in fcs2] + [(fcs2[j2], fcs2[j2] + d) for d in ds2]
    c_all = np.concatenate([[c_base], c_d, c_f, c_f2, c_d2])
    cand = []
    for i in np.argsort(c_all):
        if np.isfinite(c_all[i]) and all(abs(pts[i][0] / a - 1) > 0.005 or abs(pts[i][1] / b - 1) > 0.005
                                         for a, b in cand):
            cand.append(pts[i])
        if len(cand) == N_RERANK - 1:
            break
    b0 = (float(base["Fc"]), fs0)
    cand = [b0] + [c for c in cand if c != b0][:N_RERANK - 1]
    if rerank:
        fine = make_problem(prob.valve, logs, ("Fc", "Fs"), offsets=offsets, current_cutoff_hz=current_cutoff_hz,
                            method=method, dt_max_s=dt_max_s)
        if pad:
            fine = pad_problem(fine)
        th = np.stack([tr.to_theta(list(c)) for c in cand])
        th = np.concatenate([th, np.repeat(th[-1:], N_RERANK - th.shape[0], axis=0)])
        c_fine = np.asarray(scan_costs(fine, jnp.asarray(th)))[:len(cand)]
    else:
        ci = {p: c for p, c in zip(pts, c_all)}
        c_fine = np.asarray([ci.get(c, c_base) for c in cand])
    order = [i for i in np.argsort(c_fine) if np.isfinite(c_fine[i])] or [0]
    out = [dict(base, Fc=float(cand[i][0]), Fs=float(cand[i][1])) for i in order[:max(n_keep, 1)]]
    info = {"cost_start": c_base, "d": ds, "cost_d": c_d, "Fc": fcs, "cost_Fc": c_f, "cost_best": float(c_d2[k2]),
            "candidates": cand, "cost_fine": c_fine,
            "n_sim": len(pts_d) + len(fcs) + len(fcs2) + len(ds2) + 1 + (len(cand) if rerank else 0)}
    return out, info




# ------------------------------------------------------------------ global phase

@dataclasses.dataclass(frozen=True)
class GlobalRange:
    """The physical range the global start phase covers (`fit(search=...)`,
    `fit_many(search=...)`, the default of both and of `valvejax identify`),
    and the phase's sizes. Default range (issue 12): Fc 0.02-0.5 N, Fs/Fc
    1.05-3, vs 1e-5-1e-3 m/s, sigma0 1e4-1e6 N/m; sigma1, sigma2 start at the
    valve's values.

    The phase (`global_starts`, `global_starts_many`):

    1. Fc and Fs - Fc come from the loop geometry (`initial_guess`: the
       loop's width and slip heights, which do not depend on the preset's
       friction), clipped to the `Fc` and `Fs_over_Fc` ranges;
    2. a grid of `n_vs` x `n_sigma0` levels of vs and sigma0 (log-spaced over
       their ranges); at each, a line scan of the cost over Fs - Fc
       (`d_factors`: lo, hi, points, log-spaced factors of the geometry's)
       at the geometry's Fc; all of it vmapped in batches of GRID_BATCH
       simulations (SCAN_BATCH per log when logs are batched together),
       on the logs decimated (block means) to at most `fs_max_hz` and RK4
       at `dt_s`;
       in two passes: first every `coarse_stride`-th point of each level's
       line, then the whole line of the `n_fine` levels whose coarse points
       reach the lowest costs (each level ranked by the least cost
       evaluated on its line);
    3. the `n_starts` (vs, sigma0) levels whose line scans reach the lowest
       costs each become a start: `scan_starts` around the geometry guess at
       those vs, sigma0, on the fit's own model.

    Why vs and sigma0: with the loop geometry's Fc, Fs the line scans and the
    LM reach the truth's cost from the truth's vs and sigma0 alone, but not
    from the truth's Fc, Fs (or sigma1, sigma2) with the preset's vs and
    sigma0; the basin in (vs, sigma0) is about a factor 2 wide, hence levels
    about a factor 2 apart (benchmarks/README.md, "Measurements behind the
    code's choices"). Why two passes: the line's cost is rough (neighbouring
    points 2 % apart differ by 2-4x), so a level's least cost needs the whole
    line, but only for the levels that can rank among the best; on the
    identification study's logs without dither the two passes chose the same
    `n_starts` levels, in the same order, as the whole grid, for 0.63 of its
    simulations (benchmarks/README.md, "What the global phase costs").

    **Arguments:**

    - `Fc`: the range of Fc (N), default (0.02, 0.5).
    - `Fs_over_Fc`: the range of Fs / Fc, default (1.05, 3).
    - `vs`: the range of vs (m/s), default (1e-5, 1e-3).
    - `sigma0`: the range of sigma0 (N/m), default (1e4, 1e6).
    - `n_vs`, `n_sigma0`: the grid's levels.
    - `d_factors`: the Fs - Fc line scan at each level: (lo, hi, points).
    - `coarse_stride`: the first pass evaluates every this-th point of each
      line (1: the whole grid in one pass).
    - `n_fine`: the levels whose whole line the second pass evaluates.
    - `n_starts`: the grid's levels that become starts.
    - `fs_max_hz`: the decimated logs' largest sampling rate (Hz).
    - `dt_s`: the grid's RK4 step (s).
    """

    Fc: tuple[float, float] = (0.02, 0.5)
    Fs_over_Fc: tuple[float, float] = (1.05, 3.0)
    vs: tuple[float, float] = (1e-5, 1e-3)
    sigma0: tuple[float, float] = (1e4, 1e6)
    n_vs: int = 7
    n_sigma0: int = 7
    d_factors: tuple[float, float, int] = (0.5, 2.0, 71)
    coarse_stride: int = 2
    n_fine: int = 12
    n_starts: int = 3
    fs_max_hz: float = 1000.0
    dt_s: float = 1e-3

    def levels(self, names) -> list[tuple[float, float]]:
        """The grid's (vs, sigma0) levels; a name not in `names` keeps None (the valve's value)."""
        vss = np.geomspace(*self.vs, self.n_vs) if "vs" in names else [None]
        s0s = np.geomspace(*self.sigma0, self.n_sigma0) if "sigma0" in names else [None]
        return [(a, b) for a in vss for b in s0s]

    def geometry(self, fc: float, fs: float) -> tuple[float, float]:
        """The geometry's (Fc, Fs) clipped to the range."""
        fc = float(np.clip(fc, *self.Fc))
        ratio = float(np.clip(fs / fc, *self.Fs_over_Fc)) if fc > 0 and np.isfinite(fs) else 1.5
        return fc, fc * ratio

    def passes(self, n_levels: int, n_line: int, coarse_costs=None) -> np.ndarray:
        """The grid's rows (level-major, `n_line` points per level) of a pass:
        with `coarse_costs` None the first pass (every `coarse_stride`-th
        point of each line); else the second, the rest of the lines of the
        `n_fine` levels whose least `coarse_costs` (the first pass's, in its
        rows' order) are lowest (none when the first pass was the whole grid)."""
        stride = max(int(self.coarse_stride), 1)
        coarse = np.arange(0, n_line, stride)
        if coarse_costs is None:
            return (np.arange(n_levels)[:, None] * n_line + coarse[None, :]).ravel()
        rest = np.setdiff1d(np.arange(n_line), coarse)
        if rest.size == 0:
            return np.zeros(0, int)
        c = np.asarray(coarse_costs, float).reshape(n_levels, coarse.size)
        best = np.min(np.where(np.isfinite(c), c, np.inf), axis=1)
        fine = np.argsort(best, kind="stable")[:max(int(self.n_fine), 0)]
        return (np.sort(fine)[:, None] * n_line + rest[None, :]).ravel()

    def line(self, fc: float, fs: float):
        """The Fs - Fc values (N) of one level's line scan around the geometry's (Fc, Fs)."""
        lo, hi, n = self.d_factors
        d0 = max(fs - fc, 0.05 * fc)
        return d0 * np.exp(np.linspace(np.log(lo), np.log(hi), int(n)))


DEFAULT_RANGE = GlobalRange()


def decimate_log(lg: Log, fs_max_hz: float) -> Log:
    """The log in block means of k samples (k = floor(fs / fs_max_hz)); unchanged
    when k <= 1 or the log has dither (its ripple would alias)."""
    k = int(np.floor(lg.fs / float(fs_max_hz) + 1e-9)) if fs_max_hz else 1
    if k <= 1 or lg.dither_hz is not None:
        return lg
    n = (lg.n // k) * k

    def blk(a):
        return None if a is None else np.asarray(a, float)[:n].reshape(-1, k).mean(1)

    return eqx.tree_at(lambda q: (q.t, q.u, q.i, q.y), lg, (blk(lg.t), blk(lg.u), blk(lg.i), blk(lg.y)),
                       is_leaf=lambda x: x is None)


grid_costs = profiled_costs  # the grid's costs: the problem's profiled cost (`problem.profiled_costs`)


@exported_jit
def grid_costs_batch(batched, shared, thetas):
    """`grid_costs` vmapped over problems stacked by `problem.stack_problems`
    (thetas: logs x points x parameters)."""
    return jax.vmap(lambda b, th: jax.vmap(lambda t: profiled_cost(eqx.combine(b, shared), t))(th))(batched, thetas)


def _pad(th, batch=SCAN_BATCH):
    n = th.shape[0]
    m = -(-n // batch) * batch
    return np.concatenate([th, np.repeat(th[-1:], m - n, axis=0)]), n


GRID_BATCH = 64
"""Simulations per vmapped call of one log's grid (`_chunked`; the measurement behind it: benchmarks/README.md,
"What the global phase costs"). Logs batched together (`global_starts_many`) keep SCAN_BATCH points per call:
their batch is already logs x points wide, and its memory grows with both."""


def _chunked(prob, th, batch: int = GRID_BATCH):
    th, n = _pad(np.asarray(th), batch)
    return np.concatenate([np.asarray(grid_costs(prob, jnp.asarray(th[k:k + batch])))
                           for k in range(0, th.shape[0], batch)])[:n]


def _two_pass(search: GlobalRange, n_levels: int, n_line: int, costs_of, n_logs: int = 1) -> list[np.ndarray]:
    """The grid's costs of `n_logs` logs of one structure (per log: levels x
    line, flattened; inf where not evaluated) by `search.passes`;
    costs_of(rows) evaluates rows[m] of log m's grid for every log at once."""
    out = [np.full(n_levels * n_line, np.inf) for _ in range(n_logs)]
    first = search.passes(n_levels, n_line)
    for o, c in zip(out, costs_of([first] * n_logs)):
        o[first] = c
    second = [search.passes(n_levels, n_line, o[first]) for o in out]
    if second[0].size:
        for o, rows, c in zip(out, second, costs_of(second)):
            o[rows] = c
    return out


def searches_globally(names, search, logs=()) -> bool:
    """Whether the global phase applies: a `GlobalRange`, Fc and Fs fitted,
    vs or sigma0 too, and no log with dither (the dither keeps the spool
    moving, so the friction levels that the grid ranks do not show, and its
    RK4 step is 40 steps per dither period: `STEP_POLICY.for_fit`)."""
    return search is not None and "Fc" in names and "Fs" in names and ("vs" in names or "sigma0" in names) \
        and not any(lg.dither_hz is not None for lg in logs)


def _grid_setup(valve, logs, names, base, search: GlobalRange, offsets, current_cutoff_hz, pad):
    """The grid's problem (decimated logs, the names of step 2) and its points in the fit coordinates."""
    gn = tuple(n for n in ("Fc", "Fs", "vs", "sigma0") if n in names)
    fixed = {n: v for n, v in base.items() if n not in gn}
    vl = set_params(valve, fixed) if fixed else valve
    dlogs = [decimate_log(lg, search.fs_max_hz) for lg in logs]
    prob = make_problem(vl, dlogs, gn, offsets=offsets, current_cutoff_hz=current_cutoff_hz,
                        dt_max_s=float(search.dt_s))
    if pad:
        prob = pad_problem(prob)
    fc, fs = search.geometry(float(base["Fc"]), float(base["Fs"]))
    ds = search.line(fc, fs)
    levels = search.levels(names)
    rows = []
    for a, b in levels:
        lv = {"vs": a, "sigma0": b}
        for d in ds:
            p = {"Fc": fc, "Fs": fc + d, **{n: lv[n] for n in ("vs", "sigma0") if n in gn}}
            rows.append([p[n] for n in gn])
    # (one call on all rows: `to_theta` is elementwise; benchmarks/results/bench_fleet.md has the cost of a call per row)
    return prob, prob.transform.to_theta(np.asarray(rows, float)), levels, len(ds), (fc, fs)


def _levels_to_starts(valve, logs, names, base, search, costs, levels, n_line, geom, sk):
    """Step 3: the `n_starts` best levels, each a `scan_starts` start on the fit's model."""
    per = np.asarray(costs, float).reshape(len(levels), n_line)
    best = np.min(np.where(np.isfinite(per), per, np.inf), axis=1)
    order = [int(j) for j in np.argsort(best) if np.isfinite(best[j])][:max(int(search.n_starts), 1)]
    fc, fs = geom
    out = []
    for j in order:
        a, b = levels[j]
        d = dict(base, Fc=fc, Fs=fs)
        if a is not None:
            d["vs"] = float(a)
        if b is not None:
            d["sigma0"] = float(b)
        out.append(scan_starts(valve, logs, names, d, **sk)[0][0])
    info = {"levels": levels, "level_costs": best, "grid_costs": per, "order": order, "geometry": geom,
            "n_sim": int(np.isfinite(per).sum())}
    return out, info


def global_starts(valve, logs, names, base: dict, search: GlobalRange = DEFAULT_RANGE, *, offsets=True,
                  current_cutoff_hz: Cutoff = AutoCutoff(), method=None, dt_max_s=None, pad: bool = False):
    """The global phase over `search`'s range (see `GlobalRange`) for the
    logs fitted jointly. `base`: the loop-geometry guess (its other values
    are kept for the names not searched). Returns (starts, info): up to
    `search.n_starts` starts (dicts of every name in `names`), best level
    first; `([], {})` when the phase does not apply (`searches_globally`)."""
    if not searches_globally(names, search, logs):
        return [], {}
    prob, th, levels, n_line, geom = _grid_setup(valve, logs, names, base, search, offsets, current_cutoff_hz, pad)
    sk = dict(offsets=offsets, current_cutoff_hz=current_cutoff_hz, method=method, dt_max_s=dt_max_s, pad=pad)
    costs = _two_pass(search, len(levels), n_line, lambda rows: [_chunked(prob, th[rows[0]])])[0]
    return _levels_to_starts(valve, logs, names, base, search, costs, levels, n_line, geom, sk)


def global_starts_many(valve, logs, names, bases, search: GlobalRange = DEFAULT_RANGE, *, offsets=True,
                       current_cutoff_hz: Cutoff = AutoCutoff(), method=None, dt_max_s=None, pad: bool = False):
    """`global_starts` for many logs fitted separately (`fit_many`): the
    grid runs batched across logs of equal structure (one vmapped call per
    SCAN_BATCH points for all of them; `pad` buckets their lengths); the
    starts' scans run per log. bases: one dict per log. Returns a list of
    (starts, info), `([], {})` where the phase does not apply, or the
    exception that made that log's phase fail."""
    out, setups, groups = [None] * len(logs), {}, {}
    for k, (lg, b) in enumerate(zip(logs, bases)):
        if not searches_globally(names, search, [lg]):
            out[k] = ([], {})
            continue
        try:
            setups[k] = _grid_setup(valve, [lg], names, b, search, offsets, current_cutoff_hz, pad)
            groups.setdefault((structure_key(setups[k][0]), setups[k][1].shape), []).append(k)
        except Exception as exc:  # a bad log is reported in its slot; the others go on
            out[k] = exc
    costs = {}
    for idx in groups.values():
        n_levels, n_line = len(setups[idx[0]][2]), setups[idx[0]][3]
        if len(idx) == 1:
            prob, th = setups[idx[0]][:2]
            costs[idx[0]] = _two_pass(search, n_levels, n_line, lambda rows: [_chunked(prob, th[rows[0]])])[0]
            continue
        batched, shared = stack_problems([setups[k][0] for k in idx])

        def costs_of(rows, idx=idx, batched=batched, shared=shared):  # (one vmapped call per SCAN_BATCH rows)
            ths = []
            for k, rk in zip(idx, rows):
                th, n = _pad(setups[k][1][rk])
                ths.append(th)
            ths = np.stack(ths)
            return list(np.concatenate([np.asarray(grid_costs_batch(batched, shared, jnp.asarray(ths[:, j:j + SCAN_BATCH])))
                                        for j in range(0, ths.shape[1], SCAN_BATCH)], axis=1)[:, :n])

        for k, c in zip(idx, _two_pass(search, n_levels, n_line, costs_of, len(idx))):
            costs[k] = c
    sk = dict(offsets=offsets, current_cutoff_hz=current_cutoff_hz, method=method, dt_max_s=dt_max_s, pad=pad)
    for k, (prob, th, levels, n_line, geom) in setups.items():
        try:
            out[k] = _levels_to_starts(valve, [logs[k]], names, bases[k], search, costs[k], levels, n_line, geom, sk)
        except Exception as exc:
            out[k] = exc
    return out
