"""Forks: a run shares its parent's steps to step k byte for byte, then computes with its own
parameters from the parent's exact state after step k (visual and SLAM, library and CLI)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from vizloc.errors import ConfigError, VizlocError
from vizloc.route.engine import LocalizeConfig
from vizloc.route.filter import RouteFilterConfig
from vizloc.route.keyframes import MapBuildConfig, build_map
from vizloc.route.run import run_localization
from vizloc.run.fork import fork_in_folder
from vizloc.run.resume import CannotResume, resume_in_folder
from vizloc.run.store import DATA_NAME, RunStore
from vizloc.slam.grid import GridConfig
from vizloc.slam.pf_slam import SlamConfig
from vizloc.slam.room import box_room, loop_poses, simulate, write_carmen
from vizloc.slam.run_slam import OdometryNoise, run_slam

EXPORTS = ("trajectory.csv", "trajectory.tum")


@pytest.fixture(scope="module")
def visual_parent(route_folders, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A finished visual run of 120 frames (map of the reference folder, index truth)."""
    ref, query = route_folders
    root = tmp_path_factory.mktemp("fork-visual")
    build_map(ref, root / "map", MapBuildConfig(spacing_m=2.0, keyframe_spacing_m=2.0))
    cfg = LocalizeConfig(filter=RouteFilterConfig(n_particles=300))
    run_localization(
        root / "map", query, root / "parent", cfg, truth="index", tolerance=2.0, seed=4
    )
    return root / "parent"


@pytest.fixture(scope="module")
def slam_parent(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("fork-slam")
    poses = loop_poses(60)
    log = write_carmen(root / "room-corrected.log.gz", poses, simulate(poses, box_room(), 180))
    cfg = SlamConfig(n_particles=10, grid=GridConfig(initial_size_m=12.0, free_ray_max_m=12.0))
    run_slam(log, root / "parent", cfg, seed=2, odometry_noise=OdometryNoise(0.02, 0.01))
    return root / "parent"


def _records(run_dir: Path) -> list[bytes]:
    with RunStore.open(run_dir / "store") as st:
        return [st.read_raw(k) for k in range(len(st))]


@pytest.mark.parametrize("parent", ["visual_parent", "slam_parent"])
def test_a_fork_with_unchanged_parameters_is_its_parent_byte_for_byte(
    parent: str, request: pytest.FixtureRequest, tmp_path: Path
) -> None:
    p = request.getfixturevalue(parent)
    for k in (0, 17, len(_records(p)) - 1):
        out = tmp_path / f"fork-{k}"
        fork_in_folder(p, k, {}, out)
        assert (out / "store" / DATA_NAME).read_bytes() == (p / "store" / DATA_NAME).read_bytes()
        for name in EXPORTS:
            assert (out / name).read_bytes() == (p / name).read_bytes(), (k, name)
        meta = json.loads((out / "store" / "meta.json").read_text())
        assert meta["fork"]["step"] == k and meta["fork"]["params"] == {}


@pytest.mark.parametrize(
    ("parent", "params"),
    [
        ("visual_parent", {"filter.likelihood_lambda": 1.5, "filter.position_noise_kf": 1.0}),
        ("slam_parent", {"beta": 2.0, "motion": {"sigma_yaw_rad": 0.08}}),
    ],
)
def test_a_fork_with_other_parameters_differs_from_step_k_plus_1_only(
    parent: str, params: dict, request: pytest.FixtureRequest, tmp_path: Path
) -> None:
    p = request.getfixturevalue(parent)
    k = 20
    metrics = fork_in_folder(p, k, params, tmp_path / "fork")
    mine, theirs = _records(tmp_path / "fork"), _records(p)
    assert len(mine) == len(theirs)
    assert mine[: k + 1] == theirs[: k + 1]
    assert mine[k + 1] != theirs[k + 1]
    # its metrics are over its whole timeline
    assert metrics.get("frames", metrics.get("scans")) == len(theirs)
    # a fork of the fork shares the fork's steps
    metrics2 = fork_in_folder(tmp_path / "fork", k + 10, {}, tmp_path / "fork2")
    assert _records(tmp_path / "fork2") == mine
    assert metrics2.get("frames", metrics2.get("scans")) == len(mine)


def test_a_fork_refuses_what_cannot_change_and_a_step_it_does_not_have(
    visual_parent: Path, slam_parent: Path, tmp_path: Path
) -> None:
    cases = [
        (visual_parent, 5, {"filter.particles": 100}, "filter.n_particles"),
        (visual_parent, 5, {"scorer": "edge-ncc"}, "scorer"),
        (visual_parent, 5, {"filter": {"likelihod_lambda": 1.0}}, "filter.likelihod_lambda"),
        (visual_parent, 5, {"filter.likelihood_lambda": "high"}, "filter.likelihood_lambda"),
        (visual_parent, 10_000, {}, "step"),
        (visual_parent, -1, {}, "step"),
        (slam_parent, 5, {"n_particles": 4}, "n_particles"),
        (slam_parent, 5, {"grid.cell_m": 0.2}, "grid.cell_m"),
    ]
    for parent, k, params, field in cases:
        with pytest.raises(ConfigError) as err:
            fork_in_folder(parent, k, params, tmp_path / "nope")
        assert err.value.field == field, params
        assert not (tmp_path / "nope").exists() and not (tmp_path / ".nope.partial").exists()
    with pytest.raises(VizlocError, match="not a vizloc run folder"):
        fork_in_folder(tmp_path, 1, {}, tmp_path / "nope")


def test_a_fork_without_its_checkpoint_is_never_recomputed_from_step_0(
    visual_parent: Path, tmp_path: Path
) -> None:
    out = tmp_path / "fork"
    fork_in_folder(visual_parent, 30, {"filter.likelihood_lambda": 1.0}, out)
    # make it look interrupted, with its checkpoint lost
    partial = tmp_path / ".fork.partial"
    out.rename(partial)
    (partial / "store" / "checkpoint.bin").unlink()
    with pytest.raises(CannotResume, match="fork cannot start again"):
        resume_in_folder(out)
    assert partial.is_dir() and not out.exists()


def test_vizloc_fork_on_the_command_line(visual_parent: Path, tmp_path: Path) -> None:
    cfg = tmp_path / "fork.toml"
    cfg.write_text("[filter]\nlikelihood_lambda = 1.5\n")
    out = tmp_path / "fork"
    r = subprocess.run(
        [sys.executable, "-m", "vizloc.cli.main", "fork", str(visual_parent), "--step", "20",
         "--config", str(cfg), "--set", "filter.position_noise_kf=1.0", "-o", str(out)],
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert r.returncode == 0, r.stderr
    meta = json.loads((out / "store" / "meta.json").read_text())
    assert meta["fork"]["params"] == {
        "filter": {"likelihood_lambda": 1.5, "position_noise_kf": 1.0}
    }
    assert meta["config"]["filter"]["likelihood_lambda"] == 1.5
    assert _records(out)[:21] == _records(visual_parent)[:21]
    bad = subprocess.run(
        [sys.executable, "-m", "vizloc.cli.main", "fork", str(visual_parent), "--step", "20",
         "--set", "filter.particles=10", "-o", str(tmp_path / "bad")],
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert bad.returncode == 2 and "filter.n_particles" in bad.stderr
    assert not (tmp_path / "bad").exists()
    tum = np.loadtxt(out / "trajectory.tum")
    assert tum.shape[0] == len(_records(out))
