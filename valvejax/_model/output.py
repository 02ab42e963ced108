"""Output maps from spool position x (m) to the measured output.

- `FlowOutput`: Q = Kq x (thesis eq. 10), Kq in (output unit)/m; the thesis
  preset uses Kq = 1e5 (L/min)/m, so 12 V gives about 14 L/min.
- `PressureOutput`: the set pressure of a direct-acting proportional relief
  valve such as the AP04G2YR (thesis section 8), p = p0 + Kp x in bar. The
  solenoid force, less spring and friction, balances the pressure on the seat,
  so the set pressure is, to first order, affine in the spool (armature)
  position; p0 (bar) is the cracking pressure at zero current. We choose
  Kp = 350 bar / x(12 V) by default (the "35" in AP04G2YR35 is its 350 bar
  range); identification fits Kp and p0 from a log.
"""

import equinox as eqx


class AbstractOutput(eqx.Module):
    """Maps the spool position x (m) to the output."""

    name: str = eqx.field(static=True, default="q")
    unit: str = eqx.field(static=True, default="")

    def __call__(self, x):
        raise NotImplementedError


class FlowOutput(AbstractOutput):
    """Q = Kq x (eq. 10)."""

    Kq: float = 1e5
    name: str = eqx.field(static=True, default="q")
    unit: str = eqx.field(static=True, default="L/min")

    def __call__(self, x):
        return self.Kq * x


class PressureOutput(AbstractOutput):
    """p = p0 + Kp x (bar), a relief valve's set pressure."""

    Kp: float = 350.0 / (2.4 / 17000.0)
    p0: float = 0.0
    name: str = eqx.field(static=True, default="p")
    unit: str = eqx.field(static=True, default="bar")

    def __call__(self, x):
        return self.p0 + self.Kp * x
