"""The job page's 3D preview in a real browser (Debian's chromium driven by Playwright): the
textured model where the texture stage made one (its red label drawn), the grey model once the
textured GLB is gone; the textured downloads listed."""
from __future__ import annotations

import json
from pathlib import Path

import pytest
from playwright import sync_api

from tests.station.test_browser import ARGS, CHROMIUM, require_chromium
from tests.station.test_texture_downloads import _compose, _textured_job

pytestmark = pytest.mark.timeout(300)

#: The share of the canvas's pixels that are the label's red.
RED_SHARE = """() => { const c = document.getElementById('viewer-canvas');
    const g = document.createElement('canvas'); g.width = 64; g.height = 64;
    const x = g.getContext('2d'); x.drawImage(c, 0, 0, 64, 64);
    const d = x.getImageData(0, 0, 64, 64).data; let red = 0;
    for (let i = 0; i < d.length; i += 4) if (d[i] > d[i + 1] + 60 && d[i] > d[i + 2] + 60) red++;
    return red / (64 * 64); }"""


def setup_module() -> None:
    require_chromium()


def test_the_preview_shows_the_textured_model_else_the_grey_one(station, tmp_path):
    from tests.station.conftest import served

    job = station.store.create_job("TEX-1", "bottle", "upload", "", str(station.settings.jobs_dir.resolve()))
    folder = Path(job.folder)
    folder.mkdir(parents=True)
    _textured_job(folder)
    _compose(folder)
    station.store.update(job.id, state="done", next_stage=None)
    errors: list[str] = []
    with served(station.app) as url, sync_api.sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=CHROMIUM, args=ARGS, headless=True)
        try:
            page = browser.new_page(viewport={"width": 1200, "height": 900})
            page.on("pageerror", lambda e: errors.append(str(e)))
            page.goto(f"{url}/jobs/{job.id}")
            page.locator("#viewer-canvas[data-loaded='1'][data-kind='textured_glb']").wait_for(timeout=30_000)
            for kind in ("textured_glb", "usdz", "textured_obj", "cage_usd"):
                assert page.locator(f"#downloads a[data-kind='{kind}']").count() == 1, kind
            page.wait_for_timeout(300)                          # a few frames drawn
            assert page.evaluate(RED_SHARE) > 0.02
            page.locator("#viewer").screenshot(path=str(tmp_path / "textured.png"))
            # the textured GLB gone: the report no longer names it and the page shows the grey model
            (folder / "texture" / "model_textured.glb").unlink()
            rep = _compose(folder)
            assert "textured_glb" not in rep["outputs"]
            page.reload()
            page.locator("#viewer-canvas[data-loaded='1'][data-kind='glb']").wait_for(timeout=30_000)
            page.wait_for_timeout(300)
            assert page.evaluate(RED_SHARE) < 0.001
            page.locator("#viewer").screenshot(path=str(tmp_path / "grey.png"))
            assert page.locator("#downloads a[data-kind='textured_glb']").count() == 0
            assert json.loads((folder / "report.json").read_text())["outputs"]["glb"] == "model/model.glb"
        finally:
            browser.close()
    assert errors == []
