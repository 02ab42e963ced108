"""The effect hooks: how a physical effect plugs into the valve without
editing the core model.

An effect is an `equinox.Module` subclass of `AbstractEffect`. It may

- transform the applied voltage (`voltage`), the coil resistance
  (`coil_resistance`), the magnetising current (`current`), the solenoid force
  (`solenoid_force`) or the spool position seen by the output map (`position`);
- add a force on the spool (`spool_force`, N, positive along +x);
- scale the friction levels Fc, Fs (`friction_gain`);
- carry `n_states` extra states of its own (`init_state`, `state_rhs`,
  `state_scale`) and transform the measured output (`output`).

Every hook defaults to "no change", so a new effect overrides only what it
needs. Each effect has a `name` (the contract's effect names), documented
parameters in SI units, and a `null()` classmethod returning the instance at
which it is off. Registered effects are found by name in `EFFECTS`; the
contract's candidate library is in `library.py`. A user's own effect is a
short subclass with `@register_effect` (notebooks/03_diagnose.ipynb writes
one).
"""

import dataclasses
from typing import Any, ClassVar, NamedTuple

import equinox as eqx
import jax.numpy as jnp


class Ctx(NamedTuple):
    """What a hook sees at one instant (SI units).

    **Arguments:**

    - `t`: time (s).
    - `u`: applied voltage (V).
    - `i`: coil current (A).
    - `x`: spool position (m).
    - `v`: spool velocity (m/s).
    - `z`: the friction states (LuGre: bristle deflection, m).
    - `s`: this effect's own states.
    - `valve`: the `Valve`.
    """

    t: Any
    u: Any
    i: Any
    x: Any
    v: Any
    z: Any
    s: Any
    valve: Any


class AbstractEffect(eqx.Module):
    """Base class of the candidate effects (all hooks default to no change).

    A subclass provides its parameters as (non-static) fields, a class
    attribute `name` (its registry key), the classmethod `null()` (the
    instance at which it is off), and overrides the hooks it changes:
    `voltage`, `coil_resistance`, `current`, `solenoid_force`,
    `friction_gain`, `spool_force`, `position`, `output` (each gets the
    quantity in SI and a `Ctx`), and with `n_states` > 0 `state_rhs` and
    `init_state`. Optional diagnosis metadata: `typical`, `bounds`,
    `nonnegative`, `score`, `needs_voltage_drive`, `signature`, `twins`.

    **Arguments:** none here; the fields are the effect's parameters (SI).
    """

    name: ClassVar[str] = "abstract"
    n_states: ClassVar[int] = 0
    # Metadata used by diagnosis (all optional for a user's own effect):
    typical: ClassVar[dict] = {}  # a realistic strength {param: value (SI)}
    bounds: ClassVar[dict] = {}  # {param: (lower, upper)} for refits (identify.bounds_of)
    nonnegative: ClassVar[tuple] = ()  # parameters that must stay >= 0
    score: ClassVar[str] = "derivative"  # or "secant" (degenerate derivative at null)
    needs_voltage_drive: ClassVar[bool] = False  # invisible in current-driven logs
    signature: ClassVar[str] = ""  # what it looks like in the residuals
    # effects that change the model through the same quantity with a shape so alike that a refit cannot rank
    # them against this one: {name: why, and what would tell them apart} (`diagnose._verdict`'s twin rule)
    twins: ClassVar[dict] = {}

    @classmethod
    def null(cls):
        """The instance at which the effect is off."""
        raise NotImplementedError

    def init_state(self, valve):
        return jnp.zeros((self.n_states,))

    def state_scale(self):
        """Typical magnitude of each state, for the solver's error norm."""
        return jnp.ones((self.n_states,))

    def voltage(self, t, u, valve):
        return u

    def coil_resistance(self, R, ctx: Ctx):
        return R

    def current(self, i, ctx: Ctx):
        return i

    def solenoid_force(self, F, ctx: Ctx):
        return F

    def friction_gain(self, ctx: Ctx):
        return 1.0

    def spool_force(self, ctx: Ctx):
        return 0.0

    def position(self, x, ctx: Ctx):
        return x

    def state_rhs(self, ctx: Ctx, y_raw):
        return jnp.zeros((self.n_states,))

    def output(self, y, ctx: Ctx):
        return y


EFFECTS: dict[str, type] = {}


def register_effect(cls: type[AbstractEffect]) -> type[AbstractEffect]:
    """Class decorator: make an effect available by its `name`. An effect
    with `typical` values gets them as `guess` (where identify.fit starts a
    parameter whose null value sits on its bound).

    **Arguments:**

    - `cls`: the `AbstractEffect` subclass.

    **Returns:** `cls`, now in `EFFECTS` under `cls.name`.
    """
    if cls.typical and "guess" not in cls.__dict__:
        cls.guess = dict(cls.typical)
    EFFECTS[cls.name] = cls
    return cls


def make_effect(name: str, **params) -> AbstractEffect:
    """Build a registered effect from its name and parameters.

    **Arguments:**

    - `name`: a name in `EFFECTS` (the contract's effect names, or a user's own).
    - `**params`: parameter values (SI); the others stay at the effect's null
      (off) value.

    **Returns:** the effect, to add with `Valve.with_effect`.

    **Raises:** `ValueError` for an unknown effect or parameter.
    """
    if name not in EFFECTS:
        raise ValueError(f"unknown effect {name!r}; known: {sorted(EFFECTS)}")
    cls = EFFECTS[name]
    base = cls.null()
    fields = {f: getattr(base, f) for f in _param_fields(base)}
    unknown = set(params) - set(fields)
    if unknown:
        raise ValueError(f"effect {name!r} has no parameter(s) {sorted(unknown)}; it has {sorted(fields)}")
    fields.update({k: jnp.asarray(v, dtype=float) for k, v in params.items()})
    return cls(**fields)


def _param_fields(effect) -> list[str]:
    return [
        f.name
        for f in dataclasses.fields(effect)
        if not f.metadata.get("static", False)
    ]


def effect_params(effect: AbstractEffect) -> dict[str, float]:
    """The effect's (non-static) parameters.

    **Arguments:**

    - `effect`: the effect.

    **Returns:** a dict of name -> value (float, SI).
    """
    return {f: float(getattr(effect, f)) for f in _param_fields(effect)}
