"""``vizloc clip`` and ``vizloc bundle`` on run folders made by the library (no server anywhere).

A visual run over the generated 120-place drive of conftest.py and a PF-SLAM run over the first
scans of the real CARMEN aces log; the commands run as child processes, as a user runs them.
"""

from __future__ import annotations

import gzip
import itertools
import json
import os
import signal
import subprocess
import sys
import time
import zipfile
from pathlib import Path
from typing import Any

import av
import pytest
from bundle_check import check_manifest, scrub_offline, sha256
from helpers import interruptible_popen

from vizloc.io.datasets import datasets_root
from vizloc.route.engine import LocalizeConfig
from vizloc.route.filter import RouteFilterConfig
from vizloc.route.keyframes import KeyframeMap
from vizloc.route.run import run_localization
from vizloc.slam.pf_slam import SlamConfig
from vizloc.slam.run_slam import OdometryNoise, run_slam

VIZLOC = [sys.executable, "-m", "vizloc.cli.main"]


@pytest.fixture(scope="module")
def visual_dir(
    route_map: KeyframeMap,
    route_folders: tuple[Path, Path],
    tmp_path_factory: pytest.TempPathFactory,
) -> Path:
    out = tmp_path_factory.mktemp("runs") / "visual"
    cfg = LocalizeConfig(filter=RouteFilterConfig(n_particles=300))
    run_localization(route_map.path, route_folders[1], out, cfg, truth="index", seed=2)
    return out


@pytest.fixture(scope="module")
def slam_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    src = datasets_root() / "carmen_2d_laser/aces-corrected.log.gz"
    if not src.is_file():
        pytest.fail(f"{src} is missing: set VIZLOC_DATASETS (see shared/data/SOURCES.md)")
    tmp = tmp_path_factory.mktemp("slam")
    log = tmp / "aces-head.log.gz"
    with gzip.open(src, "rt") as fh, gzip.open(log, "wt") as w:
        w.writelines(itertools.islice(fh, 1400))
    out = tmp / "slam"
    run_slam(log, out, SlamConfig(n_particles=20), seed=4, odometry_noise=OdometryNoise(0.03, 0.01))
    return out


def vizloc(*args: str | Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run([*VIZLOC, *map(str, args)], capture_output=True, text=True, timeout=600)


def frames_of(path: Path) -> tuple[str, int, int, int]:
    with av.open(str(path)) as box:
        s = box.streams.video[0]
        return s.codec_context.name, sum(1 for _ in box.decode(s)), s.width, s.height


def test_clip_writes_the_range_as_h264(visual_dir: Path, tmp_path: Path) -> None:
    out = tmp_path / "c.mp4"
    r = vizloc("clip", visual_dir, "--from", 10, "--to", 49, "--layout", "panels", "-o", out)
    assert r.returncode == 0, r.stderr
    assert "40 frames (steps 10–49)" in r.stdout
    assert frames_of(out) == ("h264", 40, 1280, 720)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["c.mp4"]


@pytest.mark.parametrize(
    ("args", "reason"),
    [
        (("--from", 50, "--to", 10), "to: must be ≥ from (50)"),
        (("--to", 120), "to: the run has steps 0 … 119"),
        (("--fps", 0), "fps: must be from 0.5 to 60"),
    ],
)
def test_clip_refuses_a_bad_range_and_writes_nothing(
    visual_dir: Path, tmp_path: Path, args: tuple[Any, ...], reason: str
) -> None:
    r = vizloc("clip", visual_dir, *args, "-o", tmp_path / "c.mp4")
    assert r.returncode == 2
    assert reason in r.stderr
    assert list(tmp_path.iterdir()) == []


def test_a_ctrl_c_while_clipping_leaves_no_file(visual_dir: Path, tmp_path: Path) -> None:
    out = tmp_path / "c.mp4"
    proc = interruptible_popen(
        [*VIZLOC, "clip", str(visual_dir), "--fps", "30", "-o", str(out)],
        stderr=subprocess.PIPE,
        stdout=subprocess.DEVNULL,
        text=True,
    )
    with proc:
        assert proc.stderr is not None
        seen = ""
        deadline = time.monotonic() + 120
        while "frame 25/" not in seen:  # progress: it is encoding
            assert time.monotonic() < deadline and proc.poll() is None, seen
            seen += os.read(proc.stderr.fileno(), 256).decode()
        # frozen while it is looked at and signalled: a busy test machine cannot let the clip
        # run to its end before the Ctrl-C arrives
        proc.send_signal(signal.SIGSTOP)
        partial = list(tmp_path.iterdir())
        assert [p.name for p in partial] == [".c.partial.mp4"]  # written under a temporary name
        proc.send_signal(signal.SIGINT)
        proc.send_signal(signal.SIGCONT)
        assert proc.wait(60) == 130
    assert list(tmp_path.iterdir()) == []


def test_the_cli_bundle_of_a_slam_run_plays_offline_and_hashes_its_files(
    slam_dir: Path, browser: Any, tmp_path: Path
) -> None:
    out = tmp_path / "b.zip"
    r = vizloc("bundle", slam_dir, "-o", out)
    assert r.returncode == 0, r.stderr
    with zipfile.ZipFile(out) as zf:
        zf.extractall(tmp_path / "x")
    folder = tmp_path / "x" / "slam"
    manifest = json.loads((folder / "manifest.json").read_text(encoding="utf-8"))
    check_manifest(folder, manifest)
    n = manifest["run"]["steps"]
    assert n > 50 and manifest["run"]["kind"] == "slam"
    assert manifest["recording"]["file"] == "recording.viser"  # the dashboard's recorder
    log = manifest["inputs"]["log"]["files"][0]
    assert log["sha256"] == sha256(
        Path(json.loads((slam_dir / "store" / "meta.json").read_text())["inputs"]["log"])
    )
    assert frames_of(folder / "clip.mp4")[1] == n
    shown = scrub_offline(browser, folder, n, [0, n - 1])
    metrics = json.loads((slam_dir / "metrics.json").read_text())
    assert shown[n - 1]["step"] == str(n - 1) and metrics["scans"] == n
    assert shown[0]["ESS"].endswith(" / 20")


def test_a_bundle_without_the_recording_says_why(visual_dir: Path, tmp_path: Path) -> None:
    out = tmp_path / "b.zip"
    r = vizloc("bundle", visual_dir, "--no-recording", "-o", out)
    assert r.returncode == 0, r.stderr
    with zipfile.ZipFile(out) as zf:
        manifest = json.loads(zf.read("visual/manifest.json"))
        assert "visual/recording.viser" not in zf.namelist()
    assert manifest["recording"] == {"absent": "left out (--no-recording)"}
    assert manifest["inputs"]["truth"] == {"value": "index"}
    bad = vizloc("bundle", visual_dir, "-o", tmp_path / "b.tar")
    assert bad.returncode == 2 and "name it *.zip" in bad.stderr
