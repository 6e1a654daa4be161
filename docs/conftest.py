"""The docs' code runs in the test suite: `pytest docs` runs every page's examples, one test per page, with Sybil.

The conventions every page follows (docs/CONTRIBUTING-docs.md shows each with an example):

- ```` ```python ```` blocks run in page order, in one namespace per page, in this process; the working directory
  is a fresh temporary folder per page (importable: a module a block writes there can be imported by the next).
- ```` ```bash ```` blocks run with `bash -euo pipefail` in that same folder, each in its own shell (the folder
  persists, shell variables do not), with this checkout's `.venv/bin` first on PATH and its `src/` on
  PYTHONPATH, so `wmaudit` and `pytest` are this checkout's; `.venv/bin/wmaudit` works too (the folder has a
  `.venv` link). A block must exit 0, or with the status an `<!-- exit-status: N -->` comment right before it
  names (a red CI run is exit 1). A later python block can read the last bash block's stdout and stderr as
  `shell_output`.
- Both see the environment of the test session (as `tests/conftest.py:session_env` gives it): the session's cache
  key, never the user's own, and `WMAUDIT_CACHE_DIR` set to one cache folder shared by every page of the session,
  so the shipped set is verified, and a model on it scored, once per session and not once per page.
- A block is left out only by `<!-- skip: next -->` right before it, followed on the next line by
  `<!-- why: ... -->` saying why (a command that takes minutes, tested elsewhere: name the test).
- ```` ```text ````, ```` ```console-output ```` (output), ```` ```toml ````, ```` ```yaml ````, ```` ```json ````
  (file contents) and the other non-shell languages are shown, not run; `sh`, `shell`, `console`, `py` and a
  block without a language are refused, so no block is silently not run.
- A block whose first line is `# file: PATH` (any language with `#` comments: python, toml, yaml, ...) is not
  run: it is written to PATH in the page's folder, as the reader saves it there.
- Setup a reader need not see goes in Sybil's `<!-- invisible-code-block: python ... -->` (or `bash`).
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
import tempfile
from collections.abc import Iterator
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import pytest
from sybil import Example, Sybil
from sybil.example import SybilFailure
from sybil.parsers.markdown import CodeBlockParser, PythonCodeBlockParser, SkipParser
from sybil.parsers.markdown.lexers import FencedCodeBlockLexer

DOCS = Path(__file__).resolve().parent
REPO = DOCS.parent
KEY_ENV = "WMAUDIT_CACHE_KEY"  # worldmodel_audit.core.defaults.KEY_ENV (not imported: collection stays light)
CACHE_ENV = "WMAUDIT_CACHE_DIR"  # worldmodel_audit.core.defaults.CACHE_ENV
NOT_PAGES = {"CONTRIBUTING-docs.md"}  # about the docs, not a page of them (its blocks are examples of syntax)
REFUSED = {"sh", "shell", "console", "py", "pycon", "zsh", ""}  # would silently not run
EXIT_STATUS = re.compile(r"<!--\s*exit-status:\s*(\d+)\s*-->\s*$")
FENCE = re.compile(r"^\s*(?:[-*+]\s+|\d+[.)]\s+|>\s*)*(`{3,}|~{3,})\s*([^\s`]*)")


def expected_status(example: Example) -> int:
    """The exit status an `<!-- exit-status: N -->` right before the block names, else 0."""
    before = example.document.text[:example.start].rstrip()
    match = EXIT_STATUS.search(before.splitlines()[-1] if before else "")
    return int(match.group(1)) if match else 0


def run_bash(example: Example) -> str | None:
    """A ```bash block, run as a reader would in the page's folder; a message when it exits other than expected."""
    page: Page = example.namespace["__page__"]
    res = subprocess.run(["bash", "-euo", "pipefail", "-c", str(example.parsed)], cwd=page.folder,
                         env=page.shell_env(), capture_output=True, text=True, stdin=subprocess.DEVNULL)
    example.namespace["shell_output"] = res.stdout + res.stderr
    want = expected_status(example)
    if res.returncode != want:
        return (f"the bash block exited {res.returncode}, expected {want}\n--- stdout (tail) ---\n"
                f"{res.stdout[-4000:]}\n--- stderr (tail) ---\n{res.stderr[-4000:]}")
    return None


FILE_LINE = re.compile(r"#\s*file:\s*(\S+)\s*$")


def file_target(source: str) -> str | None:
    """The PATH of a block whose first line is `# file: PATH`."""
    match = FILE_LINE.match(source.split("\n", 1)[0])
    return match.group(1) if match else None


def write_file(example: Example) -> None:
    """A `# file: PATH` block: written to PATH in the page's folder, as the reader saves it there; not run."""
    page: Page = example.namespace["__page__"]
    target = page.folder / example.parsed.target
    target.parent.mkdir(parents=True, exist_ok=True)
    target.write_text(example.parsed.text)


class FileBlocks:
    """The parser of `# file: PATH` blocks, in any language."""

    def __init__(self) -> None:
        self.lexer = FencedCodeBlockLexer(language=r"[^\s{][^\s]*", mapping={"language": "language",
                                                                          "source": "source"})

    def __call__(self, document: Any) -> Iterator[Any]:
        for region in self.lexer(document):
            target = file_target(str(region.lexemes["source"]))
            if target:
                region.parsed = SimpleNamespace(target=target, text=str(region.lexemes["source"]))
                region.evaluator = write_file
                yield region


def runnable(parser: Any) -> Any:
    """`parser`, less the `# file:` blocks (FileBlocks writes those)."""
    return lambda document: (r for r in parser(document) if not file_target(str(r.parsed)))


SYBIL = Sybil(parsers=[runnable(PythonCodeBlockParser()), runnable(CodeBlockParser("bash", run_bash)), FileBlocks(),
                       SkipParser()])


def check_conventions(path: Path) -> list[str]:
    """What a page does against the conventions above: a block that would not run, a skip without a reason."""
    problems, lines, fence = [], path.read_text().splitlines(), None
    for n, line in enumerate(lines, 1):
        match = FENCE.match(line)
        if match and fence is None:
            fence, language = match.group(1), match.group(2)
            if language.lower() in REFUSED:
                problems.append(f"line {n}: a code block needs a language, and not {language or 'none'!r}: "
                                "bash or python to run it, text or console-output for output")
        elif match and fence is not None and match.group(1).startswith(fence) and not match.group(2):
            fence = None
        if "<!-- skip:" in line:
            if line.strip() != "<!-- skip: next -->":
                problems.append(f"line {n}: only `<!-- skip: next -->` may leave a block out")
            elif n >= len(lines) or not re.fullmatch(r"<!-- why: .+ -->", lines[n].strip()):
                problems.append(f"line {n}: `<!-- skip: next -->` must be followed by `<!-- why: ... -->`")
    return problems


class Page:
    """One page's run: its temporary folder, importable and the working directory, and its environment."""

    def __init__(self, folder: Path, cache: Path):
        self.folder, self.cache = folder, cache
        (folder / ".venv").symlink_to(REPO / ".venv")

    def shell_env(self) -> dict[str, str]:
        path = os.pathsep.join((str(REPO / ".venv" / "bin"), os.environ.get("PATH", "")))
        pythonpath = os.pathsep.join(p for p in (str(REPO / "src"), str(REPO), os.environ.get("PYTHONPATH")) if p)
        return {**os.environ, "PATH": path, "PYTHONPATH": pythonpath, "PYTHONWARNINGS": "ignore"}

    def __enter__(self) -> Page:
        self._cwd, self._env, self._path = os.getcwd(), dict(os.environ), list(sys.path)
        self._modules = set(sys.modules)
        os.environ[CACHE_ENV] = str(self.cache)
        os.chdir(self.folder)
        sys.path.insert(0, str(self.folder))
        return self

    def __exit__(self, *exc: Any) -> None:
        os.chdir(self._cwd)
        os.environ.clear()
        os.environ.update(self._env)
        sys.path[:] = self._path
        for name in set(sys.modules) - self._modules:  # the page's own modules (an adapter it wrote), not libraries
            if str(getattr(sys.modules[name], "__file__", None) or "").startswith(str(self.folder)):
                del sys.modules[name]


@pytest.fixture(scope="session")
def docs_session(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The session's cache key (as tests/conftest.py:_own_cache_key sets it) and the pages' shared cache folder;
    under xdist both in the session's base folder, shared by the workers."""
    worker = bool(os.environ.get("PYTEST_XDIST_WORKER"))
    base = tmp_path_factory.getbasetemp().parent if worker else tmp_path_factory.getbasetemp()
    if worker or not os.environ.get(KEY_ENV, "").startswith(str(base)):
        os.environ[KEY_ENV] = str(base / "cache-key")
    cache = base / "docs-cache"
    cache.mkdir(exist_ok=True)
    return cache


def run_page(path: Path, cache: Path) -> None:
    """Check a page against the conventions, then run its examples in order in a fresh folder."""
    problems = check_conventions(path)
    if problems:
        raise PageError(f"{path.relative_to(REPO)}: " + "; ".join(problems))
    document = SYBIL.parse(path)
    with tempfile.TemporaryDirectory(prefix=f"doc-{path.stem}-") as folder, Page(Path(folder).resolve(), cache) as page:
        document.namespace["__page__"] = page
        for example in document.examples():
            example.evaluate()


class PageError(Exception):
    """A page breaks the docs' conventions."""


class PageTest(pytest.Function):
    """Every example of one page, in order: one test, so no xdist scheduling splits a page."""

    def repr_failure(self, excinfo: pytest.ExceptionInfo[BaseException]) -> Any:
        if isinstance(excinfo.value, PageError | SybilFailure):
            return str(excinfo.value)
        return super().repr_failure(excinfo)

    def reportinfo(self) -> tuple[Path, int, str]:
        return self.path, 0, f"{self.path.relative_to(REPO)}: every example"


class PageFile(pytest.File):
    def collect(self) -> Iterator[PageTest]:
        path = self.path

        def examples(docs_session: Path) -> None:
            run_page(path, docs_session)

        yield PageTest.from_parent(self, name="examples", callobj=examples)


def pytest_collect_file(file_path: Path, parent: pytest.Collector) -> PageFile | None:
    """Every Markdown page under docs/ (not the build output)."""
    if file_path.suffix == ".md" and file_path.name not in NOT_PAGES and "_build" not in file_path.parts:
        return PageFile.from_parent(parent, path=file_path)
    return None
