"""The ready demo: a generated drive catalogued, its map built, one finished and one live run.

``seed_demo(state, drive_dir)`` expects the folder ``vizloc synth`` writes (``map.mp4``,
``query.mp4``, ``map_track.csv``, ``query_track.csv``) and, when present, the SLAM sensor
drive in ``slam/`` (:func:`vizloc.synth.demo.ensure_sensor_drive`). It goes through the same
functions as the API routes: import the drives, start a PF-SLAM run over the sensor drive (it
computes beside the map build and finishes in seconds), build the map, start a run that
computes live (``live_delay_s`` between steps) so a viewer watches the particles converge, and
beside it a run of the query to the end.
"""

from __future__ import annotations

import logging
import time
from pathlib import Path

from app.routes.maps import create_map
from app.routes.runs import create_run
from app.routes.sources import import_local
from app.schemas import MapCreate, OdometryNoiseIn, RunCreate, SlamRunCreate
from app.state import AppState
from vizloc.run.driver import FINAL_STATUSES
from vizloc.synth.demo import ODOMETRY_NOISE

log = logging.getLogger(__name__)


def _wait(state: AppState, kind: str, id_: str, timeout_s: float) -> str:
    get = state.catalog.get_map if kind == "map" else state.run_info
    deadline = time.monotonic() + timeout_s
    while True:
        row = get(id_)
        status = "failed" if row is None else str(row["status"])
        if status in FINAL_STATUSES or time.monotonic() > deadline:
            return status
        time.sleep(0.1)


def seed_demo(
    state: AppState,
    drive_dir: Path,
    particles: int = 1000,
    live_delay_s: float = 0.25,
    keyframe_spacing_m: float = 1.0,
    slam_particles: int = 30,
) -> dict[str, str]:
    """Populate an empty data folder with the demo; returns the ids (``map``, ``done_run``…)."""
    d = Path(drive_dir)
    src_map = import_local(state, d / "map.mp4", d / "map_track.csv")
    src_query = import_local(state, d / "query.mp4", d / "query_track.csv")
    kmap = create_map(
        MapCreate(source_id=src_map["id"], keyframe_spacing_m=keyframe_spacing_m), state
    )
    ids = {"map_source": src_map["id"], "query_source": src_query["id"], "map": kmap.id}
    if (d / "slam" / "vehicle.toml").is_file():
        src_slam = import_local(state, d / "slam")
        noise = OdometryNoiseIn(sigma_xy_m=ODOMETRY_NOISE[0], sigma_yaw_rad=ODOMETRY_NOISE[1])
        body_slam = SlamRunCreate(
            kind="slam", source_id=src_slam["id"], n_particles=slam_particles, odometry_noise=noise
        )
        slam = create_run(body_slam, state)
        ids.update(slam_source=src_slam["id"], slam_run=slam.id)
    if _wait(state, "map", kmap.id, 600) != "done":
        log.error("demo map %s did not build", kmap.id)
        return ids
    body = RunCreate(
        map_id=kmap.id, query_id=src_query["id"], truth="track", n_particles=particles, seed=0
    )
    # The live run starts first, so a viewer sees particles converge as soon as the map is
    # built; the finished run computes beside it (it is paced by nothing but the CPU).
    live = create_run(body.model_copy(update={"seed": 1, "delay_s": live_delay_s}), state)
    ids["live_run"] = live.id
    finished = create_run(body, state)
    ids["done_run"] = finished.id
    _wait(state, "run", finished.id, 600)
    return ids
