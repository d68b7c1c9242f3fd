"""The documentation's commands run: every shell block marked `<!-- tested -->` in docs/ runs as written, in a
fresh folder, with the venv's `dtdata` first on PATH; it must exit 0 and leave every `--out` / `--save` it names."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

DOCS = Path(__file__).resolve().parents[1] / "docs"
BLOCK = re.compile(r"<!-- tested -->\s*\n```bash\n(.*?)\n```", re.S)


def _blocks() -> list[tuple[str, str]]:
    out = []
    for page in sorted(DOCS.rglob("*.md")):
        for i, block in enumerate(BLOCK.findall(page.read_text())):
            out.append((f"{page.relative_to(DOCS)}#{i}", block))
    return out


def test_the_docs_have__blocks():
    assert any(name.startswith("getting-started.md") for name, _ in _blocks())


@pytest.mark.sim
@pytest.mark.parametrize(("name", "block"), _blocks(), ids=[n for n, _ in _blocks()])
def test_docs_commands_run(name, block, tmp_path):
    env = {**os.environ, "PATH": f"{Path(sys.executable).parent}{os.pathsep}{os.environ['PATH']}"}
    done = subprocess.run(["bash", "-euo", "pipefail", "-c", block], cwd=tmp_path, env=env, capture_output=True,
                          text=True, timeout=900)
    assert done.returncode == 0, f"{name} failed:\n{done.stdout[-2000:]}\n{done.stderr[-2000:]}"
    written = re.findall(r"--(?:out|save) (\S+)", block)
    assert [w for w in written if not (tmp_path / w).exists()] == []  # what the block says it writes is there


def test_readme_command_table_names_every_command_once():
    """README's table of commands lists every verb the CLI registers, and only those (a new verb without a line,
    or a line for a verb that is gone, fails)."""
    import typer.main

    from dtdata.cli import app

    readme = (DOCS.parent / "README.md").read_text()
    table = [line for line in readme.splitlines() if line.startswith("| `dtdata ")]
    named = [v for line in table for v in re.findall(r"`dtdata (\w+)", line.split(" | ")[0])]
    assert sorted(named) == sorted(typer.main.get_command(app).commands)
