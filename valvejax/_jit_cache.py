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

The persistent compilation cache (`enable_persistent_cache`) keeps compiled
programs on disk between processes: the command line and every Dask worker use
it. Its folder is keyed by the CPU (`cpu_key`), so that the workers of a mixed
cluster sharing one folder never load a program compiled for another CPU.
Trust boundary: a cached program is machine code that JAX loads and runs
without checking where it came from, so anyone who can write into the cache
folder can run code in every process that uses it. Keep it in a folder only
the users of the cluster can write (the default, ~/.cache/valvejax/jax, is
private to the user).
"""

import gc
import hashlib
import os
import platform

import jax
import jax.numpy as jnp

from ._exported import use_store


def _as_array(x):
    if isinstance(x, bool) or not isinstance(x, (int, float)):
        return x
    return jnp.asarray(x, dtype=jnp.float64 if isinstance(x, float) else jnp.int64)


def dynamic(tree):
    """`tree` with its numeric Python-scalar leaves (ints and floats, NumPy
    scalars included, not bools) as float64 / int64 arrays. `eqx.filter_jit`
    treats a Python scalar as static, so a valve's fixed parameters or a
    log's span would be compiled in as constants and every new value would
    compile the program again (in memory and in the persistent cache); as
    arrays of one dtype (never weakly typed, so that a Python float and a
    NumPy one give the same program), one compilation serves every value of
    one structure."""
    return jax.tree.map(_as_array, tree)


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


CACHE_ENV = "VALVEJAX_CACHE_DIR"
"""The environment variable naming the persistent compilation cache's root ("off" or empty: none)."""


def cache_root(environ=os.environ) -> str | None:
    """The root of JAX's persistent compilation cache: $VALVEJAX_CACHE_DIR,
    "off" (or empty) for none, default ~/.cache/valvejax/jax."""
    d = environ.get(CACHE_ENV, os.path.join(os.path.expanduser("~"), ".cache", "valvejax", "jax"))
    return None if d.strip().lower() in ("", "off", "none", "0") else d


def cpu_key() -> str:
    """This machine's CPU as a folder name: the architecture and 12 hex digits
    of the SHA-256 of the CPU model and its feature flags (/proc/cpuinfo;
    `platform.processor()` elsewhere). Programs compiled for one key may use
    instructions another CPU lacks."""
    found = {}
    try:
        with open("/proc/cpuinfo", encoding="utf-8", errors="replace") as fh:
            for line in fh:
                key, _, value = line.partition(":")
                key = {"Processor": "model name", "cpu model": "model name", "Features": "flags"}.get(key.strip(),
                                                                                                  key.strip())
                if key in ("model name", "flags") and key not in found:
                    found[key] = " ".join(sorted(value.split())) if key == "flags" else value.strip()
                if len(found) == 2:
                    break
    except OSError:
        pass
    model, flags = found.get("model name", platform.processor()), found.get("flags", "")
    tag = hashlib.sha256(f"{model}|{flags}".encode()).hexdigest()[:12]
    return f"{platform.machine() or 'cpu'}-{tag}"


def cache_dir(root: str | None) -> str | None:
    """The cache folder of this CPU under `root` (None: no cache)."""
    return None if root is None else os.path.join(root, cpu_key())


EXPORTED_SUBDIR = "exported"
"""The folder of the store of exported programs (`_exported`) inside a CPU's cache folder."""

EXPORTED_ENV = "VALVEJAX_EXPORTED"
"""The environment variable that turns the store of exported programs off ("off", "0", "no"); default on
wherever `enable_persistent_cache` is asked for it (the command line and its Dask workers)."""


def exported_on(environ=os.environ) -> bool:
    """Whether $VALVEJAX_EXPORTED leaves the store of exported programs on (default)."""
    return environ.get(EXPORTED_ENV, "on").strip().lower() not in ("off", "0", "no", "false")


def enable_persistent_cache(root: str | None, min_compile_time_s: float = 0.0, exported: bool = False) -> str | None:
    """Point JAX's persistent compilation cache at this CPU's folder under
    `root` (`cache_dir`), caching every program whose compilation takes at
    least `min_compile_time_s` (0: all, the small ones too). With `exported`,
    the fit's programs are also kept as `jax.export` programs in its
    `EXPORTED_SUBDIR` (`_exported.use_store`: a fresh process then skips their
    tracing and lowering), unless $VALVEJAX_EXPORTED is off; without, no store. Call it before the first
    compilation. **Returns:** the folder, or None (no root, or the folder
    cannot be made: the process runs without the cache)."""
    d = cache_dir(root)
    use_store(os.path.join(d, EXPORTED_SUBDIR) if exported and exported_on() and d is not None else None)
    if d is None:
        return None
    try:
        os.makedirs(d, exist_ok=True)
    except OSError:
        use_store(None)
        return None
    jax.config.update("jax_compilation_cache_dir", d)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", float(min_compile_time_s))
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    return d
