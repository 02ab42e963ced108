"""`valvejax optimise` end to end (quick mode) and its demo step."""

import json
import os

import pytest

from valvejax._cli import main as cli
from valvejax._cli import optimise as cli_opt

KEYS = ("amplitude_pct", "frequency_hz", "hysteresis_pct", "vibration_pct", "baseline_hysteresis_pct",
        "natural_frequency_hz", "cutoff_frequency_hz")


def test_cli_optimise_writes_recommendation(tmp_path, capsys):
    out = tmp_path / "opt"
    # default ranges and weight given explicitly (same compiled loss as the other quick tests)
    rc = cli.main(["optimise", "--quick", "--amplitude-range", "0,10", "--frequency-range", "50,350",
                   "--weight", "10", "--out", str(out)])
    assert rc == 0
    rec = json.loads((out / "recommendation.json").read_text())
    for k in KEYS:
        assert isinstance(rec[k], float), k
    assert 0.0 <= rec["amplitude_pct"] <= 10.0 and 50.0 <= rec["frequency_hz"] <= 350.0
    assert rec["loss"]["weight"] == 10.0
    assert rec["map_csv"] == "map.csv" and set(rec["figures"]) == {"map.png", "loops.png"}
    for f in ("map.csv", "map.png", "loops.png", "summary.txt"):
        assert (out / f).stat().st_size > 0
    header = (out / "map.csv").read_text().splitlines()[0]
    assert header == "amplitude_pct,frequency_hz,hysteresis_pct,vibration_pct,loss,acceptable"
    assert "recommended dither" in capsys.readouterr().out


def test_cli_ranges_are_parsed_into_bounds():
    p = cli.build_parser()
    args = p.parse_args(["optimise", "--amplitude-range", "1,8", "--frequency-range", "60,300", "--pwm",
                         "--pwm-range", "100,200"])
    b = cli_opt._bounds(args)
    assert b.amplitude == (1.0, 8.0) and b.frequency == (60.0, 300.0) and b.pwm == (100.0, 200.0)
    assert args.pwm


@pytest.mark.parametrize("argv, msg, code", [
    (["--amplitude-range", "5,1"], "LOW < HIGH", 2),  # a bad option: a usage error (contract)
    (["--frequency-range", "abc"], "LOW,HIGH", 2),
    (["--weight", "-1"], "--weight", 2),
    (["--valve", "does-not-exist.json"], "does-not-exist", 1),  # a missing input file: the input failed
])
def test_cli_optimise_bad_input_exits_2_or_1(tmp_path, capsys, argv, msg, code):
    rc = cli.main(["optimise", "--quick", "--out", str(tmp_path)] + argv)
    assert rc == code
    assert msg in capsys.readouterr().err


@pytest.mark.slow
def test_demo_step_uses_identified_valve(tmp_path):
    import valvejax as vj

    valve = vj.set_params(vj.thesis(), {"Fc": 0.15, "Fs": 0.3})
    ctx = {"quick": True, "identified_valve": valve}
    r = cli_opt.demo_step(str(tmp_path), ctx)
    assert r["summary"][0].startswith("identified valve")
    for f in r["figures"]:
        assert os.path.exists(tmp_path / f)
    assert ctx["recommendation"]["hysteresis_pct"] < r["results"]["baseline_hysteresis_pct"]


@pytest.mark.slow
def test_cli_optimise_pwm_branch_resimulated_independently(tmp_path):
    """--pwm: the PWM frequency alone, no sine dither; the recommendation
    re-simulated with the core `simulate` (FourierPWM, dither amplitude 0, a
    finer step than the CLI's) gives the reported hysteresis and ramp ripple."""
    import numpy as np

    import valvejax as vj
    from valvejax import _metrics as metrics
    from valvejax._optimise.optimise import ramp_vibration_pct

    out = tmp_path / "pwm"
    rc = cli.main(["optimise", "--quick", "--pwm", "--pwm-range", "50,400", "--out", str(out)])
    assert rc == 0
    rec = json.loads((out / "recommendation.json").read_text())
    for k in KEYS:
        assert isinstance(rec[k], float), k
    fp = rec["pwm_frequency_hz"]
    assert rec["mode"] == "pwm" and rec["amplitude_pct"] == 0.0 and rec["frequency_hz"] == fp
    assert 50.0 <= fp <= 400.0 and rec["bounds"] == {"pwm_frequency_hz": [50.0, 400.0]}
    for p in rec["optimiser"]["stop_reasons"]:
        assert ("no relative improvement" in p) or ("max_iter" in p) or ("non-finite" in p)
    header = (out / "map.csv").read_text().splitlines()
    assert header[0] == "pwm_frequency_hz,hysteresis_pct,vibration_pct,loss,dloss_dfpwm_per_hz,acceptable"
    assert len(header) == 1 + 4
    for f in ("map.png", "loops.png", "summary.txt"):
        assert (out / f).stat().st_size > 0
    valve = vj.thesis()
    cmd = vj.thesis_sim(scale=0.2)
    drive = vj.VoltageDrive(cmd, vj.SineDither(0.0, fp), vj.FourierPWM(frequency_hz=fp))
    sol = vj.simulate(valve, drive, fs=4000.0, method=vj.FixedStep(2.5e-5))
    h = float(metrics.hysteresis_pct(sol.ts, sol.u_cmd, sol.q, 1 / fp))
    vib = ramp_vibration_pct(sol.ts, sol.u_cmd, sol.q, 1 / fp)
    assert rec["hysteresis_pct"] == pytest.approx(h, abs=0.05)
    assert rec["vibration_pct"] == pytest.approx(vib, rel=0.05)
    assert rec["hysteresis_pct"] < rec["baseline_hysteresis_pct"]
    assert rec["acceptable"] == (rec["vibration_pct"] <= rec["vibration_limit_pct"])
    assert np.isfinite(rec["pwm_ripple_current_ma"])
