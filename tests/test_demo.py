"""`valvejax demo --quick`: the main job end to end on shipped data."""

import json

from valvejax._cli.main import main


def test_demo_quick_runs_every_step_and_writes_the_report(tmp_path):
    assert main(["demo", "--quick", "--out", str(tmp_path)]) == 0
    report = (tmp_path / "report.md").read_text()
    for step in ("simulate", "identify", "diagnose", "optimise"):
        assert f"## {step}" in report
    res = json.loads((tmp_path / "demo.json").read_text())
    assert set(res) == {"simulate", "identify", "diagnose", "optimise"}
    for fig in [line.split("(")[1].rstrip(")") for line in report.splitlines() if line.startswith("![")]:
        assert (tmp_path / fig).is_file(), fig
