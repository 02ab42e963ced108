"""Reading, validating and preprocessing ramp logs (contract.md, "Measured log")."""

import jax.numpy as jnp
import numpy as np
import pytest

import valvejax as vj
from valvejax._data import preprocess as logs
from valvejax._data import filters as _dfilt
from valvejax._data import preprocess as _dprep

import reference as R

HEADER = "t,u,i,q\n"


def _ramp_rows(n=400, fs=200.0, unit_i=1.0):
    t = np.arange(n) / fs
    u = np.interp(t, [0, 0.5, 1.0, 1.5, 2.0], [0, 12, 12, 0, 0])
    i = u / 100.0 * unit_i
    q = 10 * u / 12
    return t, u, i, q


def _write(tmp_path, name, text):
    p = tmp_path / name
    p.write_bytes(text.encode("utf-8") if isinstance(text, str) else text)
    return str(p)


def _csv(t, u, i, q, delim=",", fmt="{:.6g}", header=HEADER, meta=""):
    rows = [delim.join(fmt.format(v) for v in r) for r in zip(t, u, i, q)]
    return meta + header.replace(",", delim) + "\n".join(rows) + "\n"


def test_read_good_log_with_metadata(tmp_path):
    t, u, i, q = _ramp_rows()
    p = _write(tmp_path, "a.csv", _csv(t, u, i, q, meta="# valve: test\n# fs: 200\n"))
    lg = vj.read_log(p)
    assert lg.n == len(t) and lg.output == "q" and lg.i is not None
    assert lg.meta == ("# valve: test", "# fs: 200") and lg.metadata()["valve"] == "test"
    assert abs(lg.fs - 200.0) < 1e-9


def test_semicolon_decimal_comma_bom_crlf(tmp_path):
    t, u, i, q = _ramp_rows()
    text = _csv(t, u, i, q, delim=";").replace(".", ",").replace("\n", "\r\n")
    p = _write(tmp_path, "b.csv", b"\xef\xbb\xbf" + text.encode())
    lg = vj.read_log(p)
    np.testing.assert_allclose(lg.u, u, atol=1e-5)


def test_column_mapping_and_no_current(tmp_path):
    t, u, i, q = _ramp_rows()
    text = "time\tvolt\tflow\n" + "\n".join(f"{a}\t{b}\t{c}" for a, b, c in zip(t, u, q))
    p = _write(tmp_path, "c.csv", text)
    lg = vj.read_log(p, time="time", voltage="volt", output="flow")
    assert lg.i is None and lg.output == "q"
    drive = vj.log_drive(lg)
    assert isinstance(drive, vj.VoltageDrive)


@pytest.mark.parametrize("mutate, match", [
    (lambda s: s.replace("t,u,i,q", "t,u,i,flow"), r"missing output column"),
    (lambda s: s.replace("t,u,i,q", "time,u,i,q"), r"missing column 't'"),
    (lambda s: s.replace("\n0.05,", "\n0.05x,", 1), r"column 't', row 11 \(line 12\): non-numeric cell '0.05x'"),
    (lambda s: _replace_row(s, 20, "0.095,nan,0.01,1"), r"column 'u', row 20 \(line 21\): value 'nan' is not finite"),
    (lambda s: _replace_row(s, 30, "0.145,1,0.01,inf"), r"column 'q', row 30 \(line 31\): value 'inf' is not finite"),
    (lambda s: _replace_row(s, 40, "0.19,2,0.02,1"), r"column 't', row 40 \(line 41\): duplicated time"),
    (lambda s: _replace_row(s, 40, "0.1,2,0.02,1"), r"column 't', row 40 \(line 41\): decreasing time"),
])
def test_bad_inputs_name_file_column_row(tmp_path, mutate, match):
    t, u, i, q = _ramp_rows()
    p = _write(tmp_path, "bad.csv", mutate(_csv(t, u, i, q)))
    with pytest.raises(vj.LogError, match=match) as e:
        vj.read_log(p)
    assert "bad.csv" in str(e.value)


def _replace_row(s, r, new):
    lines = s.split("\n")
    lines[r] = new  # lines[0] is the header, so data row r is lines[r]
    return "\n".join(lines)


def test_current_in_mA_is_rejected(tmp_path):
    t, u, i, q = _ramp_rows(unit_i=1000.0)
    p = _write(tmp_path, "ma.csv", _csv(t, u, i, q))
    with pytest.raises(vj.LogError, match=r"column 'i', row \d+ .*outside the physical range.*mA"):
        vj.read_log(p)


def test_no_complete_ramp(tmp_path):
    t = np.arange(400) / 200.0
    u = np.interp(t, [0, 1.0, 2.0], [0, 12, 12])  # up only
    p = _write(tmp_path, "up.csv", _csv(t, u, u / 100, u))
    with pytest.raises(vj.LogError, match=r"up.csv: column 'u': no complete ramp"):
        vj.read_log(p)


def test_uneven_sampling_is_resampled_and_reported(tmp_path):
    t, u, i, q = _ramp_rows()
    rng = np.random.default_rng(0)
    tj = t + rng.uniform(-0.3, 0.3, t.shape) / 200.0
    tj[0] = 0.0
    p = _write(tmp_path, "uneven.csv", _csv(np.sort(tj), u, i, q))
    lg = vj.read_log(p)
    assert any("resampled from uneven sampling" in n for n in lg.notes)
    assert np.allclose(np.diff(lg.t), np.diff(lg.t)[0])


def test_arrays_and_dataframe():
    pd = pytest.importorskip("pandas")
    t, u, i, q = _ramp_rows()
    lg = vj.log_from_arrays(t, u, q, i=i)
    assert lg.n == len(t)
    df = pd.DataFrame({"t": t, "u": u, "i": i, "q": q})
    assert vj.log_from_dataframe(df).n == len(t)
    df["q"] = df["q"].astype(object)
    df.loc[5, "q"] = "abc"
    with pytest.raises(vj.LogError, match=r"column 'q', row 6: non-numeric cell 'abc'"):
        vj.log_from_dataframe(df)
    with pytest.raises(vj.LogError, match=r"column 'u', row 3: value nan is not finite"):
        vj.log_from_arrays(t, np.where(np.arange(len(t)) == 2, np.nan, u), q)


def test_segments_several_ramps_and_dither_detection():
    t = np.arange(0, 6, 1e-3)
    u = np.interp(t, [0, 1, 1.5, 2.5, 3, 4, 4.5, 5.5, 6], [0, 12, 12, 0, 0, 12, 12, 0, 0])
    kinds = [s.kind for s in _dfilt.detect_segments(t, u)]
    assert kinds == ["rising", "hold", "falling", "hold", "rising", "hold", "falling", "hold"]
    ud = u + 0.3 * np.sin(2 * np.pi * 100 * t)
    assert abs(_dfilt.detect_dither_hz(t, ud) - 100.0) < 1.0
    assert _dfilt.detect_dither_hz(t, u + np.random.default_rng(0).normal(0, 0.01, t.shape)) is None
    kinds_d = [s.kind for s in _dfilt.detect_segments(t, ud)]
    assert kinds_d == kinds
    avg = _dfilt.dither_average(t, ud, 0.01)
    assert np.max(np.abs(avg - u)[500:-500]) < 0.05


def test_lowpass_is_zero_phase():
    t = np.arange(0, 2, 1e-3)
    x = np.sin(2 * np.pi * 2 * t)
    y = _dfilt.lowpass(x + 0.1 * np.sin(2 * np.pi * 200 * t), 1000.0, 20.0)
    assert np.max(np.abs(y - x)[200:-200]) < 0.01


def test_write_read_roundtrip(tmp_path):
    t, u, i, q = _ramp_rows()
    lg = vj.log_from_arrays(t, u, q, i=i, meta=("# a: 1",))
    vj.write_log(tmp_path / "w.csv", lg)
    lg2 = vj.read_log(tmp_path / "w.csv")
    np.testing.assert_allclose(lg2.y, lg.y, rtol=1e-6)
    assert lg2.meta == ("# a: 1",)


def test_shipped_logs_read():
    for name in ("ramp_valve_A.csv", "ramp_valve_A_fast.csv", "ramp_valve_A_dither.csv"):
        lg = vj.shipped_log(name)
        assert lg.i is not None and lg.output == "q"
    assert vj.shipped_log("ramp_valve_A_dither.csv").dither_hz == pytest.approx(100.0, abs=1.0)


def test_current_noise_std_and_fit_method():
    """The white-noise level of the logged current is found from its part above fs/4, also
    with a 100 Hz dither; the fit's RK4 step divides the sample step evenly."""
    lg = vj.shipped_log("ramp_valve_A.csv")  # 2e-5 A noise (its README)
    assert 0.8 < _dprep.current_noise_std(lg) / 2e-5 < 1.2
    lgd = vj.shipped_log("ramp_valve_A_dither.csv")
    assert 0.8 < _dprep.current_noise_std(lgd) / 2e-5 < 1.2
    m = vj.STEP_POLICY.for_fit(lg.fs, lg.dither_hz)
    assert isinstance(m, vj.FixedStep) and m.dt <= vj.STEP_POLICY.fit_dt_max_s and abs((1e-3 / m.dt) - round(1e-3 / m.dt)) < 1e-9
    sp = _dprep.current_spline(lg, np.zeros(lg.n))
    assert np.allclose(np.asarray(sp.coef), 0.0)  # linear in the current


def test_command_referenced_current_keeps_ramp_corners_and_is_linear():
    """The drive current: the fit to the command plus the low-passed rest. On a current-controlled
    log (true current = command / R, logged with 2e-5 A noise) it is within 2e-6 A of the true
    current everywhere (ends included), while the whole current low-passed at 20 Hz (the thesis's
    filter, reference=False) rounds the ramp corners by > 1e-4 A; it is linear in the current; a
    100 Hz dither in the current passes (rest cut at 300 Hz)."""
    from valvejax._data.synthetic import jax_map

    vl = vj.set_params(vj.thesis(), {"Fc": 0.12, "Fs": 0.25})
    cmd = vj.thesis_exp(scale=0.2)
    lg = vj.synthetic_log(vl, cmd, fs=1000.0, noise_i_A=2e-5, noise_y=0.03, seed=3)
    exact = np.asarray(jax_map(cmd, lg.t)) / float(vl.R)
    assert np.max(np.abs(_dprep.current_for_drive(lg) - exact)) < 2e-6
    assert np.max(np.abs(_dprep.current_for_drive(lg, reference=False) - exact)) > 1e-4
    rng = np.random.default_rng(0)
    a, b = rng.normal(size=lg.n), rng.normal(size=lg.n)
    np.testing.assert_allclose(_dprep.filter_current(lg, 2 * a - 3 * b),
                               2 * _dprep.filter_current(lg, a) - 3 * _dprep.filter_current(lg, b), atol=1e-12)
    d = vj.SineDither(jnp.asarray(2.0), jnp.asarray(100.0))  # 2 % of 12 V: 2.4e-3 A through 100 Ohm
    lgd = vj.synthetic_log(vl, cmd, fs=2000.0, noise_i_A=2e-5, noise_y=0.03, seed=3, dither=d)
    exd = (np.asarray(jax_map(cmd, lgd.t)) + np.asarray(jax_map(d, lgd.t))) / float(vl.R)
    assert np.max(np.abs(_dprep.current_for_drive(lgd) - exd)) < 0.05 * 2.4e-3


@pytest.mark.parametrize("drive", ["voltage", "current"])
def test_drive_current_follows_the_command_through_the_coil_lag(tmp_path, drive):
    """The reference's coil (tests/reference.py, independent of valvejax) under a voltage with a clipped
    88 Hz dither, its current logged with 5e-5 A noise: `command_lag` finds L / R (1 ms) within 10 %, the
    command reference carries the dither, and the drive current is closer to the true current than the raw
    measured one and than half the static reference's drive (the static reference plus its rest low-passed
    at 3x the dither frequency, the drive before the lag: the clipped dither's harmonics above that are
    filtered out). Under a current-controlled amplifier (u = the command, the dither only in the current)
    the lag is below 5 % of L / R, the reference does not carry the dither, and the rest at 3x the dither
    frequency keeps it (the reference alone is 3e-3 A off)."""
    case = R.LogCase(seed=5, params=R.full_params({"Fc": 0.05, "Fs": 0.08}), knots=R.triangle_knots(3.0),
                     protocol="triangle", fs=2000.0, drive=drive, dither=(4.0, 88.0, 0.3), current_noise_A=5e-5)
    d = R.make_log(case)
    lg = vj.read_log(R.write_csv(str(tmp_path / "log.csv"), d))
    true_i = np.asarray(d["sim"].i)
    rms = lambda x: float(np.sqrt(np.mean(np.square(x))))
    lag, carries = _dprep.command_lag(lg)
    err = rms(_dprep.current_for_drive(lg) - true_i)
    raw = rms(np.asarray(lg.i) - true_i)
    coil = case.params["L"] / case.params["R"]
    if drive == "voltage":
        st = _dprep.command_reference(lg, lg.i, 0.0)
        static = st + _dfilt.lowpass(np.asarray(lg.i) - st, lg.fs, 3.0 * lg.dither_hz, long_pad="odd")
        assert abs(lag / coil - 1) < 0.1, lag
        assert carries is True
        assert err < 0.6 * raw and err < 0.5 * rms(static - true_i), (err, raw, rms(static - true_i))
    else:
        assert lag < 0.05 * coil and carries is False, (lag, carries)
        assert err < 1.5 * raw, (err, raw)
