"""`valvejax demo`: the main job on data shipped in the package. Runs the
`demo_step` of each command module in order and writes report.md."""

import importlib
import os
import time

from .._data.io import write_json_atomic
from .common import add_out

STEPS = ("simulate", "identify", "diagnose", "optimise")


def add_parser(sub):
    p = sub.add_parser("demo", help="the whole workflow on shipped data, with a report",
                       description="Simulate the thesis valve, identify friction from a shipped log, "
                       "diagnose missing effects, optimise dither; write report.md with figures.")
    add_out(p, "demo-out")
    p.add_argument("--quick", action="store_true", help="shorter protocols (for tests)")
    p.set_defaults(run=run)
    return p


def run(args):
    out = args.out
    os.makedirs(out, exist_ok=True)
    ctx = {"quick": bool(args.quick)}
    report = ["# valvejax demo report", ""]
    results = {}
    for name in STEPS:
        spec = importlib.util.find_spec(f"valvejax._cli.{name}")
        if spec is None:
            continue
        mod = importlib.import_module(f"valvejax._cli.{name}")
        if not hasattr(mod, "demo_step"):
            continue
        t0 = time.perf_counter()
        r = mod.demo_step(out, ctx)
        dt = time.perf_counter() - t0
        results[name] = r.get("results", {})
        report += [f"## {name} ({dt:.1f} s)", ""] + [f"- {line}" for line in r["summary"]] + [""]
        report += [f"![{f}]({f})" for f in r.get("figures", [])] + [""]
        for line in r["summary"]:
            print(f"[{name}] {line}")
    with open(os.path.join(out, "report.md"), "w", encoding="utf-8") as fh:
        fh.write("\n".join(report) + "\n")
    write_json_atomic(os.path.join(out, "demo.json"), results)
    print(f"report: {os.path.join(out, 'report.md')}")
    return 0
