"""docs/examples/ci_recipe.sh runs the steps of the GitHub Actions workflow a user copies
(docs/examples/github-actions-mocap.yml): synth a capture, the README's pytest example, the CLI
replay in the background to another program over TCP. Both must name the same steps."""

from __future__ import annotations

import os
import re
import shutil
import socket
import subprocess
import sys
from pathlib import Path

import pytest

from .cli_helpers import ENV, free_port

EXAMPLES = Path(__file__).resolve().parents[1] / "docs" / "examples"


def _commands(text: str) -> list[str]:
    """The mocapstream and pytest command names a file runs, in order."""
    return re.findall(r"^\s*(?:run: )?(mocapstream \w+|python -m pytest)", text, re.M)


def test_the_script_runs_the_workflows_steps() -> None:
    workflow = (EXAMPLES / "github-actions-mocap.yml").read_text()
    script = (EXAMPLES / "ci_recipe.sh").read_text()
    assert _commands(workflow) == _commands(script) == [
        "mocapstream synth", "python -m pytest", "mocapstream replay", "mocapstream listen"]
    step = re.compile(r"^\s*- name: (.*)$", re.M)
    names = [n for n in step.findall(workflow) if n not in ("Install",)]
    for name in names:  # every step of the workflow is a commented step of the script
        assert f"# {name}" in script, name


@pytest.mark.skipif(shutil.which("bash") is None, reason="needs bash")
def test_the_ci_recipe_passes(tmp_path: Path) -> None:
    env = {**ENV, "PATH": os.pathsep.join([str(Path(sys.executable).parent), ENV["PATH"]])}
    r = subprocess.run(["bash", str(EXAMPLES / "ci_recipe.sh"), str(tmp_path / "ci"),
                        str(free_port(socket.SOCK_STREAM))],
                       capture_output=True, text=True, env=env, timeout=120)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "1 passed" in r.stdout
    assert "ci_recipe: received 240 frames, gaps 0" in r.stdout
    assert (tmp_path / "ci" / "take.mcap").is_file()
