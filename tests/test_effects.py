"""The effect library: null values are exactly off, typical strengths change
the output, derivatives at null are finite and informative (score tests),
valve files round-trip, and a user's own effect plugs in."""

from typing import ClassVar

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import valvejax as vj
from valvejax.effects import EFFECTS, LIBRARY, AbstractEffect, register_effect, typical_effect

TS = np.arange(0, 1.5 + 1e-9, 1 / 250)
M = vj.FixedStep(2.5e-4)


@pytest.fixture(scope="module")
def drive():
    return vj.VoltageDrive(vj.thesis_sim(scale=0.1))


@pytest.fixture(scope="module")
def base_q(drive):
    return np.asarray(vj.simulate(vj.thesis(), drive, ts=TS, method=M).q)


def test_library_has_the_contract_names():
    assert set(LIBRARY) == {"magnetic_hysteresis", "force_saturation", "stroke_force", "flow_force", "overlap",
                            "sensor_lag", "coil_drift", "position_friction", "pressure_friction", "pwm_ripple"}
    for n in LIBRARY:
        cls = EFFECTS[n]
        assert cls.__doc__ and len(cls.__doc__) > 80, n
        assert cls.typical and set(cls.typical) == set(vj.effects.effect_params(cls.null())), n
        assert set(cls.bounds) == set(cls.typical), n


@pytest.mark.parametrize("name", LIBRARY)
def test_null_is_off_typical_is_on_and_score_is_finite(name, drive, base_q):
    vl0 = vj.thesis().with_effect(EFFECTS[name].null())
    q0 = np.asarray(vj.simulate(vl0, drive, ts=TS, method=M).q)
    assert np.max(np.abs(q0 - base_q)) < 1e-9 * np.ptp(base_q)
    q1 = np.asarray(vj.simulate(vj.thesis().with_effect(typical_effect(name)), drive, ts=TS, method=M).q)
    assert np.all(np.isfinite(q1))
    if name != "coil_drift":  # 0.5 %/s over 1.5 s is small but nonzero
        assert np.sqrt(np.mean((q1 - base_q) ** 2)) > 1e-3 * np.ptp(base_q), name
    par = next(iter(EFFECTS[name].typical))
    full = f"{name}.{par}"
    J = jax.jacfwd(lambda p: vj.simulate(vj.set_params(vl0, {full: p}), drive, ts=TS, method=M).q)(jnp.asarray(0.0))
    J = np.asarray(J)
    assert np.all(np.isfinite(J)), name
    if EFFECTS[name].score == "derivative":
        assert np.max(np.abs(J)) * EFFECTS[name].typical[par] > 1e-3 * np.ptp(base_q), name


def test_sensor_lag_is_a_first_order_lag(drive):
    """On a clean ramp the lagged output equals the true one delayed by tau (to O(tau tau0))."""
    tau = 0.02
    from valvejax.valve import thesis_valve

    vl = thesis_valve(friction=vj.NoFriction())
    q = np.asarray(vj.simulate(vl, drive, ts=TS, method=M).q)
    ql = np.asarray(vj.simulate(vl.with_effect(vj.make_effect("sensor_lag", tau=tau)), drive, ts=TS, method=M).q)
    from scipy.signal import lfilter

    c = np.exp(-(TS[1] - TS[0]) / tau)
    ref = lfilter([1 - c], [1, -c], q, zi=[c * q[0]])[0]
    lag = np.max(np.abs(ql - q))
    assert lag > 0.03 * np.ptp(q)  # tau * slope = 0.02 s * 28.8 (L/min)/s = 4 % of span
    assert np.max(np.abs(ql - ref)) < 0.1 * lag


def test_magnetic_hysteresis_widens_the_loop(drive):
    from valvejax.valve import thesis_valve

    vl = thesis_valve(friction=vj.NoFriction())  # no friction: any loop is magnetic
    ts = np.arange(0, 1.5 + 1e-9, 1 / 1000)
    s0 = vj.simulate(vl, drive, ts=ts, method=M)
    s1 = vj.simulate(vl.with_effect(vj.make_effect("magnetic_hysteresis", w=2e-3)), drive, ts=ts, method=M)
    h0 = float(vj.metrics.hysteresis_pct(ts, s0.u_cmd, s0.q))
    h1 = float(vj.metrics.hysteresis_pct(ts, s1.u_cmd, s1.q))
    assert h0 < 1.0
    assert h1 > 2.0  # 2 w / (full current 0.12 A) = 3.3 % of span


def test_valve_file_round_trip_with_effects(tmp_path):
    vl = vj.thesis().with_effect(typical_effect("overlap")).with_effect(typical_effect("flow_force"))
    p = tmp_path / "v.json"
    vj.save_valve(vl, p)
    back = vj.load_valve(p)
    assert [e.name for e in back.effects] == ["overlap", "flow_force"]
    assert float(vj.get_param(back, "overlap.xd")) == pytest.approx(1.4e-5)


def test_make_effect_rejects_unknown_parameters():
    with pytest.raises(ValueError, match="no parameter"):
        vj.make_effect("overlap", width=1.0)
    with pytest.raises(ValueError, match="unknown effect"):
        vj.make_effect("backlash")


def test_user_effect_plugs_in(drive, base_q):
    @register_effect
    class SupplyDip(AbstractEffect):
        """A supply-pressure dip: the flow gain falls by `depth` (fraction) for t in [1, 1.2] s."""

        depth: float
        name: ClassVar[str] = "test_supply_dip"
        typical: ClassVar[dict] = {"depth": 0.1}

        @classmethod
        def null(cls):
            return cls(depth=jnp.asarray(0.0))

        def output(self, y, ctx):
            return y * (1.0 - self.depth * ((ctx.t > 1.0) & (ctx.t < 1.2)))

    try:
        vl = vj.thesis().with_effect(vj.make_effect("test_supply_dip", depth=0.2))
        q = np.asarray(vj.simulate(vl, drive, ts=TS, method=M).q)
        m = (TS > 1.01) & (TS < 1.19)
        assert np.allclose(q[m], 0.8 * base_q[m], rtol=1e-6, atol=1e-9)
        assert "test_supply_dip.depth" in vj.param_names(vl)
    finally:
        EFFECTS.pop("test_supply_dip", None)
