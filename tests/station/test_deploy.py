"""The service started from deploy/station.example.toml, the real-rig path: the real drivers
talk to the emulated trigger box, turntable (ptys) and Modbus light controller standing in at
the configured addresses, and a tether writes each camera's image into its hot folder when
its trigger channel fires."""
from __future__ import annotations

import json
import queue
import threading
from pathlib import Path

import cv2
import numpy as np

DEPLOY = Path(__file__).resolve().parents[2] / "deploy"


class Tether:
    """Stands in for the cameras' tethering software: on each fire of channel ``ch`` it writes
    ``<id>_<seq>.png`` into the hot folder of the camera on that channel. The image encodes
    the camera, the fire and the turntable angle so the test can check where it went."""

    def __init__(self, folders: dict[str, Path], channels: dict[str, int], turntable):
        self.folders, self.channels, self.turntable = folders, channels, turntable
        self.q: queue.Queue = queue.Queue()
        self.t = threading.Thread(target=self._run, daemon=True)
        self.t.start()

    def on_fire(self, channel: int, seq: int, t: float) -> None:
        self.q.put((channel, seq, self.turntable.position_deg()))

    def _run(self) -> None:
        while (item := self.q.get()) is not None:
            channel, seq, deg = item
            for cam, ch in self.channels.items():
                if ch == channel:
                    img = np.zeros((120, 160, 3), np.uint8)
                    img[..., 0], img[..., 1], img[..., 2] = int(cam[1:]) * 40, seq % 256, int(round(deg)) % 256
                    tmp = self.folders[cam] / f".{cam}_{seq:04d}.png"
                    cv2.imwrite(str(tmp), img)
                    tmp.rename(self.folders[cam] / f"{cam}_{seq:04d}.png")

    def close(self) -> None:
        self.q.put(None)
        self.t.join(timeout=5)


def test_service_from_the_example_configuration_with_emulated_devices(tmp_path, monkeypatch):
    from sim.devices.rig import EmulatedRig
    from sim.rig import build_rig, write_rig_json

    from station.config import load_settings
    from tests.station.conftest import FAKE_STAGES, Station

    example = (DEPLOY / "station.example.toml").read_text()
    base = load_settings(DEPLOY / "station.example.toml")
    cams = [c.id for c in base.rig.cameras]
    rig = build_rig("example", 160, 120, base.capture_angles_deg, rings=(("mid", 30.0, 0.0, 80.0),),
                    per_ring=len(cams), top=False)
    calibration = tmp_path / "rig.json"
    write_rig_json(calibration, rig, rig.views())
    folders = {c: tmp_path / "tether" / c for c in cams}
    for f in folders.values():
        f.mkdir(parents=True)
    (tmp_path / "dev").mkdir()
    with EmulatedRig(line="pty", lights="tcp", link_dir=tmp_path / "dev") as emu:
        u = emu.urls
        text = (example.replace('trigger = "/dev/station-trigger"', f'trigger = "{u["trigger"]}"')
                .replace('turntable = "/dev/station-rs485"', f'turntable = "{u["turntable"]}"')
                .replace('lights = "modbus+tcp://192.168.50.20:502/1"', f'lights = "{u["lights"]}"')
                .replace("/srv/station/tether", str(tmp_path / "tether"))
                .replace('"/etc/station/rig.json"', f'"{calibration}"')
                .replace('"/var/lib/station"', f'"{tmp_path / "data"}"'))
        assert text.count(str(tmp_path)) >= 6          # every address was stood in for
        cfg = tmp_path / "station.toml"
        cfg.write_text(text)
        monkeypatch.setenv("STATION_TOKEN", "example-station-token-0001")
        settings = load_settings(cfg, stages=FAKE_STAGES, poll_s=0.05, health_s=0.5)
        assert not settings.simulated and settings.host == "0.0.0.0"
        tether = Tether(folders, {c.id: c.trigger_channel for c in settings.rig.cameras}, emu.turntable_model)
        emu.trigger_model.add_fire_listener(tether.on_fire)
        st = Station(settings)
        try:
            auth = {"Authorization": "Bearer example-station-token-0001"}
            assert st.client.post("/api/v1/captures", json={"sku": "REAL-1"}).status_code == 401
            r = st.client.post("/api/v1/captures", json={"sku": "REAL-1"}, headers=auth)
            assert r.status_code == 202
            st.start_worker()
            job = st.wait(r.json()["id"], timeout=60)
            assert job["state"] == "done", job
            folder = Path(st.store.get(job["id"]).folder) / "capture"
            meta = json.loads((folder / "capture.json").read_text())
            assert meta["status"] == "ok" and meta["simulated"] is False
            assert set(meta["devices"]) == {"trigger box", "light controller", "turntable"}
            assert json.loads((folder / "rig.json").read_text()) == json.loads(calibration.read_text())
            n_pos = len(settings.capture_angles_deg)
            assert len(meta["views"]) == len(cams) * n_pos
            for v in meta["views"]:
                img = cv2.imread(str(folder / v["image"]))
                b, g, r_ = int(img[0, 0, 0]), int(img[0, 0, 1]), int(img[0, 0, 2])
                assert b == int(v["camera"][1:]) * 40                       # this camera's image
                assert g == v["fire_seq"] % 256                             # from this fire
                assert r_ == int(round(v["turntable_deg"])) % 256           # at this position
            assert meta["light_levels"] and all(li["level"] == 1.0 for li in meta["light_levels"])
            assert not any(emu.light_model.levels())                         # idle after the capture
            devs = {d["name"]: d for d in st.client.get("/api/v1/devices").json()["devices"]}
            assert all(devs[f"camera {c}"]["ok"] for c in cams) and devs["trigger box"]["ok"]
        finally:
            st.close()
            emu.trigger_model.remove_fire_listener(tether.on_fire)
            tether.close()
