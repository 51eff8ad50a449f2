"""`station rig selftest` and `station rig calibrate`."""
from __future__ import annotations

import json
from dataclasses import asdict
from pathlib import Path
from typing import Optional

import typer

from station.cli.apps import rig_app
from station.cli.common import EXIT_BAD_INPUT, EXIT_FAILURE, emit_json, fail


def _check(devices: dict) -> list[dict]:
    from drivers.errors import DriverError

    report = []
    for name, dev in devices.items():
        try:
            ident = dev.identity()
            state = dev.state()
        except DriverError as exc:
            raise DriverError(exc.device, exc.detail) from None
        report.append({"device": name, "identity": asdict(ident), "state": state})
    return report


@rig_app.command("selftest")
def selftest(
    config: Optional[Path] = typer.Option(None, "--config", help="TOML configuration with a [rig] section "
                                          "(device URLs). Without one the emulated devices are started."),
    as_json: bool = typer.Option(False, "--json", help="Machine-readable output."),
) -> None:
    """Connect every configured device and print its identity and state."""
    from drivers.config import load_rig_config, open_devices
    from drivers.errors import ConfigError, DriverError

    try:
        cfg = load_rig_config(config)
    except ConfigError as exc:
        fail(str(exc), EXIT_BAD_INPUT)
    emulated = None
    try:
        if cfg.simulated:
            from sim.devices.rig import EmulatedRig

            emulated = EmulatedRig(line="pty", lights="tcp")
            trig, lights, turn = emulated.drivers(timeout=cfg.timeout_s)
            devices = {"trigger box": trig, "light controller": lights, "turntable": turn}
        else:
            devices = open_devices(cfg)
        try:
            report = _check(devices)
        finally:
            for d in devices.values():
                try:
                    d.close()
                except DriverError:
                    pass
    except ConfigError as exc:
        fail(str(exc), EXIT_BAD_INPUT)
    except DriverError as exc:
        fail(f"selftest failed: {exc}", EXIT_FAILURE)
    finally:
        if emulated is not None:
            emulated.close()
    if as_json:
        emit_json({"simulated": cfg.simulated, "devices": report})
        return
    typer.echo("rig: " + ("emulated devices (no configuration)" if cfg.simulated else f"configuration {config}"))
    for r in report:
        i = r["identity"]
        typer.echo(f"{r['device']}: {i['model']} s/n {i['serial']} fw {i['firmware']} at {i['address']}")
        typer.echo(f"  state: {json.dumps(r['state'], default=str)}")
    typer.echo(f"selftest ok: {len(report)} devices")


@rig_app.command("calibrate")
def calibrate(
    capture_dir: Path = typer.Argument(..., help="Capture folder of a ChArUco board or of the plate's targets."),
    out: Path = typer.Option(..., "--out", help="rig.json to write."),
) -> None:
    """Estimate the rig calibration from a capture; writes rig.json."""
    try:
        import pipeline.calibrate as calibration
    except ModuleNotFoundError as exc:
        if exc.name in ("pipeline.calibrate", "pipeline"):
            fail("rig calibration (pipeline.calibrate) is not available in this version of the station yet.",
                 EXIT_FAILURE)
        raise
    if not capture_dir.is_dir():
        fail(f"capture folder {capture_dir} does not exist", EXIT_BAD_INPUT)
    calibration.calibrate_rig(capture_dir, out)
