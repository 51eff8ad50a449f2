"""Fixtures of the simulated-rig tests: small captures on the CI rig."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

import catalog

#: The real scanned products (YCB, KIT) with their manifest, kept in the repository.
REAL_SCANS = Path(__file__).resolve().parents[2] / "validation" / "real-scans"


def catalog_code() -> str:
    """A catalog archetype to capture (the first box, else the first archetype)."""
    archs = list(catalog.archetypes())
    boxes = [a for a in archs if a.family == "02"]
    return (boxes or archs)[0].code


@pytest.fixture(scope="session")
def ci_capture(tmp_path_factory) -> Path:
    """A catalog product captured on the CI rig (640x480, 25 views), truth included."""
    from sim.capture import simulate_capture

    out = tmp_path_factory.mktemp("ci_capture")
    return simulate_capture(out, catalog_code(), rig="ci", seed=5, appearance="label")


def load_json(path: Path) -> dict:
    return json.loads(Path(path).read_text())


def view_camera(rig: dict, view: dict) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    cam = next(c for c in rig["cameras"] if c["id"] == view["camera"])
    return np.array(cam["K"]), np.array(cam["dist"]), np.array(view["R"]), np.array(view["t"])
