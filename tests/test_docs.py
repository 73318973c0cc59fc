"""The docs stay true: every page's code runs, its commands parse, the site builds strictly.

What is checked, for every ``docs/**/*.md`` (the README's own checks, in ``test_readme.py``,
use the same helpers):

- ``python`` blocks run, a page's blocks in order in one namespace (a later block may use
  what an earlier one made), in an empty working directory that holds a copy of the
  repository's ``examples/`` (so ``examples/configs/paper.toml`` resolves as it does from a
  clone). A block that must not run (it needs your data, a cluster, minutes) carries the
  marker ``<!-- docs-test: skip -->`` on the line just above its fence; a page whose blocks
  take 2 s or more carries ``<!-- docs-test: slow -->`` (its test is then marked ``slow``).
- ``bash``/``sh``/``shell``/``console`` blocks: every ``blur-env`` command parses with the
  command's own parser (``--help`` and ``--version`` exit 0, anything else the parser refuses
  fails here), and a ``python path/to/script.py`` names a file of the repository.
- ``text`` blocks: a synopsis line ``blur-env COMMAND [--option ...]`` names a real command
  and only its real options.
- The API reference documents every module of ``blur_env`` and ``estimators``, every
  ``::: target`` resolves, every name of ``estimators.__all__`` is listed, and the
  estimators' constructors document every argument (the IBE's options among them).
- ``docs/hooks/sphinx_roles.py`` (the docstrings' ``:class:`` roles as links) does its job.
- The pages speak to users: no project history outside the changelog.
- The site builds with warnings as errors (``mkdocs build --strict``), every page in the nav.
"""

from __future__ import annotations

import contextlib
import importlib
import importlib.util
import io
import os
import re
import shlex
import shutil
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"
PAGES = sorted(p for p in DOCS.rglob("*.md") if "results" not in p.relative_to(DOCS).parts)
SKIP_MARKER = "<!-- docs-test: skip -->"
SLOW_MARKER = "<!-- docs-test: slow -->"  # anywhere on a page: its blocks take 2 s or more
SHELL_LANGUAGES = {"bash", "sh", "shell", "console"}
PACKAGES = ("blur_env", "estimators")

#: Project history, which belongs in the changelog only: releases compared, issues, sessions,
#: commit hashes (7 to 40 hex digits with at least one digit and one letter).
HISTORY = re.compile(
    r"\breleases?\b|\bissue\s*#?\d+|\bthe issue's\b|\bsession\b"
    r"|\b(?=[0-9a-f]*\d)(?=[0-9a-f]*[a-f])[0-9a-f]{7,40}\b",
    re.I,
)


@dataclass(frozen=True)
class Block:
    """One fenced code block of a Markdown file."""

    path: Path
    line: int  # the line of its first code line, 1-based
    language: str
    code: str
    skip: bool


def code_blocks(path: Path) -> list[Block]:
    """The fenced blocks (```` ```lang ```` at the start of a line) of ``path``, in order.

    Raises:
        AssertionError: a fence is left open.
    """
    lines = path.read_text(encoding="utf-8").splitlines()
    blocks, i = [], 0
    while i < len(lines):
        opening = re.fullmatch(r"```\s*([\w+-]*)\s*", lines[i])
        if opening is None:
            i += 1
            continue
        before = next((lines[k].strip() for k in range(i - 1, -1, -1) if lines[k].strip()), "")
        end = next((k for k in range(i + 1, len(lines)) if lines[k].strip() == "```"), None)
        assert end is not None, f"{path}:{i + 1}: a code fence is never closed"
        blocks.append(Block(path, i + 2, opening.group(1).lower(), "\n".join(lines[i + 1:end]) + "\n",
                            before == SKIP_MARKER))
        i = end + 1
    return blocks


def run_python_blocks(blocks: list[Block], workdir: Path, monkeypatch) -> None:
    """Run ``blocks`` in order in one namespace, in ``workdir`` (with a copy of ``examples/``).

    Each block is compiled under its file's name with its own line numbers, so a traceback
    points at the Markdown line that failed.
    """
    shutil.copytree(ROOT / "examples", workdir / "examples", ignore=shutil.ignore_patterns("__pycache__"))
    monkeypatch.chdir(workdir)  # whatever a block writes stays out of the repository
    monkeypatch.setenv("MPLBACKEND", "Agg")
    namespace = {"__name__": "__docs__"}
    for block in blocks:
        code = "\n" * (block.line - 1) + block.code
        exec(compile(code, str(block.path), "exec"), namespace)


def _commands(code: str, language: str) -> list[tuple[int, list[str]]]:
    """The simple commands of a shell block, each with its line within the block: lines
    joined at a trailing backslash, comments dropped, split at ``&&``, ``||``, ``;`` and ``|``;
    in a ``console`` block only the lines after a ``$`` prompt."""
    logical, start, pending = [], 0, ""
    for n, raw in enumerate(code.splitlines()):
        if not pending:
            start = n
        if language == "console" and not pending:
            if not raw.startswith("$ "):
                continue
            raw = raw[2:]
        if raw.endswith("\\"):
            pending += raw[:-1] + " "
            continue
        logical.append((start, pending + raw))
        pending = ""
    commands = []
    for n, text in logical:
        lexer = shlex.shlex(text, posix=True, punctuation_chars=True)
        lexer.whitespace_split = True
        lexer.commenters = "#"
        words: list[str] = []
        for token in [*lexer, ";"]:
            if token in {"&&", "||", ";", "|", "&"}:
                while words and re.fullmatch(r"[A-Za-z_]\w*=.*", words[0]):  # VAR=value command
                    words.pop(0)
                if words:
                    commands.append((n, words))
                words = []
            else:
                words.append(token)
    return commands


def _parse(argv: list[str]) -> str | None:
    """None if ``blur-env argv`` parses (or is ``--help``/``--version``), else the parser's words."""
    from estimators.cli import build_parser

    err = io.StringIO()
    try:
        with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
            build_parser().parse_args(argv)
    except SystemExit as stop:
        return None if stop.code == 0 else err.getvalue().strip() or f"exit {stop.code}"
    return None


def shell_problems(block: Block) -> list[str]:
    """What is wrong with a shell block's commands: a ``blur-env`` command its parser refuses,
    a ``python`` script that the repository lacks."""
    problems = []
    for n, words in _commands(block.code, block.language):
        where = f"{block.path.relative_to(ROOT)}:{block.line + n}: {shlex.join(words)}"
        program = Path(words[0]).name
        if program == "blur-env":
            refused = _parse(words[1:])
            if refused:
                problems.append(f"{where}: {refused}")
        elif re.fullmatch(r"python(3(\.\d+)?)?", program) and len(words) > 1 and words[1].endswith(".py"):
            if not (ROOT / words[1]).is_file():
                problems.append(f"{where}: no file {words[1]} in the repository")
    return problems


def synopsis_problems(block: Block) -> list[str]:
    """A ``text`` block's lines ``blur-env COMMAND ...``: the command and every ``--option``
    named must be the CLI's."""
    from estimators.cli import build_parser, subparsers

    parser = build_parser()
    commands = subparsers(parser)
    top = {s for a in parser._actions for s in a.option_strings}
    problems = []
    for n, line in enumerate(block.code.splitlines()):
        words = line.split()
        if len(words) < 2 or words[0] != "blur-env" or not re.fullmatch(r"[a-z][a-z-]*", words[1]):
            continue
        where = f"{block.path.relative_to(ROOT)}:{block.line + n}"
        sub = commands.get(words[1])
        if sub is None:
            problems.append(f"{where}: no command {words[1]!r}")
            continue
        known = top | {s for a in sub._actions for s in a.option_strings}
        for option in re.findall(r"(?<![\w-])--[a-z][\w-]*", line.split("#")[0]):
            if option not in known:
                problems.append(f"{where}: blur-env {words[1]} has no option {option}")
    return problems


def history_problems(path: Path) -> list[str]:
    """Lines of ``path`` that tell project history (releases compared, issues, commits)."""
    text = path.read_text(encoding="utf-8")
    return [f"{path.relative_to(ROOT)}:{n}: {m.group(0)!r} in {line.strip()[:100]!r}"
            for n, line in enumerate(text.splitlines(), 1) for m in HISTORY.finditer(line)]


def _page_id(path: Path) -> str:
    return str(path.relative_to(DOCS))


PYTHON_PAGES = [p for p in PAGES if any(b.language == "python" for b in code_blocks(p))]
PYTHON_PARAMS = [pytest.param(p, marks=[pytest.mark.slow] if SLOW_MARKER in p.read_text(encoding="utf-8") else [],
                              id=_page_id(p)) for p in PYTHON_PAGES]


# -- the helpers themselves -------------------------------------------------------------------


def test_code_blocks_reads_fences_lines_and_the_skip_marker(tmp_path):
    page = tmp_path / "page.md"
    page.write_text("# t\n\n```python\nx = 1\n```\n\n<!-- docs-test: skip -->\n\n```bash\nls\n```\n")
    first, second = code_blocks(page)
    assert (first.language, first.line, first.code, first.skip) == ("python", 4, "x = 1\n", False)
    assert (second.language, second.line, second.code, second.skip) == ("bash", 10, "ls\n", True)


def test_code_blocks_refuses_an_open_fence(tmp_path):
    page = tmp_path / "page.md"
    page.write_text("```python\nx = 1\n")
    with pytest.raises(AssertionError, match="never closed"):
        code_blocks(page)


def test_a_failing_block_points_at_its_markdown_line(tmp_path, monkeypatch):
    page = tmp_path / "page.md"
    page.write_text("text\n\n```python\nx = 1\n```\n\n```python\nassert x == 2\n```\n")
    with pytest.raises(AssertionError) as info:
        run_python_blocks(code_blocks(page), tmp_path / "run", monkeypatch)
    assert info.traceback[-1].lineno + 1 == 8  # pytest counts from 0: the assert's line in page.md


def test_shell_commands_are_split_and_blur_env_ones_parsed(tmp_path):
    code = ("X=1 .venv/bin/blur-env compare --seeds 2 && \\\n  blur-env --help  # ok\n"
            "blur-env sweep noise --quick; python3 -m pytest -q\n")
    good = Block(tmp_path / "p.md", 1, "bash", code, False)
    assert _commands(good.code, "bash") == [
        (0, [".venv/bin/blur-env", "compare", "--seeds", "2"]), (0, ["blur-env", "--help"]),
        (2, ["blur-env", "sweep", "noise", "--quick"]), (2, ["python3", "-m", "pytest", "-q"]),
    ]
    bad = Block(ROOT / "docs" / "x.md", 1, "bash", "blur-env compare --seeds 0\nblur-env swep noise\n"
                "python benchmarks/nothing_here.py\n", False)
    problems = shell_problems(bad)
    assert len(problems) == 3, problems
    assert "--seeds" in problems[0] and "swep" in problems[1] and "nothing_here.py" in problems[2]


def test_console_blocks_check_only_the_prompted_lines():
    block = Block(ROOT / "docs" / "x.md", 1, "console", "$ blur-env config --out a.toml\nwrote a.toml\n", False)
    assert _commands(block.code, "console") == [(0, ["blur-env", "config", "--out", "a.toml"])]
    assert shell_problems(block) == []


def test_synopsis_lines_name_real_options():
    block = Block(ROOT / "docs" / "x.md", 1, "text", "blur-env compare [--seeds 5] [--sedes 1]\nblur-env nope\n", False)
    problems = synopsis_problems(block)
    assert len(problems) == 2 and "--sedes" in problems[0] and "'nope'" in problems[1]


def test_history_is_found():
    text = "fine: 1.4 ms, sha256, deadbeat, 1e-100, abc1234x\nas in the last release\nbefore 2b30441\nissue 22\n"
    assert [m.group(0) for m in HISTORY.finditer(text)] == ["release", "2b30441", "issue 22"]


# -- the pages ---------------------------------------------------------------------------------


def test_there_are_pages_with_code():
    assert PYTHON_PAGES and any(b.language in SHELL_LANGUAGES for p in PAGES for b in code_blocks(p))


@pytest.mark.parametrize("page", PYTHON_PARAMS)
def test_page_python_runs(page, tmp_path, monkeypatch):
    run_python_blocks([b for b in code_blocks(page) if b.language == "python" and not b.skip], tmp_path, monkeypatch)


def test_skip_marker_is_used_sparingly():
    skipped = [f"{b.path.relative_to(ROOT)}:{b.line}" for p in PAGES for b in code_blocks(p) if b.skip]
    assert len(skipped) <= 3, skipped


@pytest.mark.parametrize("page", PAGES, ids=_page_id)
def test_page_commands_parse(page):
    problems = []
    for block in code_blocks(page):
        if block.language in SHELL_LANGUAGES and not block.skip:
            problems += shell_problems(block)
        elif block.language == "text":
            problems += synopsis_problems(block)
    assert not problems, "\n".join(problems)


def test_pages_tell_no_history():
    problems = [line for p in PAGES if p.name != "changelog.md" for line in history_problems(p)]
    assert not problems, "\n".join(problems)


# -- the API reference -------------------------------------------------------------------------


def _modules() -> list[str]:
    """Every public module of the two packages, by its dotted name (packages included)."""
    names = []
    for package in PACKAGES:
        for path in sorted((ROOT / "src" / package).rglob("*.py")):
            parts = list(path.relative_to(ROOT / "src").with_suffix("").parts)
            if parts[-1] == "__init__":
                parts.pop()
            if not any(part.startswith("_") for part in parts):
                names.append(".".join(parts))
    return names


def _targets() -> dict[str, str]:
    """Every ``::: target`` of the pages, with where it is."""
    return {m.group(1): f"{p.relative_to(ROOT)}" for p in PAGES
            for m in re.finditer(r"^::: ([\w.]+)\s*$", p.read_text(encoding="utf-8"), re.M)}


def test_api_reference_documents_every_module():
    missing = sorted(set(_modules()) - set(_targets()))
    assert not missing, f"modules without a '::: module' in docs/api/: {missing}"


def test_api_targets_resolve():
    for target, where in _targets().items():
        module, _, rest = target, "", []
        while True:
            try:
                obj = importlib.import_module(module)
                break
            except ModuleNotFoundError:
                module, _, last = module.rpartition(".")
                assert module, f"{where}: '::: {target}' names nothing importable"
                rest.insert(0, last)
        for name in rest:
            assert hasattr(obj, name), f"{where}: '::: {target}': {obj!r} has no {name!r}"
            obj = getattr(obj, name)


@pytest.mark.parametrize("where", ["estimators.ibe.estimator:IBE", "estimators.moments.mbe:MBE1",
                                   "estimators.moments.ekf:MomentEKF"])
def test_estimator_options_are_in_the_reference(where):
    """Every argument of the estimators' constructors has its entry in the class's ``Args``
    (what the reference shows, merged with the signature): the IBE's options among them."""
    import griffe

    module, name = where.split(":")
    cls = griffe.GriffeLoader(search_paths=[str(ROOT / "src")]).load(module)[name]
    assert cls.docstring is not None, f"{name} has no docstring"
    documented = {p.name for section in griffe.parse_google(cls.docstring, warnings=False)
                  if section.kind.value == "parameters" for p in section.value}
    arguments = [p.name for p in cls.members["__init__"].parameters
                 if p.name != "self" and p.kind.value not in ("variadic positional", "variadic keyword")]
    missing = [a for a in arguments if a not in documented]
    assert not missing, f"{name}'s docstring (Args) does not document {missing}"


def test_top_level_names_are_listed():
    import estimators

    listed = (DOCS / "api" / "estimators" / "index.md").read_text(encoding="utf-8")
    missing = [name for name in estimators.__all__ if f"`{name}`" not in listed]
    assert not missing, f"docs/api/estimators/index.md does not list {missing}"


def test_the_roles_hook_links_sphinx_roles():
    spec = importlib.util.spec_from_file_location("sphinx_roles", DOCS / "hooks" / "sphinx_roles.py")
    hook = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(hook)
    page = (":class:<code>~estimators.ibe.estimator.IBE</code>, :meth:<code>Estimator.run()</code>, "
            ":mod:<code>.startup</code>, :attr:<code>peak &lt;blur_env.kernel.StrayLight&gt;</code>, <code>x</code>")
    assert hook.on_page_content(page) == (
        '<autoref identifier="estimators.ibe.estimator.IBE" optional><code>IBE</code></autoref>, '
        '<autoref identifier="Estimator.run" optional><code>Estimator.run()</code></autoref>, '
        "<code>startup</code>, "
        '<autoref identifier="blur_env.kernel.StrayLight" optional><code>peak</code></autoref>, <code>x</code>'
    )


# -- the site ----------------------------------------------------------------------------------


def _nav_pages(nav) -> list[str]:
    if isinstance(nav, str):
        return [nav]
    if isinstance(nav, dict):
        return [p for value in nav.values() for p in _nav_pages(value)]
    return [p for item in nav for p in _nav_pages(item)]


def test_every_page_is_in_the_nav_and_every_nav_entry_is_a_page():
    import yaml

    config = yaml.safe_load((DOCS / "mkdocs.yml").read_text(encoding="utf-8"))
    nav = _nav_pages(config["nav"])
    assert len(nav) == len(set(nav)), "a page is twice in the nav"
    assert sorted(nav) == sorted(_page_id(p) for p in PAGES)


@pytest.mark.slow
def test_site_builds_strictly(tmp_path):
    site = tmp_path / "site"
    # -f relative to the working directory: MkDocs refuses an absolute path to a config whose
    # folder is its docs_dir (see docs/mkdocs.yml)
    proc = subprocess.run(
        [sys.executable, "-m", "mkdocs", "build", "--strict", "-f", "docs/mkdocs.yml", "-d", str(site)],
        cwd=ROOT, capture_output=True, text=True, timeout=600,
        env={**os.environ, "NO_MKDOCS_2_WARNING": "1"},
    )
    assert proc.returncode == 0, proc.stderr[-4000:]
    for page in PAGES:
        rel = page.relative_to(DOCS).with_suffix("")
        html = site / ("index.html" if rel.name == "index" and rel.parent == Path(".") else
                       rel.parent / "index.html" if rel.name == "index" else rel / "index.html")
        assert html.is_file(), f"no page built for {page}"
        text = html.read_text(encoding="utf-8")
        for target in re.findall(r"^::: ([\w.]+)\s*$", page.read_text(encoding="utf-8"), re.M):
            assert f'id="{target}"' in text, f"{html}: '::: {target}' rendered nothing"
        assert not re.search(r":(mod|class|func|meth|attr|data):<code>", text), f"{html}: a Sphinx role left as text"
    assert (site / "results" / "compare" / "fig11_errors.png").is_file()
    assert not (site / "mkdocs.yml").exists()
