"""The valve: coil (eq. 8) + spool (eq. 7) + friction (eq. 5-7) + output map
(eq. 10) + plug-in effects, and its vector field.

State (SI): [i (A), x (m), v (m/s), friction states (z, m), effect states...].
In current-driven mode the coil equation is bypassed: i is the prescribed
current and its state stays at 0.
"""

import equinox as eqx
import jax.numpy as jnp

from .._custom_types import Array, Float, RealScalarLike, State
from .._drives import AbstractDrive
from .effects import AbstractEffect, Ctx
from .friction import AbstractFriction
from .output import AbstractOutput


class Valve(eqx.Module):
    """A direct-acting proportional valve (thesis section 7.1): coil
    `L di/dt + R i = u - alpha dx/dt` (eq. 8), spool `m x'' = alpha i - k x - C x' - F`
    (eq. 7), a friction law `F` (eq. 1-7), an output map (eq. 10) and effects.

    **Arguments:**

    - `m`: spool mass (kg).
    - `R`: coil resistance (Ohm).
    - `L`: coil inductance (H).
    - `alpha`: magnetic coupling (N/A = V s/m).
    - `k`: spring rate (N/m).
    - `C`: viscous damping (N s/m).
    - `friction`: the friction law (`LuGre` for the thesis preset).
    - `output`: the output map (`FlowOutput` or `PressureOutput`).
    - `effects`: a tuple of `AbstractEffect`s (the discrepancy library).
    - `Vmax`: supply voltage (V), the reference of dither amplitudes in %.
    """

    m: RealScalarLike
    R: RealScalarLike
    L: RealScalarLike
    alpha: RealScalarLike
    k: RealScalarLike
    C: RealScalarLike
    friction: AbstractFriction
    output: AbstractOutput
    effects: tuple[AbstractEffect, ...] = ()
    Vmax: RealScalarLike = 12.0

    @property
    def n_friction_states(self) -> int:
        return self.friction.n_states

    @property
    def state_size(self) -> int:
        return 3 + self.friction.n_states + sum(e.n_states for e in self.effects)

    def state_scale(self):
        """Typical state magnitudes (used to scale the solver's error norm)."""
        parts = [jnp.array([0.1, 1e-4, 1e-3]), jnp.full((self.friction.n_states,), 1e-6)]
        parts += [jnp.asarray(e.state_scale(), dtype=float) for e in self.effects]
        return jnp.concatenate(parts)

    def init_state(self, i0=0.0, x0=0.0):
        parts = [jnp.array([i0, x0, 0.0]), jnp.zeros((self.friction.n_states,))]
        parts += [jnp.asarray(e.init_state(self), dtype=float) for e in self.effects]
        return jnp.concatenate(parts)

    def with_effect(self, effect: AbstractEffect) -> "Valve":
        """This valve with `effect` added (replacing one of the same name)."""
        kept = tuple(e for e in self.effects if e.name != effect.name)
        return eqx.tree_at(lambda vl: vl.effects, self, kept + (effect,))

    def without_effect(self, name: str) -> "Valve":
        kept = tuple(e for e in self.effects if e.name != name)
        return eqx.tree_at(lambda vl: vl.effects, self, kept)

    def effect(self, name: str):
        for e in self.effects:
            if e.name == name:
                return e
        raise KeyError(name)


def _split(valve: Valve, y):
    nf = valve.friction.n_states
    i, x, v = y[0], y[1], y[2]
    z = y[3 : 3 + nf]
    off = 3 + nf
    ss = []
    for e in valve.effects:
        ss.append(y[off : off + e.n_states])
        off += e.n_states
    return i, x, v, z, ss


def evaluate(valve: Valve, drive: AbstractDrive, t: RealScalarLike, y: State) -> tuple[State, dict[str, Float[Array, ""]]]:
    """The vector field (eq. 7, 8 and the friction and effect states) and the
    observed quantities at one instant, in physical units.

    **Arguments:**

    - `valve`: the `Valve`.
    - `drive`: a `VoltageDrive` or `CurrentDrive`.
    - `t`: time (s).
    - `y`: the state [i (A), x (m), v (m/s), friction states, effect states].

    **Returns:** `(dy/dt, obs)`: the state derivative (SI per s) and a dict of `u`
    (applied voltage, V), `i` (A), `x` (m), `v` (m/s), `z` (bristle deflection,
    m, 0 without friction states), `q` (the output after all effects, its
    unit) and `F` (friction force, N).
    """
    i_state, x, v, z, ss = _split(valve, y)
    u = drive.voltage(t)
    for e in valve.effects:
        u = e.voltage(t, u, valve)
    current_mode = drive.current_driven
    i = drive.current(t) if current_mode else i_state

    ctxs = [Ctx(t, u, i, x, v, z, s, valve) for s in ss]
    R = valve.R
    for e, c in zip(valve.effects, ctxs):
        R = e.coil_resistance(R, c)
    i_eff = i
    for e, c in zip(valve.effects, ctxs):
        i_eff = e.current(i_eff, c)
    F_mag = valve.alpha * i_eff
    for e, c in zip(valve.effects, ctxs):
        F_mag = e.solenoid_force(F_mag, c)
    gain = 1.0
    F_extra = 0.0
    for e, c in zip(valve.effects, ctxs):
        gain = gain * e.friction_gain(c)
        F_extra = F_extra + e.spool_force(c)

    F_fric = valve.friction.force(v, z, gain)
    dz = valve.friction.state_rhs(v, z, gain)
    dv = (F_mag - valve.k * x - valve.C * v - F_fric + F_extra) / valve.m
    if current_mode:
        di = jnp.zeros_like(x)
    else:
        di = (u - R * i - valve.alpha * v) / valve.L

    x_out = x
    for e, c in zip(valve.effects, ctxs):
        x_out = e.position(x_out, c)
    y_raw = valve.output(x_out)
    q = y_raw
    ds = []
    for e, c in zip(valve.effects, ctxs):
        ds.append(jnp.asarray(e.state_rhs(c, y_raw), dtype=float).reshape((e.n_states,)))
        q = e.output(q, c)

    dy = jnp.concatenate([jnp.stack([di, v, dv]), dz] + ds)
    obs = dict(u=u, i=i, x=x, v=v, z=z[0] if z.shape[0] else jnp.zeros_like(x), q=q, F=F_fric)
    return dy, obs
