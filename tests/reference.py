"""An independent NumPy/SciPy implementation of the thesis valve (eq. 5-8,
10) for reference solutions: written from the equations, sharing no code with
valvejax, integrated with DOP853 at tight tolerance piecewise between the
ramp corners.

Besides the original `reference()` (voltage drive, no effects):
`simulate_valve` (voltage or current drive, dither, the contract's ten
effects written from the physics plus two outside the library), `make_log` /
`write_csv` (the contract's CSV, with noise and offsets), random cases for
identification (`random_identification_case`) and blind diagnosis
(`random_diagnosis_case`), and the EMPS closed loop (`emps_closed_loop`).
Never import valvejax here: this is the oracle the tests judge it against.
"""

import dataclasses
import gzip
import os
import math
import time as _time

import numpy as np
from scipy.integrate import solve_ivp

P = dict(m=0.4, R=100.0, L=0.1, alpha=20.0, k=17000.0, C=0.2, Kq=1e5,
         Fc=0.1, Fs=0.2, vs=1e-4, sigma0=1e5, sigma1=470.0, sigma2=0.2)


def ramp_command(knots):
    """knots: list of (t, u). Returns u(t) and the corner times."""
    ts = np.array([k[0] for k in knots], float)
    us = np.array([k[1] for k in knots], float)
    return (lambda t: float(np.interp(t, ts, us))), list(ts)


def thesis_sim_knots(scale=1.0, Vmax=12.0):
    s = scale
    return [(0, 0), (5 * s, Vmax), (7.5 * s, Vmax), (12.5 * s, 0), (15 * s, 0)]


def rhs_factory(p, u_of_t, dither=None, eps_v=1e-9):
    A, f = dither if dither else (0.0, 0.0)

    def rhs(t, y):
        i, x, v, z = y
        u = u_of_t(t) + A / 100.0 * 12.0 * np.sin(2 * np.pi * f * t)
        u = min(max(u, 0.0), 12.0)
        g = p["Fc"] + (p["Fs"] - p["Fc"]) * np.exp(-((v / p["vs"]) ** 2))
        absv = np.sqrt(v * v + eps_v * eps_v) - eps_v
        zdot = v - p["sigma0"] * absv * z / g
        F = p["sigma0"] * z + p["sigma1"] * zdot + p["sigma2"] * v
        di = (u - p["R"] * i - p["alpha"] * v) / p["L"]
        dv = (p["alpha"] * i - p["k"] * x - p["C"] * v - F) / p["m"]
        return [di, v, dv, zdot]

    return rhs


def reference(knots, t_eval, dither=None, p=P, rtol=1e-10, atol=(1e-13, 1e-15, 1e-13, 1e-17)):
    """Integrate piecewise between corners; returns (t, u_cmd, x, q)."""
    u_of_t, corners = ramp_command(knots)
    rhs = rhs_factory(p, u_of_t, dither)
    y = np.zeros(4)
    out = []
    for a, b in zip(corners[:-1], corners[1:]):
        te = t_eval[(t_eval >= a) & (t_eval < b)] if b < corners[-1] else t_eval[(t_eval >= a) & (t_eval <= b)]
        sol = solve_ivp(rhs, (a, b), y, method="DOP853", rtol=rtol, atol=np.asarray(atol),
                        t_eval=te, dense_output=False)
        assert sol.success, sol.message
        out.append(sol.y)
        sol_end = solve_ivp(rhs, (te[-1] if len(te) else a, b), sol.y[:, -1] if len(te) else y,
                            method="DOP853", rtol=rtol, atol=np.asarray(atol))
        y = sol_end.y[:, -1]
    Y = np.concatenate(out, axis=1)
    u_cmd = np.array([u_of_t(t) for t in t_eval])
    return t_eval, u_cmd, Y[1], p["Kq"] * Y[1]


# ===========================================================================
# A general valve simulator, its effects, log writing, random test cases and
# the EMPS closed loop. Written from the physics (thesis eq. 5-10, the
# contract's effect list, the EMPS benchmark description) in NumPy/SciPy; it
# never imports valvejax, so the tests can judge valvejax against it.
#
# Units (SI unless stated): t s, u V, i A, x m, v m/s, z m (bristle
# deflection), forces N, flow q in the unit of Kq (L/min for the thesis
# valve, Kq in (L/min)/m), pressures bar, frequencies Hz, dither amplitude in
# % of Vmax.
# ===========================================================================

#: the thesis valve (Table 1) under the contract's flat parameter names
THESIS = dict(P, Vmax=12.0)
PARAM_NAMES = ("m", "R", "L", "alpha", "k", "C", "Kq", "Fc", "Fs", "vs", "sigma0", "sigma1", "sigma2",
               "Vmax")
FRICTION_NAMES = ("Fc", "Fs", "vs", "sigma0", "sigma1", "sigma2")
EPS_V = 1e-9  # m/s: |v| ~ sqrt(v^2 + eps^2) - eps, the same smoothing scale as valvejax's LuGre

#: the contract's ten effects: {name: {parameter: typical value (SI)}}. The
#: parameter names and meanings are those of valvejax's effects (the
#: contract's candidate library); the typical strengths are the same numbers.
TYPICAL = {
    "magnetic_hysteresis": {"w": 2e-3},  # A, half-width of the play on the current
    "force_saturation": {"s": 0.3},  # -, (F_ref / Fsat)^2, F_ref = alpha Vmax / R
    "stroke_force": {"kx": 1000.0},  # 1/m, F = F0 (1 + kx x)
    "flow_force": {"Kf": 17.0},  # N/(m bar), F = -Kf dp x, dp = 100 bar
    "overlap": {"xd": 1.4e-5},  # m, dead band of the output map
    "sensor_lag": {"tau": 0.02},  # s, first-order lag of the output sensor
    "coil_drift": {"rate": 5e-3},  # 1/s, R(t) = R (1 + rate t)
    "position_friction": {"kx": 3000.0},  # 1/m, Fc, Fs x exp(kx x)
    "pressure_friction": {"kp": 5e-3},  # 1/bar, Fc, Fs x exp(kp p), p = 100 bar (x / 1.4e-4 m)^2
    "pwm_ripple": {"A": 2e-3},  # A, i_mag = i + A sin(2 pi 200 Hz t)
}
LIBRARY = tuple(TYPICAL)
#: two effects outside the library (not in valvejax): a supply-pressure ripple
#: on the flow and friction that varies periodically along the stroke
OUTSIDE = {
    "supply_ripple": {"a": 0.02, "f_hz": 20.0, "phase": 0.0},  # -, Hz, rad: q x (1 + a sin(2 pi f t + phase))
    "periodic_friction": {"b": 0.25, "lam": 5e-5},  # -, m: Fc, Fs x (1 + b sin(2 pi x / lam))
}
#: fixed (non-fitted) constants of some effects, overridable in the effect's dict
EFFECT_CONSTANTS = {
    "flow_force": {"dp_bar": 100.0},
    "pressure_friction": {"p_full_bar": 100.0, "x_full": 1.4e-4},
    "pwm_ripple": {"frequency_hz": 200.0},
}
#: the parameter that sets each effect's strength (scaled by the generators)
STRENGTH_PARAM = {**{k: next(iter(v)) for k, v in TYPICAL.items()}, "supply_ripple": "a",
                  "periodic_friction": "b"}


def full_params(params=None):
    """The thesis parameters with `params` (flat contract names) laid over them."""
    p = dict(THESIS)
    if params:
        unknown = set(params) - set(PARAM_NAMES)
        if unknown:
            raise ValueError(f"unknown parameter(s) {sorted(unknown)}; known: {PARAM_NAMES}")
        p.update({k: float(v) for k, v in params.items()})
    return p


def _effect_values(effects):
    """{name: {param: value}} with each effect's typical values and constants
    filled in where a parameter is not given."""
    out = {}
    for name, given in (effects or {}).items():
        if name not in TYPICAL and name not in OUTSIDE:
            raise ValueError(f"unknown effect {name!r}; known: {sorted(TYPICAL) + sorted(OUTSIDE)}")
        base = dict(TYPICAL.get(name, OUTSIDE.get(name)))
        base.update(EFFECT_CONSTANTS.get(name, {}))
        unknown = set(given or {}) - set(base)
        if unknown:
            raise ValueError(f"effect {name!r} has no parameter(s) {sorted(unknown)}; it has {sorted(base)}")
        base.update({k: float(v) for k, v in (given or {}).items()})
        out[name] = base
    return out


@dataclasses.dataclass
class Simulation:
    """A simulated run at the sample times t (s): u_cmd the command (V), u the
    voltage (V: command + dither, clipped to [0, Vmax]; for a current drive
    the amplifier's command), i the coil current (A), i_mag the magnetising
    current after magnetic hysteresis and PWM ripple (A), x (m), v (m/s), z
    (m), q the measured output (Kq's unit, after overlap, supply ripple and
    sensor lag). wall_s: the integration's wall time (s)."""

    t: np.ndarray
    u_cmd: np.ndarray
    u: np.ndarray
    i: np.ndarray
    i_mag: np.ndarray
    x: np.ndarray
    v: np.ndarray
    z: np.ndarray
    q: np.ndarray
    nfev: int = 0
    wall_s: float = 0.0


def _segments(knots):
    ts = [float(k[0]) for k in knots]
    us = [float(k[1]) for k in knots]
    segs = []
    for j in range(len(ts) - 1):
        a, b = ts[j], ts[j + 1]
        if b > a:
            segs.append((a, b, us[j], (us[j + 1] - us[j]) / (b - a)))
    return segs


def _make_rhs(p, eff, drive, dither, seg, layout, mode=0):
    """The vector field on one command segment seg = (t0, t1, u0, slope),
    and aux(t, y) -> (i, di/dt) for the play operator's events.

    Pure-Python floats (math, not NumPy) for speed. State: [i (voltage drive
    only), x, v, z, play p (magnetic_hysteresis), sensor s (sensor_lag)].
    mode (magnetic_hysteresis only): 0 inside the play's band (p held), +1
    pushed by its lower edge (p = i - w follows i), -1 by its upper edge."""
    m, R, L, alpha, k, C, Kq = (p[n] for n in ("m", "R", "L", "alpha", "k", "C", "Kq"))
    Fc, Fs, vs, s0, s1, s2, Vmax = (p[n] for n in ("Fc", "Fs", "vs", "sigma0", "sigma1", "sigma2", "Vmax"))
    dFs = Fs - Fc
    t0, _, u0, slope = seg
    dA = (dither[0] / 100.0 * Vmax) if dither else 0.0
    dw = (2.0 * math.pi * dither[1]) if dither else 0.0
    dph = (dither[2] if (dither and len(dither) > 2) else 0.0)
    voltage = drive == "voltage"
    ki, kx = layout["i"], layout["x"]
    kp_, ks_ = layout.get("p"), layout.get("s")
    n = layout["n"]
    # effect constants (0 or None = off)
    drift = eff["coil_drift"]["rate"] if "coil_drift" in eff else 0.0
    w_play = eff["magnetic_hysteresis"]["w"] if "magnetic_hysteresis" in eff else None
    rip_A = eff["pwm_ripple"]["A"] if "pwm_ripple" in eff else 0.0
    rip_w = 2.0 * math.pi * eff["pwm_ripple"]["frequency_hz"] if "pwm_ripple" in eff else 0.0
    sat = eff["force_saturation"]["s"] if "force_saturation" in eff else 0.0
    Fsat = (alpha * Vmax / R) / math.sqrt(sat) if sat > 0 else None
    kx_stroke = eff["stroke_force"]["kx"] if "stroke_force" in eff else 0.0
    k_flow = eff["flow_force"]["Kf"] * eff["flow_force"]["dp_bar"] if "flow_force" in eff else 0.0
    kx_fric = eff["position_friction"]["kx"] if "position_friction" in eff else 0.0
    if "pressure_friction" in eff:
        pf = eff["pressure_friction"]
        kp_fric = pf["kp"] * pf["p_full_bar"] / pf["x_full"] ** 2  # exponent per m^2
    else:
        kp_fric = 0.0
    b_per = eff["periodic_friction"]["b"] if "periodic_friction" in eff else 0.0
    k_per = 2.0 * math.pi / eff["periodic_friction"]["lam"] if "periodic_friction" in eff else 0.0
    xd = eff["overlap"]["xd"] if "overlap" in eff else 0.0
    tau = eff["sensor_lag"]["tau"] if "sensor_lag" in eff else 0.0
    a_sup = eff["supply_ripple"]["a"] if "supply_ripple" in eff else 0.0
    w_sup = 2.0 * math.pi * eff["supply_ripple"]["f_hz"] if "supply_ripple" in eff else 0.0
    ph_sup = eff["supply_ripple"]["phase"] if "supply_ripple" in eff else 0.0
    exp, sqrt, sin, cos, tanh = math.exp, math.sqrt, math.sin, math.cos, math.tanh
    eps2 = EPS_V * EPS_V

    def rhs(t, y):
        try:
            return _rhs(t, y.tolist())
        except (OverflowError, ZeroDivisionError, ValueError):
            # a wild trial stage (huge x or v): NaN makes the solver reject the step
            return [math.nan] * n

    def _drive(t):
        """The voltage (command + dither through an averaged PWM, clipped to
        [0, Vmax]) and its time derivative."""
        ud = u0 + slope * (t - t0)
        dud = slope
        if dA:
            ph = dw * t + dph
            ud += dA * sin(ph)
            dud += dA * dw * cos(ph)
        if ud <= 0.0:
            u, dud = 0.0, 0.0
        elif ud >= Vmax:
            u, dud = Vmax, 0.0
        else:
            u = ud
        return u, dud

    def _rhs(t, y):
        dy = [0.0] * n
        u, dud = _drive(t)
        x, v, z = y[kx], y[kx + 1], y[kx + 2]
        if voltage:
            i = y[ki]
            Rt = R * (1.0 + drift * t) if drift else R
            di = (u - Rt * i - alpha * v) / L
            dy[ki] = di
        else:  # a current-controlled amplifier: i = u / R exactly
            i = u / R
            di = dud / R
        # magnetising current
        im = i
        if w_play is not None:
            # true play (backlash) operator of half-width w: p is held inside
            # the band and follows i while an edge pushes it (mode +-1); the
            # mode switches at events (simulate_valve), so the field stays smooth
            if mode:
                dy[kp_] = di
            im = min(max(y[kp_], i - w_play), i + w_play)
        if rip_A:
            im += rip_A * sin(rip_w * t)
        F = alpha * im
        if Fsat is not None:
            F = Fsat * tanh(F / Fsat)
        if kx_stroke:
            F *= 1.0 + kx_stroke * x
        if k_flow:
            F -= k_flow * x
        gain = 1.0
        if kx_fric:
            gain *= exp(min(kx_fric * x, 700.0))  # (clamped: trial stages may overshoot)
        if kp_fric:
            gain *= exp(min(kp_fric * x * x, 700.0))
        if b_per:
            gain *= 1.0 + b_per * sin(k_per * x)
        rv = v / vs
        g = gain * (Fc + dFs * exp(-rv * rv))
        absv = sqrt(v * v + eps2) - EPS_V
        zd = v - s0 * absv * z / g
        Ff = s0 * z + s1 * zd + s2 * v
        dy[kx] = v
        dy[kx + 1] = (F - k * x - C * v - Ff) / m
        dy[kx + 2] = zd
        if ks_ is not None:
            xo = x - min(max(x, -xd), xd) if xd else x
            yr = Kq * xo
            if a_sup:
                yr *= 1.0 + a_sup * sin(w_sup * t + ph_sup)
            dy[ks_] = (yr - y[ks_]) / tau
        return dy

    def auxv(tt, Yg):
        """(i, di/dt) at many times tt (n,) and states Yg (n, n_states), vectorised."""
        ud = u0 + slope * (tt - t0)
        dud = np.full_like(tt, slope)
        if dA:
            ph = dw * tt + dph
            ud = ud + dA * np.sin(ph)
            dud = dud + dA * dw * np.cos(ph)
        clipped = (ud <= 0.0) | (ud >= Vmax)
        u = np.clip(ud, 0.0, Vmax)
        dud = np.where(clipped, 0.0, dud)
        if voltage:
            i = Yg[:, ki]
            Rt = R * (1.0 + drift * tt) if drift else R
            return i, (u - Rt * i - alpha * Yg[:, kx + 1]) / L
        return u / R, dud / R

    rhs.auxv = auxv

    def aux(t, y):
        """(i, di/dt) at (t, y), as in the field."""
        u, dud = _drive(t)
        if voltage:
            i = float(y[ki])
            Rt = R * (1.0 + drift * t) if drift else R
            return i, (u - Rt * i - alpha * float(y[kx + 1])) / L
        return u / R, dud / R

    return rhs, aux


def _layout(drive, eff):
    lay, n = {}, 0
    if drive == "voltage":
        lay["i"], n = 0, 1
    else:
        lay["i"] = None
    lay["x"] = n
    n += 3
    if "magnetic_hysteresis" in eff:
        lay["p"], n = n, n + 1
    if "sensor_lag" in eff and eff["sensor_lag"]["tau"] > 0:
        lay["s"], n = n, n + 1
    lay["n"] = n
    return lay


#: absolute tolerance per state, as a multiple of rtol (the state's unit):
#: i 1e-3 A, x 1e-5 m, v 1e-3 m/s, z 1e-7 m, play 1e-3 A, sensor 1e-2 (output)
_ATOL_SCALE = {"i": 1e-3, "x": 1e-5, "v": 1e-3, "z": 1e-7, "p": 1e-3, "s": 1e-2}


def _atol(lay, rtol):
    a = np.zeros(lay["n"])
    if lay["i"] is not None:
        a[lay["i"]] = _ATOL_SCALE["i"]
    a[lay["x"]: lay["x"] + 3] = (_ATOL_SCALE["x"], _ATOL_SCALE["v"], _ATOL_SCALE["z"])
    for key in ("p", "s"):
        if lay.get(key) is not None:
            a[lay[key]] = _ATOL_SCALE[key]
    return rtol * a


def simulate_valve(params, knots, t_eval, *, drive="current", dither=None, effects=None, rtol=1e-10,
                   atol=None, method="DOP853", max_step=None) -> Simulation:
    """Simulate the thesis valve (eq. 5-10) with effects, from rest at x = 0.

    params: flat contract names (m kg, R Ohm, L H, alpha N/A, k N/m, C N s/m,
    Kq output/m, Fc Fs N, vs m/s, sigma0 N/m, sigma1 sigma2 N s/m, Vmax V);
    missing ones take the thesis values. knots: [(t s, u V), ...] the
    piecewise-linear command. t_eval: sample times (s), within the knots.
    drive: "current" (a current-controlled amplifier: i = clip(u_cmd +
    dither, 0, Vmax) / R exactly, no coil equation) or "voltage" (u = the
    same clipped voltage across the coil, L di/dt + R i = u - alpha v).
    dither: (amplitude % of Vmax, frequency Hz[, phase rad]) or None.
    effects: {name: {param: value}} (see TYPICAL, OUTSIDE; missing
    parameters take the typical value). Integrated by solve_ivp (`method`:
    DOP853 by default; LSODA or Radau for stiff friction) piecewise between
    the command's corners, rtol and a per-state atol (default rtol times
    _ATOL_SCALE). method="odeint": SciPy's odeint (LSODA in Fortran, the
    fastest here), for long logs.

    Differences from valvejax by design (the oracle uses the plain laws):
    magnetic_hysteresis is a true (rate-independent) play operator, not
    valvejax's play + 2 ms relaxation; sensor_lag is a true first-order lag,
    not valvejax's difference of two lags (reference lag tau0 = 1 ms);
    overlap is an exact dead zone (valvejax smooths it at 1e-8 m);
    coil_drift acts only through the coil equation (no effect with drive
    "current").
    """
    p = full_params(params)
    eff = _effect_values(effects)
    # (coil_drift with drive "current": no effect, the amplifier regulates the current)
    if drive not in ("current", "voltage"):
        raise ValueError("drive must be 'current' or 'voltage'")
    lay = _layout(drive, eff)
    t_eval = np.asarray(t_eval, float)
    segs = _segments(knots)
    if t_eval[0] < segs[0][0] - 1e-12 or t_eval[-1] > segs[-1][1] + 1e-12:
        raise ValueError("t_eval must lie within the command's knots")
    atol = _atol(lay, rtol) if atol is None else np.broadcast_to(np.asarray(atol, float), (lay["n"],))
    y = np.zeros(lay["n"])  # rest: i = 0 (u = 0), x = v = z = 0, play p = 0, sensor at Kq 0 = 0
    Y = np.empty((lay["n"], len(t_eval)))
    filled = np.zeros(len(t_eval), bool)
    nfev = 0
    from scipy.integrate import odeint

    w0 = _time.perf_counter()
    # trial stages far off (huge x, v) give NaN and are rejected by the
    # step control: keep NumPy quiet about them
    with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
        for js, seg in enumerate(segs):
            a, b = seg[0], seg[1]
            last = js == len(segs) - 1
            sel = np.nonzero((t_eval >= a) & ((t_eval <= b) if last else (t_eval < b)) & ~filled)[0]
            extra = not (len(sel) and t_eval[sel[-1]] >= b)
            te = np.concatenate([t_eval[sel], [b]]) if extra else t_eval[sel]
            if "magnetic_hysteresis" in eff:
                ys, nf = _integrate_play(p, eff, drive, dither, seg, lay, y, te, method, rtol, atol, max_step)
                nfev += nf
            elif method == "odeint":
                rhs, _ = _make_rhs(p, eff, drive, dither, seg, lay)
                tt = np.concatenate([[a], te]) if te[0] > a + 1e-9 * max(1.0, abs(a)) else te  # (a sample within 1 ns of a corner: from there)
                out, info = odeint(rhs, y, tt, tfirst=True, rtol=rtol, atol=atol, full_output=True,
                                   hmax=max_step or 0.0, mxstep=10 ** 7)
                if info["message"] != "Integration successful.":
                    raise RuntimeError(f"odeint failed on [{a}, {b}]: {info['message']}")
                nfev += int(info["nfe"][-1])
                ys = out[len(tt) - len(te):].T
            else:
                rhs, _ = _make_rhs(p, eff, drive, dither, seg, lay)
                kw = dict(max_step=max_step) if max_step else {}
                sol = solve_ivp(rhs, (a, b), y, method=method, rtol=rtol, atol=atol, t_eval=te, **kw)
                if not sol.success:
                    raise RuntimeError(f"solve_ivp failed on [{a}, {b}]: {sol.message}")
                nfev += sol.nfev
                ys = sol.y
            Y[:, sel] = ys[:, : len(sel)]
            filled[sel] = True
            y = ys[:, -1].copy()
    wall = _time.perf_counter() - w0
    return _observe(p, eff, drive, dither, knots, t_eval, Y, lay, nfev, wall)


def _integrate_play(p, eff, drive, dither, seg, lay, y, te, method, rtol, atol, max_step):
    """One command segment with a true play operator (magnetic_hysteresis):
    integrate mode by mode, switching at terminal events (inside the band ->
    an edge when |i - p| reaches w; an edge -> inside when di/dt changes
    sign), with solve_ivp's event location. Returns the states at te
    (te[-1] = the segment's end) and nfev. method "odeint" (no events in
    odeint) goes to _integrate_play_odeint."""
    if method == "odeint":
        return _integrate_play_odeint(p, eff, drive, dither, seg, lay, y, te, rtol, atol, max_step)
    a, b = seg[0], seg[1]
    w = eff["magnetic_hysteresis"]["w"]
    kp = lay["p"]
    dlt = 1e-9 * w + 1e-15  # A: an edge is reached at |i - p| = w + dlt (no re-trigger at a switch)
    meth = method
    kw = dict(max_step=max_step) if max_step else {}
    y = np.array(y, float)
    t, k, cols, nfev, stalls, mode = a, 0, [], 0, 0, None
    while True:
        _, aux = _make_rhs(p, eff, drive, dither, seg, lay, 0)
        i, di = aux(t, y)
        if mode is None:  # at the segment's start: from the state
            gap = i - y[kp]
            if gap >= w - dlt and di > 0.0:
                mode = 1
            elif -gap >= w - dlt and di < 0.0:
                mode = -1
            else:
                mode = 0
        # (after an event, `mode` is the one the event switched to)
        y[kp] = i - w if mode == 1 else (i + w if mode == -1 else min(max(y[kp], i - w), i + w))
        rhs, aux = _make_rhs(p, eff, drive, dither, seg, lay, mode)
        if mode == 0:
            def e_up(tt, yy):
                ii, _ = aux(tt, yy)
                return ii - yy[kp] - w - dlt

            def e_dn(tt, yy):
                ii, _ = aux(tt, yy)
                return yy[kp] - ii - w - dlt

            e_up.terminal = e_dn.terminal = True
            e_up.direction = e_dn.direction = 1
            events = [e_up, e_dn]
        else:
            def e_rev(tt, yy):
                return aux(tt, yy)[1]

            e_rev.terminal = True
            e_rev.direction = -mode
            events = [e_rev]
        sol = solve_ivp(rhs, (t, b), y, method=meth, rtol=rtol, atol=atol, t_eval=te[k:], events=events, **kw)
        if not sol.success:
            raise RuntimeError(f"solve_ivp failed on [{t}, {b}]: {sol.message}")
        nfev += sol.nfev
        if len(sol.t):
            cols.append(np.asarray(sol.y).reshape(len(y), -1))
            k += len(sol.t)
        if sol.status != 1:
            break
        j = [n for n, tv in enumerate(sol.t_events) if len(tv)][0]
        t_ev, y_ev = float(sol.t_events[j][0]), sol.y_events[j][0]
        mode = (1 if j == 0 else -1) if mode == 0 else 0  # edge reached / edge left
        stalls = stalls + 1 if t_ev - t <= 1e-12 * max(1.0, abs(t)) else 0
        if stalls > 50:
            raise RuntimeError(f"play operator stalls at t = {t}")
        t, y = t_ev, np.array(y_ev, float)
        if k >= len(te):  # every requested time done: the event hit the end
            break
    Ys = np.concatenate(cols, axis=1) if cols else np.zeros((len(y), 0))
    if Ys.shape[1] < len(te):  # an event at the very end of the segment
        Ys = np.concatenate([Ys, y[:, None]], axis=1)
    return Ys, nfev


def _hermite_root(t0, t1, i0, i1, d0, d1, target=None):
    """On the cubic Hermite interpolant of i through (t0, i0, d0), (t1, i1,
    d1): the first time where it reaches `target`, or (target None) where its
    derivative vanishes. None if there is no such time in [t0, t1]."""
    h = t1 - t0
    # i(s) = c0 + c1 s + c2 s^2 + c3 s^3, s in [0, 1]
    c0, c1 = i0, d0 * h
    c2 = 3 * (i1 - i0) - (2 * d0 + d1) * h
    c3 = 2 * (i0 - i1) + (d0 + d1) * h
    coef = [3 * c3, 2 * c2, c1] if target is None else [c3, c2, c1, c0 - target]
    r = np.roots(np.trim_zeros(np.asarray(coef, float), "f")) if np.any(coef) else []
    s = sorted(float(x.real) for x in np.atleast_1d(r)
               if abs(x.imag) < 1e-9 and -1e-12 <= x.real <= 1 + 1e-12)
    return t0 + min(max(s[0], 0.0), 1.0) * h if s else None


def _nearest(grid, tq):
    """Indices of the grid points nearest to tq (grid sorted)."""
    j = np.clip(np.searchsorted(grid, tq), 1, len(grid) - 1)
    return np.where(np.abs(grid[j - 1] - tq) <= np.abs(grid[j] - tq), j - 1, j)


def _integrate_play_odeint(p, eff, drive, dither, seg, lay, y, te, rtol, atol, max_step):
    """As _integrate_play, with odeint (no events there): integrate windows
    of 32 (with dither; 200 without) check intervals h (1/(40 f) with dither
    of f Hz, else 0.1 ms), look for the play's events at the check points,
    locate the first one on the cubic Hermite interpolant of the current
    (i and di/dt at both ends), integrate exactly to it and switch mode.
    (An excursion of i past an edge that starts and ends between two check
    points is missed.)"""
    from scipy.integrate import odeint

    a, b = seg[0], seg[1]
    w = eff["magnetic_hysteresis"]["w"]
    kp = lay["p"]
    dlt = 1e-9 * w + 1e-15
    h = min(1e-4, 1.0 / (40.0 * dither[1])) if dither else 1e-4
    W = (32 if dither else 200) * h
    hmax = max_step or 0.0
    y = np.array(y, float)
    out = np.empty((len(te), len(y)))
    t, k, nfev, mode = a, 0, 0, None

    def run(rhs, y0, grid):
        nonlocal nfev
        Yg, info = odeint(rhs, y0, grid, tfirst=True, rtol=rtol, atol=atol, full_output=True, hmax=hmax,
                          mxstep=10 ** 7)
        if info["message"] != "Integration successful.":
            raise RuntimeError(f"odeint failed on [{grid[0]}, {grid[-1]}]: {info['message']}")
        nfev += int(info["nfe"][-1])
        return Yg

    while True:
        rhs0, aux0 = _make_rhs(p, eff, drive, dither, seg, lay, 0)
        i, di = aux0(t, y)
        if mode is None:
            gap = i - y[kp]
            mode = 1 if (gap >= w - dlt and di > 0.0) else (-1 if (-gap >= w - dlt and di < 0.0) else 0)
        y[kp] = i - w if mode == 1 else (i + w if mode == -1 else min(max(y[kp], i - w), i + w))
        rhs, _ = _make_rhs(p, eff, drive, dither, seg, lay, mode)
        while k < len(te) and te[k] <= t:  # an output exactly at a switch
            out[k] = y
            k += 1
        if t >= b:
            break
        t_end = min(t + W, b)
        n_chk = max(1, int(math.ceil((t_end - t) / h - 1e-9)))
        k_end = k
        while k_end < len(te) and te[k_end] <= t_end:
            k_end += 1
        grid = np.unique(np.concatenate([[t], np.linspace(t, t_end, n_chk + 1)[1:], te[k:k_end]]))
        keep = np.concatenate([[True], np.diff(grid) > 1e-11 * (1.0 + abs(t))])
        grid = grid[keep]  # LSODA rejects output times closer than a few ulps
        if len(grid) < 2:  # within rounding of the segment's end
            out[k:k_end] = y
            k, t = k_end, b
            continue
        Yg = run(rhs, y, grid)
        ii, dii = rhs.auxv(grid, Yg)
        if mode == 0:
            hit = np.nonzero((ii - Yg[:, kp] - w - dlt >= 0) | (Yg[:, kp] - ii - w - dlt >= 0))[0]
        else:
            hit = np.nonzero(mode * dii <= 0)[0]
        hit = hit[hit > 0]
        if not len(hit):
            out[k:k_end] = Yg[_nearest(grid, te[k:k_end])]
            k, t, y = k_end, float(grid[-1]), Yg[-1].copy()
            continue
        j = int(hit[0])
        t0_, t1_ = float(grid[j - 1]), float(grid[j])
        if mode == 0:
            up = ii[j] - Yg[j, kp] - w - dlt >= 0
            target = Yg[j - 1, kp] + (w + dlt if up else -(w + dlt))
            t_r = _hermite_root(t0_, t1_, ii[j - 1], ii[j], dii[j - 1], dii[j], target)
            if t_r is None:  # fall back to the secant of the event function
                g0 = (ii[j - 1] - target) * (1 if up else -1)
                g1 = (ii[j] - target) * (1 if up else -1)
                t_r = t0_ + (t1_ - t0_) * (-g0) / (g1 - g0) if g1 != g0 else t1_
            new_mode = 1 if up else -1
        else:
            t_r = _hermite_root(t0_, t1_, ii[j - 1], ii[j], dii[j - 1], dii[j], None)
            if t_r is None:  # a kink (clipped drive): secant of di/dt
                g0, g1 = dii[j - 1], dii[j]
                t_r = t0_ + (t1_ - t0_) * g0 / (g0 - g1) if g0 != g1 else t1_
            new_mode = 0
        t_r = min(max(t_r, t0_), t1_)
        # accept the grid up to t0_, then integrate to the switch
        n_ok = int(np.searchsorted(te[k:k_end], t0_, side="right"))
        if n_ok:
            out[k:k + n_ok] = Yg[_nearest(grid, te[k:k + n_ok])]
            k += n_ok
        if t_r >= t1_:
            y_r = Yg[j].copy()
            t_r = t1_
        elif t_r > t0_ + 1e-11 * (1.0 + abs(t0_)):
            y_r = run(rhs, Yg[j - 1], np.array([t0_, t_r]))[-1].copy()
        else:
            y_r = Yg[j - 1].copy()
        t, y, mode = t_r, y_r, new_mode
    return out.T, nfev


def _observe(p, eff, drive, dither, knots, t, Y, lay, nfev, wall):
    """The observed signals at t from the states Y (vectorised NumPy, the same
    laws as _make_rhs)."""
    u_of_t = np.interp(t, [k[0] for k in knots], [k[1] for k in knots])
    ud = u_of_t.copy()
    if dither:
        ud = ud + dither[0] / 100.0 * p["Vmax"] * np.sin(2 * np.pi * dither[1] * t
                                                          + (dither[2] if len(dither) > 2 else 0.0))
    u = np.clip(ud, 0.0, p["Vmax"])
    x, v, z = Y[lay["x"]], Y[lay["x"] + 1], Y[lay["x"] + 2]
    i = Y[lay["i"]] if drive == "voltage" else u / p["R"]
    im = i.copy()
    if "magnetic_hysteresis" in eff:
        w = eff["magnetic_hysteresis"]["w"]
        im = np.clip(Y[lay["p"]], i - w, i + w)
    if "pwm_ripple" in eff:
        r = eff["pwm_ripple"]
        im = im + r["A"] * np.sin(2 * np.pi * r["frequency_hz"] * t)
    if lay.get("s") is not None:
        q = Y[lay["s"]].copy()
    else:
        xo = x
        if "overlap" in eff:
            xd = eff["overlap"]["xd"]
            xo = x - np.clip(x, -xd, xd)
        q = p["Kq"] * xo
        if "supply_ripple" in eff:
            s = eff["supply_ripple"]
            q = q * (1.0 + s["a"] * np.sin(2 * np.pi * s["f_hz"] * t + s["phase"]))
    return Simulation(t=t, u_cmd=u_of_t, u=u, i=i, i_mag=im, x=x, v=v, z=z, q=q, nfev=nfev, wall_s=wall)


# ---------------------------------------------------------------------------
# Logs (the contract's CSV): noise, offsets, metadata


@dataclasses.dataclass
class LogCase:
    """Everything a synthetic log is made from (the truth a test judges an
    estimate against).

    params: the true valve (flat contract names, SI; Kq (L/min)/m);
    effects: {name: {param: value}} hidden in the truth ({} for none);
    knots: the command [(t s, u V)]; protocol: its shape's name; fs:
    sampling rate (Hz); drive: "current" (current-controlled amplifier) or
    "voltage"; log_current: whether the log has the measured current column
    `i`; dither: (amplitude % of Vmax, frequency Hz, phase rad) or None;
    noise_pct: output noise std in % of the clean output span; noise_filter_hz:
    the sensor's first-order filter the noise goes through (None: white);
    current_noise_A: std of the measured current's Gaussian noise (A);
    offset_q: output sensor offset (output unit); offset_i: current sensor
    offset (A); rtol, method: the integration (see simulate_valve)."""

    seed: int
    params: dict
    knots: list
    protocol: str
    fs: float
    drive: str = "current"
    log_current: bool = True
    dither: tuple | None = None
    effects: dict = dataclasses.field(default_factory=dict)
    noise_pct: float = 0.5
    noise_filter_hz: float | None = None
    current_noise_A: float = 0.0
    offset_q: float = 0.0
    offset_i: float = 0.0
    rtol: float | None = None
    method: str = "odeint"

    @property
    def duration(self) -> float:
        return float(self.knots[-1][0] - self.knots[0][0])

    @property
    def friction(self) -> dict:
        """The true friction parameters (Fc, Fs N; vs m/s; sigma0 N/m; sigma1, sigma2 N s/m)."""
        return {k: self.params[k] for k in FRICTION_NAMES}

    @property
    def truth(self) -> dict:
        """Flat true values: valve parameters plus `effect.param` entries."""
        out = dict(self.params)
        for name, pr in self.effects.items():
            for k, v in pr.items():
                if k not in EFFECT_CONSTANTS.get(name, {}):
                    out[f"{name}.{k}"] = v
        return out

    def integration_rtol(self) -> float:
        """Default rtol: 1e-12 without dither (stick-slip events are sensitive
        to the tolerance: a marginal slip moves between 1e-10 and 1e-12),
        1e-7 with dither (measured: 3e-8 of the span from rtol 1e-10)."""
        if self.rtol is not None:
            return self.rtol
        dithered = self.dither is not None or "pwm_ripple" in self.effects
        return 1e-7 if dithered else 1e-12


@dataclasses.dataclass
class IdentificationCase(LogCase):
    """A random identification log (issue 12): friction drawn over the global range."""


@dataclasses.dataclass
class DiagnosisCase(LogCase):
    """A random hidden-effect log (issue 13). effect: the hidden effect's name
    (library or OUTSIDE) or None; strength: its size / typical."""

    effect: str | None = None
    strength: float = 0.0


def sample_times(duration, fs, t0=0.0):
    """Uniform sample times t0, t0 + 1/fs, ... up to t0 + duration (s)."""
    n = int(math.floor(duration * fs + 1e-9)) + 1
    return t0 + np.arange(n) / fs


def filtered_noise(rng, n, fs, cutoff_hz=None):
    """Unit-std Gaussian noise, optionally through a first-order low-pass
    y[k] = c y[k-1] + (1 - c) w[k], c = exp(-2 pi fc / fs), rescaled to unit
    std (its stationary std is sqrt((1 - c) / (1 + c))) and started in its
    stationary state."""
    w = rng.standard_normal(n)
    if not cutoff_hz or cutoff_hz >= 0.5 * fs:
        return w
    from scipy.signal import lfilter

    c = math.exp(-2.0 * math.pi * cutoff_hz / fs)
    sd = math.sqrt((1.0 - c) / (1.0 + c))
    y, _ = lfilter([1.0 - c], [1.0, -c], w, zi=[c * sd * rng.standard_normal()])
    return y / sd


def _fmt(v):
    return f"{v:.6g}" if isinstance(v, float) else str(v)


def make_log(case: LogCase, sim: Simulation | None = None) -> dict:
    """Simulate `case` and measure it: dict(t, u, i (or None), q, meta) plus
    q_clean (the output without noise or offset), span (its peak-to-peak),
    noise_std (output unit), sim (the Simulation) and wall_s.

    u: the command (current drive) or the voltage applied, dither included
    (voltage drive). i: the true current plus offset_i plus Gaussian noise of
    std current_noise_A (A), when case.log_current. q: q_clean + offset_q +
    noise, the noise of std noise_pct % of the clean span through the
    sensor's first-order filter (noise_filter_hz; the signal is not filtered:
    a filtering sensor is the `sensor_lag` effect). meta: {key: value}
    written as `# key: value` lines."""
    w0 = _time.perf_counter()
    t = sample_times(case.duration, case.fs, case.knots[0][0])
    if sim is None:
        sim = simulate_valve(case.params, case.knots, t, drive=case.drive, dither=case.dither,
                             effects=case.effects, rtol=case.integration_rtol(), method=case.method)
    rng = np.random.default_rng([int(case.seed), 20261213])
    span = float(np.ptp(sim.q))
    noise_std = case.noise_pct / 100.0 * span
    q = sim.q + case.offset_q + noise_std * filtered_noise(rng, len(t), case.fs, case.noise_filter_hz)
    i = None
    if case.log_current:
        i = sim.i + case.offset_i + case.current_noise_A * rng.standard_normal(len(t))
    u = sim.u if case.drive == "voltage" else sim.u_cmd
    meta = {
        "source": "tests/reference.py (independent NumPy/SciPy simulator, not valvejax); synthetic",
        "case": f"{type(case).__name__} seed {case.seed}",
        "truth": ", ".join(f"{k}={_fmt(float(case.params[k]))}" for k in PARAM_NAMES),
        "effects": ("; ".join(f"{n} " + ", ".join(f"{k}={_fmt(float(v))}" for k, v in pr.items())
                              for n, pr in case.effects.items()) or "none"),
        "drive": ("current-controlled amplifier (i = u/R), u = command" if case.drive == "current"
                  else "voltage across the coil, u = applied voltage with dither"),
        "protocol": f"{case.protocol}, {case.duration:.6g} s, knots " +
                    " ".join(f"({a:.6g},{b:.6g})" for a, b in case.knots),
        "dither": ("none" if not case.dither else
                   f"{case.dither[0]:.6g} % of Vmax at {case.dither[1]:.6g} Hz"),
        "fs": f"{case.fs:.6g} Hz",
        "noise": (f"output std {case.noise_pct:.4g} % of clean span ({noise_std:.4g}), filter "
                  f"{'none' if not case.noise_filter_hz else f'{case.noise_filter_hz:.4g} Hz first-order'}; "
                  f"current std {case.current_noise_A:.3g} A"),
        "offset": f"q {case.offset_q:.6g}, i {case.offset_i:.6g} A",
        "integration": f"{case.method} rtol {case.integration_rtol():.0e}",
    }
    if isinstance(case, DiagnosisCase):
        meta["hidden effect"] = f"{case.effect or 'none'} at {case.strength:.4g} x typical"
    return dict(t=t, u=u, i=i, q=q, meta=meta, q_clean=sim.q, span=span, noise_std=noise_std, sim=sim,
                wall_s=_time.perf_counter() - w0)


def write_csv(path, log: dict, fmt="%.9g"):
    """Write a log as the contract's CSV: `# key: value` metadata lines, then
    the header `t,u,i,q` (or `t,u,q` without current) and the rows."""
    cols = ["t", "u"] + (["i"] if log.get("i") is not None else []) + ["q"]
    data = np.column_stack([np.asarray(log[c], float) for c in cols])
    with open(path, "w", encoding="utf-8", newline="\n") as fh:
        for k, v in (log.get("meta") or {}).items():
            fh.write(f"# {k}: {v}\n")
        fh.write(",".join(cols) + "\n")
        np.savetxt(fh, data, fmt=fmt, delimiter=",")
    return path


# ---------------------------------------------------------------------------
# Protocols (piecewise-linear commands, knots [(t s, u V)])


def thesis_exp_knots(duration=30.0, top=12.0):
    """thesis-exp (section 8.1) scaled to `duration`: hold 0, ramp up, hold top
    (twice as long), ramp down, hold 0 (5/5/10/5/5 s at 30 s)."""
    s = duration / 30.0
    return [(0.0, 0.0), (5 * s, 0.0), (10 * s, top), (20 * s, top), (25 * s, 0.0), (30 * s, 0.0)]


def triangle_knots(duration, top=12.0, hold_frac=0.05):
    """Hold 0, ramp to top, ramp back, hold 0."""
    h = hold_frac * duration
    return [(0.0, 0.0), (h, 0.0), (0.5 * duration, top), (duration - h, 0.0), (duration, 0.0)]


def trapezoid_knots(duration, top=12.0, n_plateaus=3):
    """Up through n plateaus (top j/n, j = 1..n) and down through the same,
    ramps and holds of equal length, with a hold at 0 at both ends."""
    n = int(n_plateaus)
    levels = [top * j / n for j in range(1, n + 1)] + [top * j / n for j in range(n - 1, -1, -1)]
    pieces = 2 * len(levels) + 1
    d = duration / pieces
    knots, t = [(0.0, 0.0), (d, 0.0)], d
    for lv in levels:
        t += d
        knots.append((t, lv))
        t += d
        knots.append((t, lv))
    knots[-1] = (duration, knots[-1][1])
    return knots


def updown2_knots(duration, top=12.0, low_frac=0.5, hold_frac=0.04):
    """Up-down at two amplitudes: 0 -> low -> 0 -> top -> 0 with short holds."""
    h = hold_frac * duration
    r = (duration - 5 * h) / 4.0
    a = low_frac * top
    t = [0.0, h, h + r, 2 * h + r, 2 * h + 2 * r, 3 * h + 2 * r, 3 * h + 3 * r, 4 * h + 3 * r,
         4 * h + 4 * r, duration]
    u = [0.0, 0.0, a, a, 0.0, 0.0, top, top, 0.0, 0.0]
    return list(zip(t, u))


SHAPES = ("thesis_exp", "triangle", "trapezoid", "updown2")


# ---------------------------------------------------------------------------
# Random cases (fixed seeds). Ranges as module constants so tests check them.

FRICTION_RANGE = dict(Fc=(0.02, 0.5), Fs_over_Fc=(1.05, 3.0), vs=(1e-5, 1e-3), sigma0=(1e4, 1e6),
                      sigma1=(470.0 / 2, 470.0 * 2), sigma2=(0.2 / 2, 0.2 * 2))
ID_RANGE = dict(fs=(500.0, 1000.0, 2000.0, 2500.0, 4000.0, 5000.0), duration=(10.0, 60.0),
                noise_pct=(0.3, 3.0), dither_pct=(0.5, 5.0), dither_hz=(50.0, 200.0),
                current_noise_A=(2e-5, 2e-4), top=(8.0, 12.0), offset_q=(-0.2, 0.2),
                noise_filter_hz=(30.0, 200.0), p_dither=0.35, p_current_drive=0.5)
DIAG_RANGE = dict(fs=(500.0, 1000.0, 2000.0), fast_duration=(4.0, 8.0), strength=(0.3, 3.0),
                  noise_pct=(0.3, 2.0), noise_filter_hz=(20.0, 100.0), dither_pct=(0.5, 5.0),
                  dither_hz=(50.0, 200.0), offset_q=(-0.2, 0.2), supply_f_hz=(5.0, 40.0),
                  periodic_lam=(2e-5, 8e-5), p_dither=0.4, p_fast=0.5)


def _loguniform(rng, lo, hi):
    return float(math.exp(rng.uniform(math.log(lo), math.log(hi))))


def random_friction(rng) -> dict:
    """LuGre parameters over the identification issue's global range: Fc
    log-uniform 0.02-0.5 N, Fs/Fc uniform 1.05-3, vs log-uniform 1e-5-1e-3
    m/s, sigma0 log-uniform 1e4-1e6 N/m, sigma1 and sigma2 log-uniform within
    a factor 2 of the thesis's 470 and 0.2 N s/m."""
    r = FRICTION_RANGE
    Fc = _loguniform(rng, *r["Fc"])
    return dict(Fc=Fc, Fs=Fc * float(rng.uniform(*r["Fs_over_Fc"])), vs=_loguniform(rng, *r["vs"]),
                sigma0=_loguniform(rng, *r["sigma0"]), sigma1=_loguniform(rng, *r["sigma1"]),
                sigma2=_loguniform(rng, *r["sigma2"]))


def _dither(rng, rg):
    return (float(rng.uniform(*rg["dither_pct"])), float(rng.uniform(*rg["dither_hz"])),
            float(rng.uniform(0.0, 2.0 * math.pi)))


def random_identification_case(seed: int) -> IdentificationCase:
    """A random identification log's recipe (issue 12), deterministic per seed.

    Friction: `random_friction`. Protocol: one of SHAPES, 10-60 s, top level
    Vmax for thesis_exp, else uniform 8-12 V. Sampling one of 500, 1000, 2000,
    2500, 4000, 5000 Hz. Dither with probability 0.35: 0.5-5 % of 12 V at
    50-200 Hz (random phase). Drive: current-controlled amplifier (measured
    current with Gaussian noise, std log-uniform 2e-5-2e-4 A) or, with
    probability 0.5, voltage-driven (the current logged with the same noise on
    half of those). Output noise log-uniform 0.3-3 % of the clean span, white
    or (half the cases) through a first-order sensor filter at 30-200 Hz;
    output offset uniform +-0.2 L/min."""
    rng = np.random.default_rng([12, int(seed)])
    r = ID_RANGE
    params = full_params(random_friction(rng))
    shape = SHAPES[int(rng.integers(len(SHAPES)))]
    duration = float(rng.uniform(*r["duration"]))
    top = 12.0 if shape == "thesis_exp" else float(rng.uniform(*r["top"]))
    if shape == "thesis_exp":
        knots = thesis_exp_knots(duration, top)
    elif shape == "triangle":
        knots = triangle_knots(duration, top)
    elif shape == "trapezoid":
        knots = trapezoid_knots(duration, top, int(rng.integers(2, 5)))
    else:
        knots = updown2_knots(duration, top, float(rng.uniform(0.3, 0.7)))
    fs = float(r["fs"][int(rng.integers(len(r["fs"])))])
    dither = _dither(rng, r) if rng.uniform() < r["p_dither"] else None
    current = bool(rng.uniform() < r["p_current_drive"])
    log_current = True if current else bool(rng.uniform() < 0.5)
    noise_i = _loguniform(rng, *r["current_noise_A"])
    noise_pct = _loguniform(rng, *r["noise_pct"])
    filt = float(rng.uniform(*r["noise_filter_hz"])) if rng.uniform() < 0.5 else None
    if filt is not None and filt >= 0.45 * fs:
        filt = None
    offset_q = float(rng.uniform(*r["offset_q"]))
    return IdentificationCase(seed=int(seed), params=params, knots=knots, protocol=shape, fs=fs,
                              drive="current" if current else "voltage", log_current=log_current,
                              dither=dither, noise_pct=noise_pct, noise_filter_hz=filt,
                              current_noise_A=noise_i if log_current else 0.0, offset_q=offset_q)


def effect_at(name: str, strength: float, rng=None) -> dict:
    """{param: value} of effect `name` at `strength` x its typical size (the
    strength parameter scaled; supply_ripple's frequency and phase and
    periodic_friction's wavelength drawn from `rng` when given)."""
    base = dict(TYPICAL.get(name) or OUTSIDE[name])
    key = STRENGTH_PARAM[name]
    base[key] = base[key] * float(strength)
    if rng is not None and name == "supply_ripple":
        base["f_hz"] = float(rng.uniform(*DIAG_RANGE["supply_f_hz"]))
        base["phase"] = float(rng.uniform(0.0, 2.0 * math.pi))
    if rng is not None and name == "periodic_friction":
        base["lam"] = float(rng.uniform(*DIAG_RANGE["periodic_lam"]))
    return base


def random_diagnosis_case(seed: int, effect: str | None, *, drive: str = "voltage") -> DiagnosisCase:
    """A random hidden-effect log's recipe (issue 13), deterministic per (seed, effect).

    effect: a library name (TYPICAL), an outside one (OUTSIDE: supply_ripple,
    periodic_friction) or None (the null case). Friction: `random_friction`.
    Strength log-uniform 0.3-3 x typical (the effect's positive sign).
    Protocol: thesis-exp 30 s or (probability 0.5) a fast thesis-exp-shaped
    ramp of 4-8 s; dither with probability 0.4 (0.5-5 % at 50-200 Hz).
    Voltage-driven (coil_drift needs it) without a current column, like
    valvejax's hidden-effect logs; sampling 500, 1000 or 2000 Hz; noise
    log-uniform 0.3-2 % of the clean span through a first-order sensor filter
    at 20-100 Hz; output offset uniform +-0.2."""
    if effect is not None and effect not in TYPICAL and effect not in OUTSIDE:
        raise ValueError(f"unknown effect {effect!r}")
    tag = 0 if effect is None else 1 + (list(TYPICAL) + list(OUTSIDE)).index(effect)
    rng = np.random.default_rng([13, int(seed), tag])
    r = DIAG_RANGE
    params = full_params(random_friction(rng))
    strength = _loguniform(rng, *r["strength"]) if effect else 0.0
    effects = {effect: effect_at(effect, strength, rng)} if effect else {}
    fast = bool(rng.uniform() < r["p_fast"])
    duration = float(rng.uniform(*r["fast_duration"])) if fast else 30.0
    knots = thesis_exp_knots(duration, 12.0)
    dither = _dither(rng, r) if rng.uniform() < r["p_dither"] else None
    fs = float(r["fs"][int(rng.integers(len(r["fs"])))])
    noise_pct = _loguniform(rng, *r["noise_pct"])
    filt = float(rng.uniform(*r["noise_filter_hz"]))
    offset_q = float(rng.uniform(*r["offset_q"]))
    return DiagnosisCase(seed=int(seed), params=params, knots=knots,
                         protocol="fast_ramp" if fast else "thesis_exp", fs=fs, drive=drive,
                         log_current=drive == "current", dither=dither, effects=effects,
                         noise_pct=noise_pct, noise_filter_hz=filt,
                         current_noise_A=5e-5 if drive == "current" else 0.0, offset_q=offset_q,
                         effect=effect, strength=strength)


def conditioning(case: LogCase, rtols=(1e-10, 1e-12), method="DOP853") -> float:
    """How far the clean output moves between two tolerances, as a fraction
    of its span: large (say > 1e-3) marks a marginal slip that no solver
    reproduces reliably (an ill-conditioned log)."""
    t = sample_times(case.duration, case.fs, case.knots[0][0])
    qs = [simulate_valve(case.params, case.knots, t, drive=case.drive, dither=case.dither,
                         effects=case.effects, rtol=rt, method=method).q for rt in rtols]
    return float(np.max(np.abs(qs[0] - qs[1])) / np.ptp(qs[1]))


# ---------------------------------------------------------------------------
# EMPS: the closed-loop benchmark (Janot, Gautier, Brunot 2019; the
# contract's "Closed-loop records"). A mass M (kg) on friction, driven by the
# force gtau u (N, u in V), in closed loop with a PD controller and an inner
# velocity loop sampled every dt with zero-order hold:
#   M q'' = gtau u - Fv q' - Fc sign(q') - offset          (coulomb_viscous)
#   u(k)  = clip(kp kv (q_ref(k) - q(k)) - kv dq(k) + pulse_V(k), +-u_max)
#   dq(k) = (qf(k) - qf(k-1)) / dt,   qf(k) = c0 q(k) + c1 q(k-1)
# Measured on /work/shared/data/emps/emps_estimation.csv (24 841 samples,
# 24.8 s; 0.1-0.2 s on this project's 2-core CPU) with the published IDIM-LS
# parameters (EMPS_IDIM), nothing tuned; relative error 100 ||y - yhat|| / ||y||:
#   start at the record's q(0), v0 = its first sample step:  q 0.0011 %, u (force) 4.56 %
#   start at q(0) at rest:                                     q 0.0012 %, u (force) 5.40 %
#   published (closed-loop simulation from q_ref):             q 0.0138 %, force 5.85 %
# (coulomb_viscous; tracking 100 ||q_ref - q|| / ||q_ref|| = 0.39 %). The
# position error here is 12x smaller than the published one, the force error
# a little smaller. The benchmark does not give its simulation's start,
# solver, or how it treats sign(q') at q' = 0; here the Coulomb force is exact
# with sticking while |gtau u - offset| <= Fc, and the controller runs on the
# record's own sample times. The start alone moves the force error by 0.8
# points (the first ~0.3 s transient). So the published figures bound ours
# from above and the gap is within what those unstated details can explain.

EMPS_IDIM = dict(M=95.1089, Fv=203.5034, Fc=20.3935, offset=-3.1648, gtau=35.15065188)
EMPS_CONTROLLER = dict(kp=160.18, kv=243.45, u_max=10.0, dt=1e-3, position_filter=(0.5, 0.5))
#: LuGre defaults for the EMPS (not published; sigma2 is Fv): no Stribeck
#: peak (Fs = Fc), vs 0.01 m/s, bristles sigma0 1e6 N/m damped at 0.7 of critical
EMPS_LUGRE_DEFAULTS = dict(Fs=None, vs=0.01, sigma0=1e6, sigma1=None)


@dataclasses.dataclass
class ClosedLoop:
    """A closed-loop run at the sample times t (s): q position (m), v
    velocity (m/s), u control voltage (V, after saturation), force gtau u (N)."""

    t: np.ndarray
    q: np.ndarray
    v: np.ndarray
    u: np.ndarray
    force: np.ndarray
    wall_s: float = 0.0


def _coulomb_viscous_step(q, v, h, Fd, M, Fv, Fc, dFv=0.0):
    """Exact solution of M v' = Fd - Fv_s v - Fc sign(v) over h with sticking
    (v = 0 stays while |Fd| <= Fc). Fd, the driving force, is constant (N);
    the viscous coefficient Fv_s = Fv + dFv sign(v) may differ by direction."""
    while h > 0.0:
        if v == 0.0:
            if abs(Fd) <= Fc:
                return q, 0.0
            s = 1.0 if Fd > 0 else -1.0
        else:
            s = 1.0 if v > 0 else -1.0
        Fvs = Fv + dFv * s
        a = Fvs / M
        v_inf = (Fd - Fc * s) / Fvs
        tau0 = math.inf
        if v_inf * s <= 0.0 and v != 0.0 and v_inf != 0.0:  # decelerates through zero
            tau0 = math.log((v - v_inf) / (-v_inf)) / a
        elif v == 0.0 and v_inf * s <= 0.0:  # cannot happen (|Fd| > Fc), kept for safety
            return q, 0.0
        tt = min(h, tau0)
        e = -math.expm1(-a * tt)  # 1 - exp(-a tt)
        q = q + v_inf * tt + (v - v_inf) * e / a
        v = 0.0 if tt == tau0 else v_inf + (v - v_inf) * (1.0 - e)
        h -= tt
    return q, v


def emps_closed_loop(params=None, t=None, q_ref=None, pulse_V=None, controller=None,
                     friction="coulomb_viscous", q0=0.0, v0=0.0, rtol=1e-9) -> ClosedLoop:
    """Simulate the EMPS in closed loop from the reference q_ref (m) at the
    sample times t (s); returns q, v, u, force at t.

    params: M (kg), Fv (N s/m), Fc (N), offset (N), gtau (N/V) (EMPS_IDIM
    for missing ones), dFv (N s/m, default 0: the viscous coefficient is
    Fv + dFv moving towards +q and Fv - dFv towards -q; coulomb_viscous only); with friction "lugre" also Fs (N), vs (m/s), sigma0
    (N/m), sigma1 (N s/m) (EMPS_LUGRE_DEFAULTS; F = sigma0 z + sigma1 dz/dt +
    Fv v). controller: kp (1/s), kv (V/(m/s)), u_max (V), dt (s, for the
    derivative), position_filter (c0, c1). pulse_V: a voltage per sample
    added before saturation. q0, v0: the initial position (m) and velocity
    (m/s); the controller's past positions are q0 - v0 dt, q0 - 2 v0 dt.
    Between samples the control is held: coulomb_viscous is integrated
    exactly (closed form, with sticking); lugre by solve_ivp (LSODA, rtol)
    per sample interval."""
    p = dict(EMPS_IDIM)
    p.update(params or {})
    c = dict(EMPS_CONTROLLER)
    c.update(controller or {})
    t = np.asarray(t, float)
    q_ref = np.asarray(q_ref, float)
    pulse = np.zeros_like(t) if pulse_V is None else np.asarray(pulse_V, float)
    M, Fv, Fc, off, gt = (float(p[k]) for k in ("M", "Fv", "Fc", "offset", "gtau"))
    dFv = float(p.get("dFv", 0.0))  # a viscous coefficient differing by direction: Fv +- dFv (coulomb_viscous)
    kp, kv, umax, dt = float(c["kp"]), float(c["kv"]), float(c["u_max"]), float(c["dt"])
    c0, c1 = (float(x) for x in c["position_filter"])
    n = len(t)
    Q, V, U = np.empty(n), np.empty(n), np.empty(n)
    q, v = float(q0), float(v0)
    q_prev = q - v * dt
    qf_prev = c0 * q_prev + c1 * (q - 2 * v * dt)
    if friction == "lugre":
        lg = dict(EMPS_LUGRE_DEFAULTS)
        lg.update({k: p[k] for k in ("Fs", "vs", "sigma0", "sigma1") if k in p})
        Fs = Fc if lg["Fs"] is None else float(lg["Fs"])
        vs, s0 = float(lg["vs"]), float(lg["sigma0"])
        s1 = 1.4 * math.sqrt(s0 * M) if lg["sigma1"] is None else float(lg["sigma1"])
        z = 0.0
    elif friction != "coulomb_viscous":
        raise ValueError("friction must be 'coulomb_viscous' or 'lugre'")
    w0 = _time.perf_counter()
    for k in range(n):
        qf = c0 * q + c1 * q_prev
        dq = (qf - qf_prev) / dt
        u = kp * kv * (q_ref[k] - q) - kv * dq + pulse[k]
        u = min(max(u, -umax), umax)
        Q[k], V[k], U[k] = q, v, u
        if k == n - 1:
            break
        h = t[k + 1] - t[k]
        Fd = gt * u - off
        q_prev, qf_prev = q, qf
        if friction == "coulomb_viscous":
            q, v = _coulomb_viscous_step(q, v, h, Fd, M, Fv, Fc, dFv)
        else:
            def f(_, y, Fd=Fd):
                qq, vv, zz = y
                g = Fc + (Fs - Fc) * math.exp(-(vv / vs) ** 2)
                zd = vv - s0 * (math.sqrt(vv * vv + EPS_V * EPS_V) - EPS_V) * zz / g
                return [vv, (Fd - s0 * zz - s1 * zd - Fv * vv) / M, zd]

            sol = solve_ivp(f, (0.0, h), [q, v, z], method="LSODA", rtol=rtol,
                            atol=[1e-12, 1e-10, 1e-13])
            if not sol.success:
                raise RuntimeError(f"EMPS LuGre step failed at t = {t[k]}: {sol.message}")
            q, v, z = (float(x) for x in sol.y[:, -1])
    return ClosedLoop(t=t, q=Q, v=V, u=U, force=gt * U, wall_s=_time.perf_counter() - w0)


def relerr_pct(y, yhat):
    """The benchmark's relative error 100 ||y - yhat|| / ||y|| (%)."""
    y, yhat = np.asarray(y, float), np.asarray(yhat, float)
    return float(100.0 * np.linalg.norm(y - yhat) / np.linalg.norm(y))


EMPS_CSV = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "valvejax", "data", "emps_estimation.csv.gz")
"""The EMPS estimation record as shipped in the package (gzip; read here as a file, valvejax is not imported)."""


def read_emps(path=EMPS_CSV):
    """The EMPS record: dict(t, q_ref, q, u) (s, m, m, V); a `.gz` file is decompressed."""
    opener = gzip.open if str(path).endswith(".gz") else open
    with opener(path, "rt", encoding="utf-8") as fh:
        lines = [ln for ln in fh.read().splitlines() if ln.strip() and not ln.startswith("#")]
    cols = [c.strip() for c in lines[0].split(",")]
    data = np.array([[float(x) for x in ln.split(",")] for ln in lines[1:]])
    return {c: data[:, j] for j, c in enumerate(cols)}
