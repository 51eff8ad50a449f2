"""`station catalog list | build | render`."""
from __future__ import annotations

from pathlib import Path
from typing import List, Optional

import typer

from station.cli.apps import catalog_app
from station.cli.common import EXIT_BAD_INPUT, emit_json, fail, parse_sets



@catalog_app.command("list")
def list_cmd(
    json_out: bool = typer.Option(False, "--json", help="Machine-readable output."),
    family: Optional[str] = typer.Option(None, "--family", help="Only this macro family (01..05)."),
) -> None:
    """Every archetype: code, family, name, parameters with units, ranges and defaults."""
    import catalog

    if family is not None and family not in catalog.FAMILIES:
        fail(f"--family must be one of {', '.join(catalog.FAMILIES)}, got {family!r}", EXIT_BAD_INPUT)
    items = catalog.archetypes(family)
    if json_out:
        emit_json({"count": len(items), "families": catalog.FAMILIES, "archetypes": [a.as_dict() for a in items]})
        return
    for a in items:
        typer.echo(f"{a.code}  {a.family_name:<14} {a.name}")
        for p in a.params:
            typer.echo(f"        {p.name:<16} {p.default:>8g} {p.unit:<3} [{p.min:g}, {p.max:g}]  ({p.view.value}) {p.doc}")


@catalog_app.command("build")
def build_cmd(
    code: str = typer.Argument(..., help="Six-digit archetype code."),
    set_: List[str] = typer.Option([], "--set", help="NAME=VALUE in mm; repeatable. Unset parameters take their defaults."),
    out: Path = typer.Option(..., "--out", help="Folder for model.step, model.glb, model.obj, model.stl, params.json."),
    rotational: bool = typer.Option(False, "--rotational", help="Circular sections, revolved (families 04 and 05)."),
    json_out: bool = typer.Option(False, "--json", help="Machine-readable output."),
) -> None:
    """Build one archetype and export it."""
    import catalog

    overrides = parse_sets(set_)
    try:
        arch = catalog.get(code)
        params = arch.resolve(overrides, rotational=rotational)
        model = arch.build(params, rotational=rotational)
        paths = model.export(out)
    except (catalog.UnknownArchetype, catalog.ParameterError) as exc:
        fail(str(exc), EXIT_BAD_INPUT)
    except catalog.BuildError as exc:
        fail(str(exc))
    mesh = model.mesh
    result = {
        "archetype": arch.code,
        "name": arch.name,
        "parameters": model.params,
        "overall_mm": list(model.overall),
        "outputs": {k: str(v) for k, v in paths.items()},
        "mesh": {"triangles": int(len(mesh.faces)), "quads": model.quad_mesh.n_quads,
                 "quad_ratio": round(model.quad_mesh.quad_ratio, 4), "glb_bytes": paths["glb"].stat().st_size},
    }
    if json_out:
        emit_json(result)
    else:
        w, d, h = model.overall
        typer.echo(f"{arch.code} {arch.name}: {w:.1f} x {d:.1f} x {h:.1f} mm, {len(mesh.faces)} triangles -> {out}")


@catalog_app.command("render")
def render_cmd(
    out: Path = typer.Option(..., "--out", help="Folder for the thumbnails; the catalog page is written beside it as <out>.md."),
) -> None:
    """A thumbnail of every archetype at its defaults (front and 3/4 views) and the catalog page."""
    from catalog.render import render_catalog

    page = render_catalog(out)
    typer.echo(f"wrote {page}")
