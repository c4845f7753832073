"""``vizloc slam`` end to end on a generated CARMEN log: the run folder and its errors."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from vizloc.cli import slam as cli_slam
from vizloc.errors import ConfigError
from vizloc.run.store import RunStore
from vizloc.slam.replay import grid_at
from vizloc.slam.room import box_room, loop_poses, simulate, write_carmen


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="vizloc")
    cli_slam.add_parser(parser.add_subparsers(dest="command", required=True))
    return parser


def _log(tmp_path: Path, n: int = 30) -> Path:
    poses = loop_poses(n)
    return write_carmen(
        tmp_path / "room-corrected.log.gz", poses, simulate(poses, box_room(), n_beams=180)
    )


def test_slam_writes_the_whole_run_folder(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    log = _log(tmp_path)
    params = tmp_path / "p.toml"
    params.write_text("[grid]\ninitial_size_m = 12.0\nfree_ray_max_m = 12.0\n")
    out = tmp_path / "run"
    args = _parser().parse_args(
        [
            "slam",
            str(log),
            "--params",
            str(params),
            "--particles",
            "12",
            "--seed",
            "4",
            "--odometry-noise",
            "0.02,0.01",
            "--quiet",
            "-o",
            str(out),
        ]
    )
    assert args.func(args) == 0
    printed = json.loads(capsys.readouterr().out)
    metrics = json.loads((out / "metrics.json").read_text())
    assert printed == metrics
    assert metrics["scans"] == 30 and metrics["truth_scans"] == 30 and metrics["particles"] == 12
    assert metrics["odometry_noise"] == [0.02, 0.01]
    assert metrics["ate_rmse_m"] < 0.05 < metrics["ate_rmse_dead_reckoning_m"]
    assert metrics["map_agreement"] > 0.9
    # trajectory files: one row per scan
    csv_rows = (out / "trajectory.csv").read_text().splitlines()
    assert csv_rows[0].startswith("t_s,x_m,y_m,yaw_rad,step,dr_x_m") and len(csv_rows) == 31
    tum = [r for r in (out / "trajectory.tum").read_text().splitlines() if not r.startswith("#")]
    assert len(tum) == 30 and len(tum[0].split()) == 8
    # grid files agree with the store's replay of the last step
    saved = np.load(out / "grid.npz")
    with RunStore.open(out / "store") as store:
        assert len(store) == 30
        np.testing.assert_array_equal(grid_at(store, 29).units, saved["units"])
    png = cv2.imread(str(out / "grid.png"), cv2.IMREAD_GRAYSCALE)
    free = cv2.imread(str(out / "free_space.png"), cv2.IMREAD_GRAYSCALE)
    assert png.shape == free.shape == saved["units"].shape
    assert set(np.unique(free).tolist()) == {0, 255}
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".")] == []  # no temp left


def test_bad_log_leaves_no_run_folder_and_exits_2(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from vizloc.cli.main import main

    log = tmp_path / "bad.log"
    log.write_text("FLASER 2 1.0 2.0 0 0 0 0 0 0 1 h 1\nFLASER 2 1.0\n")
    out = tmp_path / "run"
    assert main(["slam", str(log), "--quiet", "-o", str(out)]) == 2
    assert f"{log}:2:" in capsys.readouterr().err
    assert not out.exists()
    assert list(tmp_path.iterdir()) == [log]


def test_existing_output_and_bad_flags_are_refused(tmp_path: Path) -> None:
    from vizloc.cli.main import main

    log = _log(tmp_path, n=5)
    (tmp_path / "taken").mkdir()
    assert main(["slam", str(log), "--quiet", "-o", str(tmp_path / "taken")]) == 2
    with pytest.raises(ConfigError, match="odometry-noise"):
        cli_slam.parse_noise("0.1")
    with pytest.raises(ConfigError, match="odometry-noise"):
        cli_slam.parse_noise("-1,0")
    assert cli_slam.parse_noise("0.03,0.01").sigma_yaw_rad == 0.01
