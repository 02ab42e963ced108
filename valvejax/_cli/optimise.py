"""`valvejax optimise`: gradient-based dither optimisation; writes
recommendation.json, map.csv, summary.txt and figures (map with the
optimiser's path, hysteresis loops before and after).

Two modes (the two branches of thesis section 6.2): by default a high PWM
frequency plus an external sine dither (amplitude, frequency); with --pwm no
external dither, the PWM frequency alone is optimised and its current ripple
is the dither. recommendation.json then has "mode": "pwm",
amplitude_pct = 0, frequency_hz = pwm_frequency_hz = the PWM frequency, and
vibration_pct = the ripple over the ramps (duty 0 and 1 in the holds leave
no PWM ripple there); map.csv has one row per PWM frequency."""

import os


from .._optimise.loss import DEFAULT_VIBRATION_LIMIT_PCT, DEFAULT_WEIGHT
from .._optimise.optimise import Bounds, recommend
from .._model.params import thesis
from ..plots.optimise import plot_loops, plot_map, plot_pwm_map
from .._data.io import load_valve, write_json_atomic
from .._results import UsageError
from .common import add_out, add_valve, check_number, parse_range, write_csv_atomic


def _characteristics_lines(rec):
    """The summary lines shared by both branches: characteristics, the
    tuning rule and the optimiser's effort."""
    rc = rec["rule_check"]
    return [
        f"natural frequency {rec['natural_frequency_hz']:.1f} Hz sliding, "
        f"{rec['characteristics'].get('natural_frequency_sticking_hz') or float('nan'):.1f} Hz sticking; "
        f"cut-off (-3 dB) {rec['cutoff_frequency_hz']:.1f} Hz",
        f"rule 'away from the natural frequency': {rc['away_from_natural_frequency_hz']} (sliding), "
        f"{rc['away_from_natural_frequency_sticking_hz']} (sticking); 'below the cut-off': "
        f"{rc['below_cutoff_frequency_hz']}",
        f"optimiser: {rec['optimiser']['n_map_evals']} map cells + {rec['optimiser']['n_grad_evals']} "
        f"gradient steps in {rec['optimiser']['seconds_total']:.1f} s",
    ]


def _write_summary(out, lines):
    with open(os.path.join(out, "summary.txt"), "w", encoding="utf-8") as fh:
        fh.write("\n".join(lines) + "\n")


def add_parser(sub):
    p = sub.add_parser("optimise", help="optimise dither amplitude and frequency (or, with --pwm, the PWM frequency)",
                       description="Minimise hysteresis + w * vibration over dither amplitude and "
                       "frequency (coarse map, then optax from the best cells); write "
                       "recommendation.json, map.csv, summary.txt and figures. With --pwm: the other "
                       "branch of thesis 6.2, no external dither, optimise the PWM frequency alone.")
    add_valve(p)
    p.add_argument("--amplitude-range", default="0,10", help="dither amplitude bounds, %% of Vmax (default 0,10)")
    p.add_argument("--frequency-range", default="50,350", help="dither frequency bounds, Hz (default 50,350)")
    p.add_argument("--pwm", action="store_true",
                   help="PWM branch: no external dither; optimise the PWM frequency alone (Fourier PWM), its "
                   "current ripple is the dither. recommendation.json: mode 'pwm', amplitude_pct 0, "
                   "frequency_hz = pwm_frequency_hz = the PWM frequency, vibration_pct = ripple over the ramps; "
                   "--amplitude-range and --frequency-range are ignored")
    p.add_argument("--pwm-range", default="50,400", help="PWM frequency bounds with --pwm, Hz (default 50,400)")
    p.add_argument("--weight", type=float, default=DEFAULT_WEIGHT,
                   help=f"w: %% hysteresis per %% vibration in the loss (default {DEFAULT_WEIGHT:g})")
    p.add_argument("--vibration-limit", type=float, default=DEFAULT_VIBRATION_LIMIT_PCT,
                   help=f"acceptable vibration, %% RMS of span (default {DEFAULT_VIBRATION_LIMIT_PCT:g})")
    p.add_argument("--quick", action="store_true", help="short protocols and few iterations (tests)")
    add_out(p)
    p.set_defaults(run=run)
    return p


def _bounds(args):
    a = parse_range(args.amplitude_range, "--amplitude-range")
    f = parse_range(args.frequency_range, "--frequency-range")
    pw = parse_range(args.pwm_range, "--pwm-range")
    try:
        return Bounds(amplitude=a, frequency=f, pwm=pw)
    except ValueError as exc:
        raise UsageError(f"--amplitude-range / --frequency-range / --pwm-range: {exc}") from None


def write_outputs(out, rec, res, extras):
    """recommendation.json, map.csv, summary.txt and the figures; returns
    (summary lines, figure paths relative to out)."""
    if rec.get("mode") == "pwm":
        return _write_pwm_outputs(out, rec, res, extras)
    os.makedirs(out, exist_ok=True)
    mp = res.map
    lim = rec["vibration_limit_pct"]
    rows = []
    for i, f in enumerate(mp["frequency_hz"]):
        for j, a in enumerate(mp["amplitude_pct"]):
            rows.append([f"{a:g}", f"{f:g}", f"{mp['hysteresis'][i, j]:.4f}", f"{mp['vibration'][i, j]:.5f}",
                         f"{mp['loss'][i, j]:.4f}", "+" if mp["vibration"][i, j] <= lim else "-"])
    write_csv_atomic(os.path.join(out, "map.csv"),
                     ["amplitude_pct", "frequency_hz", "hysteresis_pct", "vibration_pct", "loss", "acceptable"], rows)
    figs = ["map.png", "loops.png"]
    plot_map(mp, os.path.join(out, figs[0]), paths=res.paths, best=(rec["amplitude_pct"], rec["frequency_hz"]),
             vibration_limit_pct=lim)
    per = None if rec["amplitude_pct"] <= 0 else 1.0 / rec["frequency_hz"]
    plot_loops((extras["before"], None), (extras["after"], per), os.path.join(out, figs[1]),
               labels=("no dither", f"{rec['amplitude_pct']:.2f} % {rec['frequency_hz']:.1f} Hz"))
    rec = dict(rec, map_csv="map.csv", figures=figs)
    write_json_atomic(os.path.join(out, "recommendation.json"), rec)
    lines = [
        f"recommended dither: {rec['amplitude_pct']:.2f} % of Vmax at {rec['frequency_hz']:.1f} Hz"
        + (f", PWM {rec['pwm_frequency_hz']:.1f} Hz" if rec.get("pwm_frequency_hz") else ""),
        f"hysteresis {rec['hysteresis_pct']:.2f} % (no dither {rec['baseline_hysteresis_pct']:.2f} %), "
        f"vibration {rec['vibration_pct']:.3f} % ({'acceptable' if rec['acceptable'] else 'NOT acceptable'}, "
        f"limit {lim:g} %) on {rec['evaluation_protocol']}",
    ] + _characteristics_lines(rec)
    _write_summary(out, lines)
    return lines, figs


def _write_pwm_outputs(out, rec, res, extras):
    """The --pwm outputs: map.csv (one row per PWM frequency), map.png (1-D),
    loops.png, recommendation.json, summary.txt."""
    os.makedirs(out, exist_ok=True)
    mp = res.map
    lim = rec["vibration_limit_pct"]
    rows = [[f"{f:g}", f"{mp['hysteresis'][k]:.4f}", f"{mp['vibration'][k]:.5f}", f"{mp['loss'][k]:.6g}",
             f"{mp['gradient'][k]:.6g}", "+" if mp["vibration"][k] <= lim else "-"]
            for k, f in enumerate(mp["pwm_frequency_hz"])]
    write_csv_atomic(os.path.join(out, "map.csv"),
                     ["pwm_frequency_hz", "hysteresis_pct", "vibration_pct", "loss", "dloss_dfpwm_per_hz",
                      "acceptable"], rows)
    figs = ["map.png", "loops.png"]
    fp = rec["pwm_frequency_hz"]
    plot_pwm_map(mp, os.path.join(out, figs[0]), paths=res.paths, best=fp, vibration_limit_pct=lim)
    plot_loops((extras["before"], None), (extras["after"], 1.0 / fp), os.path.join(out, figs[1]),
               labels=("no dither (high-frequency PWM)", f"PWM {fp:.1f} Hz, no dither"))
    rec = dict(rec, map_csv="map.csv", figures=figs)
    write_json_atomic(os.path.join(out, "recommendation.json"), rec)
    lines = [
        f"recommended PWM frequency: {fp:.1f} Hz, no external dither (ripple {rec['pwm_ripple_current_ma']:.1f} "
        "mA peak-to-peak at duty 0.5)",
        f"hysteresis {rec['hysteresis_pct']:.2f} % (no dither {rec['baseline_hysteresis_pct']:.2f} %), "
        f"vibration over the ramps {rec['vibration_pct']:.3f} % ({'acceptable' if rec['acceptable'] else 'NOT acceptable'}, "
        f"limit {lim:g} %) on {rec['evaluation_protocol']}",
    ] + _characteristics_lines(rec)
    _write_summary(out, lines)
    return lines, figs


def run(args):
    check_number(args.weight, "--weight", low=0.0)
    check_number(args.vibration_limit, "--vibration-limit", low=0.0, low_open=True)
    bounds = _bounds(args)
    valve = load_valve(args.valve)
    rec, res, extras = recommend(valve, bounds=bounds, weight=args.weight, pwm=args.pwm,
                                 vibration_limit_pct=args.vibration_limit, quick=args.quick)
    lines, _ = write_outputs(args.out, rec, res, extras)
    for line in lines:
        print(line)
    print(f"-> {os.path.join(args.out, 'recommendation.json')}")
    return 0


def demo_step(out_dir, ctx):
    """Optimise dither for ctx["identified_valve"] (else the thesis valve)."""
    valve = ctx.get("identified_valve")
    which = "identified valve"
    if valve is None:
        valve, which = thesis(), "thesis valve"
    quick = bool(ctx.get("quick"))
    rec, res, extras = recommend(valve, quick=quick)
    sub = os.path.join(out_dir, "optimise")
    lines, figs = write_outputs(sub, rec, res, extras)
    ctx["recommendation"] = {k: rec[k] for k in ("amplitude_pct", "frequency_hz", "hysteresis_pct")}
    return {"summary": [f"{which}: " + lines[0]] + lines[1:], "figures": [f"optimise/{f}" for f in figs],
            "results": {k: rec[k] for k in ("amplitude_pct", "frequency_hz", "hysteresis_pct", "vibration_pct",
                                            "baseline_hysteresis_pct", "natural_frequency_hz",
                                            "cutoff_frequency_hz", "acceptable")}}
