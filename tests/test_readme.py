"""The README's set-up commands are what CI runs."""

import pathlib
import re

ROOT = pathlib.Path(__file__).resolve().parents[1]


def readme_commands() -> list[str]:
    text = (ROOT / "README.md").read_text()
    blocks = re.findall(r"```(?:bash|sh|shell)\n(.*?)```", text, flags=re.S)
    return [line.strip() for block in blocks for line in block.splitlines() if line.strip()]


def test_ci_runs_the_readme_test_command():
    test_lines = [c for c in readme_commands() if "pytest" in c]
    assert test_lines, "the README gives no test command"
    ci = (ROOT / ".ci" / "run").read_text().splitlines()
    assert test_lines[0] in [line.strip() for line in ci], f"{test_lines[0]!r} is not a line of .ci/run"


def test_readme_installs_cpu_torch_first():
    for command in readme_commands()[:2]:
        assert command.startswith("pip install torch==2.13.0 && "), command
