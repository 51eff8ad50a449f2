"""Stage helpers: stage.json, atomic output folders, config validation."""
from __future__ import annotations

import json
from dataclasses import dataclass

import pytest

from pipeline.errors import StageConfigError, PipelineError, StageInputError
from pipeline.stage import StageConfig, open_stage, option, read_stage


@dataclass
class DemoConfig(StageConfig):
    """A config for the tests."""

    scale: float = option(1.0, "A scale.", min=0.1, max=10.0)
    mode: str = option("a", "A mode.", choices=("a", "b"))


def test_stage_json_and_atomic_rename(tmp_path):
    with open_stage(tmp_path, "demo", inputs={"x": 1}, config=DemoConfig(scale=2.0)) as st:
        (st.dir / "out.txt").write_text("hello")
        st.warn("something to know")
        with st.timed("work"):
            pass
        st.outputs["out"] = "out.txt"
        assert not (tmp_path / "demo").exists()
    doc = json.loads((tmp_path / "demo" / "stage.json").read_text())
    assert doc["inputs"] == {"x": 1} and doc["config"] == {"scale": 2.0, "mode": "a"}
    assert doc["warnings"] == ["something to know"] and "work" in doc["timings_s"] and "total" in doc["timings_s"]
    assert (tmp_path / "demo" / "out.txt").read_text() == "hello"
    assert read_stage(tmp_path, "demo")["outputs"] == {"out": "out.txt"}
    assert DemoConfig.field_help()["scale"] == "A scale."


def test_failed_stage_leaves_the_previous_output(tmp_path):
    with open_stage(tmp_path, "demo", inputs={}, config=None) as st:
        (st.dir / "v1").write_text("1")
    with pytest.raises(RuntimeError):
        with open_stage(tmp_path, "demo", inputs={}, config=None) as st:
            (st.dir / "v2").write_text("2")
            raise RuntimeError("boom")
    assert sorted(p.name for p in (tmp_path / "demo").iterdir()) == ["stage.json", "v1"]
    assert [p.name for p in tmp_path.iterdir()] == ["demo"]  # no temporary folder left


def test_config_range_and_choices_are_checked(tmp_path):
    with pytest.raises(StageConfigError, match=r"DemoConfig.scale = 20.0 is out of range"):
        DemoConfig(scale=20.0).validate()
    with pytest.raises(StageConfigError, match="DemoConfig.mode = 'c' is not one of"):
        with open_stage(tmp_path, "demo", inputs={}, config=DemoConfig(mode="c")):
            pass
    assert not (tmp_path / "demo").exists()


def test_missing_stage_is_a_pipeline_error(tmp_path):
    with pytest.raises(StageInputError, match="stage 'reconstruct' has not finished") as exc:
        read_stage(tmp_path, "reconstruct")
    assert isinstance(exc.value, PipelineError)


def test_stage_json_records_the_tuning_constants_of_the_stages_package(tmp_path, monkeypatch):
    """What changes a result beyond the config is recorded: the module constants of the stage's
    package, each under the module that defines it (not where it is only imported), with its
    current value."""
    import json

    import pipeline.measure.candidate as cand
    import pipeline.measure.retries as retries
    import pipeline.measure.fit as fit
    from pipeline.measure import MeasureConfig
    from pipeline.stage import open_stage, tuning_constants

    with open_stage(tmp_path, "measure", {}, MeasureConfig()) as st:
        st.results["x"] = 1
    doc = json.loads((tmp_path / "measure" / "stage.json").read_text())
    const = doc["constants"]
    assert const["pipeline.measure.retries.RETRY_RMS_MM"] == retries.RETRY_RMS_MM
    assert const["pipeline.measure.fit.LOSS_SCALE_MM"] == fit.LOSS_SCALE_MM
    assert "pipeline.measure.candidate.LOSS_SCALE_MM" not in const      # imported there from fit
    assert const["pipeline.measure.candidate.DIAGONAL"] == pytest.approx([0.5 ** 0.5, 0.5 ** 0.5])
    assert all(isinstance(v, (int, float, list)) for v in const.values())
    monkeypatch.setattr(retries, "RETRY_RMS_MM", 0.5)
    assert tuning_constants("pipeline.measure")["pipeline.measure.retries.RETRY_RMS_MM"] == 0.5
    # a stage without a config of pipeline's records none
    with open_stage(tmp_path, "other", {}, None):
        pass
    assert "constants" not in json.loads((tmp_path / "other" / "stage.json").read_text())
