"""mkdocs hook: serve the repository's notebooks/*.ipynb as docs pages
`notebooks/NAME.ipynb` without copying them into docs/ (mkdocs-jupyter renders
them; they are not executed at build time)."""

from pathlib import Path

from mkdocs.plugins import event_priority
from mkdocs.structure.files import File

_NOTEBOOKS = Path(__file__).resolve().parents[2] / "notebooks"


@event_priority(100)  # before mkdocs-jupyter's on_files, which picks up *.ipynb
def on_files(files, config):
    for nb in sorted(_NOTEBOOKS.glob("*.ipynb")):
        files.append(File(f"notebooks/{nb.name}", src_dir=str(_NOTEBOOKS.parent), dest_dir=config["site_dir"],
                          use_directory_urls=config["use_directory_urls"]))
    return files
