"""docs/classifier.md: its generated part is the template filled in from the shipped models' manifest,
and generating it again keeps the sections written by hand around it."""
import json
import shutil
from pathlib import Path

import pytest

from pipeline.classify.runtime import MODELS_DIR
from training import doc_template, report

DOCS = Path(__file__).resolve().parents[2] / "docs"


def test_classifier_doc_is_what_the_shipped_manifest_gives():
    """Regenerating the page from the shipped manifest (no training) changes nothing: the tables and
    figures come from the manifest and the held-out results, the prose from the template, and the
    hand-written sections after the generated block stay (`python -m training.report` rewrites it)."""
    page = (DOCS / report.REPORT).read_text()
    assert report.shipped_report(DOCS) == page
    assert page.startswith(report.BEGIN_MARKER + "\n# The classifier cascade\n")
    hand = page[page.index(report.END_MARKER):]
    assert "## Through the rig" in hand and "## Reproduction check" in hand
    man = json.loads((MODELS_DIR / "MANIFEST.json").read_text())
    assert f"| six-digit code | {100 * man['heldout']['code'][2]:.1f}% " in page


def test_generating_again_keeps_the_hand_written_sections(tmp_path):
    shutil.copytree(DOCS / report.FIG_DIR, tmp_path / report.FIG_DIR,
                    ignore=shutil.ignore_patterns("*.png", "benchmark.md", "rig.md", "section-cue.md"))
    path = tmp_path / report.REPORT
    assert report.main(["--docs", str(tmp_path)]) == 0  # no page yet: the generated block alone
    fresh = path.read_text()
    assert fresh.startswith(report.BEGIN_MARKER) and fresh.endswith(report.END_MARKER + "\n")
    path.write_text("Written before.\n" + fresh + "\n## Notes\n\nWritten by hand.\n")
    man = json.loads((MODELS_DIR / "MANIFEST.json").read_text())
    held = {k: v for k, v in man["heldout"].items() if k not in ("data_seed", "network_ms_per_product")}
    report.write_report(path, man, {"metrics": held}, {}, report.FIG_DIR, {"Extra": "more"})
    text = path.read_text()
    assert text.startswith("Written before.\n" + report.BEGIN_MARKER)
    assert text.endswith(report.END_MARKER + "\n\n## Notes\n\nWritten by hand.\n")
    assert "## Extra\n\nmore\n\n" + report.END_MARKER in text and "![code]" not in text
    assert report.main(["--docs", str(tmp_path), "--check"]) == 1
    assert report.main(["--docs", str(tmp_path)]) == 0 and report.main(["--docs", str(tmp_path), "--check"]) == 0
    path.write_text(path.read_text().replace(report.END_MARKER, "(marker lost)"))
    with pytest.raises(ValueError, match="BEGIN marker .* without its partner"):
        report.shipped_report(tmp_path)


def test_template_sections_values_and_whole_lines():
    t = "a {{x}}{{#on}}, on{{/on}}{{^on}}, off{{/on}}\n{{! a note }}\n{{#block}}\nline {{y}}\n{{/block}}\nend\n"
    assert doc_template.render(t, {"x": 1, "on": True, "block": True, "y": "two"}) == "a 1, on\nline two\nend\n"
    assert doc_template.render(t, {"x": 1, "on": False, "block": False}) == "a 1, off\nend\n"
    assert doc_template.render("{{#a}}A{{#b}}B{{/b}}{{/a}}", {"a": 1, "b": 0}) == "A"
    with pytest.raises(doc_template.TemplateError, match="does not give"):
        doc_template.render("{{missing}}", {})
    with pytest.raises(doc_template.TemplateError, match="no partner"):
        doc_template.render("{{#open}} never closed", {"open": True})


def test_merge_keeps_what_lies_outside_the_markers():
    begin, end = doc_template.BEGIN + " -->", doc_template.END + " -->"
    assert doc_template.merge_generated(None, "new\n", begin, end) == f"{begin}\nnew\n{end}\n"
    assert doc_template.merge_generated("old page\n", "new\n", begin, end) == f"{begin}\nnew\n{end}\n"
    page = f"top\n{begin}\nold\n{end}\nbottom\n"
    assert doc_template.merge_generated(page, "new\n", begin, end) == f"top\n{begin}\nnew\n{end}\nbottom\n"
    with pytest.raises(ValueError, match="END marker .* before its BEGIN"):
        doc_template.merge_generated(f"{end}\n{begin}\n", "new\n", begin, end)
