"""The API reference site builds from the docstrings with `mkdocs build --strict`
(griffe's docstring warnings, broken links and missing pages fail it)."""

import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

pytest.importorskip("mkdocs")
pytest.importorskip("mkdocstrings_handlers.python")
pytest.importorskip("mkdocs_jupyter")


def test_docs_build_strict(tmp_path):
    site = tmp_path / "site"
    env = dict(os.environ, NO_MKDOCS_2_WARNING="1")
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    # run outside the repository: mkdocs-jupyter keeps a .cache/ in the working directory
    proc = subprocess.run(
        [sys.executable, "-m", "mkdocs", "build", "--strict", "-f", str(ROOT / "mkdocs.yml"), "-d", str(site)],
        cwd=tmp_path, env=env, capture_output=True, text=True, timeout=300,
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    api = (site / "api" / "solve" / "index.html").read_text(encoding="utf-8")
    assert 'id="valvejax.simulate"' in api and "**Arguments:**" not in api and "Arguments:" in api
    model = (site / "api" / "model" / "index.html").read_text(encoding="utf-8")
    assert 'id="valvejax.Valve"' in model and 'id="valvejax.LuGre"' in model
    for page in ("index.html", "api/metrics/index.html", "api/optimise/index.html", "api/cli/index.html",
                 "notebooks/01_thesis_valve/index.html", "notebooks/04_optimise/index.html"):
        assert (site / page).is_file(), page
