"""The effect library: null values are exactly off, typical strengths change
the output, derivatives at null are finite and informative (score tests),
valve files round-trip, and a user's own effect plugs in."""

from typing import ClassVar

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import valvejax as vj
from valvejax import EFFECTS, LIBRARY, AbstractEffect, register_effect, typical_effect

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
        assert cls.typical and set(cls.typical) == set(vj.effect_params(cls.null())), n
        assert set(cls.bounds) == set(cls.typical), n


@pytest.fixture(scope="module")
def all_null():
    """The thesis valve with every library effect at its null value (one
    structure, so one compilation serves every effect below)."""
    vl = vj.thesis()
    for n in LIBRARY:
        vl = vl.with_effect(EFFECTS[n].null())
    return vl


def _full(name):
    return f"{name}.{next(iter(EFFECTS[name].typical))}"


def test_null_is_exactly_off(all_null, drive, base_q):
    q0 = np.asarray(vj.simulate(all_null, drive, ts=TS, method=M).q)
    assert np.max(np.abs(q0 - base_q)) < 1e-9 * np.ptp(base_q)


def test_typical_strength_changes_the_output(all_null, drive, base_q):
    for name in LIBRARY:
        val = EFFECTS[name].typical[_full(name).split(".")[1]]
        q1 = np.asarray(vj.simulate(vj.set_params(all_null, {_full(name): val}), drive, ts=TS, method=M).q)
        assert np.all(np.isfinite(q1)), name
        # coil_drift: 0.5 %/s over 1.5 s is small but not zero
        assert np.sqrt(np.mean((q1 - base_q) ** 2)) > 1e-3 * np.ptp(base_q), name


def test_derivatives_at_null_are_finite_and_informative(all_null, drive, base_q):
    full = [_full(n) for n in LIBRARY]
    typ = np.array([EFFECTS[n].typical[f.split(".")[1]] for n, f in zip(LIBRARY, full)])

    def f(a):
        return vj.simulate(vj.set_params(all_null, {n: a[k] * typ[k] for k, n in enumerate(full)}), drive,
                           ts=TS, method=M).q

    J = np.asarray(jax.jacfwd(f)(jnp.zeros(len(full))))
    assert np.all(np.isfinite(J))
    for k, n in enumerate(LIBRARY):
        if EFFECTS[n].score == "derivative":  # secant ones are degenerate at null by design
            assert np.max(np.abs(J[:, k])) > 1e-3 * np.ptp(base_q), n


def test_sensor_lag_is_a_first_order_lag(drive):
    """On a clean ramp the lagged output is the true one through tau dy_m/dt = y - y_m (to O(tau0/tau))."""
    from scipy.signal import lfilter

    from helpers import thesis_valve

    tau = 0.02
    vl = thesis_valve(friction=vj.NoFriction())
    q = np.asarray(vj.simulate(vl, drive, ts=TS, method=M).q)
    ql = np.asarray(vj.simulate(vl.with_effect(vj.make_effect("sensor_lag", tau=tau)), drive, ts=TS, method=M).q)
    tf = np.arange(0, 1.5 + 1e-9, 1e-4)
    qf = np.asarray(vj.simulate(vl, drive, ts=tf, method=M).q)
    c = np.exp(-1e-4 / tau)
    ref = lfilter([1 - c], [1, -c], qf)[::40]
    lag = np.max(np.abs(ql - q))
    assert lag > 0.03 * np.ptp(q)  # tau * slope = 0.02 s * 28.8 (L/min)/s = 4 % of span
    assert np.max(np.abs(ql - ref)) < 0.1 * lag  # measured 0.052 vs 0.64


def test_magnetic_hysteresis_widens_the_loop(drive):
    from helpers import thesis_valve

    vl = thesis_valve(friction=vj.NoFriction())  # no friction: any loop is magnetic
    ts = np.arange(0, 1.5 + 1e-9, 1 / 1000)
    s0 = vj.simulate(vl, drive, ts=ts, method=M)
    s1 = vj.simulate(vl.with_effect(vj.make_effect("magnetic_hysteresis", w=2e-3)), drive, ts=ts, method=M)
    h0 = float(vj.hysteresis_pct(ts, s0.u_cmd, s0.q))
    h1 = float(vj.hysteresis_pct(ts, s1.u_cmd, s1.q))
    assert h1 > h0 + 2.0  # 2 w / (full current 0.12 A) = 3.3 % of span; h0: the dynamic lag only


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
