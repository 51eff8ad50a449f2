"""All emulated devices of a station started together, and the real drivers wired to them."""
from __future__ import annotations

import tempfile
from pathlib import Path

from drivers.lights import ModbusLightController
from drivers.triggerbox import SerialTriggerBox
from drivers.turntable import SerialTurntable
from sim.devices.line import PtyLineServer, TcpLineServer
from sim.errors import RigError
from sim.devices.lights import LightModel, ModbusLightServer
from sim.devices.triggerbox import TriggerBoxModel
from sim.devices.turntable import TurntableModel


class EmulatedRig:
    """Trigger box and turntable on ptys (``line="pty"``, stable symlinks in ``link_dir``) or
    TCP (``line="tcp"``), light controller on Modbus ``lights="tcp"`` or ``"rtu"`` (pty pair).

    ``urls`` holds the addresses a configuration would name; `drivers` opens the real drivers.
    """

    def __init__(self, line: str = "pty", lights: str = "tcp", light_channels: int = 4,
                 speed_deg_s: float = 720.0, accel_deg_s2: float = 7200.0, link_dir: str | Path | None = None):
        if line not in ("pty", "tcp"):
            raise RigError(f"emulated rig: line transport {line!r}; expected 'pty' or 'tcp'")
        self.trigger_model = TriggerBoxModel()
        self.turntable_model = TurntableModel(speed_deg_s=speed_deg_s, accel_deg_s2=accel_deg_s2)
        self.light_model = LightModel(channels=light_channels)
        self._tmp = None
        if line == "pty":
            if link_dir is None:
                self._tmp = tempfile.TemporaryDirectory(prefix="station-emulated-")
                link_dir = self._tmp.name
            link_dir = Path(link_dir)
            self.trigger_server = PtyLineServer(self.trigger_model, "trigger box", link=link_dir / "ttyTRIG0")
            self.turntable_server = PtyLineServer(self.turntable_model, "turntable", link=link_dir / "ttyTURN0")
        else:
            self.trigger_server = TcpLineServer(self.trigger_model, "trigger box")
            self.turntable_server = TcpLineServer(self.turntable_model, "turntable")
        try:
            self.light_server = ModbusLightServer(self.light_model, transport=lights)
        except Exception:
            self.trigger_server.close()
            self.turntable_server.close()
            raise

    @property
    def urls(self) -> dict[str, str]:
        return {"trigger": self.trigger_server.url, "turntable": self.turntable_server.url,
                "lights": self.light_server.url}

    def drivers(self, timeout: float = 0.3):
        """(trigger box, light controller, turntable) real drivers connected to the emulators."""
        u = self.urls
        return (SerialTriggerBox(u["trigger"], timeout=timeout), ModbusLightController(u["lights"], timeout=timeout),
                SerialTurntable(u["turntable"], timeout=timeout))

    def close(self) -> None:
        for s in (self.trigger_server, self.turntable_server, self.light_server):
            s.close()
        if self._tmp is not None:
            self._tmp.cleanup()
            self._tmp = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
