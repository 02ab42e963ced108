"""The candidate library (contract.md names, `LIBRARY`): magnetic_hysteresis,
force_saturation, stroke_force, flow_force, overlap, sensor_lag, coil_drift,
position_friction, pressure_friction, pwm_ripple.

Each has a null value where it is exactly off and where the vector field
stays smooth and no stiffer than the core model, with a finite, informative
derivative there (for score tests); `typical` gives a realistic strength.
"""

from typing import ClassVar

import equinox as eqx
import jax.numpy as jnp

from .._custom_types import RealScalarLike
from .effects import EFFECTS, AbstractEffect, make_effect, register_effect
from .smooth import dead_zone, tanh_ratio

def _output_pressure_bar(ctx, p_full_bar, x_full):
    """The pressure the spool sees (bar): the output itself for a pressure
    valve, else a fixed load orifice downstream, p = p_full (x / x_full)^2."""
    if getattr(ctx.valve.output, "name", "q") == "p":
        return ctx.valve.output(ctx.x)
    return p_full_bar * (ctx.x / x_full) ** 2


_FRICTION_OF_X = ("both scale the friction levels by a function of the spool position alone (exp(kx x), and exp(kp p) "
                  "with the pressure p of a fixed load orifice, p = p_full (x / x_full)^2, or the output pressure of a "
                  "pressure valve, itself a function of x), so a refit of one can stop short where the other's reaches "
                  "the noise floor (experiments/results/diagnose_blind_8d2cc68.md); to tell them apart, record the "
                  "valve at another load or supply pressure")
"""Why position_friction and pressure_friction are twins (`AbstractEffect.twins`)."""


# ---------------------------------------------------------------------------
# The candidate library (contract.md names). Each class documents its
# equation, its parameters (SI), its null value (off) and `typical`, a
# realistic strength used by tests, demos and as the refit scale.


@register_effect
class MagneticHysteresis(AbstractEffect):
    """Hysteresis of the solenoid's magnetisation: a smoothed play operator
    on the current (width 2 w) in relaxation form.

    dp/dt  = dead_zone(i - p, w) / tau_h,  dp0/dt = (i - p0) / tau_h
    i_mag  = i + (p - p0)         (the force is alpha i_mag)

    p is the play (backlash) operator of i with half-width w (A) followed by
    a fast lag tau_h (s, static, 2 ms: rate-independent for ramps slower than
    that); p0 is the same lag with w = 0, subtracted so that w = 0 is exactly
    off and the score at w = 0 (-sign(di/dt), filtered) is well defined. On a
    rising current the force is lower than alpha i by about alpha w, on a
    falling one higher: hysteresis that adds to friction's, and that stays
    during holds. States: p, p0 (A).
    """

    w: RealScalarLike
    tau_h: float = eqx.field(static=True, default=2e-3)
    eps_i: float = eqx.field(static=True, default=1e-6)
    name: ClassVar[str] = "magnetic_hysteresis"
    n_states: ClassVar[int] = 2
    typical: ClassVar[dict] = {"w": 2e-3}
    bounds: ClassVar[dict] = {"w": (0.0, 0.05)}
    nonnegative: ClassVar[tuple] = ("w",)
    signature: ClassVar[str] = "output lower on rising, higher on falling current; loop wider at all levels"

    @classmethod
    def null(cls):
        return cls(w=jnp.zeros(()))

    def state_scale(self):
        return jnp.array([0.1, 0.1])

    def current(self, i, ctx):
        return i + (ctx.s[0] - ctx.s[1])

    def state_rhs(self, ctx, y_raw):
        return jnp.stack([dead_zone(ctx.i - ctx.s[0], self.w, self.eps_i) / self.tau_h,
                          (ctx.i - ctx.s[1]) / self.tau_h])


@register_effect
class ForceSaturation(AbstractEffect):
    """Magnetic saturation of the solenoid force:

    F = Fsat tanh(F0 / Fsat),  F0 = alpha i_mag,  Fsat = F_ref / sqrt(s)

    s (dimensionless) = (F_ref / Fsat)^2, F_ref = alpha Vmax / R (N) the
    linear force at full current. s = 0 is off (F = F0); at full current the
    force is tanh(sqrt s)/sqrt s of the linear one (0.91 at s = 0.3).
    Parametrised by s, not Fsat, so that the null is finite and the score
    (-F0^3 / (3 F_ref^2)) is informative.
    """

    s: RealScalarLike
    name: ClassVar[str] = "force_saturation"
    typical: ClassVar[dict] = {"s": 0.3}
    bounds: ClassVar[dict] = {"s": (0.0, 20.0)}
    nonnegative: ClassVar[tuple] = ("s",)
    signature: ClassVar[str] = "gain falls at high current (output below the model near full command)"

    @classmethod
    def null(cls):
        return cls(s=jnp.zeros(()))

    def solenoid_force(self, F, ctx):
        F_ref = ctx.valve.alpha * ctx.valve.Vmax / ctx.valve.R
        return F * tanh_ratio(self.s * (F / F_ref) ** 2)


@register_effect
class StrokeForce(AbstractEffect):
    """Stroke-dependent solenoid force: F = F0 (1 + kx x).

    kx (1/m); 0 is off. kx = 1000 /m changes the force by 14 % over the
    thesis valve's 1.4e-4 m stroke (positive: the force grows as the air gap
    closes).
    """

    kx: RealScalarLike
    name: ClassVar[str] = "stroke_force"
    typical: ClassVar[dict] = {"kx": 1000.0}
    bounds: ClassVar[dict] = {"kx": (-5000.0, 5000.0)}
    signature: ClassVar[str] = "static gain curves with position (output-vs-command convex or concave)"

    @classmethod
    def null(cls):
        return cls(kx=jnp.zeros(()))

    def solenoid_force(self, F, ctx):
        return F * (1.0 + self.kx * ctx.x)


@register_effect
class FlowForce(AbstractEffect):
    """Steady flow (Bernoulli) force on the spool: F = -Kf dp x (N).

    Kf in N/(m bar); dp (bar) is the output pressure for a pressure valve,
    else the static pressure drop `dp_bar` (100 bar). 0 is off. It acts as an
    extra spring Kf dp: Kf = 17 N/(m bar) is 10 % of the thesis spring at
    100 bar. It lowers the gain and narrows the friction band in output units.
    """

    Kf: RealScalarLike
    dp_bar: float = eqx.field(static=True, default=100.0)
    name: ClassVar[str] = "flow_force"
    typical: ClassVar[dict] = {"Kf": 17.0}
    bounds: ClassVar[dict] = {"Kf": (-100.0, 100.0)}
    signature: ClassVar[str] = "lower gain with a narrower hysteresis band (an extra spring)"

    @classmethod
    def null(cls):
        return cls(Kf=jnp.zeros(()))

    def spool_force(self, ctx):
        dp = ctx.valve.output(ctx.x) if getattr(ctx.valve.output, "name", "q") == "p" else self.dp_bar
        return -self.Kf * dp * ctx.x


@register_effect
class Overlap(AbstractEffect):
    """Spool overlap (dead band) seen by the output map:

    x_out = dead_zone(x, xd): no output until |x| > xd (m), then x -/+ xd.

    xd (m); 0 is off (smoothed at eps_x = 1e-8 m, static). A 10 % overlap
    of the thesis valve is 1.4e-5 m. The derivative at xd = 0 is -sign(x):
    an output offset wherever the spool is off zero, nearly collinear with
    the fitted sensor offset, so the score test uses the secant direction to
    the typical overlap (`score = "secant"`).
    """

    xd: RealScalarLike
    eps_x: float = eqx.field(static=True, default=1e-8)
    name: ClassVar[str] = "overlap"
    typical: ClassVar[dict] = {"xd": 1.4e-5}
    bounds: ClassVar[dict] = {"xd": (0.0, 1e-4)}
    nonnegative: ClassVar[tuple] = ("xd",)
    signature: ClassVar[str] = "flat zero output at low command, then an offset"
    score: ClassVar[str] = "secant"

    @classmethod
    def null(cls):
        return cls(xd=jnp.zeros(()))

    def position(self, x, ctx):
        return dead_zone(x, self.xd, self.eps_x)


@register_effect
class SensorLag(AbstractEffect):
    """First-order lag of the output sensor, time constant tau (s); 0 is off.

    y_m = y + (s1 - s0),  tau1 ds1/dt = y - s1 (tau1 = tau0 + tau),
    tau0 ds0/dt = y - s0,

    with a fast static reference lag tau0 = 1 ms whose own lag is subtracted:
    y_m equals the lag of y by tau to O(tau tau0 d2y/dt2), is exactly y at
    tau = 0, and its derivative at tau = 0 (-dy/dt, filtered) is finite, so
    the score test is well defined and the vector field never gets stiffer
    than 1/tau0. States: s1, s0 (output unit), starting at the output at x0 = 0.

    **Arguments:**

    - `tau`: the sensor's time constant (s); 0 is off.
    - `tau0`: the static reference lag (s), default 1e-3.
    """

    tau: RealScalarLike
    tau0: float = eqx.field(static=True, default=1e-3)
    name: ClassVar[str] = "sensor_lag"
    n_states: ClassVar[int] = 2
    typical: ClassVar[dict] = {"tau": 0.02}
    bounds: ClassVar[dict] = {"tau": (0.0, 1.0)}
    nonnegative: ClassVar[tuple] = ("tau",)
    signature: ClassVar[str] = "output late on ramps: residual proportional to -dy/dt"

    @classmethod
    def null(cls):
        return cls(tau=jnp.zeros(()))

    def init_state(self, valve):
        y0 = jnp.asarray(valve.output(jnp.asarray(0.0)), dtype=float)
        return jnp.stack([y0, y0])

    def state_scale(self):
        return jnp.ones((2,))

    def state_rhs(self, ctx, y_raw):
        tau1 = jnp.maximum(self.tau0 + self.tau, 0.1 * self.tau0)
        return jnp.stack([(y_raw - ctx.s[0]) / tau1, (y_raw - ctx.s[1]) / self.tau0])

    def output(self, y, ctx):
        return y + (ctx.s[0] - ctx.s[1])


@register_effect
class CoilDrift(AbstractEffect):
    """Coil resistance drift as the coil warms: R(t) = R (1 + rate t).

    rate (1/s) = alpha_Cu dT/dt (alpha_Cu = 0.0039 /K for copper); 0 is off.
    Linear in time over one log (a log is short compared with the coil's
    thermal time constant of minutes). Only voltage-driven logs show it: a
    current-driven simulation bypasses the coil equation, so the score is 0.
    """

    rate: RealScalarLike
    name: ClassVar[str] = "coil_drift"
    typical: ClassVar[dict] = {"rate": 5e-3}
    bounds: ClassVar[dict] = {"rate": (-0.05, 0.05)}
    needs_voltage_drive: ClassVar[bool] = True
    signature: ClassVar[str] = "gain falls with time (voltage-driven logs only)"

    @classmethod
    def null(cls):
        return cls(rate=jnp.zeros(()))

    def coil_resistance(self, R, ctx):
        return R * (1.0 + self.rate * ctx.t)


@register_effect
class PositionFriction(AbstractEffect):
    """Friction that varies along the stroke (side load, wear):
    Fc, Fs scaled by exp(kx x).

    kx (1/m); 0 is off. kx = 3000 /m raises friction by 52 % at the thesis
    valve's full stroke 1.4e-4 m.
    """

    kx: RealScalarLike
    name: ClassVar[str] = "position_friction"
    typical: ClassVar[dict] = {"kx": 3000.0}
    bounds: ClassVar[dict] = {"kx": (-20000.0, 20000.0)}
    signature: ClassVar[str] = "hysteresis band widens (or narrows) with position"
    twins: ClassVar[dict] = {"pressure_friction": _FRICTION_OF_X}

    @classmethod
    def null(cls):
        return cls(kx=jnp.zeros(()))

    def friction_gain(self, ctx):
        return jnp.exp(self.kx * ctx.x)


@register_effect
class PressureFriction(AbstractEffect):
    """Friction that grows with the pressure on the spool (seal and land
    loading): Fc, Fs scaled by exp(kp p), p in bar.

    p is the output pressure of a pressure valve, else that of a fixed load
    orifice, p = p_full (x / x_full)^2 (static p_full_bar = 100 bar at
    x_full = 1.4e-4 m). kp (1/bar); 0 is off. kp = 0.005 /bar raises
    friction by 65 % at 100 bar.
    """

    kp: RealScalarLike
    p_full_bar: float = eqx.field(static=True, default=100.0)
    x_full: float = eqx.field(static=True, default=1.4e-4)
    name: ClassVar[str] = "pressure_friction"
    typical: ClassVar[dict] = {"kp": 5e-3}
    bounds: ClassVar[dict] = {"kp": (-0.05, 0.05)}
    signature: ClassVar[str] = "hysteresis band widens at high pressure (high output)"
    twins: ClassVar[dict] = {"position_friction": _FRICTION_OF_X}

    @classmethod
    def null(cls):
        return cls(kp=jnp.zeros(()))

    def friction_gain(self, ctx):
        return jnp.exp(self.kp * _output_pressure_bar(ctx, self.p_full_bar, self.x_full))


@register_effect
class PWMRipple(AbstractEffect):
    """Current ripple of a PWM amplifier that the logged (averaged) current
    does not show but the spool feels, acting as dither:

    i_mag = i + A sin(2 pi f t),  A (A), f = `frequency_hz` (static, 200 Hz).

    A = 0 is off. Its average effect on the output (less friction
    hysteresis) is even in A, so the derivative at A = 0 carries no
    information: the score test uses the secant direction to the typical
    amplitude (`score = "secant"`). The ripple makes the solver take steps
    of a fraction of 1/f.
    """

    A: RealScalarLike
    frequency_hz: float = eqx.field(static=True, default=200.0)
    name: ClassVar[str] = "pwm_ripple"
    typical: ClassVar[dict] = {"A": 2e-3}
    bounds: ClassVar[dict] = {"A": (0.0, 0.05)}
    nonnegative: ClassVar[tuple] = ("A",)
    score: ClassVar[str] = "secant"
    signature: ClassVar[str] = "measured hysteresis smaller than the model's (dither-like)"

    @classmethod
    def null(cls):
        return cls(A=jnp.zeros(()))

    def current(self, i, ctx):
        return i + self.A * jnp.sin(2.0 * jnp.pi * self.frequency_hz * ctx.t)


def typical_effect(name: str, strength: float = 1.0) -> AbstractEffect:
    """An effect at a realistic size.

    **Arguments:**

    - `name`: a name in `EFFECTS`.
    - `strength`: multiplies every value of the effect's `typical` parameters.

    **Returns:** the effect.
    """
    cls = EFFECTS[name]
    return make_effect(name, **{k: strength * v for k, v in cls.typical.items()})


LIBRARY = ("magnetic_hysteresis", "force_saturation", "stroke_force", "flow_force", "overlap",
           "sensor_lag", "coil_drift", "position_friction", "pressure_friction", "pwm_ripple")
