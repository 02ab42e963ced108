"""valvejax: a differentiable hydraulic proportional valve with LuGre friction."""

import jax as _jax

_jax.config.update("jax_enable_x64", True)

from .effects import AbstractEffect as AbstractEffect, Ctx as Ctx, EFFECTS as EFFECTS  # noqa: E402
from .effects import make_effect as make_effect, register_effect as register_effect  # noqa: E402
from .effects import SensorLag as SensorLag  # noqa: E402
from .friction import (  # noqa: E402
    AbstractFriction as AbstractFriction, Coulomb as Coulomb, CoulombViscous as CoulombViscous,
    LuGre as LuGre, NoFriction as NoFriction, Stribeck as Stribeck, Viscous as Viscous,
)
from .outputs import AbstractOutput as AbstractOutput, FlowOutput as FlowOutput  # noqa: E402
from .outputs import PressureOutput as PressureOutput  # noqa: E402
from .params import (  # noqa: E402
    get_param as get_param, get_params as get_params, load_valve as load_valve,
    param_names as param_names, save_valve as save_valve, set_params as set_params,
    thesis as thesis, valve_from_dict as valve_from_dict, valve_to_dict as valve_to_dict,
)
from .signals import (  # noqa: E402
    AbstractDrive as AbstractDrive, AbstractPWM as AbstractPWM, AbstractSignal as AbstractSignal,
    AveragedPWM as AveragedPWM, Chirp as Chirp, CurrentDrive as CurrentDrive,
    FourierPWM as FourierPWM, PiecewiseLinear as PiecewiseLinear, Sampled as Sampled,
    Sine as Sine, SineDither as SineDither, SwitchedPWM as SwitchedPWM,
    VoltageDrive as VoltageDrive, protocol as protocol, pwm_ripple_amplitude as pwm_ripple_amplitude,
    ramp as ramp, staircase as staircase, step as step, thesis_exp as thesis_exp,
    thesis_sim as thesis_sim,
)
from .solve import (  # noqa: E402
    Adaptive as Adaptive, FixedStep as FixedStep, SimulationError as SimulationError,
    Solution as Solution, check as check, simulate as simulate, simulate_batch as simulate_batch,
)
from .valve import Valve as Valve, evaluate as evaluate  # noqa: E402

# dither optimisation (optimise.py, loss.py, characteristics.py)
from .characteristics import characteristics as valve_characteristics, linearise as linearise  # noqa: E402
from .characteristics import sweep_check as sweep_check  # noqa: E402
from .loss import LossConfig as LossConfig, loss_terms as loss_terms  # noqa: E402
from .optimise import (  # noqa: E402
    Bounds as Bounds, OptimiseResult as OptimiseResult, dither_map as dither_map, optimise as optimise_dither,
    recommend as recommend, resimulate as resimulate, valves_from_fit as valves_from_fit,
)
from .optimise import pwm_config as pwm_config, pwm_map as pwm_map, resimulate_pwm as resimulate_pwm  # noqa: E402

__version__ = "0.1.0"

# identification (issue 3)
from .logs import Log as Log, LogError as LogError, read_log as read_log, write_log as write_log  # noqa: E402
from .logs import log_from_arrays as log_from_arrays, log_from_dataframe as log_from_dataframe  # noqa: E402
from .logs import log_drive as log_drive, simulate_log as simulate_log, shipped_log as shipped_log  # noqa: E402
from .logs import synthetic_log as synthetic_log, detect_segments as detect_segments  # noqa: E402
from .identify import LUGRE as LUGRE, FitResult as FitResult, fit as fit  # noqa: E402
from .identify import residual_fn as residual_fn, model_output as model_output  # noqa: E402

# comparison and diagnosis (issue 4)
from .effects import LIBRARY as LIBRARY, typical_effect as typical_effect  # noqa: E402
# (modules valvejax.compare and valvejax.diagnose keep their names: the functions are exported as below)
from .compare import compare as compare_model  # noqa: E402
from .diagnose import Diagnosis as Diagnosis, Refit as Refit, diagnose as diagnose_effects  # noqa: E402
from .diagnose import hidden_effect_log as hidden_effect_log, refit as refit, score_tests as score_tests  # noqa: E402
from .journal import Journal as Journal  # noqa: E402

# batched identification (issue 3: vmap over logs)
from .batch import fit_many as fit_many  # noqa: E402
