"""`station sim capture`: one simulated capture folder."""
from __future__ import annotations

import time
from pathlib import Path
from typing import List, Optional

import typer

from station.cli.apps import sim_app
from station.cli.common import EXIT_BAD_INPUT, EXIT_FAILURE, emit_json, fail, parse_sets


def _floats(text: str, what: str) -> list[float]:
    try:
        return [float(x) for x in text.split(",") if x.strip()]
    except ValueError:
        fail(f"{what}: expected comma-separated numbers, got '{text}'", EXIT_BAD_INPUT)


@sim_app.command("capture")
def capture(
    out: Path = typer.Option(..., "--out", help="Capture folder to write (images/, rig.json, colmap/, capture.json, truth/)."),
    archetype: Optional[str] = typer.Option(None, "--archetype", help="Six-digit archetype code of the catalog product."),
    set_: List[str] = typer.Option([], "--set", help="Archetype parameter NAME=VALUE (mm); repeatable."),
    random_: bool = typer.Option(False, "--random", help="A random catalog archetype with random in-range parameters."),
    mesh: Optional[Path] = typer.Option(None, "--mesh", help="Mesh file of the product (PLY, OBJ, STL in mm, Z up; GLB)."),
    seed: int = typer.Option(0, "--seed", help="Seed: placement, appearance, random product, sensor noise."),
    yaw: Optional[float] = typer.Option(None, "--yaw", help="Product yaw on the plate, degrees (random by default)."),
    offset: Optional[str] = typer.Option(None, "--offset", help="Product offset on the plate 'DX,DY' mm (random by default)."),
    rig: str = typer.Option("default", "--rig", help="Rig preset: default (1280x960, 3 turntable positions) or ci (640x480, 1)."),
    width: Optional[int] = typer.Option(None, "--width", help="Image width in pixels (height follows 4:3 unless given)."),
    height: Optional[int] = typer.Option(None, "--height", help="Image height in pixels."),
    turntable: Optional[str] = typer.Option(None, "--turntable", help="Turntable angles, degrees, e.g. '0,15,30'."),
    appearance: Optional[str] = typer.Option(None, "--appearance", help="label, glossy, matte or low_texture (random by default)."),
    lights: Optional[str] = typer.Option(None, "--lights", help="Light levels 0..1 per channel, e.g. '1,1,1,1,1' (all on by default)."),
    noise: bool = typer.Option(True, "--noise/--no-noise", help="Sensor noise (on by default)."),
    blur: float = typer.Option(0.0, "--blur", help="Gaussian blur sigma, pixels."),
    exposure_jitter: float = typer.Option(0.0, "--exposure-jitter", help="Std of the log exposure per view (e.g. 0.1)."),
    off_calibration_deg: float = typer.Option(0.0, "--off-calibration-deg", help="Cameras rotated this far from their calibration, degrees."),
    off_calibration_mm: float = typer.Option(0.0, "--off-calibration-mm", help="Cameras shifted this far from their calibration, mm."),
    off_calibration_camera: List[str] = typer.Option([], "--off-calibration-camera", help="Camera id that is off calibration (default all); repeatable."),
    missing_camera: List[str] = typer.Option([], "--missing-camera", help="Camera id that delivers no images; repeatable."),
    no_truth: bool = typer.Option(False, "--no-truth", help="Do not write truth/."),
    no_depth: bool = typer.Option(False, "--no-depth", help="Do not write truth/depth/ (the largest part of truth/)."),
    no_background: bool = typer.Option(False, "--no-background", help="Do not write background/ (the empty rig's views; without them the segmentation models the background from the other views)."),
    json_out: bool = typer.Option(False, "--json", help="Print the result as JSON."),
) -> None:
    """One simulated capture of a catalog product or any mesh file, deterministic for --seed."""
    chosen = [name for name, on in (("--archetype", archetype is not None), ("--random", random_),
                                    ("--mesh", mesh is not None)) if on]
    if len(chosen) != 1:
        fail("give exactly one of --archetype CODE, --random or --mesh FILE"
             + (f" (got {', '.join(chosen)})" if chosen else ""), EXIT_BAD_INPUT)
    if set_ and archetype is None:
        fail("--set applies to --archetype only", EXIT_BAD_INPUT)
    params = parse_sets(set_)
    from sim.degrade import Degradations
    from sim.errors import RenderError, SimError
    from sim.rig import rig_preset
    from sim.capture import simulate_capture

    try:
        if width is not None and height is None:
            height = width * 3 // 4
        if height is not None and width is None:
            width = height * 4 // 3
        tt = _floats(turntable, "--turntable") if turntable is not None else None
        the_rig = rig_preset(rig, width, height, tt)
        off = _floats(offset, "--offset") if offset is not None else None
        if off is not None and len(off) != 2:
            fail(f"--offset: expected DX,DY in mm, got '{offset}'", EXIT_BAD_INPUT)
        deg = Degradations(noise=noise, blur_sigma=blur, exposure_jitter=exposure_jitter,
                           off_calibration_deg=off_calibration_deg, off_calibration_mm=off_calibration_mm,
                           off_calibration_cameras=tuple(off_calibration_camera),
                           missing_cameras=tuple(missing_camera))
        product = archetype if archetype is not None else (str(mesh) if mesh is not None else None)
        if mesh is not None and not mesh.is_file():
            fail(f"--mesh: file {mesh} does not exist", EXIT_BAD_INPUT)
        t0 = time.perf_counter()
        folder = simulate_capture(out, product, the_rig, seed, params=params or None, yaw_deg=yaw,
                                  offset_mm=tuple(off) if off else None, appearance=appearance, degradations=deg,
                                  light_levels=_floats(lights, "--lights") if lights is not None else None,
                                  truth=not no_truth, depth=not no_depth, background=not no_background)
        seconds = time.perf_counter() - t0
    except RenderError as exc:
        fail(str(exc), EXIT_FAILURE)
    except SimError as exc:
        fail(str(exc), EXIT_BAD_INPUT)
    import json

    record = json.loads((folder / "capture.json").read_text())
    result = {"out": str(folder), "product": record["product"], "seed": seed, "rig": the_rig.name,
              "views": len(record["views"]), "seconds": round(seconds, 3), "warnings": record["warnings"]}
    if json_out:
        emit_json(result)
    else:
        typer.echo(f"{folder}: {result['views']} views of {record['product']['id']} on rig '{the_rig.name}' "
                   f"in {seconds:.1f} s")
        for w in record["warnings"]:
            typer.echo(f"warning: {w}")


@sim_app.command("sheet")
def sheet(
    capture_dir: Path = typer.Argument(..., help="Capture folder (rig.json, images/)."),
    out: Path = typer.Option(..., "--out", help="Image to write (.jpg or .png)."),
    turntable_index: int = typer.Option(0, "--turntable-index", help="Turntable position to show; -1 for all."),
    thumb_width: int = typer.Option(192, "--thumb-width", help="Width of each thumbnail, pixels."),
) -> None:
    """A contact sheet of one capture: every camera's image in one labelled grid."""
    from sim.contact import contact_sheet
    from sim.errors import SimError

    try:
        path = contact_sheet(capture_dir, out, None if turntable_index < 0 else turntable_index, thumb_width)
    except SimError as exc:
        fail(str(exc), EXIT_BAD_INPUT)
    typer.echo(str(path))
