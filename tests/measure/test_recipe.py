"""Each archetype declares how it is measured (its catalog recipe); the measure stage reads it."""
from __future__ import annotations

import dataclasses

import pytest

import catalog
from catalog.recipe import READER_NAMES, MeasureRecipe
from pipeline.measure import UnmeasurableError, measure
from pipeline.measure.families import READERS, measure_initial
from pipeline.measure.silhouette import load_views, vertical_profile


def test_every_archetype_names_a_reader_the_stage_has():
    assert set(READERS) == set(READER_NAMES)
    for code in catalog.codes():
        r = catalog.get(code).recipe
        assert isinstance(r, MeasureRecipe), code
        assert r.reader in READERS, code
        assert 5 <= r.step_px <= 10, code            # the paper's 5 to 10 px
        params = {p.name for p in catalog.get(code).params}
        assert set(r.held_bands) <= params, code
        assert r.apical is None or r.apical in params, code
        assert (r.stations is not None) == any(n.startswith("width_") for n in params), code


@pytest.mark.parametrize("bad, what", [
    (dict(reader="cylinder"), "reader 'cylinder'"),
    (dict(stations="curvy"), "stations 'curvy'"),
    (dict(step_px=0), "step_px 0"),
])
def test_a_wrong_recipe_is_refused_naming_what(bad, what):
    with pytest.raises(ValueError, match=what):
        MeasureRecipe(**{"reader": "box", "step_px": 10, **bad})


def _profiles(job_factory, code, params=None):
    job, truth, _ = job_factory(code, params)
    v = load_views(job / "views")
    F, S = vertical_profile(v["front"]), vertical_profile(v["right"])
    zb = F.z_bottom
    for P in (F, S):
        P.z, P.z_top, P.z_bottom = P.z - zb, P.z_top - zb, P.z_bottom - zb
    return v, F, S, truth


def test_the_reader_and_its_settings_come_from_the_recipe(job_factory):
    _, F, S, truth = _profiles(job_factory, "020102")
    arch = catalog.get("020102")
    assert measure_initial(arch, F, S).values["corner_radius"] == 5.0
    moved = dataclasses.replace(arch, recipe=dataclasses.replace(arch.recipe, options={"corner_radius_start_mm": 7.5}))
    ini = measure_initial(moved, F, S)
    assert ini.values["corner_radius"] == 7.5
    assert ini.values["width"] == pytest.approx(truth["width"], abs=0.3)
    # read as a plain box, the rounded box gets no corner radius from the reader
    plain = dataclasses.replace(arch, recipe=catalog.get("020101").recipe)
    assert "corner_radius" not in measure_initial(plain, F, S).values


def test_an_archetype_without_a_recipe_is_unmeasurable_naming_it(job_factory, monkeypatch):
    views, F, S, _ = _profiles(job_factory, "020101")
    arch = dataclasses.replace(catalog.get("020101"), recipe=None)
    with pytest.raises(UnmeasurableError, match="020101 .*declares no measure recipe"):
        measure_initial(arch, F, S)
    monkeypatch.setattr(catalog, "get", lambda code: arch)
    with pytest.raises(UnmeasurableError, match="declares no measure recipe"):
        measure(views, "020101")
