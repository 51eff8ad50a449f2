"""The station's settings: one pydantic-settings object from a TOML file and ``STATION_*`` variables.

With no file and no variables the embedded default runs everything on this machine: SQLite
in ``./station-data``, the simulated rig (emulated trigger box, turntable and lights, cameras
rendered by the simulator), one processing worker, the dashboard on 127.0.0.1:8000.

Environment variables override the file; nested fields use ``__``:
``STATION_PORT=8080``, ``STATION_RIG__TRIGGER=/dev/station-trigger``, ``STATION_SIM__WIDTH=320``.
The ``[rig]`` section is the device configuration of `drivers.config` (`RigConfig`).
"""
from __future__ import annotations

import ipaddress
import tomllib
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, Field, SecretStr, ValidationError, field_validator
from pydantic_settings import BaseSettings, PydanticBaseSettingsSource, SettingsConfigDict

from drivers.config import RigConfig
from station.errors import SettingsError

#: Shortest operator token `Settings.check` accepts.
MIN_TOKEN_LENGTH = 16


class SimSettings(BaseModel):
    """The simulated rig used when ``[rig]`` names no device."""

    preset: Literal["default", "ci"] = Field("default", description="Rig preset of the simulator "
                                             "(sim.rig.rig_preset): the station's own rig, the one "
                                             "`station bench` measures; ``ci`` is the reduced one of the tests.")
    width: int | None = Field(None, ge=32, le=8192, description="Camera width, px (None: the preset's).")
    height: int | None = Field(None, ge=32, le=8192, description="Camera height, px (None: the preset's).")
    turntable_deg: list[float] | None = Field(None, description="Turntable positions, degrees (None: the preset's).")
    product: str | None = Field(None, description="What is on the plate: an archetype code, a mesh file, or "
                                "None for a catalog product drawn from the SKU.")
    timeout_s: float = Field(0.5, gt=0, description="Reply timeout of the emulated devices' drivers, seconds.")
    truth: bool = Field(True, description="Also write the capture's ground truth (truth/: mesh, masks, depth), "
                        "which the validate stage compares the model with.")
    image_timeout_s: float = Field(30.0, gt=0, description="How long the rig waits for each camera's image, s.")


class Settings(BaseSettings):
    """Everything the service, its workers and the dashboard read."""

    model_config = SettingsConfigDict(env_prefix="STATION_", env_nested_delimiter="__", extra="forbid")

    data_dir: Path = Field(Path("station-data"), description="Job folders, database (SQLite default), uploads.")
    database_url: str | None = Field(None, description="SQLAlchemy URL; None: sqlite:///<data_dir>/station.db.")
    host: str = Field("127.0.0.1", description="Address the dashboard binds to. Any non-loopback "
                      "address requires `token`.")
    port: int = Field(8000, ge=1, le=65535)
    token: SecretStr | None = Field(None, description="Operator token: required for operator actions "
                                    "(Authorization: Bearer, or the dashboard login) on a non-loopback bind.")
    workers: int = Field(1, ge=0, le=64, description="Processing workers (each runs one job at a time).")
    spawn_workers: bool = Field(True, description="`station serve` starts the capture worker and the "
                                "processing workers as child processes (False: run `station worker`).")
    max_upload_mb: float = Field(512.0, gt=0, description="Largest accepted upload, MiB.")
    max_unpacked_mb: float = Field(2048.0, gt=0, description="Largest total size of an upload's unpacked files, MiB.")
    max_members: int = Field(20000, ge=1, description="Most files an uploaded archive may hold.")
    max_image_megapixels: float = Field(100.0, gt=0, description="Largest image of an upload (width x height, "
                                        "megapixels), read from the image header before anything is decoded.")
    max_capture_megapixels: float = Field(4000.0, gt=0, description="Largest total of an upload's images "
                                          "(megapixels).")
    allowed_hosts: list[str] = Field(default_factory=lambda: ["localhost", "127.0.0.1", "::1"],
                                     description="Names the station answers to (the Host header); requests "
                                     "naming another host are refused (DNS rebinding). `host` and IP addresses "
                                     "are always accepted; \"*\" accepts any name.")
    trusted_proxies: list[str] = Field(default_factory=list, description="Addresses of reverse proxies whose "
                                       "X-Forwarded-For / X-Forwarded-Proto headers are believed (the client's "
                                       "address for the login limit, https for the Secure cookie).")
    login_attempts: int = Field(5, ge=1, le=1000, description="Failed logins (or wrong API tokens) from one "
                                "address before it has to wait; each further failure doubles the wait.")
    login_lockout_max_s: float = Field(300.0, gt=0, description="Longest wait after failed logins, s.")
    session_hours: float = Field(12.0, gt=0, le=24 * 31, description="How long a dashboard login lasts, hours.")
    lease_s: float = Field(15.0, gt=0, description="A running job whose worker has not reported for this "
                           "long is taken over by another worker (resumed from its last finished stage).")
    estop_watch_s: float = Field(0.05, gt=0, le=0.4, description="How often the capture worker looks at the "
                                 "e-stop (the station's flag, the trigger box's hardware input) while a capture "
                                 "runs, s: an engaged e-stop stops the rig within this plus the stop commands' "
                                 "round trip (the bound is 0.5 s).")
    max_crashes: int = Field(3, ge=1, le=100, description="A job whose worker crashed this many times while "
                             "running it (taken over after its lease expired or its process died) fails with "
                             "that reason instead of being run again.")
    poll_s: float = Field(0.5, gt=0, description="How often idle workers and the live feed look for changes, s.")
    health_s: float = Field(10.0, gt=0, description="How often the capture worker checks the devices when idle, s.")
    review_confidence: float = Field(0.6, ge=0, le=1, description="Jobs whose catalogable decision the classifier "
                                     "made with less confidence go to needs_review (whatever the stages say; the "
                                     "first and second levels are weighed by the measure stage's review).")
    stages: str = Field("station.stages:STAGES", description="module:attribute of the ordered stage list.")
    calibration: Path | None = Field(None, description="rig.json of the real rig (from `station rig calibrate`).")
    capture_angles_deg: list[float] | None = Field(None, description="Turntable positions of a real-rig "
                                                   "capture (None: the calibration's).")
    sim: SimSettings = Field(default_factory=SimSettings)
    rig: RigConfig = Field(default_factory=RigConfig)
    pipeline: dict[str, dict[str, Any]] = Field(default_factory=dict, description="Per-stage options, "
                                                "e.g. [pipeline.reconstruct] voxel_mm = 1.0.")

    @field_validator("host")
    @classmethod
    def _host(cls, v: str) -> str:
        if not v.strip():
            raise ValueError("host must not be empty")
        return v.strip()

    @classmethod
    def settings_customise_sources(cls, settings_cls, init_settings: PydanticBaseSettingsSource,
                                   env_settings: PydanticBaseSettingsSource, dotenv_settings, file_secret_settings):
        # the environment overrides the file (whose values arrive as init arguments)
        return env_settings, init_settings

    # ------------------------------------------------------------------ derived
    @property
    def db_url(self) -> str:
        return self.database_url or f"sqlite:///{(self.data_dir / 'station.db').resolve()}"

    @property
    def jobs_dir(self) -> Path:
        return self.data_dir / "jobs"

    @property
    def loopback(self) -> bool:
        """Whether the dashboard binds to this machine only (no login needed)."""
        if self.host == "localhost":
            return True
        try:
            return ipaddress.ip_address(self.host).is_loopback
        except ValueError:
            return False

    @property
    def simulated(self) -> bool:
        return self.rig.simulated

    def check(self) -> None:
        """Refuse combinations that would be unsafe or cannot work."""
        if self.token is not None and len(self.token.get_secret_value().strip()) < MIN_TOKEN_LENGTH:
            raise SettingsError(f"token is {len(self.token.get_secret_value().strip())} characters long; the station "
                                f"token needs at least {MIN_TOKEN_LENGTH} so that it cannot be guessed (e.g. "
                                "`python -c 'import secrets; print(secrets.token_urlsafe(24))'`)")
        if not self.loopback and self.token is None:
            raise SettingsError(f"host {self.host!r} is not a loopback address: set a token "
                                "(STATION_TOKEN or `token = ...`) so that operator actions need a login")
        from station.stages import check_pipeline, load_stages

        check_pipeline(self.pipeline, load_stages(self.stages))
        if not self.simulated and self.calibration is None:
            raise SettingsError("a real rig ([rig] names devices) needs `calibration` = the rig.json of "
                                "`station rig calibrate`")


def load_settings(path: str | Path | None = None, **overrides: Any) -> Settings:
    """Settings from the TOML file ``path`` (optional), ``STATION_*`` variables and ``overrides``.

    Raises `SettingsError` naming the file and the field when a value is wrong.
    """
    data: dict[str, Any] = {}
    if path is not None:
        p = Path(path)
        if not p.is_file():
            raise SettingsError(f"configuration file {p} does not exist")
        try:
            data = tomllib.loads(p.read_text())
        except tomllib.TOMLDecodeError as exc:
            raise SettingsError(f"{p} is not valid TOML: {exc}") from None
    data.update(overrides)
    try:
        settings = Settings(**data)
    except ValidationError as exc:
        errs = "; ".join(f"{'.'.join(map(str, e['loc']))}: {e['msg']}" for e in exc.errors())
        raise SettingsError(f"{path or 'settings'}: {errs}") from None
    if overrides.get("token") is None and settings.token is not None and not settings.token.get_secret_value():
        settings.token = None
    return settings
