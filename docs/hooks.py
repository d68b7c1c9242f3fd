"""mkdocs hooks: the CLI reference generated from the CLI itself, and RESULTS.md's figures served beside it.

`<!-- cli-reference -->` on a page becomes every command's `--help`, as `dtdata VERB --help` prints it, so the
reference cannot drift from the code. The figures RESULTS.md shows (RESULTS-*.png beside it at the repository's
root) are added to the site so the included page finds them.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
MARKER = "<!-- cli-reference -->"


def _help(*args: str) -> str:
    env = {**os.environ, "COLUMNS": "110", "NO_COLOR": "1", "TERM": "dumb", "PYTHONPATH": str(ROOT)}
    done = subprocess.run([sys.executable, "-m", "dtdata.cli", *args, "--help"], capture_output=True, text=True,
                          env=env, cwd=ROOT, check=True)
    return done.stdout.rstrip()


def _commands() -> list[str]:
    sys.path.insert(0, str(ROOT))
    import typer.main

    from dtdata.cli import app

    return sorted(typer.main.get_command(app).commands)


def on_page_markdown(markdown: str, page, config, files) -> str:
    if MARKER not in markdown:
        return markdown
    parts = ["```text", _help(), "```", ""]
    for name in _commands():
        parts += [f"## dtdata {name}", "", "```text", _help(name), "```", ""]
    return markdown.replace(MARKER, "\n".join(parts))


def on_files(files, config):
    from mkdocs.structure.files import File

    for png in sorted(ROOT.glob("RESULTS-*.png")):
        files.append(File(png.name, src_dir=str(ROOT), dest_dir=config["site_dir"],
                          use_directory_urls=config["use_directory_urls"]))
    return files
