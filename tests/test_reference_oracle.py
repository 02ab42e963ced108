"""The independent oracle (tests/reference.py: NumPy/SciPy, no valvejax) and
valvejax against it.

(a) the general simulator reproduces the original `reference()`;
(b) valvejax (public API only) agrees with the oracle, without effects and
    with library effects, where the physics is the same; where valvejax
    regularises (magnetic hysteresis: play + 2 ms relaxation; sensor lag: a
    difference of two lags with tau0 = 1 ms; overlap: smoothed at 1e-8 m) the
    stated tolerance is looser and the effect itself is much larger than the
    difference;
(c) the random case generators are deterministic per seed and draw within
    their stated ranges; their logs have the requested noise and are read by
    valvejax;
(d) the EMPS closed loop tracks q_ref and the measured record.

Measured on this project's 2-core CPU (thesis-sim at scale 0.2, 3 s, 2 kHz;
valvejax Adaptive(rtol = atol = 1e-10); max |q_vj - q_ref| / span):
no effect 5.5e-9 (voltage) and 4.1e-9 (current); force_saturation 1.1e-8,
stroke_force 1.5e-9, flow_force 3.3e-9, coil_drift 3.1e-9, position_friction
3.4e-9, pressure_friction 5.8e-9, pwm_ripple 1.4e-7 (current) to 2.5e-7;
overlap 1.3e-6 (smoothing); magnetic_hysteresis 3.1e-4 (relaxation; the
effect itself moves q by 5.9e-2); sensor_lag 5.2e-3 (two-lag form; the effect
moves q by 4.6e-2).
"""

import functools
import math

import numpy as np
import pytest

import reference as R

KNOTS = R.thesis_sim_knots(scale=0.2)  # 3 s
TS = np.arange(0.0, 3.0 + 1e-12, 1.0 / 2000.0)


# ------------------------------------------------------------------ (a)


def test_general_simulator_reproduces_reference_no_dither():
    _, _, x_old, q_old = R.reference(KNOTS, TS)
    sim = R.simulate_valve({}, KNOTS, TS, drive="voltage")
    span = np.ptp(q_old)
    assert span > 10.0  # the thesis valve: ~14 L/min at 12 V
    # measured 2.4e-9 (both DOP853 rtol 1e-10, the same equations)
    assert np.max(np.abs(sim.q - q_old)) / span < 1e-7
    assert np.max(np.abs(sim.x - x_old)) / np.ptp(x_old) < 1e-7
    # and the current drive is a different model: it must differ (no back-EMF, no coil lag)
    cur = R.simulate_valve({}, KNOTS, TS, drive="current")
    assert np.max(np.abs(cur.q - q_old)) / span > 1e-4


def test_general_simulator_reproduces_reference_with_dither():
    knots = R.thesis_sim_knots(scale=0.05)
    ts = np.arange(0.0, 0.75 + 1e-12, 1.0 / 2000.0)
    _, _, _, q_old = R.reference(knots, ts, dither=(2.0, 100.0))
    sim = R.simulate_valve({}, knots, ts, drive="voltage", dither=(2.0, 100.0))
    assert np.max(np.abs(sim.q - q_old)) / np.ptp(q_old) < 1e-7


def test_fast_integration_agrees_with_dop853():
    """The long-log path (odeint, LSODA) against DOP853 on a well-conditioned
    dithered case, and the play operator's two event schemes against each other."""
    d = (3.0, 120.0)
    knots = R.thesis_sim_knots(scale=0.1)
    ts = np.arange(0.0, 1.5 + 1e-12, 1.0 / 2000.0)
    a = R.simulate_valve({}, knots, ts, drive="current", dither=d)
    b = R.simulate_valve({}, knots, ts, drive="current", dither=d, method="odeint", rtol=1e-8)
    assert np.max(np.abs(a.q - b.q)) / np.ptp(a.q) < 1e-6
    eff = {"magnetic_hysteresis": {"w": 2e-3}}
    a = R.simulate_valve({}, KNOTS, TS, drive="voltage", effects=eff)
    b = R.simulate_valve({}, KNOTS, TS, drive="voltage", effects=eff, method="odeint", rtol=1e-12)
    assert np.max(np.abs(a.q - b.q)) / np.ptp(a.q) < 1e-6  # measured 1.2e-9


def test_play_operator_is_the_true_play():
    """Current drive: i(t) is known, so the magnetising current must equal a
    brute-force discrete play operator of i on a fine grid (independent code)."""
    w = 2e-3
    d = (3.0, 128.0)
    knots = R.thesis_sim_knots(scale=0.1)
    ts = np.arange(0.0, 1.5 + 1e-12, 1.0 / 2000.0)
    tf = np.linspace(0.0, 1.5, 1_500_001)
    i = np.clip(np.interp(tf, [k[0] for k in knots], [k[1] for k in knots])
                + d[0] / 100 * 12 * np.sin(2 * np.pi * d[1] * tf), 0, 12) / 100.0
    p = np.empty_like(i)
    pp = 0.0
    for n, v in enumerate(i.tolist()):
        pp = min(max(pp, v - w), v + w)
        p[n] = pp
    sim = R.simulate_valve({}, knots, ts, drive="current", dither=d,
                           effects={"magnetic_hysteresis": {"w": w}}, method="odeint", rtol=1e-9)
    err = np.max(np.abs(sim.i_mag - np.interp(ts, tf, p)))
    assert err < 1e-8  # A (measured 2e-10); w = 2e-3 A
    assert np.max(np.abs(sim.i_mag - sim.i)) > 0.9 * w  # the play does act


# ------------------------------------------------------------------ (b)

vj = pytest.importorskip("valvejax")


def _vj_q(knots, ts, drive, effects=None, params=None):
    """valvejax through its public API only."""
    valve = vj.thesis()
    if params:
        valve = vj.set_params(valve, params)
    for name, pr in (effects or {}).items():
        valve = valve.with_effect(vj.make_effect(name, **pr))
    tk = tuple(float(k[0]) for k in knots)
    uk = np.array([k[1] for k in knots], float)
    cmd = vj.PiecewiseLinear(tk, uk)
    if drive == "voltage":
        dr = vj.VoltageDrive(cmd)
    else:  # a current-controlled amplifier: i = u / R exactly
        dr = vj.CurrentDrive(vj.PiecewiseLinear(tk, uk / float(R.THESIS["R"])), cmd)
    sol = vj.simulate(valve, dr, ts=ts, method=vj.Adaptive(rtol=1e-10, atol=1e-10))
    return np.asarray(sol.q)


@functools.lru_cache(maxsize=None)
def _oracle(drive, effect=None):
    eff = {effect: dict(R.TYPICAL[effect])} if effect else None
    return R.simulate_valve({}, KNOTS, TS, drive=drive, effects=eff).q


# (drive, effect, tolerance on max |dq| / span): 1e-6 where the physics is the
# same (measured 1e-9..1e-8); looser where valvejax regularises.
CASES = [
    ("voltage", None, 1e-6),
    ("current", None, 1e-6),
    ("voltage", "force_saturation", 1e-6),
    ("current", "flow_force", 1e-6),
    ("voltage", "magnetic_hysteresis", 1e-3),  # play + 2 ms relaxation vs the true play (3.1e-4)
    ("current", "sensor_lag", 8e-3),  # difference of two lags (tau0 = 1 ms) vs a true lag (5.2e-3)
]
SLOW_CASES = [
    ("voltage", "coil_drift", 1e-6),
    ("voltage", "overlap", 2e-5),  # valvejax's dead zone is smoothed at 1e-8 m (measured 1.3e-6)
    ("current", "stroke_force", 1e-6),
    ("current", "position_friction", 1e-6),
    ("voltage", "pressure_friction", 1e-6),
    ("current", "pwm_ripple", 1e-5),  # measured 1.4e-7
    ("current", "magnetic_hysteresis", 1e-3),
    ("voltage", "sensor_lag", 8e-3),
]


def _check_agreement(drive, effect, tol):
    q_ref = _oracle(drive, effect)
    span = np.ptp(q_ref)
    q = _vj_q(KNOTS, TS, drive, {effect: dict(R.TYPICAL[effect])} if effect else None)
    err = np.max(np.abs(q - q_ref)) / span
    assert err < tol, (drive, effect, err)
    if effect:
        size = np.max(np.abs(q_ref - _oracle(drive))) / span
        # the comparison is not vacuous: the effect moves the output far more than the tolerance
        assert size > 4 * tol and size > 5 * err, (effect, size, err)


@pytest.mark.parametrize("drive,effect,tol", CASES)
def test_valvejax_agrees_with_oracle(drive, effect, tol):
    _check_agreement(drive, effect, tol)


@pytest.mark.slow
@pytest.mark.parametrize("drive,effect,tol", SLOW_CASES)
def test_valvejax_agrees_with_oracle_more_effects(drive, effect, tol):
    _check_agreement(drive, effect, tol)


def test_valvejax_agrees_on_random_friction():
    """Away from the preset: a random case's friction, current drive, no dither."""
    case = R.random_identification_case(6)  # Fc 0.021 N, Fs 0.061 N, sigma0 3.2e4 N/m
    fr = case.friction
    q_ref = R.simulate_valve(fr, KNOTS, TS, drive="current").q
    q = _vj_q(KNOTS, TS, "current", params=fr)
    assert np.max(np.abs(q - q_ref)) / np.ptp(q_ref) < 1e-5


def test_effect_parameters_match_valvejax():
    """The oracle's effects carry valvejax's names and typical strengths."""
    assert set(R.TYPICAL) == set(vj.LIBRARY)
    for name, typ in R.TYPICAL.items():
        eff = vj.make_effect(name, **typ)
        assert {k: float(v) for k, v in vj.EFFECTS[name].typical.items()} == typ, name
        assert eff.name == name
    assert not set(R.OUTSIDE) & set(vj.EFFECTS)  # outside the library
    assert set(R.PARAM_NAMES) <= set(vj.param_names(vj.thesis()))


# ------------------------------------------------------------------ (c)


def test_identification_cases_deterministic_and_in_range():
    cases = [R.random_identification_case(s) for s in range(200)]
    assert R.random_identification_case(17) == cases[17]
    assert cases[3] != cases[4]
    r, fr = R.ID_RANGE, R.FRICTION_RANGE
    for c in cases:
        f = c.friction
        assert fr["Fc"][0] <= f["Fc"] <= fr["Fc"][1]
        assert 1.05 <= f["Fs"] / f["Fc"] <= 3.0
        assert 1e-5 <= f["vs"] <= 1e-3 and 1e4 <= f["sigma0"] <= 1e6
        assert 235.0 <= f["sigma1"] <= 940.0 and 0.1 <= f["sigma2"] <= 0.4
        assert c.fs in r["fs"] and 500.0 <= c.fs <= 5000.0
        assert 10.0 - 1e-9 <= c.duration <= 60.0 + 1e-9
        assert 0.3 <= c.noise_pct <= 3.0
        assert c.knots[0] == (0.0, 0.0) and all(0.0 <= u <= 12.0 for _, u in c.knots)
        assert all(b[0] >= a[0] for a, b in zip(c.knots, c.knots[1:]))
        if c.dither:
            assert 0.5 <= c.dither[0] <= 5.0 and 50.0 <= c.dither[1] <= 200.0
        if c.drive == "current":
            assert c.log_current and 2e-5 <= c.current_noise_A <= 2e-4
        if c.noise_filter_hz:
            assert 30.0 <= c.noise_filter_hz < 0.45 * c.fs
        for k in ("m", "R", "L", "alpha", "k", "C", "Kq", "Vmax"):
            assert c.params[k] == R.THESIS[k]
    assert {c.protocol for c in cases} == set(R.SHAPES)
    assert {c.drive for c in cases} == {"current", "voltage"}
    n_d = sum(c.dither is not None for c in cases)
    assert 40 <= n_d <= 100  # p = 0.35 of 200
    # log-uniform: the geometric midpoint splits the draws roughly in half
    lo = sum(c.friction["Fc"] < math.sqrt(0.02 * 0.5) for c in cases)
    assert 70 <= lo <= 130


def test_diagnosis_cases_deterministic_and_in_range():
    names = list(R.TYPICAL) + list(R.OUTSIDE) + [None]
    for name in names:
        cases = [R.random_diagnosis_case(s, name) for s in range(30)]
        assert R.random_diagnosis_case(5, name) == cases[5]
        for c in cases:
            assert c.effect == name and c.drive == "voltage" and not c.log_current
            assert c.protocol in ("thesis_exp", "fast_ramp")
            assert c.duration == 30.0 if c.protocol == "thesis_exp" else 4.0 <= c.duration <= 8.0
            assert 0.3 <= c.noise_pct <= 2.0 and 20.0 <= c.noise_filter_hz <= 100.0
            assert 0.02 <= c.friction["Fc"] <= 0.5
            if name is None:
                assert c.effects == {} and c.strength == 0.0
                continue
            assert 0.3 <= c.strength <= 3.0
            key = R.STRENGTH_PARAM[name]
            typ = (R.TYPICAL.get(name) or R.OUTSIDE[name])[key]
            assert c.effects[name][key] == pytest.approx(typ * c.strength)
            assert c.truth[f"{name}.{key}"] == c.effects[name][key]
            if name == "supply_ripple":
                assert 5.0 <= c.effects[name]["f_hz"] <= 40.0
    # the same seed gives different draws for different effects
    assert R.random_diagnosis_case(0, "overlap").params != R.random_diagnosis_case(0, "flow_force").params


def test_log_noise_and_csv_read_by_valvejax(tmp_path):
    case = R.random_diagnosis_case(1, "stroke_force")  # fast ramp with dither, 500 Hz
    assert case.protocol == "fast_ramp"
    log = R.make_log(case)
    log2 = R.make_log(case)
    np.testing.assert_array_equal(log["q"], log2["q"])  # deterministic noise
    noise = log["q"] - log["q_clean"] - case.offset_q
    assert np.std(noise) == pytest.approx(case.noise_pct / 100.0 * log["span"], rel=0.15)
    c = math.exp(-2 * math.pi * case.noise_filter_hz / case.fs)
    rho = np.corrcoef(noise[1:], noise[:-1])[0, 1]
    assert abs(rho - c) < 0.1  # first-order filtered noise: lag-1 correlation c
    path = R.write_csv(tmp_path / "blind.csv", log)
    text = path.read_text()
    assert text.splitlines()[0].startswith("# source: ") and "\nt,u,q\n" in text
    lg = vj.read_log(str(path))
    assert lg.i is None and lg.n == len(log["t"])
    np.testing.assert_allclose(np.asarray(lg.y), log["q"], rtol=1e-8, atol=1e-9)
    meta = lg.metadata()
    assert meta["hidden effect"].startswith("stroke_force")
    assert "Fc=" in meta["truth"]


def test_identification_log_with_current(tmp_path):
    case = R.random_identification_case(1)  # thesis_exp 19 s, 5 kHz, current drive, no dither
    case = R.IdentificationCase(**{**case.__dict__, "fs": 500.0})  # keep the test quick
    log = R.make_log(case)
    assert log["wall_s"] < 30.0
    assert log["i"] is not None
    di = log["i"] - log["sim"].i
    assert np.std(di) == pytest.approx(case.current_noise_A, rel=0.15)
    path = R.write_csv(tmp_path / "id.csv", log)
    lg = vj.read_log(str(path))
    assert lg.i is not None and lg.fs == pytest.approx(500.0)
    assert "\nt,u,i,q\n" in path.read_text()


# ------------------------------------------------------------------ (d)


@functools.lru_cache(maxsize=None)
def _emps():
    return R.read_emps()


def test_emps_closed_loop_tracks_reference_and_record():
    d = _emps()
    n = 3001  # the first 3 s
    t, q_ref, q, u = (d[k][:n] for k in ("t", "q_ref", "q", "u"))
    dt = t[1] - t[0]
    sim = R.emps_closed_loop(R.EMPS_IDIM, t, q_ref, q0=q[0], v0=(q[1] - q[0]) / dt)
    assert R.relerr_pct(q_ref, sim.q) < 1.0  # tracking (measured 0.4 % over the record)
    assert R.relerr_pct(q, sim.q) < 0.01  # against the measured position
    assert R.relerr_pct(u, sim.u) < 8.0  # against the measured control (published force: 5.85 %)
    assert np.all(np.abs(sim.u) <= 10.0)
    # the controller law on the simulated samples
    qf = 0.5 * sim.q[1:] + 0.5 * sim.q[:-1]
    u_hat = 160.18 * 243.45 * (q_ref[2:] - sim.q[2:]) - 243.45 * np.diff(qf) / 1e-3
    np.testing.assert_allclose(sim.u[2:], np.clip(u_hat, -10, 10), atol=1e-9)
    # a wrong mass must show
    bad = R.emps_closed_loop({**R.EMPS_IDIM, "M": 2 * R.EMPS_IDIM["M"]}, t, q_ref, q0=q[0],
                             v0=(q[1] - q[0]) / dt)
    assert R.relerr_pct(u, bad.u) > R.relerr_pct(u, sim.u) + 1.0


def test_emps_exact_step_matches_numerical_integration():
    """The closed-form Coulomb + viscous step (with sticking) against
    solve_ivp with a terminal event at v = 0."""
    from scipy.integrate import solve_ivp

    M, Fv, Fc = 95.1089, 203.5034, 20.3935
    for q0, v0, Fd, h in [(0.0, 0.05, 5.0, 0.5), (0.1, -0.02, 60.0, 0.3), (0.0, 0.0, 40.0, 0.2),
                          (0.0, 0.01, -100.0, 0.05)]:
        q1, v1 = R._coulomb_viscous_step(q0, v0, h, Fd, M, Fv, Fc)

        def f(_, y, s):
            return [y[1], (Fd - Fv * y[1] - Fc * s) / M]

        def stop(_, y, s):
            return y[1]

        stop.terminal = True
        t, y = 0.0, [q0, v0]
        while t < h:
            s = np.sign(y[1]) if y[1] != 0 else (np.sign(Fd) if abs(Fd) > Fc else 0.0)
            if s == 0.0:
                break
            stop.direction = -s  # v returning to zero from the side it moves on
            sol = solve_ivp(f, (t, h), y, args=(s,), events=stop, rtol=1e-12, atol=1e-14, method="DOP853")
            t, y = sol.t[-1], [sol.y[0, -1], sol.y[1, -1]]
            if sol.status == 1:
                y[1] = 0.0
        assert q1 == pytest.approx(y[0], abs=1e-10) and v1 == pytest.approx(y[1], abs=1e-9)


def test_emps_lugre_runs():
    d = _emps()
    n = 501
    t, q_ref, q = d["t"][:n], d["q_ref"][:n], d["q"][:n]
    v0 = (q[1] - q[0]) / (t[1] - t[0])
    lug = R.emps_closed_loop(R.EMPS_IDIM, t, q_ref, q0=q[0], v0=v0, friction="lugre")
    cv = R.emps_closed_loop(R.EMPS_IDIM, t, q_ref, q0=q[0], v0=v0)
    e_q, e_u = R.relerr_pct(q, lug.q), R.relerr_pct(cv.u, lug.u)
    assert e_q < 0.05, e_q  # against the record
    assert e_u < 20.0, e_u  # LuGre with Fs = Fc stays near Coulomb + viscous


@pytest.mark.slow
def test_emps_full_record_errors():
    """The whole record with the published parameters (see reference.py for
    the measured numbers: q 0.0011 %, u 4.56 %; published 0.0138 %, 5.85 %)."""
    d = _emps()
    t = d["t"]
    v0 = (d["q"][1] - d["q"][0]) / (t[1] - t[0])
    sim = R.emps_closed_loop(R.EMPS_IDIM, t, d["q_ref"], q0=d["q"][0], v0=v0)
    assert R.relerr_pct(d["q"], sim.q) < 0.0138 * 2
    assert R.relerr_pct(d["u"], sim.u) < 5.85 * 1.2
