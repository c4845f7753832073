"""Request and response models of the API (pydantic)."""

from __future__ import annotations

from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field

from vizloc.preprocess import TEXTURE_MIN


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
    keyframe_spacing_m: Annotated[float, Field(gt=0)] = 1.0
    keyframe_every: Annotated[int | None, Field(ge=1)] = None
    spacing_m: Annotated[float | None, Field(gt=0, description="frame spacing without a track")] = (
        None
    )
    use_track: Annotated[bool, Field(description="geo-reference with the source's track")] = True
    min_texture: Annotated[float, Field(ge=0)] = TEXTURE_MIN
    start: Annotated[int, Field(ge=0)] = 0
    stop: Annotated[int | None, Field(ge=1)] = None
    stride: Annotated[int, Field(ge=1)] = 1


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
    truth: Annotated[
        Literal["none", "index", "track"],
        Field(description="ground truth: none, frame index, or the query source's track"),
    ] = "none"
    tolerance: Annotated[float | None, Field(gt=0)] = None
    scorer: str = "patch-sad"
    particles: Annotated[int, Field(ge=10, le=1_000_000)] = 2000
    seed: Annotated[int, Field(ge=0)] = 0
    start: Annotated[int, Field(ge=0)] = 0
    stop: Annotated[int | None, Field(ge=1)] = None
    stride: Annotated[int, Field(ge=1)] = 1
    delay_s: Annotated[float, Field(ge=0, le=10, description="wait between steps (live demos)")] = (
        0.0
    )
    start_paused: bool = False


class RunOut(_Out):
    id: str
    map_id: str
    query_id: str
    status: Literal["queued", "running", "paused", "done", "failed", "interrupted", "corrupt"]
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
    step: Annotated[int, Field(ge=0)]


class ConfigOut(_Out):
    viser_port: int | None
    data_dir: str
