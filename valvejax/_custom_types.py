"""Shared jaxtyping aliases of valvejax's public signatures (documentation
only: the annotations are not checked at run time).

Dimension names: `n` samples (times of a series), `state` the valve's state
size, `batch` a leading batch axis.
"""

from jaxtyping import Array, ArrayLike, Bool, Float, Int, PyTree

RealScalarLike = float | int | Float[ArrayLike, ""]
"""A real scalar: a Python number or a 0-d (possibly traced) array."""
ScalarArray = Float[Array, ""]
"""A 0-d float array (possibly traced)."""
Times = Float[ArrayLike, " n"]
"""Sample times (s), increasing."""
Series = Float[ArrayLike, " n"]
"""A sampled series at `Times` (V, A, m or the output's unit)."""
SeriesArray = Float[Array, " n"]
"""A sampled series returned as a JAX array."""
State = Float[Array, " state"]
"""The valve's state [i (A), x (m), v (m/s), friction states, effect states]."""

__all__ = ["Array", "ArrayLike", "Bool", "Float", "Int", "PyTree", "RealScalarLike", "ScalarArray", "Times",
           "Series", "SeriesArray", "State"]
