"""Clean-plate segmentation: every image differenced against its view of the empty rig.

Simulated captures on the CI rig (25 views, 640x480) with their truth masks: a grey box
whose faces are within a few levels of the grey plate (the hard case), and a labelled
bottle.
"""
from __future__ import annotations

import json
import shutil

import cv2
import numpy as np
import pytest
import trimesh

from pipeline.errors import SegmentationError
from pipeline.reconstruct import ReconstructConfig, SegmentConfig, load_capture, reconstruct, segment_capture
from sim import capture
from sim.degrade import Degradations
from sim.products import Appearance

# A grey within a few levels of the plate's (0.42, 0.42, 0.44), drawn by the simulator for
# a random product: its faces over the plate differ from it by 3-5 levels only.
PLATE_GREY = Appearance("low_texture", (0.3723, 0.3967, 0.3676), 0.46)


@pytest.fixture(scope="module")
def grey_box(tmp_path_factory):
    root = tmp_path_factory.mktemp("grey_box")
    return capture.simulate_capture(root, "020101", rig="ci", seed=5, yaw_deg=20.0, appearance=PLATE_GREY, depth=False)


@pytest.fixture(scope="module")
def bottle(tmp_path_factory):
    root = tmp_path_factory.mktemp("bottle")
    return capture.simulate_capture(root, "040203", rig="ci", seed=6, appearance="label", depth=False)


def _truth(cap_dir, name):
    return cv2.imread(str(cap_dir / "truth" / "masks" / f"{name}.png"), 0) > 0


def _scores(cap_dir, masks):
    ious, shifts = [], []
    for name, m in masks.items():
        t = _truth(cap_dir, name)
        ious.append((m & t).sum() / max((m | t).sum(), 1))
        if m.any():
            shifts.append(np.linalg.norm(np.mean(np.nonzero(m), axis=1) - np.mean(np.nonzero(t), axis=1)))
    return np.array(ious), np.array(shifts)


def test_background_is_the_empty_rig(bottle):
    cap = load_capture(bottle)
    assert all(v.background_path is not None for v in cap.views)
    for v in cap.views[::6]:
        img = v.read_image().astype(np.float32)
        bg = v.read_background().astype(np.float32)
        t = _truth(bottle, v.name)
        near = cv2.dilate(t.astype(np.uint8), np.ones((7, 7), np.uint8)) > 0
        diff = np.abs(img - bg).mean(axis=2)
        # Only sensor noise (two draws, sigma about 3 levels) away from the product ...
        assert diff[~near].mean() < 4.0, v.name
        # ... and the product itself where it stands.
        assert diff[t].mean() > 20.0, v.name


@pytest.mark.parametrize("which", ["grey_box", "bottle"])
def test_masks_match_the_truth(which, request):
    cap_dir = request.getfixturevalue(which)
    cap = load_capture(cap_dir)
    masks = segment_capture(cap, SegmentConfig())
    ious, shifts = _scores(cap_dir, masks)
    # Measured: grey box median 0.987, worst 0.94 (faces over the plate lose a few rows
    # where they differ from it by 3 levels); bottle median 0.99, worst 0.98.
    assert np.median(ious) > 0.975 and ious.min() > 0.9, np.round(ious, 3)
    if which == "bottle":
        # Masks are not shifted against the truth (an even-sized morphology kernel once
        # moved them by two pixels).
        assert np.median(shifts) < 0.3, np.round(shifts, 2)


def test_hull_of_a_grey_box_on_a_grey_plate(grey_box, tmp_path):
    out = reconstruct(grey_box, tmp_path / "job")
    assert out["results"]["segmentation"] == "clean_plate"
    mesh = trimesh.load(tmp_path / "job" / "reconstruct" / "mesh.ply", force="mesh")
    truth = trimesh.load(grey_box / "truth" / "mesh.ply", force="mesh")
    import igl

    pts, _ = trimesh.sample.sample_surface(truth, 20000, seed=0)
    d = np.sqrt(igl.point_mesh_squared_distance(np.asarray(pts, float), np.asarray(mesh.vertices, float),
                                                np.asarray(mesh.faces, np.int64))[0])
    # 25 views at 640x480 only, and faces that differ from the plate by 3-5 levels: measured
    # mean 1.51 mm, p95 5.12, volume 6.1% short (the default rig's 75 views at 1280x960: 0.47 /
    # 1.34). Before the matting peeled the coarse interior: 1.43 / 5.00, 5.0% short (pixels
    # of its top edge half covered by a face lighter than its interior now read background).
    assert d.mean() < 1.7 and np.percentile(d, 95) < 5.5, (d.mean(), np.percentile(d, 95))
    assert abs(mesh.volume / truth.volume - 1) < 0.07


def test_exposure_change_since_calibration(bottle, tmp_path):
    cap_dir = tmp_path / "cap"
    shutil.copytree(bottle, cap_dir)
    for p in (cap_dir / "images").iterdir():  # 12% brighter than when the rig was calibrated
        img = cv2.imread(str(p)).astype(np.float32)
        cv2.imwrite(str(p), np.clip(img * 1.12, 0, 255).astype(np.uint8))
    masks = segment_capture(load_capture(cap_dir), SegmentConfig())
    ious, _ = _scores(cap_dir, masks)
    assert np.median(ious) > 0.97 and ious.min() > 0.9, np.round(ious, 3)


def test_moved_camera_gets_its_background_lined_up(tmp_path):
    cap_dir = capture.simulate_capture(tmp_path / "cap", "040203", rig="ci", seed=6, appearance="label", depth=False,
                                       degradations=Degradations(off_calibration_deg=2.0, off_calibration_cameras=("c01",)))
    out = reconstruct(cap_dir, tmp_path / "job", ReconstructConfig(voxel_mm=2.0))
    assert out["results"]["calibration"]["moved"] == ["c01"]
    names = [v.name for v in load_capture(cap_dir).views if v.camera == "c01"]
    masks = {n: cv2.imread(str(tmp_path / "job" / "reconstruct" / "masks" / f"{n}.png"), 0) > 0 for n in names}
    ious, _ = _scores(cap_dir, masks)
    # Without lining the empty-rig image up, the moved view's mask is the misregistered
    # plate targets and backdrop edge (IoU near 0.1).
    assert ious.min() > 0.95, np.round(ious, 3)


def test_clean_plate_required_but_missing(bottle, tmp_path):
    cap_dir = tmp_path / "cap"
    shutil.copytree(bottle, cap_dir)
    removed = sorted((cap_dir / "background").iterdir())[0]
    removed.unlink()
    with pytest.raises(SegmentationError, match=f"background.*missing for 1 view.*{removed.stem}"):
        segment_capture(load_capture(cap_dir), SegmentConfig(background="clean_plate"))
    # 'auto' falls back to the background model of the other views and still finds it.
    masks = segment_capture(load_capture(cap_dir), SegmentConfig())
    ious, _ = _scores(cap_dir, masks)
    assert np.median(ious) > 0.8


def test_empty_plate_is_no_product(tmp_path):
    cap_dir = capture.simulate_capture(tmp_path / "cap", "040203", rig="ci", seed=6, depth=False)
    # The capture of an empty plate: its images are the empty rig again, with new sensor noise.
    rng = np.random.default_rng(0)
    for p in (cap_dir / "background").iterdir():
        img = cv2.imread(str(p)).astype(np.float32)
        cv2.imwrite(str(cap_dir / "images" / p.name), np.clip(img + rng.normal(0, 3.0, img.shape), 0, 255).astype(np.uint8))
    with pytest.raises(SegmentationError, match="no product found in any of the 25 views.*empty rig"):
        segment_capture(load_capture(cap_dir), SegmentConfig())
    json.loads((cap_dir / "rig.json").read_text())  # the capture itself is untouched


def test_calibration_keeps_the_empty_rig_for_later_captures(bottle, tmp_path):
    from pipeline.calibrate import calibrate_rig
    from station.rig import copy_background

    # The calibration capture: the empty plate, every view.
    calib = tmp_path / "calib"
    shutil.copytree(bottle, calib, ignore=shutil.ignore_patterns("truth", "background"))
    for p in (bottle / "background").iterdir():
        shutil.copy(p, calib / "images" / p.name)
    res = calibrate_rig(calib, tmp_path / "rig" / "rig.json")
    kept = sorted((tmp_path / "rig" / "background").iterdir())
    assert res["background"] == str(tmp_path / "rig" / "background") and len(kept) == 25
    assert [p.name for p in kept] == sorted(p.name for p in (calib / "images").iterdir())
    # A later capture without its own copy gets it from the calibration folder.
    cap_dir = tmp_path / "cap"
    shutil.copytree(bottle, cap_dir, ignore=shutil.ignore_patterns("background"))
    assert copy_background(tmp_path / "rig" / "background", cap_dir) == 25
    cap = load_capture(cap_dir)
    assert all(v.background_path is not None for v in cap.views)
    ious, _ = _scores(cap_dir, segment_capture(cap, SegmentConfig(background="clean_plate")))
    assert np.median(ious) > 0.975


def test_edge_matting_keeps_a_dim_rim_beside_a_bright_print():
    """A product whose outer 4 px (a shaded limb) are a little darker than the plate, by twice
    the sensor noise, inside them a bright print: the print's colour as F calls the rim
    background; the residual test (colour neither background nor a blend of it with F) keeps
    it. (A rim lighter than the plate along the print's colour reads as a faint blend with the
    print and is not recovered this way.)"""
    from pipeline.reconstruct.clean_plate import _pixel_noise
    from pipeline.reconstruct.segment import edge_matting

    rng = np.random.default_rng(0)
    h, w, sigma = 160, 200, 4.0
    yy, xx = np.mgrid[0:h, 0:w]
    r = np.hypot(xx - 100.3, yy - 80.6)
    bg = np.full((h, w, 3), (107.0, 107.0, 112.0), np.float32)
    clean = bg.copy()
    clean[r < 50] += (-9.0, -8.0, -7.0)  # the dim rim: a 14-level shift, twice the noise norm
    clean[r < 46] = (235.0, 235.0, 230.0)  # the print
    img = np.clip(clean + rng.normal(0, sigma, clean.shape), 0, 255).astype(np.uint8)
    truth = r < 50
    coarse = r < 47.5  # what the blurred detection keeps: the rim's outer half lost
    noise = _pixel_noise(img, bg, coarse)
    assert abs(noise - sigma) < 0.5
    plain = edge_matting(img, coarse, bg, noise=3.0 * sigma)
    kept = edge_matting(img, coarse, bg, noise=3.0 * sigma, pixel_noise=noise)
    ring = (r >= 46.5) & (r < 49.0)
    assert plain[ring].mean() < 0.3  # F from the print: the rim is called background
    assert kept[ring].mean() > 0.9
    outside = r > 51.5
    assert kept[outside].mean() < 0.002  # and no noise taken for product
    # Over the whole outline, within a pixel of the truth.
    area_err = (kept.sum() - truth.sum()) / (2 * np.pi * 50)
    assert abs(area_err) < 1.0, area_err


def test_edge_matting_peels_a_concave_corner_the_coarse_mask_filled():
    """A cap on a narrow neck: the coarse detection (blurred, closed) fills the corners under
    the cap 8 px deep, beyond the matting band (3 px). The band's test alone leaves those corners
    product; testing the interior pixels the new boundary reaches, in turn, takes them off."""
    from pipeline.reconstruct.segment import edge_matting

    rng = np.random.default_rng(1)
    h, w, sigma = 120, 120, 3.0
    yy, xx = np.mgrid[0:h, 0:w]
    cap = (np.abs(xx - 60) <= 20) & (yy >= 20) & (yy < 40)
    neck = (np.abs(xx - 60) <= 8) & (yy >= 40) & (yy < 100)
    truth = cap | neck
    bg = np.full((h, w, 3), (200.0, 200.0, 205.0), np.float32)
    clean = bg.copy()
    clean[truth] = (40.0, 45.0, 70.0)
    img = np.clip(clean + rng.normal(0, sigma, clean.shape), 0, 255).astype(np.uint8)
    # the corners under the cap filled by an 8 px diagonal, as a closing at half resolution does
    fill = (yy >= 40) & (yy < 48) & (np.abs(xx - 60) <= 8 + (48 - yy)) & (np.abs(xx - 60) <= 20)
    coarse = truth | fill
    coarse = cv2.dilate(coarse.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0  # and 1 px too far out
    corners = fill & ~truth
    assert corners.sum() > 30
    once = edge_matting(img, coarse, bg, noise=3.0 * sigma, peel_rounds=0)
    peeled = edge_matting(img, coarse, bg, noise=3.0 * sigma)
    assert once[corners].mean() > 0.4  # deeper than the band: left as the coarse mask had it
    assert peeled[corners].mean() < 0.05
    assert (peeled != truth).sum() <= 5
    assert peeled[truth].all()  # nothing of the product peeled off


def test_shifted_difference_sees_a_product_over_a_target_edge():
    """A registered empty-rig image a pixel off: against the nearest colour within a pixel, the
    target's own black/white edge differs by nothing, a grey product over that edge still
    differs (a per-channel range over the window would take any grey between black and white)."""
    from pipeline.reconstruct.clean_plate import _shifted_difference

    h, w = 40, 60
    bg = np.full((h, w, 3), 230.0, np.float32)
    bg[:, 30:] = 20.0  # a target's edge
    img = np.roll(bg, 1, axis=1)  # the view, a pixel off its registered background
    img[10:20, 25:35] = (120.0, 130.0, 110.0)  # the product, across the edge
    D = np.linalg.norm(_shifted_difference(img, bg, 1), axis=2)
    assert D[25:, 1:].max() < 1e-3  # the misregistered edge explains itself (column 0: the roll)
    assert D[10:20, 25:35].min() > 90.0  # the product does not match black or white
    lo = cv2.erode(bg, np.ones((3, 3), np.uint8))
    hi = cv2.dilate(bg, np.ones((3, 3), np.uint8))
    inside_range = np.all((img >= lo) & (img <= hi), axis=2)
    assert inside_range[10:20, 29:31].all()  # what the range test would have missed


def test_boundary_coverage_puts_the_silhouette_edge_within_its_pixels():
    """A product whose edge is a slanted line, rendered with 8x8 samples per pixel (as a lens
    blurs it): the binary mask's edge is a staircase up to half a pixel off the line; with the
    product's measured share of each boundary pixel the carving's signed distance crosses zero
    a few hundredths of a pixel from it (a tenth or two where the mask itself took a pixel
    outside the line: its share is held at one half, on the mask's side)."""
    from pipeline.reconstruct.hull import signed_distance_px
    from pipeline.reconstruct.segment import SegmentConfig, clean_plate_matte

    rng = np.random.default_rng(3)
    h, w, ss = 160, 200, 8
    yy, xx = (np.mgrid[0:h * ss, 0:w * ss] + 0.5) / ss - 0.5  # sample positions, pixel units
    edge = 120.3 + 0.137 * (yy - 80)  # the product's right edge: x < edge
    inside = (xx > 40.2) & (xx < edge) & (yy > 30.3) & (yy < 129.6)
    share = inside.reshape(h, ss, w, ss).mean(axis=(1, 3))
    bg = np.full((h, w, 3), (190.0, 192.0, 196.0), np.float32)
    product = np.array((60.0, 80.0, 120.0), np.float32)
    clean = share[..., None] * product + (1 - share[..., None]) * bg
    img = np.clip(clean + rng.normal(0, 1.0, clean.shape), 0, 255).round().astype(np.uint8)
    background = np.clip(bg + rng.normal(0, 1.0, bg.shape), 0, 255).round().astype(np.uint8)

    mask, cov = clean_plate_matte(img, background, SegmentConfig())
    assert cov is not None and len(cov.rows) > 150
    assert ((share > 0.5) == mask).mean() > 0.999
    assert (cov.share[mask[cov.rows, cov.cols]] >= 0.5).all() and (cov.share[~mask[cov.rows, cov.cols]] <= 0.5).all()

    def crossing(sd, r):  # where row r's signed distance crosses zero near the right edge
        c = int(np.nonzero(sd[r, 100:] < 0)[0][0]) + 100
        return c - 1 + sd[r, c - 1] / (sd[r, c - 1] - sd[r, c])

    rows = np.arange(45, 116)
    truth = 120.3 + 0.137 * (rows - 80)
    err_bin = np.abs([crossing(signed_distance_px(mask), r) for r in rows] - truth)
    err_cov = np.abs([crossing(signed_distance_px(mask, coverage=cov), r) for r in rows] - truth)
    assert np.median(err_cov) < 0.05 and np.percentile(err_cov, 90) < 0.2 and err_cov.max() < 0.3, err_cov
    assert np.median(err_bin) > 3 * np.median(err_cov) and err_bin.max() > 0.5


def test_rim_test_finds_missed_edge_pixels(tmp_path, monkeypatch):
    """A linear bottle on the CI rig (its default random appearance: a light rim beside darker
    print): testing the pixels just outside the matted boundary against the colour one pixel
    inside it finds edge pixels the band's test (colour three pixels inside the coarse mask)
    missed, and adds fewer wrong ones than it finds."""
    import functools

    import pipeline.reconstruct.clean_plate as clean_plate
    import pipeline.reconstruct.segment as seg

    cap_dir = capture.simulate_capture(tmp_path / "cap", "040201", rig="ci", seed=9, depth=False)
    cap = load_capture(cap_dir)
    matting = seg.edge_matting
    counts = {}
    for rim in (False, True):
        monkeypatch.setattr(clean_plate, "edge_matting", functools.partial(matting, rim_test=rim))
        fp = fn = 0
        for v in cap.views:
            t = _truth(cap_dir, v.name)
            m = seg.clean_plate_mask(v.read_image(), v.read_background(), SegmentConfig())
            fp += int((m & ~t).sum())
            fn += int((~m & t).sum())
        counts[rim] = (fp, fn)
    (fp0, fn0), (fp1, fn1) = counts[False], counts[True]
    assert fn1 < 0.95 * fn0, counts  # measured: 1488 -> 1373 missed pixels over 25 views
    assert fp1 + fn1 < fp0 + fn0, counts  # and 1311 -> 1348 false ones


def test_limb_fit_finds_the_outline_of_a_rounded_product():
    """A cylinder seen from the front (8x8 samples per pixel), lit from the viewing side: its
    radiance falls towards the outline like sqrt(distance), to a few levels above the grey
    behind it. Against the colour one pixel in, the blend reads the outline's pixels as mostly
    background and the silhouette's edge comes out a third of a pixel inside on both sides;
    fitted to the limb's profile it comes out within a tenth, and the pixels the product covers
    more than half of are nearly all in the mask."""
    from pipeline.reconstruct.hull import signed_distance_px
    from pipeline.reconstruct.segment import SegmentConfig, clean_plate_matte

    rng = np.random.default_rng(5)
    h, w, ss, radius = 160, 220, 8, 60.0
    yy, xx = (np.mgrid[0:h * ss, 0:w * ss] + 0.5) / ss - 0.5
    axis = 110.0 + 0.12 * (yy - 80)  # slanted: the outline crosses the pixels at every phase
    xc = np.abs(xx - axis)
    inside = (xc < radius) & (yy > 30.3) & (yy < 129.6)
    nz = np.sqrt(np.clip(1 - (xc / radius) ** 2, 0, 1))  # the normal's component towards the camera
    limb, lit, behind = np.array((112.0, 116.0, 118.0)), np.array((222.0, 228.0, 226.0)), np.array((100.0, 100.0, 103.0))
    radiance = np.where(inside[..., None], limb + (lit - limb) * nz[..., None], behind)
    clean = radiance.reshape(h, ss, w, ss, 3).mean(axis=(1, 3))
    share = inside.reshape(h, ss, w, ss).mean(axis=(1, 3))
    img = np.clip(clean + rng.normal(0, 1.0, clean.shape), 0, 255).round().astype(np.uint8)
    background = np.clip(behind + rng.normal(0, 1.0, clean.shape), 0, 255).round().astype(np.uint8)

    rows = np.arange(45, 116)
    centre = 110.0 + 0.12 * (rows - 80)

    def edges(sd):  # where each row's signed distance crosses zero, left and right
        out = []
        for r in rows:
            c = int(np.nonzero(sd[r, 120:] < 0)[0][0]) + 120
            right = c - 1 + sd[r, c - 1] / (sd[r, c - 1] - sd[r, c])
            c = int(np.nonzero(sd[r, :100] > 0)[0][0])
            left = c - 1 - sd[r, c - 1] / (sd[r, c] - sd[r, c - 1])
            out.append((left, right))
        return np.array(out)

    found = {}
    for fit in (False, True):
        cfg = SegmentConfig()
        cfg.limb_fit = fit
        mask, cov = clean_plate_matte(img, background, cfg)
        e = edges(signed_distance_px(mask, coverage=cov))
        found[fit] = (e[:, 0] - (centre - radius), e[:, 1] - (centre + radius), ((share > 0.5) & ~mask).sum(),
                      ((share < 0.5) & mask).sum())
    left, right, missed, extra = found[False]
    assert np.median(left) > 0.25 and np.median(right) < -0.25 and missed > 20  # inside on both sides
    left, right, missed, extra = found[True]
    assert abs(np.median(left)) < 0.1 and abs(np.median(right)) < 0.1, (np.median(left), np.median(right))
    assert np.percentile(np.abs(np.r_[left, right]), 90) < 0.25
    assert missed <= 4 and extra <= 6
