"""The experiment table of ``docs/experiments.md`` is rebuilt from the experiments' metrics
(``benchmarks/readme_table.py``): every experiment has a row and a template, the number
format is the table's, and the rows of the fast experiments equal a fresh run's."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import readme_table as rt  # noqa: E402

from torchdnn.runner import load_all  # noqa: E402

TEXT = rt.TABLE.read_text()
#: quick at their defaults (a few seconds each on a quiet 2-core machine)
FAST = ("delay-openloop", "duffing-tracking", "chua-identification")


def test_every_experiment_has_a_row_and_a_template():
    names = set(load_all())
    assert set(rt.ROWS) == names
    rows = rt.readme_rows(TEXT)
    assert names <= set(rows), sorted(names - set(rows))
    for name, (source, _) in rt.ROWS.items():
        assert rows[name][0] == source, name


def test_the_study_pages_quote_the_table_as_it_is():
    """The study pages repeat their experiments' rows: each copy equals the table's row."""
    rows = rt.readme_rows(TEXT)
    pages = sorted((rt.TABLE.parent / "studies").glob("*.md"))
    quoted = 0
    for page in pages:
        for name, (source, shows) in rt.readme_rows(page.read_text()).items():
            assert rows.get(name) == (source, shows), f"{page.name}: row of {name}"
            quoted += 1
    assert quoted >= len(rows) - 5  # nearly every experiment appears on a study page


@pytest.mark.parametrize(("x", "spec", "text"), [
    (0.024061, "", "0.024"), (0.1706, "", "0.17"), (292.7, "int", "293"),
    (0.5671, "3", "0.567"), (1.438e-3, "", "1.4e-3"), (4.6e-7, "1", "5e-7"),
    (41714.2, "int", "41 714"), (0.062, "+.3f", "+0.062"), (-0.907, "%", "-91 %"),
    (347.3, "3", "347"), (0.0995, "", "0.10"), (0.0, "", "0"),
])
def test_numbers_print_as_in_the_table(x, spec, text):
    assert rt.fmt(x, spec) == text


def test_render_and_compare_detect_a_changed_number():
    template = 'RMS {{m["a"]}} (variant {{v["b"]["a"]|3}}, ratio x{{m["a"] / v["b"]["a"]|.1f}})'
    line = rt.render(template, {"a": 0.0241}, {"b": {"a": 0.01234}})
    assert line == "RMS 0.024 (variant 0.0123, ratio x2.0)"
    text = "| `toy` | src | RMS 0.024 |\n"
    assert rt.compare(text, {"toy": rt.row_line("toy", "src", "RMS 0.024")}) == []
    diff = rt.compare(text, {"toy": rt.row_line("toy", "src", "RMS 0.025")})
    assert len(diff) == 1 and "+| `toy` | src | RMS 0.025 |" in diff[0]
    assert rt.rewrite(text + text, {"toy": "| `toy` | src | new |"}) == \
        "| `toy` | src | new |\n" + text
    with pytest.raises(KeyError, match="no metric"):
        rt.render('{{m["missing"]}}', {}, {})


@pytest.mark.parametrize("name", FAST)
def test_fast_rows_equal_a_fresh_run(name, tmp_path):
    lines = rt.build_rows([name], tmp_path, reuse=False)
    assert rt.compare(TEXT, lines) == []


@pytest.mark.slow
def test_every_row_equals_a_fresh_run(tmp_path):
    """The whole table (long: the column, backstepping and pipeline runs)."""
    lines = rt.build_rows(list(rt.ROWS), tmp_path, reuse=False)
    assert rt.compare(TEXT, lines) == []
