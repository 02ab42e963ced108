"""Candidate effects of a positioning axis (the `emps` preset): what a
mass-on-friction model commonly misses on a ball-screw drive. Each is a
stateless `AbstractEffect` adding a force on the moving mass
(`spool_force`, N along +q; `Ctx.x` is the position q, `Ctx.v` its velocity),
0 at its null value, registered by name like the valve's library
(`library.py`). A user's own candidate is written the same way
(notebooks/03_diagnose.ipynb, notebooks/05_emps_real_data.ipynb).
"""

from typing import ClassVar

import jax.numpy as jnp

from .._custom_types import RealScalarLike
from .effects import AbstractEffect, register_effect
from .smooth import smooth_abs

AXIS_EPS_V = 1e-4
"""The smoothing scale of |v| (m/s) in the axis effects."""


@register_effect
class DirectionalViscous(AbstractEffect):
    """Viscous friction that differs with the direction of motion (a ball
    screw's preload, seals): Fv + dFv moving towards +q, Fv - dFv towards
    -q, i.e. the force -dFv |q'| (N).

    **Arguments:**

    - `dFv`: the half-difference of the two viscous coefficients (N s/m); 0 is off.
    """

    dFv: RealScalarLike
    name: ClassVar[str] = "directional_viscous"
    typical: ClassVar[dict] = {"dFv": 30.0}
    bounds: ClassVar[dict] = {"dFv": (-1e3, 1e3)}
    signature: ClassVar[str] = "force residual proportional to the speed, of one sign in both directions"

    @classmethod
    def null(cls):
        return cls(dFv=jnp.zeros(()))

    def spool_force(self, ctx):
        return -self.dFv * smooth_abs(ctx.v, AXIS_EPS_V)


@register_effect
class PositionForce(AbstractEffect):
    """A force that depends on the position (a cable chain, a tilted axis, a
    misaligned screw): -(k1 q + k2 q^2) (N), q in m.

    **Arguments:**

    - `k1`: N/m; `k2`: N/m^2. Both 0 is off.
    """

    k1: RealScalarLike
    k2: RealScalarLike
    name: ClassVar[str] = "position_force"
    typical: ClassVar[dict] = {"k1": 10.0, "k2": 100.0}
    bounds: ClassVar[dict] = {"k1": (-1e4, 1e4), "k2": (-1e5, 1e5)}
    signature: ClassVar[str] = "force residual that follows the position, the same in both directions"

    @classmethod
    def null(cls):
        return cls(k1=jnp.zeros(()), k2=jnp.zeros(()))

    def spool_force(self, ctx):
        return -(self.k1 * ctx.x + self.k2 * ctx.x * ctx.x)


@register_effect
class QuadraticDrag(AbstractEffect):
    """A drag growing with the square of the speed (lubricant churning,
    air): -c q' |q'| (N).

    **Arguments:**

    - `c`: N s^2/m^2; 0 is off.
    """

    c: RealScalarLike
    name: ClassVar[str] = "quadratic_drag"
    typical: ClassVar[dict] = {"c": 200.0}
    bounds: ClassVar[dict] = {"c": (-1e5, 1e5)}
    signature: ClassVar[str] = "force residual growing with the square of the speed, opposing the motion"

    @classmethod
    def null(cls):
        return cls(c=jnp.zeros(()))

    def spool_force(self, ctx):
        return -self.c * ctx.v * smooth_abs(ctx.v, AXIS_EPS_V)


AXIS_LIBRARY = ("directional_viscous", "position_force", "quadratic_drag")
"""The candidate effects of an axis (`diagnose_closed_loop`)."""
