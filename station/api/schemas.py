"""Request and response bodies of the REST API."""
from __future__ import annotations

from typing import Annotated, Any, Literal

from pydantic import BaseModel, Field, field_validator

from station.stages import relative_paths

#: A parameter value: a finite number (true/false, text, NaN and Infinity are refused).
ParamValue = Annotated[float, Field(strict=True, allow_inf_nan=False)]


class CaptureCreate(BaseModel):
    sku: str = Field(..., min_length=1, max_length=128, description="The product's SKU (typed or scanned).")
    name: str = Field("", max_length=256, description="A readable name (default: the imported SKU's).")


class JobPublic(BaseModel):
    id: int
    sku: str
    name: str
    source: str
    state: str
    stage: str | None
    next_stage: str | None
    error: str | None
    failed_stage: str | None
    failed_device: str | None
    timings_s: dict[str, Any]
    archetype: str | None
    confidence: float | None
    review: str | None
    review_note: str | None
    attempts: int
    created_at: str | None
    updated_at: str | None
    started_at: str | None
    finished_at: str | None
    updated_ts: float

    @field_validator("error")
    @classmethod
    def _relative_paths(cls, v: str | None) -> str | None:
        """Paths in the reason are relative to the job folder (never where the server keeps it)."""
        return relative_paths(v) if v else v


class JobDetail(JobPublic):
    report: dict[str, Any] | None = None
    queue_position: int | None = None
    files: dict[str, list[str]] = Field(default_factory=dict, description="Images and views, paths in the job folder.")


class JobList(BaseModel):
    total: int
    jobs: list[JobPublic]
    counts: dict[str, int]


class Rerun(BaseModel):
    stage: str = Field(..., description="Stage to run again (it and every later one).")


class Override(BaseModel):
    archetype: str | None = Field(None, description="Six-digit archetype code.")
    parameters: dict[str, ParamValue] | None = Field(
        None, description="Parameter name -> value (a finite number, in the parameter's unit), checked against the "
                          "archetype's schema (the one given, else the job's): name, range and constraints.")


class Review(BaseModel):
    decision: Literal["approve", "reject"]
    note: str | None = Field(None, max_length=2000)


class Estop(BaseModel):
    reason: str = Field("operator", max_length=500)
