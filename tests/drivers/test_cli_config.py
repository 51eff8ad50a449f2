"""`station rig selftest`, `station rig calibrate` and the device configuration."""
from __future__ import annotations

import sys

import pytest
from typer.testing import CliRunner

from drivers.config import load_rig_config
from drivers.errors import ConfigError
from sim.devices.line import TcpLineServer
from sim.devices.triggerbox import TriggerBoxModel
from station.cli import _load
from station.cli.apps import app

_load()
runner = CliRunner()


def test_selftest_emulated_prints_every_identity():
    r = runner.invoke(app, ["rig", "selftest"])
    assert r.exit_code == 0, r.output
    assert "trigger box: CSTB-8 s/n TB0001 fw 1.3.0" in r.output
    assert "light controller: CSLC-4 s/n unit 1 fw 2.4 at modbus+tcp://127.0.0.1:" in r.output
    assert "turntable: CSTT-360 s/n TT0001 fw 2.1.0" in r.output
    assert "selftest ok: 3 devices" in r.output


def test_selftest_missing_port_fails_clearly(tmp_path):
    cfg = tmp_path / "rig.toml"
    cfg.write_text('[rig]\ntrigger = "/dev/ttyNOPE7"\n')
    r = runner.invoke(app, ["rig", "selftest", "--config", str(cfg)])
    assert r.exit_code == 1
    assert "trigger box /dev/ttyNOPE7: cannot open port '/dev/ttyNOPE7'" in r.output


def test_selftest_configured_tcp_device(tmp_path):
    srv = TcpLineServer(TriggerBoxModel(serial="TB0042"))
    try:
        cfg = tmp_path / "rig.toml"
        cfg.write_text(f'[rig]\ntrigger = "{srv.url}"\ntimeout_s = 0.2\n')
        r = runner.invoke(app, ["rig", "selftest", "--config", str(cfg), "--json"])
        assert r.exit_code == 0, r.output
        assert '"serial": "TB0042"' in r.output
    finally:
        srv.close()


def test_selftest_bad_config(tmp_path):
    cfg = tmp_path / "rig.toml"
    cfg.write_text('[rig]\nlights = "http://x"\n')
    r = runner.invoke(app, ["rig", "selftest", "--config", str(cfg)])
    assert r.exit_code == 2 and "expected a modbus+tcp://host:port/unit" in r.output
    r = runner.invoke(app, ["rig", "selftest", "--config", str(tmp_path / "none.toml")])
    assert r.exit_code == 2 and "does not exist" in r.output


def test_calibrate_without_pipeline_module(tmp_path, monkeypatch):
    """A station built without rig calibration says so (here pipeline.calibrate made unimportable)."""
    monkeypatch.setitem(sys.modules, "pipeline.calibrate", None)
    r = runner.invoke(app, ["rig", "calibrate", str(tmp_path), "--out", str(tmp_path / "rig.json")])
    assert r.exit_code == 1 and "pipeline.calibrate" in r.output


def test_config_env_override(tmp_path, monkeypatch):
    cfg = tmp_path / "rig.toml"
    cfg.write_text('[rig]\ntrigger = "/dev/ttyACM0"\n[[rig.cameras]]\nid = "c00"\nbackend = "hotfolder"\nsource = "/tmp"\n')
    monkeypatch.setenv("STATION_RIG__TURNTABLE", "socket://10.0.0.2:4001")
    c = load_rig_config(cfg)
    assert c.trigger == "/dev/ttyACM0" and c.turntable == "socket://10.0.0.2:4001" and c.cameras[0].id == "c00"
    cfg.write_text('[rig]\ntimeout_s = -1\n')
    with pytest.raises(ConfigError, match="timeout_s"):
        load_rig_config(cfg)


def test_rig_from_config(tmp_path):
    from drivers.config import RigConfig, rig_from_config

    with pytest.raises(ConfigError, match="a rig needs lights, turntable, cameras configured"):
        rig_from_config(RigConfig(trigger="/dev/ttyACM0"))
    cfg = RigConfig(trigger="socket://127.0.0.1:9", lights="modbus+tcp://127.0.0.1:9/1",
                    turntable="socket://127.0.0.1:9",
                    cameras=[{"id": "c00", "backend": "hotfolder", "source": str(tmp_path)},
                             {"id": "c01", "backend": "opencv", "source": "0", "trigger_channel": 3}])
    rig = rig_from_config(cfg)
    assert [c.camera_id for c in rig.cameras] == ["c00", "c01"] and rig.cameras[1].trigger_channel == 3
    assert rig.cameras[0].trigger_channel == 0       # default: its index
