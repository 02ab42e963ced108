"""`valvejax simulate` and `--help` per contract.md."""

import csv
import os
import platform
import json
import subprocess
import sys

import pytest

from valvejax._cli.main import main
from valvejax._jit_cache import cpu_key as vj_cpu_key


def test_help_lists_commands(capsys):
    with pytest.raises(SystemExit) as e:
        main(["--help"])
    assert e.value.code == 0
    out = capsys.readouterr().out
    assert "simulate" in out and "demo" in out


def test_simulate_writes_contract_files(tmp_path):
    rc = main(["simulate", "--protocol", "staircase:0,6,12,6,0:0.15", "--dither-amplitude", "2",
               "--dither-frequency", "100", "--fs", "1000", "--out", str(tmp_path)])
    assert rc == 0
    with open(tmp_path / "simulation.csv") as fh:
        rows = list(csv.reader(fh))
    assert rows[0] == ["t", "u_cmd", "u", "i", "x", "v", "z", "q"]
    assert len(rows) == 1 + 751
    s = json.loads((tmp_path / "summary.json").read_text())
    assert "hysteresis_pct" in s and "vibration_pct" in s and s["vibration_pct"] > 0


def test_usage_errors_exit_2_and_a_bad_valve_file_exits_1(tmp_path):
    r = subprocess.run([sys.executable, "-m", "valvejax", "simulate", "--fs", "abc"],
                       capture_output=True, text=True)
    assert r.returncode == 2
    assert main(["simulate", "--protocol", "ramp", "--out", str(tmp_path)]) == 2  # a bad option value
    assert main(["simulate", "--valve", str(tmp_path / "missing.json"), "--out", str(tmp_path)]) == 1


def test_compile_cache_dir_from_the_environment():
    from valvejax._cli.main import compile_cache_dir

    assert compile_cache_dir({"VALVEJAX_CACHE_DIR": "off"}) is None
    assert compile_cache_dir({"VALVEJAX_CACHE_DIR": ""}) is None
    key = vj_cpu_key()
    assert key.startswith(platform.machine()) and len(key.split("-")[-1]) == 12
    assert compile_cache_dir({"VALVEJAX_CACHE_DIR": "/tmp/x"}) == os.path.join("/tmp/x", key)
    assert compile_cache_dir({}).endswith(os.path.join(".cache", "valvejax", "jax", key))
