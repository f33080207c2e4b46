"""bench/report.py: each benchmark script's output replaces its own section of docs/benchmarks.md."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "bench"))
import report  # noqa: E402

DOC = """# Benchmarks

Prose that stays.

<!-- bench:speed begin -->
old speed table
<!-- bench:speed end -->

More prose.

<!-- bench:accuracy begin -->
old accuracy table
<!-- bench:accuracy end -->
"""


def test_replace_section_touches_only_its_section():
    new = report.replace_section(DOC, "speed", "| a | b |\n|---|---|\n| 1 | 2 |\n")
    assert "old speed table" not in new and "| 1 | 2 |" in new
    assert "old accuracy table" in new and "Prose that stays." in new and "More prose." in new
    assert new.index("| 1 | 2 |") < new.index("More prose.")
    assert report.replace_section(new, "speed", "| a | b |\n|---|---|\n| 1 | 2 |") == new  # idempotent


def test_missing_section_is_appended_and_duplicates_refused():
    new = report.replace_section(DOC, "scaling", "rows")
    assert new.startswith(DOC.rstrip("\n")) and new.endswith("<!-- bench:scaling begin -->\nrows\n<!-- bench:scaling end -->\n")
    with pytest.raises(ValueError, match="more than once"):
        report.replace_section(DOC + DOC, "speed", "x")
    with pytest.raises(ValueError, match="section name"):
        report.replace_section(DOC, "Speed -->", "x")


def test_published_writes_the_output_with_its_host_on_success(tmp_path, monkeypatch, capsys):
    doc = tmp_path / "benchmarks.md"
    doc.write_text(DOC)
    monkeypatch.setattr(report, "DOCUMENT", doc)
    monkeypatch.delenv("HDRCAP_BENCH_NO_DOC", raising=False)
    with report.published("speed", command="python bench/run.py"):
        print("| merge | 170 |")
    text = doc.read_text()
    assert "| merge | 170 |" in capsys.readouterr().out  # still printed
    section = text[text.index("<!-- bench:speed begin -->"):text.index("<!-- bench:speed end -->")]
    assert "`python bench/run.py` on " in section and " UTC." in section and "| merge | 170 |" in section
    assert "old speed table" not in text and "old accuracy table" in text
    assert not list(tmp_path.glob(".*tmp*"))


@pytest.mark.parametrize("failure", [SystemExit(1), RuntimeError("boom")])
def test_failed_run_leaves_the_document_unchanged(tmp_path, monkeypatch, failure):
    doc = tmp_path / "benchmarks.md"
    doc.write_text(DOC)
    monkeypatch.setattr(report, "DOCUMENT", doc)
    with pytest.raises(type(failure)):
        with report.published("speed", command="x"):
            print("half a table")
            raise failure
    assert doc.read_text() == DOC
    assert sys.stdout is not None and not isinstance(sys.stdout, report._Tee)


def test_no_doc_switch_keeps_the_document(tmp_path, monkeypatch):
    doc = tmp_path / "benchmarks.md"
    doc.write_text(DOC)
    monkeypatch.setattr(report, "DOCUMENT", doc)
    monkeypatch.setenv("HDRCAP_BENCH_NO_DOC", "1")
    with report.published("speed", command="x"):
        print("a quick try")
    assert doc.read_text() == DOC
