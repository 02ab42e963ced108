"""The `valvejax` command line: a thin layer over the public API.

Each command lives in `valvejax/_cli/<name>.py` with `add_parser(sub)` and
`run(args) -> int`. Exit status: 0 success, 1 some input failed, 2 usage error.
"""

import argparse
import importlib
import os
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


def compile_cache_dir(environ=os.environ):
    """Where the command line keeps JAX's persistent compilation cache:
    $VALVEJAX_CACHE_DIR, "off" (or empty) for none, default
    ~/.cache/valvejax/jax. Measured: the first fit of a 30 s log in a new
    process 13.9 s without it, 7.0 s with it (1.8 s once compiled)."""
    d = environ.get("VALVEJAX_CACHE_DIR", os.path.join(os.path.expanduser("~"), ".cache", "valvejax", "jax"))
    return None if d.strip().lower() in ("", "off", "none", "0") else d


def _enable_compile_cache():
    d = compile_cache_dir()
    if d is None:
        return
    import jax

    try:
        os.makedirs(d, exist_ok=True)
    except OSError:
        return  # read-only home: run without the cache
    jax.config.update("jax_compilation_cache_dir", d)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.2)


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "command", None):
        parser.print_help()
        return 2
    _enable_compile_cache()
    try:
        return int(args.run(args) or 0)
    except (ValueError, FileNotFoundError) as exc:
        print(f"valvejax {args.command}: error: {exc}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
