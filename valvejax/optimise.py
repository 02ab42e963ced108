"""Gradient-based dither optimisation and recommended settings (replaces the
manual flowchart of thesis section 6.2).

1. A coarse map of the loss (`loss.py`) over amplitude x frequency (by
   default the thesis Table 3 grid 2-10 % x 50-350 Hz).
2. Adam (optax) from the best `n_starts` cells, in unconstrained coordinates
   theta: setting = lo + (hi - lo) sigmoid(theta), so the amplifier bounds
   (default amplitude 0-10 %, frequency 50-350 Hz, PWM 50-400 Hz) can never be
   left. Gradients by forward mode (`jax.jacfwd` over 2-3 parameters).
3. Stop criterion (documented, tested): a start stops when the best loss has
   not improved by more than `rtol` (relative) for `patience` iterations, or
   after `max_iter` iterations; the best point seen is kept (Adam is not
   monotone). The best start wins.

`recommend` adds the valve characteristics, the rule check, and re-simulates
the recommendation with the core `simulate` on the full `thesis_sim`
protocol (independently of the loss's locked integrator).
"""

import time

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax

from . import metrics
from .characteristics import characteristics
from .loss import LossConfig, Protocol, dither_drive, loss_terms, make_protocol
from .signals import VoltageDrive, thesis_sim
from .solve import FixedStep, simulate

AMPLITUDE_RANGE = (0.0, 10.0)
FREQUENCY_RANGE = (50.0, 350.0)
PWM_RANGE = (50.0, 400.0)
TERMS = ("loss", "hysteresis", "vibration", "oscillation", "resonance", "limit")


class Bounds(eqx.Module):
    """Amplifier bounds: amplitude (% of Vmax), frequency (Hz), PWM frequency
    (Hz, used with `pwm=True`)."""

    amplitude: tuple = eqx.field(static=True, default=AMPLITUDE_RANGE)
    frequency: tuple = eqx.field(static=True, default=FREQUENCY_RANGE)
    pwm: tuple = eqx.field(static=True, default=PWM_RANGE)

    def __check_init__(self):
        for name, (lo, hi) in (("amplitude", self.amplitude), ("frequency", self.frequency), ("pwm", self.pwm)):
            if not lo < hi:
                raise ValueError(f"{name} range must have low < high, got {lo}, {hi}")
        if self.amplitude[0] < 0:
            raise ValueError("amplitude range must be >= 0 %")
        if self.frequency[0] <= 0 or self.pwm[0] <= 0:
            raise ValueError("frequency ranges must be > 0 Hz")

    def ranges(self, pwm=False):
        return (self.amplitude, self.frequency) + ((self.pwm,) if pwm else ())


def to_setting(theta, bounds: Bounds, pwm=False):
    """Unconstrained theta -> (amplitude %, frequency Hz[, PWM Hz]) inside the bounds."""
    r = bounds.ranges(pwm)
    return tuple(lo + (hi - lo) * jax.nn.sigmoid(theta[k]) for k, (lo, hi) in enumerate(r))


def to_theta(setting, bounds: Bounds, pwm=False, margin=1e-4):
    """Inverse of `to_setting` (a setting on a bound is moved `margin` inside)."""
    r = bounds.ranges(pwm)
    out = []
    for s, (lo, hi) in zip(setting, r):
        p = np.clip((float(s) - lo) / (hi - lo), margin, 1 - margin)
        out.append(np.log(p / (1 - p)))
    return jnp.asarray(out)


def _terms_vec(valve, proto, cfg, a, f, fp):
    t = loss_terms(valve, proto, cfg, a, f, fp)
    return jnp.stack([t[k] for k in TERMS]), t["ok"]


@eqx.filter_jit
def _row(valves, proto, cfg, amps, f, fp):
    """Loss terms for a row of amplitudes at one frequency (vmap), averaged or
    maximised over nothing: one valve."""
    return jax.vmap(lambda a: _terms_vec(valves, proto, cfg, a, f, fp))(amps)


def dither_map(valve, amplitudes, frequencies, *, cfg: LossConfig | None = None, proto: Protocol | None = None,
               pwm_frequency_hz=None) -> dict:
    """The loss terms on a grid: dict of arrays [n_freq, n_amp] (TERMS, ok),
    plus amplitude_pct, frequency_hz and the wall time (s)."""
    cfg = cfg or LossConfig()
    proto = proto or make_protocol(valve.Vmax, cfg.protocol_scale)
    amps = jnp.asarray(amplitudes, dtype=float)
    fp = None if pwm_frequency_hz is None else jnp.asarray(pwm_frequency_hz, dtype=float)
    t0 = time.perf_counter()
    rows, oks = [], []
    for f in frequencies:
        v, ok = _row(valve, proto, cfg, amps, jnp.asarray(float(f)), fp)
        rows.append(np.asarray(v))
        oks.append(np.asarray(ok))
    vals = np.stack(rows)  # [n_f, n_a, n_terms]
    out = {k: vals[:, :, i] for i, k in enumerate(TERMS)}
    out["ok"] = np.stack(oks)
    out["amplitude_pct"] = np.asarray(amplitudes, dtype=float)
    out["frequency_hz"] = np.asarray(frequencies, dtype=float)
    out["seconds"] = time.perf_counter() - t0
    return out


def _fleet_loss(valves, proto, cfg, setting, robust):
    vals = [loss_terms(v, proto, cfg, *setting) for v in valves]
    L = jnp.stack([v["loss"] for v in vals])
    if robust == "worst":
        obj = jnp.max(L)
    else:
        obj = jnp.mean(L)
    aux = {k: jnp.mean(jnp.stack([v[k] for v in vals])) for k in TERMS if k != "loss"}
    aux["worst"] = jnp.max(L)
    aux["ok"] = jnp.all(jnp.stack([v["ok"] for v in vals]))
    return obj, aux


@eqx.filter_jit
def _value_and_grad(theta, valves, proto, cfg, bounds, pwm, robust):
    """One loss + gradient (forward mode, jacfwd over the 2-3 settings)."""
    def f(th):
        setting = to_setting(th, bounds, pwm)
        if not pwm:
            setting = setting + (None,)
        obj, aux = _fleet_loss(valves, proto, cfg, setting, robust)
        return obj, (obj, aux)

    g, (val, aux) = jax.jacfwd(f, has_aux=True)(theta)
    return val, g, aux


class OptimiseResult(eqx.Module):
    """The optimum and the evidence: setting, loss terms there, every start's
    path (list of [n_iter, n_dims] arrays of settings) and losses, the map,
    counts of loss evaluations (forward solves x phases x valves) and times."""

    amplitude_pct: float
    frequency_hz: float
    pwm_frequency_hz: float | None
    loss: float
    terms: dict
    paths: list
    path_losses: list
    stop_reasons: list
    map: dict
    n_map_evals: int
    n_grad_evals: int
    seconds_map: float
    seconds_refine: float


def optimise(valves, *, bounds: Bounds | None = None, cfg: LossConfig | None = None, pwm=False,
             map_amplitudes=None, map_frequencies=None, n_starts=3, lr=0.25, max_iter=25, rtol=2e-3,
             patience=4, robust="mean", proto=None, pwm_frequency_hz=None) -> OptimiseResult:
    """Minimise the loss over dither amplitude and frequency (and PWM
    frequency with `pwm=True`) for one valve or a list of valves (a fleet, or
    samples of one valve's parameter uncertainty: `robust` = "mean" for the
    expected loss, "worst" for the worst case)."""
    bounds = bounds or Bounds()
    cfg = cfg or LossConfig()
    valves = list(valves) if isinstance(valves, (list, tuple)) else [valves]
    proto = proto or make_protocol(valves[0].Vmax, cfg.protocol_scale)
    if robust not in ("mean", "worst"):
        raise ValueError(f"robust must be 'mean' or 'worst', not {robust!r}")
    (alo, ahi), (flo, fhi) = bounds.amplitude, bounds.frequency
    amps = np.linspace(alo, ahi, 6)[1:] if map_amplitudes is None else np.asarray(map_amplitudes, float)
    freqs = np.linspace(flo, fhi, 7) if map_frequencies is None else np.asarray(map_frequencies, float)
    fp0 = None
    if pwm:
        fp0 = float(np.sqrt(bounds.pwm[0] * bounds.pwm[1])) if pwm_frequency_hz is None else float(pwm_frequency_hz)
    # 1. coarse map (per valve; the fleet objective from the per-valve maps)
    t0 = time.perf_counter()
    maps = [dither_map(v, amps, freqs, cfg=cfg, proto=proto, pwm_frequency_hz=fp0) for v in valves]
    stack = np.stack([m["loss"] for m in maps])
    obj_map = stack.max(0) if robust == "worst" else stack.mean(0)
    obj_map = np.where(np.all(np.stack([m["ok"] for m in maps]), 0), obj_map, np.inf)
    mp = {k: np.mean(np.stack([m[k] for m in maps]), 0) for k in TERMS}
    mp.update(objective=obj_map, amplitude_pct=amps, frequency_hz=freqs,
              ok=np.all(np.stack([m["ok"] for m in maps]), 0))
    seconds_map = time.perf_counter() - t0
    # 2. refine from the best cells
    order = np.argsort(obj_map, axis=None)[:n_starts]
    t1 = time.perf_counter()
    paths, losses, reasons = [], [], []
    best = (np.inf, None, None)
    n_grad = 0
    for flat in order:
        fi, ai = np.unravel_index(flat, obj_map.shape)
        start = (amps[ai], freqs[fi]) + ((fp0,) if pwm else ())
        theta = to_theta(start, bounds, pwm)
        opt = optax.adam(lr)
        state = opt.init(theta)
        path, pl = [], []
        best_here, best_theta, best_aux, stall, reason = np.inf, theta, None, 0, f"max_iter={max_iter}"
        for it in range(max_iter):
            val, g, aux = _value_and_grad(theta, valves, proto, cfg, bounds, pwm, robust)
            n_grad += 1
            val = float(val)
            path.append([float(s) for s in to_setting(theta, bounds, pwm)])
            pl.append(val)
            if not (np.isfinite(val) and bool(aux["ok"])):
                reason = "non-finite loss"
                break
            if val < best_here * (1 - rtol):
                stall = 0
            else:
                stall += 1
            if val < best_here:
                best_here, best_theta, best_aux = val, theta, aux
            if stall >= patience:
                reason = f"no relative improvement > {rtol:g} in {patience} iterations"
                break
            upd, state = opt.update(g, state, theta)
            theta = optax.apply_updates(theta, upd)
        paths.append(np.asarray(path))
        losses.append(np.asarray(pl))
        reasons.append(reason)
        if best_here < best[0]:
            best = (best_here, best_theta, best_aux)
    seconds_refine = time.perf_counter() - t1
    # the best map cell wins if no refinement beat it (never worse than the map)
    fi, ai = np.unravel_index(int(np.argmin(obj_map)), obj_map.shape)
    if best[1] is None or obj_map[fi, ai] < best[0]:
        setting = (amps[ai], freqs[fi]) + ((fp0,) if pwm else ())
        terms = {k: float(mp[k][fi, ai]) for k in TERMS}
        loss_best = float(obj_map[fi, ai])
    else:
        setting = tuple(float(s) for s in to_setting(best[1], bounds, pwm))
        terms = {k: float(v) for k, v in best[2].items() if k != "ok"}
        loss_best = float(best[0])
    n_evals_map = int(np.prod(obj_map.shape)) * len(valves)
    return OptimiseResult(
        amplitude_pct=float(setting[0]), frequency_hz=float(setting[1]),
        pwm_frequency_hz=float(setting[2]) if pwm else None, loss=loss_best, terms=terms,
        paths=paths, path_losses=losses, stop_reasons=reasons, map=mp,
        n_map_evals=n_evals_map, n_grad_evals=n_grad * len(valves),
        seconds_map=seconds_map, seconds_refine=seconds_refine)


def resimulate(valve, amplitude_pct, frequency_hz, pwm_frequency_hz=None, *, cmd=None, fs=4000.0, dt=None):
    """The setting simulated with the core `simulate` (FixedStep RK4) on
    `cmd` (default the full `thesis_sim`); returns (Solution, metrics dict
    with hysteresis_pct, vibration_pct, mean_gap_pct, threshold_pct).
    amplitude 0 and no PWM: no dither (the baseline)."""
    cmd = cmd if cmd is not None else thesis_sim(float(valve.Vmax))
    if amplitude_pct <= 0 and pwm_frequency_hz is None:
        drive, period = VoltageDrive(cmd), None
    else:
        drive = dither_drive(cmd, float(amplitude_pct), float(frequency_hz), pwm_frequency_hz=pwm_frequency_hz,
                             Vmax=float(valve.Vmax))
        period = 1.0 / float(frequency_hz)
        if pwm_frequency_hz is not None:
            period = max(period, 1.0 / float(pwm_frequency_hz))
    if dt is None:
        f_top = max(float(frequency_hz), float(pwm_frequency_hz or 0.0))
        dt = min(1e-4, 1.0 / (f_top * 40))
    sol = simulate(valve, drive, fs=fs, method=FixedStep(dt))
    return sol, metrics.summarize(sol, period)


def valves_from_fit(fit, n=8, seed=0, scale=1.0):
    """`n` valves drawn from a FitResult's parameter uncertainty (Gaussian,
    from stderr and corr, `scale` x stderr), for robust settings. Draws are
    reflected to stay positive."""
    from .params import set_params

    names = list(fit.names)
    mu = np.array([float(fit.values[k]) for k in names])
    sd = np.array([float(fit.stderr[k]) for k in names]) * scale
    corr = np.asarray(fit.corr, dtype=float)
    cov = corr * np.outer(sd, sd)
    rng = np.random.default_rng(seed)
    draws = rng.multivariate_normal(mu, cov + 1e-30 * np.eye(len(mu)), size=n)
    draws = np.abs(draws)
    return [set_params(fit.valve, dict(zip(names, d))) for d in draws]


def rule_check(frequency_hz, chars, margin=0.2) -> dict:
    """Wang (2016) rule: dither away (by > `margin` relative) from the natural
    frequencies and below the cut-off. Returns the individual checks."""
    out = {}
    for key in ("natural_frequency_hz", "natural_frequency_sticking_hz"):
        fn = chars.get(key)
        out[f"away_from_{key}"] = None if fn is None else bool(abs(frequency_hz - fn) > margin * fn)
    for key in ("cutoff_frequency_hz", "cutoff_frequency_sticking_hz", "coil_corner_hz"):
        fc = chars.get(key)
        out[f"below_{key}"] = None if fc is None else bool(frequency_hz < fc)
    out["margin"] = margin
    return out


def resonance_modes(chars) -> tuple:
    """Natural frequencies (Hz) of lightly damped modes (damping ratio < 1/sqrt 2)."""
    out = []
    for fk, zk in (("natural_frequency_hz", "damping_ratio_sliding"),
                   ("natural_frequency_sticking_hz", "damping_ratio_sticking")):
        fn, z = chars.get(fk), chars.get(zk)
        if fn is not None and z is not None and np.isfinite(fn) and z < 1 / np.sqrt(2):
            out.append(float(fn))
    return tuple(out)


def recommend(valve, *, bounds: Bounds | None = None, weight=None, pwm=False, vibration_limit_pct=None,
              quick=False, cfg: LossConfig | None = None, valves=None, robust="mean", **opt_kw) -> tuple:
    """The recommendation for `valve` (or a robust one over `valves`):
    returns (recommendation dict per contract.md, OptimiseResult, extras with
    the before/after Solutions)."""
    bounds = bounds or Bounds()
    chars = characteristics(valve)
    kw = {}
    if weight is not None:
        kw["weight"] = float(weight)
    if vibration_limit_pct is not None:
        kw["vibration_limit_pct"] = float(vibration_limit_pct)
    if quick:
        kw.setdefault("protocol_scale", 0.2)
        kw.setdefault("n_phases", 1)
        opt_kw.setdefault("max_iter", 6)
        opt_kw.setdefault("n_starts", 1)
        opt_kw.setdefault("map_amplitudes", np.linspace(*bounds.amplitude, 4)[1:])
        opt_kw.setdefault("map_frequencies", np.linspace(*bounds.frequency, 4))
    kw["natural_hz"] = resonance_modes(chars)
    kw["f_max_hz"] = max(bounds.frequency[1], bounds.pwm[1] if pwm else 0.0) * 1.05
    if pwm:
        kw["lock"] = "pwm"
    if cfg is None:
        cfg = LossConfig(**kw)
    elif weight is not None and cfg.weight != float(weight):
        raise ValueError("give the weight either in cfg or as weight=, not both")
    fleet = valves if valves is not None else [valve]
    t0 = time.perf_counter()
    res = optimise(fleet, bounds=bounds, cfg=cfg, pwm=pwm, robust=robust, **opt_kw)
    t_opt = time.perf_counter() - t0
    eval_cmd = thesis_sim(float(valve.Vmax), 0.2 if quick else 1.0)
    sol0, base = resimulate(valve, 0.0, 1.0, cmd=eval_cmd)
    sol1, after = resimulate(valve, res.amplitude_pct, res.frequency_hz, res.pwm_frequency_hz, cmd=eval_cmd)
    rec = {
        "amplitude_pct": res.amplitude_pct,
        "frequency_hz": res.frequency_hz,
        "pwm_frequency_hz": res.pwm_frequency_hz,
        "hysteresis_pct": after["hysteresis_pct"],
        "vibration_pct": after["vibration_pct"],
        "baseline_hysteresis_pct": base["hysteresis_pct"],
        "baseline_vibration_pct": base["vibration_pct"],
        "acceptable": bool(after["vibration_pct"] <= cfg.vibration_limit_pct),
        "vibration_limit_pct": cfg.vibration_limit_pct,
        "natural_frequency_hz": chars["natural_frequency_hz"],
        "cutoff_frequency_hz": chars["cutoff_frequency_hz"],
        "characteristics": chars,
        "rule_check": rule_check(res.frequency_hz, chars),
        "evaluation_protocol": f"thesis-sim (scale {0.2 if quick else 1.0:g}), core simulate, FixedStep RK4",
        "loss": {"value": res.loss, "terms": res.terms, "weight": cfg.weight, "w_osc": cfg.w_osc,
                 "w_res": cfg.w_res, "w_limit": cfg.w_limit, "n_phases": cfg.n_phases,
                 "protocol": f"thesis-sim scale {cfg.protocol_scale:g}, dither-locked RK4 "
                             f"({cfg.samples_per_period * cfg.substeps} steps per period)",
                 "natural_hz_penalised": list(cfg.natural_hz)},
        "bounds": {"amplitude_pct": list(bounds.amplitude), "frequency_hz": list(bounds.frequency),
                   "pwm_frequency_hz": list(bounds.pwm) if pwm else None},
        "optimiser": {"method": "coarse map + optax.adam from the best cells", "n_starts": len(res.paths),
                      "stop_reasons": res.stop_reasons, "n_map_evals": res.n_map_evals,
                      "n_grad_evals": res.n_grad_evals, "seconds_map": res.seconds_map,
                      "seconds_refine": res.seconds_refine, "seconds_total": t_opt,
                      "robust": robust if valves is not None else None,
                      "n_valves": len(fleet)},
        "notes": (["with --pwm the loss is not smooth in the PWM and dither frequencies (the two ripples "
                   "beat); the gradient steps are not validated, the coarse map is"] if pwm else []),
        "metrics_after": after,
        "metrics_baseline": base,
    }
    return rec, res, {"before": sol0, "after": sol1, "cfg": cfg}
