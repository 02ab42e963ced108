"""The one enumeration of outcomes, with messages, and valvejax's errors.

`RESULTS` covers the solver (a `Solution`'s `result`) and the
Levenberg-Marquardt fit (a fit's stop reason). Under `jit`/`vmap` a result is
an array-valued `RESULTS` item; where a function is asked to `throw`, a
failure is raised through `eqx.error_if` with the item's message. The
exceptions below are the expected failures that the command line turns into
one-line messages (file, column, row; option; valve file).
"""

import equinox as eqx


class RESULTS(eqx.Enumeration):
    """Outcomes of a simulation or a fit (the message says what happened).

    **Arguments:** none (an enumeration: `RESULTS.successful`, `RESULTS.ftol`, ...;
    `RESULTS[item]` is the item's message).
    """

    successful = ""
    max_steps_reached = "maximum number of solver steps reached"
    nonfinite_state = "non-finite state"
    solver_failed = "solver failed"
    running = "the fit is still running"
    ftol = "relative cost reduction below ftol"
    xtol = "relative step below xtol"
    gtol = "gradient below gtol"
    max_iter = "maximum number of iterations reached"
    stuck = "no acceptable step (damping exhausted)"
    bad_start = "the model failed at the starting point"
    se_tol = "step below se_tol standard errors"
    gn_small = "no acceptable step, but the Gauss-Newton step is below 0.5 standard errors (rough cost surface)"
    gn_reject = ("step rejected and the Gauss-Newton step below 0.2 standard errors, or 1 at the noise floor "
                 "(rough cost surface)")


SOLVER_RESULTS = (RESULTS.successful, RESULTS.max_steps_reached, RESULTS.nonfinite_state, RESULTS.solver_failed)
"""The solver's outcomes, in the order of `Solution.status` codes 0-3."""

LM_RESULTS = (RESULTS.running, RESULTS.ftol, RESULTS.xtol, RESULTS.gtol, RESULTS.max_iter, RESULTS.stuck,
              RESULTS.bad_start, RESULTS.se_tol, RESULTS.gn_small, RESULTS.gn_reject)
"""The fit's stop reasons, in the order of the LM loop's codes 0-9."""

CONVERGED = (RESULTS.ftol, RESULTS.xtol, RESULTS.gtol, RESULTS.se_tol, RESULTS.gn_small, RESULTS.gn_reject)
"""The stop reasons that count as the optimiser's rules being met."""


def message(item) -> str:
    """The message of a concrete `RESULTS` item."""
    return RESULTS[item]


class ValvejaxError(ValueError):
    """An expected failure: the message names the input and the problem.

    **Arguments:**

    - `msg`: the message (names the input and the problem).
    """


class SimulationError(ValvejaxError, RuntimeError):
    """The solver failed (the message says how).

    **Arguments:**

    - `msg`: the message (names the input and the problem).
    """


class LogError(ValvejaxError):
    """A log that cannot be used; the message names the file, the column and
    the first bad row (1-based data row, and the line of the file).

    **Arguments:**

    - `msg`: the message (names the input and the problem).
    """


class ValveFileError(ValvejaxError):
    """A valve file (or dictionary) that cannot be used; the message names
    the file and the key.

    **Arguments:**

    - `msg`: the message (names the input and the problem).
    """


class UsageError(ValvejaxError):
    """A command-line option or setting that cannot be used (exit status 2);
    the message names the option.

    **Arguments:**

    - `msg`: the message (names the option and the problem).
    """


class ValvejaxWarning(UserWarning):
    """Something allowed but probably not meant (e.g. Fs < Fc in a valve
    file); the command line prints it as one line.

    **Arguments:**

    - `msg`: the message (names the input and why it may not be meant).
    """
