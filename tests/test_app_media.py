"""Video clips and offline bundles through the dashboard API, on a real server with real data.

A visual run of 200 Gardens Point frames (day_left mapped, day_right localized, truth by
frame index), uploaded as zips of the real images, and a PF-SLAM run over the first scans of
the real CARMEN aces log. Clips are probed with PyAV; the bundle is unzipped and opened from
file:// in Chromium with every http request refused, and compared with the live run player.
"""

from __future__ import annotations

import functools
import gzip
import io
import itertools
import json
import threading
import time
import zipfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import av
import httpx
import pytest
from bundle_check import check_manifest, live_numbers, scrub_offline, sha256
from helpers import shot, wait_status

from app.settings import Settings
from app.testing import LiveServer, free_port
from vizloc.io.datasets import datasets_root

PARTICLES = 500
STEPS = 200
ACES_LINES = 1400  # ≈ 63 scans

_wait = functools.partial(wait_status, timeout_s=180)


def _zip_of(folder: Path, dest: Path, count: int) -> Path:
    with zipfile.ZipFile(dest, "w") as zf:
        for p in sorted(folder.glob("*.jpg"))[:count]:
            zf.write(p, p.name)
    return dest


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LiveServer]:
    data = tmp_path_factory.mktemp("media-data")
    with LiveServer(Settings(data_dir=data, viser_port=free_port())) as srv:
        yield srv


def _post_source(api: httpx.Client, path: Path) -> dict[str, Any]:
    r = api.post("/api/sources", params={"filename": path.name}, content=path.read_bytes())
    assert r.status_code == 201, r.text
    return dict(r.json())


@pytest.fixture(scope="module")
def gp(api: httpx.Client, tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """The Gardens Point map (day_left) and query (day_right) sources and the built map."""
    root = datasets_root() / "gardens_point_walking"
    if not root.is_dir():
        pytest.fail(f"{root} is missing: set VIZLOC_DATASETS (see shared/data/SOURCES.md)")
    tmp = tmp_path_factory.mktemp("gp")
    ref = _post_source(api, _zip_of(root / "day_left", tmp / "day_left.zip", STEPS))
    query = _post_source(api, _zip_of(root / "day_right", tmp / "day_right.zip", STEPS))
    r = api.post("/api/maps", json={"source_id": ref["id"], "spacing_m": 1.0, "use_track": False})
    assert r.status_code == 202, r.text
    kmap = _wait(api, f"/api/maps/{r.json()['id']}", "done")
    return {"map": kmap, "query": query}


def _start_visual(api: httpx.Client, gp: dict[str, Any], **extra: Any) -> dict[str, Any]:
    body = {
        "map_id": gp["map"]["id"],
        "query_id": gp["query"]["id"],
        "truth": "index",
        "n_particles": PARTICLES,
        "seed": 1,
        **extra,
    }
    r = api.post("/api/runs", json=body)
    assert r.status_code == 202, r.text
    return dict(r.json())


@pytest.fixture(scope="module")
def visual_run(api: httpx.Client, gp: dict[str, Any]) -> dict[str, Any]:
    run = _start_visual(api, gp)
    return _wait(api, f"/api/runs/{run['id']}", "done")


@pytest.fixture(scope="module")
def slam_run(api: httpx.Client, tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    src = datasets_root() / "carmen_2d_laser/aces-corrected.log.gz"
    if not src.is_file():
        pytest.fail(f"{src} is missing: set VIZLOC_DATASETS (see shared/data/SOURCES.md)")
    out = tmp_path_factory.mktemp("carmen") / "aces-corrected-head.log.gz"
    with gzip.open(src, "rt") as fh, gzip.open(out, "wt") as w:
        w.writelines(itertools.islice(fh, ACES_LINES))
    log = _post_source(api, out)
    body = {
        "kind": "slam",
        "source_id": log["id"],
        "n_particles": 20,
        "seed": 3,
        "odometry_noise": {"sigma_xy_m": 0.03, "sigma_yaw_rad": 0.01},
    }
    r = api.post("/api/runs", json=body)
    assert r.status_code == 202, r.text
    return _wait(api, f"/api/runs/{r.json()['id']}", "done")


def probe(data: bytes) -> tuple[str, int, int, int]:
    """``(codec, frames decoded, width, height)`` of an MP4 in memory, by PyAV."""
    with av.open(io.BytesIO(data)) as box:
        stream = box.streams.video[0]
        frames = sum(1 for _ in box.decode(stream))
        return stream.codec_context.name, frames, stream.width, stream.height


def _clip(api: httpx.Client, run_id: str, **params: Any) -> httpx.Response:
    return api.get(f"/api/runs/{run_id}/clip.mp4", params=params, timeout=300)


# -- clips ------------------------------------------------------------------------------------
def test_a_200_step_clip_is_h264_with_one_frame_per_step(
    api: httpx.Client, visual_run: dict[str, Any]
) -> None:
    assert visual_run["steps"] == STEPS
    r = _clip(api, visual_run["id"], **{"from": 0, "to": STEPS - 1, "fps": 10, "layout": "present"})
    assert r.status_code == 200, r.text
    assert r.headers["content-type"] == "video/mp4"
    assert r.headers["x-clip-frames"] == str(STEPS)
    assert probe(r.content) == ("h264", STEPS, 1280, 720)
    p = api.get(
        f"/api/runs/{visual_run['id']}/clip/progress", params={"job": r.headers["x-clip-job"]}
    ).json()
    assert (p["status"], p["frames_done"], p["frames"]) == ("done", STEPS, STEPS)
    assert p["bytes_sent"] == len(r.content)
    with av.open(io.BytesIO(r.content)) as box:  # frame i at i / fps: no B-frame delay
        times = [f.time for f in itertools.islice(box.decode(video=0), 3)]
    assert times == [0.0, 0.1, 0.2]


def test_a_slam_clip_has_the_panels_layout_size_and_range(
    api: httpx.Client, slam_run: dict[str, Any]
) -> None:
    r = _clip(api, slam_run["id"], **{"from": 5, "to": 44, "layout": "panels"})
    assert r.status_code == 200, r.text
    assert (r.headers["x-clip-from"], r.headers["x-clip-to"]) == ("5", "44")
    assert probe(r.content) == ("h264", 40, 1280, 720)


@pytest.mark.parametrize(
    ("params", "field"),
    [
        ({"from": 10, "to": 5}, "to"),
        ({"from": -1}, "from"),
        ({"to": STEPS}, "to"),
        ({"fps": 0}, "fps"),
        ({"fps": -3}, "fps"),
        ({"fps": 1000}, "fps"),
        ({"fps": 1e-300}, "fps"),
        ({"fps": "nan"}, "fps"),
        ({"layout": "cinema"}, "layout"),
        ({"job": "no spaces"}, "job"),
    ],
)
def test_bad_clip_parameters_are_422_naming_the_parameter(
    api: httpx.Client, visual_run: dict[str, Any], params: dict[str, Any], field: str
) -> None:
    r = _clip(api, visual_run["id"], **params)
    assert r.status_code == 422, r.text
    assert r.json()["detail"].startswith(f"{field}:"), r.json()


def test_a_running_run_is_clipped_up_to_its_newest_step_and_409_past_it(
    api: httpx.Client, gp: dict[str, Any]
) -> None:
    run = _start_visual(api, gp, start_paused=True)
    url = f"/api/runs/{run['id']}"
    _wait(api, url, "paused")
    for _ in range(12):
        assert api.post(f"{url}/step").status_code == 200
    row = api.get(url).json()
    stored = row["steps"]
    assert row["status"] == "paused" and stored >= 12
    past = _clip(api, run["id"], to=stored)
    assert past.status_code == 409, past.text
    assert f"newest step is {stored - 1}" in past.json()["detail"]
    newest = _clip(api, run["id"])  # no `to`: up to the newest stored step
    assert newest.status_code == 200, newest.text
    assert newest.headers["x-clip-to"] == str(stored - 1)
    assert probe(newest.content)[1] == stored
    assert api.post(f"{url}/cancel").status_code == 200


def test_cancel_stops_the_encoder_and_ends_the_stream_early(
    api: httpx.Client, visual_run: dict[str, Any]
) -> None:
    run_id, job = visual_run["id"], "cancel-me"
    got = 0
    with api.stream(
        "GET", f"/api/runs/{run_id}/clip.mp4", params={"job": job, "fps": 8}, timeout=120
    ) as r:
        assert r.status_code == 200
        chunks = r.iter_bytes()
        for chunk in chunks:
            got += len(chunk)
            if (
                got
                and api.get(f"/api/runs/{run_id}/clip/progress", params={"job": job}).json()[
                    "frames_done"
                ]
                >= 20
            ):
                c = api.post(f"/api/runs/{run_id}/clip/cancel", params={"job": job})
                assert c.status_code == 200, c.text
                break
        for chunk in chunks:  # the rest, until the server ends the response
            got += len(chunk)
    p = _progress_until(api, run_id, job, lambda p: p["status"] != "running")
    assert p["status"] == "cancelled"
    assert 20 <= p["frames_done"] < STEPS
    again = api.post(f"/api/runs/{run_id}/clip/cancel", params={"job": job})
    assert again.status_code == 409


def _progress_until(api: httpx.Client, run_id: str, job: str, ok: Any) -> dict[str, Any]:
    deadline = time.monotonic() + 30
    while True:
        p = dict(api.get(f"/api/runs/{run_id}/clip/progress", params={"job": job}).json())
        if ok(p) or time.monotonic() > deadline:
            return p
        time.sleep(0.1)


def test_a_client_that_leaves_stops_the_encoder(
    server: LiveServer, visual_run: dict[str, Any]
) -> None:
    run_id, job = visual_run["id"], "leaver"
    with httpx.Client(base_url=server.url, timeout=60) as client:
        with client.stream("GET", f"/api/runs/{run_id}/clip.mp4", params={"job": job}) as r:
            assert r.status_code == 200
            next(r.iter_bytes())  # the first fragment, then hang up
    with httpx.Client(base_url=server.url, timeout=60) as client:
        p = _progress_until(client, run_id, job, lambda p: p["status"] != "running")
        assert p["status"] == "cancelled", p
        assert p["frames_done"] < STEPS
        time.sleep(0.5)
        assert not any(t.name == f"vizloc-clip-{job}" for t in threading.enumerate())


def test_unknown_clip_jobs_are_404(api: httpx.Client, visual_run: dict[str, Any]) -> None:
    url = f"/api/runs/{visual_run['id']}/clip"
    assert api.get(f"{url}/progress", params={"job": "nope"}).status_code == 404
    assert api.post(f"{url}/cancel", params={"job": "nope"}).status_code == 404
    assert api.get("/api/runs/run-nope/clip.mp4").status_code == 404


# -- bundles ------------------------------------------------------------------------------------
def unzip_bundle(api: httpx.Client, run: dict[str, Any], dest: Path) -> tuple[Path, dict[str, Any]]:
    r = api.get(f"/api/runs/{run['id']}/bundle.zip", timeout=600)
    assert r.status_code == 200, r.text
    with zipfile.ZipFile(io.BytesIO(r.content)) as zf:
        zf.extractall(dest)
    folder = dest / run["id"]
    return folder, json.loads((folder / "manifest.json").read_text(encoding="utf-8"))


VISUAL_LIVE = {
    "step": "#v-step",
    "frame": "#v-frame",
    "t (s)": "#v-t",
    "estimate s (m)": "#v-est",
    "truth s (m)": "#v-truth",
    "error": "#v-error",
    "spread (m)": "#v-spread",
    "ESS": "#v-ess",
}
SLAM_LIVE = {
    "step": "#s-step",
    "scan": "#s-scan",
    "t (s)": "#s-t",
    "SLAM x, y (m) · yaw (°)": "#s-pose",
    "dead reckoning x, y (m)": "#s-dr",
    "truth x, y (m)": "#s-truth",
    "error (m)": "#s-error",
    "ESS": "#s-ess",
}


@pytest.mark.parametrize("kind", ["visual", "slam"])
def test_the_bundle_plays_offline_and_shows_the_live_players_numbers(
    request: pytest.FixtureRequest,
    api: httpx.Client,
    server: LiveServer,
    browser: Any,
    tmp_path: Path,
    kind: str,
) -> None:
    run = request.getfixturevalue(f"{kind}_run")
    selectors = VISUAL_LIVE if kind == "visual" else SLAM_LIVE
    steps = run["steps"]
    wanted = [0, steps // 2, steps - 1]
    page = browser.new_page()
    url = f"{server.url}/run.html?run={run['id']}"
    live = {k: live_numbers(page, url, k, selectors) for k in wanted}
    page.close()
    folder, manifest = unzip_bundle(api, run, tmp_path)
    check_manifest(folder, manifest)
    assert manifest["run"]["steps"] == steps and manifest["clip"]["frames"] == steps
    assert manifest["recording"]["file"] == "recording.viser"
    assert manifest["vizloc_version"] and manifest["seed"] == run["seed"]
    assert manifest["metrics"] == json.loads((folder / "metrics.json").read_text())
    with av.open(str(folder / "clip.mp4")) as box:
        assert sum(1 for _ in box.decode(video=0)) == steps
    offline = scrub_offline(browser, folder, steps, wanted)
    for k in wanted:
        shown = {label: offline[k][label] for label in selectors}
        assert shown == live[k], k


def test_the_bundle_manifest_hashes_the_inputs(
    api: httpx.Client,
    server: LiveServer,
    visual_run: dict[str, Any],
    gp: dict[str, Any],
    tmp_path: Path,
) -> None:
    _, manifest = unzip_bundle(api, visual_run, tmp_path)
    inputs = manifest["inputs"]
    assert inputs["truth"] == {"value": "index"}
    data = Path(server.settings.data_dir)
    query = data / "sources" / gp["query"]["id"] / "images"
    files = {f["name"]: f["sha256"] for f in inputs["query"]["files"]}
    assert len(files) == STEPS
    assert files == {p.name: sha256(p) for p in query.iterdir()}
    kmap = data / "maps" / gp["map"]["id"]
    mapped = {f["name"]: f["sha256"] for f in inputs["map"]["files"]}
    assert mapped == {
        p.relative_to(kmap).as_posix(): sha256(p) for p in kmap.rglob("*") if p.is_file()
    }
    assert str(data) not in json.dumps(manifest)  # no server path in a shared file


def test_a_running_run_has_no_bundle_yet(api: httpx.Client, gp: dict[str, Any]) -> None:
    run = _start_visual(api, gp, start_paused=True)
    url = f"/api/runs/{run['id']}"
    _wait(api, url, "paused")
    r = api.get(f"{url}/bundle.zip")
    assert r.status_code == 409 and "once it ends" in r.json()["detail"]
    assert api.post(f"{url}/cancel").status_code == 200


def _until(ok: Any, timeout_s: float = 30) -> None:
    deadline = time.monotonic() + timeout_s
    while not ok():
        assert time.monotonic() < deadline, "timed out"
        time.sleep(0.1)


def test_the_players_clip_button_renders_the_range_with_progress(
    server: LiveServer, browser: Any, visual_run: dict[str, Any], tmp_path: Path
) -> None:
    page = browser.new_page(accept_downloads=True, viewport={"width": 1400, "height": 900})
    page.goto(f"{server.url}/run.html?run={visual_run['id']}&step=50")
    page.wait_for_selector("body[data-step='50']", timeout=30000)
    page.click("#clip-open")
    _until(lambda: page.input_value("#clip-from") == "50")  # (the page's CSP forbids eval)
    assert page.input_value("#clip-to") == "199"  # 200 steps from the shown one, at most
    page.fill("#clip-to", "89")
    page.select_option("#clip-layout", "panels")
    with page.expect_download(timeout=120000) as dl:
        page.click("#clip-render")
    path = tmp_path / "clip.mp4"
    dl.value.save_as(path)
    assert dl.value.suggested_filename == f"{visual_run['id']}-50-89-panels.mp4"
    assert probe(path.read_bytes()) == ("h264", 40, 1280, 720)
    assert page.inner_text("#clip-status").startswith("40 frames in")
    shot(page, "media-clip-button.png")
    page.fill("#clip-from", "120")
    page.fill("#clip-to", "110")
    page.click("#clip-render")
    page.wait_for_selector("#clip-status:has-text('422')", timeout=60000)
    assert "to: must be ≥ from (120)" in page.inner_text("#clip-status")
    page.close()


# -- bundles as jobs: progress, cancel, the recording's frames ----------------------------------
def _run_dir(server: LiveServer, run: dict[str, Any]) -> Path:
    return Path(server.settings.data_dir) / "runs" / run["id"]


def _forget_bundle(server: LiveServer, run: dict[str, Any]) -> Path:
    """Drop the run's kept bundle (made by an earlier test): the next request makes it."""
    path = _run_dir(server, run) / "bundle.zip"
    path.unlink(missing_ok=True)
    return path


def _bundle_until(api: httpx.Client, run_id: str, ok: Any, timeout_s: float = 120) -> Any:
    deadline = time.monotonic() + timeout_s
    while True:
        r = api.get(f"/api/runs/{run_id}/bundle/progress")
        if r.status_code == 200 and ok(r.json()):
            return r.json()
        assert time.monotonic() < deadline, r.text
        time.sleep(0.05)


def test_a_bundle_job_reports_progress_and_a_cancel_keeps_no_zip(
    api: httpx.Client, server: LiveServer, visual_run: dict[str, Any]
) -> None:
    run_id = visual_run["id"]
    path = _forget_bundle(server, visual_run)
    url = f"/api/runs/{run_id}/bundle"
    started = api.post(url)
    assert started.status_code == 202, started.text
    assert started.json()["status"] == "running" and started.json()["frames"] == STEPS
    p = _bundle_until(api, run_id, lambda p: p["stage"] == "clip" and p["frames_done"] >= 20)
    assert 20 <= p["frames_done"] < STEPS and 0 < p["fraction"] < 1
    again = api.post(url)  # the running job is joined, not started twice
    assert again.status_code == 202 and again.json()["frames_done"] >= p["frames_done"]
    c = api.post(f"{url}/cancel")
    assert c.status_code == 200, c.text
    p = _bundle_until(api, run_id, lambda p: p["status"] != "running")
    assert p["status"] == "cancelled" and p["frames_done"] < STEPS, p
    assert api.post(f"{url}/cancel").status_code == 409
    assert not path.exists() and not list(path.parent.glob(".bundle*"))  # no zip, no partial
    job_threads = [t for t in threading.enumerate() if t.name == f"vizloc-bundle-{run_id}"]
    for t in job_threads:  # ended "cancelled": its thread returns (promptly, even loaded)
        t.join(30)
    assert not any(t.is_alive() for t in job_threads)
    # made again to the end: progress through every part, then the zip is kept
    assert api.post(url).status_code == 202
    stages = set()

    def seen(p: dict[str, Any]) -> bool:
        stages.add(p.get("stage"))
        return bool(p["status"] != "running")

    p = _bundle_until(api, run_id, seen, timeout_s=300)
    assert p["status"] == "done" and p["kept"] and p["frames_done"] == STEPS, p
    assert "clip" in stages
    assert path.is_file() and p["bytes"] == path.stat().st_size
    kept = api.post(url)
    assert kept.status_code == 200 and kept.json()["kept"] is True
    r = api.get(f"{url}.zip", timeout=60)
    assert r.status_code == 200 and r.content == path.read_bytes()


def test_a_bundle_request_whose_client_leaves_stops_the_job(
    server: LiveServer, visual_run: dict[str, Any]
) -> None:
    run_id = visual_run["id"]
    path = _forget_bundle(server, visual_run)
    with httpx.Client(base_url=server.url, timeout=1.5) as client:
        with pytest.raises(httpx.ReadTimeout):  # waits for the bundle, then gives up
            client.get(f"/api/runs/{run_id}/bundle.zip")
    with httpx.Client(base_url=server.url, timeout=30) as client:
        p = _bundle_until(client, run_id, lambda p: p["status"] != "running", timeout_s=30)
    assert p["status"] == "cancelled" and p["frames_done"] < STEPS, p
    assert not path.exists()


def test_the_manifest_counts_the_frames_of_a_recording_kept_from_before(
    api: httpx.Client, server: LiveServer, visual_run: dict[str, Any], tmp_path: Path
) -> None:
    from app.recording import frames_path, header_of

    run_dir = _run_dir(server, visual_run)
    r = api.get(f"/api/runs/{visual_run['id']}/recording.viser", timeout=300)
    assert r.status_code == 200  # kept in the run's folder by this request (or an earlier one)
    recording = run_dir / "recording.viser"
    assert recording.is_file()
    header = header_of(recording)
    frames = round(header["durationSeconds"] * 8)
    assert frames == STEPS  # 200 steps: every one recorded (at most 600)
    # as a recording kept by a build that wrote no frame count beside it
    frames_path(recording).unlink(missing_ok=True)
    _forget_bundle(server, visual_run)
    _, manifest = unzip_bundle(api, visual_run, tmp_path)
    assert manifest["recording"] == {"file": "recording.viser", "frames": STEPS}
    assert json.loads(frames_path(recording).read_text())["frames"] == STEPS


def test_the_players_bundle_button_shows_progress_and_downloads(
    server: LiveServer, browser: Any, visual_run: dict[str, Any], tmp_path: Path
) -> None:
    _forget_bundle(server, visual_run)
    page = browser.new_page(accept_downloads=True, viewport={"width": 1400, "height": 900})
    page.goto(f"{server.url}/run.html?run={visual_run['id']}&step=5")
    page.wait_for_selector("body[data-step='5']", timeout=30000)
    # the 3-D view loaded first: viser's start-up (its client, WebGL shaders compiled by
    # SwiftShader) holds the page's thread for 3–7 s here, and the polls with it
    page.wait_for_selector("body[data-scene-step='5']", timeout=60000)
    page.frame_locator(".scene-view iframe").locator("canvas").first.wait_for(timeout=60000)
    # every text the status shows, recorded by the page (this process's server holds the GIL)
    page.evaluate(
        """() => {
      window.bundleSeen = [];
      const box = document.querySelector('#bundle-status');
      new MutationObserver(() => window.bundleSeen.push(box.textContent))
        .observe(box, { childList: true, characterData: true, subtree: true });
    }"""
    )
    with page.expect_download(timeout=300000) as dl:
        page.click("#bundle-make", timeout=120000)
    path = tmp_path / "bundle.zip"
    dl.value.save_as(path)
    assert dl.value.suggested_filename == f"{visual_run['id']}-bundle.zip"
    with zipfile.ZipFile(path) as zf:
        assert f"{visual_run['id']}/manifest.json" in zf.namelist()
    shown = page.evaluate("() => window.bundleSeen")
    clipping = [s for s in shown if s.startswith("bundle: clipping")]
    assert clipping, shown
    assert clipping[-1].endswith("%)") and f"/ {STEPS} steps" in clipping[-1]
    assert shown[-1] == "save the bundle"
    page.wait_for_selector("#bundle-cancel", state="hidden")
    page.close()
