"""The dither loss: hysteresis + w * vibration (+ resonance and limit penalties),
smooth and differentiable in dither amplitude and frequency (`loss_terms`), or
in the PWM frequency alone (`pwm_loss_terms`, thesis 6.2 second branch).

Why a dedicated, dither-locked integration. With the core's fixed step
(RK4, dt = 1e-4 s) the loss is smooth in frequency on the scale of 0.01-10
Hz, but its derivative by automatic differentiation is not that slope (not even
its sign: `benchmarks/results/optimise_gradients.md`). The cause is the time grid: the spool velocity
crosses zero twice per dither period, the smoothed |v| of LuGre has its
kink there (eps_v = 1e-9 m/s, far below what one step resolves), and the
step error at each crossing depends on where the crossing falls inside its
step. Changing f moves the k-th crossing by ~t_k/f, so the discrete loss is
a fine saw-tooth in f (period ~1e-3 Hz) whose local slope, summed over
thousands of crossings, is systematically off; longer runs make it worse.
Averaging over dither phases does not remove it. Here the time grid is instead locked to the dither:
`samples_per_period * substeps` RK4 steps per dither period, so every
crossing falls at the same place in its step whatever f is, and the loss is
smooth in f down to the finest scale (AD = central differences, tested).
The reported numbers are re-simulated with the core `simulate`.

PWM branch (`pwm_loss_terms`): no sine dither; the low-frequency PWM
carrier (`FourierPWM`) is the only ripple and the grid is locked to it
(`lock="pwm"`), so the loss is smooth in the PWM frequency the same way
(AD = central differences, tested; tabulated in `benchmarks/results/optimise_gradients.md`). Its `vibration` is measured over the ramps (5-95 %
of the command range) instead of the holds: on `thesis_sim` the holds are
at 0 V and Vmax, i.e. duty 0 and 1, where PWM has no ripple at all.

Limitation (not fixed): with sine dither AND low-frequency PWM both on
(`loss_terms(..., pwm_frequency_hz=...)`), the two ripples beat (the pattern
drifts as either frequency moves), and no single lock makes the loss smooth:
AD matches differences over small steps only (`benchmarks/results/optimise_gradients.md`). That joint mode is therefore not offered by
the optimiser; only maps (`dither_map(..., pwm_frequency_hz=...)`) use it.

The output is averaged over exactly one dither period (a trapezoid over
`samples_per_period` samples: exact for the ripple's harmonics), the rising
and falling branches are read at the times the ramp passes 5-95 % of the
command range, and the holds are weighted by smooth windows in time, so all
terms are smooth in f. The loss is also averaged over `n_phases` equally
spaced dither phases (the engineer cannot choose the phase at a reversal;
the expectation over it is what matters).

Terms (percentage points): `hysteresis` (softmax-smoothed largest gap, as
`metrics.hysteresis_smooth`), `vibration` (RMS ripple during the holds, %
of span, as `metrics.vibration_pct`), `oscillation` (RMS ripple over the
whole run, ramps included: the spool's oscillation amplitude, since Q = Kq x;
weight `w_osc`, 0 by default), `resonance` (sum over the linearisation's
lightly damped modes of exp(-((f - f_n)/(width f_n))^2 / 2), weight `w_res`:
the rule "dither away from the natural frequency" for resonances the ramp
does not excite) and `limit` (w_limit relu(vib - 0.9 limit)^2 / limit^2, a
soft barrier keeping the recommendation acceptable).

loss = hysteresis + w vibration + w_osc oscillation + w_res resonance + limit.
"""

import functools
import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .. import _metrics as metrics
from .._custom_types import Array, Bool, Float, RealScalarLike
from .._drives import AbstractPWM, FourierPWM, SineDither, VoltageDrive
from .._model.valve import Valve
from .._signals import PiecewiseLinear, thesis_sim
from .._solve.methods import STEP_POLICY
from .._solve.rk4 import simulate_locked

DEFAULT_WEIGHT = 10.0
DEFAULT_VIBRATION_LIMIT_PCT = 0.1


class LossConfig(eqx.Module):
    """How the loss is computed (all fields static).

    **Arguments:**

    - `weight`: w (% hysteresis per % vibration).
    - `vibration_limit_pct`: the acceptability limit (% RMS).
    - `w_limit`: the weight of the barrier, which starts at
      `barrier_fraction` * limit (a margin for the difference between the
      loss protocol and the full evaluation protocol).
    - `w_osc`, `w_res`, `res_width`: the oscillation and resonance terms (module docstring).
    - `natural_hz`: natural frequencies (Hz) of lightly damped modes for the resonance term.
    - `protocol_scale`: the `thesis_sim` scale of the loss protocol.
    - `n_phases`: the dither phases averaged.
    - `tau`: the softmax temperature (percentage points).
    - `samples_per_period`, `substeps`: the locked grid (RK4 steps per period = their product).
    - `f_max_hz`: the highest locked frequency (Hz; sizes the output buffer).
    - `lock`: "dither" (grid locked to the dither) or "pwm" (to the PWM carrier).
    """

    weight: float = eqx.field(static=True, default=DEFAULT_WEIGHT)
    vibration_limit_pct: float = eqx.field(static=True, default=DEFAULT_VIBRATION_LIMIT_PCT)
    w_limit: float = eqx.field(static=True, default=1000.0)
    barrier_fraction: float = eqx.field(static=True, default=0.9)
    w_osc: float = eqx.field(static=True, default=0.0)
    w_res: float = eqx.field(static=True, default=2.0)
    res_width: float = eqx.field(static=True, default=0.1)
    natural_hz: tuple[float, ...] = eqx.field(static=True, default=())
    protocol_scale: float = eqx.field(static=True, default=0.4)
    n_phases: int = eqx.field(static=True, default=2)
    tau: float = eqx.field(static=True, default=0.25)
    samples_per_period: int = eqx.field(static=True, default=16)
    substeps: int = eqx.field(static=True, default=4)
    f_max_hz: float = eqx.field(static=True, default=400.0)
    lock: str = eqx.field(static=True, default="dither")


class Protocol:
    """A ramp protocol read for the loss: the command, its end time (s), the
    times (s) at which the rising and the falling ramp pass each point of the
    5-95 % command grid, and the hold intervals (s). Concrete numpy data, not
    a PyTree: jitted functions take it as a static argument (hashed by id)."""

    def __init__(self, cmd: PiecewiseLinear, lo=0.05, hi=0.95, n=181):
        times = np.asarray(cmd.times, dtype=float)
        vals = np.asarray(cmd.values, dtype=float)
        dv = np.diff(vals)
        dt = np.diff(times)
        rise = [k for k in range(len(dv)) if dv[k] > 0 and dt[k] > 0]
        fall = [k for k in range(len(dv)) if dv[k] < 0 and dt[k] > 0]
        if len(rise) != 1 or len(fall) != 1:
            raise ValueError("the loss protocol must have exactly one rising and one falling ramp "
                             f"(got {len(rise)} and {len(fall)})")
        r, f = rise[0], fall[0]
        umin, umax = float(vals.min()), float(vals.max())
        self.grid = umin + (umax - umin) * np.linspace(lo, hi, n)
        self.t_up = np.interp(self.grid, vals[r:r + 2], times[r:r + 2])
        self.t_down = np.interp(self.grid, vals[f:f + 2][::-1], times[f:f + 2][::-1])
        self.holds = tuple((float(times[k]), float(times[k + 1])) for k in range(len(dv))
                           if dv[k] == 0 and dt[k] > 0)
        self.cmd = cmd
        self.t1 = float(times[-1])


def make_protocol(Vmax=12.0, scale=0.4) -> Protocol:
    """The default loss protocol: `thesis_sim(Vmax, scale)`. Cached, so that
    repeated calls reuse one object and jitted functions (which hash a
    Protocol by identity) are not recompiled."""
    return _cached_protocol(float(Vmax), float(scale))


@functools.lru_cache(maxsize=16)
def _cached_protocol(Vmax, scale):
    return Protocol(thesis_sim(Vmax, scale))


def dither_drive(cmd, amplitude_pct, frequency_hz, *, phase=0.0, pwm_frequency_hz=None, Vmax=12.0):
    """VoltageDrive with sine dither and, if pwm_frequency_hz is given,
    low-frequency PWM (`FourierPWM`) instead of averaged PWM."""
    d = SineDither(amplitude_pct, frequency_hz, Vmax, phase)
    if pwm_frequency_hz is None:
        return VoltageDrive(cmd, d)
    return VoltageDrive(cmd, d, FourierPWM(Vsupply=Vmax, frequency_hz=pwm_frequency_hz))


class PhasedPWM(AbstractPWM):
    """A `FourierPWM` whose carrier starts at `phase` (rad): u(t) =
    pwm(t + phase / (2 pi f), u_mean). Used to average the PWM loss over
    carrier phases; phase 0 is the core `FourierPWM` itself."""

    pwm: FourierPWM = FourierPWM()
    phase: float = 0.0

    def __call__(self, t, u_mean):
        return self.pwm(t + self.phase / (2 * jnp.pi * self.pwm.frequency_hz), u_mean)


def pwm_drive(cmd, pwm_frequency_hz, *, phase=0.0, Vmax=12.0, n_harmonics=12):
    """VoltageDrive with no sine dither and low-frequency PWM (`FourierPWM`,
    carrier phase `phase` rad): the PWM current ripple is the dither."""
    pwm = FourierPWM(Vsupply=Vmax, frequency_hz=pwm_frequency_hz, n_harmonics=n_harmonics)
    return VoltageDrive(cmd, None, PhasedPWM(Vsupply=Vmax, pwm=pwm, phase=phase))


EDGE_S = 1e-3


def _window(t, a, b, s=EDGE_S):
    """Smooth indicator of a <= t <= b (edges of width s seconds)."""
    return jax.nn.sigmoid((t - a) / s) * jax.nn.sigmoid((b - t) / s)


def n_out_max(proto: Protocol, cfg: LossConfig) -> int:
    return int(math.ceil(proto.t1 * cfg.f_max_hz * cfg.samples_per_period)) + 2


def _phase_terms(ts, q, qa, n, proto: Protocol, cfg: LossConfig, period, windows):
    """(hysteresis, vibration, oscillation) of one locked run: q the output,
    qa its period average, n the last valid sample, `windows` the (start,
    end) intervals (s) over which vibration is measured."""
    valid = jnp.arange(ts.shape[0]) <= n
    span = jnp.max(jnp.where(valid, qa, -jnp.inf)) - jnp.min(jnp.where(valid, qa, jnp.inf))
    up = jnp.interp(jnp.asarray(proto.t_up), ts, qa)
    down = jnp.interp(jnp.asarray(proto.t_down), ts, qa)
    d = 100.0 * (up - down) / span
    g = jnp.sqrt(d * d + 1e-6)
    hyst = jnp.sum(jax.nn.softmax(g / cfg.tau) * g)
    # smooth windows (edges EDGE_S wide) that end 8 edges before the last
    # half period of each hold, so the discrete end of the run never shows
    end = period / 2 + 8 * EDGE_S
    w = jnp.zeros_like(ts)
    for (a0, b0) in windows:
        w = w + _window(ts, a0 + metrics.HOLD_SETTLE_S, b0 - end)
    w = jnp.where(valid, w, 0.0)
    r2 = (q - qa) ** 2
    vib = 100.0 * jnp.sqrt(jnp.sum(w * r2) / jnp.maximum(jnp.sum(w), 1e-9) + 1e-30) / span
    wv = jnp.where(valid, _window(ts, metrics.HOLD_SETTLE_S, proto.t1 - end), 0.0)
    osc = 100.0 * jnp.sqrt(jnp.sum(wv * r2) / jnp.sum(wv) + 1e-30) / span
    ok = jnp.all(jnp.isfinite(q))
    return jnp.stack([hyst, vib, osc]), ok


def _one_phase(valve, proto: Protocol, cfg: LossConfig, a, f, fp, phase):
    drive = dither_drive(proto.cmd, a, f, phase=phase, pwm_frequency_hz=fp, Vmax=valve.Vmax)
    lock = f if (cfg.lock == "dither" or fp is None) else fp
    ts, q, _, n = simulate_locked(valve, drive, proto.t1, lock, n_out_max(proto, cfg),
                                  STEP_POLICY.locked(cfg.samples_per_period, cfg.substeps))
    qa = metrics.period_average(ts, q, 1.0 / f)
    if fp is not None:
        qa = metrics.period_average(ts, qa, 1.0 / fp)
    period = 1.0 / f if fp is None else jnp.maximum(1.0 / f, 1.0 / fp)
    return _phase_terms(ts, q, qa, n, proto, cfg, period, proto.holds)


def ramp_windows(proto: Protocol) -> tuple:
    """The (start, end) times (s) of the rising and the falling ramp between
    5 % and 95 % of the command range, less the hold settling time at the
    start (so that `_phase_terms` windows them exactly)."""
    s = metrics.HOLD_SETTLE_S
    return ((float(proto.t_up[0]) - s, float(proto.t_up[-1])),
            (float(min(proto.t_down[0], proto.t_down[-1])) - s, float(max(proto.t_down[0], proto.t_down[-1]))))


def _one_pwm_phase(valve, proto: Protocol, cfg: LossConfig, fp, phase):
    drive = pwm_drive(proto.cmd, fp, phase=phase, Vmax=valve.Vmax)
    ts, q, _, n = simulate_locked(valve, drive, proto.t1, fp, n_out_max(proto, cfg),
                                  STEP_POLICY.locked(cfg.samples_per_period, cfg.substeps))
    qa = metrics.period_average(ts, q, 1.0 / fp)
    return _phase_terms(ts, q, qa, n, proto, cfg, 1.0 / fp, ramp_windows(proto))


def resonance_penalty(frequency_hz, natural_hz, width=0.1):
    """sum_n exp(-((f - f_n) / (width f_n))^2 / 2) (dimensionless)."""
    out = jnp.zeros_like(jnp.asarray(frequency_hz, dtype=float))
    for fn in natural_hz:
        out = out + jnp.exp(-0.5 * ((frequency_hz - fn) / (width * fn)) ** 2)
    return out


def loss_terms(valve: Valve, proto: Protocol, cfg: LossConfig, amplitude_pct: RealScalarLike,
               frequency_hz: RealScalarLike, pwm_frequency_hz: RealScalarLike | None = None
               ) -> dict[str, Float[Array, ""] | Bool[Array, ""]]:
    """The dither loss and its terms, averaged over the dither phases
    (differentiable in the amplitude and the frequencies).

    **Arguments:**

    - `valve`: the model.
    - `proto`: the loss protocol (`Protocol`).
    - `cfg`: the `LossConfig`.
    - `amplitude_pct`: the dither amplitude (% of Vmax).
    - `frequency_hz`: the dither frequency (Hz).
    - `pwm_frequency_hz`: the low-frequency PWM carrier (Hz, `FourierPWM`), or None (averaged PWM).

    **Returns:** a dict of `loss`, `hysteresis`, `vibration`, `oscillation`,
    `resonance`, `limit` (percentage points, 0-d arrays) and `ok` (False if
    the state went non-finite).
    """
    phases = 2 * jnp.pi * jnp.arange(cfg.n_phases) / cfg.n_phases
    vals, ok = jax.vmap(lambda p: _one_phase(valve, proto, cfg, amplitude_pct, frequency_hz,
                                             pwm_frequency_hz, p))(phases)
    return _combine(cfg, vals, ok, frequency_hz)


def _combine(cfg, vals, ok, ripple_hz):
    h, vib, osc = jnp.mean(vals, axis=0)
    res = resonance_penalty(ripple_hz, cfg.natural_hz, cfg.res_width)
    lim = cfg.vibration_limit_pct
    limit = cfg.w_limit * jax.nn.relu(vib - cfg.barrier_fraction * lim) ** 2 / lim**2
    loss = h + cfg.weight * vib + cfg.w_osc * osc + cfg.w_res * res + limit
    return dict(loss=loss, hysteresis=h, vibration=vib, oscillation=osc, resonance=res, limit=limit,
                ok=jnp.all(ok))


def pwm_loss_terms(valve, proto: Protocol, cfg: LossConfig, pwm_frequency_hz):
    """The PWM-branch loss (no sine dither; low-frequency `FourierPWM` at
    `pwm_frequency_hz` Hz, grid locked to the carrier whatever `cfg.lock`),
    averaged over `cfg.n_phases` carrier phases: the same dict as
    `loss_terms`. `vibration` is the RMS ripple over the ramps (5-95 % of
    the command range, % of span) and `resonance` is evaluated at the PWM
    frequency (the ripple frequency)."""
    phases = 2 * jnp.pi * jnp.arange(cfg.n_phases) / cfg.n_phases
    vals, ok = jax.vmap(lambda p: _one_pwm_phase(valve, proto, cfg, pwm_frequency_hz, p))(phases)
    return _combine(cfg, vals, ok, pwm_frequency_hz)


def loss_value(valve, proto, cfg, amplitude_pct, frequency_hz, pwm_frequency_hz=None):
    """The scalar loss (see `loss_terms`)."""
    return loss_terms(valve, proto, cfg, amplitude_pct, frequency_hz, pwm_frequency_hz)["loss"]
