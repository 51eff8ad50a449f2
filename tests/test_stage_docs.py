"""The stage reference pages (docs/stages/<stage>.md) against the code: every stage of
`station.stages.STAGES` has a page, and each page's config table (between its
``<!-- config:begin -->`` / ``<!-- config:end -->`` lines) is what `scripts/stage_docs.py`
renders from the stage's config class, option by option. An option added, removed or changed
in a config class without running the script fails here."""
from __future__ import annotations

import dataclasses
import difflib
import importlib.util
import json
import re
import shutil
import sys
import types
from pathlib import Path
from types import SimpleNamespace

import pytest

from pipeline.stage import StageConfig, option
from station.stages import STAGES

ROOT = Path(__file__).resolve().parents[1]
PAGES = ROOT / "docs" / "stages"


def _load_generator():
    spec = importlib.util.spec_from_file_location("stage_docs", ROOT / "scripts" / "stage_docs.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


gen = _load_generator()
CONFIGURED = [st for st in STAGES if st.config]


def test_every_stage_has_a_page_with_markers():
    assert CONFIGURED, "no stage of STAGES names a config class"
    for st in STAGES:
        page = PAGES / f"{st.name}.md"
        assert page.is_file(), f"stage {st.name!r} has no reference page {page.relative_to(ROOT)}"
        text = page.read_text()
        assert text.count(gen.BEGIN) == 1 and text.count(gen.END) == 1, \
            f"{page.relative_to(ROOT)}: expected one {gen.BEGIN} and one {gen.END} line"


@pytest.mark.parametrize("stage", STAGES, ids=[st.name for st in STAGES])
def test_page_table_is_what_the_code_gives(stage):
    page = PAGES / f"{stage.name}.md"
    want, have = gen.render(stage), gen.block_of(page)
    if have != want:
        diff = "\n".join(difflib.unified_diff(have.splitlines(), want.splitlines(), "page", "code", lineterm="", n=0))
        pytest.fail(f"{page.relative_to(ROOT)} is stale: run .venv/bin/python scripts/stage_docs.py\n{diff}")


# ------------------------------------------------------------ the tables read back, not rendered
def _rows(block: str) -> dict[str, dict[str, dict[str, str]]]:
    """Table heading (``[pipeline.<stage>...]``) -> option -> its cells, parsed from a page."""
    out: dict[str, dict[str, dict[str, str]]] = {}
    table = None
    for line in block.splitlines():
        m = re.match(r"^`(\[pipeline\.[\w.]+\])` \(`[\w.]+`\):$", line)
        if m:
            table = out.setdefault(m[1], {})
            continue
        m = re.match(r"^\| `(\w+)` \| `([^`]*)` \| (.*?) \| (.*?) \| (.*) \|$", line)
        if m and table is not None:
            name, typ, default, rng, desc = m.groups()
            table[name] = {"type": typ, "default": default, "range": rng, "help": desc.replace("\\|", "|")}
    return out


def _expected(cls: type, table: str, out: dict) -> dict:
    """Table heading -> option -> (default as TOML, help, min, max, choices), from the dataclass."""
    rows = out.setdefault(table, {})
    for f in dataclasses.fields(cls):
        default = f.default if f.default is not dataclasses.MISSING else f.default_factory()
        if isinstance(default, StageConfig):
            _expected(type(default), f"{table[:-1]}.{f.name}]", out)
            rows[f.name] = ("table", f.metadata["help"], None, None, None)
            continue
        value = json.dumps(list(default) if isinstance(default, tuple) else default)
        md = f.metadata
        rows[f.name] = (f"`{value}`", md["help"], md.get("min"), md.get("max"), md.get("choices"))
    return out


@pytest.mark.parametrize("stage", CONFIGURED, ids=[st.name for st in CONFIGURED])
def test_page_rows_are_the_config_fields(stage):
    """Each option of the config class (and of its nested configs) has its row on the page with
    its default, its help text and its range or choices, and the page has no other row."""
    page = PAGES / f"{stage.name}.md"
    got = _rows(gen.block_of(page))
    want = _expected(gen.config_class(stage), f"[pipeline.{stage.name}]", {})
    assert sorted(got) == sorted(want), f"{page.relative_to(ROOT)}: tables {sorted(got)}, the code has {sorted(want)}"
    for table, rows in want.items():
        assert list(got[table]) == list(rows), \
            f"{page.relative_to(ROOT)} {table}: options {list(got[table])}, the code has {list(rows)}"
        for name, (default, help_, lo, hi, choices) in rows.items():
            cell = got[table][name]
            where = f"{page.relative_to(ROOT)} {table} {name}"
            assert cell["default"] == default, f"{where}: default {cell['default']}, the code has {default}"
            assert cell["help"].startswith(" ".join(help_.split())), f"{where}: help text differs from the code's"
            for bound in (lo, hi):
                if bound is not None:
                    assert json.dumps(bound) in cell["range"], f"{where}: range {cell['range']!r} lacks {bound}"
            for c in choices or ():
                assert f"`{json.dumps(c)}`" in cell["range"], f"{where}: choices {cell['range']!r} lack {c!r}"


# ------------------------------------------------------------ the generator itself
def _fake_stage(monkeypatch, name: str, cls: type) -> SimpleNamespace:
    mod = types.ModuleType("stage_docs_fake")
    setattr(mod, cls.__name__, cls)
    monkeypatch.setitem(sys.modules, "stage_docs_fake", mod)
    return SimpleNamespace(name=name, config=f"stage_docs_fake:{cls.__name__}")


def test_a_new_option_makes_the_page_stale_and_a_rewrite_keeps_the_text(tmp_path, monkeypatch):
    docs = tmp_path / "stages"
    shutil.copytree(PAGES, docs)
    views = next(st for st in STAGES if st.name == "views")
    base = gen.config_class(views)
    grown = dataclasses.make_dataclass(
        "GrownViewsConfig", [("new_option_mm", float, option(1.5, "A new option, mm.", min=0.5, max=9.0))],
        bases=(base,))
    stage = _fake_stage(monkeypatch, "views", grown)
    assert gen.stale_pages(docs, [views]) == []
    stale = gen.stale_pages(docs, [stage])
    assert len(stale) == 1 and "views.md" in stale[0] and "stale" in stale[0]

    before = (docs / "views.md").read_text()
    changed, problems = gen.write_pages(docs, [stage])
    assert changed == [docs / "views.md"] and problems == []
    after = (docs / "views.md").read_text()
    head, tail = before.split(gen.BEGIN)[0], before.split(gen.END)[1]
    assert after.startswith(head + gen.BEGIN) and after.endswith(gen.END + tail), "text outside the markers changed"
    assert "| `new_option_mm` | `float` | `1.5` | 0.5 to 9.0 | A new option, mm. |" in after
    assert gen.stale_pages(docs, [stage]) == []
    assert gen.write_pages(docs, [stage]) == ([], [])


def test_check_names_the_stale_and_the_missing_pages(tmp_path, capsys):
    docs = tmp_path / "stages"
    shutil.copytree(PAGES, docs)
    assert gen.main(["--check", "--docs", str(docs)]) == 0
    page = docs / "measure.md"
    text = page.read_text()
    row = next(line for line in text.splitlines() if line.startswith("| `workers` |"))
    page.write_text(text.replace(row + "\n", ""))      # an option without its row
    (docs / "views.md").write_text("# views\n\nno markers\n")
    (docs / "model.md").unlink()
    capsys.readouterr()
    assert gen.main(["--check", "--docs", str(docs)]) == 1
    err = capsys.readouterr().err
    assert "measure.md: stale" in err and "views.md: expected one" in err and "model.md: missing" in err
    assert "reconstruct.md" not in err
    assert page.read_text() != text, "--check must not write"
