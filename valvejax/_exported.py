"""Programs exported ahead of time, so that a fresh process skips tracing.

A compiled program found in the persistent compilation cache saves XLA's
compilation, but not JAX's tracing of the Python function and its lowering
to StableHLO: the cache's key is computed from the lowered module, so every
new process (a command, a Dask worker) traces and lowers each program again
before it can look it up. For a batch of short logs that is most of a fresh
worker's first work unit (`benchmarks/results/bench_fleet.md`).

`exported_jit(fn)` is `eqx.filter_jit(fn)` with a store: the first process
that calls `fn` with a given structure exports it (`jax.export`: the traced
and lowered StableHLO, serialised) into the store folder; a later process
with the same code finds it there, deserialises it and calls it through
`jax.jit` (whose compilation the persistent cache then serves), without
tracing `fn`. The results are those of `eqx.filter_jit(fn)`, bit for bit
(`tests/test_exported.py`).

**Which program a call runs.** A stored program is looked up by a key made of
everything that decides what tracing `fn` would produce:

- the code: the SHA-256 of valvejax's Python sources and the versions of
  jax, jaxlib, equinox, diffrax, lineax, optimistix and NumPy (`code_version`);
- the function's module and qualified name;
- the arguments' structure: the pytree definition with every static value
  (an `eqx.Module`'s static fields, Python scalars, strings), the module and
  qualified name of every node's class, and each array's shape, dtype and
  weak type;
- the JAX options that change tracing (`jax_enable_x64` and the others of
  `_CONFIG`) and `$EQX_ON_ERROR`.

A call whose static values cannot be written down exactly is never looked up:
a function, a class, an object without a value repr (all of them show `<` in
their repr), an elided sequence (`...`) or an array (printed with a few
digits) among them sends the call to `eqx.filter_jit`, as does a call under a trace (its arrays are tracers),
with keyword arguments, with `jax_disable_jit`, `jax_debug_nans` or
`jax_debug_infs` on, or without a store. A program `jax.export` refuses
(one with a host callback, such as `eqx.error_if`'s) is marked in the store
and always runs through `eqx.filter_jit`.

**Trust boundary:** a stored program is unpickled and run; like the
persistent compilation cache beside it (`_jit_cache`), anyone who can write
into the folder can run code in every process that uses it.
"""

import hashlib
import importlib.metadata
import os
import pickle
import re
from collections.abc import Callable
from typing import Any

import equinox as eqx
import jax

from ._data.atomic import write_bytes_atomic

_STORE = {"dir": None}
_VERSION = {"value": None}

_CONFIG = ("jax_enable_x64", "jax_default_matmul_precision", "jax_numpy_dtype_promotion", "jax_numpy_rank_promotion",
           "jax_default_prng_impl", "jax_enable_checks", "jax_softmax_custom_jvp")
"""The JAX options in every key (each changes what tracing produces)."""

_BYPASS = ("jax_disable_jit", "jax_debug_nans", "jax_debug_infs")
"""The JAX options under which every call goes to `eqx.filter_jit` (they change how a program runs)."""

_PACKAGES = ("jax", "jaxlib", "equinox", "diffrax", "lineax", "optimistix", "numpy")

_SUFFIX = ".jaxexport"
_REFUSED = ".refused"
_NOT_EXACT = re.compile(r"<|\.\.\.|array\(|Array\(")
"""What marks a static value whose repr is not exact: a function, class or object without a value repr (`<`), an
elided sequence, or an array (NumPy and JAX print them with a few digits)."""


def use_store(folder: str | None) -> str | None:
    """Keep exported programs in `folder` (made if missing; None: no store, every call goes to
    `eqx.filter_jit`). **Returns:** the folder, or None where it cannot be made."""
    if folder is not None:
        try:
            os.makedirs(folder, exist_ok=True)
        except OSError:
            folder = None
    _STORE["dir"] = folder
    return folder


def store_dir() -> str | None:
    """The store's folder (None: none)."""
    return _STORE["dir"]


def code_version() -> str:
    """The SHA-256 of valvejax's Python sources (paths and contents) and of the versions of the packages that
    trace or lower its programs (`_PACKAGES`); computed once per process."""
    if _VERSION["value"] is None:
        h = hashlib.sha256()
        root = os.path.dirname(os.path.abspath(__file__))
        for folder, dirs, files in os.walk(root):
            dirs[:] = sorted(d for d in dirs if d != "__pycache__")
            for name in sorted(f for f in files if f.endswith(".py")):
                path = os.path.join(folder, name)
                h.update(os.path.relpath(path, root).encode())
                with open(path, "rb") as fh:
                    h.update(hashlib.sha256(fh.read()).digest())
        for pkg in _PACKAGES:
            try:
                h.update(f"{pkg}={importlib.metadata.version(pkg)};".encode())
            except importlib.metadata.PackageNotFoundError:
                h.update(f"{pkg}=none;".encode())
        _VERSION["value"] = h.hexdigest()
    return _VERSION["value"]


def _node_types(treedef, acc: set) -> set:
    data = treedef.node_data()
    if data is not None:
        acc.add(f"{data[0].__module__}.{data[0].__qualname__}")
    for child in treedef.children():
        _node_types(child, acc)
    return acc


class _Leaf:
    """Marks where an array goes in a stored program's output skeleton."""


class _Programs:
    """An `ExportedJit`'s programs in memory: key -> (jitted exported call, output leaves, output treedef), or None
    (filter_jit runs it). Hashed and compared by identity, so that the static field stays hashable."""

    def __init__(self):
        self.by_key = {}

    def clear(self):
        self.by_key.clear()


def _aval(x):
    return jax.ShapeDtypeStruct(x.shape, x.dtype, weak_type=bool(getattr(x, "weak_type", False)))


class ExportedJit(eqx.Module):
    """`eqx.filter_jit(fn)` whose programs are kept in the store (`use_store`) as `jax.export` programs, so that
    another process with the same code and arguments of the same structure runs them without tracing `fn`.
    Called like `fn`, with positional arguments (keyword arguments go to `eqx.filter_jit`). See the module's
    docstring for the key and the cases that bypass the store."""

    fn: Callable = eqx.field(static=True)
    name: str = eqx.field(static=True)
    jitted: Any = eqx.field(static=True)
    programs: _Programs = eqx.field(static=True)

    def __call__(self, *args, **kwargs):
        folder = _STORE["dir"]
        if folder is None or kwargs or any(getattr(jax.config, o) for o in _BYPASS):
            return self.jitted(*args, **kwargs)
        dyn, static = eqx.partition(args, eqx.is_array)
        leaves, treedef = jax.tree_util.tree_flatten(dyn)
        if any(isinstance(x, jax.core.Tracer) for x in leaves):
            return self.jitted(*args)
        statics, static_def = jax.tree_util.tree_flatten(static)
        avals = [_aval(x) for x in leaves]
        text = (f"{treedef}|{static_def}|{statics!r}|{sorted(_node_types(treedef, set()))}|"
                f"{sorted({f'{type(s).__module__}.{type(s).__qualname__}' for s in statics})}|"
                f"{[(a.shape, str(a.dtype), a.weak_type) for a in avals]}")
        if _NOT_EXACT.search(text):
            return self.jitted(*args)
        config = [(o, str(getattr(jax.config, o, None))) for o in _CONFIG]
        key = hashlib.sha256(f"{code_version()}|{self.name}|{text}|{config}|{os.environ.get('EQX_ON_ERROR')}"
                             .encode()).hexdigest()[:40]
        if key not in self.programs.by_key:
            self.programs.by_key[key] = self._program(folder, key, treedef, static, avals)
        program = self.programs.by_key[key]
        if program is None:
            return self.jitted(*args)
        call, out_leaves, out_def = program
        arrays = iter(call(*leaves))
        return jax.tree_util.tree_unflatten(out_def, [next(arrays) if isinstance(x, _Leaf) else x for x in out_leaves])

    def _program(self, folder, key, treedef, static, avals):
        """The stored program of `key` (exported and stored first if missing), or None where `jax.export` refused
        it."""
        path = os.path.join(folder, key + _SUFFIX)
        if os.path.exists(os.path.join(folder, key + _REFUSED)):
            return None
        stored = None
        if os.path.exists(path):
            try:
                with open(path, "rb") as fh:
                    blob, skeleton = pickle.load(fh)
                stored = (jax.export.deserialize(blob), skeleton)
            except Exception:  # noqa: BLE001  (a damaged or foreign entry is exported again and replaced)
                stored = None
        if stored is None:
            box = {}

            def flat(*xs):
                out = self.fn(*eqx.combine(jax.tree_util.tree_unflatten(treedef, xs), static))
                out_dyn, out_static = eqx.partition(out, eqx.is_array)
                out_arrays, out_treedef = jax.tree_util.tree_flatten(out_dyn)
                box["skeleton"] = eqx.combine(
                    jax.tree_util.tree_unflatten(out_treedef, [_Leaf() for _ in out_arrays]), out_static)
                return out_arrays

            try:
                exported = jax.export.export(jax.jit(flat))(*avals)
            except Exception:  # noqa: BLE001  (e.g. a host callback: jax.export refuses it; filter_jit runs it)
                try:
                    write_bytes_atomic(os.path.join(folder, key + _REFUSED), b"")
                except OSError:
                    pass
                return None
            try:
                blob = pickle.dumps((exported.serialize(), box["skeleton"]), protocol=pickle.HIGHEST_PROTOCOL)
                write_bytes_atomic(path, blob)
            except Exception:  # noqa: BLE001  (not stored: this process still runs the exported program)
                pass
            stored = (exported, box["skeleton"])
        exported, skeleton = stored
        out_leaves, out_def = jax.tree_util.tree_flatten(skeleton, is_leaf=lambda x: isinstance(x, _Leaf))
        return jax.jit(exported.call), out_leaves, out_def


def exported_jit(fn: Callable) -> ExportedJit:
    """`eqx.filter_jit(fn)` with its programs kept in the store of exported programs (`ExportedJit`), for a
    module-level function `fn` (its module and qualified name are part of every key)."""
    name = f"{fn.__module__}.{fn.__qualname__}"
    if "<" in name:
        raise ValueError(f"exported_jit: {name} is not a module-level function (its name is not unique)")
    return ExportedJit(fn=fn, name=name, jitted=eqx.filter_jit(fn), programs=_Programs())
