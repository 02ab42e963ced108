"""The `valvejax` command line: a thin layer over the public API.

Each command lives in `valvejax/_cli/<name>.py` with `add_parser(sub)` and
`run(args) -> int`. One error path for all commands: every expected failure
becomes one line naming the input and the problem on stderr. Exit status: 0
success, 1 some input failed (a bad log, valve file or solver failure), 2 a
usage error (a bad option: argparse's, or `UsageError`), 130 interrupted
(Ctrl-C; results already written are kept, every write being atomic). A
traceback appears only with `--debug` (before or after the command).
"""

import argparse
import importlib
import os
import signal
import sys
import threading
import warnings

from .._results import UsageError, ValvejaxError, ValvejaxWarning
from .._jit_cache import cache_dir, cache_root, enable_persistent_cache
from .fleet import use_one_thread_xla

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
    """Where the command line keeps JAX's persistent compilation cache: this
    CPU's folder (`cpu_key`) under $VALVEJAX_CACHE_DIR, "off" (or empty) for
    none, default ~/.cache/valvejax/jax (see `_jit_cache` for the cache's trust
    boundary). Every program is cached, the small ones too, so that a Dask
    worker's first log (`--workers`) loads what an earlier run compiled."""
    return cache_dir(cache_root(environ))


def _one_line_warnings():
    def show(message, category, filename, lineno, file=None, line=None):
        if issubclass(category, ValvejaxWarning):
            print(f"warning: {message}", file=sys.stderr)
        else:
            print(f"warning: {category.__name__}: {message} ({os.path.basename(filename)}:{lineno})", file=sys.stderr)

    warnings.showwarning = show


def _interrupt_message(args):
    out = getattr(args, "out", None)
    kept = f"; finished results are kept in {out}" if out else ""
    return f"valvejax {args.command}: interrupted{kept} (re-run the same command to go on)"


def _stop_on_sigint(args):
    """Ctrl-C stops at once, even inside a compiled computation (Python runs
    its own handler only when the computation returns): Python's C-level
    handler writes the signal to a wake-up pipe in whichever thread takes it,
    and a watcher thread reading that pipe prints one line and exits 130.
    Nothing finished is lost: every result is written atomically (a temporary
    file, then a rename), so an exit between two writes leaves whole files only."""
    if threading.current_thread() is not threading.main_thread() or not hasattr(os, "pipe"):
        return False
    r, w = os.pipe()
    os.set_blocking(w, False)

    def watch():
        while True:
            got = os.read(r, 1)
            if got and got[0] == signal.SIGINT:
                sys.stderr.write(_interrupt_message(args) + "\n")
                sys.stderr.flush()
                os._exit(130)

    signal.signal(signal.SIGINT, lambda *a: None)  # the pipe does the work; no KeyboardInterrupt in between
    signal.set_wakeup_fd(w, warn_on_full_buffer=False)
    threading.Thread(target=watch, name="valvejax-sigint", daemon=True).start()
    return True


def check_out(args):
    out = getattr(args, "out", None)
    if out is not None and os.path.exists(out) and not os.path.isdir(out):
        raise UsageError(f"--out {out}: exists and is not a folder")


def main(argv=None) -> int:
    console = argv is None  # the console script (not a call from Python, e.g. a test)
    argv = list(sys.argv[1:] if argv is None else argv)
    debug = "--debug" in argv
    argv = [a for a in argv if a != "--debug"]
    parser = build_parser()
    args = parser.parse_args(argv)  # a usage error exits 2 with argparse's one-line message
    if not getattr(args, "command", None):
        parser.print_help()
        return 2
    _one_line_warnings()
    use_one_thread_xla()  # before the first computation: the same arithmetic in this process and in every worker
    if console and not debug:
        _stop_on_sigint(args)
    try:
        check_out(args)
        enable_persistent_cache(cache_root(), exported=True)
        return int(args.run(args) or 0)
    except UsageError as exc:
        if debug:
            raise
        print(f"valvejax {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        if debug:
            raise
        print(_interrupt_message(args), file=sys.stderr)
        return 130
    except (ValvejaxError, ValueError, OSError) as exc:
        if debug:
            raise
        print(f"valvejax {args.command}: error: {exc}", file=sys.stderr)
        return 1
    except Exception as exc:  # an unexpected failure: still one line, the traceback with --debug
        if debug:
            raise
        msg = " ".join(str(exc).split())[:300]
        print(f"valvejax {args.command}: error: {type(exc).__name__}: {msg} (run with --debug for the traceback)",
              file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
