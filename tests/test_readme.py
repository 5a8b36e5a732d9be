"""The README's set-up commands and .ci/run stay in sync."""

from __future__ import annotations

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _readme_commands() -> list[str]:
    text = (ROOT / "README.md").read_text()
    return re.findall(r"```bash\n(.+?)\n```", text, flags=re.S)


def test_readme_has_the_two_setup_commands():
    commands = _readme_commands()
    assert any("pytest" in c for c in commands), "README names no test command"
    assert any("pytest" not in c and "oyster " in c for c in commands), "README has no main job"


def test_ci_runs_the_readme_test_command():
    test_command = next(c for c in _readme_commands() if "pytest" in c)
    pytest_part = test_command.split("&&")[-1].strip()
    ci = (ROOT / ".ci" / "run").read_text()
    assert pytest_part in ci, f"{pytest_part!r} is not what .ci/run runs"
    assert "torch==2.13.0" in ci and "-e '.[dev]'" in ci
    # ... in a virtual environment of its own, as a user's fresh machine would be.
    assert "python3 -m venv" in ci
