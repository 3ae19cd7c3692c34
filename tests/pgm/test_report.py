"""pgm.report: generated sections between marker comments, replaced atomically."""

import pytest

from pgm.errors import DataError, FileFormatError
from pgm.report import begin_marker, end_marker, read_section, replace_section, replace_section_text


PAGE = """# Results

Typed by hand, before.

<!-- benchmarks:begin -->
old table
<!-- benchmarks:end -->

Typed by hand, between.

<!-- demo:begin -->
old demo
<!-- demo:end -->
Typed by hand, after.
"""


def test_replacing_one_section_keeps_everything_else_byte_for_byte(tmp_path):
    page = tmp_path / "results.md"
    page.write_text(PAGE)
    replace_section(page, "benchmarks", "| a | b |\n|---|---|\n| 1 | 2 |\n")
    new = page.read_text()
    assert read_section(page, "benchmarks") == "| a | b |\n|---|---|\n| 1 | 2 |"
    assert read_section(page, "demo") == "old demo"
    # outside the replaced section nothing changed
    i, j = PAGE.index(begin_marker("benchmarks")), PAGE.index(end_marker("benchmarks"))
    k, m = new.index(begin_marker("benchmarks")), new.index(end_marker("benchmarks"))
    assert new[:k] == PAGE[:i]
    assert new[m:] == PAGE[j:]
    assert "old table" not in new


def test_replacing_twice_is_idempotent(tmp_path):
    page = tmp_path / "results.md"
    page.write_text(PAGE)
    replace_section(page, "demo", "new demo")
    once = page.read_text()
    replace_section(page, "demo", "new demo")
    assert page.read_text() == once


def test_missing_page_and_missing_section_are_created(tmp_path):
    page = tmp_path / "sub" / "new.md"
    replace_section(page, "benchmarks", "body", title="Results")
    text = page.read_text()
    assert text.startswith("# Results\n")
    assert read_section(page, "benchmarks") == "body"
    replace_section(page, "demo", "demo body")
    assert read_section(page, "benchmarks") == "body"
    assert read_section(page, "demo") == "demo body"
    assert read_section(page, "nothing") is None
    assert read_section(tmp_path / "absent.md", "demo") is None


def test_no_temporary_files_are_left_behind(tmp_path):
    page = tmp_path / "results.md"
    page.write_text(PAGE)
    replace_section(page, "benchmarks", "x")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["results.md"]


@pytest.mark.parametrize("text", [
    PAGE.replace("<!-- benchmarks:end -->", ""),                            # begin without end
    PAGE + "<!-- benchmarks:begin -->\n",                                   # two begins
    "<!-- benchmarks:end -->\nx\n<!-- benchmarks:begin -->\n",             # out of order
])
def test_broken_markers_name_the_file_and_leave_it_unchanged(tmp_path, text):
    page = tmp_path / "results.md"
    page.write_text(text)
    with pytest.raises(FileFormatError, match="results.md.*benchmarks"):
        replace_section(page, "benchmarks", "new")
    assert page.read_text() == text


def test_bad_names_and_bodies_are_refused():
    with pytest.raises(DataError, match="section name"):
        replace_section_text("", "two words", "x")
    with pytest.raises(DataError, match="marker"):
        replace_section_text("", "demo", "<!-- demo:end -->")


def test_a_directory_is_not_overwritten(tmp_path):
    with pytest.raises(FileFormatError, match="regular file"):
        replace_section(tmp_path, "demo", "x")


def test_demo_section_lists_each_stage_and_its_scalar_figures():
    from pgm.report import demo_section

    summary = {"stages": [
        {"title": "Stage A", "seconds": 1.5, "figures": ["a.png"],
         "results": {"f1": 0.93612, "k": 3, "ok": True, "name": "letters", "per_demo": [1, 2], "nested": {"x": 1}}},
        {"title": "Stage B", "seconds": 0.2, "figures": [], "results": {"text": "line one\nline two"}},
    ]}
    body = demo_section(summary)
    assert "### Stage A" in body and "### Stage B" in body
    assert "| f1 | 0.9361 |" in body and "| k | 3 |" in body and "| ok | true |" in body and "| name | letters |" in body
    assert "| per_demo | 1 / 2 |" in body and "| nested x | 1 |" in body and "line one" not in body
    assert body.index("### Stage A") < body.index("### Stage B")


def test_demo_section_escapes_pipes_in_names_and_values():
    from pgm.report import demo_section

    body = demo_section({"stages": [{"title": "S", "seconds": 1, "figures": [],
                                     "results": {"max |p - q|": 0.5, "pair": "a|b"}}]})
    assert "| max \\|p - q\\| | 0.5 |" in body and "| pair | a\\|b |" in body
