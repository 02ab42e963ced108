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

import warnings

import equinox as eqx

from .._custom_types import RealScalarLike


class AbstractOutput(eqx.Module):
    """Maps the spool position x (m) to the output.

    A subclass provides `__call__(x)` (the output, in `unit`, at spool
    position x, m).

    **Arguments:**

    - `name`: the log's output column, "q" or "p" (static).
    - `unit`: the output's unit (static).
    """

    name: str = eqx.field(static=True, default="q")
    unit: str = eqx.field(static=True, default="")

    def __call__(self, x):
        raise NotImplementedError


class FlowOutput(AbstractOutput):
    """Q = Kq x (eq. 10), flow in L/min.

    **Arguments:**

    - `Kq`: the flow gain ((L/min)/m), default 1e5 (the thesis preset's).
    - `name`, `unit`: "q", "L/min" (static).
    """

    Kq: RealScalarLike = 1e5
    name: str = eqx.field(static=True, default="q")
    unit: str = eqx.field(static=True, default="L/min")

    def __call__(self, x):
        return self.Kq * x


class PressureOutput(AbstractOutput):
    """p = p0 + Kp x (bar), a relief valve's set pressure.

    **Arguments:**

    - `Kp`: the pressure gain (bar/m), default 350 bar / x(12 V).
    - `p0`: the cracking pressure at zero current (bar), default 0.
    - `name`, `unit`: "p", "bar" (static).
    """

    Kp: RealScalarLike = 350.0 / (2.4 / 17000.0)
    p0: RealScalarLike = 0.0
    name: str = eqx.field(static=True, default="p")
    unit: str = eqx.field(static=True, default="bar")

    def __call__(self, x):
        return self.p0 + self.Kp * x


def as_output(output: AbstractOutput | str, stacklevel: int = 3) -> AbstractOutput:
    """The typed output option: the strings `"flow"` / `"pressure"` (release
    0.1's spelling, kept for one release) become `FlowOutput()` /
    `PressureOutput()` with a DeprecationWarning; an `AbstractOutput` passes.

    **Arguments:**

    - `output`: an `AbstractOutput`, or the deprecated `"flow"` / `"pressure"`.
    - `stacklevel`: the warning's stack level (the caller of the public function).

    **Returns:** the `AbstractOutput`.
    """
    if isinstance(output, str):
        outputs = {"flow": FlowOutput, "pressure": PressureOutput}
        if output not in outputs:
            raise ValueError(f"output must be FlowOutput() or PressureOutput(), not {output!r}")
        new = outputs[output]
        warnings.warn(f"the output {output!r} is deprecated; use valvejax.{new.__name__}()", DeprecationWarning,
                      stacklevel=stacklevel)
        return new()
    if not isinstance(output, AbstractOutput):
        raise TypeError(f"output must be an AbstractOutput (FlowOutput(), PressureOutput()), not {output!r}")
    return output
