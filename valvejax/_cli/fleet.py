"""Work units of the command line on a Dask cluster: `--workers N` starts a
`LocalCluster` of N single-threaded worker processes on this machine,
`--scheduler ADDRESS` uses a cluster that is already running (for example one
started by dask-jobqueue on an HPC machine). Without either option nothing
imports Dask: `distributed` is an optional dependency (`pip install
valvejax[dask]`), imported only when a cluster is asked for.

Why Dask rather than a hand-made pool: its workers are spawned, not forked
(JAX is multithreaded, and a fork after it started can deadlock); its nanny
sets the environment before a worker starts (`pre-spawn-environ`); it has
memory limits, a dashboard, restarts of dead workers, and the same code runs
on a laptop or a cluster.

What a worker gets (`WORKER_ENV`, `worker_setup`):

- XLA, OpenMP and BLAS limited to one thread (set before the worker process
  starts, for a local cluster), and each local worker pinned to its own CPU;
  workers of an existing cluster are pinned by whoever started them (their
  environment is theirs: start them with `WORKER_ENV`).
- The persistent compilation cache of the command line, shared, every program
  cached (the small ones too), in a folder keyed by the CPU model, so that a
  mixed cluster never loads a program compiled for another CPU. Trust
  boundary: anyone who can write into the cache folder can run code in every
  worker (see `_jit_cache`). On an existing cluster the folder must be one the
  workers see (a shared file system) or each worker keeps its own.

Work units are plain data (paths, arrays, settings), never jitted functions.
A task whose worker dies is submitted once more; if that worker dies too, the
task's items are reported as failed (`WorkerDied`). A local cluster left with
no worker at all (nannies that did not bring their killed workers back) gets
its workers started again, and its units left fail if none comes back
(`NO_WORKER_S`): a command never waits forever on a cluster of its own. What a
task writes, it writes atomically itself, so nothing already written is lost.
"""

import importlib.util
import logging
import os
import sys
import time

from .._jit_cache import cache_root, enable_persistent_cache
from .._results import UsageError, ValvejaxError
from .common import check_number

ONE_THREAD_XLA = "--xla_cpu_multi_thread_eigen=false"
"""XLA's CPU options of every command-line process, serial or worker: single-threaded Eigen. A multithreaded
contraction sums in another order, so a worker's results would differ from the serial run's in the last bits;
with the same options they are equal bit for bit (tests/test_fleet.py)."""

WORKER_ENV = {
    "OMP_NUM_THREADS": "1",
    "OPENBLAS_NUM_THREADS": "1",
    "MKL_NUM_THREADS": "1",
    "TF_CPP_MIN_LOG_LEVEL": "1",
}
"""The environment a local worker process starts with (Dask's `distributed.nanny.pre-spawn-environ`), besides
$XLA_FLAGS with `ONE_THREAD_XLA` (inherited from the command's process): one thread for the linear-algebra
libraries, so that N workers use N cores."""

RETRIES = 1
"""How many times a task is submitted again after its worker died."""

NO_WORKER_S = 120.0
"""How long `Cluster.map` waits, with work left, while no worker is connected: then a local cluster's workers
are started again (once), and after as long again the units left are reported as failed (`WorkerDied`), so
that a cluster whose nannies did not bring their workers back ends the command instead of hanging it."""

STARTUP_FACTOR = 3.0
"""Before any worker has connected (they may still be starting), `Cluster.map` waits this many times
`NO_WORKER_S` before it starts them again."""

POLL_S = 0.2
"""`Cluster.map`'s polling interval (s) while no result is ready."""

CLOSE_TIMEOUT_S = 60.0
"""The longest wait (s) for the client and the local cluster to close at the end of a command."""

_SETUP = {"done": False}


DASK_LOG_ENV = "VALVEJAX_DASK_LOG_LEVEL"
"""The environment variable with the level of Dask's own log messages in a local cluster (a `logging` level
number, e.g. 20 for INFO; default: errors only)."""


def _dask_log_level() -> int:
    try:
        return int(os.environ.get(DASK_LOG_ENV, logging.ERROR))
    except ValueError:
        raise UsageError(f"${DASK_LOG_ENV}: a logging level number (e.g. 20 for INFO, 40 for ERROR)") from None


class WorkerDied(ValvejaxError):
    """A task's worker died (killed, out of memory, crashed) on every try."""


def use_one_thread_xla(environ=os.environ):
    """Add `ONE_THREAD_XLA` to $XLA_FLAGS (unless it names those options
    already). XLA reads it when its CPU backend starts, at the first
    computation (importing valvejax computes nothing: tests/test_fleet.py), so
    the command line calls this before anything else."""
    flags = environ.get("XLA_FLAGS", "")
    if "xla_cpu_multi_thread_eigen" not in flags:
        environ["XLA_FLAGS"] = (flags + " " + ONE_THREAD_XLA).strip()


def add_cluster_options(p):
    g = p.add_argument_group("cluster (Dask; pip install valvejax[dask])")
    g.add_argument("--workers", type=int, default=None, metavar="N",
                   help="run the work on a local Dask cluster of N single-threaded worker processes")
    g.add_argument("--scheduler", default=None, metavar="ADDRESS",
                   help="run the work on the Dask cluster at ADDRESS (e.g. tcp://host:8786)")


def wants_cluster(args) -> bool:
    """Whether the command was asked to run on a cluster (and checks the options: usage errors exit 2)."""
    workers, scheduler = getattr(args, "workers", None), getattr(args, "scheduler", None)
    if workers is not None and scheduler is not None:
        raise UsageError("--workers and --scheduler exclude each other (a local cluster, or an existing one)")
    if workers is not None:
        check_number(workers, "--workers", low=1, high=4096, integer=True)
    if scheduler is not None and not str(scheduler).strip():
        raise UsageError("--scheduler needs an address, e.g. tcp://host:8786")
    return workers is not None or scheduler is not None


def _pin_to_cpu(index: int):
    """Pin every thread of this process to the `index`-th CPU it may run on (Linux)."""
    if not hasattr(os, "sched_setaffinity"):
        return None
    cpus = sorted(os.sched_getaffinity(0))
    cpu = cpus[index % len(cpus)]
    try:
        tids = [int(t) for t in os.listdir("/proc/self/task")]
    except OSError:
        tids = [0]
    for tid in tids:
        try:
            os.sched_setaffinity(tid, {cpu})
        except OSError:
            pass
    return cpu


def worker_setup(env: dict):
    """Prepare this worker process once: pin it to a CPU (`env["pin"]`: a
    local cluster whose worker names are 0..N-1) and point JAX at the shared
    persistent compilation cache (`env["cache_root"]`; None: none)."""
    if _SETUP["done"]:
        return
    _SETUP["done"] = True
    use_one_thread_xla()  # a worker of an existing cluster: before its first computation, if it made none yet
    if env.get("pin"):
        from distributed import get_worker  # the optional dependency, present on every worker

        name = get_worker().name
        if isinstance(name, int):
            _pin_to_cpu(name)
    enable_persistent_cache(env.get("cache_root"), exported=True)


def run_on_worker(fn, env, item):
    """A task: `fn(*item)` on a prepared worker. An exception is returned, not
    raised (the caller decides which ones fail an item)."""
    worker_setup(env)
    try:
        return fn(*item)
    except Exception as exc:  # noqa: BLE001  (handed back to the client as a value)
        return exc


class Cluster:
    """A Dask client for one command: `with Cluster(args) as cl: cl.map(...)`.

    **Arguments:** the command's parsed options (`--workers`, `--scheduler`);
    `quiet`: no messages; `preload`: a module a local worker imports as it
    starts (the command's own, so that its first task does not wait for JAX
    to import). A local cluster's workers start in the background: the
    command reads its logs meanwhile."""

    def __init__(self, args, *, quiet: bool = False, preload: str | None = None):
        self.workers = getattr(args, "workers", None)
        self.scheduler = getattr(args, "scheduler", None)
        self.quiet = quiet
        self.preload = preload
        self.client = self.cluster = None
        self.env = {"pin": self.workers is not None, "cache_root": cache_root()}
        self._config = None

    def __enter__(self):
        import dask  # the optional dependency: only a command run with --workers or --scheduler imports it
        try:
            import distributed
        except ImportError:
            raise UsageError("--workers/--scheduler need Dask distributed: pip install 'valvejax[dask]'") from None
        self._distributed = distributed
        if self.scheduler is not None:
            try:
                self.client = distributed.Client(self.scheduler, timeout="30s")
            except (OSError, TimeoutError) as exc:
                raise UsageError(f"--scheduler {self.scheduler}: cannot connect ({exc})") from None
            self._say(f"cluster: {self.scheduler}, {len(self.client.scheduler_info()['workers'])} worker(s), "
                      f"dashboard {self._dashboard()}")
            return self
        log_level = _dask_log_level()
        use_one_thread_xla()
        environ = dict(dask.config.get("distributed.nanny.pre-spawn-environ", {}) or {})
        environ.update(WORKER_ENV, XLA_FLAGS=os.environ["XLA_FLAGS"])
        # kept for the cluster's life: its nannies read it when they start (in the background, and again
        # when one restarts a dead worker)
        self._config = dask.config.set({"distributed.nanny.pre-spawn-environ": environ,
                                        # a task whose worker dies fails at once; `map` submits it once more
                                        "distributed.scheduler.allowed-failures": 0,
                                        # one task per worker at a time, the rest wait on the scheduler: a
                                        # worker that dies takes only the unit it runs with it (by default,
                                        # 1.1 x 1 thread, a second unit queued on it died too and could be
                                        # reported failed, innocent, on its second try)
                                        "distributed.scheduler.worker-saturation": 1.0})
        self._config.__enter__()
        self.cluster = distributed.LocalCluster(n_workers=0, threads_per_worker=1, processes=True,
                                                dashboard_address=":0", silence_logs=log_level,
                                                preload=[self.preload] if self.preload else None)
        self.client = distributed.Client(self.cluster)
        self.cluster.scale(self.workers)  # returns at once; the workers start while the command reads its input
        self._say(f"cluster: local, {self.workers} worker(s) of 1 thread, dashboard {self._dashboard()}")
        return self

    def __exit__(self, *exc):
        for c in (self.client, self.cluster):
            if c is not None:
                try:
                    c.close(timeout=CLOSE_TIMEOUT_S)
                except Exception:  # noqa: BLE001  (closing a broken cluster must not hide the real error)
                    pass
        if self._config is not None:
            self._config.__exit__(None, None, None)
        return False

    def _dashboard(self):
        """The dashboard's address (Dask serves it only where bokeh is installed)."""
        if importlib.util.find_spec("bokeh") is None:
            return "not served (it needs bokeh: pip install 'valvejax[dask]')"
        return self.client.dashboard_link

    def _say(self, text):
        if not self.quiet:
            print(text, file=sys.stderr)

    def map(self, fn, items, on_done=None):
        """`fn(*item)` for every item on the cluster, each a task (its
        arguments are sent as data). `on_done(k, value)` is called in this
        process as soon as item k is done, in completion order; value is the
        result, the exception it raised, or a `WorkerDied` (its worker died
        on every try, or a local cluster left without workers got none back
        within `NO_WORKER_S` of starting them again: `_NoWorkerWatch`).
        **Returns:** the values in the order of `items`."""
        dist = self._distributed
        out = [None] * len(items)
        tries = [0] * len(items)

        def submit(k):
            return self.client.submit(run_on_worker, fn, self.env, items[k], pure=False)

        def done(k, value):
            out[k] = value
            if on_done is not None:
                on_done(k, value)

        running = {}  # future key -> (item, future)
        queue = dist.as_completed()
        for k in range(len(items)):
            f = submit(k)
            running[f.key] = (k, f)
            queue.add(f)
        watch = _NoWorkerWatch(self, check_s=min(5.0, NO_WORKER_S / 4))
        while not queue.is_empty():
            ready = queue.next_batch(block=False)
            if not ready:
                if watch.gave_up():
                    for k, f in list(running.values()):
                        f.cancel()
                        done(k, WorkerDied(f"no worker came back within {NO_WORKER_S:.0f} s after the cluster's "
                                           "workers were started again"))
                    break
                time.sleep(POLL_S)
                continue
            for f in ready:
                k = running.pop(f.key)[0]
                try:
                    value = f.result()
                except (dist.KilledWorker, dist.comm.CommClosedError, OSError) as exc:
                    if tries[k] < RETRIES:
                        tries[k] += 1
                        self._say(f"work unit {k + 1} of {len(items)}: its worker died ({type(exc).__name__}); "
                                  "submitted again")
                        g = submit(k)
                        running[g.key] = (k, g)
                        queue.add(g)
                        continue
                    value = WorkerDied(f"its worker died {tries[k] + 1} times ({type(exc).__name__})")
                done(k, value)
        return out


class _NoWorkerWatch:
    """`Cluster.map`'s guard against a local cluster left without workers
    (a nanny that closed instead of restarting its dead worker): when none
    is connected and every nanny is closed, or none has been for `wait_s`
    (default `NO_WORKER_S`; `STARTUP_FACTOR` times that while no worker has
    connected yet), its workers are started again (scaled to 0, then to N);
    after `wait_s` more with none, `gave_up` is True. The
    workers of an existing cluster (`--scheduler`) are its owner's to bring
    (a batch queue may take hours): there it never gives up. The scheduler
    is asked at most every `check_s` seconds."""

    def __init__(self, cl: Cluster, wait_s: float | None = None, check_s: float = 5.0):
        self.cl = cl
        self.wait_s = NO_WORKER_S if wait_s is None else float(wait_s)
        self.check_s = float(check_s)
        self.since = self.checked = None
        self.restarted = self.seen = False

    def gave_up(self) -> bool:
        now = time.monotonic()
        if self.cl.cluster is None or (self.checked is not None and now - self.checked < self.check_s):
            return False
        self.checked = now
        try:
            n = len(self.cl.client.scheduler_info()["workers"])
        except Exception:  # noqa: BLE001  (a scheduler that does not answer counts as no worker)
            n = 0
        if n:
            self.since, self.seen = None, True
            return False
        if self.since is None:
            self.since = now
        # workers that have not connected yet may still be starting (many on a loaded machine): thrice as long
        wait = self.wait_s if self.seen or self.restarted else STARTUP_FACTOR * self.wait_s
        nannies = [str(getattr(w, "status", "")).rsplit(".", 1)[-1] for w in self.cl.cluster.workers.values()]
        closed = bool(nannies) and all(st in ("closing", "closed", "closing_gracefully", "failed") for st in nannies)
        if now - self.since < wait and not (closed and not self.restarted):
            return False
        if self.restarted:
            return now - self.since >= wait
        why = f"every nanny {'/'.join(sorted(set(nannies)))}" if closed else f"for {wait:.0f} s"
        self.cl._say(f"no worker connected ({why}): starting the cluster's workers again")
        self.cl.cluster.scale(0)
        self.cl.cluster.scale(self.cl.workers)
        self.restarted, self.since = True, now
        return False
