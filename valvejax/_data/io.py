"""All file access: atomic writes (JSON, CSV, text), valve files, logs, and
the data shipped inside the package.

Every result valvejax writes goes through `write_text_atomic` (a temporary
file in the same folder, then `os.replace`), so a reader never sees half a
file and an interrupted run leaves the previous version intact.
"""

import csv
import gzip
import io
import json
import math
import os

import numpy as np
from jaxtyping import ArrayLike, Float  # noqa: F401

from .._model.params import thesis, valve_from_dict, valve_to_dict
from .._model.axis import Axis
from .._model.valve import Valve
from .._results import LogError, ValveFileError
from .atomic import write_bytes_atomic, write_text_atomic
from .log import ClosedLoopLog, Log, parse_log_text

DATA_DIR = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "data")
"""The folder of the data shipped in the package (valvejax/data)."""


def _strict(obj):
    """`obj` with non-finite floats as None (JSON has no inf or NaN) and NumPy scalars as Python ones."""
    if isinstance(obj, dict):
        return {k: _strict(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_strict(v) for v in obj]
    if hasattr(obj, "tolist") and not isinstance(obj, (str, bytes)):
        return _strict(obj.tolist())
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def write_json_atomic(path, obj) -> None:
    """Write JSON to `path` atomically (strict JSON: a non-finite number is written as null)."""
    write_text_atomic(path, json.dumps(_strict(obj), indent=2, default=float, allow_nan=False) + "\n")


def write_csv_atomic(path, header, rows) -> None:
    """Write a CSV (a header row, then `rows`) atomically."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(header)
    w.writerows(rows)
    write_text_atomic(path, buf.getvalue())


def read_json(path):
    """Read a JSON file; a syntax error names the file."""
    if os.path.isdir(path):
        raise ValveFileError(f"{path}: is a directory, not a JSON file")
    if not os.path.exists(path):
        raise ValveFileError(f"{path}: no such file")
    try:
        with open(path, encoding="utf-8") as fh:
            return json.load(fh)
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ValveFileError(f"{path}: not valid JSON ({exc})") from None
    except OSError as exc:
        raise ValveFileError(f"{path}: cannot be read ({exc.strerror})") from None


def read_log(path: str | os.PathLike, **kw) -> Log | ClosedLoopLog:
    """Read and validate a ramp-log CSV (contract.md, "Measured log"), or a
    closed-loop record (a `q_ref` column: "Closed-loop records"). A missing
    file, a folder or an unreadable file is a `LogError` naming the path.

    **Arguments:**

    - `path`: the CSV file.
    - `**kw`: the column options of `parse_log_text`: `time`, `voltage`,
      `current`, `output` (column names), `output_kind` ("q" or "p"), `resample`.

    **Returns:** the validated `Log` (SI; output in L/min or bar), or `ClosedLoopLog`.
    """
    path = os.fspath(path)
    if os.path.isdir(path):
        raise LogError(f"{path}: is a directory, not a log file")
    if not os.path.exists(path):
        raise LogError(f"{path}: no such log file")
    try:
        with open(path, "rb") as fh:
            raw = fh.read()
    except OSError as exc:
        raise LogError(f"{path}: cannot be read ({exc.strerror})") from None
    if path.endswith(".gz"):
        try:
            raw = gzip.decompress(raw)
        except (OSError, EOFError) as exc:
            raise LogError(f"{path}: not a valid gzip file ({exc})") from None
    return parse_log_text(raw, path, **kw)


def write_log(path: str | os.PathLike, log: Log, fmt: str = "%.7g") -> None:
    """Write a log as the contract's CSV (metadata lines, then t,u[,i],q|p), atomically.

    **Arguments:**

    - `path`: the CSV file to write (its folder is created).
    - `log`: the log.
    - `fmt`: the number format of the values (default `"%.7g"`).

    **Returns:** None.
    """
    cols = ["t", "u"] + (["i"] if log.i is not None else []) + [log.output]
    data = [np.asarray(log.t), np.asarray(log.u)] + ([np.asarray(log.i)] if log.i is not None else []) + \
        [np.asarray(log.y)]
    buf = io.StringIO()
    for m in log.meta:
        buf.write((m if m.startswith("#") else "# " + m) + "\n")
    buf.write(",".join(cols) + "\n")
    np.savetxt(buf, np.column_stack(data), fmt=fmt, delimiter=",")
    write_text_atomic(path, buf.getvalue())


def shipped_path(name: str) -> str:
    """The path of a file shipped in valvejax/data."""
    return os.path.join(DATA_DIR, name)


def shipped_log(name: str = "ramp_valve_A.csv") -> Log | ClosedLoopLog:
    """A log shipped in the package (`valvejax/data/`, described in its
    README.md): synthetic valve logs, and the real EMPS record
    `emps_estimation.csv.gz` (a `ClosedLoopLog`).

    **Arguments:**

    - `name`: the file name.

    **Returns:** the validated `Log` or `ClosedLoopLog`.
    """
    return read_log(shipped_path(name))


def load_valve(path: str | os.PathLike | None) -> Valve | Axis:
    """Read a valve file (JSON, contract.md, "Valve file").

    **Arguments:**

    - `path`: the file, or None for the `thesis` preset.

    **Returns:** the `Valve` (or the `Axis` of an `"emps"` file).

    **Raises:** `ValveFileError` for invalid JSON; `ValueError` naming the file
    for unknown or invalid contents.
    """
    if path is None:
        return thesis()
    return valve_from_dict(read_json(path), source=str(path))


def save_valve(valve: Valve, path: str | os.PathLike, preset: str = "thesis", extra: dict | None = None) -> None:
    """Write `valve` as the contract's valve file, atomically.

    **Arguments:**

    - `valve`: the `Valve`.
    - `path`: the JSON file to write.
    - `preset`: the preset it is based on.
    - `extra`: further top-level keys (standard errors, fit statistics).
    """
    write_json_atomic(path, valve_to_dict(valve, preset, extra))
