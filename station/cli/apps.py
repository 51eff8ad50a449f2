"""The Typer applications that the command modules attach their commands to.

One module per command group (`catalog_cmd`, `sim_cmd`, `rig_cmd`, ...) registers on the
apps defined here, so each group lives in its own file.
"""
from __future__ import annotations

import typer

app = typer.Typer(
    name="station",
    help="capture-station: capture a product, reconstruct it, classify it into an archetype, "
    "measure it and build its parametric 3D model.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)
catalog_app = typer.Typer(help="The archetype catalog: list, build and render archetypes.", no_args_is_help=True)
sim_app = typer.Typer(help="The simulated rig: calibrated captures of synthetic or scanned products.", no_args_is_help=True)
rig_app = typer.Typer(help="The capture rig: device self-test and calibration.", no_args_is_help=True)

app.add_typer(catalog_app, name="catalog")
app.add_typer(sim_app, name="sim")
app.add_typer(rig_app, name="rig")
