"""Atomic writes: a temporary file in the target's folder, then `os.replace`,
so that a reader never sees half a file and an interrupted write leaves the
old file (or none). The one implementation of it: `io` (results, valve files,
logs) and the store of exported programs (`_exported`) write through it. It
imports nothing of valvejax, so that any module can use it.
"""

import os
import tempfile


def write_bytes_atomic(path, data: bytes) -> None:
    """Write `data` to `path` atomically (temp file in the same folder + rename)."""
    path = os.fspath(path)
    d = os.path.dirname(os.path.abspath(path))
    os.makedirs(d, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=d, prefix=".tmp-", suffix=os.path.splitext(path)[1])
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def write_text_atomic(path, text: str) -> None:
    """Write `text` to `path` atomically (UTF-8, newlines as written; `write_bytes_atomic`)."""
    write_bytes_atomic(path, text.encode("utf-8"))
