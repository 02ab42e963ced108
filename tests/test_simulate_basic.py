"""Basic behaviour of the core model on short protocols."""

import numpy as np
import pytest

import valvejax as vj
from valvejax import _metrics as metrics


def test_static_gain_without_friction():
    """With no friction the spool settles at x = alpha u / (R k) (eq. 7-8 at rest)."""
    from helpers import thesis_valve

    vl = thesis_valve(friction=vj.NoFriction())
    sol = vj.simulate(vl, vj.VoltageDrive(vj.step(6.0, 0.0, 3.0)), fs=200.0)
    x_expected = 20.0 * 6.0 / (100.0 * 17000.0)
    assert abs(float(sol.x[-1]) - x_expected) < 1e-4 * x_expected
    assert abs(float(sol.q[-1]) - 1e5 * x_expected) < 1e-3


def test_thesis_sim_short_has_hysteresis_and_dither_reduces_it():
    vl = vj.thesis()
    cmd = vj.thesis_sim(scale=0.4)
    s0 = vj.simulate(vl, vj.VoltageDrive(cmd), fs=2000.0)
    d = vj.SineDither(5.0, 100.0)
    s1 = vj.simulate(vl, vj.VoltageDrive(cmd, d), fs=2000.0)
    h0 = float(metrics.hysteresis_pct(s0.ts, s0.u_cmd, s0.q))
    h1 = float(metrics.hysteresis_pct(s1.ts, s1.u_cmd, s1.q, 1 / 100.0))
    assert h0 > 10.0
    assert h1 < 0.5 * h0


def test_simulation_error_is_raised_eagerly():
    vl = vj.thesis()
    with pytest.raises(vj.SimulationError, match="maximum number of solver steps"):
        vj.simulate(vl, vj.VoltageDrive(vj.thesis_sim(scale=0.1)), method=vj.Adaptive(max_steps=10))


def test_current_driven_mode_bypasses_coil():
    vl = vj.thesis()
    ts = np.linspace(0, 0.3, 301)
    cur = vj.Sampled(ts, np.full_like(ts, 0.06))
    cmd = vj.Sampled(ts, np.full_like(ts, 6.0))
    sol = vj.simulate(vl, vj.CurrentDrive(cur, cmd), ts=ts)
    assert np.allclose(np.asarray(sol.i), 0.06)
    # steady state within the friction band (|F| <= Fs) of alpha i / k
    x_free = 20.0 * 0.06 / 17000.0
    assert abs(float(sol.x[-1]) - x_free) <= 0.2 / 17000.0 + 1e-9
