"""Gradient-based dither optimisation and recommended settings (replaces the
manual flowchart of thesis section 6.2, both of its branches).

Dither branch (default): keep a high PWM frequency (averaged PWM) and tune
an external sine dither, amplitude (% of Vmax) and frequency (Hz).
PWM branch (`pwm=True`): no external dither; lower the PWM frequency and let
its current ripple be the dither; the PWM frequency (Hz) is the only setting
(loss `loss.pwm_loss_terms`, grid locked to the carrier, averaged over 4
carrier phases by default). Joint sine dither + low-frequency PWM is not
offered: its loss is rough (see `loss.py`).

1. A coarse map of the loss (`loss.py`): over amplitude x frequency (by
   default the thesis Table 3 grid 2-10 % x 50-350 Hz), or over the PWM
   frequency (a 1-D map, default 8 cells over 50-400 Hz).
2. Adam (optax) from the best `n_starts` cells, in unconstrained coordinates
   theta: setting = lo + (hi - lo) sigmoid(theta), so the amplifier bounds
   (default amplitude 0-10 %, frequency 50-350 Hz, PWM 50-400 Hz) can never be
   left. Gradients by forward mode (`jax.jacfwd` over the 2 dither settings,
   `jax.jvp` in the PWM frequency).
3. Stop criterion (documented, tested): a start stops when the best loss has
   not improved by more than `rtol` (relative) for `patience` iterations, or
   after `max_iter` iterations; the best point seen is kept (Adam is not
   monotone). The best start wins.

`recommend` adds the valve characteristics, the rule check, and re-simulates
the recommendation with the core `simulate` on the full `thesis_sim`
protocol (independently of the loss's locked integrator).
"""

import enum
import time
from collections.abc import Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax

from .. import _metrics as metrics
from .._custom_types import ArrayLike, Float
from .._fit.fit import FitResult
from .._jit_cache import dynamic
from .._model.valve import Valve
from .._signals import AbstractSignal
from .._solve.simulate import Solution
from .._drives import FourierPWM, VoltageDrive, pwm_ripple_amplitude
from .._model.params import set_params
from .._signals import thesis_sim
from .._solve.methods import FixedStep
from .._solve.simulate import simulate
from .characteristics import characteristics
from .loss import LossConfig, Protocol, dither_drive, loss_terms, make_protocol, pwm_loss_terms

AMPLITUDE_RANGE = (0.0, 10.0)
FREQUENCY_RANGE = (50.0, 350.0)
PWM_RANGE = (50.0, 400.0)
TERMS = ("loss", "hysteresis", "vibration", "oscillation", "resonance", "limit")
PWM_N_PHASES = 4  # carrier phases of the PWM loss (1 or 2 leave it rough below ~150 Hz: measured)
PWM_DT_MAX_S = 2e-4  # largest locked RK4 step of the PWM loss (it diverges above ~2.7e-4 s: measured)


def pwm_config(pwm_range: tuple[float, float] = PWM_RANGE, **kw) -> LossConfig:
    """The default `LossConfig` of the PWM branch for PWM frequencies in
    `pwm_range` (Hz): lock="pwm", PWM_N_PHASES carrier phases, substeps so
    that the locked step stays <= PWM_DT_MAX_S at the lowest frequency,
    f_max_hz 5 % above the highest.

    **Arguments:**

    - `pwm_range`: the PWM frequencies (Hz), (low, high); default (50, 400).
    - `**kw`: `LossConfig` fields that override these.

    **Returns:** the `LossConfig`.
    """
    lo, hi = (float(x) for x in pwm_range)
    spp = int(kw.get("samples_per_period", 16))
    d = dict(lock="pwm", n_phases=PWM_N_PHASES, f_max_hz=hi * 1.05,
             substeps=max(4, int(np.ceil(1.0 / (lo * spp * PWM_DT_MAX_S)))))
    d.update(kw)
    return LossConfig(**d)


def _check_pwm_cfg(cfg: LossConfig, lo, hi):
    if cfg.f_max_hz < hi:
        raise ValueError(f"cfg.f_max_hz ({cfg.f_max_hz:g} Hz) is below the top PWM frequency ({hi:g} Hz)")
    dt = 1.0 / (lo * cfg.samples_per_period * cfg.substeps)
    if dt > PWM_DT_MAX_S:
        raise ValueError(f"locked RK4 step {dt:.3g} s at {lo:g} Hz exceeds {PWM_DT_MAX_S:g} s: use "
                         "pwm_config(...) or more cfg.substeps")


class Robust(enum.Enum):
    """How a fleet's losses combine into one objective: their mean (the
    expected loss) or their maximum (the worst case).

    **Arguments:** none (an enumeration: `Robust.MEAN`, `Robust.WORST`).
    """

    MEAN = "mean"
    WORST = "worst"


def _robust(robust) -> Robust:
    try:
        return Robust(robust.value if isinstance(robust, Robust) else robust)
    except ValueError:
        raise ValueError(f"robust must be Robust.MEAN or Robust.WORST, not {robust!r}") from None


MAX_FREQUENCY_HZ = 1000.0
"""The highest dither or PWM frequency `Bounds` accepts (Hz)."""


class Bounds(eqx.Module):
    """Amplifier bounds of the settings `optimise` searches.

    **Arguments:**

    - `amplitude`: the sine dither's amplitude range (% of Vmax), default (0, 10).
    - `frequency`: the sine dither's frequency range (Hz), default (50, 350).
    - `pwm`: the PWM frequency range (Hz, the only setting with `pwm=True`), default (50, 400).
    """

    amplitude: tuple[float, float] = eqx.field(static=True, default=AMPLITUDE_RANGE)
    frequency: tuple[float, float] = eqx.field(static=True, default=FREQUENCY_RANGE)
    pwm: tuple[float, float] = eqx.field(static=True, default=PWM_RANGE)

    def __check_init__(self):
        for name, (lo, hi) in (("amplitude", self.amplitude), ("frequency", self.frequency), ("pwm", self.pwm)):
            if not lo < hi:
                raise ValueError(f"{name} range must have low < high, got {lo}, {hi}")
        if self.amplitude[0] < 0 or self.amplitude[1] > 100.0:
            raise ValueError(f"amplitude range must lie within 0-100 % of Vmax (a larger dither exceeds the "
                             f"supply), got {self.amplitude[0]:g}, {self.amplitude[1]:g}")
        if self.frequency[0] <= 0 or self.pwm[0] <= 0:
            raise ValueError("frequency ranges must be > 0 Hz")
        if max(self.frequency[1], self.pwm[1]) > MAX_FREQUENCY_HZ:
            raise ValueError(f"frequency ranges must lie below {MAX_FREQUENCY_HZ:g} Hz (the loss's dither-locked "
                             "grid takes 64 RK4 steps per period: beyond it one evaluation takes minutes; "
                             f"amplifier dither is 50-350 Hz), got up to {max(self.frequency[1], self.pwm[1]):g} Hz")

    def ranges(self, pwm=False):
        """The ranges of the settings: (amplitude, frequency), or (pwm,) with pwm=True."""
        return (self.pwm,) if pwm else (self.amplitude, self.frequency)


def to_setting(theta, bounds: Bounds, pwm=False):
    """Unconstrained theta -> (amplitude %, frequency Hz) inside the bounds,
    or (PWM frequency Hz,) with pwm=True."""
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


def dither_map(valve: Valve, amplitudes: Float[ArrayLike, " n_amp"], frequencies: Float[ArrayLike, " n_freq"], *,
               cfg: LossConfig | None = None, proto: Protocol | None = None,
               pwm_frequency_hz: float | None = None) -> dict:
    """The loss terms on a grid of dither settings.

    **Arguments:**

    - `valve`: the `Valve`.
    - `amplitudes`: dither amplitudes (% of Vmax); `frequencies`: dither frequencies (Hz).
    - `cfg`: the `LossConfig` (default `LossConfig()`); `proto`: the loss protocol
      (default `thesis_sim` at `cfg.protocol_scale`).
    - `pwm_frequency_hz`: a low-frequency PWM carrier (Hz) on top, or None.

    **Returns:** a dict of arrays [n_freq, n_amp] per term (`loss`, `hysteresis`,
    `vibration`, `oscillation`, `resonance`, `limit`, in percentage points) and
    `ok`, plus `amplitude_pct`, `frequency_hz` and the wall time `seconds`.
    """
    cfg = cfg or LossConfig()
    proto = proto or make_protocol(valve.Vmax, cfg.protocol_scale)
    amps = jnp.asarray(amplitudes, dtype=float)
    fp = None if pwm_frequency_hz is None else jnp.asarray(pwm_frequency_hz, dtype=float)
    t0 = time.perf_counter()
    rows, oks = [], []
    dyn = dynamic(valve)  # (its parameters traced: one compilation serves every valve of one structure)
    for f in frequencies:
        v, ok = _row(dyn, proto, cfg, amps, jnp.asarray(float(f)), fp)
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
    if robust is Robust.WORST:
        obj = jnp.max(L)
    else:
        obj = jnp.mean(L)
    aux = {k: jnp.mean(jnp.stack([v[k] for v in vals])) for k in TERMS if k != "loss"}
    aux["worst"] = jnp.max(L)
    aux["ok"] = jnp.all(jnp.stack([v["ok"] for v in vals]))
    return obj, aux


@eqx.filter_jit
def _value_and_grad(theta, valves, proto, cfg, bounds, robust):
    """One dither loss + gradient (forward mode, jacfwd over the 2 settings)."""
    def f(th):
        setting = to_setting(th, bounds) + (None,)
        obj, aux = _fleet_loss(valves, proto, cfg, setting, robust)
        return obj, (obj, aux)

    g, (val, aux) = jax.jacfwd(f, has_aux=True)(theta)
    return val, g, aux


def _pwm_fleet(valves, proto, cfg, fp, robust):
    vals = [pwm_loss_terms(v, proto, cfg, fp) for v in valves]
    L = jnp.stack([v["loss"] for v in vals])
    obj = jnp.max(L) if robust is Robust.WORST else jnp.mean(L)
    terms = jnp.stack([obj] + [jnp.mean(jnp.stack([v[k] for v in vals])) for k in TERMS[1:]] + [jnp.max(L)])
    return terms, jnp.all(jnp.stack([v["ok"] for v in vals]))


@eqx.filter_jit
def _pwm_jvp(valves, proto, cfg, fp, robust):
    """PWM-branch objective and fleet-mean terms at PWM frequency fp (Hz) and
    their derivatives d/dfp (forward mode, one `jax.jvp`): (values, slopes,
    ok), values/slopes ordered as TERMS with "loss" = the objective, then
    the worst valve's loss."""
    fp = jnp.asarray(fp, dtype=float)
    vals, slopes, ok = jax.jvp(lambda x: _pwm_fleet(valves, proto, cfg, x, robust), (fp,), (jnp.ones_like(fp),),
                               has_aux=True)
    return vals, slopes, ok


def pwm_value_and_grad(valves, pwm_frequency_hz, *, cfg: LossConfig | None = None, proto: Protocol | None = None,
                       robust: Robust = Robust.MEAN) -> tuple:
    """The PWM-branch loss at `pwm_frequency_hz` (Hz) for a valve or a list of
    valves and its derivatives in the PWM frequency (per Hz), by forward-mode
    AD: (terms dict, d terms / d f_pwm dict, ok). Keys as TERMS plus
    "worst"; "loss" is the fleet objective (mean or worst over valves)."""
    robust = _robust(robust)
    fp = float(pwm_frequency_hz)
    cfg = cfg or pwm_config((min(fp, PWM_RANGE[0]), max(fp, PWM_RANGE[1])))
    valves = list(valves) if isinstance(valves, (list, tuple)) else [valves]
    proto = proto or make_protocol(valves[0].Vmax, cfg.protocol_scale)
    if fp <= 0:
        raise ValueError(f"PWM frequency must be > 0 Hz, got {fp:g}")
    _check_pwm_cfg(cfg, fp, fp)
    v, g, ok = _pwm_jvp(dynamic(valves), proto, cfg, jnp.asarray(fp, dtype=jnp.float64), robust)
    keys = TERMS + ("worst",)
    v, g = np.asarray(v), np.asarray(g)
    return {k: float(v[i]) for i, k in enumerate(keys)}, {k: float(g[i]) for i, k in enumerate(keys)}, bool(ok)


def pwm_map(valves: Valve | Sequence[Valve], pwm_frequencies: Float[ArrayLike, " n"], *,
            cfg: LossConfig | None = None, proto: Protocol | None = None, robust: Robust = Robust.MEAN) -> dict:
    """The PWM-branch loss terms on a 1-D grid of PWM frequencies. Each cell
    is one forward-mode evaluation (value and slope).

    **Arguments:**

    - `valves`: a `Valve` or a fleet.
    - `pwm_frequencies`: the PWM frequencies (Hz).
    - `cfg`: the `LossConfig` (default `pwm_config` over the grid and PWM_RANGE).
    - `proto`: the loss protocol (default `thesis_sim` at `cfg.protocol_scale`).
    - `robust`: `Robust.MEAN` or `Robust.WORST` over the fleet.

    **Returns:** a dict of arrays [n] (the terms, % points: loss,
    hysteresis, vibration, oscillation, resonance, limit, worst; "objective";
    "gradient" = d objective / d f_pwm in 1/Hz; ok), `pwm_frequency_hz` and
    the wall time (s).
    """
    robust = _robust(robust)
    fps = np.asarray(pwm_frequencies, dtype=float)
    cfg = cfg or pwm_config((min(fps.min(), PWM_RANGE[0]), max(fps.max(), PWM_RANGE[1])))
    valves = list(valves) if isinstance(valves, (list, tuple)) else [valves]
    proto = proto or make_protocol(valves[0].Vmax, cfg.protocol_scale)
    t0 = time.perf_counter()
    rows, grads, oks = [], [], []
    for fp in fps:
        v, g, ok = pwm_value_and_grad(valves, fp, cfg=cfg, proto=proto, robust=robust)
        rows.append(v)
        grads.append(g["loss"])
        oks.append(ok)
    out = {k: np.array([r[k] for r in rows]) for k in TERMS + ("worst",)}
    out["ok"] = np.array(oks, dtype=bool)
    out["objective"] = np.where(out["ok"], out["loss"], np.inf)
    out["gradient"] = np.array(grads)
    out["pwm_frequency_hz"] = fps
    out["seconds"] = time.perf_counter() - t0
    return out


def _adam(theta, vg, to_s, lr, max_iter, rtol, patience):
    """Adam from theta with the documented stop criterion; vg(theta) ->
    (value, grad, aux). Returns (path, losses, reason, best value, theta, aux,
    number of gradient evaluations)."""
    opt = optax.adam(lr)
    state = opt.init(theta)
    path, pl = [], []
    best_here, best_theta, best_aux, stall, reason = np.inf, theta, None, 0, f"max_iter={max_iter}"
    n = 0
    for it in range(max_iter):
        val, g, aux = vg(theta)
        n += 1
        val = float(val)
        path.append([float(x) for x in to_s(theta)])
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
    return np.asarray(path), np.asarray(pl), reason, best_here, best_theta, best_aux, n


class OptimiseResult(eqx.Module):
    """The optimum and the evidence. In mode "pwm" amplitude_pct is 0 (no
    sine dither) and frequency_hz = pwm_frequency_hz (the ripple frequency).

    **Arguments:**

    - `amplitude_pct`: the best dither amplitude (% of Vmax).
    - `frequency_hz`: the best dither (or ripple) frequency (Hz).
    - `pwm_frequency_hz`: the best PWM frequency (Hz), or None in mode "dither".
    - `loss`, `terms`: the loss and its terms there (percentage points).
    - `paths`: every start's path, [n_iter, n_dims] arrays of settings
      ((amplitude, frequency), or (PWM frequency,) in mode "pwm").
    - `path_losses`: the losses along each path; `stop_reasons`: why each start stopped.
    - `map`: the coarse map (`dither_map` / `pwm_map`).
    - `n_map_evals`, `n_grad_evals`: loss evaluations (valves x evaluations).
    - `seconds_map`, `seconds_refine`: wall times (s).
    - `mode`: "dither" or "pwm".
    """

    amplitude_pct: float
    frequency_hz: float
    pwm_frequency_hz: float | None
    loss: float
    terms: dict[str, float]
    paths: list[Float[np.ndarray, "n_iter n_dims"]]
    path_losses: list[Float[np.ndarray, " n_iter"]]
    stop_reasons: list[str]
    map: dict
    n_map_evals: int
    n_grad_evals: int
    seconds_map: float
    seconds_refine: float
    mode: str = "dither"



def _refine(starts, vg, to_set, lr, max_iter, rtol, patience):
    """Run `_adam` from each start; returns (paths, losses, stop reasons,
    gradient evaluations, (best loss, best theta, its aux))."""
    paths, losses, reasons = [], [], []
    best = (np.inf, None, None)
    n_grad = 0
    for theta in starts:
        path, pl, reason, best_here, best_theta, best_aux, n = _adam(
            theta, vg, to_set, lr, max_iter, rtol, patience)
        n_grad += n
        paths.append(path)
        losses.append(pl)
        reasons.append(reason)
        if best_here < best[0]:
            best = (best_here, best_theta, best_aux)
    return paths, losses, reasons, n_grad, best

def optimise(valves: Valve | Sequence[Valve], *, bounds: Bounds | None = None, cfg: LossConfig | None = None,
             pwm: bool = False, map_amplitudes: Float[ArrayLike, " n_amp"] | None = None,
             map_frequencies: Float[ArrayLike, " n_freq"] | None = None,
             map_pwm_frequencies: Float[ArrayLike, " n_pwm"] | None = None, n_starts: int = 3, lr: float = 0.25,
             max_iter: int = 25, rtol: float = 2e-3, patience: int = 4, robust: Robust = Robust.MEAN,
             proto: Protocol | None = None) -> OptimiseResult:
    """Minimise the dither loss (hysteresis + w vibration + penalties, `loss.py`)
    for one valve or a fleet: a coarse map, then Adam (optax) from its best cells.

    **Arguments:**

    - `valves`: a `Valve`, or a list (a fleet, or draws of one valve's
      parameter uncertainty, `valves_from_fit`).
    - `bounds`: the amplifier's `Bounds` (amplitude % of Vmax, frequency Hz, PWM Hz).
    - `cfg`: the `LossConfig` (default `LossConfig()`, or `pwm_config(bounds.pwm)` with `pwm`).
    - `pwm`: False for the dither branch (sine dither amplitude and frequency),
      True for the PWM branch (the PWM frequency alone, no sine dither; thesis 6.2).
    - `map_amplitudes`, `map_frequencies`, `map_pwm_frequencies`: the map's cells.
    - `n_starts`: refinements from the best cells; `lr`: Adam's step;
      `max_iter`, `rtol`, `patience`: a start stops when the best loss has not
      improved by more than `rtol` (relative) for `patience` iterations, or after `max_iter`.
    - `robust`: `Robust.MEAN` (expected loss over the valves) or `Robust.WORST` (worst case).
    - `proto`: the loss protocol (default `thesis_sim` at `cfg.protocol_scale`).

    **Returns:** an `OptimiseResult`: the best setting found (the best map cell
    when no refinement beats it), its loss terms, every start's path and the map.
    """
    bounds = bounds or Bounds()
    valves = list(valves) if isinstance(valves, (list, tuple)) else [valves]
    robust = _robust(robust)
    if pwm:
        return _optimise_pwm(valves, bounds, cfg, map_pwm_frequencies, n_starts, lr, max_iter, rtol, patience,
                             robust, proto)
    cfg = cfg or LossConfig()
    proto = proto or make_protocol(valves[0].Vmax, cfg.protocol_scale)
    (alo, ahi), (flo, fhi) = bounds.amplitude, bounds.frequency
    amps = np.linspace(alo, ahi, 6)[1:] if map_amplitudes is None else np.asarray(map_amplitudes, float)
    freqs = np.linspace(flo, fhi, 7) if map_frequencies is None else np.asarray(map_frequencies, float)
    # 1. coarse map (per valve; the fleet objective from the per-valve maps)
    t0 = time.perf_counter()
    maps = [dither_map(v, amps, freqs, cfg=cfg, proto=proto) for v in valves]
    stack = np.stack([m["loss"] for m in maps])
    obj_map = stack.max(0) if robust is Robust.WORST else stack.mean(0)
    obj_map = np.where(np.all(np.stack([m["ok"] for m in maps]), 0), obj_map, np.inf)
    mp = {k: np.mean(np.stack([m[k] for m in maps]), 0) for k in TERMS}
    mp.update(objective=obj_map, amplitude_pct=amps, frequency_hz=freqs,
              ok=np.all(np.stack([m["ok"] for m in maps]), 0))
    seconds_map = time.perf_counter() - t0
    # 2. refine from the best cells
    order = np.argsort(obj_map, axis=None)[:n_starts]
    t1 = time.perf_counter()

    dyn = dynamic(valves)

    def vg(th):
        return _value_and_grad(th, dyn, proto, cfg, bounds, robust)

    starts = [to_theta((amps[ai], freqs[fi]), bounds)
              for fi, ai in (np.unravel_index(flat, obj_map.shape) for flat in order)]
    paths, losses, reasons, n_grad, best = _refine(
        starts, vg, lambda th: to_setting(th, bounds), lr, max_iter, rtol, patience)
    seconds_refine = time.perf_counter() - t1
    # the best map cell wins if no refinement beat it (never worse than the map)
    fi, ai = np.unravel_index(int(np.argmin(obj_map)), obj_map.shape)
    if best[1] is None or obj_map[fi, ai] < best[0]:
        setting = (amps[ai], freqs[fi])
        terms = {k: float(mp[k][fi, ai]) for k in TERMS}
        loss_best = float(obj_map[fi, ai])
    else:
        setting = tuple(float(s) for s in to_setting(best[1], bounds))
        terms = {k: float(v) for k, v in best[2].items() if k != "ok"}
        loss_best = float(best[0])
    n_evals_map = int(np.prod(obj_map.shape)) * len(valves)
    return OptimiseResult(
        amplitude_pct=float(setting[0]), frequency_hz=float(setting[1]),
        pwm_frequency_hz=None, loss=loss_best, terms=terms,
        paths=paths, path_losses=losses, stop_reasons=reasons, map=mp,
        n_map_evals=n_evals_map, n_grad_evals=n_grad * len(valves),
        seconds_map=seconds_map, seconds_refine=seconds_refine, mode="dither")


def _optimise_pwm(valves, bounds, cfg, map_pwm_frequencies, n_starts, lr, max_iter, rtol, patience, robust,
                  proto):
    """The PWM branch of `optimise`: 1-D map over the PWM frequency, then Adam
    in theta = logit((f_pwm - lo) / (hi - lo)) from the best cells."""
    cfg = cfg or pwm_config(bounds.pwm)
    lo, hi = bounds.pwm
    _check_pwm_cfg(cfg, lo, hi)
    proto = proto or make_protocol(valves[0].Vmax, cfg.protocol_scale)
    # cell centres (a start on a bound would sit where the sigmoid is flat)
    fps = lo + (hi - lo) * (np.arange(8) + 0.5) / 8 if map_pwm_frequencies is None else \
        np.asarray(map_pwm_frequencies, float)
    if np.any(fps < lo) or np.any(fps > hi):
        raise ValueError(f"map PWM frequencies must lie in the PWM range {lo:g}-{hi:g} Hz")
    mp = pwm_map(valves, fps, cfg=cfg, proto=proto, robust=robust)
    seconds_map = mp["seconds"]
    obj_map = mp["objective"]
    keys = TERMS + ("worst",)

    dyn = dynamic(valves)

    def vg(th):
        s = jax.nn.sigmoid(th)
        fp = lo + (hi - lo) * s
        v, g, ok = _pwm_jvp(dyn, proto, cfg, fp[0], robust)
        aux = {k: v[i] for i, k in enumerate(keys) if k != "loss"}
        aux["ok"] = ok
        return v[0], g[0] * (hi - lo) * s * (1 - s), aux

    order = np.argsort(obj_map)[:n_starts]
    t1 = time.perf_counter()
    starts = [to_theta((fps[k],), bounds, pwm=True) for k in order]
    paths, losses, reasons, n_grad, best = _refine(
        starts, vg, lambda th: to_setting(th, bounds, pwm=True), lr, max_iter, rtol, patience)
    seconds_refine = time.perf_counter() - t1
    k = int(np.argmin(obj_map))
    if best[1] is None or obj_map[k] < best[0]:
        fp = float(fps[k])
        terms = {t: float(mp[t][k]) for t in TERMS}
        loss_best = float(obj_map[k])
    else:
        fp = float(to_setting(best[1], bounds, pwm=True)[0])
        terms = {t: float(v) for t, v in best[2].items() if t not in ("ok", "worst")}
        terms["loss"] = float(best[0])
        loss_best = float(best[0])
    return OptimiseResult(
        amplitude_pct=0.0, frequency_hz=fp, pwm_frequency_hz=fp, loss=loss_best, terms=terms,
        paths=paths, path_losses=losses, stop_reasons=reasons, map=mp,
        n_map_evals=len(fps) * len(valves), n_grad_evals=n_grad * len(valves),
        seconds_map=seconds_map, seconds_refine=seconds_refine, mode="pwm")


def resimulate(valve: Valve, amplitude_pct: float, frequency_hz: float, pwm_frequency_hz: float | None = None, *,
               cmd: AbstractSignal | None = None, fs: float = 4000.0,
               dt: float | None = None) -> tuple[Solution, dict[str, float]]:
    """A dither setting simulated with the core `simulate` (fixed-step RK4).

    **Arguments:** `valve`; `amplitude_pct` (% of Vmax; 0 with no PWM: no dither,
    the baseline); `frequency_hz` (Hz); `pwm_frequency_hz` (a low-frequency PWM
    carrier, Hz, or None); `cmd` (default the full `thesis_sim`); `fs` (output
    rate, Hz); `dt` (RK4 step, s; default min(1e-4, 1/(40 f))).

    **Returns:** `(Solution, metrics)` with `hysteresis_pct`, `vibration_pct`,
    `mean_gap_pct`, `threshold_pct` (% of the output span).
    """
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


def ramp_vibration_pct(ts, u_cmd, y, period, lo=0.05, hi=0.95):
    """RMS of y minus its moving average over one `period` (s) while the
    command ramps between lo and hi of its range, % of the output span: the
    vibration of the PWM branch (the PWM has no ripple at duty 0 or 1, i.e.
    in the holds of `thesis_sim`)."""
    ts, u, y = np.asarray(ts), np.asarray(u_cmd, dtype=float), np.asarray(y)
    ya = np.asarray(metrics.period_average(ts, y, period))
    rising, falling, _ = metrics.segments(u)
    umin, span_u = u.min(), np.ptp(u)
    m = (rising | falling) & (u >= umin + lo * span_u) & (u <= umin + hi * span_u)
    if not m.any():
        raise ValueError("the command has no ramp: cannot measure the ramp vibration")
    return float(100.0 * np.sqrt(np.mean((y - ya)[m] ** 2) + 1e-30) / np.ptp(ya))


def resimulate_pwm(valve: Valve, pwm_frequency_hz: float, *, cmd: AbstractSignal | None = None, fs: float = 4000.0,
                   dt: float | None = None, n_harmonics: int = 12) -> tuple[Solution, dict[str, float]]:
    """The PWM-branch setting simulated with the core `simulate`: no sine
    dither, `FourierPWM` at pwm_frequency_hz, fixed-step RK4.

    **Arguments:**

    - `valve`: the model.
    - `pwm_frequency_hz`: the PWM frequency f (Hz).
    - `cmd`: the command (V), default the full `thesis_sim`.
    - `fs`: the output rate (Hz), default 4000.
    - `dt`: the RK4 step (s), default min(1e-4, 1/(6 f n_harmonics)).
    - `n_harmonics`: the `FourierPWM` harmonics, default 12.

    **Returns:** `(Solution, metrics)`: the metrics as `resimulate`'s (% of the
    output span) with `vibration_pct` = `ramp_vibration_pct` (over the ramps)
    and `hold_vibration_pct` = `vibration_pct` of the whole run.
    """
    cmd = cmd if cmd is not None else thesis_sim(float(valve.Vmax))
    fp = float(pwm_frequency_hz)
    drive = VoltageDrive(cmd, None, FourierPWM(Vsupply=float(valve.Vmax), frequency_hz=fp, n_harmonics=n_harmonics))
    if dt is None:
        dt = min(1e-4, 1.0 / (6.0 * fp * n_harmonics))
    sol = simulate(valve, drive, fs=fs, method=FixedStep(dt))
    m = metrics.summarize(sol, 1.0 / fp)
    m["hold_vibration_pct"] = m["vibration_pct"]
    m["vibration_pct"] = ramp_vibration_pct(sol.ts, sol.u_cmd, sol.q, 1.0 / fp)
    return sol, m


def valves_from_fit(fit: FitResult, n: int = 8, seed: int = 0, scale: float = 1.0) -> list[Valve]:
    """Valves drawn from a fit's parameter uncertainty, for robust settings.

    **Arguments:** `fit` (a `FitResult`); `n` draws; `seed`; `scale` (times the
    standard errors). Draws are Gaussian (stderr and correlation) and reflected
    to stay positive.

    **Returns:** a list of `n` valves.
    """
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


def recommend(valve: Valve, *, bounds: Bounds | None = None, weight: float | None = None, pwm: bool = False,
              vibration_limit_pct: float | None = None, quick: bool = False, cfg: LossConfig | None = None,
              valves: Sequence[Valve] | None = None, robust: Robust = Robust.MEAN, **opt_kw) -> tuple:
    """The recommended amplifier setting for `valve`, with the evidence behind it
    (contract.md, `recommendation.json`).

    **Arguments:**

    - `valve`: the `Valve` (e.g. `FitResult.valve`).
    - `bounds`: the amplifier's `Bounds`.
    - `weight`: w, % hysteresis per % vibration in the loss (default `LossConfig`'s).
    - `pwm`: the PWM branch (no sine dither; the PWM frequency is the setting).
    - `vibration_limit_pct`: the acceptability limit (% RMS of the output span).
    - `quick`: a short protocol and a small map (tests, the demo's --quick).
    - `cfg`: a full `LossConfig` instead of `weight` / `vibration_limit_pct`.
    - `valves`, `robust`: a robust setting over these valves (`Robust.MEAN` or `Robust.WORST`).
    - `**opt_kw`: passed to `optimise`.

    **Returns:** `(recommendation, OptimiseResult, extras)`: the recommendation
    dict (`amplitude_pct`, `frequency_hz`, `hysteresis_pct`, `vibration_pct`,
    `baseline_hysteresis_pct`, `natural_frequency_hz`, `cutoff_frequency_hz`,
    the rule check, the loss and optimiser details), the optimiser's result,
    and the before/after `Solution`s of the re-simulation with the core
    `simulate` on `thesis_sim` (independently of the loss's locked integrator).
    In the PWM branch `amplitude_pct` is 0, `frequency_hz` is the PWM frequency
    and `vibration_pct` is the ripple over the ramps (the holds of thesis-sim
    are at duty 0 and 1, where PWM has no ripple).
    """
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
        if pwm:
            lo, hi = bounds.pwm
            opt_kw.setdefault("map_pwm_frequencies", lo + (hi - lo) * (np.arange(4) + 0.5) / 4)
        else:
            opt_kw.setdefault("map_amplitudes", np.linspace(*bounds.amplitude, 4)[1:])
            opt_kw.setdefault("map_frequencies", np.linspace(*bounds.frequency, 4))
    kw["natural_hz"] = resonance_modes(chars)
    if pwm:
        make_cfg = lambda **k: pwm_config(bounds.pwm, **k)  # noqa: E731
    else:
        kw["f_max_hz"] = bounds.frequency[1] * 1.05
        make_cfg = LossConfig
    if cfg is None:
        cfg = make_cfg(**kw)
    elif weight is not None and cfg.weight != float(weight):
        raise ValueError("give the weight either in cfg or as weight=, not both")
    fleet = valves if valves is not None else [valve]
    t0 = time.perf_counter()
    res = optimise(fleet, bounds=bounds, cfg=cfg, pwm=pwm, robust=robust, **opt_kw)
    t_opt = time.perf_counter() - t0
    scale = 0.2 if quick else 1.0
    eval_cmd = thesis_sim(float(valve.Vmax), scale)
    sol0, base = resimulate(valve, 0.0, 1.0, cmd=eval_cmd)
    if pwm:
        sol1, after = resimulate_pwm(valve, res.pwm_frequency_hz, cmd=eval_cmd)
        base = dict(base, hold_vibration_pct=base["vibration_pct"],
                    vibration_pct=ramp_vibration_pct(sol0.ts, sol0.u_cmd, sol0.q, 1.0 / res.pwm_frequency_hz))
        evaluation = (f"thesis-sim (scale {scale:g}), core simulate, FixedStep RK4, FourierPWM "
                      f"{res.pwm_frequency_hz:.1f} Hz ({12} harmonics), no sine dither; vibration over the ramps")
        loss_protocol = (f"thesis-sim scale {cfg.protocol_scale:g}, PWM-locked RK4 "
                         f"({cfg.samples_per_period * cfg.substeps} steps per PWM period), vibration over the ramps")
    else:
        sol1, after = resimulate(valve, res.amplitude_pct, res.frequency_hz, cmd=eval_cmd)
        evaluation = f"thesis-sim (scale {scale:g}), core simulate, FixedStep RK4"
        loss_protocol = (f"thesis-sim scale {cfg.protocol_scale:g}, dither-locked RK4 "
                         f"({cfg.samples_per_period * cfg.substeps} steps per period)")
    rec = {
        "mode": "pwm" if pwm else "dither",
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
        "evaluation_protocol": evaluation,
        "loss": {"value": res.loss, "terms": res.terms, "weight": cfg.weight, "w_osc": cfg.w_osc,
                 "w_res": cfg.w_res, "w_limit": cfg.w_limit, "n_phases": cfg.n_phases,
                 "protocol": loss_protocol, "natural_hz_penalised": list(cfg.natural_hz)},
        "bounds": ({"pwm_frequency_hz": list(bounds.pwm)} if pwm else
                   {"amplitude_pct": list(bounds.amplitude), "frequency_hz": list(bounds.frequency)}),
        "optimiser": {"method": "coarse map + optax.adam from the best cells", "n_starts": len(res.paths),
                      "stop_reasons": res.stop_reasons, "n_map_evals": res.n_map_evals,
                      "n_grad_evals": res.n_grad_evals, "seconds_map": res.seconds_map,
                      "seconds_refine": res.seconds_refine, "seconds_total": t_opt,
                      "robust": _robust(robust).value if valves is not None else None,
                      "n_valves": len(fleet)},
        "notes": [],
        "metrics_after": after,
        "metrics_baseline": base,
    }
    if pwm:
        rec["hold_vibration_pct"] = after["hold_vibration_pct"]
        rec["pwm_ripple_current_ma"] = 1e3 * float(pwm_ripple_amplitude(0.5, res.pwm_frequency_hz, float(valve.R),
                                                                       float(valve.L), float(valve.Vmax)))
        rec["notes"] = ["PWM branch (thesis 6.2): no external dither (amplitude_pct = 0); frequency_hz is the "
                        "PWM frequency; vibration_pct is the RMS ripple over the ramps (5-95 % of the command); "
                        "pwm_ripple_current_ma is the peak-to-peak coil-current ripple at duty 0.5 (RL formula)"]
    return rec, res, {"before": sol0, "after": sol1, "cfg": cfg}
