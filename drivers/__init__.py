"""Device interfaces and real drivers of the capture rig.

Interfaces (`drivers.interfaces`): `TriggerBox`, `LightController`, `Turntable`, `Camera`;
the `Rig` (`drivers.rig`) runs a capture with them. Real drivers: `SerialTriggerBox`,
`SerialTurntable` (line protocol over pyserial), `ModbusLightController` (pymodbus),
`HotFolderCamera`, `OpenCVCamera`. Wire protocols: ``drivers/PROTOCOL.md``. Errors:
`drivers.errors` (rooted in `DriverError`).
"""
from drivers.errors import (CameraTimeout, CaptureAborted, CaptureError, ConfigError, DeviceAborted,
                            DeviceDisconnected, DeviceFault, DeviceNotFound, DeviceRefused, DeviceTimeout, DriverError,
                            ProtocolError)
from drivers.interfaces import (Camera, FireReport, Frame, Identity, LightController, LightStatusReport, Shot,
                                TriggerBox, Turntable, TurntablePosition)
from drivers.rig import Abort, CapturePlan, CaptureResult, Rig, emergency_stop, view_name

__all__ = [
    "CameraTimeout", "CaptureAborted", "CaptureError", "ConfigError", "DeviceAborted", "DeviceDisconnected",
    "DeviceFault", "DeviceNotFound", "DeviceRefused", "DeviceTimeout", "DriverError", "ProtocolError",
    "Camera", "FireReport", "Frame", "Identity", "LightController", "LightStatusReport", "Shot", "TriggerBox",
    "Turntable", "TurntablePosition", "Abort", "CapturePlan", "CaptureResult", "Rig", "emergency_stop", "view_name",
]
