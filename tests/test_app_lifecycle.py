"""Start-up and shutdown of the dashboard: the ready demo, restart safety of runs."""

from __future__ import annotations

import time
from pathlib import Path

import httpx
import pytest
from helpers import map_and_query, poll

from app.catalog import Catalog
from app.settings import Settings
from app.testing import LiveServer
from vizloc.synth.drive import SynthConfig, generate_drive


@pytest.fixture(scope="module")
def drive(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("drive")
    generate_drive(out, SynthConfig(duration_s=6, fps=8, width_px=128, height_px=96))
    return out


def test_demo_start_up_gives_a_finished_run_and_a_live_one(tmp_path: Path, drive: Path) -> None:
    settings = Settings(data_dir=tmp_path / "data", viser=False)
    with LiveServer(settings, demo_drive=drive) as srv, httpx.Client(base_url=srv.url) as api:
        runs = poll(
            api,
            "/api/runs",
            lambda r: len(r) == 2 and {x["status"] for x in r} == {"done", "running"},
        )
        live, done = sorted(runs, key=lambda r: -r["config"]["delay_s"])
        assert live["id"] == runs[0]["id"]  # the live run starts first, as soon as the map is built
        assert done["status"] == "done" and done["steps"] == done["total"] > 0
        assert done["metrics"]["fraction_within_tolerance"] > 0.5
        assert live["status"] == "running" and live["config"]["delay_s"] > 0
        assert live["steps"] < live["total"]
        later = poll(api, f"/api/runs/{live['id']}", lambda r: r["steps"] > live["steps"])
        assert later["status"] == "running"
        names = sorted(s["name"] for s in api.get("/api/sources").json())
        assert names == ["map.mp4", "query.mp4"]
    # a second start on the same folder does not seed again; the live run was interrupted
    with LiveServer(settings, demo_drive=drive) as srv, httpx.Client(base_url=srv.url) as api:
        runs = {r["id"]: r["status"] for r in api.get("/api/runs").json()}
        assert runs == {done["id"]: "done", live["id"]: "interrupted"}
        assert len(api.get("/api/sources").json()) == 2


def test_a_run_left_running_by_a_crash_reads_as_interrupted_with_its_steps(
    tmp_path: Path, drive: Path
) -> None:
    settings = Settings(data_dir=tmp_path / "data", viser=False)
    with LiveServer(settings, demo_drive=drive) as srv, httpx.Client(base_url=srv.url) as api:
        run = poll(api, "/api/runs", lambda r: len(r) == 2 and r[0]["steps"] >= 3)[0]
        paused = api.post(f"/api/runs/{run['id']}/pause").json()
        kept = paused["steps"]
    # the process "died" while the run was active: the catalogue still says running
    Catalog(tmp_path / "data" / "catalog.sqlite").update_run(run["id"], status="running")
    with LiveServer(settings) as srv, httpx.Client(base_url=srv.url) as api:
        body = api.get(f"/api/runs/{run['id']}").json()
        assert body["status"] == "interrupted" and body["steps"] == kept
        last = api.get(f"/api/runs/{run['id']}/steps/{kept - 1}").json()
        assert last["step"] == kept - 1
        assert api.get(f"/api/runs/{run['id']}/steps/{kept}").status_code == 404
        assert api.post(f"/api/runs/{run['id']}/step").status_code == 409


def test_settings_come_from_vizloc_environment_variables(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    monkeypatch.setenv("VIZLOC_PORT", "9123")
    monkeypatch.setenv("VIZLOC_VISER_PORT", "9124")
    monkeypatch.setenv("VIZLOC_DATA_DIR", str(tmp_path))
    monkeypatch.setenv("VIZLOC_VISER", "false")
    s = Settings()
    assert (s.host, s.port, s.viser_port, s.data_dir, s.viser) == (
        "127.0.0.1",
        9123,
        9124,
        tmp_path,
        False,
    )
    assert Settings(port=1).port == 1  # explicit values (CLI flags) win over the environment
    monkeypatch.setenv("VIZLOC_PORT", "not-a-port")
    with pytest.raises(ValueError, match="port"):
        Settings()


def test_a_paused_run_frees_its_slot_for_queued_jobs(tmp_path: Path, drive: Path) -> None:
    settings = Settings(data_dir=tmp_path / "data", viser=False, max_jobs=1)
    with LiveServer(settings) as srv, httpx.Client(base_url=srv.url, timeout=60) as api:
        map_id, query_id = map_and_query(api, drive, keyframe_spacing_m=2.0, timeout_s=60)
        body = {"map_id": map_id, "query_id": query_id, "n_particles": 200}
        held = api.post("/api/runs", json={**body, "start_paused": True}).json()
        poll(api, f"/api/runs/{held['id']}", lambda b: b["status"] == "paused")
        # the only slot is free while the first run is parked: a second run computes to the end
        other = api.post("/api/runs", json=body).json()
        done = poll(api, f"/api/runs/{other['id']}", lambda b: b["status"] == "done")
        assert done["steps"] == done["total"] > 0
        assert api.get(f"/api/runs/{held['id']}").json()["steps"] == 0
        assert api.post(f"/api/runs/{held['id']}/step").json()["steps"] == 1
        api.post(f"/api/runs/{held['id']}/resume")
        end = poll(api, f"/api/runs/{held['id']}", lambda b: b["status"] == "done")
        assert end["steps"] == end["total"]


def test_a_pause_while_a_run_waits_for_a_slot_holds(tmp_path: Path, drive: Path) -> None:
    """A run resumed while every slot is taken waits for one; a pause that comes meanwhile
    parks it there: it computes nothing until it is resumed again."""
    settings = Settings(data_dir=tmp_path / "data", viser=False, max_jobs=1)
    with LiveServer(settings) as srv, httpx.Client(base_url=srv.url, timeout=60) as api:
        map_id, query_id = map_and_query(api, drive, keyframe_spacing_m=2.0, timeout_s=60)
        body = {"map_id": map_id, "query_id": query_id, "n_particles": 200}
        held = api.post("/api/runs", json={**body, "start_paused": True}).json()
        url = f"/api/runs/{held['id']}"
        poll(api, url, lambda b: b["status"] == "paused")
        # a slow run takes the only slot
        busy = api.post("/api/runs", json={**body, "delay_s": 0.2}).json()
        poll(api, f"/api/runs/{busy['id']}", lambda b: b["status"] == "running" and b["steps"] > 0)
        assert api.post(f"{url}/resume").status_code == 200  # it now waits for the slot
        paused = api.post(f"{url}/pause")
        assert paused.status_code == 200 and paused.json()["status"] == "paused"
        api.post(f"/api/runs/{busy['id']}/cancel")
        poll(api, f"/api/runs/{busy['id']}", lambda b: b["status"] == "interrupted")
        time.sleep(1.0)  # the slot is free now: a pause that did not hold would compute here
        now = api.get(url).json()
        assert now["status"] == "paused" and now["steps"] == 0
        api.post(f"{url}/resume")
        end = poll(api, url, lambda b: b["status"] == "done")
        assert end["steps"] == end["total"] > 0
