"""One trial of a sweep: an ordinary run folder made by the run driver, as ``vizloc localize``
or ``vizloc slam`` would make it with the same configuration and seed.

A trial's folder is ``SWEEP_DIR/trials/<id>``. A finished one (its ``metrics.json`` is there) is
read, not run again; an interrupted one (a ``.<id>.partial`` left by a killed sweep) resumes from
its checkpoint, byte for byte; any error is the trial's result, never the sweep's end. A map that
several trials need is built once, in ``SWEEP_DIR/maps/<hash of its source and config>``.
"""

from __future__ import annotations

import hashlib
import json
import time
import traceback
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from vizloc.configs import apply_mapping
from vizloc.route.keyframes import MapBuildConfig, build_map, load_map
from vizloc.route.run import VisualRun, read_metrics
from vizloc.run.driver import CheckpointPolicy
from vizloc.run.folder import partial_dir, run_in_folder
from vizloc.run.kinds import RunKind
from vizloc.run.resume import resume_in_folder
from vizloc.slam.run_slam import OdometryNoise, SlamRun
from vizloc.sweep.spec import Case, config_for

TRIALS_DIR = "trials"
MAPS_DIR = "maps"


def map_folder(case: Case, sweep_dir: Path) -> Path:
    """Where the map of a visual case lives (its own ``map_dir``, or one built for the sweep)."""
    if case.map_dir is not None:
        return case.map_dir
    key = json.dumps({"source": str(case.map_source), "map": case.map}, sort_keys=True)
    return sweep_dir / MAPS_DIR / hashlib.sha256(key.encode()).hexdigest()[:12]


def ensure_map(case: Case, sweep_dir: Path) -> Path:
    """The case's map, built now if the sweep has not built it yet."""
    folder = map_folder(case, sweep_dir)
    if (folder / "map.json").is_file():
        load_map(folder)  # a damaged one fails here, naming it
        return folder
    assert case.map_source is not None
    folder.parent.mkdir(parents=True, exist_ok=True)
    build_map(case.map_source, folder, apply_mapping(MapBuildConfig(), case.map))
    return folder


@dataclass(frozen=True)
class TrialTask:
    """One trial to run anywhere (a Ray task, a process pool, this thread): the case, the
    parameters over its defaults (``base``, then ``params``), the seed, and the run folder it
    makes. A visual case names its map folder (``map_dir``; :func:`with_map` builds it)."""

    id: str
    case: Case
    base: dict[str, Any]
    params: dict[str, Any]
    seed: int
    folder: str


def with_map(case: Case, sweep_dir: Path) -> Case:
    """``case`` naming its map folder, built now if needed (a SLAM case as it is)."""
    if case.kind != "visual":
        return case
    return replace(case, map_dir=ensure_map(case, sweep_dir))


def trial_run(task: TrialTask) -> RunKind:
    """The run of one trial (the same as ``vizloc localize`` / ``vizloc slam`` would make)."""
    case = task.case
    cfg = config_for(case, task.base, task.params)
    if case.kind == "slam":
        assert case.log is not None
        noise = None if case.odometry_noise is None else OdometryNoise(*case.odometry_noise)
        return SlamRun(case.log, cfg, task.seed, noise, max_scans=case.max_scans)
    assert case.query is not None and case.map_dir is not None, "with_map() first"
    return VisualRun(case.map_dir, case.query, cfg, case.truth, case.tolerance, None, task.seed)


def run_trial(task: TrialTask) -> dict[str, Any]:
    """Run (or read, or resume) one trial into ``task.folder``; its result: ``id``, ``status``
    (``ok`` / ``failed``), ``metrics``, ``wall_s``, ``error``. Never raises for the trial's own
    errors."""
    began = time.perf_counter()
    folder = Path(task.folder)
    result: dict[str, Any] = {"id": task.id, "status": "ok", "metrics": None, "error": None}
    try:
        if (folder / "metrics.json").is_file():
            result["metrics"] = read_metrics(folder)
        elif partial_dir(folder).is_dir():
            result["metrics"], _ = resume_in_folder(folder)
        else:
            result["metrics"] = run_in_folder(trial_run(task), folder, CheckpointPolicy())
    except Exception as exc:  # the trial's failure is its result
        result["status"] = "failed"
        result["error"] = f"{type(exc).__name__}: {exc}"
        result["traceback"] = traceback.format_exc(limit=4)
    result["wall_s"] = time.perf_counter() - began
    return result
