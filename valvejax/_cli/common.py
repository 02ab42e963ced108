"""Helpers shared by the CLI commands."""

from .._data.io import write_csv_atomic as write_csv_atomic  # noqa: F401  (the commands import it from here)


def add_out(p, default="out"):
    p.add_argument("--out", default=default, help=f"output directory (default: {default})")


def add_valve(p, required=False):
    p.add_argument("--valve", default=None, required=required,
                   help="valve file (JSON, contract.md); default: the thesis preset")


def parse_range(text, name):
    try:
        a, b = (float(v) for v in text.split(","))
    except ValueError:
        raise ValueError(f"{name} must be 'LOW,HIGH', got {text!r}") from None
    if not a < b:
        raise ValueError(f"{name} must have LOW < HIGH, got {text!r}")
    return a, b
