"""What the job and queue pages say is true, in a real browser (Debian's chromium driven by
Playwright): out-of-range values flagged and never blocking a re-model, the preview and the
form after a re-model, overlays in the view's own pixels, why a job needs review and its
candidates, the actions a job's state allows, and the queue's stage, progress, time, long SKUs
and reasons."""
from __future__ import annotations

import json
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
from playwright import sync_api

from tests.station.reviewstages import make_job, review_settings
from tests.station.test_browser import ARGS, CHROMIUM, require_chromium

pytestmark = pytest.mark.timeout(120)


def setup_module() -> None:
    require_chromium()

OUT_OF_RANGE = {"height": 400.0, "squareness": 6.0, "width_0": 80.0, "depth_0": 10.0}


@pytest.fixture(scope="module")
def browser():
    with sync_api.sync_playwright() as pw:
        b = pw.chromium.launch(executable_path=CHROMIUM, args=ARGS, headless=True)
        yield b
        b.close()


@pytest.fixture
def server(tmp_path, product_mesh, monkeypatch):
    from tests.station.conftest import Station, served

    for var in ("STATION_TOKEN", "STATION_HOST", "STATION_DATA_DIR", "STATION_DATABASE_URL"):
        monkeypatch.delenv(var, raising=False)
    station = Station(review_settings(tmp_path, product_mesh))
    try:
        with served(station.app) as url:
            yield url, station
    finally:
        station.close()


@pytest.fixture
def page(browser):
    ctx = browser.new_context(viewport={"width": 1400, "height": 1000})
    p = ctx.new_page()
    p.errors = []
    p.on("pageerror", lambda e: p.errors.append(str(e)))
    yield p
    ctx.close()
    assert p.errors == []


def _open_job(page, url: str, jid: int) -> None:
    page.goto(f"{url}/jobs/{jid}")
    page.wait_for_function("() => document.querySelector('#ov-archetype').placeholder !== 'code' || "
                           "document.querySelector('#archetype').textContent === 'not catalogable'", timeout=10_000)


def test_out_of_range_values_are_flagged_and_never_block_a_remodel(server, page):
    url, station = server
    job = make_job(station, measured=OUT_OF_RANGE)
    station.start_worker("process")
    _open_job(page, url, job["id"])
    height = page.locator("#params tr[data-param='height']")
    assert "out-of-range" in height.get_attribute("class")
    assert "outside 60–320 mm" in height.locator("td.note").inner_text()
    assert "outside 14–150 mm" in page.locator("#params tr[data-param='depth_0'] td.note").inner_text()
    assert "out-of-range" not in (page.locator("#params tr[data-param='width_0']").get_attribute("class") or "")
    assert page.locator("#params input[min], #params input[max]").count() == 0
    assert page.locator("#params input[name='height']").input_value() == "400"        # shown as measured
    page.locator("#params input[name='width_0']").fill("90")
    with page.expect_request(lambda r: r.url.endswith(f"/jobs/{job['id']}/override") and r.method == "POST",
                             timeout=5_000) as req:
        page.locator("#remodel").click()
    assert json.loads(req.value.post_data) == {"archetype": None, "parameters": {"width_0": 90}}
    page.locator("#params tr[data-param='width_0'].src-operator").wait_for(timeout=20_000)
    assert page.locator("#params input[name='width_0']").input_value() == "90"
    assert "set by the operator; measured 80" in page.locator("#params tr[data-param='width_0'] td.note").inner_text()
    # the server decides: a value it refuses is said next to the form
    page.locator("#params input[name='squareness']").fill("9")
    page.locator("#remodel").click()
    page.locator("#params-msg:has-text('squareness')").wait_for(timeout=5_000)
    assert "out of range" in page.locator("#params-msg").inner_text()


def _dims(page) -> list[float]:
    return [float(v) for v in page.locator("#viewer-dims").get_attribute("data-mm").split(",")]


def test_a_remodel_reloads_the_preview_and_the_form_and_can_be_cleared(server, page):
    url, station = server
    job = make_job(station)                     # 040101 at its defaults: 70 x 45 x 190 mm
    station.start_worker("process")
    _open_job(page, url, job["id"])
    canvas = page.locator("#viewer-canvas")
    page.locator("#viewer-canvas[data-loaded='1']").wait_for(timeout=30_000)
    first = canvas.get_attribute("data-version")
    assert _dims(page) == pytest.approx([70, 45, 190], abs=0.5)
    assert "70.0 × 45.0 × 190.0 mm" in page.locator("#viewer-dims").inner_text()
    assert page.locator("#clear-override").is_hidden()
    page.locator("#params input[name='height']").fill("150")
    page.locator("#remodel").click()
    page.wait_for_function(f"""() => {{ const c = document.getElementById('viewer-canvas');
        return c.dataset.loaded === '1' && c.dataset.version && c.dataset.version !== {json.dumps(first)}; }}""",
                           timeout=30_000)
    assert _dims(page) == pytest.approx([70, 45, 150], abs=0.5)
    assert page.locator("#viewer-msg").inner_text() == ""
    assert page.locator("#params input[name='height']").input_value() == "150"
    assert "src-operator" in page.locator("#params tr[data-param='height']").get_attribute("class")
    second = canvas.get_attribute("data-version")
    page.locator("#clear-override").click()
    page.wait_for_function(f"""() => {{ const c = document.getElementById('viewer-canvas');
        return c.dataset.loaded === '1' && c.dataset.version && c.dataset.version !== {json.dumps(second)}; }}""",
                           timeout=30_000)
    assert _dims(page) == pytest.approx([70, 45, 190], abs=0.5)
    assert page.locator("#params input[name='height']").input_value() == "190"
    page.locator("#clear-override[hidden]").wait_for(state="attached", timeout=5_000)


VIEWS = {"front": (300, 600, (100, 50, 199, 549)),      # tall: shown 150 x 300 px
         "right": (600, 200, (100, 20, 499, 179)),      # wide
         "top": (300, 300, (50, 50, 249, 249))}


def test_overlays_are_drawn_in_the_views_own_pixels(server, page):
    url, station = server
    job = make_job(station, measured={"height": 250.0, "squareness": 3.0, "width_0": 50.0, "depth_0": 45.0},
                   views=VIEWS, plan={"views": {"height": "front", "width_0": "front", "depth_0": "right"},
                                      "z_mm": {"width_0": 100.0, "depth_0": 40.0}})
    folder = Path(station.store.get(job["id"]).folder)
    assert set(job["report"]["overlays"]) == {"front", "right"}
    _open_job(page, url, job["id"])
    page.wait_for_function("() => document.querySelectorAll('#views svg line').length === 3", timeout=10_000)
    geo = page.evaluate("""() => [...document.querySelectorAll('#views figure')].map(f => {
        const img = f.querySelector('img'), svg = f.querySelector('svg');
        const box = r => ({x: r.left, y: r.top, w: r.width, h: r.height});
        const lines = svg ? [...svg.querySelectorAll('line')].map(l => {
            const m = l.getScreenCTM(), p = (x, y) => { const q = new DOMPoint(x, y).matrixTransform(m); return [q.x, q.y]; };
            return {label: l.dataset.label, a: p(+l.getAttribute('x1'), +l.getAttribute('y1')),
                    b: p(+l.getAttribute('x2'), +l.getAttribute('y2'))}; }) : [];
        return {name: f.querySelector('figcaption').textContent, img: box(img.getBoundingClientRect()),
                nw: img.naturalWidth, nh: img.naturalHeight, svg: svg ? box(svg.getBoundingClientRect()) : null, lines};
    })""")
    by = {g["name"]: g for g in geo}
    for name in ("front", "right"):
        g = by[name]
        assert g["img"]["h"] <= 301
        for k in ("x", "y", "w", "h"):                 # the overlay covers its image exactly
            assert g["svg"][k] == pytest.approx(g["img"][k], abs=1.0), (name, k, g)
        for ln in g["lines"]:                          # and never runs into a neighbouring view
            for x, y in (ln["a"], ln["b"]):
                assert g["img"]["x"] - 1 <= x <= g["img"]["x"] + g["img"]["w"] + 1, (name, ln)
                assert g["img"]["y"] - 1 <= y <= g["img"]["y"] + g["img"]["h"] + 1, (name, ln)
    # the measured edges, in page pixels: the silhouette's last row (the base) and its left column
    g = by["front"]
    sil = cv2.imread(str(folder / "views" / "silhouette_front.png"), cv2.IMREAD_GRAYSCALE)
    rows, cols = np.nonzero(sil.any(axis=1))[0], np.nonzero(sil[349])[0]
    sx, sy = g["img"]["w"] / g["nw"], g["img"]["h"] / g["nh"]
    height = next(ln for ln in g["lines"] if ln["label"].startswith("height"))
    base_y = max(height["a"][1], height["b"][1])
    assert base_y == pytest.approx(g["img"]["y"] + rows[-1] * sy, abs=2.0)
    assert min(height["a"][1], height["b"][1]) == pytest.approx(g["img"]["y"] + rows[0] * sy, abs=2.0)
    width = next(ln for ln in g["lines"] if ln["label"].startswith("width_0"))
    assert min(width["a"][0], width["b"][0]) == pytest.approx(g["img"]["x"] + cols[0] * sx, abs=2.0)
    assert max(width["a"][0], width["b"][0]) == pytest.approx(g["img"]["x"] + (cols[-1] + 1) * sx, abs=2.0)
    assert width["a"][1] == pytest.approx(g["img"]["y"] + 349 * sy, abs=2.0)


def test_the_page_says_why_the_job_needs_review_and_names_the_candidates(server, page):
    url, station = server
    fits = [{"archetype": "040103", "p": 0.55, "rms_mm": 0.45}, {"archetype": "040101", "p": 0.02, "rms_mm": 0.12}]
    job = make_job(station, measured=OUT_OF_RANGE, classified=[("040103", 0.55), ("040101", 0.02), (None, 0.1)],
                   fits=fits, choice_p=0.7, confidence={"family": 0.9, "archetype": 0.55})
    _open_job(page, url, job["id"])
    card = page.locator("#review-card")
    card.wait_for(state="visible", timeout=5_000)
    assert card.locator("h2").inner_text() == "Why this job needs review"
    reasons = card.locator("#reasons").inner_text()
    assert "the classifier is not sure of the product's archetype: confidence family 0.90, archetype 0.55" in reasons
    assert "height = 400.000 mm is out of its range [60, 320] mm" in reasons
    assert "archetype 040101 was kept instead of the classifier's 040103: it fits the silhouettes better" in reasons
    assert "unsure (calibrated probability 0.70" in reasons
    chosen = page.locator("#candidates tr.chosen")
    assert chosen.count() == 1 and chosen.get_attribute("data-code") == "040101"
    cells = chosen.locator("td").all_inner_texts()
    assert cells == ["040101", "linear bottle, 1 profile, flat top", "0.02", "0.120 mm", "0.70", "✓ chosen"]
    other = page.locator("#candidates tr[data-code='040103'] td").all_inner_texts()
    assert other[:4] == ["040103", "linear bottle, 1 profile, domed top", "0.55", "0.450 mm"]
    assert page.locator("#candidates tr[data-code=''] td").nth(1).inner_text() == "not catalogable"
    assert "fits the silhouettes better than the classifier's 040103" in page.locator("#choice").inner_text()
    assert page.locator("#archetype").inner_text().startswith("040101 · linear bottle, 1 profile, flat top")


def test_actions_are_offered_only_where_they_can_succeed(server, page):
    url, station = server
    done = make_job(station, sku="REV-DONE")
    nc = make_job(station, sku="REV-NC", archetype=None, classified=[(None, 0.9)])
    up = make_job(station, sku="REV-UP", source="upload")
    _open_job(page, url, done["id"])
    assert page.locator("#approve").is_enabled() and page.locator("#reject").is_enabled()
    assert page.locator("#retry").is_disabled() and page.locator("#rerun").is_enabled()
    assert page.locator("#rerun-stage option[value='capture']").is_enabled()
    page.locator("#reject").click()
    page.locator("#j-state[data-state='rejected']").wait_for(timeout=5_000)
    assert page.locator("#reject").is_disabled() and page.locator("#approve").is_enabled()
    assert "rejected by the operator" in page.locator("#reasons").inner_text()
    assert station.store.get(done["id"]).state == "rejected"
    _open_job(page, url, nc["id"])
    page.locator("#viewer-msg:has-text('not catalogable')").wait_for(timeout=5_000)
    assert page.locator("#approve").is_disabled() and "not catalogable" in page.locator("#approve").get_attribute("title")
    assert page.locator("#downloads a").all_inner_texts() == ["report", "job zip"]
    assert "not catalogable" in page.locator("#reasons").inner_text()
    _open_job(page, url, up["id"])
    page.locator("#j-state[data-state='done']").wait_for(timeout=5_000)
    assert page.locator("#rerun-stage option[value='capture']").is_disabled()
    assert page.locator("#rerun-stage").input_value() != "capture"
    links = page.locator("#downloads a").all_inner_texts()
    assert "STEP" not in links and {"GLB", "STL", "OBJ"} <= set(links)
    for a in page.locator("#downloads a").all():          # every link is to a file that exists
        assert station.client.get(a.get_attribute("href")).status_code == 200


def test_queue_page_says_what_each_job_waits_for_and_keeps_to_the_viewport(server, page):
    url, station = server
    store, jobs_root = station.store, str(station.settings.jobs_dir.resolve())
    now = time.time()
    done = make_job(station, sku="REV-DONE")
    store.update(done["id"], created_at=now - 600, finished_at=now - 525)            # 75 s from created to finished
    long_sku = "LONG-" + "X" * 123
    waiting = store.create_job(long_sku, "a name " * 30, "rig", "reconstruct", jobs_root)
    store.update(waiting.id, stage="capture", created_at=now - 30, timings={"capture": 4.0})
    failed = store.create_job("REV-FAIL", "", "rig", "model", jobs_root)
    store.update(failed.id, state="failed", stage="model", failed_stage="model", created_at=now - 100,
                 finished_at=now - 90, error=f"model: {failed.folder}/measure/measurements.json is missing")
    page.goto(url + "/")
    row = page.locator(f"#jobs tbody tr[data-id='{waiting.id}']")
    row.wait_for(timeout=10_000)
    assert row.locator("td.stage").inner_text() == "reconstruct"
    assert row.locator("td.stage").get_attribute("title") == "waiting for reconstruct"
    prog = row.locator("progress")
    assert (prog.get_attribute("value"), prog.get_attribute("max")) == ("1", "7")
    t = row.locator("td.time").inner_text()
    assert t.endswith(" s") and 29 <= float(t[:-2]) <= 90, t
    drow = page.locator(f"#jobs tbody tr[data-id='{done['id']}']")
    assert drow.locator("td.time").inner_text() == "1 min 15 s"
    assert (drow.locator("progress").get_attribute("value"), drow.locator("progress").get_attribute("max")) == ("7", "7")
    frow = page.locator(f"#jobs tbody tr[data-id='{failed.id}']")
    assert frow.locator("td.reason").inner_text() == "model: measure/measurements.json is missing"
    assert frow.locator("td.stage").inner_text() == "model" and frow.locator("td.time").inner_text() == "10.0 s"
    # a 128-character SKU is cut with an ellipsis (the whole of it in the title) and widens nothing
    sku = row.locator("td.sku .trunc")
    assert sku.get_attribute("title") == long_sku
    assert sku.evaluate("e => e.scrollWidth > e.clientWidth && getComputedStyle(e).textOverflow === 'ellipsis'")
    assert page.evaluate("() => document.documentElement.scrollWidth") <= 1400
    state = row.locator("td .state").bounding_box()
    assert state["x"] >= 0 and state["x"] + state["width"] <= 1400
    assert page.evaluate(f"""() => {{ const s = document.querySelector("tr[data-id='{waiting.id}'] .state").getBoundingClientRect();
        const w = document.querySelector('.table-wrap').getBoundingClientRect(); return s.right <= w.right; }}""")
