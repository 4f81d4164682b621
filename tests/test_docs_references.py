"""The repository's text points only at things that exist, and names nothing of one
particular workplace or machine.

* Every ``*.md`` note that a Python file (docstring, comment, string) names resolves to a
  file of the repository (e.g. ``docs/theory/backstepping.md``, ``datasets/README.md``),
  except the names of files the code itself writes (:data:`WRITTEN`).
* Every ``docs/...`` path named anywhere exists, and so does every path of the code,
  tests and benchmarks (``torchdnn/...``, ``tests/...``, ``benchmarks/...``) and every
  recipe or config file (``datasets/*.yaml``, ``training/**/*.yaml``) the text names.
* Every relative link of the README and of the documentation pages resolves, and so does
  its ``#anchor`` when it points into a Markdown page.
* No text names an issue number, a tool of the workplace the code was written in, or a
  path of one machine (:data:`FORBIDDEN`).
"""

from __future__ import annotations

import importlib
import re
import unicodedata
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
THIS = Path(__file__).resolve()

#: Markdown files the code writes (output names, not notes)
WRITTEN = {"sweep.md"}

#: (name, pattern) of what must not appear in the repository's text
FORBIDDEN: list[tuple[str, re.Pattern[str]]] = [
    ("issue number", re.compile(r"\bissues?[\s_#-]*\d+", re.I)),
    ("workplace tool", re.compile(r"\bfarm-(?:studio|bench)\b", re.I)),
    ("workplace tool", re.compile(r"`duplicates`|\bduplicates\s+(?:tool|command|report)\b", re.I)),
    ("workplace tool", re.compile(r"\bthe\s+`?issues`?\s+(?:command|tool)\b", re.I)),
    ("workplace role", re.compile(r"\bhelpers?\s+(?:session|branch|worktree)s?\b", re.I)),
    ("workplace role", re.compile(r"\b(?:this|helper|work)\s+session\b", re.I)),
    ("workplace role", re.compile(r"\bthe\s+lead\b(?!\s+(?:time|compensator|term|angle))", re.I)),
    ("workplace process", re.compile(r"\bthe\s+stop\s+before\b", re.I)),
    ("workplace process", re.compile(r"\bstop\s+\d+\b(?!\s*(?:s|ms|min|steps?|%))", re.I)),
    ("workplace process", re.compile(r"\bdone[- ](?:when|criterion)\b", re.I)),
    ("machine path", re.compile(r"(?<![\w.~])/work/|/tmp/head\b|\bwheelhouse\b")),
    ("machine path", re.compile(r"\bmetrics/(?:before|final)\b|\.\./shared/")),
]

MD_NOTE = re.compile(r"(?<![\w/.-])([\w.-][\w./-]*\.md)\b")
DOCS_PATH = re.compile(r"(?<![\w/.-])(docs/[\w./-]*[\w/])")
REPO_PATH = re.compile(r"(?<![\w/.~-])((?:torchdnn|tests|benchmarks)/[\w./-]*\w"
                       r"|(?:datasets|training)/[\w./-]*\.(?:ya?ml|py|md))\b")
MD_LINK = re.compile(r"!?\[[^\]]*\]\(\s*([^)\s]+)(?:\s+\"[^\"]*\")?\s*\)")
FENCE = re.compile(r"^```.*?^```", re.S | re.M)


def _files(patterns: tuple[str, ...]) -> list[Path]:
    out: set[Path] = set()
    for pattern in patterns:
        out.update(p for p in ROOT.glob(pattern) if p.is_file() and p.resolve() != THIS)
    skip = ("site", ".venv", "runs", "build", "dist", ".git")
    return sorted(p for p in out
                  if not any(part in skip or part.endswith(".egg-info")
                             for part in p.relative_to(ROOT).parts[:-1]))


PY = _files(("torchdnn/**/*.py", "tests/**/*.py", "benchmarks/**/*.py", "training/**/*.py"))
PAGES = _files(("README.md", "docs/**/*.md", "datasets/**/*.md"))
TEXT = PY + PAGES + _files(("mkdocs.yml", "pyproject.toml", ".ci/*", "datasets/**/*.yaml",
                            "training/**/*.yaml", ".gitignore"))


def _placeholder(name: str) -> bool:
    """``docs/tutorials/NAME.py``, ``training/configs/X.yaml``: a name to fill in."""
    return any(re.fullmatch(r"[A-Z][A-Z0-9_]*", part.split(".")[0]) for part in name.split("/"))


def _rel(path: Path) -> str:
    return str(path.relative_to(ROOT))


def slug(heading: str) -> str:
    """The anchor MkDocs (Python-Markdown's ``toc``) gives a heading."""
    text = re.sub(r"`|\*\*|\[|\]\([^)]*\)", "", heading)
    text = unicodedata.normalize("NFKD", text).encode("ascii", "ignore").decode()
    text = re.sub(r"[^\w\s-]", "", text).strip().lower()
    return re.sub(r"[-\s]+", "-", text)


def anchors(page: Path) -> set[str]:
    text = FENCE.sub("", page.read_text())
    return {slug(m.group(1)) for m in re.finditer(r"^#{1,6}\s+(.*?)\s*#*\s*$", text, re.M)}


def forbidden_hits(text: str) -> list[str]:
    """``"name: match"`` for every forbidden pattern found in ``text``."""
    return [f"{name}: {m.group(0)!r}" for name, pat in FORBIDDEN for m in pat.finditer(text)]


def test_the_checks_see_files():
    assert len(PY) > 50 and (ROOT / "README.md") in PAGES
    assert any(_rel(p).startswith("docs/theory/") for p in PAGES)


def test_md_notes_named_by_the_code_exist():
    bad = []
    for path in PY:
        for n, line in enumerate(path.read_text().splitlines(), 1):
            for name in MD_NOTE.findall(line):
                if name not in WRITTEN and not (ROOT / name).is_file():
                    bad.append(f"{_rel(path)}:{n}: {name}")
    assert not bad, "dangling note references:\n" + "\n".join(bad)


def test_docs_paths_exist():
    bad = []
    for path in TEXT:
        for n, line in enumerate(path.read_text().splitlines(), 1):
            for name in DOCS_PATH.findall(line):
                if not _placeholder(name) and not (ROOT / name).exists():
                    bad.append(f"{_rel(path)}:{n}: {name}")
    assert not bad, "paths into docs/ that do not exist:\n" + "\n".join(bad)


def test_repository_paths_exist():
    bad = []
    for path in TEXT:
        for n, line in enumerate(path.read_text().splitlines(), 1):
            for name in REPO_PATH.findall(line):
                if not _placeholder(name) and not (ROOT / name).exists():
                    bad.append(f"{_rel(path)}:{n}: {name}")
    assert not bad, "paths that do not exist:\n" + "\n".join(bad)


def test_relative_links_resolve():
    bad = []
    for page in PAGES:
        text = FENCE.sub("", page.read_text())
        text = re.sub(r"`[^`\n]*`", "", text)  # code spans are not links
        for target in MD_LINK.findall(text):
            if re.match(r"[a-z][a-z0-9+.-]*:", target, re.I):
                continue  # http:, https:, mailto:
            file, _, anchor = target.partition("#")
            dest = (page.parent / file).resolve() if file else page
            if not dest.exists():
                bad.append(f"{_rel(page)}: {target} (no such file)")
            elif anchor and dest.suffix == ".md" and anchor not in anchors(dest):
                bad.append(f"{_rel(page)}: {target} (no such heading)")
    assert not bad, "broken links:\n" + "\n".join(bad)


def test_no_workplace_names_or_machine_paths():
    bad = []
    for path in TEXT:
        for n, line in enumerate(path.read_text().splitlines(), 1):
            bad += [f"{_rel(path)}:{n}: {hit}" for hit in forbidden_hits(line)]
    assert not bad, "workplace-specific text:\n" + "\n".join(bad)


@pytest.mark.parametrize("text", [
    "57 s before issue 22", "see issue-22 notes", "Issues 21 and 23", "issue #5",
    "farm-bench -n 3", "run `duplicates` on it", "ask the lead", "a helper session",
    "at the stop before", "stop 30", "/work/metrics/before/x",
    "pip install --find-links wheelhouse", "Done-when of the task",
])
def test_forbidden_patterns_catch(text):
    assert forbidden_hits(text), text


@pytest.mark.parametrize("text", [
    "a GitHub issue about the solver is open", "this issue needs care", "a helper function",
    "duplicates refused", "the lead time of the filter", "the step stops at t = 2 s",
    "lead compensator", "a training run", "~/work/data", "the session of TensorBoard",
    "a solve that may stop before its first iteration", "stop 5 s later",
])
def test_forbidden_patterns_spare_ordinary_text(text):
    assert not forbidden_hits(text), forbidden_hits(text)


def test_path_patterns():
    assert REPO_PATH.findall("see tests/test_sim.py and `torchdnn/sim/loop.py:ClosedLoop`, "
                             "datasets/van_der_pol.yaml, datasets/generated/x") == [
        "tests/test_sim.py", "torchdnn/sim/loop.py", "datasets/van_der_pol.yaml"]
    assert _placeholder("training/configs/X.yaml") and not _placeholder("tests/test_sim.py")


def test_md_note_pattern_and_slugs():
    assert MD_NOTE.findall("see ``backstepping.md`` and docs/theory/riccati.md.") == [
        "backstepping.md", "docs/theory/riccati.md"]
    assert slug("Threads and a busy machine") == "threads-and-a-busy-machine"
    assert slug("The distillation column's right-hand side") == \
        "the-distillation-columns-right-hand-side"
    assert slug("Direct linearisation and compensation (book ch. 6)") == \
        "direct-linearisation-and-compensation-book-ch-6"


DOTTED = re.compile(r"\btorchdnn(?:\.[A-Za-z_]\w*)+")
FILE_SUFFIXES = {"md", "json", "yaml", "yml", "py", "pt", "pt2", "onnx", "npz", "csv"}


def _resolves(name: str) -> bool:
    """``torchdnn.a.b.C`` imports as a module path followed by attributes."""
    parts = name.split(".")
    for i in range(len(parts), 0, -1):
        try:
            obj = importlib.import_module(".".join(parts[:i]))
        except ModuleNotFoundError:
            continue
        try:
            for attr in parts[i:]:
                obj = getattr(obj, attr)
        except AttributeError:
            return False
        return True
    return False


def test_dotted_names_in_the_docs_resolve():
    """Every ``torchdnn.x.y`` the README or a docs page names (``::: torchdnn.x``
    directives included) is an importable module or attribute."""
    bad = []
    for path in [ROOT / "README.md", *sorted((ROOT / "docs").rglob("*.md"))]:
        for n, line in enumerate(path.read_text().splitlines(), 1):
            for m in DOTTED.finditer(line):
                name = m.group(0)
                if name.rsplit(".", 1)[-1] in FILE_SUFFIXES or _resolves(name):
                    continue
                bad.append(f"{path.relative_to(ROOT)}:{n}: {name}")
    assert not bad, "names that do not resolve:\n" + "\n".join(bad)


def test_dotted_name_check_can_fail():
    assert _resolves("torchdnn.sim.simulate") and _resolves("torchdnn.plants.Lorenz")
    assert not _resolves("torchdnn.control.robot") and not _resolves("torchdnn.sim.nothing")
