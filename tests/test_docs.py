"""The documentation describes the library as it is.

* Every repository path that README.md and docs/*.md cite (in backticks, markdown links or plain
  text: ``gbptorch/...``, ``benchmarks/...``, ``docs/...``, ``tests/...``, ``conf/...``,
  ``notebooks/...``, ``.ci/...``, ``train_eval.py``) exists, and every ``gbptorch.xxx.yyy`` in
  backticks is an importable module or an attribute of one. Generated outputs
  (``benchmarks/results/...``, ``outputs/...``) and patterns (``*``, ``{``, ``<``, ``...``) are not
  checked; relative markdown links resolve against the linking file's folder.
* The docs, and the docstrings and comments of ``gbptorch/**/*.py``, carry no work-log phrasing:
  issue numbers, "pre-issue", "before / after this change", "in this run", or pointers to the
  design notes (``design.md``, ``../shared/design``), which are not part of the repository.
"""

from __future__ import annotations

import ast
import importlib
import importlib.util
import io
import re
import tokenize
from pathlib import Path
from typing import Iterator, Optional

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOC_FILES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
SOURCE_FILES = sorted((ROOT / "gbptorch").rglob("*.py"))

#: a repository path: one of the top-level folders (or train_eval.py), not preceded by a character
#: that makes it part of a longer path, a URL, a variable or a ``rev:path`` git spec
PATH_RE = re.compile(
    r"(?<![\w./\-:~@$%])"
    r"((?:gbptorch|benchmarks|docs|tests|conf|notebooks|\.ci)/[^\s`'\"()\[\]|]*|train_eval\.py(?![\w.]))"
)
#: ``[text](target)`` and ``![alt](target "title")``
LINK_RE = re.compile(r"\[[^\]\n]*\]\(\s*<?([^)\s>]+)>?(?:\s+\"[^\"]*\")?\s*\)")
CODE_SPAN_RE = re.compile(r"(`+)(.+?)\1", re.S)
FENCE_RE = re.compile(r"^(```|~~~).*?^\1[^\n]*$", re.S | re.M)
MODULE_RE = re.compile(r"(?<![\w.])gbptorch(?:\.[A-Za-z_]\w*)+")
GENERATED = ("benchmarks/results/", "outputs/")
PATTERN_MARKS = ("*", "{", "}", "<", ">", "...", "\u2026", "$")

WORKLOG = {
    "issue number": re.compile(r"(?<!pre-)\bissues?\s*#?\d+", re.I),  # "pre-issue 4.9 s": pre-issue
    "pre-issue": re.compile(r"\bpre-issue", re.I),
    "before this change": re.compile(r"\bbefore\s+this\s+change", re.I),
    "after this change": re.compile(r"\bafter\s+this\s+change", re.I),
    "in this run": re.compile(r"\bin\s+this\s+run\b", re.I),
    "design.md": re.compile(r"design\.md", re.I),
    "../shared/design": re.compile(r"\.\./shared/design", re.I),
}


def _line(text: str, pos: int) -> int:
    return text.count("\n", 0, pos) + 1


def _clean_path(token: str) -> Optional[str]:
    """The repository path a cited token names, or ``None`` for tokens not checked."""
    if any(mark in token for mark in PATTERN_MARKS):
        return None
    token = token.rstrip(".,;:!?")
    token = token.split("::", 1)[0].split("#", 1)[0]
    token = re.sub(r"(?::\d+(?:[-:]\d+)*)+$", "", token).rstrip(".,;:!?")
    if not token or token.startswith(GENERATED):
        return None
    return token


def cited_paths(text: str, doc: Path) -> Iterator[tuple[int, str, Path]]:
    """``(line, as written, resolved path)`` of every repository path ``text`` (the content of the
    file ``doc``) cites."""
    for m in PATH_RE.finditer(text):
        path = _clean_path(m.group(1))
        if path is not None:
            yield _line(text, m.start()), path, ROOT / path
    for m in LINK_RE.finditer(text):
        target = m.group(1)
        if re.match(r"[A-Za-z][\w+.-]*:", target) or target.startswith(("#", "/")):
            continue  # a URL, mailto:, an anchor in the same file, an absolute path
        path = _clean_path(target)
        if path is None:
            continue
        resolved = (doc.parent / path).resolve()
        try:
            rel = resolved.relative_to(ROOT)
        except ValueError:
            continue  # outside the repository (e.g. ../shared/datasets)
        if str(rel).startswith(GENERATED):
            continue
        yield _line(text, m.start()), path, resolved


def _resolves(ref: str) -> Optional[str]:
    """``None`` when ``ref`` (``gbptorch.a.b``) is a module or an attribute of one, else why not."""
    parts = ref.split(".")
    for i in range(len(parts), 0, -1):
        name = ".".join(parts[:i])
        try:
            obj = importlib.import_module(name)
        except ModuleNotFoundError as e:
            if e.name is not None and (name == e.name or name.startswith(e.name + ".")):
                continue  # no module of this name: try a shorter prefix
            if e.name is not None and not e.name.startswith("gbptorch"):
                return None  # an optional third-party dependency is missing here: the module exists
            return f"importing {name} fails: {e}"
        except Exception as e:  # noqa: BLE001 - any import failure is worth reporting
            return f"importing {name} fails: {type(e).__name__}: {e}"
        for attr in parts[i:]:
            if not hasattr(obj, attr):
                return f"{name} has no attribute {'.'.join(parts[i:])}"
            obj = getattr(obj, attr)
        return None
    return "no such module"


def cited_modules(text: str) -> Iterator[tuple[int, str]]:
    """``(line, dotted name)`` of every ``gbptorch.xxx`` inside a code span of ``text``."""
    body = FENCE_RE.sub(lambda m: "\n" * m.group(0).count("\n"), text)
    for span in CODE_SPAN_RE.finditer(body):
        for m in MODULE_RE.finditer(span.group(2)):
            yield _line(body, span.start(2) + m.start()), m.group(0)


def missing_references(text: str, doc: Path) -> list[str]:
    """Every path or module ``text`` (the content of ``doc``) cites that does not exist."""
    out = []
    seen = set()
    for line, written, resolved in cited_paths(text, doc):
        if (written, resolved) in seen:
            continue
        seen.add((written, resolved))
        if not resolved.exists():
            out.append(f"line {line}: {written} (no {resolved.relative_to(ROOT) if resolved.is_relative_to(ROOT) else resolved})")
    for line, ref in cited_modules(text):
        if ref in seen:
            continue
        seen.add(ref)
        why = _resolves(ref)
        if why is not None:
            out.append(f"line {line}: {ref} ({why})")
    return out


def worklog_phrases(text: str, first_line: int = 1) -> list[str]:
    """``"line N: <kind>: '<match>'"`` for every work-log phrase in ``text``."""
    hits = sorted((first_line + _line(text, m.start()) - 1, kind, m.group(0))
                  for kind, pattern in WORKLOG.items() for m in pattern.finditer(text))
    return [f"line {line}: {kind}: {match!r}" for line, kind, match in hits]


def source_prose(path: Path) -> Iterator[tuple[int, str]]:
    """``(first line, text)`` of every docstring and comment of the Python file ``path``."""
    source = path.read_text(encoding="utf-8")
    tree = ast.parse(source)
    for node in ast.walk(tree):
        if isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef)):
            body = node.body
            if body and isinstance(body[0], ast.Expr) and isinstance(body[0].value, ast.Constant) \
                    and isinstance(body[0].value.value, str):
                yield body[0].lineno, body[0].value.value
    for tok in tokenize.generate_tokens(io.StringIO(source).readline):
        if tok.type == tokenize.COMMENT:
            yield tok.start[0], tok.string


def _rel(path: Path) -> str:
    return str(path.relative_to(ROOT))


@pytest.mark.parametrize("doc", DOC_FILES, ids=_rel)
def test_cited_paths_and_modules_exist(doc):
    missing = missing_references(doc.read_text(encoding="utf-8"), doc)
    assert not missing, f"{_rel(doc)} cites what the repository does not have:\n  " + "\n  ".join(missing)


@pytest.mark.parametrize("doc", DOC_FILES, ids=_rel)
def test_docs_have_no_worklog_phrasing(doc):
    found = worklog_phrases(doc.read_text(encoding="utf-8"))
    assert not found, f"{_rel(doc)} reads like a work log:\n  " + "\n  ".join(found)


def test_source_docstrings_and_comments_have_no_worklog_phrasing():
    found = [f"{_rel(path)} {hit}" for path in SOURCE_FILES for first, text in source_prose(path)
             for hit in worklog_phrases(text, first)]
    assert not found, "docstrings / comments that read like a work log:\n  " + "\n  ".join(found)


def test_checker_catches_missing_paths_modules_and_issue_numbers():
    doc = ROOT / "docs" / "example.md"
    bad = ("The harness, `tests/tools/no_such_harness.py:12`, is described in [the guide](no_such_page.md#top)\n"
           "and in gbptorch/no_such_module.py; see `gbptorch.models.no_such_model` and\n"
           "`gbptorch.models.gbp.model.NoSuchClass`. Fixed in issue #12, before this change.\n")
    missing = missing_references(bad, doc)
    assert any("tests/tools/no_such_harness.py" in m and m.startswith("line 1:") for m in missing), missing
    assert any("no_such_page.md" in m for m in missing), missing
    assert any("gbptorch/no_such_module.py" in m for m in missing), missing
    assert any("gbptorch.models.no_such_model" in m for m in missing), missing
    assert any("NoSuchClass" in m for m in missing), missing
    assert len(missing) == 5, missing
    hits = worklog_phrases(bad)
    assert any("issue number" in h and h.startswith("line 3:") for h in hits), hits
    assert any("before this change" in h for h in hits), hits
    assert worklog_phrases("see design.md §6, or ../shared/design/notes") and \
        len(worklog_phrases("see design.md §6, or ../shared/design/notes")) == 2


def test_checker_accepts_what_exists_and_skips_patterns():
    doc = ROOT / "docs" / "example.md"
    good = ("`tests/test_docs.py::test_checker_accepts_what_exists_and_skips_patterns`, "
            "tests/test_docs.py:10, [the GBP](gbp.md#4-outliers), [README](../README.md), "
            "`train_eval.py`, docs/gbp.md. `gbptorch.models.gbp.model.GBPModel`, `gbptorch.report`, "
            "`python -m gbptorch.report <dir>`; `gbptorch/models/gbp/`.\n"
            "Patterns and outputs: `conf/sensor/laser_*.yaml`, `tests/{a,b}.py`, `docs/<name>.md`, "
            "benchmarks/results/fuzz_campaign.json, gbptorch/..., outputs/kld/x, "
            "`git show 6c6d6dc:gbptorch/old.py`, data in ../shared/datasets or $HOME/docs/x.md.\n"
            "```bash\npython -m gbptorch.report outputs/x   # fenced: paths checked, modules not\n```\n")
    assert missing_references(good, doc) == []
    assert worklog_phrases(good) == []
    assert worklog_phrases("the data live in ../shared/datasets; the issues of a model; a run") == []
