"""valvejax: a differentiable hydraulic proportional valve with LuGre friction.

The public API, in the order the data flows: the model, signals and drives,
solving, metrics, data, fitting, diagnosis, dither optimisation. Everything
below is re-exported from private implementation modules.
"""

import importlib.metadata as _metadata
import warnings as _warnings

import jax as _jax

_jax.config.update("jax_enable_x64", True)

# the model
from ._model.effects import (  # noqa: E402
    AbstractEffect as AbstractEffect,
    Ctx as Ctx,
    EFFECTS as EFFECTS,
    effect_params as effect_params,
    make_effect as make_effect,
    register_effect as register_effect,
)
from ._model.friction import (  # noqa: E402
    AbstractFriction as AbstractFriction,
    Coulomb as Coulomb,
    CoulombViscous as CoulombViscous,
    LuGre as LuGre,
    NoFriction as NoFriction,
    Stribeck as Stribeck,
    Viscous as Viscous,
)
from ._model.library import LIBRARY as LIBRARY, SensorLag as SensorLag, typical_effect as typical_effect  # noqa: E402
from ._model.output import (  # noqa: E402
    AbstractOutput as AbstractOutput,
    FlowOutput as FlowOutput,
    PressureOutput as PressureOutput,
)
from ._model.params import (  # noqa: E402
    BOUNDS as BOUNDS,
    LUGRE as LUGRE,
    UNITS as UNITS,
    get_param as get_param,
    get_params as get_params,
    param_names as param_names,
    set_params as set_params,
    thesis as thesis,
    valve_from_dict as valve_from_dict,
    valve_to_dict as valve_to_dict,
)
from ._model.valve import Valve as Valve, evaluate as evaluate  # noqa: E402
from ._model.axis import AbstractController as AbstractController, Axis as Axis, PDVelocity as PDVelocity  # noqa: E402
from ._model.axis_library import (  # noqa: E402
    AXIS_LIBRARY as AXIS_LIBRARY,
    DirectionalViscous as DirectionalViscous,
    PositionForce as PositionForce,
    QuadraticDrag as QuadraticDrag,
)
from ._model.params import emps as emps  # noqa: E402

# signals and drives
from ._drives import (  # noqa: E402
    AbstractDrive as AbstractDrive,
    AbstractPWM as AbstractPWM,
    AveragedPWM as AveragedPWM,
    CurrentDrive as CurrentDrive,
    FourierPWM as FourierPWM,
    SineDither as SineDither,
    SwitchedPWM as SwitchedPWM,
    VoltageDrive as VoltageDrive,
    pwm_ripple_amplitude as pwm_ripple_amplitude,
)
from ._signals import (  # noqa: E402
    AbstractSignal as AbstractSignal,
    Chirp as Chirp,
    LogSignal as LogSignal,
    PiecewiseLinear as PiecewiseLinear,
    Sampled as Sampled,
    Sine as Sine,
    Spline as Spline,
    protocol as protocol,
    ramp as ramp,
    staircase as staircase,
    step as step,
    thesis_exp as thesis_exp,
    thesis_sim as thesis_sim,
)

# solving
from ._results import (  # noqa: E402
    RESULTS as RESULTS,
    LogError as LogError,
    SimulationError as SimulationError,
    UsageError as UsageError,
    ValveFileError as ValveFileError,
    ValvejaxError as ValvejaxError,
    ValvejaxWarning as ValvejaxWarning,
)
from ._solve.methods import (  # noqa: E402
    STEP_POLICY as STEP_POLICY,
    AbstractMethod as AbstractMethod,
    Adaptive as Adaptive,
    FixedStep as FixedStep,
    LockedRK4 as LockedRK4,
    StepPolicy as StepPolicy,
)
from ._solve.closed_loop import (  # noqa: E402
    ClosedLoopSolution as ClosedLoopSolution,
    simulate_closed_loop as simulate_closed_loop,
)
from ._solve.simulate import (  # noqa: E402
    Solution as Solution,
    check as check,
    simulate as simulate,
    simulate_batch as simulate_batch,
)

# metrics
from . import _metrics as _metrics_module  # noqa: E402
from ._metrics import (  # noqa: E402
    fit_pct as fit_pct,
    hysteresis_pct as hysteresis_pct,
    mean_gap_pct as mean_gap_pct,
    nrmse as nrmse,
    period_average as period_average,
    relerr_pct as relerr_pct,
    span as span,
    step_metrics as step_metrics,
    summarize as summarize,
    threshold_pct as threshold_pct,
    vibration_pct as vibration_pct,
)

# data: logs, preprocessing, synthetic logs, files
from ._data.io import (  # noqa: E402
    load_valve as load_valve,
    read_log as read_log,
    save_valve as save_valve,
    shipped_log as shipped_log,
    write_log as write_log,
)
from ._data.log import (  # noqa: E402
    ClosedLoopLog as ClosedLoopLog,
    closed_loop_log_from_arrays as closed_loop_log_from_arrays,
    Log as Log,
    log_from_arrays as log_from_arrays,
    log_from_dataframe as log_from_dataframe,
    output_moves as output_moves,
)
from ._data.filters import detect_segments as detect_segments  # noqa: E402
from ._data.preprocess import (  # noqa: E402
    AutoCutoff as AutoCutoff,
    log_drive as log_drive,
    simulate_log as simulate_log,
)
from ._data.synthetic import hidden_effect_log as hidden_effect_log, synthetic_log as synthetic_log  # noqa: E402

# fitting
from ._fit.batch import fit_many as fit_many  # noqa: E402
from ._fit.closed_loop import (  # noqa: E402
    ClosedLoopFit as ClosedLoopFit,
    closed_loop_errors as closed_loop_errors,
    closed_loop_outputs as closed_loop_outputs,
    fit_closed_loop as fit_closed_loop,
)
from ._fit.fit import FitResult as FitResult, fit as fit  # noqa: E402
from ._fit.problem import model_output as model_output, residual_fn as residual_fn  # noqa: E402
from ._fit.starts import DEFAULT_RANGE as DEFAULT_RANGE, GlobalRange as GlobalRange  # noqa: E402

# diagnosis
from ._diagnose.compare import Comparison as Comparison, compare as compare  # noqa: E402
from ._diagnose.diagnose import (  # noqa: E402
    Diagnosis as Diagnosis,
    Refit as Refit,
    diagnose as diagnose,
    refit as refit,
    score_tests as score_tests,
)
from ._diagnose.closed_loop import (  # noqa: E402
    ClosedLoopDiagnosis as ClosedLoopDiagnosis,
    closed_loop_signature as closed_loop_signature,
    diagnose_closed_loop as diagnose_closed_loop,
)
from ._diagnose.journal import Journal as Journal  # noqa: E402

# dither optimisation
from ._optimise.characteristics import (  # noqa: E402
    characteristics as characteristics,
    linearise as linearise,
    sweep_check as sweep_check,
)
from ._optimise.loss import LossConfig as LossConfig, loss_terms as loss_terms  # noqa: E402
from ._optimise.optimise import (  # noqa: E402
    Bounds as Bounds,
    OptimiseResult as OptimiseResult,
    dither_map as dither_map,
    optimise as optimise,
    pwm_config as pwm_config,
    pwm_map as pwm_map,
    recommend as recommend,
    resimulate as resimulate,
    resimulate_pwm as resimulate_pwm,
    Robust as Robust,
    valves_from_fit as valves_from_fit,
)

try:
    __version__ = _metadata.version("valvejax")
except _metadata.PackageNotFoundError:  # running from a source tree that was never installed
    __version__ = "0+unknown"

# names of release 0.1, kept for one release
_DEPRECATED = {
    "optimise_dither": ("optimise", lambda: optimise),
    "compare_model": ("compare", lambda: compare),
    "diagnose_effects": ("diagnose", lambda: diagnose),
    "valve_characteristics": ("characteristics", lambda: characteristics),
}


def __getattr__(name):
    if name in _DEPRECATED:
        new, get = _DEPRECATED[name]
        _warnings.warn(f"valvejax.{name} is deprecated; use valvejax.{new}", DeprecationWarning, stacklevel=2)
        return get()
    if name == "metrics":
        _warnings.warn("valvejax.metrics is deprecated; the metrics are valvejax.hysteresis_pct, "
                       "valvejax.vibration_pct, ...", DeprecationWarning, stacklevel=2)
        return _metrics_module
    raise AttributeError(f"module 'valvejax' has no attribute {name!r}")
