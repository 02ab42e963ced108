"""Solver set-up: batching with per-element failure reports, method choice."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import valvejax as vj
from valvejax._signals import LogSignal
from valvejax._solve import rk4


def _batch(values):
    base = vj.thesis()
    return jax.vmap(lambda m: vj.set_params(base, {"m": m}))(jnp.asarray(values))


def test_vmap_reports_failure_per_element_without_nan_leaking():
    # a negative spool mass makes the spool equation unstable: it blows up
    valves = _batch([0.4, -0.4, 0.5])
    sol = vj.simulate_batch(valves, vj.VoltageDrive(vj.thesis_sim(scale=0.05)), fs=500.0)
    st = np.asarray(sol.status)
    assert st[0] == 0 and st[2] == 0 and st[1] != 0
    assert np.all(np.isfinite(np.asarray(sol.q)[[0, 2]]))
    with pytest.raises(vj.SimulationError, match=r"batch element\(s\) \[1\]"):
        vj.check(sol)


def test_batch_equals_individual_runs():
    drive = vj.VoltageDrive(vj.thesis_sim(scale=0.05))
    valves = _batch([0.3, 0.5])
    sb = vj.simulate_batch(valves, drive, fs=500.0)
    for j, m in enumerate([0.3, 0.5]):
        s = vj.simulate(vj.set_params(vj.thesis(), {"m": m}), drive, fs=500.0)
        # batched XLA kernels use vectorised transcendental functions: agreement
        # to round-off amplified by the stick-slip, not bit for bit
        np.testing.assert_allclose(np.asarray(sb.q[j]), np.asarray(s.q), rtol=1e-7, atol=1e-12)


def test_status_is_traceable_under_jit():
    @eqx.filter_jit
    def run(vl):
        return vj.simulate(vl, vj.VoltageDrive(vj.thesis_sim(scale=0.02)), fs=500.0,
                           method=vj.Adaptive(max_steps=5), throw=False).status

    assert int(run(vj.thesis())) == 1


def test_method_choice():
    from valvejax import STEP_POLICY

    assert isinstance(vj.STEP_POLICY.for_drive(vj.VoltageDrive(vj.thesis_sim())), vj.Adaptive)
    assert isinstance(vj.STEP_POLICY.for_drive(vj.VoltageDrive(vj.thesis_sim(), vj.SineDither(2.0, 100.0))), vj.FixedStep)
    # a step makes fixed-step RK4 unstable: adaptive even with dither
    assert isinstance(vj.STEP_POLICY.for_drive(vj.VoltageDrive(vj.step(6.0, 0.01, 0.1), vj.SineDither(2.0, 100.0))),
                      vj.Adaptive)
    m = vj.STEP_POLICY.for_drive(vj.VoltageDrive(vj.thesis_sim(), pwm=vj.FourierPWM(frequency_hz=200.0)))
    assert isinstance(m, vj.FixedStep) and m.dt <= 1 / (6 * 200 * 12) + 1e-15


def test_uneven_ts_rejected_for_fixed_step():
    with pytest.raises(ValueError, match="uniformly"):
        vj.simulate(vj.thesis(), vj.VoltageDrive(vj.thesis_sim(scale=0.1)), ts=np.array([0, 0.1, 0.3]),
                    method=vj.FixedStep())


def test_a_logs_voltage_is_presampled_as_the_loop_would_evaluate_it():
    """A voltage-driven log without a current column (`VoltageDrive` of a `LogSignal`) is sampled before the
    RK4 loop (`rk4.presampled`), as a current drive is; the outputs match the loop that evaluates the
    voltage at every stage (`rk4._rk4_direct`) to rounding carried through the stick-slip. A formula drive
    (a ramp) stays in the loop."""
    valve = vj.thesis()
    t = np.arange(0.0, 3.0 + 5e-4, 1e-3)
    u = np.interp(t, [0.0, 0.2, 1.5, 2.8, 3.0], [0.0, 0.0, 9.0, 1.0, 1.0])
    drive = vj.VoltageDrive(LogSignal.of(t, u))
    assert rk4.presampled(drive) and not rk4.presampled(vj.VoltageDrive(vj.thesis_sim(scale=0.05)))
    ts, y0, method = jnp.asarray(t), valve.init_state(), vj.FixedStep(5e-4)
    a = np.asarray(rk4.rk4_solve(valve, drive, ts, y0, method, 1e-3)[0])
    b = np.asarray(rk4._rk4_direct(valve, drive, ts, y0, method, 1e-3)[0])
    assert np.ptp(a[:, 0]) > 0.5 * np.ptp(b[:, 0]) > 0  # the spool moves
    scale = np.max(np.abs(b), axis=0)
    assert np.all(np.max(np.abs(a - b), axis=0) <= 1e-4 * scale)
    assert np.max(np.abs(a[:, 0] - b[:, 0])) <= 1e-6 * scale[0]
