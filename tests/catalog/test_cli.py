"""`station catalog ...` through the console entry point."""
from __future__ import annotations

import json
import subprocess
import sys

import pytest


def station(*args, check=False):
    return subprocess.run([sys.executable, "-m", "station", *args], capture_output=True, text=True, check=check)


def test_catalog_list_json():
    r = station("catalog", "list", "--json", check=True)
    data = json.loads(r.stdout)
    assert data["count"] >= 30
    assert {a["family"] for a in data["archetypes"]} == {"01", "02", "03", "04", "05"}
    first = data["archetypes"][0]["parameters"][0]
    assert {"name", "unit", "min", "max", "default", "view"} <= set(first)


def test_catalog_build_writes_outputs(tmp_path):
    r = station("catalog", "build", "030101", "--set", "height=140", "--set", "cap_diameter=24",
                "--out", str(tmp_path), "--json", check=True)
    out = json.loads(r.stdout)
    assert out["parameters"]["height"] == 140 and out["parameters"]["cap_diameter"] == 24
    for name in ("model.step", "model.glb", "model.obj", "model.stl", "params.json"):
        assert (tmp_path / name).stat().st_size > 0


@pytest.mark.parametrize("args, needle", [
    (["catalog", "build", "030101", "--set", "height=9999"], "'height' = 9999"),
    (["catalog", "build", "030101", "--set", "height"], "NAME=VALUE"),
    (["catalog", "build", "999999"], "nearest valid codes"),
    (["catalog", "build", "020101", "--rotational"], "no rotational development"),
])
def test_catalog_build_bad_input_exits_2(tmp_path, args, needle):
    r = station(*args, "--out", str(tmp_path / "o"))
    assert r.returncode == 2, r.stderr
    assert needle in r.stderr
    assert not (tmp_path / "o" / "model.step").exists()


def test_every_command_has_help():
    for cmd in (["catalog", "list"], ["catalog", "build"], ["catalog", "render"], ["sim"], ["rig"],
                ["process"], ["bench"], ["train"], ["serve"]):
        r = station(*cmd, "--help")
        assert r.returncode == 0, (cmd, r.stderr)
