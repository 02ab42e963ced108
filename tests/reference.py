"""An independent NumPy/SciPy implementation of the thesis valve (eq. 5-8,
10) for reference solutions: written from the equations, sharing no code with
valvejax, integrated with DOP853 at tight tolerance piecewise between the
ramp corners."""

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
