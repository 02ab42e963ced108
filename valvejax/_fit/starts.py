"""Starting points of a fit: the hysteresis loop's geometry, seeded spreads,
and the vmapped line scans of the stick-slip valley."""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._data.log import Log
from .._data.filters import detect_segments, lowpass
from .._model.params import get_param, set_params
from .._solve.methods import STEP_POLICY
from .problem import FitProblem, make_problem, model_outputs, noise_floor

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


@eqx.filter_jit
def scan_costs(prob: FitProblem, thetas):
    """Sum of squared scaled residuals at each row of `thetas` (vmapped, primal
    only), each log's offset profiled out (the residual's mean removed) when
    the problem has offsets; inf where the model fails."""
    p = len(prob.names)

    def one(th):
        outs, bad = model_outputs(prob, th[:p])
        c = 0.0
        for o, y, s in zip(outs, prob.ys, prob.spans):
            r = (o - y) / s
            if prob.n_off:
                r = r - jnp.mean(r)
            c = c + jnp.sum(r * r)
        return jnp.where(bad | ~jnp.isfinite(c), jnp.inf, c)

    return jax.vmap(one)(thetas)


def scan_starts(valve, logs, names, base: dict, *, offsets=True, current_cutoff_hz="auto", n_keep: int = 4,
                prob=None, method=None, dt_max_s=None):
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
    is not fitted."""
    if "Fc" not in names or "Fs" not in names:
        return [dict(base)], {}
    fixed = {n: v for n, v in base.items() if n not in ("Fc", "Fs")}
    if prob is None:
        prob = make_problem(set_params(valve, fixed) if fixed else valve, logs, ("Fc", "Fs"), offsets=offsets,
                            current_cutoff_hz=current_cutoff_hz, dt_max_s=STEP_POLICY.scan_dt_s)
    elif fixed:
        prob = eqx.tree_at(lambda q: q.valve, prob, set_params(prob.valve, fixed))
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

    ds = d0 * np.exp(np.linspace(np.log(SCAN_D[0]), np.log(SCAN_D[1]), SCAN_D[2]))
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
    fine = make_problem(prob.valve, logs, ("Fc", "Fs"), offsets=offsets, current_cutoff_hz=current_cutoff_hz,
                        method=method, dt_max_s=dt_max_s)
    th = np.stack([tr.to_theta(list(c)) for c in cand])
    th = np.concatenate([th, np.repeat(th[-1:], N_RERANK - th.shape[0], axis=0)])
    c_fine = np.asarray(scan_costs(fine, jnp.asarray(th)))[:len(cand)]
    order = [i for i in np.argsort(c_fine) if np.isfinite(c_fine[i])] or [0]
    out = [dict(base, Fc=float(cand[i][0]), Fs=float(cand[i][1])) for i in order[:max(n_keep, 1)]]
    info = {"cost_start": c_base, "d": ds, "cost_d": c_d, "Fc": fcs, "cost_Fc": c_f, "cost_best": float(c_d2[k2]),
            "candidates": cand, "cost_fine": c_fine,
            "n_sim": len(pts_d) + len(fcs) + len(fcs2) + len(ds2) + 1 + len(cand)}
    return out, info


