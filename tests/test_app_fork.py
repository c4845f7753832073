"""Forks and comparisons through the dashboard API, against a real uvicorn server: a fork is its
parent's steps to k and its own from k + 1 (byte for byte the parent with no parameters), what
cannot change is a 422 naming it, and the compare view aligns a fork with its parent."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
from helpers import map_and_query, poll, wait_status

from app.settings import Settings
from app.testing import LiveServer
from vizloc.run.store import DATA_NAME, RunStore
from vizloc.synth.drive import SynthConfig, generate_drive


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LiveServer]:
    with LiveServer(Settings(data_dir=tmp_path_factory.mktemp("fork-data"), viser=False)) as s:
        yield s


@pytest.fixture(scope="module")
def parent(api: httpx.Client, tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    drive = tmp_path_factory.mktemp("fork-drive")
    generate_drive(drive, SynthConfig(duration_s=8, fps=8, width_px=128, height_px=96))
    map_id, query_id = map_and_query(api, drive, keyframe_spacing_m=2.0)
    body = {"map_id": map_id, "query_id": query_id, "truth": "track", "n_particles": 300, "seed": 2}
    run = api.post("/api/runs", json=body).json()
    return wait_status(api, f"/api/runs/{run['id']}", "done")


def _records(server: LiveServer, run_id: str) -> list[bytes]:
    with RunStore.open(Path(server.settings.data_dir) / "runs" / run_id / "store") as st:
        return [st.read_raw(k) for k in range(len(st))]


def _fork(api: httpx.Client, run_id: str, **body: Any) -> dict[str, Any]:
    res = api.post(f"/api/runs/{run_id}/fork", json=body)
    assert res.status_code == 202, res.text
    return wait_status(api, f"/api/runs/{res.json()['id']}", "done")


def test_a_fork_with_no_parameters_is_its_parent_again(
    server: LiveServer, api: httpx.Client, parent: dict[str, Any]
) -> None:
    fork = _fork(api, parent["id"], step=12, name="same again")
    assert fork["parent_id"] == parent["id"] and fork["fork_step"] == 12
    assert fork["name"] == "same again" and fork["label"] == parent["label"]
    runs = Path(server.settings.data_dir) / "runs"
    for name in (f"store/{DATA_NAME}", "trajectory.csv", "trajectory.tum"):
        assert (runs / fork["id"] / name).read_bytes() == (runs / parent["id"] / name).read_bytes()
    cmp = api.get("/api/compare", params={"runs": f"{parent['id']},{fork['id']}"}).json()
    assert cmp["differing"] == [] and cmp["divergence"][0]["first_apart"] is None
    assert cmp["divergence"][0]["a_only"] == cmp["divergence"][0]["b_only"] == []


def test_a_fork_with_other_parameters_and_its_comparison(
    server: LiveServer, api: httpx.Client, parent: dict[str, Any]
) -> None:
    k = 10
    params = {"filter.likelihood_lambda": 3.0, "filter": {"position_noise_kf": 2.5}}
    fork = _fork(api, parent["id"], step=k, params=params)
    mine, theirs = _records(server, fork["id"]), _records(server, parent["id"])
    assert mine[: k + 1] == theirs[: k + 1] and mine[k + 1] != theirs[k + 1]
    assert fork["steps"] == parent["steps"] and fork["metrics"]["frames"] == parent["steps"]
    cfg = api.get(f"/api/runs/{fork['id']}/config").json()
    assert cfg["config"]["filter.likelihood_lambda"] == 3.0 and "filter.n_particles" in cfg["fixed"]
    grand = _fork(api, fork["id"], step=k + 5)  # a fork of a fork
    assert _records(server, grand["id"]) == mine
    ids = f"{parent['id']},{fork['id']},{grand['id']}"
    cmp = api.get("/api/compare", params={"runs": ids}).json()
    assert [r["id"] for r in cmp["runs"]] == ids.split(",")
    assert cmp["differing"] == ["filter.likelihood_lambda", "filter.position_noise_kf"]
    assert cmp["runs"][1]["params"] == {
        "filter.likelihood_lambda": 3.0,
        "filter.position_noise_kf": 2.5,
    }
    d = cmp["divergence"][0]
    assert d["aligned"] == parent["steps"] and d["unit"] == "m"
    if d["first_apart"] is not None:  # the fork parts from its parent after step k, never before
        assert d["first_apart"] > k
    assert cmp["divergence"][1]["b"] == grand["id"]
    series = cmp["series"][fork["id"]]
    assert len(series["align"]) == len(series["error"]) == parent["steps"]


def test_what_a_fork_cannot_do_is_a_422_naming_it(
    api: httpx.Client, parent: dict[str, Any]
) -> None:
    url = f"/api/runs/{parent['id']}/fork"
    cases = [
        ({"step": 5, "params": {"filter.particles": 10}}, "params.filter.n_particles"),
        ({"step": 5, "params": {"scorer": "edge-ncc"}}, "params.scorer"),
        ({"step": 5, "params": {"filter.nope": 1}}, "params.filter.nope"),
        ({"step": 5, "params": {"filter.likelihood_lambda": -1}}, "likelihood_lambda"),
        ({"step": 10_000}, "step"),
    ]
    for body, field in cases:
        res = api.post(url, json=body)
        assert res.status_code == 422, (body, res.text)
        assert field in res.json()["detail"], res.text
    assert api.post(url, json={"step": -1}).status_code == 422
    assert api.post(url, json={"step": True}).status_code == 422
    assert api.post("/api/runs/run-nope/fork", json={"step": 1}).status_code == 404
    assert api.get("/api/compare", params={"runs": "run-nope"}).status_code == 404
    assert api.get("/api/compare", params={"runs": ""}).status_code == 422


def test_a_running_parent_forks_only_at_its_checkpointed_steps(
    api: httpx.Client, parent: dict[str, Any]
) -> None:
    body = {k: parent["config"][k] for k in ("map_id", "query_id", "truth", "n_particles", "seed")}
    live = api.post("/api/runs", json={**body, "delay_s": 0.15}).json()
    url = f"/api/runs/{live['id']}"
    poll(api, url, lambda b: b["steps"] >= 53)  # the checkpoint of step 50 is written
    before = len(api.get("/api/runs").json())
    res = api.post(f"{url}/fork", json={"step": 52})
    assert res.status_code == 409 and "0 … 49" in res.json()["detail"], res.text
    assert len(api.get("/api/runs").json()) == before  # nothing created
    fork = api.post(f"{url}/fork", json={"step": 20}).json()
    api.post(f"{url}/cancel")
    done = wait_status(api, f"/api/runs/{fork['id']}", "done")
    assert done["fork_step"] == 20 and done["steps"] == done["total"]
