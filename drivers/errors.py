"""The drivers' exception tree.

Every error names the device (``device`` attribute, also the start of the message) and what
was expected, so the station can turn it into a job state without a traceback::

    DriverError
     +-- ConfigError          bad URL, unknown backend, value outside the accepted range
     +-- DeviceNotFound       the port or host does not exist / refuses the connection
     +-- DeviceTimeout        the device did not answer in time
     |    +-- CameraTimeout   a camera delivered no image
     +-- ProtocolError        malformed, unexpected or corrupted reply
     +-- DeviceRefused        the device answered with an error code (trigger box ERR n,
     |                        Modbus exception response)
     +-- DeviceFault          the device reports a fault (over-temperature, stall, ...)
     +-- DeviceDisconnected   the link dropped (cable unplugged); the next call reconnects
     +-- DeviceAborted        an operation was cut short by an abort (e-stop): a fire sequence
     |                        ended ABORTED, a move stopped and left the axis un-homed
     +-- CaptureError         a rig capture failed; wraps the device error (``cause``)
          +-- CaptureAborted  the capture was aborted (e-stop); what it took is kept
"""
from __future__ import annotations


class DriverError(Exception):
    """Base of every error raised by `drivers`.

    Parameters
    ----------
    device : str
        Name of the device the error is about (``"trigger box socket://..."``).
    message : str
        What happened and what was expected.
    """

    def __init__(self, device: str, message: str):
        self.device = device
        self.detail = message
        super().__init__(f"{device}: {message}")


class ConfigError(DriverError, ValueError):
    """A URL, backend name or parameter value is not acceptable."""


class DeviceNotFound(DriverError):
    """The port does not exist, or the host refuses the connection."""


class DeviceTimeout(DriverError):
    """The device did not answer within the timeout."""


class CameraTimeout(DeviceTimeout):
    """A camera delivered no image within the timeout."""


class ProtocolError(DriverError):
    """The device sent something that is not a valid reply."""


class DeviceRefused(DriverError):
    """The device rejected the request with an error code.

    ``code`` is the device's error number (trigger box ``ERR n``; Modbus exception code).
    """

    def __init__(self, device: str, message: str, code: int):
        self.code = code
        super().__init__(device, message)


class DeviceFault(DriverError):
    """The device reports a fault condition (``faults`` lists them)."""

    def __init__(self, device: str, message: str, faults: tuple[str, ...] = ()):
        self.faults = tuple(faults)
        super().__init__(device, message)


class DeviceDisconnected(DriverError):
    """The link to the device dropped; the next call tries to reconnect."""


class DeviceAborted(DriverError):
    """An operation was cut short by an abort request (the e-stop), not by a device fault."""


class CaptureError(DriverError):
    """A rig capture failed.

    ``cause`` is the device error; ``captured`` lists the views saved before the failure
    (their images are on disk and listed in capture.json).
    """

    def __init__(self, device: str, message: str, cause: BaseException | None = None,
                 captured: list[str] | None = None):
        self.cause = cause
        self.captured = list(captured or [])
        super().__init__(device, message)


class CaptureAborted(CaptureError):
    """The capture was aborted (the e-stop): the devices were stopped, no further frame was
    taken, and the views saved before it are on disk, listed in capture.json (``status``
    ``aborted``). ``reason`` is the abort's reason (the e-stop's)."""

    def __init__(self, device: str, message: str, reason: str = "", cause: BaseException | None = None,
                 captured: list[str] | None = None):
        self.reason = reason
        super().__init__(device, message, cause, captured)
