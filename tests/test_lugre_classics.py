"""The four classical LuGre behaviours of Canudas de Wit et al. (1995) with
their Table I parameters: sigma0 = 1e5 N/m, sigma1 = sqrt(1e5) N s/m,
sigma2 = 0.4 N s/m, Fc = 1 N, Fs = 1.5 N, vs = 1e-3 m/s, m = 1 kg.

A unit mass is the valve model with alpha = 1 N/A driven by a prescribed
current, so the current is the applied force in N."""

import diffrax as dfx
import jax
import jax.numpy as jnp
import numpy as np

import valvejax as vj
from valvejax import FlowOutput

F = jnp.asarray
FR = vj.LuGre(Fc=F(1.0), Fs=F(1.5), vs=F(1e-3), sigma0=F(1e5), sigma1=F(np.sqrt(1e5)), sigma2=F(0.4))


def _mass(k=0.0):
    return vj.Valve(m=F(1.0), R=F(1.0), L=F(1.0), alpha=F(1.0), k=F(k), C=F(0.0), friction=FR,
                    output=FlowOutput(Kq=F(1.0)))


def _push(times, forces, fs, k=0.0):
    f = vj.PiecewiseLinear(tuple(times), F(forces))
    return vj.simulate(_mass(k), vj.CurrentDrive(f, f), fs=fs)


def test_presliding_displacement_is_of_order_F_over_sigma0():
    for F0 in (0.2, 0.5):
        s = _push((0.0, 1.0, 4.0), [0.0, F0, F0], 100.0)
        x_end = float(s.x[-1])
        assert F0 / 1e5 <= x_end <= 1.5 * F0 / 1e5  # elastic bristles, no sliding
        assert abs(float(s.v[-1])) < 1e-9


def test_stick_slip_of_a_mass_pulled_through_a_spring():
    """k = 2 N/m pulled at 0.1 m/s: the spring force reaches Fs at 7.5 s."""
    s = _push((0.0, 20.0), [0.0, 2.0 * 0.1 * 20.0], 1000.0, k=2.0)
    t, v, Ff = np.asarray(s.ts), np.asarray(s.v), np.asarray(s.F)
    first = t[np.flatnonzero(v > 1e-3)[0]]
    assert 7.0 < first < 7.8
    onsets = np.flatnonzero(np.diff((v > 1e-2).astype(int)) == 1)
    assert len(onsets) >= 2  # repeated slips
    assert 1.4 < Ff.max() < 1.55  # peaks near Fs
    after = Ff[t > first + 0.5]
    assert 0.5 < after.min() < 1.1  # drops to about Fc (a little below) while slipping


def test_break_away_force_falls_as_the_force_rate_rises():
    """Force F = r t; break-away = the applied force when v first exceeds vs."""
    fb = []
    for r in (0.1, 1.0, 10.0):
        T = 1.8 / r
        s = _push((0.0, T), [0.0, 1.8], 2000.0 / T)
        k = np.flatnonzero(np.asarray(s.v) > 1e-3)[0]
        fb.append(float(s.i[k]))
    assert abs(fb[0] - 1.5) < 0.05 * 1.5
    assert fb[0] > fb[1] > fb[2]


def _lag_loop(omega):
    """Friction force for a prescribed v = 1e-3 (cos wt + 1.5)."""
    def v_of(t):
        return 1e-3 * (jnp.cos(omega * t) + 1.5)

    def rhs(t, z, _):
        return FR.state_rhs(v_of(t), z)

    T = 2 * np.pi / omega
    ts = jnp.linspace(2 * T, 3 * T, 801)
    sol = dfx.diffeqsolve(dfx.ODETerm(rhs), dfx.Tsit5(), 0.0, 3 * T, 1e-4, jnp.zeros(1),
                          saveat=dfx.SaveAt(ts=ts),
                          stepsize_controller=dfx.PIDController(rtol=1e-9, atol=1e-14), max_steps=200000)
    v = jax.vmap(v_of)(ts)
    Ff = jax.vmap(lambda vv, z: FR.force(vv, z))(v, sol.ys)
    return np.asarray(ts), np.asarray(v), np.asarray(Ff)


def test_frictional_lag_loops_widen_with_frequency():
    widths = []
    for omega in (1.0, 10.0, 25.0):
        ts, v, Ff = _lag_loop(omega)
        acc = np.gradient(v, ts) > 0
        vg = 1.5e-3
        up = np.interp(vg, v[acc][np.argsort(v[acc])], Ff[acc][np.argsort(v[acc])])
        dn = np.interp(vg, v[~acc][np.argsort(v[~acc])], Ff[~acc][np.argsort(v[~acc])])
        widths.append(up - dn)
        # the loop surrounds the steady-state Stribeck curve
        g = 1.0 + 0.5 * np.exp(-(vg / 1e-3) ** 2) + 0.4 * vg
        assert dn < g < up
    assert 0 < widths[0] < widths[1] < widths[2]
