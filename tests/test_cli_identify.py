"""`valvejax identify` end to end: a batch with bad logs in it."""

import argparse
import csv
import os
import shutil

import pytest

import valvejax as vj
from valvejax._cli.main import main

DATA = os.path.join(os.path.dirname(vj.__file__), "data")


def _bad_logs(tmp_path):
    (tmp_path / "mA.csv").write_text("t,u,i,q\n" + "\n".join(f"{k/100},{k%50/4},{k*10},{k%50/5}" for k in range(300)))
    (tmp_path / "nan.csv").write_text("t,u,i,q\n0,0,0,0\n0.01,nan,0,0\n" + "\n".join(
        f"{k/100},1,0,0" for k in range(2, 50)))
    return [str(tmp_path / "mA.csv"), str(tmp_path / "nan.csv"), str(tmp_path / "missing.csv")]


def test_identify_help():
    with pytest.raises(SystemExit) as e:
        main(["identify", "--help"])
    assert e.value.code == 0
    assert main(["identify", "x.csv", "--chunk", "0"]) == 2  # a usage error, before any log is read


def test_search_options_set_the_global_range():
    from valvejax._cli import identify as cli

    assert cli.search_of(argparse.Namespace(search="global", search_range="")) == vj.DEFAULT_RANGE
    g = cli.search_of(argparse.Namespace(search="global", search_range="vs=2e-5:5e-4, Fc=0.05:0.3"))
    assert g.vs == (2e-5, 5e-4) and g.Fc == (0.05, 0.3) and g.sigma0 == vj.DEFAULT_RANGE.sigma0
    assert cli.search_of(argparse.Namespace(search="local", search_range="")) is None
    for bad in ("vs=1e-3:1e-5", "mass=1:2", "vs=1e-5", "Fs_over_Fc=0.5:2", "sigma0=0:1e6"):
        assert main(["identify", "x.csv", "--search-range", bad]) == 2  # a usage error, before any log is read


def test_batch_of_bad_logs_reports_each_and_exits_1(tmp_path, capsys):
    out = tmp_path / "out"
    rc = main(["identify", *_bad_logs(tmp_path), "--fit", "Fc,Fs", "--out", str(out), "--quiet"])
    assert rc == 1
    err = capsys.readouterr().err
    assert "mA.csv: skipped" in err and "column 'i'" in err and "nan.csv: skipped" in err and "missing.csv" in err
    with open(out / "summary.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert [r["status"] for r in rows] == ["failed"] * 3
    assert "row 2" in rows[1]["status_reason"]


@pytest.mark.slow
def test_batch_with_good_and_bad_logs_chains_and_skips_done(tmp_path, capsys):
    good = str(tmp_path / "ramp_valve_A.csv")
    shutil.copy(os.path.join(DATA, "ramp_valve_A.csv"), good)
    out = tmp_path / "out"
    args = ["identify", good, *_bad_logs(tmp_path)[:1], "--fit", "Fc,Fs", "--out", str(out), "--quiet"]
    assert main(args) == 1
    res = out / "ramp_valve_A.csv.valve.json"
    vl = vj.load_valve(res)
    assert abs(float(vl.friction.Fc) / 0.12 - 1) < 0.05
    mtime = os.path.getmtime(res)
    assert main(args) == 1  # the bad log is still bad; the good one is skipped
    assert os.path.getmtime(res) == mtime
    assert "already done" in capsys.readouterr().out
