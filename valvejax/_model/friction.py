"""Friction models (thesis eq. 1-7), smoothed for differentiability.

Each model is an `equinox.Module` with `n_states` internal states (the LuGre
bristle deflection z, in m) and two pure methods:

- `force(v, z, gain)`: friction force in N opposing the spool velocity v (m/s);
- `state_rhs(v, z, gain)`: dz/dt.

`gain` multiplies the friction levels Fc and Fs (1 for the plain model); effects
such as `position_friction` use it. `eps_v` (m/s) is the smoothing scale of
|v| and sign(v): see `_smooth.py`. The smoothed models converge to the exact
ones as `eps_v -> 0` (tests/test_friction.py).
"""

from typing import ClassVar

import equinox as eqx
import jax.numpy as jnp

from .._custom_types import RealScalarLike
from .smooth import smooth_abs, smooth_sign


class AbstractFriction(eqx.Module):
    """A friction law F(v, z) with `n_states` internal states.

    A subclass provides `force(v, z, gain)` (the friction force, N, at spool
    velocity v (m/s) and internal states z; `gain` scales Fc and Fs), and
    when it has states (`n_states` > 0) `state_rhs(v, z, gain)` (dz/dt).

    **Arguments:** none here; the fields are the friction parameters (SI) of the subclass.
    """

    n_states: ClassVar[int] = 0

    def force(self, v, z, gain=1.0):
        raise NotImplementedError

    def state_rhs(self, v, z, gain=1.0):
        return jnp.zeros((self.n_states,), dtype=jnp.result_type(v))


class NoFriction(AbstractFriction):
    """No friction at all (F = 0).

    **Arguments:** none.
    """

    def force(self, v, z, gain=1.0):
        return jnp.zeros_like(v)


class Coulomb(AbstractFriction):
    """F = Fc sign(v) (eq. 1), sign smoothed at scale eps_v (m/s).

    **Arguments:**

    - `Fc`: the Coulomb friction level (N).
    - `eps_v`: the smoothing scale of sign(v) (m/s, static), default 1e-6.
    """

    Fc: RealScalarLike
    eps_v: float = eqx.field(static=True, default=1e-6)

    def force(self, v, z, gain=1.0):
        return gain * self.Fc * smooth_sign(v, self.eps_v)


class Viscous(AbstractFriction):
    """F = sigma2 v (eq. 2).

    **Arguments:**

    - `sigma2`: the viscous coefficient (N s/m; the thesis's k_v).
    """

    sigma2: RealScalarLike

    def force(self, v, z, gain=1.0):
        return self.sigma2 * v


class CoulombViscous(AbstractFriction):
    """F = Fc sign(v) + sigma2 v (eq. 3).

    **Arguments:**

    - `Fc`: the Coulomb friction level (N).
    - `sigma2`: the viscous coefficient (N s/m).
    - `eps_v`: the smoothing scale of sign(v) (m/s, static), default 1e-6.
    """

    Fc: RealScalarLike
    sigma2: RealScalarLike
    eps_v: float = eqx.field(static=True, default=1e-6)

    def force(self, v, z, gain=1.0):
        return gain * self.Fc * smooth_sign(v, self.eps_v) + self.sigma2 * v


def stribeck_level(v, Fc, Fs, vs, exponent=2.0):
    """Fc + (Fs - Fc) exp(-(|v|/vs)^exponent) in N (eq. 4 and 7).

    For exponent 2 this is written with v^2 so that it is smooth at v = 0.
    """
    if exponent == 2.0:
        r = (v / vs) ** 2
    else:
        r = (jnp.sqrt(v * v + 1e-300) / vs) ** exponent
    return Fc + (Fs - Fc) * jnp.exp(-r)


class Stribeck(AbstractFriction):
    """F = (Fc + (Fs-Fc) exp(-(|v|/vs)^2)) sign(v) + sigma2 v (eq. 4).

    **Arguments:**

    - `Fc`: the Coulomb friction level (N).
    - `Fs`: the static (stiction) friction level (N).
    - `vs`: the Stribeck velocity (m/s).
    - `sigma2`: the viscous coefficient (N s/m).
    - `exponent`: the Stribeck exponent (static), default 2.
    - `eps_v`: the smoothing scale of sign(v) (m/s, static), default 1e-6.
    """

    Fc: RealScalarLike
    Fs: RealScalarLike
    vs: RealScalarLike
    sigma2: RealScalarLike
    exponent: float = eqx.field(static=True, default=2.0)
    eps_v: float = eqx.field(static=True, default=1e-6)

    def force(self, v, z, gain=1.0):
        g = stribeck_level(v, gain * self.Fc, gain * self.Fs, self.vs, self.exponent)
        return g * smooth_sign(v, self.eps_v) + self.sigma2 * v


class LuGre(AbstractFriction):
    """LuGre friction, Canudas de Wit et al. (1995), thesis eq. 5-7.

    dz/dt = v - sigma0 |v| z / g(v),  g(v) = Fc + (Fs - Fc) exp(-(v/vs)^2)  [N]
    F = sigma0 z + sigma1 dz/dt + sigma2 v

    z is the mean bristle deflection (m); sigma0 in N/m, sigma1 and sigma2 in
    N s/m, Fc and Fs in N, vs in m/s. |v| is smoothed at scale eps_v (m/s);
    the default 1e-9 m/s is 1e-5 vs for the thesis valve.

    **Arguments:**

    - `Fc`: the Coulomb friction level (N).
    - `Fs`: the static (stiction) friction level (N).
    - `vs`: the Stribeck velocity (m/s).
    - `sigma0`: the bristle stiffness (N/m).
    - `sigma1`: the bristle damping (N s/m).
    - `sigma2`: the viscous coefficient (N s/m).
    - `exponent`: the Stribeck exponent (static), default 2.
    - `eps_v`: the smoothing scale of |v| (m/s, static), default 1e-9.
    """

    Fc: RealScalarLike
    Fs: RealScalarLike
    vs: RealScalarLike
    sigma0: RealScalarLike
    sigma1: RealScalarLike
    sigma2: RealScalarLike
    exponent: float = eqx.field(static=True, default=2.0)
    eps_v: float = eqx.field(static=True, default=1e-9)

    n_states: ClassVar[int] = 1

    def _zdot(self, v, z, gain):
        g = stribeck_level(v, gain * self.Fc, gain * self.Fs, self.vs, self.exponent)
        return v - self.sigma0 * smooth_abs(v, self.eps_v) * z / g

    def force(self, v, z, gain=1.0):
        zd = self._zdot(v, z[0], gain)
        return self.sigma0 * z[0] + self.sigma1 * zd + self.sigma2 * v

    def state_rhs(self, v, z, gain=1.0):
        return jnp.stack([self._zdot(v, z[0], gain)])


FRICTION_MODELS = {
    "none": NoFriction,
    "coulomb": Coulomb,
    "viscous": Viscous,
    "coulomb_viscous": CoulombViscous,
    "stribeck": Stribeck,
    "lugre": LuGre,
}
