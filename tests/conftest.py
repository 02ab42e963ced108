import os
import shutil
import tempfile

os.environ.setdefault("MPLBACKEND", "Agg")

# One persistent JAX compilation cache for the whole run, in a temporary folder removed at the end: the
# test processes (both xdist workers), the CLI subprocesses, notebook kernels and Dask workers load what
# another one compiled instead of compiling it again. The first process of a run (the xdist controller, or
# a plain pytest) makes the folder; the processes it starts inherit the variables.
_CACHE_ENV = "VALVEJAX_TEST_JAX_CACHE"
_OWNER = _CACHE_ENV not in os.environ
if _OWNER:
    os.environ[_CACHE_ENV] = tempfile.mkdtemp(prefix="valvejax-test-jax-cache-")
_ROOT = os.environ[_CACHE_ENV]
os.environ.setdefault("VALVEJAX_CACHE_DIR", _ROOT)  # the CLI's cache (in its CPU-keyed subfolder)
# The CLI's exported programs off here: the command-line tests then run the very programs the library tests
# compiled into the shared cache (an exported program's call is another program, compiled again). The store is
# tested in test_exported.py, and the fleet tests (their own cache) turn it on: serial exports, workers load.
os.environ.setdefault("VALVEJAX_EXPORTED", "off")

from valvejax._cli.fleet import use_one_thread_xla  # noqa: E402  (computes nothing: XLA starts later)
from valvejax._jit_cache import cache_dir, enable_persistent_cache  # noqa: E402

# The command line's XLA options (`ONE_THREAD_XLA`) here too, before XLA starts: the compiled programs of
# the test processes and of the command-line processes they start are then the same (the persistent cache's
# key holds the options), and two workers on two cores do not contend for threads.
use_one_thread_xla()

import jax  # noqa: E402

os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", cache_dir(_ROOT))  # kernels and other plain processes
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES", "0")
jax.config.update("jax_enable_x64", True)
enable_persistent_cache(_ROOT)


# The order in which the two xdist workers receive the test files (`--no-loadscope-reorder`, pyproject.toml):
# longest first (greedy, so that both workers finish together; their file times measured in a run of the
# suite on 2 cores, 2026-12-21), then the other files in collection order. Only the order changes.
LONGEST_FIRST = ("test_notebooks.py", "test_fleet.py", "test_cli_diagnose.py", "test_identify_reference.py",
                 "test_optimise.py", "test_hostile_input.py", "test_identify.py", "test_batch.py", "test_closed_loop.py",
                 "test_diagnose.py", "test_demo.py", "test_tsit5_loop.py", "test_reference_oracle.py",
                 "test_gradients.py", "test_reference.py", "test_signals.py")


def pytest_collection_modifyitems(config, items):
    rank = {name: k for k, name in enumerate(LONGEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))  # (stable: each file's tests keep their order)


def pytest_unconfigure(config):
    if _OWNER:
        shutil.rmtree(_ROOT, ignore_errors=True)
