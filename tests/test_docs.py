"""Every code block of the documentation runs, so the docs cannot go stale.

Python blocks of a page run in order in one namespace (a page reads like a notebook), with the
working directory a fresh temporary folder. A comment line right above a block may adjust it for
the test, in JSON::

    <!-- docs-test: {"replace": {"total_timesteps=20_000": "total_timesteps=300"}, "expect": ["24 24 5"]} -->

``replace`` swaps text before running (tiny budgets; every key must occur in the block, so a
stale replacement fails too); ``expect`` lists strings the block must print; ``"slow": true``
moves a block to the slow tests. Shell blocks: every command is checked against the tool's own
parser in CI (an unknown option, id or file fails), and blocks marked ``"run": true`` also run,
with their replacements, in the slow tests.
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
import json
import os
import pathlib
import re
import runpy
import shlex
import subprocess
import sys
import warnings

import gymnasium as gym
import pytest

import sb3_mattar  # noqa: F401  (the mattar/ ids)

ROOT = pathlib.Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"
PAGES = sorted(p for p in DOCS.rglob("*.md") if "_build" not in p.parts)
FENCE = re.compile(r"(?:<!-- docs-test: (?P<directive>.*?) -->\n)?```(?P<lang>[a-z]*)\n(?P<code>.*?)```", re.S)


@dataclasses.dataclass
class Block:
    page: pathlib.Path
    index: int
    lang: str
    code: str
    directive: dict

    @property
    def name(self) -> str:
        page = self.page.relative_to(DOCS) if self.page.is_relative_to(DOCS) else self.page.name
        return f"{page}:{self.index}"

    def prepared(self) -> str:
        code = self.code
        for old, new in self.directive.get("replace", {}).items():
            if old not in code:
                raise AssertionError(f"{self.name}: the test replaces {old!r}, which the block no longer contains")
            code = code.replace(old, new)
        return code


def blocks(page: pathlib.Path) -> list[Block]:
    text = page.read_text()
    found = []
    for k, match in enumerate(FENCE.finditer(text)):
        directive = json.loads(match["directive"]) if match["directive"] else {}
        found.append(Block(page, k, match["lang"], match["code"], directive))
    return found


def run_python(page_blocks: list[Block], workdir: pathlib.Path) -> None:
    """Run a page's Python blocks in order, in one namespace; fail with the block's name on an error."""
    namespace: dict = {"__name__": "__docs__"}
    previous = os.getcwd()
    os.chdir(workdir)
    try:
        for block in page_blocks:
            out = io.StringIO()
            try:
                with contextlib.redirect_stdout(out), warnings.catch_warnings():
                    warnings.simplefilter("ignore")
                    exec(compile(block.prepared(), block.name, "exec"), namespace)
            except Exception as error:
                raise AssertionError(f"docs block {block.name} failed: {type(error).__name__}: {error}") from error
            for expected in block.directive.get("expect", []):
                assert expected in out.getvalue(), f"{block.name} did not print {expected!r}; it printed:\n{out.getvalue()}"
    finally:
        os.chdir(previous)


def python_pages(slow: bool) -> list[pathlib.Path]:
    pages = []
    for page in PAGES:
        selected = [b for b in blocks(page) if b.lang == "python" and bool(b.directive.get("slow")) == slow]
        if selected:
            pages.append(page)
    return pages


@pytest.mark.parametrize("page", python_pages(slow=False), ids=lambda p: str(p.relative_to(DOCS)))
def test_python_blocks_run(page, tmp_path):
    run_python([b for b in blocks(page) if b.lang == "python" and not b.directive.get("slow")], tmp_path)


@pytest.mark.slow
@pytest.mark.parametrize("page", python_pages(slow=True), ids=lambda p: str(p.relative_to(DOCS)))
def test_slow_python_blocks_run(page, tmp_path):
    run_python([b for b in blocks(page) if b.lang == "python"], tmp_path)


def test_a_broken_snippet_fails(tmp_path):
    page = tmp_path / "page.md"
    page.write_text(
        "```python\nfrom sb3_mattar import MATTAR\nx = 1\n```\n\n"
        '<!-- docs-test: {"expect": ["2"]} -->\n```python\nprint(x + 1)\n```\n\n'
        "```python\nMATTAR('PINPolicy', 'mattar/Spread-2-v0', no_such_argument=1)\n```\n"
    )
    found = blocks(page)
    assert [b.directive for b in found] == [{}, {"expect": ["2"]}, {}]
    run_python(found[:2], tmp_path)  # the first two are fine
    with pytest.raises(AssertionError, match="page.md:2 failed: TypeError: .*no_such_argument"):
        run_python(found, tmp_path)
    stale = dataclasses.replace(found[0], directive={"replace": {"total_timesteps=5": "total_timesteps=1"}})
    with pytest.raises(AssertionError, match="no longer contains"):
        stale.prepared()
    wrong = dataclasses.replace(found[1], directive={"expect": ["3"]})
    with pytest.raises(AssertionError, match="did not print '3'"):
        run_python([found[0], wrong], tmp_path)


# -- shell blocks --------------------------------------------------------------------------------
def command_lines(block: Block, prepared: bool = False) -> list[str]:
    """The block's command lines (continuation lines joined), as shown or with the test's replacements."""
    text = (block.prepared() if prepared else block.code).replace("\\\n", " ")
    return [line.strip() for line in text.splitlines() if line.strip() and not line.strip().startswith("#")]


def shell_blocks() -> list[Block]:
    return [b for page in PAGES for b in blocks(page) if b.lang in ("bash", "sh", "shell", "console")]


def readme_lines() -> set[str]:
    text = (ROOT / "README.md").read_text()
    found = re.findall(r"```(?:bash|sh|shell)\n(.*?)```", text, flags=re.S)
    return {" ".join(line.split()) for block in found for line in block.replace("\\\n", " ").splitlines() if line.strip()}


def check_line(line: str, block: Block) -> None:
    """Check one documented command line with the parser of each tool it calls (nothing runs)."""
    if line.startswith("pip install"):
        # installation lines are the README's, whose test line CI runs (tests/test_readme.py)
        assert " ".join(line.split()) in readme_lines(), f"{block.name}: {line!r} is not a README command"
        return
    for part in line.split("&&"):
        check_command(shlex.split(part, comments=True), block)  # a trailing `# ...` is a shell comment


def check_command(argv: list[str], block: Block) -> None:
    where = f"{block.name}: {shlex.join(argv)}"
    if argv[:3] == ["python", "-m", "sb3_mattar.benchmark"]:
        from sb3_mattar.benchmark.cli import make_parser

        make_parser().parse_args(argv[3:])
        return
    if argv[:3] == ["python", "-m", "sb3_mattar.zoo"]:
        check_zoo(argv[3:], where)
        return
    if argv[:3] == ["python", "-m", "pytest"]:
        assert (ROOT / "tests").is_dir(), where
        return
    if argv[0] == "sphinx-build":
        assert "-W" in argv and "docs" in argv, f"{where}: the docs are built with warnings as errors"
        return
    if argv[0] == "python" and argv[1].endswith(".py"):
        script = ROOT / argv[1]
        assert script.is_file(), f"{where}: no script {argv[1]}"
        if argv[1] == "examples/case_study.py":
            runpy.run_path(str(script))["make_parser"]().parse_args(argv[2:])
        return
    raise AssertionError(f"{where}: the docs test does not know how to check this command; add it to check_command")


def check_zoo(args: list[str], where: str) -> None:
    from sb3_mattar.zoo import COMMANDS, adapt_parser

    assert args[0] in COMMANDS, where
    if args[0] == "adapt":
        parsed = adapt_parser().parse_args(args[1:])
        assert parsed.env in gym.registry, f"{where}: unknown env id {parsed.env}"
        return
    options = {flag: args[args.index(flag) + 1] for flag in ("--algo", "--env", "-conf") if flag in args}
    assert options.get("--algo") == "mattar", where
    assert options.get("--env") in gym.registry, f"{where}: unknown env id {options.get('--env')}"
    if "-conf" in options:
        assert (ROOT / options["-conf"]).is_file(), f"{where}: no config {options['-conf']}"


@pytest.mark.parametrize("block", shell_blocks(), ids=lambda b: b.name)
def test_shell_commands_parse(block):
    for line in command_lines(block):
        check_line(line, block)


def test_a_broken_command_fails():
    block = Block(DOCS / "page.md", 0, "bash", "python -m sb3_mattar.benchmark transfer --family spred --out x\n", {})
    with pytest.raises(SystemExit):
        check_line(command_lines(block)[0], block)
    block = dataclasses.replace(block, code="python -m sb3_mattar.zoo train --algo mattar --env mattar/Spread-99-v0\n")
    with pytest.raises(AssertionError, match="unknown env id mattar/Spread-99-v0"):
        check_line(command_lines(block)[0], block)


@pytest.mark.slow
@pytest.mark.parametrize("block", [b for b in shell_blocks() if b.directive.get("run")], ids=lambda b: b.name)
def test_shell_commands_run(block, tmp_path):
    for line in command_lines(block, prepared=True):
        argv = [sys.executable if a == "python" else a.replace("{tmp}", str(tmp_path)) for a in shlex.split(line)]
        env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(ROOT)}
        proc = subprocess.run(argv, cwd=ROOT, env=env, capture_output=True, text=True, timeout=1800)
        assert proc.returncode == 0, f"{block.name}: {shlex.join(argv)} failed:\n{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}"
