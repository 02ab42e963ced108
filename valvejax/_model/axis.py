"""A positioning axis in closed loop (contract.md, "Closed-loop records"; the
EMPS benchmark of Janot, Gautier and Brunot, 2019): a mass on friction
driven by the force gtau u, with u from a controller sampled every `dt` and
held in between (zero-order hold).

    M q'' = gtau u - Fv q' - F(q', z) - offset + sum of effect forces

Effects are the valve's `AbstractEffect`s, stateless, through two hooks: a
force on the moving mass (`spool_force`, N along +q) and a scale of the
friction levels (`friction_gain`); their `Ctx` has x = q. The axis
candidates are in `axis_library.py`.

State (SI): [q (m), v (m/s), friction states (z, m)]. The controller's
memory (its past filtered positions) is a sampled state, updated once per
sample by `AbstractController.control`; `_solve/closed_loop.py` integrates the
two together.
"""

import abc

import equinox as eqx
import jax.numpy as jnp
from equinox import AbstractVar

from .._custom_types import Array, Float, RealScalarLike
from .effects import AbstractEffect, Ctx
from .friction import AbstractFriction


class AbstractController(eqx.Module):
    """A sampled controller: every `dt` it reads the reference and the
    position, updates its memory and returns the voltage held until the next
    sample.

    **Arguments:** the fields of the subclass (gains, sample time `dt` in s).
    """

    dt: AbstractVar[float]

    @abc.abstractmethod
    def init_memory(self, q0: RealScalarLike, v0: RealScalarLike) -> Float[Array, " m"]:
        """The memory before the first sample, for a start at position `q0` (m)
        moving at `v0` (m/s)."""

    @abc.abstractmethod
    def control(self, q_ref: RealScalarLike, q: RealScalarLike, memory: Float[Array, " m"],
                pulse: RealScalarLike) -> tuple[Float[Array, ""], Float[Array, " m"]]:
        """The voltage (V) at one sample and the new memory; `pulse` (V) is
        added to the control law's output before saturation."""


class PDVelocity(AbstractController):
    """The EMPS controller (contract.md, `"kind": "pd_velocity"`): a PD law
    with an inner velocity loop, sampled every `dt`,

        u(k)  = clip(kp kv (q_ref(k) - q(k)) - kv dq(k) + pulse(k), -u_max, u_max)
        dq(k) = (qf(k) - qf(k-1)) / dt,   qf(k) = c0 q(k) + c1 q(k-1)

    with (c0, c1) the 2-tap `position_filter`.

    **Arguments:**

    - `kp`: position gain (1/s).
    - `kv`: velocity gain (V/(m/s)).
    - `u_max`: saturation (V).
    - `dt`: the sample time of the derivative (s, static).
    - `position_filter`: (c0, c1) (static), default (0.5, 0.5).
    """

    kp: RealScalarLike
    kv: RealScalarLike
    u_max: RealScalarLike
    dt: float = eqx.field(static=True, default=1e-3)
    position_filter: tuple[float, float] = eqx.field(static=True, default=(0.5, 0.5))

    def init_memory(self, q0, v0):
        """[q(-1), qf(-1)] of a start at `q0` (m) moving at `v0` (m/s): the past
        positions q0 - v0 dt and q0 - 2 v0 dt."""
        c0, c1 = self.position_filter
        q_prev = q0 - v0 * self.dt
        return jnp.stack([jnp.asarray(q_prev, float), jnp.asarray(c0 * q_prev + c1 * (q0 - 2.0 * v0 * self.dt), float)])

    def control(self, q_ref, q, memory, pulse):
        c0, c1 = self.position_filter
        qf = c0 * q + c1 * memory[0]
        dq = (qf - memory[1]) / self.dt
        u = self.kp * self.kv * (q_ref - q) - self.kv * dq + pulse
        return jnp.clip(u, -self.u_max, self.u_max), jnp.stack([q, qf])


CONTROLLERS = {"pd_velocity": PDVelocity}
"""Controller kinds of the valve file's `"controller"` block."""


class Axis(eqx.Module):
    """A mass on friction driven by the force gtau u (N), in closed loop with
    a sampled controller: M q'' = gtau u - Fv q' - F(q', z) - offset.

    **Arguments:**

    - `M`: the moving mass (kg).
    - `Fv`: viscous friction (N s/m).
    - `gtau`: drive gain (N/V).
    - `offset`: a constant force (N) opposing the drive (the benchmark's force offset).
    - `friction`: the friction law F (its own viscous term, `sigma2`, is 0 in the `emps` preset: `Fv` is it).
    - `controller`: an `AbstractController` (`PDVelocity`).
    - `effects`: stateless `AbstractEffect`s (`spool_force`, `friction_gain`), default none.
    """

    M: RealScalarLike
    Fv: RealScalarLike
    gtau: RealScalarLike
    offset: RealScalarLike
    friction: AbstractFriction
    controller: AbstractController
    effects: tuple[AbstractEffect, ...] = ()

    def __check_init__(self):
        for e in self.effects:
            if e.n_states:
                raise ValueError(f"effect {e.name!r} has states; an axis takes stateless effects only")

    def with_effect(self, effect: AbstractEffect) -> "Axis":
        """This axis with `effect` added (replacing one of the same name)."""
        kept = tuple(e for e in self.effects if e.name != effect.name)
        return eqx.tree_at(lambda a: a.effects, self, kept + (effect,))

    def without_effect(self, name: str) -> "Axis":
        """This axis without the effect `name`."""
        return eqx.tree_at(lambda a: a.effects, self, tuple(e for e in self.effects if e.name != name))

    def effect(self, name: str) -> AbstractEffect:
        """The effect `name` (KeyError if absent)."""
        for e in self.effects:
            if e.name == name:
                return e
        raise KeyError(name)

    @property
    def state_size(self) -> int:
        return 2 + self.friction.n_states

    def init_state(self, q0: RealScalarLike = 0.0, v0: RealScalarLike = 0.0) -> Float[Array, " state"]:
        """[q0, v0, 0...] (the friction states start relaxed)."""
        return jnp.concatenate([jnp.stack([jnp.asarray(q0, float), jnp.asarray(v0, float)]),
                                jnp.zeros((self.friction.n_states,))])

    def rhs(self, y: Float[Array, " state"], u: RealScalarLike) -> Float[Array, " state"]:
        """dy/dt at state `y` with the voltage `u` (V) held."""
        v, z = y[1], y[2:]
        gain, extra = self._effects(y, u)
        F = self.friction.force(v, z, gain)
        dv = (self.gtau * u - self.offset - self.Fv * v - F + extra) / self.M
        return jnp.concatenate([jnp.stack([v, dv]), self.friction.state_rhs(v, z, gain)])

    def _effects(self, y, u):
        c = Ctx(0.0, u, 0.0, y[0], y[1], y[2:], (), self)
        gain, extra = 1.0, 0.0
        for e in self.effects:
            gain = gain * e.friction_gain(c)
            extra = extra + e.spool_force(c)
        return gain, extra

    def friction_force(self, y: Float[Array, " state"]) -> Float[Array, ""]:
        """The friction force F (N) at state `y` (without the viscous `Fv` term; effects' forces counted as
        friction, opposing +q)."""
        gain, extra = self._effects(y, 0.0)
        return self.friction.force(y[1], y[2:], gain) - extra
