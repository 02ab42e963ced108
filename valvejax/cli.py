"""The `valvejax` command line: a thin layer over the public API.

Each command lives in `valvejax/_cli/<name>.py` with `add_parser(sub)` and
`run(args) -> int`. Exit status: 0 success, 1 some input failed, 2 usage error.
"""

import argparse
import importlib
import sys

COMMANDS = ("demo", "simulate", "identify", "compare", "diagnose", "optimise")


def _modules():
    mods = []
    for name in COMMANDS:
        if importlib.util.find_spec(f"valvejax._cli.{name}") is not None:
            mods.append(importlib.import_module(f"valvejax._cli.{name}"))
    return mods


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="valvejax",
        description="Differentiable hydraulic proportional valve: simulate, identify friction "
        "from ramp logs, diagnose missing effects, optimise dither. SI inside; dither amplitude "
        "in % of Vmax, frequencies in Hz, hysteresis and vibration in % of the output span.",
    )
    sub = p.add_subparsers(dest="command", metavar="COMMAND")
    for mod in _modules():
        mod.add_parser(sub)
    return p


class _Parser(argparse.ArgumentParser):
    pass


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "command", None):
        parser.print_help()
        return 2
    try:
        return int(args.run(args) or 0)
    except (ValueError, FileNotFoundError) as exc:
        print(f"valvejax {args.command}: error: {exc}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
