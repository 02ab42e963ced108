"""Presets, flat parameter names (contract.md), units, bounds and valve files.

Every scalar parameter of a valve has a flat name: the core ones (`m`, `R`,
`L`, `alpha`, `k`, `C`, `Vmax`), the friction ones (`Fc`, `Fs`, `vs`,
`sigma0`, `sigma1`, `sigma2`), the output ones (`Kq`, or `Kp`, `p0`) and the
effects' as `<effect>.<param>` (e.g. `sensor_lag.tau`).
"""

import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp

import math
import warnings

from .._custom_types import ArrayLike, Float, RealScalarLike
from .._results import ValveFileError, ValvejaxWarning
from .effects import EFFECTS, effect_params, make_effect
from . import axis_library, library  # noqa: F401  (register the contract's and the axis's effects in EFFECTS)
from .friction import FRICTION_MODELS, LuGre
from .output import AbstractOutput, FlowOutput, PressureOutput, as_output
from .axis import CONTROLLERS, Axis
from .valve import Valve

CORE = ("m", "R", "L", "alpha", "k", "C", "Vmax")
AXIS_CORE = ("M", "Fv", "gtau", "offset")
"""The flat names of an `Axis`'s own parameters (the `emps` preset)."""
LUGRE = ("Fc", "Fs", "vs", "sigma0", "sigma1", "sigma2")
"""The LuGre friction parameters (thesis eq. 5-7), in the order identification fits them."""
FRICTION = LUGRE

UNITS = {
    "m": "kg", "R": "Ohm", "L": "H", "alpha": "N/A", "k": "N/m", "C": "N s/m",
    "Vmax": "V", "Fc": "N", "Fs": "N", "vs": "m/s", "sigma0": "N/m",
    "sigma1": "N s/m", "sigma2": "N s/m", "Kq": "(L/min)/m", "Kp": "bar/m", "p0": "bar",
    "M": "kg", "Fv": "N s/m", "gtau": "N/V", "offset": "N",
}

# Physical bounds (lower, upper), used by identification's reparametrisation.
BOUNDS = {
    "m": (1e-3, 10.0), "R": (0.1, 1e4), "L": (1e-4, 10.0), "alpha": (0.1, 1e3),
    "k": (10.0, 1e7), "C": (0.0, 1e3), "Fc": (1e-5, 100.0), "Fs": (1e-5, 100.0),
    "vs": (1e-7, 1.0), "sigma0": (1e2, 1e9), "sigma1": (1e-2, 1e6),
    "sigma2": (0.0, 1e3), "Kq": (1.0, 1e9), "Kp": (1.0, 1e10), "p0": (-1e3, 1e3),
    "Vmax": (1.0, 1e3), "M": (1.0, 1e4), "Fv": (0.0, 1e4), "gtau": (1e-2, 1e4), "offset": (-1e3, 1e3),
}

POSITIVE = ("m", "R", "L", "alpha", "Vmax", "Fs", "vs", "sigma0", "Kq", "Kp", "M", "gtau")
"""Valve-file parameters that must be > 0 (a mass, a resistance, ... of zero or below is not a valve)."""
NON_NEGATIVE = ("k", "C", "Fc", "sigma1", "sigma2", "Fv")
"""Valve-file parameters that must be >= 0."""
VALVE_FILE_KEYS = ("preset", "friction", "output", "params", "effects", "controller", "identification", "diagnosis")
"""The top-level keys of a valve file (contract.md; `identification` and `diagnosis` are written by those
commands and ignored on reading)."""

# Thesis Table 1 / Appendix 1.
THESIS = dict(m=0.4, R=100.0, L=0.1, alpha=20.0, k=17000.0, C=0.2, Kq=1e5,
              Fc=0.1, Fs=0.2, vs=1e-4, sigma0=1e5, sigma1=470.0, sigma2=0.2, Vmax=12.0)


def _f(x):
    return jnp.asarray(x, dtype=float)


def thesis(output: AbstractOutput = FlowOutput()) -> Valve:
    """The `thesis` preset (Table 1 / Appendix 1): LuGre friction (eq. 5-7) and
    flow output Q = Kq x (eq. 10), Kq = 1e5 (L/min)/m.

    **Arguments:**

    - `output`: the output map, taken as given (its parameters become float
      arrays): `FlowOutput()` (default, Kq = 1e5 (L/min)/m), or
      `PressureOutput()` for the AP04G2YR relief valve's set pressure
      p = p0 + Kp x (bar), Kp = 350 bar / x(12 V), p0 = 0 bar. The strings
      `"flow"` / `"pressure"` are deprecated.

    **Returns:** the `Valve` (SI parameters: m 0.4 kg, R 100 Ohm, L 0.1 H, alpha
    20 N/A, k 17000 N/m, C 0.2 N s/m, Fc 0.1 N, Fs 0.2 N, vs 1e-4 m/s,
    sigma0 1e5 N/m, sigma1 470 N s/m, sigma2 0.2 N s/m, Vmax 12 V).
    """
    p = THESIS
    fr = LuGre(Fc=_f(p["Fc"]), Fs=_f(p["Fs"]), vs=_f(p["vs"]), sigma0=_f(p["sigma0"]),
               sigma1=_f(p["sigma1"]), sigma2=_f(p["sigma2"]))
    out = jax.tree_util.tree_map(_f, as_output(output))
    return Valve(m=_f(p["m"]), R=_f(p["R"]), L=_f(p["L"]), alpha=_f(p["alpha"]),
                 k=_f(p["k"]), C=_f(p["C"]), friction=fr, output=out, Vmax=_f(p["Vmax"]))


# The `emps` preset: rough nameplate-like values (not the benchmark's published estimates, which the fit
# is meant to find): a 100 kg axis, the drive gain of the benchmark description (a constant of the
# amplifier and screw, not fitted by default), LuGre without a Stribeck peak.
EMPS = dict(M=100.0, Fv=100.0, gtau=35.15065188, offset=0.0, Fc=10.0, Fs=12.0, vs=0.01, sigma0=1e6,
            sigma1=1e4, sigma2=0.0)
EMPS_CONTROLLER = dict(kind="pd_velocity", kp=160.18, kv=243.45, u_max=10.0, dt=1e-3, position_filter=[0.5, 0.5])
"""The EMPS benchmark's controller (its description; contract.md)."""
EMPS_EPS_V = 1e-5
"""The smoothing scale of sign(v) (m/s) of the `emps` preset's Coulomb-type friction laws (with it the closed
loop agrees with the exact sticking Coulomb law of tests/reference.py to 0.05 % in u)."""


def _friction_of(name: str, params: dict, defaults: dict, eps_v: float | None = None):
    """The friction law `name` with its parameters from `params`, else `defaults`, else 0 (and the
    smoothing scale `eps_v` of a Coulomb-type law, when given)."""
    cls = FRICTION_MODELS[name]
    fields = [f.name for f in dataclasses.fields(cls) if not f.metadata.get("static", False)]
    kw = {k: _f(params.get(k, defaults.get(k, 0.0))) for k in fields}
    if eps_v is not None and "eps_v" in [f.name for f in dataclasses.fields(cls)] and cls is not LuGre:
        kw["eps_v"] = eps_v
    return cls(**kw)


def emps(friction: str = "lugre", controller: dict | None = None) -> Axis:
    """The `emps` preset (contract.md, "Closed-loop records"): the EMPS
    positioning axis of Janot, Gautier and Brunot (2019), a mass on friction
    driven by the force gtau u in closed loop under the `pd_velocity`
    controller.

    **Arguments:**

    - `friction`: the friction law's name (`FRICTION_MODELS`: "lugre",
      "coulomb", "coulomb_viscous", ...; its viscous term `sigma2` is 0, `Fv`
      is the viscous friction).
    - `controller`: the valve file's `"controller"` block (default
      `EMPS_CONTROLLER`, the benchmark's).

    **Returns:** the `Axis` (M 100 kg, Fv 100 N s/m, gtau 35.15 N/V, offset
    0 N, Fc 10 N, Fs 12 N, vs 0.01 m/s, sigma0 1e6 N/m, sigma1 1e4 N s/m:
    rough values for the fit to start from).
    """
    c = dict(EMPS_CONTROLLER)
    c.update(controller or {})
    kind = c.pop("kind")
    ctrl = CONTROLLERS[kind](kp=_f(c["kp"]), kv=_f(c["kv"]), u_max=_f(c["u_max"]), dt=float(c["dt"]),
                             position_filter=tuple(float(x) for x in c["position_filter"]))
    p = EMPS
    return Axis(M=_f(p["M"]), Fv=_f(p["Fv"]), gtau=_f(p["gtau"]), offset=_f(p["offset"]),
                friction=_friction_of(friction, {}, p, EMPS_EPS_V), controller=ctrl)


PRESETS = {"thesis": thesis, "emps": emps}


def _where(valve: Valve | Axis, name: str):
    """A function locating parameter `name` inside `valve` (for eqx.tree_at)."""
    if name in (AXIS_CORE if isinstance(valve, Axis) else CORE):
        return lambda vl: getattr(vl, name)
    if isinstance(valve, Axis) and "." not in name:
        if hasattr(valve.friction, name) and name != "n_states":
            return lambda vl: getattr(vl.friction, name)
        raise KeyError(f"unknown parameter {name!r}; this axis has {param_names(valve)}")
    if "." in name:
        eff, par = name.split(".", 1)
        idx = [e.name for e in valve.effects].index(eff) if eff in [e.name for e in valve.effects] else None
        if idx is None:
            raise KeyError(f"valve has no effect {eff!r} (parameter {name!r})")
        if not hasattr(valve.effects[idx], par):
            raise KeyError(f"effect {eff!r} has no parameter {par!r}")
        return lambda vl: getattr(vl.effects[idx], par)
    if hasattr(valve.friction, name) and name not in ("n_states",):
        return lambda vl: getattr(vl.friction, name)
    if hasattr(valve.output, name) and name not in ("name", "unit"):
        return lambda vl: getattr(vl.output, name)
    raise KeyError(f"unknown parameter {name!r}; this valve has {param_names(valve)}")


def param_names(valve: Valve) -> list[str]:
    """All flat parameter names of `valve`.

    **Arguments:**

    - `valve`: the `Valve`.

    **Returns:** the core names, then the friction's and the output's, then the
    effects' as `<effect>.<param>` (units in `UNITS`).
    """
    if isinstance(valve, Axis):
        return list(AXIS_CORE) + [f.name for f in dataclasses.fields(valve.friction)
                                  if not f.metadata.get("static", False)] + [
            f"{e.name}.{k}" for e in valve.effects for k in effect_params(e)]
    names = list(CORE)
    for obj in (valve.friction, valve.output):
        names += [f.name for f in dataclasses.fields(obj) if not f.metadata.get("static", False)]
    for e in valve.effects:
        names += [f"{e.name}.{k}" for k in effect_params(e)]
    return names


def get_param(valve: Valve, name: str) -> Float[ArrayLike, ""]:
    """One parameter of `valve` by its flat name (SI; see `UNITS`).

    **Arguments:**

    - `valve`: the valve.
    - `name`: the flat name (`param_names(valve)`, e.g. "Fc" or "sensor_lag.tau").

    **Returns:** the value (SI unit of `UNITS[name]`; a 0-d array or float).

    **Raises:** `KeyError` for a name the valve does not have.
    """
    return _where(valve, name)(valve)


def get_params(valve: Valve, names: list[str] | None = None) -> dict[str, Float[ArrayLike, ""]]:
    """The named parameters of `valve` as a dict of flat name -> value.

    **Arguments:**

    - `valve`: the valve.
    - `names`: flat names; default all of `param_names(valve)`.

    **Returns:** a dict of flat name -> value (SI, see `UNITS`).
    """
    names = param_names(valve) if names is None else names
    return {n: get_param(valve, n) for n in names}


def set_params(valve: Valve, values: dict[str, RealScalarLike]) -> Valve:
    """A copy of `valve` with the named parameters replaced.

    **Arguments:**

    - `valve`: the `Valve`.
    - `values`: flat name -> value (SI; see `UNITS`). Values may be traced, so
      `jax.jacfwd` of a function of `set_params(valve, {...})` works.

    **Returns:** the new `Valve`.

    **Raises:** `KeyError` for an unknown name.
    """
    for name, val in values.items():
        valve = eqx.tree_at(_where(valve, name), valve, jnp.asarray(val, dtype=float))
    return valve


def valve_to_dict(valve: Valve, preset: str = "thesis", extra: dict | None = None) -> dict:
    """The contract's valve-file dictionary (contract.md, "Valve file").

    **Arguments:**

    - `valve`: the `Valve`.
    - `preset`: the preset it is based on.
    - `extra`: further top-level keys (e.g. standard errors and fit statistics).

    **Returns:** `{"preset", "friction", "output", "params", "effects", ...extra}`
    with SI floats.
    """
    core = {n: float(get_param(valve, n)) for n in param_names(valve) if "." not in n}
    if isinstance(valve, Axis):
        c = valve.controller
        d = {"preset": "emps", "friction": _friction_name(valve), "params": core,
             "controller": {"kind": next(k for k, cls in CONTROLLERS.items() if type(c) is cls), "kp": float(c.kp),
                            "kv": float(c.kv), "u_max": float(c.u_max), "dt": float(c.dt),
                            "position_filter": list(c.position_filter)}}
        if valve.effects:
            d["effects"] = {e.name: effect_params(e) for e in valve.effects}
        if extra:
            d.update(extra)
        return d
    d = {"preset": preset, "friction": _friction_name(valve), "output": valve.output.name,
         "params": core,
         "effects": {e.name: effect_params(e) for e in valve.effects}}
    if extra:
        d.update(extra)
    return d


def _friction_name(valve):
    for k, cls in FRICTION_MODELS.items():
        if type(valve.friction) is cls:
            return k
    return type(valve.friction).__name__


def valve_from_dict(d: dict, source: str = "<dict>") -> Valve:
    """Build a valve from the contract's valve-file dictionary.

    **Arguments:**

    - `d`: the dictionary (`preset`, `friction`, `output`, `params`, `effects`);
      parameters it omits take the preset's values.
    - `source`: the file name to put in error messages.

    **Returns:** the `Valve`.

    **Raises:** `ValveFileError` (a `ValueError`) naming `source` and the key
    for contents that are not an object, an unknown top-level key, preset,
    friction model, effect or parameter, a non-numeric or non-finite value,
    or a value of the wrong sign (`POSITIVE`, `NON_NEGATIVE`). Fs < Fc gives a
    `ValvejaxWarning` (allowed, but usually a swapped pair).
    """
    if not isinstance(d, dict):
        raise ValveFileError(f"{source}: a valve file must be a JSON object {{\"preset\": ..., \"params\": {{...}}}}, "
                             f"not a {type(d).__name__}")
    unknown = [k for k in d if k not in VALVE_FILE_KEYS]
    if unknown:
        raise ValveFileError(f"{source}: unknown top-level key(s) {unknown}; known: {list(VALVE_FILE_KEYS)}")
    for key in ("params", "effects"):
        if d.get(key) is not None and not isinstance(d[key], dict):
            raise ValveFileError(f"{source}: {key!r} must be an object of name: value, not a {type(d[key]).__name__}")
    preset = d.get("preset", "thesis")
    if preset not in PRESETS:
        raise ValveFileError(f"{source}: unknown preset {preset!r}; known: {sorted(PRESETS)}")
    if preset == "emps":
        return _axis_from_dict(d, source)
    if d.get("controller") is not None:
        raise ValveFileError(f"{source}: a 'controller' block belongs to a closed-loop preset (\"emps\"), "
                             f"not to {preset!r}")
    out = d.get("output", "q")
    if out not in ("q", "flow", "p", "pressure"):
        raise ValveFileError(f"{source}: unknown output {out!r}; known: 'q' (flow) or 'p' (pressure)")
    valve = PRESETS[preset](PressureOutput() if out == "p" or out == "pressure" else FlowOutput())
    params = _checked_params(d, source)
    fname = d.get("friction", "lugre")
    if fname != "lugre":
        if fname not in FRICTION_MODELS:
            raise ValveFileError(f"{source}: unknown friction model {fname!r}; known: {sorted(FRICTION_MODELS)}")
        valve = eqx.tree_at(lambda a: a.friction, valve, _friction_of(fname, params, THESIS))
    valve = _with_effects(valve, d, source)
    known = set(param_names(valve))
    bad = [k for k in params if k not in known]
    if bad:
        raise ValveFileError(f"{source}: unknown parameter(s) {bad}; known: {sorted(known)}")
    fc, fs = params.get("Fc"), params.get("Fs")
    if fc is not None or fs is not None:
        fc = float(fc) if fc is not None else float(get_param(valve, "Fc")) if "Fc" in known else None
        fs = float(fs) if fs is not None else float(get_param(valve, "Fs")) if "Fs" in known else None
        if fc is not None and fs is not None and fs < fc:
            warnings.warn(f"{source}: Fs = {fs:g} N is below Fc = {fc:g} N: no stiction peak (a static level "
                          "below the sliding one; meant only for a contact that slides more easily at rest, "
                          "usually a swapped pair)", ValvejaxWarning, stacklevel=3)
    return set_params(valve, {k: float(v) for k, v in params.items()})


def _checked_params(d: dict, source: str) -> dict:
    """The valve file's `params`, each a finite number of the right sign (`ValveFileError` naming the key)."""
    params = d.get("params", {}) or {}
    for k, val in params.items():
        try:
            fv = float(val)
        except (TypeError, ValueError):
            raise ValveFileError(f"{source}: parameter {k!r} is not a number: {val!r}") from None
        if not math.isfinite(fv):
            raise ValveFileError(f"{source}: parameter {k!r} is not finite: {val!r}")
        if k in POSITIVE and not fv > 0:
            raise ValveFileError(f"{source}: parameter {k!r} = {val!r} must be > 0 ({UNITS.get(k, '')})")
        if k in NON_NEGATIVE and not fv >= 0:
            raise ValveFileError(f"{source}: parameter {k!r} = {val!r} must be >= 0 ({UNITS.get(k, '')})")
    return params


def _with_effects(model, d: dict, source: str):
    """`model` (a `Valve` or an `Axis`) with the valve file's `effects` added."""
    for name, pars in (d.get("effects") or {}).items():
        if name not in EFFECTS:
            raise ValveFileError(f"{source}: unknown effect {name!r}; known: {sorted(EFFECTS)}")
        if pars is not None and not isinstance(pars, dict):
            raise ValveFileError(f"{source}: effect {name!r}: its parameters must be an object, not {pars!r}")
        try:
            model = model.with_effect(make_effect(name, **(pars or {})))
        except (TypeError, ValueError) as exc:
            raise ValveFileError(f"{source}: effect {name!r}: {exc}") from None
    return model


def _axis_from_dict(d: dict, source: str) -> Axis:
    """The `emps` preset's valve file (contract.md, "Closed-loop records")."""
    if d.get("output"):
        raise ValveFileError(f"{source}: 'output' is not part of an 'emps' valve file (its output is the position)")
    fname = d.get("friction", "lugre")
    if fname not in FRICTION_MODELS:
        raise ValveFileError(f"{source}: unknown friction model {fname!r}; known: {sorted(FRICTION_MODELS)}")
    ctrl = d.get("controller") or {}
    if not isinstance(ctrl, dict):
        raise ValveFileError(f"{source}: 'controller' must be an object, not {ctrl!r}")
    kind = ctrl.get("kind", "pd_velocity")
    if kind not in CONTROLLERS:
        raise ValveFileError(f"{source}: controller: unknown kind {kind!r}; known: {sorted(CONTROLLERS)}")
    unknown = [k for k in ctrl if k not in EMPS_CONTROLLER]
    if unknown:
        raise ValveFileError(f"{source}: controller: unknown key(s) {unknown}; known: {sorted(EMPS_CONTROLLER)}")
    for k in ("kp", "kv", "u_max", "dt"):
        if k in ctrl:
            try:
                fv = float(ctrl[k])
            except (TypeError, ValueError):
                raise ValveFileError(f"{source}: controller: {k!r} is not a number: {ctrl[k]!r}") from None
            if not (math.isfinite(fv) and fv > 0):
                raise ValveFileError(f"{source}: controller: {k!r} = {ctrl[k]!r} must be finite and > 0")
    pf = ctrl.get("position_filter", EMPS_CONTROLLER["position_filter"])
    if not (isinstance(pf, (list, tuple)) and len(pf) == 2 and all(isinstance(x, (int, float)) for x in pf)):
        raise ValveFileError(f"{source}: controller: 'position_filter' must be two numbers [c0, c1], not {pf!r}")
    params = _checked_params(d, source)
    axis = emps(fname, {**ctrl, "kind": kind})
    axis = _with_effects(axis, d, source)
    known = set(param_names(axis))
    bad = [k for k in params if k not in known]
    if bad:
        raise ValveFileError(f"{source}: unknown parameter(s) {bad}; known: {sorted(known)}")
    if fname != "lugre" and "Fs" not in params and "Fs" in known:  # no Stribeck peak unless asked for
        params = {**params, "Fs": params.get("Fc", EMPS["Fc"])}
    return set_params(axis, {k: float(v) for k, v in params.items()})
