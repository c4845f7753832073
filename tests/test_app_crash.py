"""``kill -9`` of a real dashboard process (``python -m app``) during an upload, a map build and a
run; after a restart the catalogue and the data folder agree, and an interrupted run resumes to
exactly the steps of an uninterrupted run of the same spec.
"""

from __future__ import annotations

import functools
import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import cv2
import httpx
import numpy as np
import pytest
from helpers import make_map, poll, upload

from app.testing import ServerProcess, catalogue_problems, worker_children
from vizloc.route.run import STATE_TYPES
from vizloc.run.checkpoint import load_checkpoint
from vizloc.run.store import DATA_NAME, RunStore
from vizloc.slam.run_slam import STATE_TYPES as SLAM_TYPES
from vizloc.synth.drive import SynthConfig, generate_drive

CHECKPOINT_EVERY = 10


@pytest.fixture()
def server(tmp_path: Path) -> Iterator[ServerProcess]:
    env = {"VIZLOC_CHECKPOINT_EVERY": str(CHECKPOINT_EVERY), "VIZLOC_CHECKPOINT_MIN_S": "0"}
    srv = ServerProcess(tmp_path / "data", env)
    try:
        yield srv
    finally:
        srv.stop()


@pytest.fixture(scope="module")
def drive(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("drive")
    generate_drive(out, SynthConfig(duration_s=6, fps=8, width_px=128, height_px=96))
    return out


@pytest.fixture(scope="module")
def big_video(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """200 frames of 640×480 MJPG (~13 MB): a texture sliding by 4 px per frame."""
    path = tmp_path_factory.mktemp("big") / "long.avi"
    rng = np.random.default_rng(0)
    n, w, h = 200, 640, 480
    tex = cv2.resize(
        rng.random((60, 500)).astype(np.float32), (4 * n + w, h), interpolation=cv2.INTER_CUBIC
    )
    tex8 = np.clip(tex * 200 + 20, 0, 255).astype(np.uint8)
    out = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10, (w, h))
    for i in range(n):
        out.write(
            cv2.cvtColor(np.ascontiguousarray(tex8[:, 4 * i : 4 * i + w]), cv2.COLOR_GRAY2BGR)
        )
    out.release()
    return path


_poll = functools.partial(poll, timeout_s=120)


def _assert_catalogue_matches_folders(data: Path) -> None:
    """No source row without its files, no source folder without a row, no temp leftovers."""
    assert catalogue_problems(data) == []


def test_kill_during_an_upload_leaves_no_partial_file_after_restart(
    server: ServerProcess, big_video: Path, drive: Path
) -> None:
    data = server.data_dir
    server.start()
    sent = {"bytes": 0}
    partial: list[int] = []

    def slow_body() -> Iterator[bytes]:
        with open(big_video, "rb") as fh:
            while chunk := fh.read(64 << 10):
                yield chunk
                sent["bytes"] += len(chunk)
                time.sleep(0.005)
                if sent["bytes"] >= 4 << 20 and not partial:
                    # the server holds a partial upload on disk: now it dies
                    deadline = time.monotonic() + 10
                    while not partial and time.monotonic() < deadline:
                        files = [p for p in (data / "uploads").rglob("*") if p.is_file()]
                        if files and files[0].stat().st_size > 1 << 20:
                            partial.append(files[0].stat().st_size)
                        time.sleep(0.02)
                    server.kill9()

    with pytest.raises(httpx.TransportError):
        httpx.post(
            f"{server.url}/api/sources",
            params={"filename": big_video.name},
            content=slow_body(),
            timeout=30,
        )
    assert partial and partial[0] < big_video.stat().st_size  # it died mid-stream
    assert any((data / "uploads").rglob("*.avi"))  # the partial file was left behind
    server.start()
    with httpx.Client(base_url=server.url, timeout=60) as api:
        assert api.get("/api/sources").json() == []
        _assert_catalogue_matches_folders(data)
        # the server works after the restart: a complete upload is catalogued
        row = upload(api, drive / "map.mp4", drive / "map_track.csv")
        assert row["frames"] == 48 and row["has_track"]
    _assert_catalogue_matches_folders(data)


def test_kill_during_a_map_build_leaves_no_half_written_map(
    server: ServerProcess, big_video: Path
) -> None:
    data = server.data_dir
    server.start()
    with httpx.Client(base_url=server.url, timeout=60) as api:
        src = upload(api, big_video)
        m = api.post("/api/maps", json={"source_id": src["id"], "spacing_m": 1.0}).json()
        _poll(
            api,
            f"/api/maps/{m['id']}",
            lambda b: b["status"] == "building" and 10 <= b["frames_read"] < b["frames_total"],
        )
        building = [p for p in (data / "maps").iterdir() if ".building-" in p.name]
        assert building and any(building[0].rglob("*.jpg"))  # half a map on disk
        server.kill9()
    server.start()
    with httpx.Client(base_url=server.url, timeout=60) as api:
        got = api.get(f"/api/maps/{m['id']}").json()
        assert got["status"] == "interrupted" and "stopped" in got["error"]
        assert api.get(f"/api/maps/{m['id']}/keyframes").status_code == 409
        assert not (data / "maps" / m["id"]).exists()
        _assert_catalogue_matches_folders(data)
        # the source survived: a new build of it (its first 30 frames) completes and loads
        again = api.post(
            "/api/maps", json={"source_id": src["id"], "spacing_m": 1.0, "stop": 30}
        ).json()
        done = _poll(
            api, f"/api/maps/{again['id']}", lambda b: b["status"] not in ("queued", "building")
        )
        assert done["status"] == "done" and done["keyframes"] == 30
    _assert_catalogue_matches_folders(data)


def _records(store_dir: Path) -> list[dict[str, Any]]:
    with RunStore.open(store_dir) as store:
        return [store.read(k) for k in range(len(store))]


def _assert_same_records(a: list[dict[str, Any]], b: list[dict[str, Any]]) -> None:
    assert len(a) == len(b)
    for ra, rb in zip(a, b, strict=True):
        assert ra.keys() == rb.keys()
        for name, va in ra.items():
            if isinstance(va, np.ndarray):
                np.testing.assert_array_equal(va, rb[name], err_msg=f"step {ra['step']}: {name}")
            else:
                assert va == rb[name], f"step {ra['step']}: {name}"


def test_kill_during_a_run_then_resume_gives_the_uninterrupted_steps(
    server: ServerProcess, drive: Path
) -> None:
    data = server.data_dir
    server.start()
    with httpx.Client(base_url=server.url, timeout=60) as api:
        map_src = upload(api, drive / "map.mp4", drive / "map_track.csv")
        query = upload(api, drive / "query.mp4", drive / "query_track.csv")
        m = make_map(api, map_src["id"], timeout_s=120)
        body = {"map_id": m["id"], "query_id": query["id"], "truth": "track", "n_particles": 300}
        run = api.post("/api/runs", json={**body, "seed": 3, "delay_s": 0.1}).json()
        _poll(api, f"/api/runs/{run['id']}", lambda b: b["steps"] >= 2 * CHECKPOINT_EVERY + 3)
        server.kill9()
    store_dir = data / "runs" / run["id"] / "store"
    with RunStore.open(store_dir) as st:
        stored = len(st)
    ckpt = load_checkpoint(store_dir, STATE_TYPES)
    assert ckpt is not None and ckpt.steps % CHECKPOINT_EVERY == 0
    # the steps after the checkpoint (nearly always a few) are computed again on resume
    assert 0 < ckpt.steps <= stored < query["frames"]

    server.start()
    with httpx.Client(base_url=server.url, timeout=60) as api:
        url = f"/api/runs/{run['id']}"
        got = api.get(url).json()
        assert got["status"] == "interrupted" and got["steps"] == stored
        assert api.get(f"{url}/steps/{stored - 1}").status_code == 200
        assert api.post(f"{url}/step").status_code == 409  # not a paused live run
        res = api.post(f"{url}/resume")
        assert res.status_code == 200, res.text
        assert res.json()["status"] in ("queued", "running")
        assert api.post(f"{url}/resume").status_code in (200, 409)  # never a second job
        done = _poll(api, url, lambda b: b["status"] in ("done", "failed", "interrupted"))
        n = query["frames"]
        assert done["status"] == "done" and done["steps"] == done["total"] == n
        assert done["metrics"]["frames"] == n
        # the same spec, never interrupted (the delay between steps changes no numbers)
        ref = api.post("/api/runs", json={**body, "seed": 3}).json()
        _poll(api, f"/api/runs/{ref['id']}", lambda b: b["status"] == "done")
        # a finished run is not resumed (nothing to resume): 409 with the reason
        res = api.post(f"/api/runs/{ref['id']}/resume")
        assert res.status_code == 409 and "not active" in res.json()["detail"]
    resumed = _records(store_dir)
    uninterrupted = _records(data / "runs" / ref["id"] / "store")
    _assert_same_records(resumed, uninterrupted)
    assert (store_dir / DATA_NAME).read_bytes() == (
        data / "runs" / ref["id"] / "store" / DATA_NAME
    ).read_bytes()
    _assert_catalogue_matches_folders(data)


def test_kill_of_a_runs_worker_process_interrupts_it_and_resume_gives_the_uninterrupted_steps(
    server: ServerProcess, drive: Path
) -> None:
    """``kill -9`` of the child process that computes a visual run's steps (the server lives
    on): the run is ``interrupted``, not ``failed``, and resumes byte-identical."""
    data = server.data_dir
    server.start()
    assert server.proc is not None
    with httpx.Client(base_url=server.url, timeout=60) as api:
        map_src = upload(api, drive / "map.mp4", drive / "map_track.csv")
        query = upload(api, drive / "query.mp4", drive / "query_track.csv")
        m = make_map(api, map_src["id"], timeout_s=120)
        # 5,000 particles: ~60 kB a step, so the child, which computes ahead into its pipe
        # (1 MiB), is still there, blocked, while the run goes on step by step
        body = {"map_id": m["id"], "query_id": query["id"], "truth": "track", "n_particles": 5000}
        run = api.post("/api/runs", json={**body, "seed": 5, "delay_s": 0.1}).json()
        url = f"/api/runs/{run['id']}"
        _poll(api, url, lambda b: b["steps"] >= CHECKPOINT_EVERY + 3)
        children = worker_children(server.proc.pid)
        assert len(children) == 1, children
        os.kill(children[0], signal.SIGKILL)
        got = _poll(api, url, lambda b: b["status"] not in ("queued", "running", "paused"))
        assert got["status"] == "interrupted", got
        assert got["error"] == (
            "the worker process was killed (signal 9); "
            "the run can be resumed from its last checkpoint"
        )
        assert api.post(f"{url}/resume").status_code == 200
        done = _poll(api, url, lambda b: b["status"] in ("done", "failed", "interrupted"))
        assert done["status"] == "done" and done["steps"] == query["frames"], done
        ref = api.post("/api/runs", json={**body, "seed": 5}).json()
        _poll(api, f"/api/runs/{ref['id']}", lambda b: b["status"] == "done")
    store_dir = data / "runs" / run["id"] / "store"
    ref_dir = data / "runs" / ref["id"] / "store"
    _assert_same_records(_records(store_dir), _records(ref_dir))
    assert (store_dir / DATA_NAME).read_bytes() == (ref_dir / DATA_NAME).read_bytes()
    for name in ("trajectory.tum", "trajectory.csv"):
        assert (data / "runs" / run["id"] / name).read_bytes() == (
            data / "runs" / ref["id"] / name
        ).read_bytes()


def test_a_killed_slam_run_resumes_byte_identical_to_vizloc_slam(
    server: ServerProcess, tmp_path: Path
) -> None:
    """A dashboard PF-SLAM run killed with the server resumes (``POST …/resume``) to exactly the
    store and exports of ``vizloc slam`` over the same log with the same seed and noise."""
    from vizloc.slam.room import box_room, loop_poses, simulate, write_carmen

    poses = loop_poses(120)
    log = write_carmen(
        tmp_path / "room-corrected.log.gz", poses, simulate(poses, box_room(), n_beams=180)
    )
    params = {"grid": {"initial_size_m": 12.0, "free_ray_max_m": 12.0}}
    (tmp_path / "p.json").write_text(json.dumps(params))
    cli_run = tmp_path / "cli-run"
    r = subprocess.run(
        [sys.executable, "-m", "vizloc.cli.main", "slam", str(log), "--params",
         str(tmp_path / "p.json"), "--particles", "12", "--seed", "5",
         "--odometry-noise", "0.02,0.01", "--quiet", "-o", str(cli_run)],
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert r.returncode == 0, r.stderr
    data = server.data_dir
    server.start()
    with httpx.Client(base_url=server.url, timeout=60) as api:
        res = api.post(f"/api/sources?filename={log.name}", content=log.read_bytes())
        assert res.status_code == 201, res.text
        body = {
            "kind": "slam",
            "source_id": res.json()["id"],
            "n_particles": 12,
            "seed": 5,
            "odometry_noise": {"sigma_xy_m": 0.02, "sigma_yaw_rad": 0.01},
            "params": params,
        }
        run = api.post("/api/runs", json={**body, "delay_s": 0.1}).json()
        _poll(api, f"/api/runs/{run['id']}", lambda b: b["steps"] >= 2 * CHECKPOINT_EVERY + 3)
        server.kill9()
    run_dir = data / "runs" / run["id"]
    ckpt = load_checkpoint(run_dir / "store", SLAM_TYPES)
    assert ckpt is not None and ckpt.steps % CHECKPOINT_EVERY == 0 and ckpt.steps > 0
    server.start()
    with httpx.Client(base_url=server.url, timeout=60) as api:
        url = f"/api/runs/{run['id']}"
        assert api.get(url).json()["status"] == "interrupted"
        res = api.post(f"{url}/resume")
        assert res.status_code == 200, res.text
        done = _poll(api, url, lambda b: b["status"] in ("done", "failed", "interrupted"))
        assert done["status"] == "done" and done["steps"] == 120
    assert (run_dir / "store" / DATA_NAME).read_bytes() == (
        cli_run / "store" / DATA_NAME
    ).read_bytes()
    for name in ("trajectory.tum", "trajectory.csv", "grid.npz", "grid.png", "free_space.png"):
        assert (run_dir / name).read_bytes() == (cli_run / name).read_bytes(), name
    web_metrics = json.loads((run_dir / "metrics.json").read_text())
    cli_metrics = json.loads((cli_run / "metrics.json").read_text())
    assert web_metrics.keys() == cli_metrics.keys()
    timing = {"seconds", "cpu_seconds", "scans_per_s", "store_bytes"}
    assert {k: v for k, v in web_metrics.items() if k not in timing} == {
        k: v for k, v in cli_metrics.items() if k not in timing
    }
