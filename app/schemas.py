"""Request and response models of the API (pydantic).

Request bodies are validated strictly (``strict=True``): an integer field takes a JSON
integer only — ``false``, ``1.0`` and ``"1"`` are 422 naming the field (pydantic's lax mode
read ``{"start": false}`` as 0) — a boolean takes ``true``/``false`` only; a number field
takes integers and decimals. Ranges that depend on two fields (``start < stop``) are checked
by model validators here; those that depend on the catalogue (``start`` within the source's
frames) by the routes, both before anything is queued.
"""

from __future__ import annotations

from typing import Annotated, Any, Literal

from pydantic import (
    AliasChoices,
    BaseModel,
    ConfigDict,
    Discriminator,
    Field,
    Tag,
    ValidationInfo,
    field_validator,
)

from vizloc.route.preprocess import TEXTURE_MIN
from vizloc.run.driver import RunStatus

SEED_MAX = 2**63 - 1  # the catalogue keeps the seed as a SQLite INTEGER (signed 64-bit)


def _stop_after_start(stop: int | None, info: ValidationInfo) -> int | None:
    """``stop`` (exclusive) must leave at least one frame after ``start`` (a 422 at ``stop``)."""
    start = info.data.get("start")  # absent when start itself was invalid
    if stop is not None and isinstance(start, int) and stop <= start:
        raise ValueError(f"stop ({stop}) must be greater than start ({start}): no frame between")
    return stop


# the particle count; ``particles`` (its name before) is still read
_N_PARTICLES = AliasChoices("n_particles", "particles")


class _In(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, strict=True)


class _Out(BaseModel):
    model_config = ConfigDict(extra="ignore", frozen=True)


class SourceOut(_Out):
    """An uploaded drive (a video file or an image folder, with an optional track) or a SLAM
    laser log (``kind`` ``slam``: ``frames`` = scans, ``width`` = beams per scan, ``codec`` = the
    log format ``carmen`` | ``intel_raw`` | ``sensor_csv``, ``has_track`` = truth poses)."""

    id: str
    name: str
    kind: str  # "video" | "images" | "slam"
    frames: int
    fps: float
    width: int
    height: int
    duration_s: float
    codec: str
    bytes: int
    has_track: bool
    truth_table: str | None = None  # the uploaded truth table's file name (PUT …/truth)
    feeds: str  # the kind of run it is the input of ("visual", "slam")
    created_at: float


class MapCreate(_In):
    """Build a key-frame map from a source (see vizloc.route.keyframes.MapBuildConfig)."""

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

    _stop = field_validator("stop")(_stop_after_start)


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


class RunCreate(_In):
    """Localize a query source against a map (see vizloc.route.engine.LocalizeConfig)."""

    kind: Literal["visual"] = "visual"
    map_id: str
    query_id: str
    truth: Annotated[
        Literal["none", "index", "track", "table"],
        Field(
            description="ground truth: none, frame index, the query source's track, or its "
            "truth table (a frame,ref_frame CSV or VPR-Bench .npy: PUT /api/sources/{id}/truth)"
        ),
    ] = "none"
    tolerance: Annotated[float | None, Field(gt=0)] = None
    scorer: str = "combined"
    n_particles: Annotated[int, Field(ge=10, le=1_000_000, validation_alias=_N_PARTICLES)] = 2000
    seed: Annotated[int, Field(ge=0, le=SEED_MAX)] = 0
    start: Annotated[int, Field(ge=0)] = 0
    stop: Annotated[int | None, Field(ge=1)] = None
    stride: Annotated[int, Field(ge=1)] = 1
    config: Annotated[
        dict[str, Any] | None,
        Field(
            description="parameters nested like LocalizeConfig, as a --config file's [localize] "
            'table (e.g. {"filter": {"likelihood_lambda": 0.4}}; dotted keys work too); the '
            "fields above, when given, override it; a wrong key, type or value is 422 naming it"
        ),
    ] = None
    delay_s: Annotated[float, Field(ge=0, le=10, description="wait between steps (live demos)")] = (
        0.0
    )
    start_paused: bool = False

    _stop = field_validator("stop")(_stop_after_start)


class OdometryNoiseIn(_In):
    """Gaussian noise added to every odometry increment (for logs whose odometry is the truth)."""

    sigma_xy_m: Annotated[float, Field(ge=0, le=10)] = 0.0
    sigma_yaw_rad: Annotated[float, Field(ge=0, le=3.2)] = 0.0


class SlamRunCreate(_In):
    """PF-SLAM over a SLAM log source (see vizloc.slam.pf_slam.SlamConfig).

    ``params`` is nested like ``SlamConfig`` (``{"grid": {"cell_m": 0.1}, "beta": 0.5}``), the
    same as a ``vizloc slam --params`` file; ``n_particles`` overrides ``params.n_particles``.
    """

    kind: Literal["slam"]
    source_id: str
    n_particles: Annotated[int, Field(ge=1, le=100_000, validation_alias=_N_PARTICLES)] = 30
    seed: Annotated[int, Field(ge=0, le=SEED_MAX)] = 0
    odometry_noise: OdometryNoiseIn | None = None
    max_scans: Annotated[int | None, Field(ge=1)] = None
    snapshot_every: Annotated[
        int, Field(ge=1, le=10_000, description="a full grid every this many steps")
    ] = 50
    params: dict[str, Any] | None = None
    delay_s: Annotated[float, Field(ge=0, le=10, description="wait between steps (live demos)")] = (
        0.0
    )
    start_paused: bool = False


def _run_kind(value: Any) -> str:
    kind = value.get("kind", "visual") if isinstance(value, dict) else getattr(value, "kind", None)
    return kind if kind in ("visual", "slam") else "visual"


AnyRunCreate = Annotated[
    Annotated[RunCreate, Tag("visual")] | Annotated[SlamRunCreate, Tag("slam")],
    Discriminator(_run_kind),
]


class RunOut(_Out):
    id: str
    kind: Literal["visual", "slam"] = "visual"
    map_id: str | None
    query_id: str
    status: RunStatus
    label: str  # what the run is on: its map, or the kind's name for a run without one
    quality: str | None  # its result in a few words (median error, ATE), once it has metrics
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
    parent_id: str | None = None  # a fork: the run it shares its first steps with
    fork_step: int | None = None  # … up to and including this step
    name: str | None = None
    sweep_id: str | None = None  # a sweep's trial: the sweep …
    trial: str | None = None  # … and the trial's id in its spec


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
    localization: Literal["searching", "localized", "lost"]
    outside_map: bool
    standing: bool
    truth_s_m: float | None
    truth_frame: float | None
    truth_xy_m: list[float] | None
    error: float | None
    error_unit: str | None
    n_particles: int
    top: list[Match]
    particles: dict[str, list[float]] | None = None


class SlamStepOut(_Out):
    """One PF-SLAM step. Poses are ``[x_m, y_m, yaw_rad]`` in the map frame (the first scan at
    the origin); ``truth_pose`` is the log's truth moved into that frame at the first step with
    truth (null where the log has none) and ``error_m`` the estimate's distance to it.
    ``grid_*`` place the occupancy grid of this step (``…/grid.png``): cell ``(row, col)``
    covers ``x ∈ origin_x + col·cell``, ``y ∈ origin_y + row·cell``. ``particles`` holds
    ``x_m``, ``y_m``, ``yaw_rad`` and ``log_w`` lists (N,)."""

    kind: Literal["slam"] = "slam"
    step: int
    scan_index: int
    t_s: float
    pose: list[float]
    dead_reckoning: list[float]
    truth_pose: list[float] | None
    error_m: float | None
    ess: float
    resampled: bool
    score: float
    n_match_beams: int
    n_particles: int
    best_index: int = Field(
        description="the particle at the estimate: the densest one, whose neighbourhood's "
        "weighted mean is `pose` (configuration `estimate`)"
    )
    grid_shape: list[int]
    grid_origin_xy_m: list[float]
    grid_cell_m: float
    has_scan: bool
    loop_closed_with: int | None = Field(
        default=None,
        description="the old step this step closed a loop on (the trajectory and the map "
        "before it were corrected), null otherwise",
    )
    particles: dict[str, list[float]] | None = None


CameraMode = Literal["follow", "north", "route", "free"]


class ViewCreate(_In):
    """A new 3-D view (``POST /api/views``): its camera mode, viser's panel shown or not."""

    camera: CameraMode = "follow"
    panels: bool = False


class ViewRunIn(_In):
    """What a view shows: step ``step`` of run ``run_id``."""

    run_id: str
    step: Annotated[int, Field(ge=0)]


class ViewCompareIn(_In):
    """What a view shows: the runs ``runs`` (ids, 1 to 8) compared at input ``input``."""

    runs: Annotated[list[str], Field(min_length=1, max_length=8)]
    input: Annotated[int, Field(ge=0)]


class ViewCameraIn(_In):
    mode: CameraMode


class ViewPanelsIn(_In):
    shown: bool


class ConfigOut(_Out):
    viser_port: int | None
    data_dir: str
    active_statuses: list[str]  # a run in one of these computes (or will)
    final_statuses: list[str]  # a run in one of these records no more steps


class PanelsOut(_Out):
    """What the run player shows for a run: its kind and the panels of that kind."""

    kind: str
    panels: list[str]


class EventOut(_Out):
    """One automatic bookmark of a run (:mod:`vizloc.run.events`)."""

    step: int
    kind: str = Field(
        description="localized, lost, recovered, left_map, jump, kidnapped, error_above, "
        "error_below or loop_closed"
    )
    caption: str


class EventsOut(_Out):
    """The bookmarks of a run's stored steps, in step order."""

    steps: int = Field(description="the stored steps the events were found in")
    events: list[EventOut]


class ForkCreate(BaseModel):
    """A fork of a run at ``step``: the run's steps ``0 … step``, then ``params`` (nested or
    dotted keys of the run's configuration; see ``GET /api/runs/{id}/config``)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    step: Annotated[int, Field(ge=0, strict=True)]
    params: dict[str, Any] = {}
    name: Annotated[str | None, Field(max_length=200)] = None
    delay_s: Annotated[float, Field(ge=0, le=10, description="wait between steps (live demos)")] = (
        0.0
    )
    start_paused: bool = False


class RunConfigOut(_Out):
    """A run's whole configuration by dotted key, and the keys a fork cannot change."""

    kind: str
    config: dict[str, Any]
    fixed: list[str]


class SweepTrialOut(_Out):
    """A trial of a sweep: its catalogued run and where it stands."""

    run_id: str
    trial: str  # its id in the spec: ``<case>-p<parameter set>-s<seed>``
    case: str
    seed: int
    params: dict[str, Any]  # the grid's values of this trial, by dotted key
    status: RunStatus
    steps: int
    total: int
    metrics: dict[str, float]  # the finite numbers of its metrics.json
    worst_step: int | None  # the step of its largest error (where the run player opens it)
    error: str | None


class SweepOut(_Out):
    """A sweep (``POST /api/sweeps``): its progress and, from ``GET /api/sweeps/{id}``, its
    trials (``None`` in the list)."""

    id: str
    name: str | None
    status: Literal["queued", "running", "done", "cancelled", "interrupted", "failed"]
    error: str | None
    total: int
    done: int
    failed: int
    running: int
    queued: int
    keys: list[str]  # the parameters that vary (the heatmap's axes, with ``case`` and ``seed``)
    cases: list[str]
    seeds: list[int]
    goal: dict[str, Any] | None
    metrics: list[str]  # the metric names the finished trials have
    created_at: float
    updated_at: float
    finished_at: float | None
    trials: list[SweepTrialOut] | None = None
