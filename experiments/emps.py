"""EMPS: valvejax on a real measured friction record, in closed loop (issue 14).

    python experiments/emps.py [--out experiments/results/emps.md]

Side by side in one run, on the shipped estimation record of the EMPS benchmark
(valvejax/data/emps_estimation.csv.gz; Janot, Gautier, Brunot 2019):

1. the published IDIM-LS parameters simulated in closed loop from q_ref by valvejax
   and by the independent NumPy simulator of tests/reference.py (`emps_closed_loop`,
   exact sticking Coulomb law), their agreement, and the published errors;
2. valvejax's output-error fits from the `emps` preset's rough values (never from the
   published ones): Coulomb + viscous, then LuGre;
3. what `compare` and `diagnose` say about the Coulomb + viscous residual;
4. the effect the diagnosis names added through the public effect API, refitted, and a
   second diagnosis round on the augmented model (the journal's greedy loop);
5. every error on the fitted part (0-18 s) and on the held-out rest (18-24.84 s), which
   no fit sees; the target: held-out force error of the final model <= 0.8 x that of the
   published parameters, position error no worse;
6. the time of the default fit on the full record, warm, on one core.

The settings are the CLI defaults (`identify --valve F` with F = {"preset": "emps", ...},
`diagnose` with the axis library).
"""

import argparse
import os
import sys
import tempfile
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.join(HERE, "..", "tests"))

import reference as R  # noqa: E402  (the independent NumPy simulator)

import valvejax as vj  # noqa: E402
from valvejax._cli.compare import compare_closed_loop_to  # noqa: E402  (the command's own function)
from valvejax._data.io import write_text_atomic  # noqa: E402

SPLIT_S = 18.0
DIAGNOSE_MAX_ITER = 40  # `valvejax diagnose`'s --max-iter default (identify's is 60, fit_closed_loop's default)
PUBLISHED = {"q": 0.0138, "u": 5.85}  # closed-loop simulation from q_ref, IDIM-LS parameters (README of the data)


def errs(axis, rec):
    return vj.closed_loop_errors(axis, rec)["relerr_pct"]


def fmt(e):
    return f"{e['q']:.4f} | {e['u']:.3f}"


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default=os.path.join(HERE, "results", "emps.md"))
    args = ap.parse_args(argv)
    t_start = time.time()
    rec = vj.shipped_log("emps_estimation.csv.gz")
    est, hold = rec.segment(0.0, SPLIT_S), rec.segment(SPLIT_S, 1e9)
    parts = (("full", rec), ("fitted 0-18 s", est), ("held-out 18-24.8 s", hold))
    lines = [f"# EMPS: real closed-loop friction record (issue 14)", "",
             f"`python experiments/emps.py`, run {time.strftime('%Y-%m-%d %H:%M')} on this project's 2-core x86_64 "
             "CPU (no GPU). Record: valvejax/data/emps_estimation.csv.gz (24 841 samples, 1 kHz; Janot, Gautier, "
             "Brunot 2019). Relative errors 100 ||y - yhat|| / ||y|| (%), position q | force u (= gtau u / gtau). "
             f"Fits see 0-{SPLIT_S:g} s only; the held-out part starts from the record's own state at {SPLIT_S:g} s.",
             ""]

    # 1. the published parameters, simulated by valvejax and by the reference
    idim = vj.set_params(vj.valve_from_dict({"preset": "emps", "friction": "coulomb"}),
                         {k: R.EMPS_IDIM[k] for k in ("M", "Fv", "Fc", "offset", "gtau")})
    lines += ["## 1. Published IDIM-LS parameters in closed loop", "",
              "| simulator | " + " | ".join(f"{n}: q \\| u" for n, _ in parts) + " | wall s |", "|---|---|---|---|---|"]
    t0 = time.perf_counter()
    vj_rows = {n: errs(idim, r) for n, r in parts}
    w_vj = time.perf_counter() - t0
    ref = {}
    t0 = time.perf_counter()
    for n, r in parts:
        c = R.emps_closed_loop(None, r.t, r.q_ref, q0=r.q[0], v0=(r.q[1] - r.q[0]) / (r.t[1] - r.t[0]))
        ref[n] = {"q": R.relerr_pct(r.q, c.q), "u": R.relerr_pct(r.u, c.u), "sim": c}
    w_ref = time.perf_counter() - t0
    lines.append("| valvejax (RK4, smoothed Coulomb, eps_v 1e-5 m/s) | " + " | ".join(fmt(vj_rows[n]) for n, _ in parts)
                 + f" | {w_vj:.2f} (3 runs, compile included) |")
    lines.append("| tests/reference.py (exact sticking Coulomb, NumPy) | " + " | ".join(fmt(ref[n]) for n, _ in parts)
                 + f" | {w_ref:.2f} |")
    lines.append(f"| published (closed-loop simulation from q_ref) | {PUBLISHED['q']} \\| {PUBLISHED['u']} | - | - | - |")
    s_full = vj.closed_loop_outputs(idim, rec)
    agree = {"q": R.relerr_pct(ref["full"]["sim"].q, np.asarray(s_full.q)),
             "u": R.relerr_pct(ref["full"]["sim"].u, np.asarray(s_full.u))}
    lines += ["", f"valvejax against the reference on the full record: q differs by {agree['q']:.2e} %, u by "
              f"{agree['u']:.3f} % (relative), the largest u difference {np.max(np.abs(ref['full']['sim'].u - np.asarray(s_full.u))):.4f} V.",
              "Both are below the published errors. The benchmark does not state its simulation's start, solver or "
              "treatment of sign(q') at q' = 0; here both simulators start from the record's first position and "
              "first-step velocity and run the controller on the record's sample times (see tests/reference.py for "
              "the 0.8-point effect of the start on the force error).", ""]

    # 2. output-error fits from the preset (the CLI defaults)
    lines += ["## 2. valvejax output-error fits from the `emps` preset (rough values, never the published ones)", "",
              "| model | fitted | time s | status | " + " | ".join(f"{n}: q \\| u" for n, _ in parts) + " |",
              "|---|---|---|---|---|---|---|"]
    fits = {}
    for label, fr in (("Coulomb + viscous", "coulomb"), ("LuGre", "lugre")):
        ax0 = vj.valve_from_dict({"preset": "emps", "friction": fr})
        res = vj.fit_closed_loop(ax0, est)
        fits[label] = res
        vals = ", ".join(f"{n} {res.values[n]:.4g} +- {res.stderr[n]:.2g}" for n in res.names)
        lines.append(f"| {label} | {vals} | {res.time_s:.1f} | {res.status} | "
                     + " | ".join(fmt(errs(res.axis, r)) for _, r in parts) + " |")
    lines += ["", f"Status reasons: " + "; ".join(f"{k}: {v.status}: {v.status_reason}" for k, v in fits.items()), ""]

    # 3. compare and diagnose on the Coulomb + viscous residual
    base = fits["Coulomb + viscous"]
    cmp_d, _ = vj_compare(base.axis, est)
    lines += ["## 3. What compare and diagnose say (Coulomb + viscous baseline)", "",
              f"- compare: force residual {'white' if cmp_d['residual_white'] else 'not white'}; "
              f"{cmp_d['residual_signature']}; by regime: " + ", ".join(
                  f"{k} {v['force_residual_rms_N']:.3g} N RMS (mean {v['force_residual_mean_N']:+.3g} N)"
                  for k, v in cmp_d["regimes"].items()), ""]
    t0 = time.perf_counter()
    dg = vj.diagnose_closed_loop(base, est, heldout=hold, max_iter=DIAGNOSE_MAX_ITER)
    t_dg = time.perf_counter() - t0
    lines += [f"- diagnose ({t_dg:.0f} s): verdict **{dg.verdict}** ({dg.verdict_kind}); remaining: {dg.remaining}", "",
              "| candidate | Wald (HAC) | p | fitted effect | force error fitted part | held-out force error | excess share |",
              "|---|---|---|---|---|---|---|"]
    for r in dg.ranking:
        lines.append(f"| {r['effect']} | {r['statistic']:.1f} | {r['p_value']:.2g} | "
                     + ", ".join(f"{k} {v:.4g}" for k, v in r["values"].items())
                     + f" | {r['relerr_u_before']:.3f} -> {r['relerr_u_after']:.3f} | "
                       f"{r['heldout_relerr_u_before']:.3f} -> {r['heldout_relerr_u_after']:.3f} | "
                       f"{100 * r['excess_share']:.0f} % |")

    cmp_l, _ = vj_compare(fits["LuGre"].axis, est)
    dl = vj.diagnose_closed_loop(fits["LuGre"], est, heldout=hold, max_iter=DIAGNOSE_MAX_ITER)
    lines += ["", f"- the LuGre baseline: compare: {cmp_l['residual_signature']}; diagnose: verdict **{dl.verdict}** "
              f"({dl.verdict_kind}): " + "; ".join(
                  f"{r['effect']} p {r['p_value']:.2g}, force error {r['relerr_u_before']:.3f} -> "
                  f"{r['relerr_u_after']:.3f} %, held-out {r['heldout_relerr_u_before']:.3f} -> "
                  f"{r['heldout_relerr_u_after']:.3f} %" for r in dl.ranking)]

    # 4. add the named effect as a user would (public effect API), refit, diagnose again
    journal = [("Coulomb + viscous", base)]
    model = base
    for round_ in (1, 2):
        d = dg if round_ == 1 else vj.diagnose_closed_loop(
            model, est, [c for c in vj.AXIS_LIBRARY if c not in [e.name for e in model.axis.effects]], heldout=hold,
            max_iter=DIAGNOSE_MAX_ITER)
        if d.verdict is None:
            lines += ["", f"Round {round_}: no candidate supported ({d.remaining}); the loop stops."]
            break
        ax = model.axis.with_effect(vj.EFFECTS[d.verdict].null())  # the public API: the effect, off, then refit
        names = tuple(model.names) + tuple(n for n in vj.param_names(ax) if n.startswith(d.verdict + "."))
        model = vj.fit_closed_loop(ax, est, names, staged=False)  # (from the last fit, the effect off)
        journal.append((f"+ {d.verdict} ({d.verdict_kind})", model))
        if round_ == 2:
            lines += ["", f"Round 2 diagnosis of the augmented model: verdict {d.verdict} ({d.verdict_kind}); "
                      f"remaining: {d.remaining}"]
    lines += ["", "## 4. The journal: each effect added, refitted, errors", "",
              "| model | " + " | ".join(f"{n}: q \\| u" for n, _ in parts) + " | status |", "|---|---|---|---|---|"]
    lines.append("| published IDIM-LS (valvejax closed loop) | " + " | ".join(fmt(vj_rows[n]) for n, _ in parts) + " | - |")
    for label, m in journal:
        lines.append(f"| {label} | " + " | ".join(fmt(errs(m.axis, r)) for _, r in parts) + f" | {m.status} |")
    final = journal[-1][1]
    h_final, h_idim = errs(final.axis, hold), vj_rows["held-out 18-24.8 s"]
    ratio = h_final["u"] / h_idim["u"]
    lines += ["", f"**Target** (held-out force error <= 0.8 x the published parameters', position no worse): "
              f"{h_final['u']:.3f} % against {h_idim['u']:.3f} % = **{ratio:.3f} x** "
              f"({'met' if ratio <= 0.8 else 'NOT met'}); position {h_final['q']:.4f} % against {h_idim['q']:.4f} % "
              f"({'no worse' if h_final['q'] <= h_idim['q'] else 'worse'}).",
              "Final values: " + ", ".join(f"{n} {final.values[n]:.5g} +- {final.stderr[n]:.2g}" for n in final.names),
              "", "How to read the effects: `directional_viscous.dFv` < 0 means the viscous coefficient is Fv + dFv "
              "towards +q and Fv - dFv towards -q (lower moving towards +q). A negative `quadratic_drag.c` is not a "
              "drag: it is a force growing with the square of the speed *along* the motion, i.e. with the larger Fv "
              "a viscous friction that grows less than linearly with the speed. The library's candidates are "
              "shapes of a force residual; the diagnosis names the shape, the values say which physics fits it."]

    # 6. time of the default fit on the full record, warm, one core
    cv = vj.valve_from_dict({"preset": "emps", "friction": "coulomb"})
    vj.fit_closed_loop(cv, rec)
    times = []
    for _ in range(2):
        t0 = time.perf_counter()
        r_full = vj.fit_closed_loop(cv, rec)
        times.append(time.perf_counter() - t0)
    lines += ["", "## 5. Time", "",
              f"Default fit (Coulomb + viscous: M, Fv, offset, Fc) on the full record, warm: {min(times):.1f} s, "
              f"{max(times):.1f} s (two runs, {r_full.n_iter} LM iterations; target 30 s). "
              f"The whole experiment took {time.time() - t_start:.0f} s."]
    text = "\n".join(lines) + "\n"
    vj_io_write(args.out, text)
    print(text)


def vj_compare(axis, rec):
    with tempfile.TemporaryDirectory() as d:  # (its figures are not kept)
        return compare_closed_loop_to(d, axis, rec)


def vj_io_write(path, text):
    os.makedirs(os.path.dirname(path), exist_ok=True)
    write_text_atomic(path, text)


if __name__ == "__main__":
    main()
