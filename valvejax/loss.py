"""The dither loss: hysteresis + w * vibration (+ resonance and limit penalties),
smooth and differentiable in dither amplitude, dither frequency and PWM frequency.

The loss is evaluated on a ramp protocol (by default `thesis_sim(scale=0.4)`,
6 s; experiments/bench_optimise.py shows it ranks settings like the full 15 s
protocol) and averaged over `n_phases` equally spaced dither phases. Why the
phase average: the phase of the dither at the moment the spool breaks away
at a ramp reversal is 2 pi f t_rev + phase, so d/df of a single-phase loss
carries terms ~ 2 pi t_rev that oscillate with f; over a long run they
largely cancel, but a single run's gradient can be dominated by them. The
engineer cannot choose that phase anyway, so the quantity to minimise is the
expectation over it; K equally spaced phases integrate it exactly for the
first K-1 harmonics of the phase dependence (tests/test_optimise.py checks
the gradient against central finite differences over several Hz).

Terms (all in percentage points):

- `hysteresis`: `metrics.hysteresis_smooth` of the output averaged over one
  dither period (and over one PWM period with low-frequency PWM);
- `vibration`: as `metrics.vibration_pct` (RMS ripple during the holds, % of
  span), with the hold mask computed once for the longest period in range;
- `oscillation`: RMS ripple of the output over the whole run, ramps included
  (the spool's oscillation amplitude: with Q = Kq x it is the spool's ripple
  in % of its stroke); weight `w_osc`, 0 by default;
- `resonance`: sum over the linearisation's lightly damped modes
  (damping ratio < 1/sqrt(2)) of exp(-((f - f_n) / (width f_n))^2 / 2),
  weight `w_res`: the rule "dither away from the natural frequency" for
  resonances the ramp protocol does not excite;
- `limit`: w_limit * relu(vibration - vibration_limit)^2 / vibration_limit^2,
  a soft barrier that keeps the recommendation acceptable.

loss = hysteresis + w * vibration + w_osc * oscillation + w_res * resonance + limit.
"""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from . import metrics
from .signals import FourierPWM, SineDither, VoltageDrive, thesis_sim
from .solve import FixedStep, simulate

DEFAULT_WEIGHT = 10.0
DEFAULT_VIBRATION_LIMIT_PCT = 0.1


class LossConfig(eqx.Module):
    """How the loss is computed (all static).

    weight: w, % hysteresis per % vibration; protocol_scale: `thesis_sim`
    scale of the loss protocol; fs: output rate (Hz); dt: RK4 step (s);
    n_phases: dither phases averaged; tau: softmax temperature of the smooth
    hysteresis (points); vibration_limit_pct: the acceptability limit (% RMS);
    w_limit: weight of the soft barrier above it; w_osc, w_res, res_width:
    see the module docstring; natural_hz: the modes' natural frequencies (Hz)
    penalised by the resonance term (set by `optimise`, from
    `characteristics`); min_period_s: the longest dither/PWM period in range
    (s), used for the hold mask.
    """

    weight: float = eqx.field(static=True, default=DEFAULT_WEIGHT)
    protocol_scale: float = eqx.field(static=True, default=0.4)
    fs: float = eqx.field(static=True, default=4000.0)
    dt: float = eqx.field(static=True, default=1e-4)
    n_phases: int = eqx.field(static=True, default=4)
    tau: float = eqx.field(static=True, default=0.25)
    vibration_limit_pct: float = eqx.field(static=True, default=DEFAULT_VIBRATION_LIMIT_PCT)
    w_limit: float = eqx.field(static=True, default=10.0)
    w_osc: float = eqx.field(static=True, default=0.0)
    w_res: float = eqx.field(static=True, default=2.0)
    res_width: float = eqx.field(static=True, default=0.1)
    natural_hz: tuple = eqx.field(static=True, default=())
    max_period_s: float = eqx.field(static=True, default=1.0 / 50.0)


class Protocol:
    """The loss protocol: command, output times (s), the command samples (V)
    and the hold mask. Concrete numpy data, deliberately not a PyTree: jitted
    functions treat it as a static argument (hashed by identity)."""

    def __init__(self, cmd, ts, u_cmd, hold):
        self.cmd, self.ts, self.u_cmd, self.hold = cmd, ts, u_cmd, hold


def make_protocol(Vmax=12.0, scale=0.4, fs=4000.0, max_period_s=1.0 / 50.0, cmd=None) -> Protocol:
    """The ramp protocol of the loss (default `thesis_sim(Vmax, scale)`)."""
    cmd = thesis_sim(float(Vmax), scale) if cmd is None else cmd
    n = int(round(cmd.t1 * fs))
    ts = np.arange(n + 1) / fs
    u = np.asarray(jax.vmap(cmd)(jnp.asarray(ts)))
    hold = metrics.hold_mask(ts, u, max_period_s)
    return Protocol(cmd=cmd, ts=ts, u_cmd=u, hold=hold)


def dither_drive(cmd, amplitude_pct, frequency_hz, *, phase=0.0, pwm_frequency_hz=None, Vmax=12.0):
    """VoltageDrive with sine dither and, if pwm_frequency_hz is given,
    low-frequency PWM (`FourierPWM`) instead of averaged PWM."""
    d = SineDither(amplitude_pct, frequency_hz, Vmax, phase)
    if pwm_frequency_hz is None:
        return VoltageDrive(cmd, d)
    return VoltageDrive(cmd, d, FourierPWM(Vsupply=Vmax, frequency_hz=pwm_frequency_hz))


def ripple_average(ts, y, frequency_hz, pwm_frequency_hz=None):
    """y averaged over one dither period, then over one PWM period: a moving
    average over T removes every harmonic of 1/T, so the cascade removes both."""
    ya = metrics.period_average(ts, y, 1.0 / frequency_hz)
    if pwm_frequency_hz is not None:
        ya = metrics.period_average(ts, ya, 1.0 / pwm_frequency_hz)
    return ya


def vibration_smooth(y, ya, hold):
    """RMS of y - ya over the `hold` mask, % of the span of ya (as
    `metrics.vibration_pct`, differentiable in everything)."""
    m = jnp.asarray(hold)
    span = jnp.max(ya) - jnp.min(ya)
    r = jnp.where(m, y - ya, 0.0)
    return 100.0 * jnp.sqrt(jnp.sum(r * r) / jnp.maximum(jnp.sum(m), 1) + 1e-30) / span


def resonance_penalty(frequency_hz, natural_hz, width=0.1):
    """sum_n exp(-((f - f_n) / (width f_n))^2 / 2) (dimensionless)."""
    out = jnp.zeros_like(jnp.asarray(frequency_hz, dtype=float))
    for fn in natural_hz:
        out = out + jnp.exp(-0.5 * ((frequency_hz - fn) / (width * fn)) ** 2)
    return out


def _one_phase(valve, proto: Protocol, cfg: LossConfig, a, f, fp, phase):
    drive = dither_drive(proto.cmd, a, f, phase=phase, pwm_frequency_hz=fp, Vmax=valve.Vmax)
    sol = simulate(valve, drive, ts=proto.ts, method=FixedStep(cfg.dt), throw=False)
    ya = ripple_average(proto.ts, sol.q, f, fp)
    h = metrics.hysteresis_smooth(proto.ts, proto.u_cmd, ya, None, tau=cfg.tau)
    vib = vibration_smooth(sol.q, ya, proto.hold)
    span = jnp.max(ya) - jnp.min(ya)
    osc = 100.0 * jnp.sqrt(jnp.mean((sol.q - ya) ** 2) + 1e-30) / span
    return jnp.stack([h, vib, osc]), sol.status


def loss_terms(valve, proto: Protocol, cfg: LossConfig, amplitude_pct, frequency_hz, pwm_frequency_hz=None):
    """The loss and its terms (percentage points), averaged over the dither
    phases. Returns a dict: loss, hysteresis, vibration, oscillation,
    resonance, limit, status (0 ok; the largest failure code otherwise)."""
    phases = 2 * jnp.pi * jnp.arange(cfg.n_phases) / cfg.n_phases
    vals, status = jax.vmap(lambda p: _one_phase(valve, proto, cfg, amplitude_pct, frequency_hz,
                                                 pwm_frequency_hz, p))(phases)
    h, vib, osc = jnp.mean(vals, axis=0)
    res = resonance_penalty(frequency_hz, cfg.natural_hz, cfg.res_width)
    lim = cfg.vibration_limit_pct
    limit = cfg.w_limit * jax.nn.relu(vib - lim) ** 2 / lim**2
    loss = h + cfg.weight * vib + cfg.w_osc * osc + cfg.w_res * res + limit
    return dict(loss=loss, hysteresis=h, vibration=vib, oscillation=osc, resonance=res, limit=limit,
                status=jnp.max(status))


def loss_value(valve, proto, cfg, amplitude_pct, frequency_hz, pwm_frequency_hz=None):
    """The scalar loss (see `loss_terms`)."""
    return loss_terms(valve, proto, cfg, amplitude_pct, frequency_hz, pwm_frequency_hz)["loss"]
