"""The command line: a whole build-map → localize run, and precise errors for bad input."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np

from vizloc.cli.main import main
from vizloc.route.filter_types import RouteFilterConfig
from vizloc.run.metrics import read_tum
from vizloc.run.store import RunStore


def vizloc(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "vizloc.cli.main", *args],
        capture_output=True,
        text=True,
        check=False,
    )


def test_build_map_then_localize_writes_every_run_file(route_folders, tmp_path):
    ref, query = route_folders
    assert main(["build-map", str(ref), "--spacing-m", "1", "-o", str(tmp_path / "map")]) == 0
    rc = main(
        [
            "localize",
            "--map",
            str(tmp_path / "map"),
            str(query),
            "--truth",
            "index",
            "--seed",
            "3",
            "-o",
            str(tmp_path / "run"),
        ]
    )
    assert rc == 0
    run = tmp_path / "run"
    for name in (
        "trajectory.csv",
        "trajectory.tum",
        "metrics.json",
        "report.html",
        "store/meta.json",
    ):
        assert (run / name).is_file(), name
    m = json.loads((run / "metrics.json").read_text())
    assert m["frames"] == 120 and m["error_unit"] == "frames" and m["tolerance"] == 2.0
    assert m["converged_at_frame"] <= 15
    assert m["fraction_within_tolerance_after_convergence"] >= 0.9
    tum = read_tum(run / "trajectory.tum")
    assert len(tum.t_s) == 120
    np.testing.assert_allclose(tum.t_s, np.arange(120.0))  # image folder at 1 frame/s
    rows = (run / "trajectory.csv").read_text().splitlines()
    assert rows[0].startswith("t_s,x_m,y_m,yaw_rad") and len(rows) == 121
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]


def test_corrupt_video_fails_with_the_file_name_and_leaves_nothing(tmp_path):
    bad = tmp_path / "drive.mp4"
    bad.write_bytes(b"\x00\x00\x00\x18ftypmp42" + b"garbage" * 100)
    r = vizloc("build-map", str(bad), "-o", str(tmp_path / "map"))
    assert r.returncode == 2
    assert "drive.mp4" in r.stderr and "error" in r.stderr
    assert sorted(p.name for p in tmp_path.iterdir()) == ["drive.mp4"]


def test_malformed_track_names_the_file_and_line(route_folders, tmp_path):
    ref, _ = route_folders
    track = tmp_path / "track.csv"
    track.write_text("frame,x_m,y_m\n0,0,0\n1,1,zero\n2,2,0\n")
    r = vizloc("build-map", str(ref), "--track", str(track), "-o", str(tmp_path / "map"))
    assert r.returncode == 2
    assert "track.csv:3" in r.stderr
    assert not (tmp_path / "map").exists()


def test_wrong_parameter_names_the_field(route_folders, tmp_path):
    ref, query = route_folders
    r = vizloc("build-map", str(ref), "--keyframe-spacing-m", "-1", "-o", str(tmp_path / "map"))
    assert r.returncode == 2 and "keyframe_spacing_m" in r.stderr
    assert main(["build-map", str(ref), "-o", str(tmp_path / "m")]) == 0
    r = vizloc(
        "localize",
        "--map",
        str(tmp_path / "m"),
        str(query),
        "--particles",
        "3",
        "-o",
        str(tmp_path / "run"),
    )
    assert r.returncode == 2 and "particles" in r.stderr
    assert not (tmp_path / "run").exists()


def test_missing_map_and_bad_odometry_file_are_reported(route_folders, tmp_path):
    _, query = route_folders
    r = vizloc(
        "localize", "--map", str(tmp_path / "nomap"), str(query), "-o", str(tmp_path / "run")
    )
    assert r.returncode == 2 and "nomap" in r.stderr and "map.json" in r.stderr
    ref, _ = route_folders
    assert main(["build-map", str(ref), "-o", str(tmp_path / "m")]) == 0
    odo = tmp_path / "speed.csv"
    odo.write_text("t_s,speed_mps\n0,1.0\n1,-3\n")
    r = vizloc(
        "localize",
        "--map",
        str(tmp_path / "m"),
        str(query),
        "--odometry",
        str(odo),
        "-o",
        str(tmp_path / "run"),
    )
    assert r.returncode == 2 and "speed.csv:3" in r.stderr
    assert not (tmp_path / "run").exists()


def _speed_share(run: Path, speed_mps: float, sigma_mps: float) -> list[float]:
    """Per stored step after the first: the share of particles whose |v| lies within 4 σ of
    ``speed_mps``."""
    with RunStore.open(run / "store") as store:
        out = []
        for k in range(1, len(store)):
            v = np.abs(np.asarray(store.read(k, ["particles"])["particles"])[:, 1])
            out.append(float(np.mean(np.abs(v - speed_mps) < 4 * sigma_mps)))
    return out


def test_localize_with_a_speed_file_uses_it(route_folders, tmp_path: Path):
    """The speed file drives the particles: with the right speed the run is accurate, with a
    wrong one (twice the speed) the particles drive at the wrong speed, as told."""
    ref, query = route_folders
    assert main(["build-map", str(ref), "-o", str(tmp_path / "m")]) == 0
    v_map = json.loads((tmp_path / "m" / "map.json").read_text())["nominal_speed_mps"]
    sigma = RouteFilterConfig().odometry_noise_rel * v_map
    for speed in (1.0, 2.0):
        odo = tmp_path / f"speed{speed}.csv"
        odo.write_text(f"t_s,speed_mps\n0,{speed}\n200,{speed}\n")
        run = tmp_path / f"run{speed}"
        args = ["localize", "--map", str(tmp_path / "m"), str(query), "--odometry", str(odo)]
        assert main([*args, "--truth", "index", "-o", str(run)]) == 0
        share = _speed_share(run, speed, sigma)
        print(f"speed file {speed} m/s (v_map {v_map:.2f}): particles at its speed", min(share))
        # all but some injected ones drive at its speed
        assert min(share) >= 0.95  # measured 0.9995 at 2 m/s, 0.999 at 1 m/s
        if speed == 1.0:
            m = json.loads((run / "metrics.json").read_text())
            assert m["fraction_within_tolerance_after_convergence"] >= 0.9
