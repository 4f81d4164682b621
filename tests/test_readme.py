"""Every ```python block of the README and of the documentation pages (docs/**/*.md) runs
as is (examples must not rot). Identical blocks run once."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
PAGES = [README, *sorted((ROOT / "docs").rglob("*.md"))]


def _blocks() -> list[tuple[str, str]]:
    seen, out = set(), []
    for page in PAGES:
        for code in re.findall(r"```python\n(.*?)```", page.read_text(), flags=re.S):
            if code not in seen:
                seen.add(code)
                out.append((str(page.relative_to(ROOT)), code))
    return out


BLOCKS = _blocks()


def test_readme_has_an_example():
    assert re.findall(r"```python\n(.*?)```", README.read_text(), flags=re.S)


@pytest.mark.parametrize(("page", "code"), BLOCKS,
                         ids=[f"{p}:{i}" for i, (p, _) in enumerate(BLOCKS)])
def test_block_runs(page, code, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    exec(compile(code, str(ROOT / page), "exec"), {"__name__": "__docs__"})
