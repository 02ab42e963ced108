"""Valve characteristics (thesis 6.1 after Wang 2016): natural frequency and
open-loop cut-off frequency, from a JAX linearisation, checked by a simulated
sine sweep.

Two operating regimes, both about the equilibrium at a command u0 (V):

- "sliding": the friction replaced by its viscous part (sigma2 v). While the
  spool slides at |v| >> vs the Coulomb/Stribeck level is constant and LuGre's
  bristle state is at its steady value, so they drop out of the small-signal
  dynamics. This is the spool on its spring: sqrt(k/m)/2pi = 32.8 Hz for the
  thesis valve, lightly damped (C + sigma2 + back-EMF alpha^2/R).
- "sticking": the full friction model at v = 0 (LuGre: the bristles act as a
  spring sigma0 in parallel with k and a damper sigma1 + sigma2):
  sqrt((k + sigma0)/m)/2pi = 86 Hz, overdamped for the thesis valve.

Reported: the natural frequency (Hz) is where the phase of spool position
over coil current crosses -90 deg (exactly the undamped natural frequency of
a second-order spool, whatever its damping), with the damping ratio of the
eigenvalues nearest it (coil included, so back-EMF damping counts); the cut-off (Hz) is the -3 dB point of
output over voltage, |G(j 2pi f)| = |G(0)|/sqrt(2), and the coil's electrical
corner (Hz) R/(2 pi L) from the coil's own Jacobian entry. `recommend` reports the
sliding natural frequency (the resonance that can ring) and the sliding
cut-off (the valve's large-signal bandwidth) as `natural_frequency_hz` and
`cutoff_frequency_hz`, the sticking values alongside.
"""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._drives import VoltageDrive
from .._model.friction import LuGre, Viscous
from .._custom_types import ArrayLike, Float
from .._model.valve import Valve, evaluate
from .._signals import PiecewiseLinear, Sine
from .._solve.methods import FixedStep
from .._solve.simulate import simulate

REGIMES = ("sliding", "sticking")


def _regime_valve(valve, regime):
    if regime == "sliding":
        s2 = getattr(valve.friction, "sigma2", 0.0)
        return eqx.tree_at(lambda v: v.friction, valve, Viscous(sigma2=jnp.asarray(s2, dtype=float)))
    if regime == "sticking":
        return valve
    raise ValueError(f"regime must be one of {REGIMES}, not {regime!r}")


def _const(u):
    return PiecewiseLinear((0.0, 1.0), jnp.stack([u, u]))


def equilibrium(valve, u0):
    """Rest state at constant voltage u0 (V): i = u0/R, x = alpha i / k, v = 0,
    friction states 0 (no friction load), effect states at their initial value."""
    i0 = u0 / valve.R
    return valve.init_state(i0=i0, x0=valve.alpha * i0 / valve.k)


class Linearisation(eqx.Module):
    """dy = A y + B du, dq = C y + D du about an equilibrium (SI; state as in
    `valve.py`); Bi = A[:, 0] = d(dy)/di: the coil current as the input of the
    spool alone."""

    A: jnp.ndarray
    B: jnp.ndarray
    C: jnp.ndarray
    D: jnp.ndarray
    Bi: jnp.ndarray
    regime: str = eqx.field(static=True)


def linearise(valve: Valve, u0: float = 6.0, regime: str = "sliding") -> Linearisation:
    """The linearisation dy = A y + B du, dq = C y + D du (jax.jacfwd of the
    vector field) about the equilibrium at `u0` (V).

    **Arguments:**

    - `valve`: the model.
    - `u0`: the operating command voltage (V), default 6.
    - `regime`: "sliding" (friction replaced by its viscous part, default) or
      "sticking" (the full friction at v = 0).

    **Returns:** a `Linearisation` (SI; state as in `Valve`).
    """
    vl = _regime_valve(valve, regime)
    A, B, C, D = _jacobians(vl, jnp.asarray(u0, dtype=float))
    return Linearisation(A=A, B=B, C=C, D=D, Bi=A[:, 0], regime=regime)


@eqx.filter_jit
def _jacobians(vl, u0):
    y0 = equilibrium(vl, u0)

    def field(y, u):
        dy, obs = evaluate(vl, VoltageDrive(_const(u)), 0.5, y)
        return dy, obs["q"]

    A, C = jax.jacfwd(lambda y: field(y, u0))(y0)
    B, D = jax.jacfwd(lambda u: field(y0, u))(u0)
    return A, B, C, D


def frequency_response(lin: Linearisation, f_hz, output="q"):
    """Complex gain at f_hz (Hz, numpy): output "q" over voltage, "i"
    (current) over voltage, or "x_over_i" (spool position over current, the
    coil equation removed)."""
    A, B, C, D, Bi = (np.asarray(a) for a in (lin.A, lin.B, lin.C, lin.D, lin.Bi))
    f = np.atleast_1d(np.asarray(f_hz, dtype=float))
    n = A.shape[0]
    s = 2j * np.pi * f[:, None, None]
    if output == "x_over_i":
        M = s * np.eye(n - 1) - A[1:, 1:]
        return np.linalg.solve(M, np.broadcast_to(Bi[1:, None], (len(f), n - 1, 1)).astype(complex))[:, 0, 0]
    X = np.linalg.solve(s * np.eye(n) - A, np.broadcast_to(B[:, None], (len(f), n, 1)).astype(complex))[:, :, 0]
    if output == "q":
        return X @ C + D
    if output == "i":
        return X[:, 0]
    raise ValueError(f"unknown output {output!r}")


def _crossing(f, y, level):
    """First f where y falls below level (log-interpolated), or nan."""
    below = np.flatnonzero(y < level)
    if below.size == 0 or below[0] == 0:
        return float("nan")
    k = below[0]
    lf = np.interp(level, [y[k], y[k - 1]], [np.log(f[k]), np.log(f[k - 1])])
    return float(np.exp(lf))


def characteristics(valve: Valve, u0: float = 6.0, f_min: float = 0.1, f_max: float = 5000.0,
                    n: int = 2000) -> dict:
    """The valve's characteristics (thesis 6.1 after Wang 2016) from a JAX
    linearisation about the equilibrium at `u0`, in both regimes.

    **Arguments:**

    - `valve`: the `Valve`.
    - `u0`: the command (V) of the operating point.
    - `f_min`, `f_max`, `n`: the log-spaced frequency grid (Hz) of the response.

    **Returns:** a dict (Hz unless stated): `natural_frequency_hz` and
    `cutoff_frequency_hz` (sliding regime: the spool on its spring),
    `natural_frequency_sticking_hz`, `cutoff_frequency_sticking_hz` (LuGre
    bristles as a spring in parallel), `damping_ratio_sliding`,
    `damping_ratio_sticking` (dimensionless), `coil_corner_hz` (R / (2 pi L)),
    and the analytic references sqrt(k/m)/2pi and, for LuGre, sqrt((k+sigma0)/m)/2pi.
    """
    f = np.geomspace(f_min, f_max, n)
    out = {"operating_point_V": float(u0)}
    for regime in REGIMES:
        if regime == "sticking" and not isinstance(valve.friction, LuGre):
            out["natural_frequency_sticking_hz"] = None
            out["cutoff_frequency_sticking_hz"] = None
            out["damping_ratio_sticking"] = None
            continue
        lin = linearise(valve, u0, regime)
        g = np.abs(np.asarray(frequency_response(lin, f, "q")))
        g0 = np.abs(np.asarray(frequency_response(lin, [1e-6], "q")))[0]
        fc = _crossing(f, g, g0 / np.sqrt(2.0))
        ph = np.unwrap(np.angle(np.asarray(frequency_response(lin, f, "x_over_i"))))
        ph = ph - ph[0]
        fn = _phase_cross(f, ph)
        ev = np.linalg.eigvals(np.asarray(lin.A))
        zeta = _damping(ev, fn)
        suffix = "" if regime == "sliding" else "_sticking"
        out[f"natural_frequency{suffix}_hz"] = fn
        out[f"cutoff_frequency{suffix}_hz"] = fc
        out[f"damping_ratio_{regime}"] = zeta
        if regime == "sliding":
            # the coil alone (spool held): di/dt = (u - R i)/L, corner R/(2 pi L)
            out["coil_corner_hz"] = float(-np.asarray(lin.A)[0, 0] / (2 * np.pi))
    out["spring_mass_hz"] = float(np.sqrt(float(valve.k) / float(valve.m)) / (2 * np.pi))
    if isinstance(valve.friction, LuGre):
        out["bristle_spring_mass_hz"] = float(np.sqrt((float(valve.k) + float(valve.friction.sigma0))
                                                      / float(valve.m)) / (2 * np.pi))
    return out


def _phase_cross(f, ph):
    """First f where the phase (rad, relative to DC) reaches -pi/2."""
    k = np.flatnonzero(ph <= -np.pi / 2)
    if k.size == 0 or k[0] == 0:
        return float("nan")
    k = k[0]
    return float(np.exp(np.interp(-np.pi / 2, [ph[k], ph[k - 1]], [np.log(f[k]), np.log(f[k - 1])])))


def _damping(ev, fn):
    """Damping ratio of the eigenvalue pair nearest the natural frequency;
    for real eigenvalues, zeta = (p1 + p2) / (2 sqrt(p1 p2)) of the two real
    poles whose geometric mean is nearest 2 pi fn."""
    if not np.isfinite(fn):
        return float("nan")
    w = 2 * np.pi * fn
    cplx = ev[np.abs(ev.imag) > 1e-9 * np.abs(ev).max()]
    if cplx.size:
        lam = cplx[np.argmin(np.abs(np.abs(cplx) - w))]
        return float(-lam.real / abs(lam))
    re = np.sort(-ev.real[ev.real < 0])
    best, zeta = np.inf, float("nan")
    for a in range(len(re)):
        for b in range(a + 1, len(re)):
            gm = np.sqrt(re[a] * re[b])
            if abs(np.log(gm / w)) < best:
                best, zeta = abs(np.log(gm / w)), float((re[a] + re[b]) / (2 * gm))
    return zeta


def sine_gain(valve, f_hz, u0=6.0, amplitude_V=0.5, regime="sliding", periods=12, settle_s=0.3,
              steps_per_period=200):
    """|output/voltage| at f_hz measured by simulating u = u0 + a sin(2 pi f t)
    (nonlinear model; for "sliding" the regime valve, for "sticking" the valve
    itself) and fitting sin and cos at f over the last `periods` periods."""
    vl = _regime_valve(valve, regime)
    f = float(f_hz)
    T = settle_s + periods / f
    dt = min(1e-4, 1.0 / (f * steps_per_period))
    fs = 1.0 / dt if dt < 1e-4 else 1e4
    cmd = Sine(jnp.asarray(u0, dtype=float), jnp.asarray(amplitude_V, dtype=float), jnp.asarray(f), T)
    y0 = equilibrium(vl, jnp.asarray(u0, dtype=float))
    sol = simulate(vl, VoltageDrive(cmd), fs=fs, method=FixedStep(dt), y0=y0)
    t = np.asarray(sol.ts)
    m = t >= T - periods / f
    X = np.column_stack([np.sin(2 * np.pi * f * t[m]), np.cos(2 * np.pi * f * t[m]), np.ones(m.sum())])
    c, *_ = np.linalg.lstsq(X, np.asarray(sol.q)[m], rcond=None)
    return float(np.hypot(c[0], c[1]) / amplitude_V)


def sweep_check(valve: Valve, freqs_hz: Float[ArrayLike, " k"], u0: float = 6.0, regime: str = "sliding",
                amplitude_V: float | None = None) -> dict:
    """A simulated sine sweep against the linearisation.

    **Arguments:**

    - `valve`: the `Valve`.
    - `freqs_hz`: the frequencies (Hz).
    - `u0`: the operating command (V); `amplitude_V`: the sine amplitude (V, default small).
    - `regime`: "sliding" or "sticking" (as `linearise`).

    **Returns:** a dict with the simulated and linear gains, normalised by the
    linear DC gain, at each frequency.
    """
    amp = amplitude_V if amplitude_V is not None else (0.5 if regime == "sliding" else 0.02)
    lin = linearise(valve, u0, regime)
    g0 = float(np.abs(np.asarray(frequency_response(lin, [1e-6], "q")))[0])
    lin_g = np.abs(np.asarray(frequency_response(lin, freqs_hz, "q"))) / g0
    sim_g = np.array([sine_gain(valve, f, u0, amp, regime) for f in freqs_hz]) / g0
    return {"frequency_hz": [float(f) for f in freqs_hz], "linear_gain": lin_g.tolist(),
            "simulated_gain": sim_g.tolist(), "amplitude_V": amp, "regime": regime}
