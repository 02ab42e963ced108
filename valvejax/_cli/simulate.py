"""`valvejax simulate`: simulate a valve under a protocol, write
simulation.csv (t,u_cmd,u,i,x,v,z,q) and summary.json."""

import os

import numpy as np

from .. import _metrics as metrics
from .. import load_valve, simulate, thesis
from .._data.io import write_json_atomic
from .._drives import FourierPWM, SineDither, VoltageDrive
from .._signals import protocol
from ..plots.simulate import plot_hysteresis
from .._results import UsageError
from .common import (MAX_OUTPUT_RATE_HZ, add_out, add_valve, check_amplitude_pct, check_command, check_number,
                     check_solver_budget, write_csv_atomic)


def add_parser(sub):
    p = sub.add_parser("simulate", help="simulate a valve under a protocol",
                       description="Simulate a valve; write simulation.csv and summary.json.")
    add_valve(p)
    p.add_argument("--protocol", default="thesis-sim",
                   help="thesis-sim | thesis-exp | step:V[:T] | sine:OFFSET:AMP:HZ:T | "
                   "chirp:OFFSET:AMP:F0:F1:T | staircase:V1,V2,...[:HOLD] (V, s, Hz)")
    p.add_argument("--dither-amplitude", type=float, default=0.0, help="dither amplitude, %% of Vmax")
    p.add_argument("--dither-frequency", type=float, default=100.0, help="dither frequency, Hz")
    p.add_argument("--pwm-frequency", type=float, default=None,
                   help="low-frequency PWM carrier, Hz (default: high-frequency PWM, averaged)")
    p.add_argument("--fs", type=float, default=1000.0, help="output sampling rate, Hz")
    add_out(p)
    p.set_defaults(run=run)
    return p


def build_drive(valve, args):
    try:
        cmd = protocol(args.protocol, Vmax=float(valve.Vmax))
    except ValueError as exc:
        raise UsageError(f"--protocol: {exc}") from None
    check_command(cmd, valve.Vmax)
    check_amplitude_pct(args.dither_amplitude, "--dither-amplitude")
    check_number(args.dither_frequency, "--dither-frequency", low=0.0, low_open=True)
    dither = SineDither(float(args.dither_amplitude), float(args.dither_frequency), float(valve.Vmax)) \
        if args.dither_amplitude > 0 else None
    kw = {}
    if args.pwm_frequency is not None:
        check_number(args.pwm_frequency, "--pwm-frequency", low=0.0, low_open=True)
        kw["pwm"] = FourierPWM(Vsupply=float(valve.Vmax), frequency_hz=float(args.pwm_frequency))
    drive = VoltageDrive(cmd, dither, **kw)
    check_solver_budget(drive, "--pwm-frequency" if args.pwm_frequency is not None and dither is None
                        else "--dither-frequency" if dither is not None and args.pwm_frequency is None
                        else "--dither-frequency / --pwm-frequency")
    return drive


def simulate_to(out, valve, drive, fs, protocol_name):
    sol = simulate(valve, drive, fs=fs)
    cols = ["t", "u_cmd", "u", "i", "x", "v", "z", "q"]
    data = np.column_stack([np.asarray(getattr(sol, "ts" if c == "t" else c)) for c in cols])
    os.makedirs(out, exist_ok=True)
    write_csv_atomic(os.path.join(out, "simulation.csv"), cols, (["%.9g" % v for v in row] for row in data))
    summary = {"protocol": protocol_name, "output": valve.output.name, "output_unit": valve.output.unit}
    period = drive.dither_period
    try:
        summary.update(metrics.summarize(sol, period))
    except ValueError as exc:  # e.g. a step has no falling branch
        summary.update(hysteresis_pct=None, vibration_pct=float(metrics.vibration_pct(sol.ts, sol.u_cmd, sol.q, period)),
                       note=str(exc))
    summary["n_steps"] = int(sol.n_steps)
    write_json_atomic(os.path.join(out, "summary.json"), summary)
    return sol, summary


def run(args):
    check_number(args.fs, "--fs", low=0.0, low_open=True, high=MAX_OUTPUT_RATE_HZ)
    valve = load_valve(args.valve)
    drive = build_drive(valve, args)
    _, s = simulate_to(args.out, valve, drive, args.fs, args.protocol)
    h = s.get("hysteresis_pct")
    print(f"simulated {args.protocol} ({drive.t1:g} s): hysteresis "
          f"{'n/a' if h is None else f'{h:.2f} %'}, vibration {s['vibration_pct']:.3f} % "
          f"-> {os.path.join(args.out, 'simulation.csv')}")
    return 0


def demo_step(out_dir, ctx):
    """Simulate the thesis valve without and with 2 % 100 Hz dither."""
    valve = thesis()
    res = {}
    sols = {}
    for label, dither in [("no dither", None), ("2 % 100 Hz", SineDither(2.0, 100.0))]:
        drive = VoltageDrive(protocol("thesis-sim"), dither)
        sub = os.path.join(out_dir, "simulate", label.replace(" ", "").replace("%", "pct"))
        sol, s = simulate_to(sub, valve, drive, 2000.0, "thesis-sim")
        sols[label] = (sol, drive.dither_period)
        res[label] = s
    plot_hysteresis(sols, os.path.join(out_dir, "simulate", "hysteresis.png"))
    lines = [f"thesis valve, thesis-sim: hysteresis {s['hysteresis_pct']:.2f} % ({k})" for k, s in res.items()]
    ctx["thesis_valve"] = valve
    return {"summary": lines, "figures": ["simulate/hysteresis.png"], "results": res}
