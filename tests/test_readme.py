"""The README stays true and stays a landing page: its examples run, its commands parse, its
links resolve, and its quick start is the two commands CI runs (``.ci/run`` extracts them).

The checks share ``test_docs.py``'s helpers, which say what each one does.
"""

from __future__ import annotations

import re
from pathlib import Path

import pytest
from test_docs import SHELL_LANGUAGES, code_blocks, history_problems, run_python_blocks, shell_problems

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10: the tomli backport, a dependency there
    import tomli as tomllib

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
BLOCKS = code_blocks(README)
PYTHON = [b for b in BLOCKS if b.language == "python" and not b.skip]
MAX_LINES = 250


def _sections() -> list[tuple[str, str]]:
    """The README's ``## `` sections, in order, as (title, body)."""
    parts = re.split(r"^## (.+)$", README.read_text(encoding="utf-8"), flags=re.M)
    return list(zip(parts[1::2], parts[2::2]))


def test_the_readme_has_examples():
    assert PYTHON


@pytest.mark.parametrize("block", PYTHON, ids=[f"line{b.line}" for b in PYTHON])
def test_readme_example_runs(block, tmp_path, monkeypatch):
    run_python_blocks([block], tmp_path, monkeypatch)


def test_readme_is_a_landing_page():
    lines = README.read_text(encoding="utf-8").splitlines()
    assert len(lines) <= MAX_LINES, f"README.md has {len(lines)} lines, at most {MAX_LINES}"


def test_quick_start_comes_first_as_two_commands_the_second_the_tests():
    title, body = _sections()[0]
    assert title.strip() == "Quick start"
    blocks = re.findall(r"^```(\w*)\n(.*?)^```$", body, re.S | re.M)
    assert blocks and blocks[0][0] == "bash", "the quick start opens with one ```bash block"
    commands = [line for line in blocks[0][1].splitlines() if line.strip()]
    assert len(commands) == 2, commands
    assert commands[0].startswith("python3 -m venv .venv && ") and "blur-env compare" in commands[0]
    assert "python -m pytest" in commands[1]


def test_readme_commands_parse():
    problems = [p for b in BLOCKS if b.language in SHELL_LANGUAGES and not b.skip for p in shell_problems(b)]
    assert not problems, "\n".join(problems)


def test_readme_links_resolve():
    text = README.read_text(encoding="utf-8")
    targets = re.findall(r"\]\(([^)\s]+)\)", text)
    local = [t.split("#")[0] for t in targets if not re.match(r"[a-z]+:", t) and not t.startswith("#")]
    assert local, "the README links to the docs"
    missing = [t for t in local if not (ROOT / t).exists()]
    assert not missing, f"README.md links to missing files: {missing}"
    assert any(t.startswith("docs/results/") and t.endswith(".png") for t in local), "one figure from docs/results"


def test_readme_tells_no_history():
    problems = history_problems(README)
    assert not problems, "\n".join(problems)


def test_citations_give_the_version():
    version = tomllib.loads((ROOT / "pyproject.toml").read_text(encoding="utf-8"))["project"]["version"]
    for path in (README, ROOT / "docs" / "citation.md"):
        assert f"version = {{{version}}}" in path.read_text(encoding="utf-8"), f"{path.name}: not version {version}"
