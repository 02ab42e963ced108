"""Helpers shared by the CLI commands."""

import csv
import os
import tempfile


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


def write_csv_atomic(path, header, rows):
    """Write a CSV atomically (temp file + rename)."""
    d = os.path.dirname(os.path.abspath(path))
    os.makedirs(d, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=d, prefix=".tmp-", suffix=".csv")
    try:
        with os.fdopen(fd, "w", newline="", encoding="utf-8") as fh:
            w = csv.writer(fh)
            w.writerow(header)
            w.writerows(rows)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
