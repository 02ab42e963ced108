"""Hostile input (issue 16): every case of the sweep gives one clear line (or a reported fix), the right exit
status, no traceback, no valve file for what cannot be identified, and no lost result. The logs are derived
from the shipped ones."""

import csv
import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

import valvejax as vj
from valvejax._cli.identify import _Results
from valvejax._cli.main import main

from helpers import DATA

FAST = os.path.join(DATA, "ramp_valve_A_fast.csv")  # 11 s at 1 kHz
QUICK = ["--fit", "Fc,Fs", "--max-iter", "3", "--multistart", "0", "--quiet"]


def _write(path, t, u, i, q, meta=()):
    cols = [t, u, q] if i is None else [t, u, i, q]
    with open(path, "w") as fh:
        for m in meta:
            fh.write(m + "\n")
        fh.write("t,u,q\n" if i is None else "t,u,i,q\n")
        np.savetxt(fh, np.column_stack(cols), fmt="%.9g", delimiter=",")
    return str(path)


def _fast(step=2):
    """The shipped fast log, every `step`-th row (500 Hz for 2)."""
    lg = vj.read_log(FAST)
    return lg.t[::step], lg.u[::step], lg.i[::step], lg.y[::step]


def _one_line_error(capsys, rc, code, *words):
    """The command failed with exit `code` and one stderr line holding `words`, no traceback."""
    cap = capsys.readouterr()
    err = [ln for ln in cap.err.strip().splitlines() if ln.strip()]
    assert rc == code, cap.err
    assert "Traceback" not in cap.err and "Traceback" not in cap.out
    assert err and all(w in err[-1] for w in words), err
    return err


def test_constant_output_is_refused_and_no_valve_file_is_written(tmp_path, capsys):
    t, u, i, q = _fast()
    rng = np.random.default_rng(0)
    flat = _write(tmp_path / "flat.csv", t, u, i, 5.0 + 0.0 * q)
    noisy = _write(tmp_path / "stuck.csv", t, u, i, 5.0 + 0.03 * rng.standard_normal(q.shape))
    out = tmp_path / "out"
    t0 = time.perf_counter()
    rc = main(["identify", flat, noisy, "--out", str(out), *QUICK])
    assert time.perf_counter() - t0 < 60
    err = capsys.readouterr().err
    assert rc == 1 and err.count("the output does not move") == 2 and "Traceback" not in err
    assert not list(out.glob("*.valve.json"))
    rows = list(csv.DictReader(open(out / "summary.csv")))
    assert [r["status"] for r in rows] == ["failed", "failed"]
    rc = main(["compare", flat, "--valve", str(tmp_path / "none.json"), "--out", str(tmp_path / "c")])
    _one_line_error(capsys, rc, 1, "none.json")  # the missing valve file is named first
    vf = tmp_path / "v.json"
    vf.write_text(json.dumps({"preset": "thesis", "params": {}}))
    rc = main(["compare", flat, "--valve", str(vf), "--out", str(tmp_path / "c")])
    _one_line_error(capsys, rc, 1, "flat.csv", "does not move")


def test_the_api_refuses_a_constant_output_too():
    t, u, i, q = _fast()
    lg = vj.log_from_arrays(t, u, 5.0 + 0.0 * q, i=i)
    with pytest.raises(vj.LogError, match="does not move"):
        vj.fit(vj.thesis(), lg, ("Fc", "Fs"), max_iter=2, multistart=0)


@pytest.mark.parametrize("scale,unit", [(1e3, "ms"), (1e6, "us")])
def test_time_in_ms_or_us_is_an_error_before_any_simulation(tmp_path, capsys, scale, unit):
    t, u, i, q = _fast()
    p = _write(tmp_path / "ms.csv", t * scale, u, i, q)
    t0 = time.perf_counter()
    rc = main(["identify", p, "--out", str(tmp_path / "o"), *QUICK])
    assert time.perf_counter() - t0 < 30
    err = capsys.readouterr().err
    assert rc == 1 and f"is time in {unit}?" in err and "column 't'" in err


def test_gaps_are_bridged_and_reported_or_refused_with_their_rows(tmp_path, capsys):
    t, u, i, q = _fast()
    keep = np.ones(t.shape, bool)
    keep[2000:2010] = False  # a 22 ms gap: bridged by interpolation, and said so
    lg = vj.read_log(_write(tmp_path / "gap.csv", t[keep], u[keep], i[keep], q[keep]))
    assert any("gap" in n and "interpolation" in n for n in lg.notes), lg.notes
    keep[3000:3200] = False  # a 0.4 s gap: refused, naming the rows
    with pytest.raises(vj.LogError, match=r"column 't', row 2991 \(line 2992\): a gap of 0.402 s"):
        vj.read_log(_write(tmp_path / "long_gap.csv", t[keep], u[keep], i[keep], q[keep]))


def test_preprocessing_is_reported_in_the_output_and_comparison_json(tmp_path, capsys):
    t, u, i, q = _fast()
    keep = np.ones(t.shape, bool)
    keep[2000:2010] = False
    p = _write(tmp_path / "gap.csv", t[keep], u[keep], i[keep], q[keep])
    rc = main(["compare", p, "--valve", _valve(tmp_path, {}), "--out", str(tmp_path / "c")])
    cap = capsys.readouterr()
    assert rc == 0 and "gap(s)" in cap.err and "resampled" in cap.err
    c = json.load(open(tmp_path / "c" / "comparison.json"))
    assert any("gap" in n for n in c["preprocessing"][p])


def _valve(tmp_path, d, name="v.json"):
    f = tmp_path / name
    f.write_text(json.dumps(d))
    return str(f)


@pytest.mark.parametrize("content,words", [
    ({"preset": "thesis", "params": {"m": -0.4}}, ["'m'", "must be > 0"]),
    ([{"preset": "thesis"}], ["must be a JSON object", "list"]),
    ({"preset": "thesis", "parms": {"Fc": 0.1}}, ["unknown top-level key", "parms"]),
    ({"preset": "thesis", "params": {"sigma1": -1}}, ["'sigma1'", ">= 0"]),
    ({"preset": "thesis", "effects": {"flow_force": {"nope": 1}}}, ["flow_force"]),
])
def test_bad_valve_files_give_one_line_naming_the_file_and_key(tmp_path, capsys, content, words):
    vf = _valve(tmp_path, content)
    for cmd in (["simulate", "--protocol", "step:5", "--out", str(tmp_path / "s")],
                ["identify", FAST, "--out", str(tmp_path / "i"), *QUICK]):
        rc = main(cmd + ["--valve", vf])
        _one_line_error(capsys, rc, 1, "v.json", *words)


def test_fs_below_fc_warns_in_one_line_and_runs(tmp_path, capsys):
    vf = _valve(tmp_path, {"preset": "thesis", "params": {"Fc": 0.3, "Fs": 0.2}})
    rc = main(["simulate", "--valve", vf, "--protocol", "step:5", "--fs", "200", "--out", str(tmp_path / "s")])
    err = capsys.readouterr().err
    assert rc == 0 and "warning:" in err and "Fs = 0.2 N is below Fc = 0.3 N" in err and "Traceback" not in err


@pytest.mark.parametrize("cmd,words", [
    (["simulate", "--fs", "0"], ["--fs", "> 0"]),
    (["simulate", "--fs", "nan"], ["--fs"]),
    (["simulate", "--protocol", "step:1e9"], ["--protocol", "beyond the supply"]),
    (["simulate", "--protocol", "bogus"], ["--protocol"]),
    (["simulate", "--dither-amplitude", "5", "--dither-frequency", "1e6"], ["--dither-frequency", "steps"]),
    (["simulate", "--protocol", "step:5:1", "--dither-amplitude", "5", "--dither-frequency", "1e6"],
     ["--dither-frequency", "steps"]),
    (["simulate", "--dither-amplitude", "150"], ["--dither-amplitude", "<= 100"]),
    (["simulate", "--pwm-frequency", "1e7"], ["--pwm-frequency", "steps"]),
    (["optimise", "--frequency-range", "50,1e6"], ["--frequency-range", "1000 Hz"]),
    (["optimise", "--amplitude-range", "0,1000"], ["--amplitude-range", "0-100 %"]),
    (["optimise", "--amplitude-range", "0,x"], ["--amplitude-range", "LOW,HIGH"]),
    (["optimise", "--weight", "-1"], ["--weight"]),
    (["identify", FAST, "--max-iter", "0"], ["--max-iter"]),
    (["diagnose", FAST, "--valve", "v.json", "--alpha", "2"], ["--alpha"]),
])
def test_impossible_settings_are_usage_errors_within_seconds(tmp_path, capsys, cmd, words):
    cmd = [c if c != "v.json" else _valve(tmp_path, {}) for c in cmd]
    t0 = time.perf_counter()
    rc = main(cmd + ["--out", str(tmp_path / "o")])
    assert time.perf_counter() - t0 < 20  # refused before any simulation
    _one_line_error(capsys, rc, 2, *words)


def test_out_pointing_to_a_file_is_a_usage_error(tmp_path, capsys):
    f = tmp_path / "a_file"
    f.write_text("x")
    rc = main(["simulate", "--out", str(f)])
    _one_line_error(capsys, rc, 2, "--out", "not a folder")


def test_a_directory_among_the_logs_is_a_bad_log_like_any_other(tmp_path, capsys):
    d = tmp_path / "folder.csv"
    d.mkdir()
    out = tmp_path / "out"
    rc = main(["identify", str(d), str(tmp_path / "missing.csv"), "--out", str(out), *QUICK])
    err = capsys.readouterr().err
    assert rc == 1 and "is a directory" in err and "no such log file" in err and "Traceback" not in err
    assert [r["status"] for r in csv.DictReader(open(out / "summary.csv"))] == ["failed", "failed"]
    rc = main(["compare", str(d), "--valve", _valve(tmp_path, {}), "--out", str(tmp_path / "c")])
    _one_line_error(capsys, rc, 1, "is a directory")


def test_an_unexpected_failure_is_one_line_and_the_traceback_needs_debug(tmp_path, capsys, monkeypatch):
    import valvejax._cli.simulate as sim

    def boom(*a, **k):
        raise TypeError("something internal\nwith two lines")

    monkeypatch.setattr(sim, "simulate_to", boom)
    rc = main(["simulate", "--out", str(tmp_path / "s")])
    err = _one_line_error(capsys, rc, 1, "TypeError", "something internal with two lines", "--debug")
    assert len(err) == 1
    with pytest.raises(TypeError):
        main(["simulate", "--out", str(tmp_path / "s"), "--debug"])


def test_results_are_keyed_by_path_content_and_settings_and_summary_accumulates(tmp_path, capsys, monkeypatch):
    import valvejax._cli.identify as cli_identify

    monkeypatch.setattr(cli_identify, "LONG_LOG_SAMPLES", 1000)  # these short logs count as long: a bar
    t, u, i, q = _fast(step=8)  # 125 Hz: short to fit
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    pa = _write(tmp_path / "a" / "log.csv", t, u, i, q)
    pb = _write(tmp_path / "b" / "log.csv", t, u, i, q + 0.5)  # same name, other content
    out = tmp_path / "out"
    assert main(["identify", pa, pb, "--out", str(out), *QUICK]) == 0
    files = sorted(f.name for f in out.glob("*.valve.json"))
    assert len(files) == 2 and "log.csv.valve.json" in files  # two logs, two results
    jobs = {json.load(open(out / f))["identification"]["job"]["log"]: f for f in files}
    assert set(jobs) == {os.path.abspath(pa), os.path.abspath(pb)}
    rows = list(csv.DictReader(open(out / "summary.csv")))
    assert [r["log"] for r in rows] == [pa, pb] and len({r["result"] for r in rows}) == 2
    offs = {r["log"]: json.load(open(out / r["result"]))["identification"]["offsets"][0] for r in rows}
    assert offs[pb] - offs[pa] == pytest.approx(0.5, abs=0.05)  # each result holds its own log's fit
    capsys.readouterr()
    assert main(["identify", pa, pb, "--out", str(out), *QUICK]) == 0  # the very same jobs: skipped
    assert "(2 already done" in capsys.readouterr().out
    _write(tmp_path / "b" / "log.csv", t, u, i, q + 0.25)  # new content under the same path: refitted
    assert main(["identify", pb, "--out", str(out), *QUICK[:-1]]) == 0  # without --quiet: progress shown
    cap = capsys.readouterr()
    assert "(0 already done" in cap.out and "LM iterations" in cap.err  # a long fit is never silent
    rows = list(csv.DictReader(open(out / "summary.csv")))
    assert [r["log"] for r in rows] == [pa, pb]  # the earlier call's row is kept; the latest fit wins
    new_off = json.load(open(out / jobs[os.path.abspath(pb)]))["identification"]["offsets"][0]
    assert new_off - offs[pa] == pytest.approx(0.25, abs=0.05)
    same_values = _valve(tmp_path, {"preset": "thesis", "params": {"m": 0.4}}, "other.json")
    assert main(["identify", pa, "--out", str(out), "--valve", same_values, *QUICK]) == 0
    assert "(0 already done" in capsys.readouterr().out  # another valve file: not the same job


def test_sigint_or_kill_keeps_finished_results_and_a_rerun_resumes(tmp_path):
    """Ctrl-C stops within seconds with one line and exit 130; a kill loses nothing written either."""
    paths = [_write(tmp_path / f"log{k}.csv", *(_fast(step)))
             for k, step in enumerate((8, 4, 2))]  # three lengths: three chunks, one after another
    out = tmp_path / "out"
    env = dict(os.environ, PYTHONUNBUFFERED="1")  # with the run's shared compilation cache: a loaded program
    # still leaves each log seconds of fitting, so each run below is inside a fit when it is stopped
    cmd = [sys.executable, "-X", "faulthandler", "-m", "valvejax", "identify", *paths, "--out", str(out), *QUICK]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    first = out / "log0.csv.valve.json"
    t0 = time.perf_counter()
    while not first.exists() and proc.poll() is None and time.perf_counter() - t0 < 300:
        time.sleep(0.2)
    assert first.exists() and proc.poll() is None, "the first log's result is written before the others are fitted"
    time.sleep(1.0)  # inside the next log's fit
    proc.send_signal(signal.SIGINT)
    t1 = time.perf_counter()
    stdout, stderr = proc.communicate(timeout=30)
    assert time.perf_counter() - t1 < 10
    assert proc.returncode == 130, stderr
    assert "Traceback" not in stderr
    assert stderr.strip().splitlines()[-1].startswith("valvejax identify: interrupted; finished results are kept")
    assert vj.load_valve(first) is not None  # whole, readable
    rows = {r["log"]: r for r in csv.DictReader(open(out / "summary.csv"))}
    assert rows[paths[0]]["status"] in ("ok", "suspect")
    mtime = os.path.getmtime(first)
    # the same command again resumes (the finished log is not refitted); killed outright this time
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    second = out / "log1.csv.valve.json"
    t0 = time.perf_counter()
    while not second.exists() and proc.poll() is None and time.perf_counter() - t0 < 300:
        time.sleep(0.2)
    assert second.exists() and proc.poll() is None
    proc.kill()
    stdout, stderr = proc.communicate(timeout=30)
    assert "(1 already done" not in stdout  # killed before its summary line; the files tell what is done
    assert os.path.getmtime(first) == mtime  # not refitted
    rows = {r["log"]: r for r in csv.DictReader(open(out / "summary.csv"))}
    assert rows[paths[0]]["status"] in ("ok", "suspect") and rows[paths[1]]["status"] in ("ok", "suspect")
    assert vj.load_valve(second) is not None


def test_a_pending_summary_row_is_not_a_finished_one(tmp_path):
    """A run killed between writing a result file and its summary row leaves a `pending` row; the re-run that
    skips the log (its job is done) must refresh the row from the file, so `pending` is not a finished row."""
    book = _Results(str(tmp_path), ["log", "result", "status", "status_reason"])
    book.reserve("a.csv.valve.json", "a.csv")
    assert not book.has_row("a.csv.valve.json")
    book.put("a.csv.valve.json", ["a.csv", "ok", "cost 1.0 x the noise floor"])
    assert book.has_row("a.csv.valve.json")
    again = _Results(str(tmp_path), ["log", "result", "status", "status_reason"])  # read back from summary.csv
    assert again.has_row("a.csv.valve.json")
    again.put("b.csv.valve.json", ["b.csv", "pending", "not fitted yet"])
    assert not _Results(str(tmp_path), ["log", "result", "status", "status_reason"]).has_row("b.csv.valve.json")
