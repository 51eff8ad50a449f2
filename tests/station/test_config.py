"""Settings (TOML + STATION_* environment), the stage list, and the serve/worker commands' checks."""
from __future__ import annotations

from pathlib import Path

import pytest

from station.config import Settings, load_settings
from station.errors import SettingsError

DEPLOY = Path(__file__).resolve().parents[2] / "deploy"


@pytest.fixture(autouse=True)
def _clean_env(monkeypatch):
    import os

    for k in list(os.environ):
        if k.startswith("STATION_"):
            monkeypatch.delenv(k)


def test_embedded_default_is_sqlite_in_station_data_and_the_simulated_rig():
    s = load_settings()
    assert s.data_dir == Path("station-data")
    assert s.db_url == f"sqlite:///{(Path('station-data') / 'station.db').resolve()}"
    assert s.simulated and s.loopback and s.host == "127.0.0.1" and s.token is None
    assert s.stages == "station.stages:STAGES"
    assert s.sim.preset == "default"          # the rig `station bench` measures, not the reduced ci one
    s.check()


def test_toml_then_environment(tmp_path, monkeypatch):
    cfg = tmp_path / "station.toml"
    cfg.write_text('port = 9000\nworkers = 3\n[rig]\ntrigger = "socket://10.0.0.5:4001"\ntimeout_s = 0.8\n'
                   '[pipeline.reconstruct]\nvoxel_mm = 1.5\n')
    s = load_settings(cfg)
    assert (s.port, s.workers, s.rig.trigger, s.rig.timeout_s) == (9000, 3, "socket://10.0.0.5:4001", 0.8)
    assert s.pipeline == {"reconstruct": {"voxel_mm": 1.5}} and not s.simulated
    monkeypatch.setenv("STATION_PORT", "9100")
    monkeypatch.setenv("STATION_RIG__TRIGGER", "/dev/station-trigger")
    s = load_settings(cfg)
    assert s.port == 9100 and s.rig.trigger == "/dev/station-trigger" and s.rig.timeout_s == 0.8
    from drivers.config import RigConfig

    assert isinstance(s.rig, RigConfig)               # the device section is the drivers' own


def test_bad_values_name_the_field(tmp_path):
    cfg = tmp_path / "bad.toml"
    cfg.write_text("port = 70000\n")
    with pytest.raises(SettingsError, match="port"):
        load_settings(cfg)
    cfg.write_text("colour = 'blue'\n")
    with pytest.raises(SettingsError, match="colour"):
        load_settings(cfg)
    cfg.write_text("[rig\n")
    with pytest.raises(SettingsError, match="not valid TOML"):
        load_settings(cfg)
    with pytest.raises(SettingsError, match="does not exist"):
        load_settings(tmp_path / "missing.toml")
    with pytest.raises(SettingsError, match="token"):
        load_settings(host="192.168.1.10").check()
    with pytest.raises(SettingsError, match="calibration"):
        load_settings(rig={"trigger": "/dev/ttyACM0"}).check()
    with pytest.raises(SettingsError, match="voxel"):
        from station.stages import reconstruct_stage

        reconstruct_stage(tmp_path, load_settings(pipeline={"reconstruct": {"voxel": 1}}))


def test_the_stage_list():
    from station.db import STATES
    from station.stages import STAGES, load_stages

    assert STAGES[0].name == "capture"
    assert [s.name for s in STAGES][:3] == ["capture", "reconstruct", "views"]
    assert all(s.state in STATES for s in STAGES)
    assert len({s.name for s in STAGES}) == len(STAGES)
    assert load_stages("station.stages:STAGES") == STAGES
    with pytest.raises(SettingsError, match="cannot load"):
        load_stages("no.such.module:STAGES")


def test_serve_refuses_a_bad_configuration(tmp_path):
    from typer.testing import CliRunner

    from station.cli import _load
    from station.cli.apps import app

    _load()
    cfg = tmp_path / "net.toml"
    cfg.write_text(f'host = "0.0.0.0"\ndata_dir = "{tmp_path / "d"}"\n')
    r = CliRunner().invoke(app, ["serve", "--config", str(cfg)])
    assert r.exit_code == 2 and "token" in r.output
    r = CliRunner().invoke(app, ["worker", "--role", "painter"])
    assert r.exit_code == 2 and "role" in r.output


def test_example_configuration_of_a_real_rig_loads():
    s = load_settings(DEPLOY / "station.example.toml")
    assert not s.simulated and s.rig.trigger == "/dev/station-trigger" and s.rig.turntable == "/dev/station-rs485"
    assert s.rig.lights.startswith("modbus+tcp://") and [c.backend for c in s.rig.cameras] == ["hotfolder"] * 4
    assert s.calibration == Path("/etc/station/rig.json") and s.host == "0.0.0.0"
    assert isinstance(s, Settings)
