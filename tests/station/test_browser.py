"""The dashboard in a real browser (Debian's chromium driven by Playwright): type a SKU, press
Enter, watch the job reach done, open it, see the 3D preview and the views.

Set STATION_SCREENSHOT=1 to save the screenshot as docs/dashboard.png (else in the test's tmp)."""
from __future__ import annotations

import os
import shutil
from pathlib import Path

import pytest
from playwright import sync_api

CHROMIUM = "/usr/bin/chromium"
ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking", "--no-first-run",
        "--disable-component-update", "--disable-sync", "--use-angle=swiftshader", "--enable-unsafe-swiftshader"]

pytestmark = pytest.mark.timeout(300)


def require_chromium() -> None:
    """Fails (never skips) the browser tests when Debian's chromium, which set-up installs, is missing."""
    if not Path(CHROMIUM).exists():
        pytest.fail(f"{CHROMIUM} is missing: the dashboard's browser tests drive Debian's chromium, which "
                    "scripts/setup.sh installs when run as root (apt-get install chromium)", pytrace=False)


def setup_module() -> None:
    require_chromium()


REAL = bool(os.environ.get("STATION_SCREENSHOT"))


@pytest.fixture
def server(tmp_path, product_mesh):
    from tests.station.conftest import Station, make_settings, served

    if REAL:
        # the picture for the README: the whole real pipeline on a catalog product
        settings = make_settings(tmp_path, product_mesh, stages="station.stages:STAGES",
                                 sim={"preset": "ci", "width": 320, "height": 240, "product": "040101", "truth": True},
                                 pipeline={"reconstruct": {"voxel_mm": 1.0}})
    else:
        settings = make_settings(tmp_path, product_mesh)
    station = Station(settings)
    try:
        with served(station.app) as url:
            station.start_worker()
            yield url, station
    finally:
        station.close()


def test_dashboard_capture_to_done_and_job_page(server, tmp_path):
    url, station = server
    errors: list[str] = []
    with sync_api.sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=CHROMIUM, args=ARGS, headless=True)
        try:
            page = browser.new_page(viewport={"width": 1400, "height": 1000})
            page.on("pageerror", lambda e: errors.append(str(e)))
            page.goto(url + "/")
            sku = page.locator("#sku")
            assert sku.evaluate("el => el === document.activeElement")      # a scanner can type straight in
            sku.type("BR-4711")
            sku.press("Enter")
            row = page.locator("#jobs tbody tr", has_text="BR-4711")
            row.wait_for(timeout=10_000)
            final = "done" if not REAL else "done'], #jobs tbody tr:has-text('BR-4711') [data-state='needs_review"
            page.locator(f"#jobs tbody tr:has-text('BR-4711') [data-state='{final}']").wait_for(timeout=200_000)
            for dev in ("trigger box", "light controller", "turntable"):
                assert page.locator(f"#devices li[data-device='{dev}'][data-ok='1']").count() == 1
            page.screenshot(path=str(tmp_path / "dashboard-queue.png"))
            row.locator("a").first.click()
            page.wait_for_url("**/jobs/*")
            page.locator("#j-state[data-state='done'], #j-state[data-state='needs_review']").wait_for(timeout=10_000)
            page.locator("#viewer-canvas[data-loaded='1']").wait_for(timeout=30_000)
            assert page.locator("#views figure img").count() == 6
            page.wait_for_function("() => [...document.querySelectorAll('#views img')].every(i => i.naturalWidth > 0)",
                                   timeout=10_000)
            assert page.locator("#images figure").count() == 25
            if not REAL:
                assert page.locator("#archetype").inner_text().startswith("040101")
                assert page.locator("#params input[name='width_0']").input_value() == "80"
            else:
                assert page.locator("#params input").count() > 0
            box = page.locator("#viewer-canvas").bounding_box()
            assert box["width"] > 300 and box["height"] > 300
            # the model is drawn: the canvas is not one flat colour
            spread = page.evaluate("""() => { const c = document.getElementById('viewer-canvas');
                const g = document.createElement('canvas'); g.width = 64; g.height = 64;
                const x = g.getContext('2d'); x.drawImage(c, 0, 0, 64, 64);
                const d = x.getImageData(0, 0, 64, 64).data; let lo = 255, hi = 0;
                for (let i = 0; i < d.length; i += 4) { lo = Math.min(lo, d[i]); hi = Math.max(hi, d[i]); }
                return hi - lo; }""")
            assert spread > 40, spread
            shot = tmp_path / "dashboard.png"
            page.screenshot(path=str(shot), full_page=False)
            assert shot.stat().st_size > 10_000
            if os.environ.get("STATION_SCREENSHOT"):
                docs = Path(__file__).resolve().parents[2] / "docs"
                docs.mkdir(exist_ok=True)
                shutil.copy(shot, docs / "dashboard.png")
                shutil.copy(tmp_path / "dashboard-queue.png", docs / "dashboard-queue.png")
        finally:
            browser.close()
    assert errors == []
