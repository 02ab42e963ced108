"""Helpers shared by the CLI commands: options, and the checks that turn an
impossible setting into a `UsageError` (exit 2) before any simulation runs."""

import math

import equinox as eqx
import numpy as np

from .._data.io import write_csv_atomic as write_csv_atomic  # noqa: F401  (the commands import it from here)
from .._results import UsageError
from .._signals import PiecewiseLinear
from .._solve.methods import STEP_POLICY, FixedStep

MAX_SOLVER_STEPS = 3_000_000
"""The most fixed solver steps a command-line simulation may take (tens of seconds on one core): a dither or PWM
frequency that needs more over its protocol is refused before anything runs."""
MAX_OUTPUT_RATE_HZ = 1e6
"""The highest `--fs` accepted (Hz)."""


def add_out(p, default="out"):
    p.add_argument("--out", default=default, help=f"output directory (default: {default})")


def add_valve(p, required=False):
    p.add_argument("--valve", default=None, required=required,
                   help="valve file (JSON, contract.md); default: the thesis preset")


def parse_range(text, name):
    try:
        a, b = (float(v) for v in text.split(","))
    except ValueError:
        raise UsageError(f"{name} must be 'LOW,HIGH', got {text!r}") from None
    if not (math.isfinite(a) and math.isfinite(b)) or not a < b:
        raise UsageError(f"{name} must have finite LOW < HIGH, got {text!r}")
    return a, b


def check_number(value, option, *, low=None, high=None, low_open=False, integer=False):
    """`value` of `option` within [low, high] (or (low, high] with `low_open`), else a `UsageError`."""
    ok = value is not None and math.isfinite(float(value))
    if ok and low is not None:
        ok = value > low if low_open else value >= low
    if ok and high is not None:
        ok = value <= high
    if not ok:
        lo = "" if low is None else f"{'>' if low_open else '>='} {low:g}"
        hi = "" if high is None else f"<= {high:g}"
        raise UsageError(f"{option} must be {' and '.join(x for x in (lo, hi) if x) or 'finite'}, got {value!r}")
    return value


def check_amplitude_pct(value, option):
    """A dither amplitude in % of Vmax: 0-100 (a larger one exceeds the supply)."""
    return check_number(value, option, low=0.0, high=100.0)


def check_command(cmd, vmax, option="--protocol"):
    """The command signal stays within +-Vmax (the supply), sampled finely over the protocol."""
    ts = np.linspace(0.0, float(cmd.t1), 20001)
    u = np.asarray(cmd(ts))
    worst = float(np.max(np.abs(u)))
    if not np.all(np.isfinite(u)) or worst > float(vmax) * (1 + 1e-9):
        raise UsageError(f"{option}: the command reaches {worst:g} V, beyond the supply Vmax = {float(vmax):g} V")


def check_solver_budget(drive, option):
    """The drive's solver step over its duration needs at most `MAX_SOLVER_STEPS` steps (a step command's
    adaptive solver must resolve a dither or PWM ripple as finely as the fixed step on a ramp does)."""
    method = STEP_POLICY.for_drive(drive)
    if not isinstance(method, FixedStep):  # the fixed step the same ripple takes under a smooth command
        ramp = PiecewiseLinear((0.0, float(drive.t1)), (0.0, 0.0))
        method = STEP_POLICY.for_drive(eqx.tree_at(lambda d: d.cmd, drive, ramp))
        if not isinstance(method, FixedStep):
            return  # no ripple: the adaptive solver's own step limit applies
    n = float(drive.t1) / method.dt
    if n > MAX_SOLVER_STEPS:
        raise UsageError(f"{option}: the solver would need {n:.3g} steps (step {method.dt:.3g} s over "
                         f"{float(drive.t1):g} s) to resolve it, more than {MAX_SOLVER_STEPS:.3g}; lower the "
                         "frequency (amplifier dither is 50-350 Hz) or shorten the protocol")
