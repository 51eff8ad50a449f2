"""Device configuration: URLs of the rig's devices (TOML file + ``STATION_RIG_*`` environment).

Example ``rig.toml``::

    [rig]
    trigger = "/dev/serial/by-id/usb-CSTB-8-if00"
    turntable = "socket://10.0.0.12:4001"
    lights = "modbus+tcp://10.0.0.20:502/1"
    timeout_s = 0.5

    [[rig.cameras]]
    id = "c00"
    backend = "hotfolder"        # hotfolder | opencv
    source = "/srv/tether/c00"   # folder, or VideoCapture index / path / URL
    trigger_channel = 0

Environment variables override the file: ``STATION_RIG__TRIGGER=socket://...``.
"""
from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Literal

from pydantic import BaseModel, Field, ValidationError
from pydantic_settings import BaseSettings, SettingsConfigDict

from drivers.cameras import HotFolderCamera, OpenCVCamera
from drivers.errors import ConfigError
from drivers.lights import ModbusLightController
from drivers.rig import Rig
from drivers.triggerbox import SerialTriggerBox
from drivers.turntable import SerialTurntable


class CameraConfig(BaseModel):
    id: str = Field(description="Camera id as in rig.json (c00, c01, ...).")
    backend: Literal["hotfolder", "opencv"] = Field(description="Camera backend.")
    source: str = Field(description="Hot folder path, or VideoCapture index / device / URL.")
    trigger_channel: int | None = Field(None, ge=0, le=7, description="Trigger box channel wired to the camera.")
    pattern: str = Field("{id}_*", description="Hot folder: file name pattern ({id} = camera id).")


class RigConfig(BaseModel):
    trigger: str | None = Field(None, description="Trigger box: pyserial URL or device path.")
    turntable: str | None = Field(None, description="Turntable: pyserial URL or device path.")
    lights: str | None = Field(None, description="Light controller: modbus+tcp:// or modbus+rtu:// URL.")
    timeout_s: float = Field(0.5, gt=0, description="Reply timeout of every device, seconds.")
    cameras: list[CameraConfig] = Field(default_factory=list)

    @property
    def simulated(self) -> bool:
        return not (self.trigger or self.turntable or self.lights or self.cameras)


class RigSettings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="STATION_", env_nested_delimiter="__", extra="ignore")
    rig: RigConfig = Field(default_factory=RigConfig)


def load_rig_config(path: str | Path | None = None) -> RigConfig:
    """The rig section of ``path`` (TOML) overridden by ``STATION_RIG__*`` variables."""
    data: dict = {}
    if path is not None:
        p = Path(path)
        if not p.is_file():
            raise ConfigError("configuration", f"file {p} does not exist")
        try:
            data = tomllib.loads(p.read_text())
        except tomllib.TOMLDecodeError as exc:
            raise ConfigError("configuration", f"{p} is not valid TOML: {exc}") from None
    try:
        return RigSettings(**{k: v for k, v in data.items() if k == "rig"}).rig
    except ValidationError as exc:
        raise ConfigError("configuration", f"{path or 'environment'}: {exc}") from None


def open_devices(cfg: RigConfig):
    """Real drivers for every configured device: dict name -> device (not yet connected)."""
    out = {}
    if cfg.trigger:
        out["trigger box"] = SerialTriggerBox(cfg.trigger, timeout=cfg.timeout_s)
    if cfg.lights:
        out["light controller"] = ModbusLightController(cfg.lights, timeout=cfg.timeout_s)
    if cfg.turntable:
        out["turntable"] = SerialTurntable(cfg.turntable, timeout=cfg.timeout_s)
    for c in cfg.cameras:
        if c.backend == "hotfolder":
            out[f"camera {c.id}"] = HotFolderCamera(c.source, c.id, pattern=c.pattern, trigger_channel=c.trigger_channel)
        else:
            out[f"camera {c.id}"] = OpenCVCamera(c.source, c.id, trigger_channel=c.trigger_channel)
    return out


def rig_from_config(cfg: RigConfig, plan=None, idle_after_s: float = 120.0):
    """A `drivers.Rig` of the configured real devices (trigger box, lights, turntable, cameras)."""
    missing = [k for k in ("trigger", "lights", "turntable") if not getattr(cfg, k)]
    if missing or not cfg.cameras:
        missing += [] if cfg.cameras else ["cameras"]
        raise ConfigError("configuration", f"a rig needs {', '.join(missing)} configured under [rig]")
    devs = open_devices(cfg)
    cams = [devs[f"camera {c.id}"] for c in cfg.cameras]
    return Rig(devs["trigger box"], devs["light controller"], devs["turntable"], cams, plan, idle_after_s)
