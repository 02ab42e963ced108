"""What the one Levenberg-Marquardt solver (`lm.lm_solve`) solves: a
least-squares problem in unbounded fit coordinates theta.

`problem.FitProblem` (output error of valve logs) and
`closed_loop.ClosedLoopProblem` (a closed-loop record's position and voltage)
are the two concrete problems; the solver, its stop rules and the status
logic are shared.
"""

import abc

import equinox as eqx
from equinox import AbstractVar

from .._custom_types import Array, Float


class AbstractLeastSquares(eqx.Module):
    """A least-squares problem: minimise sum(r(theta)^2).

    **Arguments:** the fields of the subclass. Every subclass has `names` (the
    fitted parameters' flat names, static) and `progress` (static: report each
    LM iteration through `lm.progress_to`).
    """

    names: AbstractVar[tuple]
    progress: AbstractVar[bool]

    @abc.abstractmethod
    def residual(self, theta: Float[Array, " p"]) -> Float[Array, " n"]:
        """The residual vector at theta (NaN where the model fails)."""

    @abc.abstractmethod
    def residual_and_jacobian(self, theta: Float[Array, " p"]) -> tuple[Float[Array, " n"], Float[Array, "n p"]]:
        """The residual and its Jacobian in theta (forward mode)."""

    @abc.abstractmethod
    def noise_floor(self) -> Float[Array, ""]:
        """The cost that measurement noise alone would give (estimated from the data)."""

    def n_data(self, r: Float[Array, " n"]):
        """How many rows of the residual `r` are data (all of them, unless the problem pads: `problem.pad_problem`)."""
        return r.shape[0]
