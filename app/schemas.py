"""Request and response models of the API (pydantic)."""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field


class _Out(BaseModel):
    model_config = ConfigDict(extra="ignore", frozen=True)


class SourceOut(_Out):
    """An uploaded drive: a video file or an image folder, with an optional track."""

    id: str
    name: str
    kind: str  # "video" | "images"
    frames: int
    fps: float
    width: int
    height: int
    duration_s: float
    codec: str
    bytes: int
    has_track: bool
    created_at: float


class MapCreate(BaseModel):
    """Build a key-frame map from a source (see vizloc.keyframes.MapBuildConfig)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    source_id: str
    keyframe_spacing_m: float = Field(1.0, gt=0)
    keyframe_every: int | None = Field(None, ge=1)
    spacing_m: float | None = Field(None, gt=0, description="frame spacing without a track")
    use_track: bool = Field(True, description="geo-reference with the source's track")
    min_texture: float = Field(0.02, ge=0)
    start: int = Field(0, ge=0)
    stop: int | None = Field(None, ge=1)
    stride: int = Field(1, ge=1)


class MapOut(_Out):
    id: str
    source_id: str
    status: str
    frames_read: int
    frames_total: int
    keyframes: int
    config: dict[str, Any]
    error: str | None
    created_at: float
    updated_at: float


class RunCreate(BaseModel):
    """Localize a query source against a map (see vizloc.engine.LocalizeConfig)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    map_id: str
    query_id: str
    truth: Literal["none", "index", "track"] = Field(
        "none", description="ground truth: none, frame index, or the query source's track"
    )
    tolerance: float | None = Field(None, gt=0)
    scorer: str = "patch-sad"
    particles: int = Field(2000, ge=10, le=1_000_000)
    seed: int = Field(0, ge=0)
    start: int = Field(0, ge=0)
    stop: int | None = Field(None, ge=1)
    stride: int = Field(1, ge=1)
    delay_s: float = Field(0.0, ge=0, le=10, description="wait between steps (live demos)")
    start_paused: bool = False


class RunOut(_Out):
    id: str
    map_id: str
    query_id: str
    status: Literal["queued", "running", "paused", "done", "failed", "interrupted"]
    steps: int
    total: int
    progress: float
    truth: str | None
    seed: int
    config: dict[str, Any]
    metrics: dict[str, Any] | None
    error: str | None
    created_at: float
    updated_at: float
    started_at: float | None
    finished_at: float | None


class Match(_Out):
    keyframe: int
    score: float
    s_m: float
    frame_index: int


class StepOut(_Out):
    """One filter step. ``particles`` holds ``s_m``, ``v_mps`` and ``log_w`` lists (N,)."""

    step: int
    frame_index: int
    t_s: float
    estimate_s_m: float
    estimate_xy_m: list[float]
    estimate_yaw_rad: float
    estimate_frame: float
    spread_m: float
    ess: float
    resampled: bool
    injected: int
    converged: bool
    truth_s_m: float | None
    truth_frame: float | None
    truth_xy_m: list[float] | None
    error: float | None
    error_unit: str | None
    n_particles: int
    top: list[Match]
    particles: dict[str, list[float]] | None = None


class SceneIn(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    run_id: str
    step: int = Field(ge=0)


class ConfigOut(_Out):
    viser_port: int | None
    data_dir: str
