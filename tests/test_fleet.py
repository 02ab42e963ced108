"""`valvejax identify --workers N` on a real Dask LocalCluster of 2 workers:
the same results as the serial run (bit for bit), a bad log isolated, a worker
killed mid-batch and a killed run both losing nothing.

The logs come from the independent reference simulator (tests/reference.py).
Every command runs in its own process (as a user runs it) and all share one
persistent compilation cache, so the workers load what the serial run compiled."""

import csv
import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

import reference as R

pytest.importorskip("distributed")

FIT = ["--fit", "Fc,Fs", "--multistart", "0", "--max-iter", "8", "--chunk", "1"]  # one log per work unit
DURATIONS = (3.25, 3.35, 3.45, 3.5)  # four lengths (651-701 samples) of one padded length (704): four work units
# for two workers, all of them running the same compiled programs


@pytest.fixture(scope="module")
def fleet(tmp_path_factory):
    d = tmp_path_factory.mktemp("fleet")
    logs = []
    for k, dur in enumerate(DURATIONS):
        rng = np.random.default_rng([15, k])
        fr = {"Fc": float(rng.uniform(0.08, 0.16)), "Fs": float(rng.uniform(0.2, 0.3))}
        c = R.LogCase(seed=k, params=R.full_params(fr), knots=R.triangle_knots(dur), protocol="triangle",
                      fs=200.0, noise_pct=0.5)
        logs.append(R.write_csv(str(d / f"log{k}.csv"), R.make_log(c)))
    bad = d / "bad.csv"
    bad.write_text("t,u,q\n0,0,0\n0.01,nan,0\n" + "\n".join(f"{k / 100},1,0" for k in range(2, 50)))
    logs.insert(2, str(bad))
    env = {**os.environ, "VALVEJAX_CACHE_DIR": str(d / "cache"), "PYTHONPATH": "",
           "VALVEJAX_EXPORTED": "on"}  # the command line's default: the serial run exports, the workers load
    env.pop("XLA_FLAGS", None)
    serial = d / "serial"
    p = _identify(logs, serial, env)
    assert p.returncode == 1, p.stderr[-2000:]  # the bad log
    assert p.stderr.count("fitting 1 log(s) of 704 samples (padded)") == 4, p.stderr[-2000:]
    return {"dir": d, "logs": logs, "env": env, "serial": serial}


def _cmd(logs, out, *extra):
    return [sys.executable, "-m", "valvejax", "identify", *logs, *FIT, "--out", str(out), *extra]


def _identify(logs, out, env, *extra):
    return subprocess.run(_cmd(logs, out, *extra), env=env, capture_output=True, text=True, timeout=600)


def _summary(out):
    with open(os.path.join(out, "summary.csv"), newline="") as fh:
        return list(csv.DictReader(fh))


def _valve_files(out):
    res = {}
    for name in sorted(os.listdir(out)):
        if name.endswith(".valve.json"):
            with open(os.path.join(out, name)) as fh:
                d = json.load(fh)
            d["identification"].pop("time_s", None)  # wall time: the only field that may differ
            res[name] = d
    return res


def _descendants(pid):
    """PIDs of every process below `pid` (Linux /proc)."""
    kids = {}
    for e in os.listdir("/proc"):
        if e.isdigit():
            try:
                with open(f"/proc/{e}/stat") as fh:
                    ppid = int(fh.read().rsplit(")", 1)[1].split()[1])
            except (OSError, ValueError, IndexError):
                continue
            kids.setdefault(ppid, []).append(int(e))
    out, todo = [], [pid]
    while todo:
        for c in kids.get(todo.pop(), []):
            out.append(c)
            todo.append(c)
    return out


def _wait_for_result(out, proc, timeout=300):
    t0 = time.time()
    while time.time() - t0 < timeout:
        if os.path.isdir(out) and any(n.endswith(".valve.json") for n in os.listdir(out)):
            return True
        if proc.poll() is not None:
            return False
        time.sleep(0.05)
    return False


def test_cluster_equals_serial_isolates_a_bad_log_and_killed_workers_lose_nothing(fleet):
    """One cluster run (one run serves both checks, to keep the suite short): both workers are killed
    after the first result; their units are submitted again, and the run still ends with the serial
    run's rows, order and values, the bad log isolated."""
    out = fleet["dir"] / "killed"
    proc = subprocess.Popen(_cmd(fleet["logs"], out, "--workers", "2"), env=fleet["env"], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    try:
        assert _wait_for_result(out, proc)
        workers = [p for p in _descendants(proc.pid) if "spawn" in open(f"/proc/{p}/cmdline").read()]
        assert workers
        for w in workers:  # the work units they are running die with them
            os.kill(w, signal.SIGKILL)
        _, err = proc.communicate(timeout=600)
    finally:
        proc.kill()
    assert proc.returncode == 1, err[-2000:]  # the bad log
    assert "cluster: local, 2 worker(s)" in err and "dashboard" in err
    assert "submitted again" in err
    rows, ref = _summary(out), _summary(fleet["serial"])
    assert sorted(r["log"] for r in rows) == sorted(fleet["logs"])  # each log once: none lost, none twice
    assert rows == ref  # same rows, same order, same values
    assert [r["status"] for r in rows].count("failed") == 1 and rows[2]["log"].endswith("bad.csv")
    assert "row" in rows[2]["status_reason"]
    files = _valve_files(out)
    assert len(files) == 4 and files == _valve_files(fleet["serial"])


def test_killed_run_resumes(fleet):
    out = fleet["dir"] / "resumed"
    proc = subprocess.Popen(_cmd(fleet["logs"], out, "--workers", "2"), env=fleet["env"], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        assert _wait_for_result(out, proc)
        os.killpg(proc.pid, signal.SIGKILL)  # the command and its cluster, at once
        proc.communicate(timeout=60)
    finally:
        proc.kill()
    done = set(_valve_files(out))
    assert 1 <= len(done) <= 4
    p = _identify(fleet["logs"], out, fleet["env"], "--workers", "2")
    assert p.returncode == 1, p.stderr[-2000:]
    n_before = sum(1 for n in done if n in _valve_files(out))
    assert f"({n_before} already done" in p.stdout
    assert _summary(out) == _summary(fleet["serial"])
    assert _valve_files(out) == _valve_files(fleet["serial"])


@pytest.mark.slow  # passed 2026-12-15 (in the full slow + default run of this file); slow to keep the suite in 12 min
def test_existing_cluster_by_address_equals_serial(fleet):
    """`--scheduler ADDRESS`: a scheduler and two workers started as a cluster's operator starts them
    (`dask scheduler`, `dask worker`, without valvejax's environment: the workers set it up themselves)."""
    d = fleet["dir"] / "existing"
    d.mkdir()
    sf = str(d / "scheduler.json")
    env = {k: v for k, v in fleet["env"].items() if k != "VALVEJAX_CACHE_DIR"}
    dask_cli = [sys.executable, "-m", "distributed.cli.dask_scheduler"]
    procs = [subprocess.Popen([*dask_cli, "--scheduler-file", sf, "--port", "0", "--dashboard-address", ":0"],
                              env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)]
    try:
        t0 = time.time()
        while not os.path.exists(sf) and time.time() - t0 < 60:
            time.sleep(0.1)
        procs.append(subprocess.Popen([sys.executable, "-m", "distributed.cli.dask_worker", "--scheduler-file", sf,
                                       "--nthreads", "1", "--nworkers", "2"], env=env, stdout=subprocess.DEVNULL,
                                      stderr=subprocess.DEVNULL))
        with open(sf) as fh:
            address = json.load(fh)["address"]
        out = d / "out"
        p = _identify(fleet["logs"], out, fleet["env"], "--scheduler", address)
        assert p.returncode == 1, p.stderr[-2000:]
        assert f"cluster: {address}" in p.stderr
        assert _summary(out) == _summary(fleet["serial"])
        assert _valve_files(out) == _valve_files(fleet["serial"])
    finally:
        for pr in procs[::-1]:
            pr.terminate()
        for pr in procs:
            try:
                pr.wait(timeout=30)
            except subprocess.TimeoutExpired:
                pr.kill()


@pytest.mark.slow
def test_diagnose_on_a_cluster_equals_serial(fleet):
    """`diagnose --workers 2`: the confirmation refits run as tasks; diagnosis.json equals the serial one's
    (bit for bit, wall times aside)."""
    lg = os.path.join(os.path.dirname(R.__file__), "..", "valvejax", "data", "hidden_flow_force.csv")
    valve = fleet["dir"] / "thesis.valve.json"
    valve.write_text('{"preset": "thesis"}')
    outs = {}
    for tag, extra in (("serial", []), ("cluster", ["--workers", "2"])):
        out = fleet["dir"] / f"diagnose_{tag}"
        p = subprocess.run([sys.executable, "-m", "valvejax", "diagnose", lg, "--valve", str(valve), "--fit", "Fc,Fs",
                            "--candidates", "flow_force,coil_drift,overlap", "--confirm", "1", "--max-iter", "8",
                            "--out", str(out), *extra], env=fleet["env"], capture_output=True, text=True, timeout=900)
        assert p.returncode == 0, p.stderr[-2000:]
        with open(out / "diagnosis.json") as fh:
            outs[tag] = _without_times(json.load(fh))
    assert outs["cluster"] == outs["serial"]
    assert outs["serial"]["verdict"] == "flow_force"


def _without_times(d):
    if isinstance(d, dict):
        return {k: _without_times(v) for k, v in d.items() if k not in ("time_s", "seconds")}
    if isinstance(d, list):
        return [_without_times(v) for v in d]
    return d


def _square_or_die(x):
    if x < 0:
        os._exit(3)  # the worker process dies, as one killed by the OOM killer does
    return x * x


def test_a_unit_whose_worker_dies_twice_is_reported_and_the_others_finish(monkeypatch):
    import argparse

    import cloudpickle

    from valvejax._cli import fleet as F

    cloudpickle.register_pickle_by_value(sys.modules[__name__])  # the workers cannot import this test file
    monkeypatch.setenv("XLA_FLAGS", "")  # Cluster sets it for its workers; restored after the test
    seen = []
    with F.Cluster(argparse.Namespace(workers=2, scheduler=None), quiet=True) as cl:
        out = cl.map(_square_or_die, [(2,), (-1,), (3,)], on_done=lambda k, v: seen.append(k))
    assert out[0] == 4 and out[2] == 9
    assert isinstance(out[1], F.WorkerDied) and "died 2 times" in str(out[1])
    assert sorted(seen) == [0, 1, 2]


def test_no_dask_without_cluster_options_and_no_computation_at_import():
    code = ("import sys, valvejax, valvejax._cli.main, valvejax._cli.identify, valvejax._cli.diagnose\n"
            "from jax._src import xla_bridge\n"
            "print(int('distributed' in sys.modules or 'dask' in sys.modules), int(xla_bridge.backends_are_initialized()))")
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert p.stdout.split() == ["0", "0"], p.stderr[-2000:]


def test_cluster_options_are_checked():
    from valvejax._cli.main import main

    assert main(["identify", "x.csv", "--workers", "0"]) == 2
    assert main(["identify", "x.csv", "--workers", "2", "--scheduler", "tcp://h:1"]) == 2
    assert main(["identify", "x.csv", "--joint", "--workers", "2"]) == 2


def test_a_local_cluster_left_without_workers_is_started_again_and_then_given_up(monkeypatch, capsys):
    """`Cluster.map` on a local cluster left without workers (a stressed run hung so: the nannies restarted
    the killed workers, lost the new ones, and nothing came back): with none it starts them again and the
    batch finishes (a real LocalCluster scaled to 0, so that nothing else brings them back). The watch alone: every nanny closed restarts at once; a cluster that stays without workers ends
    the map with the units left failed (`WorkerDied`) instead of hanging it; an existing cluster waits."""
    import argparse

    import cloudpickle

    from valvejax._cli import fleet as F

    cloudpickle.register_pickle_by_value(sys.modules[__name__])
    monkeypatch.setenv("XLA_FLAGS", "")
    monkeypatch.setattr(F, "NO_WORKER_S", 2.0)
    with F.Cluster(argparse.Namespace(workers=2, scheduler=None)) as cl:
        cl.client.wait_for_workers(2, timeout=120)
        cl.cluster.scale(0)  # (a fresh map has not seen a worker: it waits STARTUP_FACTOR x NO_WORKER_S)
        t0 = time.time()
        while cl.client.scheduler_info()["workers"] and time.time() - t0 < 60:
            time.sleep(0.1)
        assert not cl.client.scheduler_info()["workers"]
        assert cl.map(_square_or_die, [(2,), (3,)]) == [4, 9]
    err = capsys.readouterr().err  # (the scaled-down nannies may still be closing: then it restarts at once)
    assert "no worker connected (for 6 s)" in err or "no worker connected (every nanny clos" in err
    assert "starting the cluster's workers again" in err

    class Stuck:  # a local cluster that never gets a worker back
        workers = 2
        cluster = type("C", (), {"scale": lambda self, n: None, "workers": {}})()
        client = type("Cl", (), {"scheduler_info": lambda self: {"workers": {}}})()
        said = []

        def _say(self, text):
            self.said.append(text)

    watch = F._NoWorkerWatch(Stuck(), wait_s=0.05, check_s=0.0)
    t0 = time.time()
    while not watch.gave_up():
        assert time.time() - t0 < 5
        time.sleep(0.01)
    assert watch.restarted and time.time() - t0 >= 0.1  # waited, restarted, waited again
    closed = type("Closed", (Stuck,), {"said": []})()
    nanny = type("N", (), {"status": "Status.closed"})()
    closed.cluster = type("C", (), {"scale": lambda self, n: None, "workers": {0: nanny}})()
    watch = F._NoWorkerWatch(closed, wait_s=600.0, check_s=0.0)
    assert not watch.gave_up() and watch.restarted and "every nanny closed" in closed.said[0]  # at once
    watch = F._NoWorkerWatch(type("Ext", (Stuck,), {"cluster": None})(), wait_s=0.0, check_s=0.0)
    assert not any(watch.gave_up() for _ in range(3))  # an existing cluster's workers are its owner's to bring
