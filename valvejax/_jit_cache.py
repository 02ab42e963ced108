"""Keeping a long run inside the operating system's limit on memory maps.

Every compiled XLA executable keeps its machine code in memory maps of its
own, and JAX keeps every executable it compiled. A diagnosis refits dozens of
model structures (each candidate effect, each stage), so one process that
diagnoses several logs (a study, a test worker, a batch) can reach Linux's
`vm.max_map_count` (65530 by default); the next compilation then fails inside
LLVM ("Cannot allocate memory", "Unable to allocate section memory") and the
process aborts or segfaults. `release_if_needed` drops JAX's compiled
executables (`jax.clear_caches`) when the process holds more than a share of
the limit; arrays stay valid, later calls compile again.
"""

import gc
import os

import jax

MAP_SHARE = 0.5
"""The share of `vm.max_map_count` above which `release_if_needed` clears the caches."""

_LIMIT = "/proc/sys/vm/max_map_count"


def map_count() -> int | None:
    """The number of memory maps this process holds (None where /proc is not available)."""
    try:
        with open(f"/proc/{os.getpid()}/maps", "rb") as fh:
            return fh.read().count(b"\n")
    except OSError:
        return None


def max_map_count() -> int | None:
    """The system's `vm.max_map_count` (None where it cannot be read)."""
    try:
        with open(_LIMIT, encoding="ascii") as fh:
            return int(fh.read().strip())
    except (OSError, ValueError):
        return None


def release_if_needed(share: float = MAP_SHARE) -> bool:
    """Clear JAX's compilation caches when this process holds more than
    `share` of `vm.max_map_count` memory maps. Call it between whole
    computations (a fit, a refit), never inside a traced function.

    **Returns:** whether the caches were cleared.
    """
    n, limit = map_count(), max_map_count()
    if n is None or limit is None or n < share * limit:
        return False
    jax.clear_caches()
    gc.collect()
    return True
